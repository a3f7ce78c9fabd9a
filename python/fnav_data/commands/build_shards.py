"""``fnav-data build-shards``: a dataset from one or more sources (``fnav_data.shards.build_shards``)."""

from __future__ import annotations

import argparse

from fnav_data import _core
from fnav_data.commands.common import TqdmProgress, human_bytes, parse_bytes, size_flag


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


def add_build_shards_command(subcommands) -> None:
    b = subcommands.add_parser("build-shards", help="build a dataset from one or more sources",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG_BUILD)
    b.add_argument("--source", action="append", required=True, metavar="KIND:PATH[,k=v...]",
                   help="an input source (repeatable; see below)")
    b.add_argument("--out", required=True, help="output dataset directory")
    b.add_argument("--workers", type=int, default=_core.DEFAULT_WORKERS,
                   help="threads (default %(default)s: one per core); output is identical at any count")
    b.add_argument("--shard-size", type=parse_bytes, default=_core.DEFAULT_SHARD_BYTES, metavar="SIZE",
                   help=f"target shard size, e.g. 512M or 2G (default {size_flag(_core.DEFAULT_SHARD_BYTES)}); "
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


def _cmd_build(args) -> int:
    from fnav_data.shards import build_shards

    progress = TqdmProgress(not args.quiet)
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
        f"in {c['shards']} shard(s), {human_bytes(c['frame_bytes'] + c['text_bytes'])}"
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
