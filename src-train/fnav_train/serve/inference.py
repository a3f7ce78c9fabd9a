"""Policy-only inference: the heads never run (world modelling costs nothing here).

Two modes:
* ``"greedy"`` (the default, what the released agent does): decode the action text token by
  token (KV cache, at most ``max_new_tokens``, 24 as released), parse it like the released agent.
* ``"score"``: one prefill of the prompt, then the four action strings scored together in
  one batched forward over the cached prompt; the highest total log-probability wins.

Batches are prompts ending with the generation prompt, *left*-padded, with the same keys as
training batches minus the targets.

The prefill reads the logits of each prompt's last position only, so the language model's last
decoder layer computes the keys and values of every position (the cache holds them for the
answer's tokens) and its query, attention and MLP for the last position alone
(:class:`_LastPositionLayer`; the same actions, a third less prefill for the tiny world models).
The layer is swapped in for the prefill: one model serves one prediction at a time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from fnav_train.actions import ACTION_NAMES, FALLBACK_ACTION, parse_action_text
from fnav_train.model.batch import BatchContractError, check_batch_keys, locate_sequence_layout
from fnav_train.model.futurenav import FutureNavModel

#: The released agent's generation length.
MAX_NEW_TOKENS = 24

_PROMPT_KEYS = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values", "image_grid_thw", "images_vggt",
                "spatial_features")


@dataclass
class ActionVocabulary:
    """Token ids of each action text, the end-of-turn ids and an optional text decoder."""

    token_ids: dict[str, list[int]]
    end_token_ids: tuple[int, ...]
    decode: Callable[[list[int]], str] | None = None

    @classmethod
    def from_tokenizer(cls, tokenizer) -> ActionVocabulary:
        ids = {name: tokenizer.encode(name, add_special_tokens=False) for name in ACTION_NAMES}
        end = tuple(i for i in {tokenizer.convert_tokens_to_ids("<|im_end|>"), tokenizer.eos_token_id} if i is not None)
        return cls(ids, end, lambda tokens: tokenizer.decode(tokens, skip_special_tokens=True))

    @classmethod
    def from_chat(cls, chat) -> ActionVocabulary:
        """From a :class:`fnav_data.text.ChatTokenizer` (its ``tokenizers.Tokenizer``)."""
        from transformers import PreTrainedTokenizerFast

        return cls.from_tokenizer(PreTrainedTokenizerFast(tokenizer_object=chat.tokenizer))

    def text_of(self, tokens: list[int]) -> str:
        if self.decode is not None:
            return self.decode(tokens)
        # Without a tokenizer: name the action whose ids the output starts with.
        for name in ACTION_NAMES:
            ids = self.token_ids[name]
            if tokens[: len(ids)] == ids:
                return name
        return ""


@dataclass
class ActionPrediction:
    actions: torch.Tensor  # [B] long, 0..3
    texts: list[str] | None = None  # greedy mode
    scores: torch.Tensor | None = None  # score mode: [B, 4] summed log-probabilities


def _prompt(batch: dict) -> dict:
    check_batch_keys(batch)
    mask = batch.get("attention_mask")
    if mask is not None and not bool(mask[:, -1].all()):
        raise BatchContractError("inference batches must be left-padded (every row ends with a real token)")
    return {key: batch.get(key) for key in _PROMPT_KEYS}


@torch.no_grad()
def _prefill(model: FutureNavModel, prompt: dict, vision=None):
    """Runs the prompt once; returns last-token logits, the cache and next text positions."""
    input_ids = prompt["input_ids"]
    attention_mask = prompt["attention_mask"]
    if attention_mask is None:
        attention_mask = torch.ones_like(input_ids)
    if prompt["image_grid_thw"] is not None:
        positions = model.position_ids(
            input_ids, prompt["mm_token_type_ids"], prompt["image_grid_thw"], attention_mask
        )
    else:
        text = (attention_mask.long().cumsum(-1) - 1).clamp(min=0)
        positions = text[None].expand(3, -1, -1)
    layout = locate_sequence_layout(
        input_ids, attention_mask, None, prompt["mm_token_type_ids"], prompt["image_grid_thw"], model.merge_size
    )
    with _last_position_only(model):
        hidden, cache = model._hidden_states(
            input_ids, attention_mask, prompt["mm_token_type_ids"], prompt["pixel_values"],
            prompt["image_grid_thw"], prompt["images_vggt"], layout, position_ids=positions, use_cache=True,
            spatial_features=prompt["spatial_features"], vision=vision,
        )
    next_position = positions.amax(dim=(0, 2)) + 1  # [B]
    return model.lm_head(hidden[:, -1]).float(), cache, next_position, attention_mask


class _LastPositionLayer(nn.Module):
    """A Qwen3-VL text decoder layer computing, in a prefill, the keys and values of every
    position (into the cache) and its output for the last position alone ``[B, 1, H]``: the
    arithmetic of Qwen3-VL's own layer (``Qwen3VLTextDecoderLayer``), restricted to that row."""

    def __init__(self, layer: nn.Module):
        super().__init__()
        self.layer = layer

    def forward(self, hidden_states, position_embeddings, attention_mask=None, cache=None, **kwargs):
        from transformers.models.qwen3_vl import modeling_qwen3_vl as qwen

        layer, attention = self.layer, self.layer.self_attn
        normed = layer.input_layernorm(hidden_states)
        batch, length, _ = normed.shape
        size = attention.head_dim
        query = attention.q_norm(attention.q_proj(normed[:, -1:]).view(batch, 1, -1, size)).transpose(1, 2)
        key = attention.k_norm(attention.k_proj(normed).view(batch, length, -1, size)).transpose(1, 2)
        value = attention.v_proj(normed).view(batch, length, -1, size).transpose(1, 2)
        cos, sin = (part[:, None] for part in position_embeddings)  # over the heads, as Qwen3-VL's rotary
        query = query * cos[:, :, -1:] + qwen.rotate_half(query) * sin[:, :, -1:]
        key = key * cos + qwen.rotate_half(key) * sin
        if cache is not None:
            key, value = cache.update(key, value, attention.layer_idx)
        mask = attention_mask[:, :, -1:, :] if isinstance(attention_mask, torch.Tensor) else None
        attend = qwen.ALL_ATTENTION_FUNCTIONS.get_interface(attention.config._attn_implementation,
                                                           qwen.eager_attention_forward)
        output, _ = attend(attention, query, key, value, mask, dropout=0.0, scaling=attention.scaling)
        hidden = hidden_states[:, -1:] + attention.o_proj(output.reshape(batch, 1, -1))
        return hidden + layer.mlp(layer.post_attention_layernorm(hidden))


@contextlib.contextmanager
def _last_position_only(model: FutureNavModel):
    """The language model's last decoder layer as :class:`_LastPositionLayer` for one prefill
    (the plain layer where it is not Qwen3-VL's, where deepstack features are added after it, or
    under an attention whose mask is not ``[B, 1, query, key]``: flash attention's is 2-D)."""
    layers = model.model.language_model.layers
    last = layers[-1]
    deepstack = len(model.qwen_config.vision_config.deepstack_visual_indexes or ())
    attention = getattr(last, "self_attn", None)
    masked_4d = getattr(getattr(attention, "config", None), "_attn_implementation", None) in ("sdpa", "eager")
    if (model.training or type(last).__name__ != "Qwen3VLTextDecoderLayer" or deepstack >= len(layers)
            or not masked_4d):
        yield
        return
    layers[-1] = _LastPositionLayer(last)
    try:
        yield
    finally:
        layers[-1] = last


@torch.no_grad()
def _step(model: FutureNavModel, tokens: torch.Tensor, cache, positions: torch.Tensor, attention_mask):
    """Feeds ``tokens [B, n]`` at text ``positions [B, n]`` after the cached context."""
    position_ids = positions[None].expand(3, -1, -1)
    outputs = model.model(
        input_ids=tokens, attention_mask=attention_mask, position_ids=position_ids, cache=cache, use_cache=True
    )
    return model.lm_head(outputs.last_hidden_state).float(), outputs.cache


@torch.inference_mode()
def predict_action(
    model: FutureNavModel,
    batch: dict,
    vocabulary: ActionVocabulary,
    mode: str = "greedy",
    max_new_tokens: int = MAX_NEW_TOKENS,
    vision=None,
) -> ActionPrediction:
    """Policy-only action for each prompt in ``batch`` (see module docstring for modes).
    ``vision``: the images' vision-tower output (``FutureNavModel.image_features``), when the
    caller has it, instead of the batch's ``pixel_values``."""
    was_training = model.training
    if was_training:  # switching walks every module: not once per step of an agent in eval mode
        model.eval()
    try:
        prompt = _prompt(batch)
        if mode == "greedy":
            return _greedy(model, prompt, vocabulary, max_new_tokens, vision)
        if mode == "score":
            return _score(model, prompt, vocabulary, vision)
        raise ValueError(f"mode must be 'greedy' or 'score', got {mode!r}")
    finally:
        if was_training:
            model.train(True)


def _greedy(model, prompt, vocabulary, max_new_tokens, vision=None) -> ActionPrediction:
    logits, cache, position, mask = _prefill(model, prompt, vision)
    batch = logits.shape[0]
    generated: list[list[int]] = [[] for _ in range(batch)]
    finished = torch.zeros(batch, dtype=torch.bool, device=logits.device)
    end_ids = torch.tensor(vocabulary.end_token_ids or (-1,), device=logits.device)
    for step in range(max_new_tokens):
        token = logits.argmax(dim=-1)
        for row in range(batch):
            if not finished[row] and not bool((token[row] == end_ids).any()):
                generated[row].append(int(token[row]))
        finished |= (token[:, None] == end_ids[None]).any(dim=1)
        if bool(finished.all()) or step == max_new_tokens - 1:
            break
        mask = torch.cat((mask, torch.ones(batch, 1, dtype=mask.dtype, device=mask.device)), dim=1)
        step_logits, cache = _step(model, token[:, None], cache, (position + step)[:, None], mask)
        logits = step_logits[:, -1]
    texts = [vocabulary.text_of(tokens) for tokens in generated]
    actions = torch.tensor([parse_action_text(text) for text in texts], dtype=torch.long)
    return ActionPrediction(actions=actions, texts=texts)


def _score(model, prompt, vocabulary, vision=None) -> ActionPrediction:
    logits, cache, position, mask = _prefill(model, prompt, vision)
    batch, device = logits.shape[0], logits.device
    candidates = [vocabulary.token_ids[name] for name in ACTION_NAMES]
    n_actions = len(candidates)
    longest = max(len(ids) for ids in candidates)
    first_log_probs = logits.log_softmax(dim=-1)  # [B, V]
    scores = torch.stack([first_log_probs[:, ids[0]] for ids in candidates], dim=1)  # [B, 4]
    if longest > 1:
        # Feed every candidate's tokens but the last, for all prompts at once: [B*4, longest-1].
        fed = torch.zeros(n_actions, longest - 1, dtype=torch.long, device=device)
        for index, ids in enumerate(candidates):
            fed[index, : len(ids) - 1] = torch.tensor(ids[:-1], device=device)
        fed = fed.repeat(batch, 1)
        cache.batch_repeat_interleave(n_actions)
        step_mask = torch.cat(
            (mask.repeat_interleave(n_actions, dim=0), torch.ones_like(fed, dtype=mask.dtype)), dim=1
        )
        positions = position.repeat_interleave(n_actions)[:, None] + torch.arange(longest - 1, device=device)
        step_logits, _ = _step(model, fed, cache, positions, step_mask)
        step_log_probs = step_logits.log_softmax(dim=-1).reshape(batch, n_actions, longest - 1, -1)
        for index, ids in enumerate(candidates):
            for offset, token in enumerate(ids[1:]):
                scores[:, index] += step_log_probs[:, index, offset, token]
    actions = scores.argmax(dim=1).cpu()
    return ActionPrediction(actions=actions, scores=scores)


__all__ = ["ActionPrediction", "ActionVocabulary", "FALLBACK_ACTION", "MAX_NEW_TOKENS", "predict_action"]
