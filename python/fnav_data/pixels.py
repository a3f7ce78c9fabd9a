"""The native image batch path: encoded JPEG/PNG frames to the tensors Qwen3-VL and VGGT take.

One call per batch; decoding, resizing, normalising and patchifying run in Rust with the GIL
released, on the calling thread (``threads=1``, right for DataLoader workers) or on a pool made
for that call only (``threads>1``); rayon's global pool is never used, so forked workers are
safe. The output arrays are writable views of native buffers; once a batch's arrays are all
gone their memory is kept (a few buffers per process) and reused by the next batch of the same
size, which spares the page faults of mapping ~95 MB afresh per 9 frames. A caller may give fnav output
memory of its own instead (``into=``): the torch dataset gives DataLoader workers slots of shared
memory (``fnav_data.loader.batches``), so a batch crosses to the main process without a copy. The native
call writes only memory that nothing else views while it runs (it refuses memory with live arrays
over it), which is what makes writing it with the GIL released sound.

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

8-bit frames
------------
``dtype="uint8"`` stops after the decode: instead of ``pixel_values`` and ``images_vggt`` the
batch has ``frames`` (uint8, every image's ``[h, w, 3]`` RGB bytes one after another),
``frame_geometry`` (int64 ``[n, 8]``, the columns of ``_core.FRAME_GEOMETRY_COLUMNS``: each
image's size, its VGGT resize and crop, the size Qwen's pixels start from), ``image_grid_thw`` as
before, and ``images_vggt_shape`` (int64 ``[4]``, the shape ``images_vggt`` would have): a twelfth
of the float32 bytes for 640x480 frames, for what crosses from DataLoader workers, and the CPU's
work is the decode alone. :func:`fnav_data.loader.to_model_inputs` makes exactly the float tensors
from them on the training device, the resampling included (Pillow's fixed-point filter is exact
in integers).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from fnav_data import _core
from fnav_data.errors import OptionError

QWEN3_VL_MIN_PIXELS = _core.QWEN3_VL_MIN_PIXELS
QWEN3_VL_MAX_PIXELS = _core.QWEN3_VL_MAX_PIXELS

__all__ = ["QWEN3_VL_MAX_PIXELS", "QWEN3_VL_MIN_PIXELS", "check_image", "decode_rgb", "process_images", "smart_resize",
           "vggt_geometry"]


def process_images(
    images: Sequence[bytes],
    *,
    qwen: bool = True,
    vggt: bool = True,
    patch_size: int = _core.PATCH_SIZE,
    temporal_patch_size: int = _core.TEMPORAL_PATCH_SIZE,
    merge_size: int = _core.MERGE_SIZE,
    min_pixels: int = QWEN3_VL_MIN_PIXELS,
    max_pixels: int = QWEN3_VL_MAX_PIXELS,
    image_mean: Sequence[float] = _core.IMAGE_MEAN,
    image_std: Sequence[float] = _core.IMAGE_STD,
    qwen_source: str = _core.DEFAULT_QWEN_SOURCE,
    vggt_width: int = _core.VGGT_WIDTH,
    threads: int = 1,
    dtype: str = "float32",
    return_tensors: str = "np",
    into: Callable[[int], Any] | None = None,
) -> dict[str, Any]:
    """Decodes a batch of encoded frames (``bytes``, JPEG or PNG, any mix of sizes).

    Returns ``pixel_values`` ``[sum of patches, C*T*P*P]`` and ``image_grid_thw`` int64
    ``[n, 3]`` (when ``qwen``), ``images_vggt`` ``[n, 3, H, W]`` (when ``vggt``; mixed shapes are
    centred on white padding, as the released code does). ``dtype``: ``"float32"`` (what
    transformers' processor returns), ``"bfloat16"`` (the same values rounded to nearest even,
    which is what a bfloat16 model casts them to first; half the bytes; needs
    ``return_tensors="pt"``) or ``"uint8"`` (the module doc's 8-bit frames instead).
    ``return_tensors="pt"`` gives torch tensors (zero copy).

    ``into(nbytes)`` may return fnav output memory of at least ``nbytes`` to write into (a
    shared slot's lease; ``None``: reused private memory). Unreadable bytes raise
    :class:`fnav_data.ImageError` whose ``image`` is the image's position in ``images``.
    """
    if return_tensors not in ("np", "pt"):
        raise OptionError.invalid("return_tensors", f"'np' or 'pt', not {return_tensors!r}")
    frames = dtype == "uint8"
    if dtype == "bfloat16" and return_tensors != "pt":
        raise OptionError.invalid("dtype", "'bfloat16' needs return_tensors='pt' (numpy has no bfloat16)")
    images = list(images)
    plan = _core.ImagePlan(
        images,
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
        dtype=dtype,
    )
    memory = into(plan.nbytes) if into is not None else None
    if memory is None:
        memory = _core.output_buffer(plan.nbytes)
    plan.fill(images, memory)  # before any view of the memory exists
    view = memoryview(memory)
    grid = np.frombuffer(plan.image_grid_thw, dtype=np.int64).reshape(-1, 3).copy()
    columns = len(_core.FRAME_GEOMETRY_COLUMNS)
    geometry = np.frombuffer(plan.frame_geometry, dtype=np.int64).reshape(-1, columns).copy()
    vggt_shape = np.array(plan.images_vggt_shape, dtype=np.int64)
    if return_tensors == "pt":
        import torch

        tdtype = {"float32": torch.float32, "bfloat16": torch.bfloat16, "uint8": torch.uint8}[dtype]

        def wrap(at: int, nbytes: int, shape: Sequence[int]) -> Any:
            return _tensor(view[at:at + nbytes], tdtype, shape)

        grid, geometry, vggt_shape = torch.from_numpy(grid), torch.from_numpy(geometry), torch.from_numpy(vggt_shape)
    else:
        npdtype = np.uint8 if frames else np.float32

        def wrap(at: int, nbytes: int, shape: Sequence[int]) -> Any:
            return np.frombuffer(view[at:at + nbytes], dtype=npdtype).reshape(shape)
    out: dict[str, Any] = {}
    if frames:
        out["frames"] = wrap(0, plan.pixel_values_nbytes, (plan.pixel_values_nbytes,))
        out["frame_geometry"] = geometry
    elif qwen:
        out["pixel_values"] = wrap(0, plan.pixel_values_nbytes, plan.pixel_values_shape)
    if qwen:
        out["image_grid_thw"] = grid
    if vggt:
        if frames:
            out["images_vggt_shape"] = vggt_shape
        else:
            out["images_vggt"] = wrap(plan.images_vggt_at, plan.images_vggt_nbytes, tuple(plan.images_vggt_shape))
    return out


def _tensor(buffer: Any, dtype: Any, shape: Sequence[int]) -> Any:
    """A torch tensor over a byte buffer (zero copy; the tensor keeps the buffer alive)."""
    import math

    import torch

    n = math.prod(shape)
    if n == 0:
        return torch.empty(tuple(shape), dtype=dtype)
    return torch.frombuffer(buffer, dtype=dtype, count=n).view(tuple(shape))


def smart_resize(
    height: int,
    width: int,
    factor: int = _core.PATCH_SIZE * _core.MERGE_SIZE,
    min_pixels: int = QWEN3_VL_MIN_PIXELS,
    max_pixels: int = QWEN3_VL_MAX_PIXELS,
) -> tuple[int, int]:
    """transformers' ``smart_resize``: the (height, width) the Qwen processor resizes to."""
    return _core.smart_resize(height, width, factor, min_pixels, max_pixels)


def vggt_geometry(height: int, width: int, vggt_width: int = _core.VGGT_WIDTH) -> tuple[int, int, int, int]:
    """The released VGGT "crop" geometry of a ``height`` x ``width`` frame: ``(resized height,
    resized width, crop top, cropped height)``; the spatial encoder sees the cropped
    ``cropped height`` x ``resized width`` image."""
    return _core.vggt_geometry(height, width, vggt_width)


def check_image(image: bytes) -> tuple[str, int, int]:
    """``(format, width, height)`` of one JPEG/PNG from its header, checked as the build checks
    frames (magic bytes, end marker, header size bounds); raises :class:`fnav_data.ImageError`."""
    return _core.check_image(image)


def decode_rgb(image: bytes) -> np.ndarray:
    """Decodes one JPEG/PNG to ``uint8 [H, W, 3]`` (transparency over white, grey to RGB)."""
    data, height, width = _core.decode_rgb(image)
    return np.frombuffer(data, dtype=np.uint8).reshape(height, width, 3)
