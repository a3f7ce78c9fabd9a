"""Position ids for Qwen3-VL, computed for a whole batch at once.

transformers computes them with Python loops: ``Qwen3VLModel.get_rope_index`` walks every sample
and every image, and the vision tower's ``get_vision_position_ids`` builds every image's grid
anew. On the small images and long histories of CPU training that loop costs more than the
language model (35 ms and 27 ms of a 230 ms forward, 8 samples of 17 images). These give the
same tensors (tested equal to transformers') from a few batch-wide tensor operations, or
computed once per image shape.
"""

from __future__ import annotations

import torch
from transformers.vision_utils import get_vision_interpolation_indices_and_weights, get_vision_position_ids

from fnav_train.model.batch import IMAGE_TOKEN_TYPE, VIDEO_TOKEN_TYPE


def multimodal_position_ids(
    model,
    input_ids: torch.Tensor,
    mm_token_type_ids: torch.Tensor,
    image_grid_thw: torch.Tensor,
    attention_mask: torch.Tensor | None,
    merge_size: int,
) -> torch.Tensor:
    """The M-RoPE position ids ``[3, B, L]`` that ``model.get_rope_index`` (``model`` a
    ``Qwen3VLModel``) returns for a batch of text and images: a text token advances every axis by
    one; an image of ``t x h x w`` merged tokens starting at position ``p`` places token
    ``(i, j, k)`` at ``(p + i, p + j, p + k)`` and the next token at ``p + max(t, h, w)``; padding
    is 0. Batches this does not cover (videos, images not separated by text, or token counts that
    do not match the grids) go to ``get_rope_index`` itself, which also raises its own errors."""

    def by_transformers() -> torch.Tensor:
        return model.get_rope_index(input_ids, mm_token_type_ids, image_grid_thw, attention_mask=attention_mask)[0]

    if (mm_token_type_ids == VIDEO_TOKEN_TYPE).any() or image_grid_thw is None:
        return by_transformers()
    valid = torch.ones_like(input_ids, dtype=torch.bool) if attention_mask is None else attention_mask.bool()
    if not _padding_only_at_the_ends(valid):  # the loop drops inner padding, joining what is around it
        return by_transformers()
    is_image = (mm_token_type_ids == IMAGE_TOKEN_TYPE) & valid
    grid = image_grid_thw.to(input_ids.device).long()
    t, h, w = grid[:, 0], grid[:, 1] // merge_size, grid[:, 2] // merge_size
    counts = t * h * w
    flat_image = is_image.flatten()
    if int(counts.sum()) != int(flat_image.sum()) or counts.numel() == 0:
        return by_transformers()
    ends = torch.cumsum(counts, 0)
    starts = ends - counts
    image_positions = flat_image.nonzero()[:, 0]  # flat index of each image token
    first, last = image_positions[starts], image_positions[ends - 1]
    columns = input_ids.shape[1]
    # Each image must be one run of tokens within a row, with a non-image token before it (the
    # loop groups adjacent images into one run; that case is left to it).
    before = first - 1
    separated = (first % columns == 0) | ~flat_image[before.clamp(min=0)]
    if not bool(((last - first == counts - 1) & (first // columns == last // columns) & separated).all()):
        return by_transformers()

    image_of_token = torch.repeat_interleave(torch.arange(len(counts), device=grid.device), counts)
    within = torch.arange(len(image_positions), device=grid.device) - starts[image_of_token]  # token of its image
    plane = (h * w)[image_of_token]
    offsets = torch.stack(
        (within // plane, (within % plane) // w[image_of_token], within % w[image_of_token])
    )  # [3, image tokens]
    # How far each token moves the next position: a text token 1, an image's last token the
    # image's extent, every other token nothing.
    advance = (valid.flatten() & ~flat_image).long()
    advance[last] = torch.maximum(torch.maximum(t, h), w)
    advance = advance.view_as(input_ids)
    base = torch.cumsum(advance, 1) - advance  # the position each token starts from
    positions = base.flatten()[None].repeat(3, 1)
    positions[:, image_positions] += offsets
    positions = positions.view(3, *input_ids.shape)
    return positions.masked_fill(~valid[None], 0).to(input_ids.dtype)


def _padding_only_at_the_ends(valid: torch.Tensor) -> bool:
    """Each row's real tokens form one run (left or right padding, or none)."""
    index = torch.arange(valid.shape[1], device=valid.device)
    first = torch.where(valid, index, valid.shape[1]).amin(1)
    last = torch.where(valid, index, -1).amax(1)
    count = valid.sum(1)
    return bool(((count == 0) | (last - first + 1 == count)).all())


class VisionGridInputs:
    """The vision tower's per-patch inputs that depend only on each image's grid: the rotary
    position ids (``get_vision_position_ids``) and the position-embedding interpolation taps
    (``get_vision_interpolation_indices_and_weights``). Computed once per grid shape, by those
    functions, and reused: a training set's images mostly share one shape. The result is the
    ``image_*`` keyword arguments ``Qwen3VLModel.get_image_features`` takes precomputed."""

    def __init__(self, visual):
        self.merge_size = visual.spatial_merge_size
        self.interpolation = dict(
            num_grid_per_side=visual.num_grid_per_side,
            mode=visual.interpolation_mode,
            align_corners=visual.interpolation_align_corners,
            spatial_merge_size=visual.spatial_merge_size,
        )
        self._by_grid: dict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def _of_grid(self, grid: tuple[int, int, int], device: torch.device):
        key = (*grid, str(device))
        found = self._by_grid.get(key)
        if found is None:
            one = torch.tensor([grid], device=device)
            found = (
                get_vision_position_ids(one, self.merge_size),
                *get_vision_interpolation_indices_and_weights(one, **self.interpolation),
            )
            self._by_grid[key] = found
        return found

    def __call__(self, image_grid_thw: torch.Tensor) -> dict[str, torch.Tensor]:
        parts = [self._of_grid(grid, image_grid_thw.device) for grid in map(tuple, image_grid_thw.tolist())]
        if all(part is parts[0] for part in parts):
            joined = [tensor.repeat(len(parts), 1) for tensor in parts[0]]
        else:
            joined = [torch.cat(tensors) for tensors in zip(*parts)]
        return dict(zip(("image_position_ids", "image_interp_indices", "image_interp_weights"), joined))
