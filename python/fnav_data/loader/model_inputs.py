"""The model's image tensors from decoded 8-bit frames, made on the training device.

A batch built with ``dtype="uint8"`` (``fnav_data.pixels``' 8-bit frames) carries the frames
decoded and nothing more: ``frames`` (every image's ``[h, w, 3]`` RGB bytes, one after another)
with ``frame_geometry`` (the core's ``FRAME_GEOMETRY_COLUMNS`` per image), and for
``images_vggt`` its shape (``images_vggt_shape``) and, from the torch dataset, the images per
sample (``images_per_sample``). :func:`to_model_inputs` moves a batch to the device and there
makes exactly the ``pixel_values`` and ``images_vggt`` the CPU float path gives (float32 bit for
bit; bfloat16 = float32 rounded to nearest even):

- Pillow's bicubic resample (the Qwen size, the VGGT size) with the core's fixed-point taps in
  int32, width then height, each pass rounded to 8 bits as Pillow does: exact integers;
- each sample's value from the core's tables (an exact lookup);
- for ``qwen_source="vggt"`` the float resample of the VGGT crop with the core's taps, summed in
  the core's order;
- Qwen's patch layout, VGGT's centred white padding for mixed sizes.

A batch that already has float tensors is only moved. This is the one way a trainer feeds either
kind of batch to ``FutureNavModel.forward``.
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
FRAME_KEYS = ("frames", "frame_geometry", "images_vggt_shape", "images_per_sample")
_COLUMN = {name: i for i, name in enumerate(_core.FRAME_GEOMETRY_COLUMNS)}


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
    """``batch`` on ``device``, decoded frames turned into ``pixel_values`` ``[sum patches,
    3*T*P*P]`` (when the batch has ``image_grid_thw``) and ``images_vggt`` (``[n, 3, H, W]``, or
    ``[B, S, 3, H, W]`` with ``images_per_sample``; when the batch has ``images_vggt_shape``) of
    ``dtype`` (float32 or bfloat16). The image options must be those the batch was built with
    (the dataset's); tensors other than the frames are moved as they are, other values passed
    through."""
    if dtype not in (torch.float32, torch.bfloat16):
        raise OptionError.invalid("dtype", f"torch.float32 or torch.bfloat16, not {dtype}")
    if qwen_source not in ("frame", "vggt"):
        raise OptionError.invalid("qwen_source", f"'frame' or 'vggt', not {qwen_source!r}")
    device = torch.device(device)
    out = {key: value.to(device, non_blocking=non_blocking) if isinstance(value, torch.Tensor) else value
           for key, value in batch.items() if key not in FRAME_KEYS}
    if "frames" not in batch:
        return out
    frames = batch["frames"].to(device, non_blocking=non_blocking)
    geometry = batch["frame_geometry"].tolist()
    grid = batch["image_grid_thw"].tolist() if "image_grid_thw" in batch else None
    vggt_shape = batch["images_vggt_shape"].tolist() if "images_vggt_shape" in batch else None
    expected = sum(3 * g[_COLUMN["height"]] * g[_COLUMN["width"]] for g in geometry)
    if expected != frames.numel():
        raise ValueError(f"frames has {frames.numel()} bytes, its frame_geometry accounts for {expected}")
    if grid is not None and len(grid) != len(geometry):
        raise ValueError(f"frame_geometry has {len(geometry)} images, image_grid_thw {len(grid)}")
    tables = _tables(device, tuple(map(float, image_mean)), tuple(map(float, image_std)))
    vggt = torch.ones(vggt_shape, dtype=dtype, device=device) if vggt_shape is not None else None  # white padding
    rows, at = [], 0
    for i, j in _runs(geometry, grid):
        h, w, vh, vw, top, kept, qh, qw = geometry[i]
        n = (j - i) * 3 * h * w
        planes = frames[at:at + n].view(j - i, h, w, 3).permute(0, 3, 1, 2)
        at += n
        from_vggt = grid is not None and qwen_source == "vggt"
        vggt_u8 = _pillow_resize(planes, vh, vw)[:, :, top:top + kept] if vggt is not None or from_vggt else None
        if vggt is not None:
            height, width = vggt.shape[-2:]
            pt, pl = (height - kept) // 2, (width - vw) // 2
            vggt[i:j, :, pt:pt + kept, pl:pl + vw] = tables.unit.to(dtype)[vggt_u8.long()]
        if grid is not None:
            t, gh, gw = grid[i]
            if t != 1:
                raise ValueError(f"image {i}: image_grid_thw has t={t}; 8-bit frames are single images (t=1)")
            size = (gh * patch_size, gw * patch_size)
            if from_vggt:
                image = _normalised_from_vggt(vggt_u8[:, :, :qh, :qw], size, tables)
            else:
                resized = planes if size == (h, w) else _pillow_resize(planes, *size)
                offsets = torch.arange(3, device=device).view(1, 3, 1, 1) * 256
                image = tables.qwen_frame.to(dtype).view(-1)[resized.long() + offsets]
            rows.append(_patchify(image.to(dtype), gh, gw, patch_size, temporal_patch_size, merge_size))
    if grid is not None:
        empty = torch.empty(0, 3 * temporal_patch_size * patch_size ** 2, dtype=dtype, device=device)
        out["pixel_values"] = torch.cat(rows) if len(rows) > 1 else rows[0] if rows else empty
    if vggt is not None:
        if "images_per_sample" in batch:
            vggt = per_sample_images(vggt, batch["images_per_sample"].tolist())
        out["images_vggt"] = vggt
    return out


def per_sample_images(images: torch.Tensor, per_sample: list[int]) -> torch.Tensor:
    """``[n, ...]`` images as ``[B, S, ...]``: sample ``b``'s ``k``-th image at ``[b, k]``,
    zeros after its last (a view when every sample has the same count)."""
    if len(set(per_sample)) == 1:
        return images.view(len(per_sample), per_sample[0], *images.shape[1:])
    out = images.new_zeros((len(per_sample), max(per_sample, default=0), *images.shape[1:]))
    start = 0
    for b, n in enumerate(per_sample):
        out[b, :n] = images[start:start + n]
        start += n
    return out


def _runs(geometry: list[list[int]], grid: list[list[int]] | None):
    """``(first, end)`` of each run of consecutive images with the same geometry (and grid)."""
    i = 0
    while i < len(geometry):
        j = i + 1
        while j < len(geometry) and geometry[j] == geometry[i] and (grid is None or grid[j] == grid[i]):
            j += 1
        yield i, j
        i = j


class _Tables:
    def __init__(self, qwen_frame: torch.Tensor, unit: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        self.qwen_frame, self.unit, self.mean, self.std = qwen_frame, unit, mean, std


@lru_cache(maxsize=16)
def _tables(device: torch.device, mean: tuple[float, ...], std: tuple[float, ...]) -> _Tables:
    qwen_frame, unit = _core.sample_tables(list(mean), list(std))
    as_tensor = lambda data, shape: torch.from_numpy(np.frombuffer(data, np.float32).reshape(shape).copy()).to(device)  # noqa: E731
    channel = lambda values: torch.tensor(values, dtype=torch.float32, device=device).view(1, 3, 1, 1)  # noqa: E731
    return _Tables(as_tensor(qwen_frame, (3, 256)), as_tensor(unit, (256,)), channel(mean), channel(std))


def _pillow_resize(planes: torch.Tensor, out_h: int, out_w: int) -> torch.Tensor:
    """Pillow's ``resize((out_w, out_h), BICUBIC)`` of uint8 ``[..., h, w]``, bit for bit: the
    width pass rounded to 8 bits, then the height pass; a kept dimension is not filtered."""
    if planes.shape[-1] != out_w:
        planes = _fixed_pass(planes, out_w, axis=planes.dim() - 1)
    if planes.shape[-2] != out_h:
        planes = _fixed_pass(planes, out_h, axis=planes.dim() - 2)
    return planes


def _fixed_pass(planes: torch.Tensor, out_size: int, axis: int) -> torch.Tensor:
    """One axis of Pillow's 8-bit resample: from half a unit, the taps' integer products summed
    in int32 (as Pillow does; they cannot overflow), shifted down and clamped to 0..255."""
    starts, weights = _taps(planes.shape[axis], out_size, _core.fixed_resample_taps, np.int32, planes.device)
    samples = planes.to(torch.int32)
    shape = [1] * planes.dim()
    shape[axis] = out_size
    out_shape = list(planes.shape)
    out_shape[axis] = out_size
    bits = _core.RESAMPLE_PRECISION_BITS
    acc = torch.full(out_shape, 1 << (bits - 1), dtype=torch.int32, device=planes.device)
    for k in range(weights.shape[1]):
        acc += weights[:, k].view(shape) * samples.index_select(axis, starts[:, k])
    return (acc >> bits).clamp_(0, 255).to(torch.uint8)


def _taps(in_size: int, out_size: int, source, weight_type, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The core's taps of one axis as (input index ``[out, ksize]``, weight ``[out, ksize]``):
    past a pixel's count the weight is 0 and the index clamped into the image."""
    starts, _, ksize, weights = source(in_size, out_size)
    weights = torch.from_numpy(np.frombuffer(weights, weight_type).reshape(out_size, ksize).copy()).to(device)
    index = torch.tensor(starts, device=device).view(-1, 1) + torch.arange(ksize, device=device).view(1, -1)
    return index.clamp(max=in_size - 1), weights


def _normalised_from_vggt(planes: torch.Tensor, size: tuple[int, int], tables: _Tables) -> torch.Tensor:
    """The released path on a VGGT crop: [0, 1] samples, the float resample to ``size`` (width,
    then height, as the core's ``resize_planar_f32``), then ``(x - mean) / std`` in float32."""
    image = tables.unit[planes.long()]
    out_h, out_w = size
    if image.shape[-1] != out_w:
        image = _float_pass(image, out_w, axis=image.dim() - 1)
    if image.shape[-2] != out_h:
        image = _float_pass(image, out_h, axis=image.dim() - 2)
    return (image - tables.mean) / tables.std


def _float_pass(image: torch.Tensor, out_size: int, axis: int) -> torch.Tensor:
    """One axis of the float resample, summing the taps in the core's order: separate multiply
    and add (no fused multiply-add), so float32 results equal the core's bit for bit."""
    starts, weights = _taps(image.shape[axis], out_size, _core.float_resample_taps, np.float32, image.device)
    shape = [1] * image.dim()
    shape[axis] = out_size
    out_shape = list(image.shape)
    out_shape[axis] = out_size
    acc = torch.zeros(out_shape, dtype=image.dtype, device=image.device)
    for k in range(weights.shape[1]):
        acc = acc + weights[:, k].view(shape) * image.index_select(axis, starts[:, k])
    return acc


def _patchify(image: torch.Tensor, gh: int, gw: int, patch: int, temporal: int, merge: int) -> torch.Tensor:
    """``[n, 3, gh*P, gw*P]`` to Qwen's rows: (merge-block row, merge-block column, row in block,
    column in block), each laid out (channel, time, y, x) with the frame repeated in time."""
    n = image.shape[0]
    blocks = image.reshape(n, 3, gh // merge, merge, patch, gw // merge, merge, patch)
    blocks = blocks.permute(0, 2, 5, 3, 6, 1, 4, 7)  # n, bh, bw, mh, mw, c, py, px
    blocks = blocks.unsqueeze(-3).expand(*blocks.shape[:6], temporal, patch, patch)
    return blocks.reshape(n * gh * gw, 3 * temporal * patch * patch)
