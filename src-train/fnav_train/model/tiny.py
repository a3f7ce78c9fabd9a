"""Tiny random-weight configs and synthetic loader-shaped batches, for tests and benchmarks."""

from __future__ import annotations

import torch
from transformers import Qwen3VLConfig

from fnav_data.text import IGNORE_INDEX
from fnav_train.model.config import FutureNavConfig
from fnav_train.model.spatial.config import VGGTConfig

IMAGE_TOKEN, VIDEO_TOKEN, VISION_START, VISION_END, IM_END, PAD = 500, 501, 502, 503, 504, 0
# Action texts as token ids in the tiny vocabulary (TURN_* share a first token, as in Qwen).
TINY_ACTION_TOKENS = {"STOP": [10], "MOVE_FORWARD": [11, 12], "TURN_LEFT": [13, 14], "TURN_RIGHT": [13, 15]}


#: Qwen3-VL's vocabulary size. With it (``qwen_vocabulary=True``) the config keeps
#: ``Qwen3VLConfig``'s default special-token ids, the real ones, so a real Qwen3 tokenizer.json
#: and fnav-data's loader drive the tiny model.
QWEN_VOCAB_SIZE = 151936


def tiny_qwen3vl_config(hidden: int = 64, layers: int = 2, vision_depth: int = 2, *, qwen_vocabulary: bool = False,
                        patch_size: int = 8, max_positions: int = 2048, vocabulary: tuple[int, dict] | None = None,
                        vision_hidden: int = 32) -> Qwen3VLConfig:
    """A tiny random Qwen3-VL: the 512-token test vocabulary of this module by default, the real
    Qwen3 vocabulary and token ids (``qwen_vocabulary``; use ``patch_size=16``, the loader's), or
    ``vocabulary = (size, special ids)`` of a tokenizer (:func:`tiny_vocabulary`)."""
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


def synthetic_batch(
    qwen_config: Qwen3VLConfig,
    images_per_sample: tuple[int, ...] = (2, 1),
    actions: tuple[int, ...] = (1, 2),
    prev_actions: tuple[int, ...] = (3, -1),
    image_grid: tuple[int, int] = (4, 4),
    vggt_size: tuple[int, int] = (56, 84),
    prompt_tokens: int = 6,
    target_dim: int = 64,
    seed: int = 0,
    label_im_end: bool = True,
) -> dict[str, torch.Tensor]:
    """A batch with exactly the loader's keys: right-padded chat samples whose labels mark
    only the action tokens (and, as the loader does by default, the ``<|im_end|>`` closing the
    answer), Qwen3-VL patches, VGGT frames and next-frame targets."""
    from fnav_train.actions import ACTION_NAMES

    generator = torch.Generator().manual_seed(seed)
    merge = qwen_config.vision_config.spatial_merge_size
    patch = qwen_config.vision_config.patch_size
    temporal = qwen_config.vision_config.temporal_patch_size
    tokens_per_image = image_grid[0] * image_grid[1] // merge**2
    image_token = qwen_config.image_token_id
    vision_start, vision_end = qwen_config.vision_start_token_id, qwen_config.vision_end_token_id
    sequences, label_rows = [], []
    for count, action in zip(images_per_sample, actions):
        ids = [1, 2, 3]
        for _ in range(count):
            ids += [vision_start] + [image_token] * tokens_per_image + [vision_end]
        ids += torch.randint(20, 400, (prompt_tokens,), generator=generator).tolist()
        answer = TINY_ACTION_TOKENS[ACTION_NAMES[action]]
        labels = [IGNORE_INDEX] * len(ids) + answer + [IM_END if label_im_end else IGNORE_INDEX]
        ids += answer + [IM_END]
        sequences.append(ids)
        label_rows.append(labels)
    length = max(len(ids) for ids in sequences)
    batch_size = len(sequences)
    input_ids = torch.full((batch_size, length), PAD, dtype=torch.long)
    labels = torch.full((batch_size, length), IGNORE_INDEX, dtype=torch.long)
    attention_mask = torch.zeros(batch_size, length, dtype=torch.long)
    for row, (ids, labs) in enumerate(zip(sequences, label_rows)):
        input_ids[row, : len(ids)] = torch.tensor(ids)
        labels[row, : len(labs)] = torch.tensor(labs)
        attention_mask[row, : len(ids)] = 1
    n_images = sum(images_per_sample)
    patches_per_image = image_grid[0] * image_grid[1]
    frames = max(images_per_sample)
    return {
        "input_ids": input_ids,
        "attention_mask": attention_mask,
        "labels": labels,
        "mm_token_type_ids": (input_ids == image_token).long(),
        "pixel_values": torch.randn(n_images * patches_per_image, 3 * temporal * patch * patch, generator=generator),
        "image_grid_thw": torch.tensor([[1, *image_grid]] * n_images, dtype=torch.long),
        "images_vggt": torch.rand(batch_size, frames, 3, *vggt_size, generator=generator),
        "action_labels": torch.tensor(actions, dtype=torch.long),
        "prev_action_labels": torch.tensor(prev_actions, dtype=torch.long),
        "next_targets": torch.randn(batch_size, target_dim, generator=generator),
        "next_target_mask": (
            torch.tensor([True] + [False] * (batch_size - 1)) if batch_size > 1 else torch.ones(1, dtype=torch.bool)
        ),
    }
