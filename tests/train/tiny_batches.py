"""Test scaffolding: batches with exactly the loader's keys for the tiny model's 512-token test
vocabulary (:mod:`fnav_train.model.tiny`), without a dataset. No product module imports it
(``tests/test_layout.py``)."""

from __future__ import annotations

import torch
from transformers import Qwen3VLConfig

from fnav_data.text import IGNORE_INDEX
from fnav_train.actions import ACTION_NAMES
from fnav_train.model.tiny import IM_END, PAD

# Action texts as token ids in the tiny vocabulary (TURN_* share a first token, as in Qwen).
TINY_ACTION_TOKENS = {"STOP": [10], "MOVE_FORWARD": [11, 12], "TURN_LEFT": [13, 14], "TURN_RIGHT": [13, 15]}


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
