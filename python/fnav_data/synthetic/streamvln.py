"""A synthetic StreamVLN trajectory dataset: ``annotations.json`` and ``images/<name>/rgb/NNN.jpg``."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

from fnav_data.conventions import derived_rng, write_text
from fnav_data.synthetic import streams
from fnav_data.synthetic.episodes import make_episode, make_instruction, scan_names
from fnav_data.synthetic.frames import FrameSource


@dataclass
class StreamVlnFixture:
    dataset_root: str
    annotations_path: str
    videos: list  # the annotations' "video" values, "images/<name>", in file order
    actions: dict  # video -> per-frame actions ending in STOP (the file's list is [-1] + these[:-1])
    instructions: dict  # video -> list of instructions
    ids: dict = field(default_factory=dict)  # video -> annotation id
    frames: dict = field(default_factory=dict)  # video -> frame paths in order
    raw_actions: dict = field(default_factory=dict)  # video -> the "actions" list as written
    n_frames: int = 0
    frame_bytes: int = 0


def write_streamvln(
    root,
    *,
    n_videos=4,
    instructions_per_video=2,
    numbering_start=0,
    image_format="jpeg",
    size=(640, 480),
    seed=0,
    episode_len=(6, 20),
    dataset="R2R",
    quality=90,
    pool_size=None,
) -> StreamVlnFixture:
    """Write a StreamVLN trajectory dataset ``{root}/{dataset}/``.

    ``annotations.json`` = ``[{"id", "video": "images/<name>", "instructions": [...],
    "actions": [-1, a1..aT]}]`` with ``len(actions) == n_frames``; ``actions[k]`` is the action
    taken after frame ``k-1``; the STOP after the last frame is implied (not in the list).
    Frames: ``images/<name>/rgb/NNN.{ext}`` numbered from ``numbering_start``.
    """
    root = os.fspath(root)
    ds_root = os.path.join(root, dataset)
    scans = scan_names(seed)
    eps = [make_episode(seed, i, episode_len, scans) for i in range(int(n_videos))]
    total = sum(len(ep.actions) for ep in eps)
    src = FrameSource(seed, size, image_format, quality, pool_size, total)
    fx = StreamVlnFixture(ds_root, os.path.join(ds_root, "annotations.json"), [], {}, {})
    ann = []
    g = 0
    for ep in eps:
        name = f"{ep.scan}_{dataset.lower()}_{ep.index:06d}"
        video = f"images/{name}"
        instrs = [ep.instruction] + [
            make_instruction(derived_rng(seed, streams.EPISODE, ep.index, 10 + j))
            for j in range(1, int(instructions_per_video))
        ]
        raw = [-1] + list(ep.actions[:-1])
        ann.append({"id": ep.index, "video": video, "instructions": instrs, "actions": raw})
        d = os.path.join(ds_root, "images", name, "rgb")
        os.makedirs(d, exist_ok=True)
        paths = []
        for t in range(len(ep.actions)):
            fname = f"{t + int(numbering_start):03d}.{src.ext}"
            p = os.path.join(d, fname)
            src.write(p, ep.index, t, g, f"fnav-synth streamvln {video}/rgb/{fname}")
            paths.append(p)
            g += 1
        fx.videos.append(video)
        fx.actions[video] = list(ep.actions)
        fx.raw_actions[video] = raw
        fx.instructions[video] = instrs
        fx.ids[video] = ep.index
        fx.frames[video] = paths
    write_text(fx.annotations_path, json.dumps(ann, ensure_ascii=False, indent=2) + "\n")
    fx.n_frames, fx.frame_bytes = src.n_written, src.bytes_written
    return fx
