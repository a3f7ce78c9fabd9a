#!/usr/bin/env python3
"""Benchmark: ``fnav-data build-shards`` against ``tar cf`` of the same frame files.

Both tools read the same synthetic R2R-scale slice (VLN-CE R2R episodes + gt + 640x480 JPEG
frames in the ``step_{NNNN}_{ACTION}.jpg`` layout, written by ``fnav_data/synthetic/``) and write
to the same disk, in the same run. ``tar cf`` is the floor: it reads every frame file and writes
it out once, which is what packing frames into shards must do at least.

For each slice (the full one, ~100k frames, and a half-size one for the memory-flatness check)
and each tool: median wall time of ``--repeat`` runs (alternating which tool goes first),
files/s and MB/s (frame bytes / time), ratio to tar, and peak RSS (GNU ``time -f %M``: the
largest single process, so worker *processes* are not summed; threads are counted in full).
Runs are on a warm page cache: every frame file is read once before timing; before each run
the previous outputs are deleted and ``sync`` is called (both untimed).

Run by hand (not in CI):

    python bench/bench_build_shards.py                  # generate (cached) + benchmark
    python bench/bench_build_shards.py --tar-only       # without fnav-data (tar baseline only)
    python bench/bench_build_shards.py --generate-only  # only write the cached slices

The slices are cached under ``--work`` (default ``$TMPDIR/fnav-bench``) keyed by the generator
parameters and a hash of ``fnav_data/synthetic/``; about 5 GB for the full slice (the half slice hard-links
the same frames) plus ~10 GB of outputs while running.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fnav_data import conventions, synthetic

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC = REPO / "python" / "fnav_data" / "synthetic"  # its sources' hash keys the cached slices


# ---------------------------------------------------------------------------------------------
# The commands under test (adjust here when the CLI changes)


def fnav_data_prefix() -> list[str] | None:
    """argv prefix that runs the ``fnav-data`` CLI: the console script on PATH, else
    ``python -m fnav_data``; None if neither works."""
    exe = shutil.which("fnav-data")
    if exe:
        return [exe]
    probe = subprocess.run([sys.executable, "-m", "fnav_data", "--help"], capture_output=True)
    if probe.returncode == 0:
        return [sys.executable, "-m", "fnav_data"]
    return None


def build_shards_command(prefix: list[str], sl: dict, out_dir: Path, workers: int) -> list[str]:
    spec = conventions.source_spec("vlnce", sl["episodes_path"], gt=sl["gt_path"], frames=sl["frames_root"])
    return [*prefix, "build-shards", "--source", spec, "--out", str(out_dir), "--workers", str(workers), "--overwrite"]


def tar_command(sl: dict, out_tar: Path) -> list[str]:
    return ["tar", "cf", str(out_tar), "-C", sl["frames_root"], "."]


# ---------------------------------------------------------------------------------------------
# Slices (generated once, cached)


def _synth_hash() -> str:
    digest = hashlib.sha256()
    for source in sorted(SYNTHETIC.glob("*.py")):
        digest.update(source.name.encode() + source.read_bytes())
    return digest.hexdigest()[:16]


def _load_marker(path: Path, params: dict) -> dict | None:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return m if m.get("params") == params else None


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def make_slices(work: Path, n_episodes: int, episode_len: tuple[int, int], size: tuple[int, int],
                seed: int, pool_size: int) -> dict[str, dict]:
    """The full slice and a half-size one (its frames hard-linked from the full one: the
    generator is prefix-stable, so the first half of the episodes is identical)."""
    base = {"episode_len": list(episode_len), "size": list(size), "seed": seed, "pool_size": pool_size,
            "synth": _synth_hash()}
    full_params = {**base, "n_episodes": n_episodes}
    full_dir = work / f"slice_{n_episodes}"
    marker = full_dir / "slice.json"
    full = _load_marker(marker, full_params)
    if full is None:
        shutil.rmtree(full_dir, ignore_errors=True)
        print(f"generating {n_episodes} episodes of {size[0]}x{size[1]} JPEG frames under {full_dir} ...", flush=True)
        t0 = time.perf_counter()
        fx = synthetic.write_vlnce(full_dir, n_episodes=n_episodes, split="val_seen", frames="steps", size=size,
                                   seed=seed, episode_len=episode_len, pool_size=pool_size)
        dt = time.perf_counter() - t0
        full = {"params": full_params, "episodes_path": fx.episodes_path, "gt_path": fx.gt_path,
                "frames_root": fx.frames_root, "n_episodes": len(fx.episode_ids), "n_frames": fx.n_frames,
                "frame_bytes": fx.frame_bytes, "gen_seconds": round(dt, 2),
                "episode_frames": {str(k): len(v) for k, v in fx.actions.items()}}
        marker.write_text(json.dumps(full, indent=1))
        print(f"  {fx.n_frames} frames, {fx.frame_bytes / 1e9:.2f} GB in {dt:.1f} s "
              f"({fx.n_frames / dt:.0f} frames/s, {fx.frame_bytes / fx.n_frames / 1e3:.1f} KB/frame)", flush=True)

    half_n = n_episodes // 2
    half_params = {**base, "n_episodes": half_n, "from": str(full_dir)}
    half_dir = work / f"slice_{half_n}_of_{n_episodes}"
    marker = half_dir / "slice.json"
    half = _load_marker(marker, half_params)
    if half is None:
        shutil.rmtree(half_dir, ignore_errors=True)
        print(f"making the half slice ({half_n} episodes, frames hard-linked) under {half_dir} ...", flush=True)
        fx = synthetic.write_vlnce(half_dir, n_episodes=half_n, split="val_seen", frames=None, size=size,
                                   seed=seed, episode_len=episode_len, pool_size=pool_size)
        frames_root = half_dir / "frames" / "val_seen"
        n_frames = frame_bytes = 0
        for eid in fx.episode_ids:
            src_dir = Path(full["frames_root"]) / str(eid)
            dst_dir = frames_root / str(eid)
            dst_dir.mkdir(parents=True)
            names = sorted(os.listdir(src_dir))
            if len(names) != len(fx.actions[eid]):
                raise SystemExit(f"half slice: episode {eid} has {len(names)} frames in {src_dir}, "
                                 f"expected {len(fx.actions[eid])}: delete {work} and rerun")
            for name in names:
                _link_or_copy(str(src_dir / name), str(dst_dir / name))
                frame_bytes += (src_dir / name).stat().st_size
                n_frames += 1
        half = {"params": half_params, "episodes_path": fx.episodes_path, "gt_path": fx.gt_path,
                "frames_root": str(frames_root), "n_episodes": len(fx.episode_ids), "n_frames": n_frames,
                "frame_bytes": frame_bytes}
        marker.write_text(json.dumps(half, indent=1))
    return {"half": half, "full": full}


def warm_cache(sl: dict) -> float:
    """Read every frame file once so that timed runs see a warm page cache; returns seconds."""
    t0 = time.perf_counter()
    buf = bytearray(1 << 20)
    for dirpath, _dirs, files in os.walk(sl["frames_root"]):
        for name in files:
            with open(os.path.join(dirpath, name), "rb", buffering=0) as f:
                while f.readinto(buf):
                    pass
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------
# Running and measuring


_WRAPPER = (  # fallback when GNU time is missing: a small process that runs the command and
    # reports its child's ru_maxrss (a fresh interpreter: a few MiB floor, not the bench's RSS)
    "import os,subprocess,sys\n"
    "p=subprocess.Popen(sys.argv[2:])\n"
    "_,st,ru=os.wait4(p.pid,0)\n"
    "open(sys.argv[1],'w').write(str(ru.ru_maxrss))\n"
    "sys.exit(os.waitstatus_to_exitcode(st))\n"
)


def _gnu_time() -> str | None:
    exe = "/usr/bin/time" if os.access("/usr/bin/time", os.X_OK) else shutil.which("time")
    if not exe:
        return None
    with tempfile.NamedTemporaryFile() as f:
        ok = subprocess.run([exe, "-f", "%M", "-o", f.name, "true"], capture_output=True).returncode == 0
        return exe if ok and Path(f.name).read_text().strip().isdigit() else None


GNU_TIME = _gnu_time()


def run_measured(argv: list[str], log: Path) -> tuple[float, int, int]:
    """Run ``argv``; return (wall seconds, peak RSS bytes, return code).

    Peak RSS comes from ``/usr/bin/time -f %M`` (or a small Python wrapper): measuring from this
    process with ``wait4`` would report the bench's own RSS, which Linux carries into a forked
    child across ``exec``.
    """
    rss_file = log.with_suffix(".rss")
    if GNU_TIME:
        full = [GNU_TIME, "-f", "%M", "-o", str(rss_file), *argv]
    else:
        full = [sys.executable, "-S", "-c", _WRAPPER, str(rss_file), *argv]
    with open(log, "wb") as out:
        t0 = time.perf_counter()
        rc = subprocess.run(full, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL).returncode
        dt = time.perf_counter() - t0
    try:
        kib = int(rss_file.read_text().strip().splitlines()[-1])
    except (OSError, ValueError, IndexError):
        kib = 0
    rss = kib * (1 if sys.platform == "darwin" else 1024)
    return dt, rss, rc


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def du(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            total += os.lstat(os.path.join(dirpath, name)).st_size
    return total


def message_sizes(ds: Path) -> dict | None:
    """Text vs frame bytes in the built dataset, if it says so: keys with 'bytes' in
    manifest.json; else, if the ``mcap`` package is importable, payload bytes per topic."""
    man = ds / "manifest.json"
    found: dict = {}
    try:
        m = json.loads(man.read_text())

        def walk(o, path=""):
            if isinstance(o, dict):
                for k, v in o.items():
                    if isinstance(v, (int, float)) and "bytes" in k.lower() and "shards" not in path:
                        found[f"{path}{k}"] = v
                    elif isinstance(v, dict):
                        walk(v, f"{path}{k}.")
        walk(m)
    except (OSError, ValueError):
        pass
    if found:
        return {"source": "manifest.json", "sizes": found}
    try:
        from mcap.reader import make_reader  # type: ignore
    except ImportError:
        return None
    per_topic: dict[str, list[int]] = {}
    for shard in sorted((ds / "shards").glob("*.mcap")):
        with open(shard, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                s = per_topic.setdefault(channel.topic, [0, 0])
                s[0] += 1
                s[1] += len(message.data)
    return {"source": "mcap messages", "sizes": {f"{t} ({n} msgs)": b for t, (n, b) in sorted(per_topic.items())}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "fnav-bench",
                    help="cache and output directory (default: %(default)s)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per tool and slice; the median is reported")
    ap.add_argument("--episodes", type=int, default=2000, help="episodes in the full slice (default 2000)")
    ap.add_argument("--episode-len", default="40,60", help="frames per episode LO,HI (default 40,60: ~100k frames)")
    ap.add_argument("--size", default="640x480", help="frame size WxH")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pool-size", type=int, default=256, help="distinct renders in the frame pool")
    ap.add_argument("--workers", type=int, default=2, help="fnav-data build-shards --workers")
    ap.add_argument("--slices", default="half,full", help="which slices to run (default half,full)")
    ap.add_argument("--tar-only", action="store_true", help="run only the tar baseline (no fnav-data needed)")
    ap.add_argument("--generate-only", action="store_true", help="only generate the cached slices")
    ap.add_argument("--keep", action="store_true", help="keep the last outputs (frames.tar, ds/)")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    a = ap.parse_args(argv)
    lo, hi = (int(v) for v in a.episode_len.split(","))
    w, h = (int(v) for v in a.size.lower().split("x"))

    prefix = None
    if not (a.tar_only or a.generate_only):
        prefix = fnav_data_prefix()
        if prefix is None:
            print("error: the fnav-data CLI is not available: no `fnav-data` on PATH and "
                  f"`{sys.executable} -m fnav_data --help` fails.\n"
                  "Build and install the package first (e.g. `maturin develop --release` in the repo, "
                  "in this Python environment), or run with --tar-only for the tar baseline alone.",
                  file=sys.stderr)
            return 2

    a.work.mkdir(parents=True, exist_ok=True)
    slices = make_slices(a.work, a.episodes, (lo, hi), (w, h), a.seed, a.pool_size)
    if a.generate_only:
        for name, sl in slices.items():
            spec = conventions.source_spec("vlnce", sl["episodes_path"], gt=sl["gt_path"], frames=sl["frames_root"])
            print(f"{name}: {spec}")
        return 0

    tools = ["tar"] + ([] if prefix is None else ["fnav-data"])
    mem_avail = None
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                mem_avail = int(line.split()[1]) * 1024
    except OSError:
        pass

    results = []
    for sname in [s.strip() for s in a.slices.split(",") if s.strip()]:
        sl = slices[sname]
        out_tar = a.work / f"out_{sname}_frames.tar"
        out_ds = a.work / f"out_{sname}_ds"
        warm_s = warm_cache(sl)
        note = ""
        if mem_avail is not None and sl["frame_bytes"] > 0.6 * mem_avail:
            note = (f" (WARNING: {sl['frame_bytes'] / 1e9:.1f} GB of frames vs {mem_avail / 1e9:.1f} GB available: "
                    "cache may not stay warm)")
        print(f"\n[{sname}] {sl['n_episodes']} episodes, {sl['n_frames']} frames, {sl['frame_bytes'] / 1e9:.2f} GB; "
              f"page cache warmed in {warm_s:.1f} s{note}", flush=True)
        times: dict[str, list[float]] = {t: [] for t in tools}
        rsss: dict[str, list[int]] = {t: [] for t in tools}
        out_size: dict[str, int] = {}
        for r in range(a.repeat):
            order = tools if r % 2 == 0 else tools[::-1]
            for tool in order:
                out = out_tar if tool == "tar" else out_ds
                _remove(out)
                os.sync()
                cmd = tar_command(sl, out_tar) if tool == "tar" else build_shards_command(prefix, sl, out_ds, a.workers)
                log = a.work / f"log_{sname}_{tool}_{r}.txt"
                dt, rss, rc = run_measured(cmd, log)
                if rc != 0:
                    tail = log.read_text(errors="replace")[-3000:]
                    print(f"error: `{' '.join(cmd)}` exited with {rc}; output ({log}):\n{tail}", file=sys.stderr)
                    return 1
                times[tool].append(dt)
                rsss[tool].append(rss)
                out_size[tool] = du(out)
                print(f"  run {r + 1}/{a.repeat} {tool:9s} {dt:7.2f} s  peak RSS {rss / 2**20:7.1f} MiB", flush=True)
        sizes = message_sizes(out_ds) if "fnav-data" in tools else None
        t_tar = statistics.median(times["tar"])
        for tool in tools:
            t = statistics.median(times[tool])
            results.append({
                "slice": sname, "tool": tool, "episodes": sl["n_episodes"], "frames": sl["n_frames"],
                "frame_bytes": sl["frame_bytes"], "seconds": t, "runs": times[tool],
                "files_per_s": sl["n_frames"] / t, "mb_per_s": sl["frame_bytes"] / 1e6 / t,
                "ratio_to_tar": t / t_tar, "peak_rss": max(rsss[tool]), "output_bytes": out_size.get(tool),
                "message_sizes": sizes if tool == "fnav-data" else None,
            })
        if not a.keep:
            _remove(out_tar)
            _remove(out_ds)

    print("\nWarm page cache (every frame file read once before timing); outputs on the same disk as "
          f"the frames ({a.work}); outputs deleted + sync before each run; median of {a.repeat} runs, "
          "alternating order; peak RSS = max RSS of the largest process "
          f"({'GNU time' if GNU_TIME else 'wait4 wrapper'}).")
    if prefix is not None:
        command = build_shards_command(prefix, slices["full"], a.work / "out_full_ds", a.workers)
        print(f"fnav-data: `{' '.join(command)}`")
    print()
    print("| slice | tool | episodes | frames | frame GB | median s | files/s | MB/s | ratio to tar | peak RSS MiB "
          "| output GB |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        out_gb = f"{r['output_bytes'] / 1e9:.2f}" if r["output_bytes"] is not None else "-"
        print(f"| {r['slice']} | {r['tool']} | {r['episodes']} | {r['frames']} | {r['frame_bytes'] / 1e9:.2f} | "
              f"{r['seconds']:.2f} | {r['files_per_s']:,.0f} | {r['mb_per_s']:,.0f} | {r['ratio_to_tar']:.2f} | "
              f"{r['peak_rss'] / 2**20:.1f} | {out_gb} |")

    by = {(r["slice"], r["tool"]): r for r in results}
    print()
    for tool in tools:
        if (("half", tool) in by) and (("full", tool) in by):
            h_, f_ = by[("half", tool)]["peak_rss"], by[("full", tool)]["peak_rss"]
            print(f"memory flatness, {tool}: peak RSS {h_ / 2**20:.1f} MiB (half) -> {f_ / 2**20:.1f} MiB (full), "
                  f"x{f_ / h_:.2f}")
    for r in results:
        ms = r.get("message_sizes")
        if ms:
            print(f"\nmessage sizes in the {r['slice']} dataset (from {ms['source']}):")
            for k, v in ms["sizes"].items():
                print(f"  {k}: {v / 1e6:,.2f} MB" if isinstance(v, (int, float)) and v > 1e4 else f"  {k}: {v}")
        elif r["tool"] == "fnav-data":
            print(f"\n({r['slice']}: the dataset exposes no text/frame byte counts; skipped)")
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
