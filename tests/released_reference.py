"""The released FutureNav data path's VGGT image preprocessing, the one copy that tests and
benches compare the native path with (``tests/test_pixels.py``, ``bench/bench_pixels.py``,
``bench/bench_loader.py``).

It is VGGT's ``load_and_preprocess_images(mode="crop")`` as FutureNav's ``data_qwen*.py`` and its
evaluation agent call it with width 644: transparency onto white, RGB, width -> 644 and height ->
``round(h * 644 / w / 14) * 14`` with Pillow's bicubic, ``[0, 1]`` floats, a centred crop of the
height to at most 644.
"""

from __future__ import annotations

import io
import os

import numpy as np
import torch
from PIL import Image

from fnav_data._core import VGGT_WIDTH  # FutureNav's VGGT input width, 644


def released_vggt_image(image, width: int = VGGT_WIDTH) -> torch.Tensor:
    """``[3, H, W]`` float32 for one image: encoded bytes, a path or a PIL image."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        image = Image.open(io.BytesIO(bytes(image)))
    elif isinstance(image, (str, os.PathLike)):
        image = Image.open(image)
    if image.mode == "RGBA":
        background = Image.new("RGBA", image.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, image)
    image = image.convert("RGB")
    w, h = image.size
    new_h = round(h * (width / w) / 14) * 14
    image = image.resize((width, new_h), Image.Resampling.BICUBIC)
    tensor = torch.from_numpy(np.array(image)).permute(2, 0, 1).float().div(255)  # TF.ToTensor
    if new_h > width:
        start = (new_h - width) // 2
        tensor = tensor[:, start : start + width, :]
    return tensor


def released_load_and_preprocess_images(images, width: int = VGGT_WIDTH) -> torch.Tensor:
    """``[n, 3, H, W]``: the images of one call (all of one size, as the released loader's)."""
    return torch.stack([released_vggt_image(image, width) for image in images])
