"""What verified reads cost: this checkout against a baseline build without checksums, run side by
side (alternating, each measurement in a fresh process), on the two paths a training run uses.

    python bench/bench_verified_reads.py --baseline /tmp/fnav-base/python [--repeat 5]

``--baseline`` is a ``PYTHONPATH`` entry holding another build's ``fnav_data`` package with its
compiled ``_core`` (e.g. a ``git worktree`` of an earlier commit, with the ``_core.abi3.so`` of
``maturin build --release`` copied into its ``python/fnav_data/``). Each build writes its own
datasets from the same generated sources (the formats differ).

- gather (`--paired`: both builds in one process, the same batches alternating batch by batch,
  each over its own mapping: robust to the drifting noise of a shared machine): random batches of
  64 rows from a 2.43M x 2048 float16 feature cache (a sparse file, every row valid), as
  ``FutureNavDataset`` reads next-frame targets. "first touch": a fresh process (a fresh mapping
  of each build's cache), so most rows are mapped into it as they are read (page faults dominate, as in the
  first epoch); "every row mapped": a 200k-row cache (800 MB, far larger than the CPU caches)
  read once whole before the timed batches, as in later epochs of a long run.
- loader: ``FutureNavDataset`` + ``make_dataloader`` (batch 4, 9 frames of 640x480 JPEG per
  sample, a 2048-d cache) at 0 and 2 DataLoader workers, samples/s after a warm-up; and the reads
  alone (what verification touches: each sample's index entry, record and frames, and its
  next-frame target row), in microseconds per batch of 4, beside the whole batch's time.

Reported: the median of ``--repeat`` runs per build and the ratio; the verified-read overhead is
``baseline / ours - 1`` of the time per batch.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))

PREPARE = r"""
import json, os, sys
import numpy as np
import fnav_data
from fnav_data import _core, conventions, synthetic
from fnav_data.features import encode_features, encoders
work, frames, hot_frames, src_root = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
DIM = 2048
small = synthetic.write_streamvln(os.path.join(work, "tiny-src"), n_videos=1, instructions_per_video=1,
                                  size=(32, 24), episode_len=(3, 3))
# gather: datasets whose manifest claims `n` frames, each with a sparse cache of that size.
for name, n in (("store", frames), ("store-hot", hot_frames)):
    store = os.path.join(work, name)
    fnav_data.build_shards([f"streamvln:{small.dataset_root}"], store, overwrite=True)
    manifest = json.load(open(os.path.join(store, "manifest.json")))
    manifest["counts"]["frames"] = n
    json.dump(manifest, open(os.path.join(store, "manifest.json"), "w"))
    spec = {"encoder": "bench", "layer": "", "input": {}, "pooling": "mean", "dim": DIM}
    writer = _core.FeatureWriter(store, "bench", json.dumps(spec), block_frames=n, overwrite=True)
    del writer
    cache = os.path.join(store, "features", "bench")
    if os.path.exists(os.path.join(cache, "checks.npy")):  # rows stay zeros: the checksum of a zero row
        checks = np.load(os.path.join(cache, "checks.npy"), mmap_mode="r+")
        checks[:] = _core.record_checksum(bytes(DIM * 2))
        checks.flush()
    valid = np.load(os.path.join(cache, "valid.npy"), mmap_mode="r+")
    valid[:] = 1
    valid.flush()
# loader: the generated VLN-CE slice, built by this build, with a 2048-d cache.
fx = json.load(open(os.path.join(src_root, "fixture.json")))
loader_ds = os.path.join(work, "loader")
fnav_data.build_shards([conventions.source_spec("vlnce", fx["episodes"], gt=fx["gt"], frames=fx["frames"])], loader_ds,
                       overwrite=True)
encode_features(loader_ds, encoders.RandomPatchProjection(dim=DIM), name="targets", overwrite=True)
print("ok")
"""

GATHER = r"""
import json, sys, time
import numpy as np
from fnav_data.features import open_features
path, frames, batches, touch_all = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
cache = open_features(path, "bench")
ids = np.random.default_rng(0).integers(0, frames, size=(batches, 64))
for row in ids[:500]:
    cache.gather(row.tolist())
if touch_all:  # map every row into this process first
    for start in range(0, frames, 4096):
        cache.gather(list(range(start, min(start + 4096, frames))))
t0 = time.perf_counter()
for row in ids:
    cache.gather(row.tolist())
print(json.dumps({"batches_per_s": batches / (time.perf_counter() - t0)}))
"""

# Both builds in one process (the baseline's extension imported as `fnav_base._core`), each over
# its own mapping of its own cache, the same random batches, alternating which goes first: noise
# that drifts (other processes, frequency) hits both sides of each pair alike.
PAIRED_GATHER = r"""
import json, os, shutil, sys, tempfile, time
import numpy as np
baseline, ours_store, base_store = sys.argv[1], sys.argv[2], sys.argv[3]
frames, batches, touch_all = int(sys.argv[4]), int(sys.argv[5]), sys.argv[6] == "1"
pkg = tempfile.mkdtemp()
os.makedirs(os.path.join(pkg, "fnav_base"))
open(os.path.join(pkg, "fnav_base", "__init__.py"), "w").close()
shutil.copy(os.path.join(baseline, "fnav_data", "_core.abi3.so"), os.path.join(pkg, "fnav_base"))
sys.path.insert(0, pkg)
import fnav_base._core as base_core
from fnav_data import _core as ours_core
stores = {"ours": ours_core.FeatureStore(ours_store, "bench"), "baseline": base_core.FeatureStore(base_store, "bench")}
ids = np.random.default_rng(0).integers(0, frames, size=(batches + 500, 64)).tolist()
for store in stores.values():
    for row in ids[:500]:
        store.gather(row)
    if touch_all:  # map every row into this process first
        for start in range(0, frames, 4096):
            store.gather(list(range(start, min(start + 4096, frames))))
spent = {name: 0 for name in stores}
clock = time.perf_counter_ns
for k, row in enumerate(ids[500:]):
    for name in (("ours", "baseline") if k % 2 == 0 else ("baseline", "ours")):
        t0 = clock()
        stores[name].gather(row)
        spent[name] += clock() - t0
print(json.dumps({name: batches / (ns / 1e9) for name, ns in spent.items()}))
"""

READS = r"""
import json, sys, time
import numpy as np
import fnav_data
from fnav_data.features import open_features
path, batches = sys.argv[1], int(sys.argv[2])
ds, cache = fnav_data.open_dataset(path), open_features(path, "targets")
ids = np.random.default_rng(1).integers(0, len(ds), size=(batches, 4)).tolist()
def batch(rows):
    samples = [ds.sample(i) for i in rows]
    cache.gather([s["next_frame_id"] or 0 for s in samples])
for rows in ids[:50]:
    batch(rows)
t0 = time.perf_counter()
for rows in ids:
    batch(rows)
print(json.dumps({"us_per_batch": 1e6 * (time.perf_counter() - t0) / batches}))
"""

LOADER = r"""
import json, sys, time, itertools
from fnav_data.loader import FutureNavDataset, make_dataloader
path, tokenizer, workers, batches = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
data = FutureNavDataset(path, tokenizer, features="targets", vggt=True, vggt_width=644, threads=1)
loader = make_dataloader(data, batch_size=4, num_workers=workers, seed=0)
it = iter(loader)
for _ in range(3 + 2 * workers):
    next(it)
t0 = time.perf_counter()
n = 0
for batch in itertools.islice(it, batches):
    n += len(batch["action_labels"])
print(json.dumps({"samples_per_s": n / (time.perf_counter() - t0)}))
"""


def run(pythonpath: str | None, code: str, *args) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, env=env,
                         cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(f"child failed ({pythonpath or 'ours'}):\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1]) if code is not PREPARE else {}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, help="PYTHONPATH entry of the build to compare against")
    p.add_argument("--frames", type=int, default=2_430_000)
    p.add_argument("--hot-frames", type=int, default=200_000)
    p.add_argument("--batches", type=int, default=20_000, help="gather batches per run")
    p.add_argument("--loader-batches", type=int, default=15)
    p.add_argument("--workers", default="0,2", help="loader worker counts ('' for no loader rows)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--work", default="/tmp/fnav-bench-verified")
    p.add_argument("--paired", action="store_true",
                   help="gather rows: both builds in one process, batch by batch (robust to noise)")
    a = p.parse_args()

    sys.path.insert(0, os.path.join(HERE, "..", "tests"))
    from fnav_helpers import qwen_tokenizer_json

    from fnav_data import synthetic

    tokenizer = qwen_tokenizer_json()
    src = os.path.join(a.work, "src")
    if not os.path.exists(os.path.join(src, "fixture.json")):
        fx = synthetic.write_vlnce(src, n_episodes=12, size=(640, 480), seed=1, episode_len=(40, 60))
        json.dump({"episodes": fx.episodes_path, "gt": fx.gt_path, "frames": fx.frames_root},
                  open(os.path.join(src, "fixture.json"), "w"))
    builds = {"ours": None, "baseline": a.baseline}
    for name, path in builds.items():
        run(path, PREPARE, os.path.join(a.work, name), a.frames, a.hot_frames, src)
    results: dict[str, dict[str, list[float]]] = {name: {} for name in builds}
    workers = [int(w) for w in a.workers.split(",") if w]
    for r in range(a.repeat):
        if a.paired:
            for key, store, n, touch in (("gather, first touch", "store", a.frames, 0),
                                         ("gather, every row mapped", "store-hot", a.hot_frames, 1)):
                g = run(None, PAIRED_GATHER, a.baseline, os.path.join(a.work, "ours", store),
                        os.path.join(a.work, "baseline", store), n, a.batches, touch)
                for name in builds:
                    results[name].setdefault(f"{key} (paired)", []).append(g[name])
        order = list(builds.items()) if r % 2 == 0 else list(reversed(builds.items()))
        for name, path in order:
            if not a.paired:
                g = run(path, GATHER, os.path.join(a.work, name, "store"), a.frames, a.batches, 0)
                results[name].setdefault("gather, first touch", []).append(g["batches_per_s"])
                g = run(path, GATHER, os.path.join(a.work, name, "store-hot"), a.hot_frames, a.batches, 1)
                results[name].setdefault("gather, every row mapped", []).append(g["batches_per_s"])
            if workers:
                t = run(path, READS, os.path.join(a.work, name, "loader"), 2000)
                results[name].setdefault("reads of a batch of 4", []).append(t["us_per_batch"])
            for w in workers:
                s = run(path, LOADER, os.path.join(a.work, name, "loader"), tokenizer, w, a.loader_batches)
                results[name].setdefault(f"loader, {w} workers", []).append(s["samples_per_s"])
        print(f"run {r + 1}/{a.repeat} done", file=sys.stderr)

    print(f"\n### verified reads vs {a.baseline} (median of {a.repeat}, alternating)\n")
    print("| path | unit | ours (checked) | baseline (unchecked) | ours / baseline | overhead per batch |")
    print("|---|---|---:|---:|---:|---:|")
    med = {name: {k: statistics.median(v) for k, v in runs.items()} for name, runs in results.items()}
    for key in results["ours"]:
        ours, base = med["ours"][key], med["baseline"][key]
        if key.startswith("reads"):
            print(f"| {key} | µs | {ours:,.0f} | {base:,.0f} | {ours / base:.3f} | {100 * (ours / base - 1):+.1f}% |")
            continue
        unit = "batches of 64 rows/s" if key.startswith("gather") else "samples/s"
        print(f"| {key} | {unit} | {ours:,.1f} | {base:,.1f} | {ours / base:.3f} | {100 * (base / ours - 1):+.1f}% |")
    if "reads of a batch of 4" in med["ours"] and "loader, 0 workers" in med["ours"]:
        extra = med["ours"]["reads of a batch of 4"] - med["baseline"]["reads of a batch of 4"]
        whole = 4e6 / med["ours"]["loader, 0 workers"]
        print(f"\nverification's share of a loader batch (0 workers): {extra:,.0f} µs of {whole:,.0f} µs = "
              f"{100 * extra / whole:.3f}%")
    print("\nper run:", json.dumps(results))


if __name__ == "__main__":
    main()
