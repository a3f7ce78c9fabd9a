"""Synthetic inputs of any size from the command line, for benchmarks and by-hand checks:

    python -m fnav_data.testing.write_inputs OUT --kind vlnce --episodes 1000 --size 640x480

Deterministic: the same arguments and seed give byte-identical files."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable

from fnav_data.conventions import source_spec
from fnav_data.synthetic import write_chat, write_sample, write_streamvln, write_vlnce


def _parse_size(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 640x480, got {s!r}") from None


def _parse_range(s: str) -> tuple[int, int]:
    try:
        lo, hi = s.split(",") if "," in s else (s, s)
        return int(lo), int(hi)
    except ValueError:
        raise argparse.ArgumentTypeError(f"episode length must look like 40,60, got {s!r}") from None


def main(argv: Iterable[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m fnav_data.testing.write_inputs",
        description="Write synthetic VLN inputs (VLN-CE R2R/RxR, StreamVLN, chat JSON/JSONL). "
        "Deterministic: same arguments and seed give byte-identical files.",
    )
    p.add_argument("out", help="output directory")
    p.add_argument("--kind", choices=["sample", "vlnce", "rxr", "streamvln", "chat"], default="sample")
    p.add_argument("--episodes", type=int, default=5, help="episodes (videos for streamvln)")
    p.add_argument("--size", type=_parse_size, default=(640, 480), help="frame size WxH (default 640x480)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["jpeg", "png"], default="jpeg", help="frame image format")
    p.add_argument("--frames", choices=["steps", "streamvln", "none"], default="steps", help="vlnce/rxr frame layout")
    p.add_argument("--split", default="val_seen")
    p.add_argument("--test-split", action="store_true", help="vlnce/rxr: no goals/reference_path/info/gt")
    p.add_argument("--episode-len", type=_parse_range, default=(6, 20), help="frames per episode LO,HI (inclusive)")
    p.add_argument("--pool-size", type=int, default=None,
                   help="render this many distinct frames and tag copies (0: render every frame; default: auto)")
    p.add_argument("--jsonl", action="store_true", help="chat: write train.jsonl")
    p.add_argument("--id-style", choices=["steps", "numbered"], default="steps", help="chat frame names")
    a = p.parse_args(None if argv is None else list(argv))
    common = dict(image_format=a.format, size=a.size, seed=a.seed, episode_len=a.episode_len, pool_size=a.pool_size)
    if a.kind == "sample":
        for spec in write_sample(a.out):
            print(spec)
    elif a.kind in ("vlnce", "rxr"):
        fx = write_vlnce(a.out, n_episodes=a.episodes, split=a.split, test_split=a.test_split,
                         frames=None if a.frames == "none" else a.frames, rxr=a.kind == "rxr", **common)
        print(source_spec("vlnce", fx.episodes_path, gt=fx.gt_path, frames=fx.frames_root))
        print(f"# {len(fx.episode_ids)} episodes, {fx.n_frames} frames, {fx.frame_bytes / 1e6:.1f} MB", file=sys.stderr)
    elif a.kind == "streamvln":
        fx = write_streamvln(a.out, n_videos=a.episodes, **common)
        print(source_spec("streamvln", fx.dataset_root))
        print(f"# {len(fx.videos)} videos, {fx.n_frames} frames, {fx.frame_bytes / 1e6:.1f} MB", file=sys.stderr)
    else:
        fx = write_chat(a.out, n_episodes=a.episodes, jsonl=a.jsonl, id_style=a.id_style, **common)
        print(source_spec("chat", fx.path))
        print(f"# {len(fx.records)} records, {fx.n_frames} frames, {fx.frame_bytes / 1e6:.1f} MB", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
