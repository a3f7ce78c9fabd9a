"""How far the old target preprocessing was from the loader's pixels: Pillow decode + torch bicubic
(:func:`old_torch_bicubic`, what ``encode-features --encoder vggt`` used to run; kept here, the
product has only the native path) against the native image path
(``fnav_data.pixels.process_images(..., vggt=True)``, the loader's ``images_vggt``, which
``encode-features`` now feeds the VGGT encoder), per frame size.

    python bench/bench_target_pixels.py [--frames 8]

Reported in 8-bit levels (x 255): mean and max absolute difference over all values. For JPEG part
of it is decoder rounding (zune-jpeg vs Pillow's libjpeg-turbo), shown beside it.
"""

from __future__ import annotations

import argparse
import io

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from fnav_data.pixels import decode_rgb, process_images, vggt_geometry


def frames(width: int, height: int, n: int, fmt: str) -> list[bytes]:
    """Natural-ish test images: smooth gradients plus texture, so resampling has work to do."""
    rng = np.random.default_rng(width * height)
    y, x = np.mgrid[0:height, 0:width]
    out = []
    for k in range(n):
        base = np.stack([(x * (k + 1)) % 256, (y * 3 + k * 40) % 256, ((x + y) // 2) % 256], axis=-1)
        noise = rng.integers(-30, 30, size=(height, width, 3))
        rgb = np.clip(base + noise, 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, fmt, **({"quality": 90} if fmt == "JPEG" else {}))
        out.append(buf.getvalue())
    return out


def old_torch_bicubic(frames: np.ndarray) -> torch.Tensor:
    """The old path: uint8 ``[N, H, W, 3]`` (Pillow-decoded) to float ``[N, 3, H', 644]`` by torch's
    bicubic resize to the core's VGGT geometry, clamped to [0, 1], then its centre crop."""
    resized_height, resized_width, top, cropped_height = vggt_geometry(*frames.shape[1:3])
    scaled = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
    resized = F.interpolate(scaled, size=(resized_height, resized_width), mode="bicubic", align_corners=False)
    return resized.clamp(0.0, 1.0)[:, :, top : top + cropped_height]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=8)
    a = p.parse_args()
    print("\n### VGGT target input: old torch-bicubic path vs the loader's native path (8-bit levels)\n")
    print("| frames | old vs native: mean | max | of which decoders (zune-jpeg vs Pillow): mean / max |")
    print("|---|---:|---:|---:|")
    for width, height in ((640, 480), (1280, 720)):
        for fmt in ("PNG", "JPEG"):
            encoded = frames(width, height, a.frames, fmt)
            native = process_images(encoded, qwen=False, vggt=True, return_tensors="pt")["images_vggt"]
            pil = np.stack([np.asarray(Image.open(io.BytesIO(e)).convert("RGB")) for e in encoded])
            old = old_torch_bicubic(pil)
            assert old.shape == native.shape, (old.shape, native.shape)
            diff = (old - native).abs() * 255
            decoders = np.abs(np.stack([decode_rgb(e) for e in encoded]).astype(int) - pil.astype(int))
            print(f"| {a.frames} x {width}x{height} {fmt} | {diff.mean():.3f} | {diff.max():.1f} | "
                  f"{decoders.mean():.3f} / {decoders.max()} |")


if __name__ == "__main__":
    main()
