"""The `fnav-data` command line.

The idiom of both packages' command lines (``fnav-train``'s too): each subcommand has one
``add_<name>_command(subcommands)`` function that registers its parser and sets ``handler``;
:data:`COMMANDS` lists them; ``main`` runs the handler and prints an error as ``PROG: error:``
(here with a ``PROG: hint:`` of what to do next).

Why one module of ~730 lines: ten subcommands, each a parser and a handler of a few lines over a
library call, and the hints that name their flags; split, the hints would import every command.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import signal
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path

from fnav_data import _core, errors
from fnav_data.features.encoders import DEFAULT_DEVICE
from fnav_data.features import DEFAULT_ENCODE_BATCH
from fnav_data.pages.dataset_page import add_view_command

PROG = "fnav-data"

EPILOG_BUILD = """\
sources (repeat --source; KIND:PATH[,key=value...]):
  vlnce:EPISODES.json.gz,frames=DIR[,gt=auto|none|GT.json.gz][,layout=auto|steps|streamvln]
        [,languages={languages}]
      R2R-CE / RxR-CE episodes with rendered frames in DIR/{episode_id}/step_NNNN_ACTION.png
      (or DIR/{episode_id}/rgb/NNN.jpg). gt=auto takes {name}_gt.json.gz beside the episodes.
      RxR episodes are filtered by instruction language (default {languages}).
  streamvln:DATASET_DIR      StreamVLN data: DATASET_DIR/annotations.json + images/<video>/rgb/NNN.jpg
                             (R2R, RxR, EnvDrop, ScaleVLN, DAgger); one episode per instruction.
  chat:TRAIN.json|TRAIN.jsonl[,images=DIR]
                             per-step JanusVLN/FutureNav chat records, regrouped into episodes;
                             image paths are relative to DIR (default: the file's folder).
  ros2:BAG.mcap|DIR[,camera=TOPIC][,pose=TOPIC][,segments=TOPIC][,instructions=FILE.json]
       [,forward=0.25][,turn=15][,time=header|log][,max_pose_gap=1.0][,max_pose_jump=2.0][,max_frame_gap=0.5]
       [,jpeg_quality=90]
      ROS 2 recordings (MCAP, CDR; no ROS needed), one episode per file (ids: paths under DIR
      without .mcap), or per segment of a std_msgs/msg/String topic (ids FILE/0, FILE/1, ...).
      Camera: sensor_msgs/msg/CompressedImage (stored as is) or Image (rgb8/bgr8/mono8, stored as
      JPEG); pose: nav_msgs/msg/Odometry or geometry_msgs PoseStamped; found by schema. The pose
      becomes forward-metres / turn-degrees steps ending in STOP, each with its nearest camera frame;
      each episode's `ros2` field says how far the steps stray from the recorded path. Instruction:
      the instructions= file ({"ID": "text"}), else the segment marker's text, else the bag's `fnav`
      metadata record (mcap add metadata BAG.mcap --name fnav -k instruction="...").
      A pose gap over max_pose_gap seconds, a pose more than max_pose_jump metres from the one before
      (an odometry reset), header stamps that never change (use time=log), or a step with no frame
      within max_frame_gap, is an error.
  lerobot:ROOT|DIR[,camera=125cm_0deg]
      InternData-N1 VLN-CE in the LeRobot v2.1 layout: a scene root (meta/info.json, meta/episodes.jsonl,
      data/chunk-NNN/episode_NNNNNN.parquet, videos/chunk-NNN/observation.images.rgb.CAMERA/*.jpg) or a
      folder of them (e.g. vln_ce/traj_data/r2r). One episode per instruction (tasks[0] split on
      <INSTRUCTION_SEP>; ids SCENE/EPISODE_K), frames of the chosen camera stored once. Episodes with a
      look-down step (action 5) are left out and counted as filtered: the agent has four actions.
  every kind also takes name=LABEL (reports, manifest) and prefix=STR (prepended to episode ids).

examples:
  fnav-data build-shards --source vlnce:R2R_VLNCE_v1-3_preprocessed/train/train.json.gz,frames=renders/train \\
      --out data/r2r-train --workers 16
  fnav-data build-shards --source streamvln:trajectory_data/ScaleVLN,prefix=scalevln/ \\
      --source streamvln:trajectory_data/R2R,prefix=r2r/ --out data/mix --on-error skip
  fnav-data build-shards --source ros2:recordings/go2,camera=/camera/color/image_raw/compressed,prefix=go2/ \
      --out data/go2 --on-error skip

partitioned builds (one machine per part, e.g. a Slurm array; then merge):
  fnav-data build-shards --source ... --part $SLURM_ARRAY_TASK_ID/16 --out parts/$SLURM_ARRAY_TASK_ID
  fnav-data merge parts/* --out data/full
  Every part reads all the inputs and writes its own run of whole trajectories, balanced by
  frames; each part is a dataset of its own. The merge is the dataset one build would make.

stopping: SIGINT (Ctrl-C) or SIGTERM stops the build at the next trajectory or shard (exit 130 or
  143); it removes what it wrote, and the same command builds again from the beginning.
""".replace("{languages}", _core.DEFAULT_RXR_LANGUAGES)


class _TqdmProgress:
    """The core's progress protocol on tqdm bars: one bar per stage, with rate and ETA."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None

    def stage(self, name: str, total: int) -> None:
        self.close()
        if self.enabled:
            from tqdm import tqdm

            unit = "frame" if "frame" in name else "item"
            self.bar = tqdm(total=total, desc=name, unit=unit, unit_scale=total >= 10_000,
                            dynamic_ncols=True, file=sys.stderr)

    def advance(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _parse_bytes(text: str) -> int:
    units = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
    t = text.strip().lower().removesuffix("ib").removesuffix("b")
    try:
        if t and t[-1] in units:
            return int(float(t[:-1]) * units[t[-1]])
        return int(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a size like 512M or 2G, not {text!r}") from None


def _size(n: int) -> str:
    """A byte count as --shard-size takes it (1G, 512M, ...)."""
    for unit, shift in (("T", 40), ("G", 30), ("M", 20), ("K", 10)):
        if n >= 1 << shift and n % (1 << shift) == 0:
            return f"{n >> shift}{unit}"
    return str(n)


def _human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return str(n)


def _cmd_build(args) -> int:
    from fnav_data.shards import build_shards

    progress = _TqdmProgress(not args.quiet)
    try:
        manifest = build_shards(
            args.source,
            args.out,
            workers=args.workers,
            shard_bytes=args.shard_size,
            max_history=args.max_history,
            on_error=args.on_error,
            overwrite=args.overwrite,
            part=args.part,
            progress=progress,
        )
    finally:
        progress.close()
    c = manifest["counts"]
    what = args.out
    if manifest.get("part"):
        part = manifest["part"]
        first, n = part["trajectories"]
        held = f"trajectories {first}..{first + n - 1}" if n else "no trajectories"
        what = f"part {part['index']}/{part['count']} in {args.out} ({held} of {part['total_trajectories']})"
    print(
        f"built {what}: {c['episodes']} episodes, {c['samples']} samples, {c['frames']} frames "
        f"in {c['shards']} shard(s), {_human(c['frame_bytes'] + c['text_bytes'])}"
    )
    if manifest["skipped"]:
        print(f"skipped {len(manifest['skipped'])} episode(s) (listed in manifest.json and by `fnav-data inspect`):")
        for s in manifest["skipped"][:10]:
            print(f"  {s['source']}/{s['episode']}: {s['reason']}")
        if len(manifest["skipped"]) > 10:
            print(f"  ... and {len(manifest['skipped']) - 10} more")
    for s in manifest["sources"]:
        if s["filtered"]:
            why = "with a look-down step" if s["kind"] == "lerobot" else "by the language filter"
            print(f"source {s['name']}: {s['filtered']} episode(s) left out {why}")
    if any(s["kind"] == "ros2" for s in manifest["sources"]):
        _print_discretisation(args.out)
    return 0


def _cmd_merge(args) -> int:
    from fnav_data.shards import merge

    progress = _TqdmProgress(not args.quiet)
    try:
        manifest = merge(args.parts, args.out, shards=args.shards, overwrite=args.overwrite, progress=progress)
    finally:
        progress.close()
    c = manifest["counts"]
    how = "hard-linked" if args.shards == "link" else "copied"
    print(
        f"merged {len(args.parts)} part(s) into {args.out}: {c['episodes']} episodes, {c['samples']} samples, "
        f"{c['frames']} frames in {c['shards']} shard(s) ({how}), {c['skipped']} skipped"
    )
    return 0


def _print_discretisation(out) -> None:
    """Per recorded episode: how far its discrete steps stray from the recorded path."""
    from fnav_data.shards import open_dataset

    rows = [(e["episode_id"], len(e["actions"]), e["extra"]["ros2"]) for e in open_dataset(out).episodes()
            if "ros2" in e.get("extra", {})]
    print("recorded episodes (path deviation of the discrete steps from the recording):")
    print(f"  {'episode':<32} {'steps':>5} {'max m':>7} {'mean m':>7} {'frame lag s':>11} {'reordered':>9}")
    for name, steps, r in rows:
        print(f"  {name:<32} {steps:>5} {r['deviation_max_m']:>7.3f} {r['deviation_mean_m']:>7.3f} "
              f"{r['frame_lag_max_s']:>11.3f} {r['reordered_messages']:>9}")


def _print_inspection(info: dict) -> None:
    c = info["counts"]
    print(f"dataset {info['path']}  (id {info['dataset_id']})")
    print(f"  episodes {c['episodes']}  samples {c['samples']}  frames {c['frames']}  trajectories {c['trajectories']}")
    print(f"  bytes    {_human(info['total_bytes'])} on disk: frames {_human(c['frame_bytes'])}, "
          f"text {_human(c['text_bytes'])}")
    print(f"  history  up to {info['max_history']} past frames + the current one")
    print("sources:")
    for s in info["sources"]:
        extra = "".join(f" {k}={v}" for k, v in s["options"].items())
        print(f"  {s['name']:<12} {s['kind']:<9} {s['episodes']:>7} episodes  {s['skipped']} skipped  "
              f"{s['filtered']} filtered  {s['path']}{extra}")
    total = max(1, sum(info["actions"].values()))
    print("actions:")
    for name, n in info["actions"].items():
        print(f"  {name:<13} {n:>9}  {100 * n / total:5.1f}%")
    L = info["episode_length"]
    print(f"episode length (steps): min {L['min']}  median {L['median']:g}  mean {L['mean']:.1f}  max {L['max']}")
    print(f"shards ({len(info['shards'])}):")
    for s in info["shards"]:
        print(f"  {s['file']}  {_human(s['bytes']):>9}  {s['episodes']} episodes  {s['samples']} samples  "
              f"{s['frames']} frames  {s['chunks']} chunks  crc32 {s['crc32']}")
    if info["features"]:
        print(f"feature caches ({len(info['features'])}):")
        for f in info["features"]:
            if f["problem"]:
                print(f"  {f['name']:<16} unusable: {f['problem']}")
                continue
            state = "complete" if f["complete"] else "incomplete"
            pct = 100 * f["valid_frames"] / max(1, f["frames"])
            print(f"  {f['name']:<16} {f['encoder']} {f['dim']}-d {f['pooling']}  "
                  f"{f['valid_frames']}/{f['frames']} frames ({pct:.1f}%)  {state}")
    if info["skipped"]:
        print(f"skipped ({len(info['skipped'])}):")
        for s in info["skipped"]:
            print(f"  {s['source']}/{s['episode']} [{s['problem']}]: {s['reason']}")


def _cmd_inspect(args) -> int:
    from fnav_data.shards import inspect, open_dataset

    if args.sample is not None:
        ds = open_dataset(args.path)
        s = ds.sample(args.sample, frames=False)
        if args.json:
            print(json.dumps(s, indent=2, ensure_ascii=False))
            return 0
        print(f"sample {s['index']}: {s['id']}  (episode {s['episode_id']}, step {s['step']})")
        print(f"action {s['label']} ({s['action']})  previous {s['prev_action']}  next frame {s['next_frame_id']}")
        print("frames:")
        for fid, name in zip(s["frame_ids"], s["images"]):
            print(f"  {fid:>8}  {name}")
        for turn in s["conversations"]:
            print(f"--- {turn['from']}")
            print(turn["value"])
        return 0
    info = inspect(args.path)
    if args.json:
        print(json.dumps(info, indent=2, ensure_ascii=False))
    else:
        _print_inspection(info)
    return 0


def _cmd_verify(args) -> int:
    from fnav_data.shards import verify

    progress = _TqdmProgress(not args.quiet)
    try:
        report = verify(args.path, progress=progress)
    finally:
        progress.close()
    problems = report["problems"]
    if args.json:
        print(json.dumps(report, indent=2))
    elif not problems:
        print(f"ok: {report['shards']} shards, {report['chunks']} chunks, {report['messages']} messages, "
              f"{report['samples']} samples, {report['frames']} frames and "
              f"{report['feature_caches']} feature cache(s) checked")
    else:
        print(f"{len(problems)} problem(s) in {args.path}:", file=sys.stderr)
        for p in problems[: args.max_problems]:
            print(f"  {p}", file=sys.stderr)
        if len(problems) > args.max_problems:
            print(f"  ... and {len(problems) - args.max_problems} more", file=sys.stderr)
    return 1 if problems else 0


def _cmd_export(args) -> int:
    from fnav_data.shards import export_futurenav_json

    progress = _TqdmProgress(not args.quiet)
    try:
        n = export_futurenav_json(args.path, args.out, progress=progress)
    finally:
        progress.close()
    print(f"wrote {n} records to {args.out}")
    return 0


def _cmd_encode(args) -> int:
    from fnav_data.features import encode_features, encoders

    encoder = encoders.resolve(args.encoder, device=args.device, **encoders.parse_options(args.option))
    progress = _TqdmProgress(not args.quiet)
    try:
        meta = encode_features(
            args.path, encoder, name=args.name, batch=args.batch, block_frames=args.block_frames,
            threads=args.threads, overwrite=args.overwrite, progress=progress,
        )
    finally:
        progress.close()
    state = "complete" if meta["complete"] else "incomplete (rerun to resume)"
    print(f"feature cache {meta['name']} ({meta['encoder']}, {meta['dim']}-d, {meta['pooling']}): "
          f"{meta['frames']} frames, {state}")
    return 0


def _cmd_tokenize(args) -> int:
    from fnav_data.text.chat import DEFAULT_SYSTEM_PROMPT, DEFAULT_USER_TEMPLATE
    from fnav_data.text import write_text_cache

    system_prompt = None if args.no_system_prompt else (args.system_prompt or DEFAULT_SYSTEM_PROMPT)
    t0 = time.perf_counter()
    root = write_text_cache(args.path, args.tokenizer, progress=not args.quiet, system_prompt=system_prompt,
                            user_template=args.user_template or DEFAULT_USER_TEMPLATE)
    meta = json.loads((root / "meta.json").read_text())
    print(f"text cache {root}: {meta['episodes']:,} episodes' prompts, {time.perf_counter() - t0:.1f} s")
    return 0


def _cmd_feature_stats(args) -> int:
    from fnav_data.features import feature_stats

    progress = _TqdmProgress(not args.quiet)
    started = time.perf_counter()
    try:
        meta = feature_stats(args.path, args.name, eps=args.eps, threads=args.threads, progress=progress)
    finally:
        progress.close()
    seconds = time.perf_counter() - started
    cov = meta["covariance"]
    from fnav_data.features import open_features

    values = open_features(args.path, args.name).eigenvalues
    top = ", ".join(f"{v:.4g}" for v in values[:3])
    above = int((values > cov["eps"]).sum())
    print(f"feature cache {meta['name']}: covariance of {cov['rows']} rows x {meta['dim']} dims in {seconds:.1f} s "
          f"({cov['rows'] / max(seconds, 1e-9):,.0f} rows/s)")
    print(f"  eigenvalues {top}, ...; {above} of {len(values)} above eps {cov['eps']:g}")
    print("  wrote covariance.npy, eigenvalues.npy, eigenvectors.npy, whitening.npy (checksums in meta.json)")
    return 0


def _cmd_make_sample(args) -> int:
    from fnav_data import synth

    specs = synth.write_sample(args.out)
    print(f"wrote the built-in sample sources under {args.out}; build them with:")
    print("  fnav-data build-shards " + " ".join(f"--source {s}" for s in specs) + " --out DIR")
    if args.print_sources:
        for s in specs:
            print(s, file=sys.stderr)
    return 0


def _split_counts(text: str) -> dict[str, int]:
    """``train=160,val_seen=24,val_unseen=40`` (a split left out gets no episodes)."""
    counts = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        if not sep or not value.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected SPLIT=N[,SPLIT=N...], got {part!r}")
        counts[name.strip()] = int(value)
    return counts


def _pair(kind):
    def parse(text: str):
        parts = text.lower().replace("x", ",").split(",")
        try:
            a, b = (kind(v) for v in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected two numbers as AxB or A,B, got {text!r}") from None
        return a, b
    return parse


def _cmd_synth_world(args) -> int:
    from fnav_data.world.generate import WorldOptions, synth_world, world_sources

    options = WorldOptions(seed=args.seed, train_houses=args.train_houses, unseen_houses=args.unseen_houses,
                           episodes=args.episodes, rooms=args.rooms, width=args.size[0], height=args.size[1],
                           image_format=args.image_format, path_m=args.path_m, streamvln=not args.no_streamvln,
                           sliding=not args.no_sliding)
    started = time.perf_counter()
    summary = synth_world(args.out, options, overwrite=args.overwrite, workers=args.workers,
                          progress=False if args.quiet else None, report=print)
    print(f"wrote the world to {args.out} in {time.perf_counter() - started:.1f} s; build shards with e.g.:")
    for split, spec in world_sources(args.out, summary).items():
        print(f"  fnav-data build-shards --source {spec} --out DATASETS/{split}")
    return 0


def add_build_shards_command(subcommands) -> None:
    b = subcommands.add_parser("build-shards", help="build a dataset from one or more sources",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG_BUILD)
    b.add_argument("--source", action="append", required=True, metavar="KIND:PATH[,k=v...]",
                   help="an input source (repeatable; see below)")
    b.add_argument("--out", required=True, help="output dataset directory")
    b.add_argument("--workers", type=int, default=_core.DEFAULT_WORKERS,
                   help="threads (default %(default)s: one per core); output is identical at any count")
    b.add_argument("--shard-size", type=_parse_bytes, default=_core.DEFAULT_SHARD_BYTES, metavar="SIZE",
                   help=f"target shard size, e.g. 512M or 2G (default {_size(_core.DEFAULT_SHARD_BYTES)}); "
                        "frames and records together; episodes are never split")
    b.add_argument("--max-history", type=int, default=_core.DEFAULT_MAX_HISTORY,
                   help="past frames per sample (default %(default)s, as released)")
    b.add_argument("--on-error", choices=_core.ON_ERROR_CHOICES, default=_core.DEFAULT_ON_ERROR,
                   help="fail: stop at the first bad episode, naming file, record and field; "
                        "skip: leave it out and list it in the manifest (default %(default)s)")
    b.add_argument("--part", metavar="I/N",
                   help="build only part I of N (0-based; e.g. $SLURM_ARRAY_TASK_ID/16): whole trajectories, "
                        "balanced by frames; join the parts with `fnav-data merge`")
    b.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    b.set_defaults(handler=_cmd_build)


def add_merge_command(subcommands) -> None:
    g = subcommands.add_parser(
        "merge", help="join the parts of a partitioned build (build-shards --part) into one dataset",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            The result holds the same samples, in the same order, with the same frames and records,
            as one build of all the inputs. Parts may be given in any order (a shell glob is fine);
            all N parts of one build must be there, once each. Shards are hard-linked under their
            new names (no frame bytes are copied; delete the parts afterwards if you like) and only
            the index is rewritten, each record checked as it is read. Every part's shards are checked
            against their checksums first (a damaged part is named, and nothing is written); the
            output may not be, hold or lie inside a part.

            example:
              fnav-data merge parts/* --out data/full"""))
    g.add_argument("parts", nargs="+", metavar="PART", help="a part dataset (build-shards --part I/N --out PART)")
    g.add_argument("--out", required=True, help="output dataset directory")
    g.add_argument("--shards", choices=_core.SHARD_TRANSFER_CHOICES, default=_core.SHARD_TRANSFER_CHOICES[0],
                   help="link: hard links, same file system (default); copy: for another file system")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    g.set_defaults(handler=_cmd_merge)


def add_inspect_command(subcommands) -> None:
    i = subcommands.add_parser("inspect",
                               help="sources, counts, bytes, actions, episode lengths, shards, skipped episodes")
    i.add_argument("path")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--sample", type=int, metavar="N", help="print sample N's chat text and frame list instead")
    i.set_defaults(handler=_cmd_inspect)


def add_verify_command(subcommands) -> None:
    v = subcommands.add_parser("verify", help="check every checksum, chunk CRC and index entry (exit 1 on problems)")
    v.add_argument("path")
    v.add_argument("--json", action="store_true")
    v.add_argument("--max-problems", type=int, default=20, help="problems to list (default 20)")
    v.add_argument("-q", "--quiet", action="store_true")
    v.set_defaults(handler=_cmd_verify)


def add_export_command(subcommands) -> None:
    e = subcommands.add_parser("export", help="write the per-step JSON the released FutureNav/JanusVLN loader reads")
    e.add_argument("path")
    e.add_argument("out", help="output .json file")
    e.add_argument("--format", choices=["futurenav-json"], default="futurenav-json")
    e.add_argument("-q", "--quiet", action="store_true")
    e.set_defaults(handler=_cmd_export)


def add_encode_features_command(subcommands) -> None:
    f = subcommands.add_parser(
        "encode-features",
        help="compute pooled spatial-feature targets for every frame (resumable)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            encoders: a built-in name (random-projection: a fixed random patch projection, for demos
            and tests only), a name an installed package registers under the fnav.feature_encoders
            entry points (the trainer registers vggt), or MODULE:FACTORY. --option key=value pairs go
            to the factory, e.g. --option weights=/models/VGGT-1B/model.safetensors.

            output: DIR/features/NAME/{targets.npy (float16 [frames, dim]), valid.npy, stats.npy, meta.json}.
            A rerun skips finished blocks; a killed run never leaves a block marked valid that is not.
            SIGINT or SIGTERM stops it after the current batch, its finished blocks kept (exit 130 or 143).

            examples:
              fnav-data encode-features data/r2r --encoder random-projection
              fnav-data encode-features data/r2r --encoder vggt --option weights=/models/vggt.safetensors \\
                  --device cuda --batch 32"""),
    )
    f.add_argument("path")
    f.add_argument("--encoder", required=True, help="built-in name, entry-point name or MODULE:FACTORY")
    f.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="an option for the encoder factory (repeatable)")
    f.add_argument("--name", help="cache name under features/ (default: the encoder's name)")
    f.add_argument("--batch", type=int, default=DEFAULT_ENCODE_BATCH,
                   help="frames per encoder call (default %(default)s)")
    f.add_argument("--device", default=DEFAULT_DEVICE,
                   help="cpu or cuda (passed to encoders that take a device; default %(default)s)")
    f.add_argument("--block-frames", type=int, default=_core.DEFAULT_BLOCK_FRAMES,
                   help="frames per resumable block (default %(default)s)")
    f.add_argument("--threads", type=int, default=_core.DEFAULT_POOL_THREADS,
                   help="pooling threads (default %(default)s: one per core)")
    f.add_argument("--overwrite", action="store_true", help="discard an existing cache of this name")
    f.add_argument("-q", "--quiet", action="store_true")
    f.set_defaults(handler=_cmd_encode)


def add_tokenize_command(subcommands) -> None:
    t = subcommands.add_parser(
        "tokenize",
        help="tokenise the dataset's prompts once, so that loaders start without parsing tokenizer.json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            Parsing Qwen3's tokenizer.json takes 0.5-0.8 s, most of a loader's time to its first batch.
            This writes DIR/text/KEY/ (KEY: the tokenizer file's digest and the prompt options): the
            special ids, the prompt's fixed pieces, the answers and each episode's user text, tokenised.
            FutureNavDataset(DIR, TOKENIZER) then takes the ids from there (the same ids), and parses the
            tokenizer only for a text the cache does not hold. Rerun after changing the prompt options.

            example:
              fnav-data tokenize data/r2r --tokenizer /models/Qwen3-VL-4B-Instruct/tokenizer.json"""),
    )
    t.add_argument("path")
    t.add_argument("--tokenizer", required=True, help="the model's tokenizer.json")
    t.add_argument("--system-prompt", help="the system turn (default: the released evaluation prompt)")
    t.add_argument("--no-system-prompt", action="store_true", help="prompts without a system turn")
    t.add_argument("--user-template", help="the user text after the images, with {instruction} "
                                           "(default: the released evaluation text)")
    t.add_argument("-q", "--quiet", action="store_true")
    t.set_defaults(handler=_cmd_tokenize)


def add_feature_stats_command(subcommands) -> None:
    s = subcommands.add_parser(
        "feature-stats",
        help="covariance, eigendecomposition and whitening matrix of a complete feature cache",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            output, beside stats.npy in DIR/features/NAME/: covariance.npy (float32 [dim, dim], ddof 0),
            eigenvalues.npy (float64 [dim], descending), eigenvectors.npy (float32 [dim, dim], one per
            row) and whitening.npy (float32 [dim, dim], W = V diag(1/sqrt(eigenvalue + eps)) V^T), with
            their checksums, eps, the row count and the dataset id in meta.json. Every row is checked
            against its checksum as it is read; the output is identical at any --threads.

            example:
              fnav-data feature-stats data/r2r vggt --eps 1e-4"""),
    )
    s.add_argument("path")
    s.add_argument("name", help="the feature cache (features/NAME)")
    s.add_argument("--eps", type=float, default=_core.DEFAULT_STATS_EPS,
                   help="added to each eigenvalue before the inverse square root (default %(default)s)")
    s.add_argument("--threads", type=int, default=_core.DEFAULT_STATS_THREADS,
                   help="threads (default %(default)s: one per core); output is identical at any count")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    s.set_defaults(handler=_cmd_feature_stats)


def add_synth_world_command(subcommands) -> None:
    w = subcommands.add_parser(
        "synth-world", help="a procedural indoor world: expert episodes in the VLN-CE and StreamVLN layouts",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Generate houses (rooms off a hallway, doors, coloured walls, landmark objects), expert
            routes on the free-space grid with VLN-CE's actions (0.25 m forward, 15 degree turns,
            collisions), templated instructions that name rooms, landmarks and turns, and the
            frames along each route, rendered by ray casting. Written in the real VLN-CE layout
            (episodes json.gz, _gt.json.gz, step_NNNN_ACTION frames) and, for the train split, the
            StreamVLN layout; world.json lets fnav_data.world.WorldEnvironment (closed loop) and
            `fnav-train eval --world` replay it. Deterministic by --seed at any --workers.
            val_unseen episodes are in held-out houses."""),
        epilog=textwrap.dedent("""\
            example:
              fnav-data synth-world worlds/w0 --episodes train=160,val_seen=24,val_unseen=40
              fnav-data build-shards --source vlnce:worlds/w0/vlnce/train/train.json.gz,frames=worlds/w0/frames/train \\
                  --out datasets/w0-train"""))
    w.add_argument("out", help="the directory to write (empty or absent, unless --overwrite)")
    from fnav_data.world.generate import WorldOptions

    world = WorldOptions()  # the defaults' one home
    episodes = ",".join(f"{split}={n}" for split, n in world.episodes.items())
    w.add_argument("--episodes", type=_split_counts, default=dict(world.episodes), metavar="SPLIT=N,...",
                   help=f"episodes per split: train, val_seen, val_unseen (default {episodes})")
    w.add_argument("--seed", type=int, default=world.seed, help="the world's seed (default %(default)s)")
    w.add_argument("--train-houses", type=int, default=world.train_houses,
                   help="houses of train and val_seen (default %(default)s)")
    w.add_argument("--unseen-houses", type=int, default=world.unseen_houses,
                   help="held-out houses of val_unseen (default %(default)s)")
    w.add_argument("--rooms", type=_pair(int), default=world.rooms, metavar="ROWSxCOLUMNS",
                   help="rooms per house: 1 or 2 rows off the hallway (default {}x{})".format(*world.rooms))
    w.add_argument("--size", type=_pair(int), default=(world.width, world.height), metavar="WxH",
                   help=f"frame size (default {world.width}x{world.height})")
    w.add_argument("--path-m", type=_pair(float), default=world.path_m, metavar="LO,HI",
                   help="geodesic start-goal distance in metres (default {:g},{:g})".format(*world.path_m))
    w.add_argument("--image-format", choices=("png", "jpeg"), default=world.image_format,
                   help="frame files (default png: the closed loop renders the same pixels)")
    w.add_argument("--no-streamvln", action="store_true", help="do not write the StreamVLN copy of the train split")
    w.add_argument("--no-sliding", action="store_true",
                   help="a blocked forward step leaves the agent where it is (RxR-Habitat's rule) instead of "
                        "sliding along the wall (Habitat's default, R2R-CE's)")
    w.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    w.add_argument("--overwrite", action="store_true", help="replace OUT if it holds files")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    w.set_defaults(handler=_cmd_synth_world)


def add_make_sample_command(subcommands) -> None:
    m = subcommands.add_parser("make-sample",
                               help="write the built-in synthetic sample sources (VLN-CE, StreamVLN, chat)")
    m.add_argument("out")
    m.add_argument("--print-sources", action="store_true",
                   help="also print each --source spec on its own line (stderr)")
    m.set_defaults(handler=_cmd_make_sample)


#: Every subcommand's registration (each sets its ``handler``), in the order --help lists them.
COMMANDS: list[Callable] = [
    add_build_shards_command,
    add_merge_command,
    add_inspect_command,
    add_verify_command,
    add_export_command,
    add_encode_features_command,
    add_tokenize_command,
    add_feature_stats_command,
    add_synth_world_command,
    add_make_sample_command,
    add_view_command,
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Turn VLN trajectories into MCAP training shards with a memory-mapped sample index.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            typical flow:
              fnav-data make-sample /tmp/fnav-sample            # synthetic inputs in the real layouts
              fnav-data synth-world /tmp/fnav-world             # a navigable world with expert episodes
              fnav-data build-shards --source ... --out DIR     # shards + index + manifest
              fnav-data merge PART... --out DIR                 # join a partitioned build (--part I/N)
              fnav-data inspect DIR                             # what is in it
              fnav-data encode-features DIR --encoder NAME      # pooled spatial-feature targets
              fnav-data feature-stats DIR NAME                  # their covariance and whitening
              fnav-data verify DIR                              # every CRC and index entry
              fnav-data export DIR --format futurenav-json OUT.json
            run `fnav-data COMMAND --help` for each command's options.

            SIGINT (Ctrl-C) or SIGTERM stops a command, saying where (exit 130 or 143); build-shards, merge
            and encode-features, stopped or failing (a full disk), leave their output complete or absent."""),
    )
    p.add_argument("--version", action="version", version=f"fnav-data {_core.__version__}")
    subcommands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in COMMANDS:
        register(subcommands)
    return p


#: The command-line flag of each library option that errors name (OptionError.option).
_FLAGS = {
    "sources": "--source", "out": "--out", "max_history": "--max-history", "on_error": "--on-error",
    "shard_bytes": "--shard-size", "workers": "--workers", "name": "--name", "block_frames": "--block-frames",
    "threads": "--threads", "batch": "--batch", "eps": "--eps",
}


#: A full disk (or quota): what was being written is removed, and a rerun with space does the rest.
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)

#: What rerunning the same command does after a stop or a full disk, per command.
_RERUN = {
    "build-shards": "a build starts again from the beginning (and writes the same bytes)",
    "merge": "the parts are untouched",
    "encode-features": "it keeps the blocks already encoded and encodes the others",
}

#: The signals that stop a command at a safe point; its exit status is then 128 + the signal's
#: number, as a shell reports a process the signal ended (130 for SIGINT, 143 for SIGTERM).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _describe(e: BaseException) -> str:
    """The message, with a library option named by its flag."""
    if isinstance(e, errors.OptionError) and e.option in _FLAGS:
        return f"{_FLAGS[e.option]}: {e.detail}"
    if isinstance(e, OSError) and e.errno in _NO_SPACE:
        return f"{e.filename}: {os.strerror(e.errno)} ({errno.errorcode[e.errno]})"
    return str(e)


def _existing_ancestor(path: str) -> Path:
    """``path`` or its nearest ancestor that exists (what a failed write removed is gone)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _part_holding(file: str | None, parts: list[str]) -> str | None:
    """The part (of ``merge``'s) that ``file`` lies in, if any."""
    if not file:
        return None
    resolved = Path(file).resolve()
    return next((part for part in parts if resolved.is_relative_to(Path(part).resolve())), None)


def _hint(e: BaseException, args: argparse.Namespace) -> str | None:
    """What to do next, in terms of this command line (the library's messages name no flags)."""
    path = getattr(args, "path", None) or getattr(args, "out", None) or "DIR"
    if isinstance(e, OSError) and e.errno in _NO_SPACE:
        then = f"; {_RERUN[args.command]}" if args.command in _RERUN else ""
        where = _existing_ancestor(e.filename) if e.filename else path
        return f"free space on the file system of {where}, then rerun the same command{then}"
    if isinstance(e, errors.InputError) and getattr(args, "on_error", None) == "fail":
        return "fix the input, or pass --on-error skip to leave bad episodes out (they are listed)"
    if isinstance(e, errors.DatasetExistsError):
        return "pass --overwrite to replace it"
    if isinstance(e, errors.OptionError) and e.option == "name" and args.command == "encode-features":
        return "choose another --name, or pass --overwrite to replace the cache"
    if isinstance(e, errors.NotFoundError) and e.what == "feature statistics":
        return f"compute them with `fnav-data feature-stats {path} {e.name}`"
    if isinstance(e, errors.UsageError) and args.command == "feature-stats":  # an unfinished cache
        return f"finish it with `fnav-data encode-features {path} --encoder ENCODER --name {args.name}` (it resumes)"
    if isinstance(e, errors.NotFoundError) and e.what == "feature cache":
        return f"make it with `fnav-data encode-features {path} --encoder ENCODER --name {e.name}`"
    if isinstance(e, errors.CorruptDatasetError):
        damaged_part = _part_holding(e.file, getattr(args, "parts", None) or [])
        if damaged_part is not None:
            return (f"`fnav-data verify {damaged_part}` lists every damaged file of that part; rebuild it with "
                    f"its `build-shards ... --part` command, then merge again")
        if e.problem in ("stale", "unverifiable") and args.command == "encode-features":
            return "pass --overwrite to encode the cache afresh"
        if e.problem == "unverifiable":
            return "rebuild it with `fnav-data build-shards ... --overwrite`"
        return f"`fnav-data verify {path}` lists every damaged file"
    if isinstance(e, errors.NotADatasetError):
        return "build one with `fnav-data build-shards --source ... --out DIR`"
    return None


class _StopOnSignals:
    """While a command runs, SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main thread
    (a long native call stops at its next safe point, see ``fnav_data.errors.Interrupted``) and are
    recorded; after the first, both are back to their default, so a second one ends the process
    at once (as a kill would, which leaves the output sound too)."""

    def __init__(self):
        self.received: list[int] = []
        self._previous: dict[int, object] = {}

    def _on_signal(self, signum, frame) -> None:
        self.received.append(signum)
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_DFL)
        raise KeyboardInterrupt

    def __enter__(self) -> _StopOnSignals:
        if threading.current_thread() is threading.main_thread():  # only it may set handlers
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)

    def report(self, e: KeyboardInterrupt, args: argparse.Namespace) -> int:
        """Prints where the command stopped and what a rerun does; returns the exit status."""
        signum = self.received[0] if self.received else signal.SIGINT
        name = signal.Signals(signum).name
        if not isinstance(e, errors.Interrupted):  # not inside a stoppable call: nothing to say of it
            print(f"{PROG}: {name} received", file=sys.stderr)
            return 128 + signum
        print(f"{PROG}: {name} received: {e}", file=sys.stderr)
        if args.command in _RERUN:
            print(f"{PROG}: hint: rerun the same command; {_RERUN[args.command]}", file=sys.stderr)
        return 128 + signum


def main(argv: list[str] | None = None) -> int:
    """Runs one subcommand; its exit code: 1 on an error, with its message and what to do next;
    128 + the signal's number when SIGINT or SIGTERM stopped it."""
    args = build_parser().parse_args(argv)
    stop = _StopOnSignals()
    try:
        with stop:
            return args.handler(args)
    except KeyboardInterrupt as e:
        return stop.report(e, args)
    except (errors.FnavError, OSError, ValueError, TypeError) as e:
        print(f"{PROG}: error: {_describe(e)}", file=sys.stderr)
        hint = _hint(e, args)
        if hint:
            print(f"{PROG}: hint: {hint}", file=sys.stderr)
        return 1
