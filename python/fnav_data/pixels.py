"""The native image batch path: encoded JPEG/PNG frames to the tensors Qwen3-VL and VGGT take.

One call per batch; decoding, resizing, normalising and patchifying run in Rust with the GIL
released, on the calling thread (``threads=1``, right for DataLoader workers) or on a pool made
for that call only (``threads>1``); rayon's global pool is never used, so forked workers are
safe. The output arrays are writable views of native buffers; once a batch's arrays are all
gone their memory is kept (a few buffers per process) and reused by the next batch of the same
size, which spares the page faults of mapping ~95 MB afresh per 9 frames.

>>> from fnav_data.pixels import process_images
>>> out = process_images([open(p, "rb").read() for p in paths])     # doctest: +SKIP
>>> out["pixel_values"].shape, out["image_grid_thw"].tolist()       # doctest: +SKIP
((2400, 1536), [[1, 30, 40], ...])
>>> out["images_vggt"].shape                                        # doctest: +SKIP
(9, 3, 490, 644)

Geometry and numbers
--------------------
``pixel_values`` / ``image_grid_thw`` are what transformers' ``Qwen2VLImageProcessor`` (the
processor of Qwen3-VL) returns: ``smart_resize`` to multiples of ``patch_size * merge_size``
within ``[min_pixels, max_pixels]`` (Qwen3-VL's preprocessor_config: 65536 and 16777216),
Pillow-exact bicubic, rescale 1/255, normalise by ``image_mean``/``image_std`` (0.5), the frame
repeated ``temporal_patch_size`` (2) times; rows of ``3 * 2 * 16 * 16`` floats.

``images_vggt`` is the released VGGT ``load_and_preprocess_images(mode="crop")`` with
FutureNav's width 644: a 640x480 frame becomes ``[3, 490, 644]`` in ``[0, 1]``.

``qwen_source="vggt"`` builds ``pixel_values`` the way the released FutureNav training and
evaluation code does: from the VGGT tensor cropped to multiples of 32 (a 640x480 frame: 490x644
resampled to 480x640), not from the frame itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fnav_data import _core

QWEN3_VL_MIN_PIXELS = 65_536
QWEN3_VL_MAX_PIXELS = 16_777_216

__all__ = ["QWEN3_VL_MAX_PIXELS", "QWEN3_VL_MIN_PIXELS", "decode_rgb", "process_images", "smart_resize"]


def process_images(
    images: Sequence[bytes],
    *,
    qwen: bool = True,
    vggt: bool = True,
    patch_size: int = 16,
    temporal_patch_size: int = 2,
    merge_size: int = 2,
    min_pixels: int = QWEN3_VL_MIN_PIXELS,
    max_pixels: int = QWEN3_VL_MAX_PIXELS,
    image_mean: Sequence[float] = (0.5, 0.5, 0.5),
    image_std: Sequence[float] = (0.5, 0.5, 0.5),
    qwen_source: str = "frame",
    vggt_width: int = 644,
    threads: int = 1,
    return_tensors: str = "np",
) -> dict[str, Any]:
    """Decodes a batch of encoded frames (``bytes``, JPEG or PNG, any mix of sizes).

    Returns ``pixel_values`` float32 ``[sum of patches, C*T*P*P]`` and ``image_grid_thw`` int64
    ``[n, 3]`` (when ``qwen``), ``images_vggt`` float32 ``[n, 3, H, W]`` (when ``vggt``; mixed
    shapes are centred on white padding, as the released code does). ``return_tensors="pt"``
    gives torch tensors (zero copy). Unreadable bytes raise ``fnav_data.InputError`` whose
    ``record`` is ``"image <index>"``.
    """
    if return_tensors not in ("np", "pt"):
        raise ValueError(f"return_tensors must be 'np' or 'pt', got {return_tensors!r}")
    raw = _core.process_images(
        list(images),
        qwen=qwen,
        vggt=vggt,
        patch_size=patch_size,
        temporal_patch_size=temporal_patch_size,
        merge_size=merge_size,
        min_pixels=min_pixels,
        max_pixels=max_pixels,
        image_mean=list(image_mean),
        image_std=list(image_std),
        qwen_source=qwen_source,
        vggt_width=vggt_width,
        threads=threads,
    )
    out: dict[str, Any] = {}
    if qwen:
        out["pixel_values"] = np.frombuffer(raw["pixel_values"], dtype=np.float32).reshape(raw["pixel_values_shape"])
        out["image_grid_thw"] = np.frombuffer(raw["image_grid_thw"], dtype=np.int64).reshape(raw["image_grid_thw_shape"]).copy()
    if vggt:
        out["images_vggt"] = np.frombuffer(raw["images_vggt"], dtype=np.float32).reshape(raw["images_vggt_shape"])
    if return_tensors == "pt":
        import torch

        out = {k: torch.from_numpy(v) for k, v in out.items()}
    return out


def smart_resize(height: int, width: int, factor: int = 32, min_pixels: int = QWEN3_VL_MIN_PIXELS, max_pixels: int = QWEN3_VL_MAX_PIXELS) -> tuple[int, int]:
    """transformers' ``smart_resize``: the (height, width) the Qwen processor resizes to."""
    return _core.smart_resize(height, width, factor, min_pixels, max_pixels)


def decode_rgb(image: bytes) -> np.ndarray:
    """Decodes one JPEG/PNG to ``uint8 [H, W, 3]`` (transparency over white, grey to RGB)."""
    data, height, width = _core.decode_rgb(image)
    return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
