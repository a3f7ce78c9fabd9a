"""A synthetic per-step chat training file (JanusVLN/FutureNav), JSON or JSONL, and its images."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

from fnav_data._core import ACTION_NAMES, DEFAULT_MAX_HISTORY, DEFAULT_PROMPT
from fnav_data.conventions import derived_rng, write_text
from fnav_data.synthetic import streams
from fnav_data.synthetic.episodes import history_indices, make_episode, scan_names
from fnav_data.synthetic.frames import FrameSource


@dataclass
class ChatFixture:
    path: str
    images_root: str
    records: list  # as written, in file order
    episodes: dict  # episode name -> per-frame actions ending in STOP
    instructions: dict = field(default_factory=dict)  # episode name -> instruction
    frames: dict = field(default_factory=dict)  # episode name -> image paths (relative to root)
    n_frames: int = 0
    frame_bytes: int = 0


def write_chat(
    root,
    *,
    n_episodes=3,
    jsonl=False,
    id_style="steps",
    image_format="jpeg",
    size=(640, 480),
    seed=0,
    max_history=DEFAULT_MAX_HISTORY,
    episode_len=(6, 20),
    shuffle=False,
    quality=90,
    pool_size=None,
) -> ChatFixture:
    """Write a JanusVLN/FutureNav per-step chat file ``{root}/train.json`` (``train.jsonl`` with
    ``jsonl=True``) and its images under ``{root}/images/<episode>/``.

    One record per step: ``{"id": "<episode>/<frame file>", "images": [history..., current],
    "conversations": [{"from": "human", "value": "<image>\\n"*k + prompt}, {"from": "gpt",
    "value": ACTION}]}``. ``id_style="steps"`` names frames ``step_{NNNN}_{ACTION}.{ext}``,
    ``"numbered"`` names them ``NNN.{ext}``. ``shuffle=True`` writes the records in a
    deterministic shuffled order (to test regrouping).
    """
    if id_style not in ("steps", "numbered"):
        raise ValueError(f"id_style must be 'steps' or 'numbered', got {id_style!r}")
    root = os.fspath(root)
    scans = scan_names(seed)
    eps = [make_episode(seed, i, episode_len, scans) for i in range(int(n_episodes))]
    total = sum(len(ep.actions) for ep in eps)
    src = FrameSource(seed, size, image_format, quality, pool_size, total)
    fx = ChatFixture(os.path.join(root, "train.jsonl" if jsonl else "train.json"), os.path.join(root, "images"), [], {})
    g = 0
    for ep in eps:
        name = str(100 + 7 * ep.index) if id_style == "numbered" else str(ep.index + 1)
        d = os.path.join(fx.images_root, name)
        os.makedirs(d, exist_ok=True)
        files = []
        for t, a in enumerate(ep.actions):
            fname = f"step_{t:04d}_{ACTION_NAMES[a]}.{src.ext}" if id_style == "steps" else f"{t:03d}.{src.ext}"
            src.write(os.path.join(d, fname), ep.index, t, g, f"fnav-synth chat {name}/{fname}")
            files.append(fname)
            g += 1
        rel = [f"images/{name}/{f}" for f in files]
        instruction = ep.instruction
        for t, a in enumerate(ep.actions):
            imgs = [rel[j] for j in history_indices(t, max_history)]
            fx.records.append({
                "id": f"{name}/{files[t]}",
                "images": imgs,
                "conversations": [
                    {"from": "human",
                     "value": "<image>\n" * len(imgs) + DEFAULT_PROMPT.format(instruction=instruction)},
                    {"from": "gpt", "value": ACTION_NAMES[a]},
                ],
            })
        fx.episodes[name] = list(ep.actions)
        fx.instructions[name] = instruction
        fx.frames[name] = rel
    if shuffle:
        perm = derived_rng(seed, streams.SHUFFLE).permutation(len(fx.records))
        fx.records = [fx.records[int(i)] for i in perm]
    os.makedirs(root, exist_ok=True)
    if jsonl:
        write_text(fx.path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in fx.records))
    else:
        write_text(fx.path, json.dumps(fx.records, ensure_ascii=False, indent=2) + "\n")
    fx.n_frames, fx.frame_bytes = src.n_written, src.bytes_written
    return fx
