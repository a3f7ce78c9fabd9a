"""What the sampler's locality mode (``ElasticSampler(block_size=B)``) buys when reading frames.

Builds (once, cached under ``--work``) a dataset from synthetic 640x480 q90 JPEG VLN-CE episodes,
then for each block size reads the frames of the first ``--samples`` samples of an epoch's order
(``fnav_data.open_dataset(path).sample(i)``, which returns the sample's history + current frame
bytes), in batches of ``--batch``:

- cold: the dataset's files are evicted from the page cache first (``posix_fadvise DONTNEED``,
  no root needed; the dataset is reopened after eviction), so every new page is a disk read;
- warm: the same samples again, all pages cached;
- regions/batch: distinct 4 MiB regions of shard bytes a batch touches (a frame's offset is
  estimated from its id: frames are stored in id order, at the dataset's mean frame size), a
  disk-independent proxy for the I/O a batch costs;
- frames/batch: distinct frames a batch reads (consecutive steps share history frames).

    python bench/bench_sampler.py [--episodes 400] [--samples 1024] [--batch 32]
        [--blocks 1,4,16,64] [--world 1] [--work DIR] [--json out.json]

``--world W`` reads rank 0's share of a W-rank run (rank 0 takes every W-th global position).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import fnav_data
from fnav_data import conventions, synthetic
from fnav_data.loader import ElasticSampler

REGION = 4 << 20


def build_dataset(work: Path, episodes: int) -> Path:
    out = work / f"ds-{episodes}"
    if (out / "manifest.json").exists():
        return out
    src = synthetic.write_vlnce(work / f"src-{episodes}", n_episodes=episodes, size=(640, 480), seed=0,
                                episode_len=(20, 60), pool_size=64)
    spec = conventions.source_spec("vlnce", src.episodes_path, gt=src.gt_path, frames=src.frames_root)
    fnav_data.build_shards([spec], out, workers=2)
    return out


def dataset_files(path: Path) -> list[Path]:
    return [p for p in path.rglob("*") if p.is_file()]


def evict(path: Path) -> bool:
    ok = True
    for p in dataset_files(path):
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        except OSError:
            ok = False
        finally:
            os.close(fd)
    return ok


def read_batches(ds, batches) -> tuple[float, int]:
    t0 = time.perf_counter()
    nbytes = 0
    for batch in batches:
        for i in batch:
            nbytes += sum(len(f) for f in ds.sample(i)["frames"])
    return time.perf_counter() - t0, nbytes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--blocks", default="1,4,16,64")
    ap.add_argument("--world", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "fnav-bench-sampler")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()

    args.work.mkdir(parents=True, exist_ok=True)
    path = build_dataset(args.work, args.episodes)
    ds = fnav_data.open_dataset(path)
    shard_bytes = sum(p.stat().st_size for p in (path).rglob("*.mcap"))
    mean_frame = shard_bytes / max(1, ds.num_frames)
    print(f"dataset {path}: {len(ds)} samples, {ds.num_frames} frames, {shard_bytes / 2**20:.0f} MiB "
          f"of shards (~{mean_frame / 1024:.0f} KiB/frame); reading {args.samples} samples of rank 0 "
          f"of {args.world}, batches of {args.batch}")

    rows = []
    for block in [int(b) for b in args.blocks.split(",")]:
        s = ElasticSampler(len(ds), seed=args.seed, num_replicas=args.world, rank=0, block_size=block)
        s.set_epoch(1)
        order = s.local_indices(0, min(args.samples, len(s)))
        batches = [order[i:i + args.batch] for i in range(0, len(order), args.batch)]
        regions, frames = [], []
        for batch in batches:
            ids = {f for i in batch for f in ds.sample(i, frames=False)["frame_ids"]}
            frames.append(len(ids))
            regions.append(len({int(f * mean_frame) // REGION for f in ids}))
        cold_ok = evict(path)
        cold_ds = fnav_data.open_dataset(path)
        cold, nbytes = read_batches(cold_ds, batches)
        warm = min(read_batches(cold_ds, batches)[0] for _ in range(2))
        del cold_ds
        rows.append(dict(block_size=block, samples=len(order), cold_s=cold, warm_s=warm,
                         cold_samples_per_s=len(order) / cold, warm_samples_per_s=len(order) / warm,
                         mib=nbytes / 2**20, regions_per_batch=statistics.mean(regions),
                         frames_per_batch=statistics.mean(frames), evicted=cold_ok))

    print()
    print(f"{'block':>6} {'cold s':>8} {'cold smp/s':>11} {'warm s':>8} {'warm smp/s':>11} "
          f"{'MiB read':>9} {'4MiB regions/batch':>19} {'frames/batch':>13}")
    for r in rows:
        print(f"{r['block_size']:>6} {r['cold_s']:>8.3f} {r['cold_samples_per_s']:>11.0f} {r['warm_s']:>8.3f} "
              f"{r['warm_samples_per_s']:>11.0f} {r['mib']:>9.0f} {r['regions_per_batch']:>19.1f} "
              f"{r['frames_per_batch']:>13.1f}")
    if not all(r["evicted"] for r in rows):
        print("note: posix_fadvise failed on some files; 'cold' may be partly warm")
    if args.json:
        args.json.write_text(json.dumps(dict(dataset=str(path), samples=len(ds), frames=ds.num_frames,
                                             shard_mib=shard_bytes / 2**20, world=args.world, rows=rows),
                                        indent=1))


if __name__ == "__main__":
    main()
