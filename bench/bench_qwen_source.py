"""The native image path per batch with ``qwen_source="frame"`` (the default) against ``"vggt"``
(the released FutureNav path: the Qwen pixels resampled in float from the VGGT image).

Batches of 4 samples × 9 frames (640×480 q90 JPEG), both sources alternated in one process,
median of ``--repeat`` timed rounds, one thread (as one loader worker does). Prints ms per batch,
samples/s and the vggt/frame ratio (the loader issue's target is ≥ 0.8 in samples/s).

    python bench/bench_qwen_source.py [--repeat 7]
"""

from __future__ import annotations

import argparse
import io
import statistics
import time

import numpy as np
from PIL import Image

from fnav_data.pixels import process_images

FRAMES_PER_SAMPLE, BATCH = 9, 4


def camera_jpegs(count: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        ramp = np.linspace(20, 230, 640)[None, :, None] * rng.uniform(0.3, 1.0, (1, 1, 3))
        rgb = np.clip(ramp + rng.normal(0, 25, (480, 640, 3)), 0, 255).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, "JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    frames = camera_jpegs(FRAMES_PER_SAMPLE * BATCH)
    times: dict[str, list[float]] = {"frame": [], "vggt": []}
    for source in times:  # warm-up: thread-local buffers, page cache
        process_images(frames, qwen_source=source, vggt=True)
    for _ in range(args.repeat):
        for source, seen in times.items():
            start = time.perf_counter()
            process_images(frames, qwen_source=source, vggt=True)
            seen.append(time.perf_counter() - start)
    median = {k: statistics.median(v) for k, v in times.items()}
    print(f"| qwen_source | ms per batch of {BATCH}×{FRAMES_PER_SAMPLE} | samples/s | vs frame |")
    print("|---|---:|---:|---:|")
    for source, t in median.items():
        print(f"| {source} | {t * 1000:.1f} | {BATCH / t:.2f} | {median['frame'] / t:.2f} |")


if __name__ == "__main__":
    main()
