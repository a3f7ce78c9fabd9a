"""How far the old target preprocessing was from the loader's pixels: Pillow decode + torch bicubic
(``fnav_train.model.spatial.preprocess_frames_644``, what ``encode-features --encoder vggt`` used to
run) against the native image path (``fnav_data.pixels.process_images(..., vggt=True)``, the
loader's ``images_vggt``, which ``encode-features`` now feeds the VGGT encoder), per frame size.

    python bench/bench_target_pixels.py [--frames 8]

Reported in 8-bit levels (x 255): mean and max absolute difference over all values. For JPEG part
of it is decoder rounding (zune-jpeg vs Pillow's libjpeg-turbo), shown beside it.
"""

from __future__ import annotations

import argparse
import io

import numpy as np
import torch
from PIL import Image

from fnav_data.pixels import decode_rgb, process_images
from fnav_train.model.spatial.preprocess import preprocess_frames_644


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
            old = preprocess_frames_644(torch.from_numpy(pil))
            assert old.shape == native.shape, (old.shape, native.shape)
            diff = (old - native).abs() * 255
            decoders = np.abs(np.stack([decode_rgb(e) for e in encoded]).astype(int) - pil.astype(int))
            print(f"| {a.frames} x {width}x{height} {fmt} | {diff.mean():.3f} | {diff.max():.1f} | "
                  f"{decoders.mean():.3f} / {decoders.max()} |")


if __name__ == "__main__":
    main()
