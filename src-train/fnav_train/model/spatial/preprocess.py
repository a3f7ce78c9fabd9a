"""The released FutureNav resize for spatial-encoder frames (width 644)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fnav_data._core import VGGT_MULTIPLE, VGGT_WIDTH

# The released frame width and its patch multiple are the data core's (its VGGT_WIDTH, VGGT_MULTIPLE).
RELEASED_WIDTH, PATCH_SIZE = VGGT_WIDTH, VGGT_MULTIPLE


def released_frame_size(height: int, width: int, target_width: int = RELEASED_WIDTH) -> tuple[int, int]:
    """Size after the released resize: width -> 644, height scaled and rounded to a multiple
    of 14, then centre-cropped to at most 644. A 480x640 render becomes 490x644."""
    new_height = round(height * (target_width / width) / PATCH_SIZE) * PATCH_SIZE
    return min(new_height, target_width), target_width


def preprocess_frames_644(frames: torch.Tensor, target_width: int = RELEASED_WIDTH) -> torch.Tensor:
    """frames: [N, 3, H, W] float in [0, 1] or [N, H, W, 3] uint8. Returns [N, 3, H', 644].

    Bicubic resize as the released loader (which uses PIL; values differ from it by
    resampling round-off only), then a centre crop of the height if it exceeds 644.
    """
    if frames.dtype == torch.uint8:
        if frames.shape[-1] != 3:
            raise ValueError(f"uint8 frames must be [N, H, W, 3], got {tuple(frames.shape)}")
        frames = frames.permute(0, 3, 1, 2).float() / 255.0
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be [N, 3, H, W], got {tuple(frames.shape)}")
    height, width = frames.shape[-2:]
    scaled_height = round(height * (target_width / width) / PATCH_SIZE) * PATCH_SIZE
    resized = F.interpolate(frames, size=(scaled_height, target_width), mode="bicubic", align_corners=False)
    resized = resized.clamp(0.0, 1.0)
    if scaled_height > target_width:
        top = (scaled_height - target_width) // 2
        resized = resized[:, :, top : top + target_width]
    return resized
