"""JPEG decode: zune-jpeg (the core's decoder) against libjpeg-turbo (the build Pillow's PyPI wheel
bundles, with its SIMD), on the same frames, one thread, in one process, alternated.

    python bench/bench_jpeg.py [--repeat 9] [--frames 36]

Rows per JPEG kind (640x480 synthetic scenes, as the loader bench's): 4:2:0 at quality 90 (what
Pillow and most recorders write), 4:4:4 at quality 95, progressive 4:2:0 at 90.

- ``zune-jpeg``: ``process_images(frames, qwen=False, vggt=False, dtype="uint8")``, the decode alone
  into reused output memory (what a uint8 batch's workers do);
- ``libjpeg-turbo``: Pillow ``Image.open(BytesIO(b)).load()`` per frame (decoded into Pillow's
  own buffer, nothing converted).

Medians of ``--repeat`` rounds; the ratio is libjpeg-turbo's time over zune-jpeg's (above 1: zune is
faster). Building libjpeg-turbo from source for the core would need cmake and nasm, which a fresh
machine here does not have; Pillow's wheel gives the same library's speed without that.
"""

from __future__ import annotations

import argparse
import io
import statistics
import time

import numpy as np
from PIL import Image, features

from fnav_data.pixels import process_images


def scene(seed: int, size=(640, 480)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 / w, y * 255 / h, ((x // 16 + y // 16) % 2) * 200.0], -1)
    img += rng.normal(0, 12, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


KINDS = {
    "4:2:0 q90": dict(quality=90, subsampling=2),
    "4:4:4 q95": dict(quality=95, subsampling=0),
    "progressive 4:2:0 q90": dict(quality=90, subsampling=2, progressive=True),
}


def encode(img: np.ndarray, options: dict) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "JPEG", **options)
    return buf.getvalue()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=9)
    p.add_argument("--frames", type=int, default=36)
    a = p.parse_args()
    images = [scene(i) for i in range(a.frames)]
    print(f"{a.frames} x 640x480 frames, one thread, median of {a.repeat}; "
          f"Pillow {Image.__version__}, libjpeg-turbo {features.version('libjpeg_turbo')}\n")
    print("| JPEG | KB / frame | zune-jpeg ms / frame | libjpeg-turbo ms / frame | libjpeg-turbo / zune |")
    print("|---|---:|---:|---:|---:|")
    for kind, options in KINDS.items():
        frames = [encode(img, options) for img in images]

        def zune(frames=frames):
            process_images(frames, qwen=False, vggt=False, dtype="uint8")

        def turbo(frames=frames):
            for b in frames:
                Image.open(io.BytesIO(b)).load()

        times = {"zune": [], "turbo": []}
        zune(), turbo()
        for _ in range(a.repeat):
            for name, fn in (("zune", zune), ("turbo", turbo)):
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
        z, t = (statistics.median(times[k]) / a.frames * 1e3 for k in ("zune", "turbo"))
        kb = sum(map(len, frames)) / len(frames) / 1024
        print(f"| {kind} | {kb:.0f} | {z:.2f} | {t:.2f} | {t / z:.2f} |")


if __name__ == "__main__":
    main()
