"""The model's image tensors from 8-bit frames, made on the training device.

A batch built with ``dtype="uint8"`` (``fnav_data.pixels``'s 8-bit frames) carries the frames
decoded and resized but not converted: ``qwen_frames`` / ``qwen_frame_sizes`` and
``vggt_frames``. :func:`to_model_inputs` moves a batch to the device and there makes exactly the
``pixel_values`` and ``images_vggt`` the CPU float path gives (float32 bit for bit; bfloat16 =
float32 rounded to nearest even): each sample's value from the core's tables (an exact lookup),
for ``qwen_source="vggt"`` the float resample with the core's taps in the core's order, then
Qwen's patch layout. A batch that already has float tensors is only moved. This is the one
way a trainer feeds either kind of batch to ``FutureNavModel.forward``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np
import torch

from fnav_data import _core
from fnav_data.errors import OptionError

#: The 8-bit keys :func:`to_model_inputs` replaces by ``pixel_values`` / ``images_vggt``.
FRAME_KEYS = ("qwen_frames", "qwen_frame_sizes", "vggt_frames")


def to_model_inputs(
    batch: dict[str, Any],
    device: torch.device | str,
    dtype: torch.dtype = torch.float32,
    *,
    qwen_source: str = _core.DEFAULT_QWEN_SOURCE,
    patch_size: int = _core.PATCH_SIZE,
    temporal_patch_size: int = _core.TEMPORAL_PATCH_SIZE,
    merge_size: int = _core.MERGE_SIZE,
    image_mean: Sequence[float] = _core.IMAGE_MEAN,
    image_std: Sequence[float] = _core.IMAGE_STD,
    non_blocking: bool = True,
) -> dict[str, Any]:
    """``batch`` on ``device``, 8-bit frames turned into ``pixel_values`` ``[sum patches,
    3*T*P*P]`` and ``images_vggt`` (``vggt_frames``' shape) of ``dtype`` (float32 or bfloat16).
    The image options must be those the batch was built with (the dataset's); tensors other
    than the frames are moved as they are, other values passed through."""
    if dtype not in (torch.float32, torch.bfloat16):
        raise OptionError.invalid("dtype", f"torch.float32 or torch.bfloat16, not {dtype}")
    if qwen_source not in ("frame", "vggt"):
        raise OptionError.invalid("qwen_source", f"'frame' or 'vggt', not {qwen_source!r}")
    device = torch.device(device)
    out = {key: value.to(device, non_blocking=non_blocking) if isinstance(value, torch.Tensor) else value
           for key, value in batch.items() if key not in FRAME_KEYS}
    tables = _tables(device, tuple(map(float, image_mean)), tuple(map(float, image_std)))
    if "qwen_frames" in batch:
        frames = batch["qwen_frames"].to(device, non_blocking=non_blocking)
        sizes, grid = batch["qwen_frame_sizes"].tolist(), batch["image_grid_thw"].tolist()
        if len(sizes) != len(grid):
            raise ValueError(f"qwen_frame_sizes has {len(sizes)} images, image_grid_thw {len(grid)}")
        out["pixel_values"] = _pixel_values(frames, sizes, grid, tables, dtype, qwen_source == "vggt",
                                            patch_size, temporal_patch_size, merge_size)
    if "vggt_frames" in batch:
        frames = batch["vggt_frames"].to(device, non_blocking=non_blocking)
        out["images_vggt"] = tables.unit.to(dtype)[frames.long()]
    return out


class _Tables:
    def __init__(self, qwen_frame: torch.Tensor, unit: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        self.qwen_frame, self.unit, self.mean, self.std = qwen_frame, unit, mean, std


@lru_cache(maxsize=16)
def _tables(device: torch.device, mean: tuple[float, ...], std: tuple[float, ...]) -> _Tables:
    qwen_frame, unit = _core.sample_tables(list(mean), list(std))
    as_tensor = lambda data, shape: torch.from_numpy(np.frombuffer(data, np.float32).reshape(shape).copy()).to(device)  # noqa: E731
    channel = lambda values: torch.tensor(values, dtype=torch.float32, device=device).view(1, 3, 1, 1)  # noqa: E731
    return _Tables(as_tensor(qwen_frame, (3, 256)), as_tensor(unit, (256,)), channel(mean), channel(std))


def _pixel_values(frames: torch.Tensor, sizes: list[list[int]], grid: list[list[int]], tables: _Tables,
                  dtype: torch.dtype, from_vggt: bool, patch: int, temporal: int, merge: int) -> torch.Tensor:
    """Rows of every image in order, each run of same-shaped images in one go."""
    expected = sum(3 * h * w for h, w in sizes)
    if expected != frames.numel():
        raise ValueError(f"qwen_frames has {frames.numel()} bytes, its qwen_frame_sizes account for {expected}")
    rows, at, i = [], 0, 0
    while i < len(sizes):
        j = i
        while j < len(sizes) and sizes[j] == sizes[i] and grid[j] == grid[i]:
            j += 1
        (h, w), (t, gh, gw) = sizes[i], grid[i]
        if t != 1:
            raise ValueError(f"image {i}: image_grid_thw has t={t}; 8-bit frames are single images (t=1)")
        n = (j - i) * 3 * h * w
        planes = frames[at:at + n].view(j - i, 3, h, w)
        if from_vggt:
            image = _normalised_from_vggt(planes, (gh * patch, gw * patch), tables)
        else:
            if (h, w) != (gh * patch, gw * patch):
                raise ValueError(f"image {i}: a {h}x{w} frame for a {gh}x{gw} grid of {patch}-pixel patches")
            offsets = torch.arange(3, device=frames.device).view(1, 3, 1, 1) * 256
            image = tables.qwen_frame.to(dtype).view(-1)[planes.long() + offsets]
        rows.append(_patchify(image.to(dtype), gh, gw, patch, temporal, merge))
        at, i = at + n, j
    if not rows:
        return torch.empty(0, 3 * temporal * patch * patch, dtype=dtype, device=frames.device)
    return torch.cat(rows) if len(rows) > 1 else rows[0]


def _normalised_from_vggt(planes: torch.Tensor, size: tuple[int, int], tables: _Tables) -> torch.Tensor:
    """The released path on a VGGT crop: [0, 1] samples, the float resample to ``size`` (width,
    then height, as the core's ``resize_planar_f32``), then ``(x - mean) / std`` in float32."""
    image = tables.unit[planes.long()]
    out_h, out_w = size
    if image.shape[-1] != out_w:
        image = _resample(image, out_w, axis=-1)
    if image.shape[-2] != out_h:
        image = _resample(image, out_h, axis=-2)
    return (image - tables.mean) / tables.std


def _resample(image: torch.Tensor, out_size: int, axis: int) -> torch.Tensor:
    """One axis of the float resample, summing the taps in the core's order: separate multiply
    and add (no fused multiply-add), so float32 results equal the core's bit for bit."""
    in_size = image.shape[axis]
    starts, counts, ksize, weights = _core.float_resample_taps(in_size, out_size)
    device = image.device
    weights = torch.from_numpy(np.frombuffer(weights, np.float32).reshape(out_size, ksize).copy()).to(device)
    taps = torch.tensor(starts, device=device).view(-1, 1) + torch.arange(ksize, device=device).view(1, -1)
    taps = taps.clamp(max=in_size - 1)  # past a pixel's count the weight is 0
    shape = [1] * image.dim()
    shape[axis] = out_size
    acc = torch.zeros((*image.shape[:axis % image.dim()], out_size, *image.shape[axis % image.dim() + 1:]),
                      dtype=image.dtype, device=device)
    for k in range(ksize):
        acc = acc + weights[:, k].view(shape) * image.index_select(axis % image.dim(), taps[:, k])
    return acc


def _patchify(image: torch.Tensor, gh: int, gw: int, patch: int, temporal: int, merge: int) -> torch.Tensor:
    """``[n, 3, gh*P, gw*P]`` to Qwen's rows: (merge-block row, merge-block column, row in block,
    column in block), each laid out (channel, time, y, x) with the frame repeated in time."""
    n = image.shape[0]
    blocks = image.reshape(n, 3, gh // merge, merge, patch, gw // merge, merge, patch)
    blocks = blocks.permute(0, 2, 5, 3, 6, 1, 4, 7)  # n, bh, bw, mh, mw, c, py, px
    blocks = blocks.unsqueeze(-3).expand(*blocks.shape[:6], temporal, patch, patch)
    return blocks.reshape(n * gh * gw, 3 * temporal * patch * patch)
