"""``fnav-data inspect``: what a dataset holds, or one sample's chat text and frames."""

from __future__ import annotations

import json

from fnav_data.commands.common import human_bytes


def add_inspect_command(subcommands) -> None:
    i = subcommands.add_parser("inspect",
                               help="sources, counts, bytes, actions, episode lengths, shards, skipped episodes")
    i.add_argument("path")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.add_argument("--sample", type=int, metavar="N", help="print sample N's chat text and frame list instead")
    i.set_defaults(handler=_cmd_inspect)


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


def _print_inspection(info: dict) -> None:
    c = info["counts"]
    print(f"dataset {info['path']}  (id {info['dataset_id']})")
    print(f"  episodes {c['episodes']}  samples {c['samples']}  frames {c['frames']}  trajectories {c['trajectories']}")
    print(f"  bytes    {human_bytes(info['total_bytes'])} on disk: frames {human_bytes(c['frame_bytes'])}, "
          f"text {human_bytes(c['text_bytes'])}")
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
        print(f"  {s['file']}  {human_bytes(s['bytes']):>9}  {s['episodes']} episodes  {s['samples']} samples  "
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
