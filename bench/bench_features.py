"""Feature-target cache vs the released approach (one in-memory dict of tensors, torch.load).

Measures, in one run:
  * open time, RSS added per DataLoader worker, and random batches of 64 targets per second,
    for our mapped cache at full R2R+RxR scale (2.43M x 2048 float16; a sparse file, written
    through the real FeatureWriter) and for the released dict approach (at a smaller size that
    fits this machine, scaled linearly to 2.43M and marked as such);
  * encode-features throughput with the built-in encoder on 640x480 JPEGs, and where the time
    goes (decode, encoder, pooling + write).

    python bench/bench_features.py [--frames 2430000] [--dict-frames 100000] [--workers 2]
"""

from __future__ import annotations

import argparse
import gc
import io
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import fnav_data
from fnav_data import _core, conventions, synthetic
from fnav_data.features import encode_features, encoders

DIM = 2048
BATCH = 64


def fake_dataset(root: str, frames: int) -> str:
    """A dataset directory whose manifest says `frames` frames (the cache needs only that)."""
    src = synthetic.write_streamvln(os.path.join(root, "src"), n_videos=1, instructions_per_video=1,
                                    size=(32, 24), episode_len=(3, 3))
    out = os.path.join(root, "ds")
    fnav_data.build_shards([f"streamvln:{src.dataset_root}"], out)
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    manifest["counts"]["frames"] = frames
    json.dump(manifest, open(os.path.join(out, "manifest.json"), "w"))
    return out


def make_sparse_cache(dataset: str, frames: int) -> None:
    spec = {"encoder": "bench", "layer": "", "input": {}, "pooling": "mean", "dim": DIM}
    writer = _core.FeatureWriter(dataset, "bench", json.dumps(spec), block_frames=frames)
    del writer
    # Mark every frame valid (bench only: the rows stay sparse zeros, read through the page cache),
    # with the checksum of a zero row (the core's record checksum).
    cache = os.path.join(dataset, "features", "bench")
    checks = np.load(os.path.join(cache, "checks.npy"), mmap_mode="r+")
    checks[:] = _core.record_checksum(bytes(DIM * 2))
    checks.flush()
    valid = np.load(os.path.join(cache, "valid.npy"), mmap_mode="r+")
    valid[:] = 1
    valid.flush()


CHILD = r"""
import json, os, sys, time
import numpy as np
def rss(kind):
    for line in open("/proc/self/status"):
        if line.startswith(kind + ":"):
            return int(line.split()[1])
mode, path, frames, batches = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
import torch
from fnav_data.features import open_features
base_rss, base_anon = rss("VmRSS"), rss("RssAnon")
t0 = time.perf_counter()
if mode == "ours":
    cache = open_features(path, "bench")
    gather = lambda ids: torch.from_numpy(cache.gather(ids)[0])  # each row checked
else:
    table = torch.load(path)
    keys = list(table)
    gather = lambda ids: torch.stack([table[keys[i]] for i in ids])
open_s = time.perf_counter() - t0
open_anon = (rss("RssAnon") - base_anon) / 1024
ids = np.random.default_rng(0).integers(0, frames, size=(batches, 64))
for row in ids[:200]:  # warm
    gather(row.tolist())
anon_before = rss("RssAnon")
t0 = time.perf_counter()
for row in ids:
    gather(row.tolist())
rate = batches / (time.perf_counter() - t0)
print(json.dumps({"open_s": open_s, "batches_per_s": rate, "open_anon_mib": open_anon,
                  "file_rss_mib": rss("RssFile") / 1024,
                  "anon_added_mib": open_anon + (rss("RssAnon") - anon_before) / 1024}))
"""


def run_child(mode, path, frames, batches):
    out = subprocess.run([sys.executable, "-c", CHILD, mode, path, str(frames), str(batches)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def median_of(results, key):
    return statistics.median(r[key] for r in results)


def bench_store(args, work):
    dataset = fake_dataset(os.path.join(work, "store"), args.frames)
    make_sparse_cache(dataset, args.frames)
    ours = [run_child("ours", dataset, args.frames, args.batches) for _ in range(args.repeat)]

    import torch

    path = os.path.join(work, "released.pt")
    table = {f"{i // 50}/{i % 50:03d}.jpg": torch.zeros(DIM, dtype=torch.float16) for i in range(args.dict_frames)}
    torch.save(table, path)
    del table
    gc.collect()
    released = [run_child("released", path, args.dict_frames, args.batches) for _ in range(args.repeat)]
    scale = args.frames / args.dict_frames
    print(f"\n### target store: {args.frames:,} x {DIM} float16, random batches of {BATCH}, median of {args.repeat}\n")
    print("| loader | frames | open | private RSS added per worker (open + batches) | batches/s (hot) |")
    print("|---|---:|---:|---:|---:|")
    print(f"| fnav mapped cache | {args.frames:,} | {1e3 * median_of(ours, 'open_s'):.2f} ms | "
          f"{median_of(ours, 'anon_added_mib'):.1f} MiB | {median_of(ours, 'batches_per_s'):,.0f} |")
    print(f"| released dict + torch.load | {args.dict_frames:,} (measured) | {median_of(released, 'open_s'):.2f} s | "
          f"{median_of(released, 'anon_added_mib'):.0f} MiB | {median_of(released, 'batches_per_s'):,.0f} |")
    print(f"| released dict, scaled x{scale:.1f} | {args.frames:,} (linear) | "
          f"{scale * median_of(released, 'open_s'):.0f} s | "
          f"{scale * median_of(released, 'anon_added_mib') / 1024:.1f} GiB | — |")
    print(f"\nThe mapped cache's pages are file-backed page cache, shared by every worker and reclaimable: "
          f"after {args.batches:,} random batches a worker maps {median_of(ours, 'file_rss_mib'):,.0f} MiB of it "
          "(counted in VmRSS, not private).")
    print(f"\nper {args.workers} DataLoader workers the released approach holds {args.workers}x that dict; "
          "the mapped cache shares one page cache across workers.")


def bench_encode(args, work):
    src = synthetic.write_vlnce(os.path.join(work, "enc-src"), n_episodes=args.encode_episodes, size=(640, 480),
                                seed=1, episode_len=(40, 60))
    out = os.path.join(work, "enc-ds")
    spec = conventions.source_spec("vlnce", src.episodes_path, gt=src.gt_path, frames=src.frames_root)
    fnav_data.build_shards([spec], out)
    ds = fnav_data.open_dataset(out)
    n = ds.num_frames
    enc = encoders.RandomPatchProjection()
    from PIL import Image

    t0 = time.perf_counter()
    decoded = [np.asarray(Image.open(io.BytesIO(ds.frame(i))).convert("RGB").resize(enc.input_size, Image.BILINEAR))
               for i in range(n)]
    decode_s = time.perf_counter() - t0
    frames = np.stack(decoded)
    t0 = time.perf_counter()
    patches = [enc(frames[i:i + 64]) for i in range(0, n, 64)]
    encoder_s = time.perf_counter() - t0
    spec = {"encoder": "stage", "layer": "", "input": {}, "pooling": "mean", "dim": DIM}
    writer = _core.FeatureWriter(out, "stage", json.dumps(spec), block_frames=4096)
    t0 = time.perf_counter()
    for k, p in enumerate(patches):
        writer.write_patches(k * 64, np.ascontiguousarray(p), p.shape[0], p.shape[1])
    for b in range(-(-n // 4096)):
        writer.commit_block(b)
    writer.finish()
    pool_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    encode_features(out, enc, name="full")
    total_s = time.perf_counter() - t0
    print(f"\n### encode-features, built-in random-projection encoder, {n:,} 640x480 JPEG frames\n")
    print("| stage | seconds | frames/s | share of the stages |")
    print("|---|---:|---:|---:|")
    stages = [("decode + resize (Pillow, 1 thread)", decode_s), ("encoder (numpy matmul)", encoder_s),
              ("pool + float16 + write + fsync (core)", pool_s)]
    whole = sum(s for _, s in stages)
    for name, s in stages:
        print(f"| {name} | {s:.2f} | {n / s:,.0f} | {100 * s / whole:.0f}% |")
    print(f"| **encode-features end to end** (decode overlapped with encoding) | {total_s:.2f} | "
          f"{n / total_s:,.0f} | — |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=2_430_000)
    p.add_argument("--dict-frames", type=int, default=100_000)
    p.add_argument("--batches", type=int, default=20_000)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--encode-episodes", type=int, default=40)
    p.add_argument("--work", default=None)
    a = p.parse_args()
    work = a.work or tempfile.mkdtemp(prefix="fnav-bench-features-")
    try:
        bench_store(a, work)
        bench_encode(a, work)
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
