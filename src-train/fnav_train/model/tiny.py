"""Tiny random-weight configs: the model of ``model.kind: tiny`` recipes (the demo's, with the
vocabulary of the run's tokenizer, :func:`tiny_vocabulary`), and by default a 512-token test
vocabulary (its special ids below). Loader-shaped batches for that vocabulary are test scaffolding:
``tests/train/tiny_batches.py``."""

from __future__ import annotations

from transformers import Qwen3VLConfig

from fnav_train.model.config import FutureNavConfig
from fnav_train.model.presets import QWEN_VOCAB_SIZE
from fnav_train.model.spatial.config import VGGTConfig

IMAGE_TOKEN, VIDEO_TOKEN, VISION_START, VISION_END, IM_END, PAD = 500, 501, 502, 503, 504, 0


def tiny_qwen3vl_config(hidden: int = 64, layers: int = 2, vision_depth: int = 2, *, qwen_vocabulary: bool = False,
                        patch_size: int = 8, max_positions: int = 2048, vocabulary: tuple[int, dict] | None = None,
                        vision_hidden: int = 32) -> Qwen3VLConfig:
    """A tiny random Qwen3-VL: the 512-token test vocabulary of this module by default, the real
    Qwen3 vocabulary and token ids (``qwen_vocabulary``: ``Qwen3VLConfig``'s default special-token
    ids, so a real Qwen3 tokenizer.json and fnav-data's loader drive it; use ``patch_size=16``, the
    loader's), or ``vocabulary = (size, special ids)`` of a tokenizer (:func:`tiny_vocabulary`)."""
    heads = max(2, hidden // 16)
    vocab_size = QWEN_VOCAB_SIZE if qwen_vocabulary else 512
    tokens = {} if qwen_vocabulary else dict(
        image_token_id=IMAGE_TOKEN, video_token_id=VIDEO_TOKEN,
        vision_start_token_id=VISION_START, vision_end_token_id=VISION_END,
    )
    if vocabulary is not None:
        vocab_size, tokens = vocabulary[0], dict(vocabulary[1])
    return Qwen3VLConfig(
        text_config=dict(
            vocab_size=vocab_size,
            hidden_size=hidden,
            intermediate_size=2 * hidden,
            num_hidden_layers=layers,
            num_attention_heads=heads,
            num_key_value_heads=max(1, heads // 2),
            head_dim=16,
            max_position_embeddings=max_positions,
            rope_parameters={"rope_type": "default", "rope_theta": 10000.0, "mrope_section": [2, 3, 3],
                             "mrope_interleaved": True},
        ),
        vision_config=dict(
            depth=vision_depth, hidden_size=vision_hidden, intermediate_size=2 * vision_hidden,
            num_heads=max(2, vision_hidden // 16), out_hidden_size=hidden,
            patch_size=patch_size, spatial_merge_size=2, temporal_patch_size=2, num_position_embeddings=16,
            deepstack_visual_indexes=[0],
        ),
        **tokens,
    )


def tiny_vocabulary(tokenizer) -> tuple[int, dict]:
    """``(vocabulary size, the Qwen3-VL config's special-token ids)`` of a ``tokenizers.Tokenizer``
    (the size covers its largest id)."""
    names = {"image_token_id": "<|image_pad|>", "video_token_id": "<|video_pad|>",
             "vision_start_token_id": "<|vision_start|>", "vision_end_token_id": "<|vision_end|>"}
    ids = {}
    for key, token in names.items():
        found = tokenizer.token_to_id(token)
        if found is None:
            raise ValueError(f"the tokenizer has no {token!r} token: not a chat tokenizer for Qwen3-VL")
        ids[key] = int(found)
    return max(tokenizer.get_vocab(with_added_tokens=True).values()) + 1, ids


def tiny_futurenav_config(**overrides) -> FutureNavConfig:
    values = dict(merger_hidden_dim=64, spatial=VGGTConfig.tiny(), answer_end_token_ids=(IM_END,))
    values.update(overrides)
    return FutureNavConfig(**values)
