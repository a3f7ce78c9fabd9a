"""Images/s of the native batch path (`fnav_data.pixels.process_images`) against transformers'
Qwen3-VL image processor and the released VGGT preprocessing, on the same 9 encoded 640x480 q90
JPEGs (one FutureNav sample's frames), in one process, single-threaded unless said.

    python bench/bench_pixels.py [--repeat 15] [--json out.json]

Rows (median seconds per batch of 9 over --repeat runs, after one warm-up):
- decode only, Pillow / ours: the decode-only ceiling of each decoder;
- transformers Qwen3-VL processor: PIL open + convert("RGB") + Qwen2VLImageProcessorPil per
  frame (torchvision is not installed here, so the PIL backend is what transformers runs);
- released VGGT preprocessing: PIL open + 644-wide bicubic resize + ToTensor + crop per frame;
- released per-frame path: both of the above per frame (what FutureNav's loader does, without
  its deep copies of the processor);
- ours: Qwen only, VGGT only, both; threads=1 and threads=2. Output memory is reused from the
  batch dropped just before (what a loader does); "fresh output memory" keeps the last batches
  alive so every call maps new pages (~95 MB: page faults cost about as much as decoding).
The last column is the fraction of our decode-only ceiling (1 thread).
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

from fnav_data.pixels import decode_rgb, process_images

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from released_reference import released_vggt_image  # noqa: E402

N_FRAMES = 9


def frames() -> list[bytes]:
    out = []
    for seed in range(N_FRAMES):
        rng = np.random.default_rng(seed)
        y, x = np.mgrid[0:480, 0:640]
        img = np.stack([x * 255 / 640, y * 255 / 480, ((x + y + seed * 7) % 64) * 4], -1)
        img = img + rng.normal(0, 12, (480, 640, 3))
        buf = io.BytesIO()
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, "JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def timed(fn, repeat: int) -> float:
    fn()
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeat", type=int, default=15)
    p.add_argument("--json")
    a = p.parse_args()
    torch.set_num_threads(1)
    batch = frames()
    proc = Qwen2VLImageProcessorPil(
        patch_size=16, temporal_patch_size=2, merge_size=2, image_mean=[0.5] * 3, image_std=[0.5] * 3,
        min_pixels=65_536, max_pixels=16_777_216,
    )

    def hf_qwen():
        for b in batch:
            proc(Image.open(io.BytesIO(b)).convert("RGB"), return_tensors="pt")

    def vggt_ref():
        for b in batch:
            released_vggt_image(b)

    def released_both():
        for b in batch:
            proc(Image.open(io.BytesIO(b)).convert("RGB"), return_tensors="pt")
            released_vggt_image(b)

    rows = [
        ("decode only, Pillow", lambda: [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in batch], None),
        ("decode only, ours (zune-jpeg)", lambda: [decode_rgb(b) for b in batch], None),
        ("transformers Qwen3-VL processor", hf_qwen, None),
        ("released VGGT preprocessing", vggt_ref, None),
        ("released per-frame path (both)", released_both, None),
        ("ours: Qwen only, 1 thread", lambda: process_images(batch, vggt=False), "transformers Qwen3-VL processor"),
        ("ours: VGGT only, 1 thread", lambda: process_images(batch, qwen=False), "released VGGT preprocessing"),
        ("ours: both, 1 thread", lambda: process_images(batch), "released per-frame path (both)"),
        ("ours: both, 1 thread, fresh output memory", lambda: alive.append(process_images(batch)) or alive.pop(0),
         "released per-frame path (both)"),
        ("ours: both, 2 threads", lambda: process_images(batch, threads=2), "released per-frame path (both)"),
    ]
    alive = [None] * 6
    results = {}
    for name, fn, _ in rows:
        results[name] = timed(fn, a.repeat)
    print(f"{N_FRAMES} x 640x480 q90 JPEG, median of {a.repeat}; torch threads 1\n")
    ceiling = results["decode only, ours (zune-jpeg)"]
    print(f"| {'path':<42} | {'ms / batch':>10} | {'images/s':>9} | {'vs baseline':>11} | {'of decode ceiling':>17} |")
    print(f"|{'-' * 44}|{'-' * 12}|{'-' * 11}|{'-' * 13}|{'-' * 19}|")
    for name, _, base in rows:
        s = results[name]
        ratio = f"{results[base] / s:.1f}x" if base else ""
        frac = f"{ceiling / s:.2f}" if name.startswith("ours") else ""
        print(f"| {name:<42} | {s * 1e3:>10.1f} | {N_FRAMES / s:>9.0f} | {ratio:>11} | {frac:>17} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"seconds_per_batch": results, "frames": N_FRAMES, "repeat": a.repeat}, f, indent=2)


if __name__ == "__main__":
    main()
