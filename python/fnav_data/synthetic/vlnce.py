"""A synthetic VLN-CE split (R2R, or RxR): episodes, ground truth and rendered frames, in the real files' layout."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from fnav_data._core import ACTION_NAMES
from fnav_data.conventions import (
    GOAL_RADIUS_M,
    R2R_TOKEN_PAD,
    derived_rng,
    float32,
    instruction_tokens,
    write_json_gz,
    yaw_quaternion,
)
from fnav_data.synthetic import streams
from fnav_data.synthetic.episodes import forward_locations, make_episode, r2r_vocab, scan_names
from fnav_data.synthetic.frames import FrameSource


@dataclass
class VlnceFixture:
    episodes_path: str
    gt_path: str | None
    frames_root: str | None
    episode_ids: list  # as in the file: int (R2R) or str (RxR)
    actions: dict  # episode_id -> per-frame actions, ending in STOP (also for test splits)
    instructions: dict  # episode_id -> instruction_text
    languages: dict  # episode_id -> instruction.language (RxR only; empty for R2R)
    frames: dict = field(default_factory=dict)  # episode_id -> frame paths in step order
    n_frames: int = 0
    frame_bytes: int = 0


def write_vlnce(
    root,
    *,
    n_episodes=5,
    split="val_seen",
    frames="steps",
    image_format="jpeg",
    size=(640, 480),
    seed=0,
    test_split=False,
    rxr=False,
    languages=("en-US", "en-IN", "hi-IN"),
    episode_len=(6, 20),
    quality=90,
    pool_size=None,
) -> VlnceFixture:
    """Write a VLN-CE split (R2R, or RxR with ``rxr=True``) with ground truth and frames.

    Files: ``{root}/episodes/{split}/{split}.json.gz`` (RxR: ``{split}_guide.json.gz``), the
    ground truth beside it (``{split}_gt.json.gz``; RxR: ``{split}_guide_gt.json.gz``, as in
    RxR_VLNCE_v0) unless ``test_split``, and frames under ``{root}/frames/{split}/`` in the
    ``frames="steps"`` (``{id}/step_{NNNN}_{ACTION}.{ext}``) or ``"streamvln"``
    (``{id}/rgb/NNN.{ext}``) layout, or none with ``frames=None``. Test splits still get frames
    if asked (their actions exist only in the returned fixture).
    """
    if frames not in ("steps", "streamvln", None):
        raise ValueError(f"frames must be 'steps', 'streamvln' or None, got {frames!r}")
    root = os.fspath(root)
    ep_dir = os.path.join(root, "episodes", split)
    os.makedirs(ep_dir, exist_ok=True)
    scans = scan_names(seed)
    langs = tuple(languages) if rxr else ("en",)
    eps = [make_episode(seed, i, episode_len, scans, langs[i % len(langs)]) for i in range(int(n_episodes))]

    vocab = None if rxr else r2r_vocab()
    episodes_json, gt_json = [], {}
    fx = VlnceFixture("", None, None, [], {}, {}, {})
    for ep in eps:
        eid = str(ep.index + 1) if rxr else ep.index + 1
        locs = forward_locations(ep.start, ep.yaw, ep.actions)
        n_fwd = len(locs) - 1
        text = ep.instruction
        if not rxr and derived_rng(seed, streams.EPISODE, ep.index, 2).random() < 0.3:
            text += " "  # many real R2R instructions end in a space
        k = min(len(locs), 5 + ep.index % 3)
        ref = [locs[int(j)] for j in np.unique(np.round(np.linspace(0, len(locs) - 1, k)).astype(int))]
        geo = sum(math.dist(a, b) for a, b in zip(ref, ref[1:]))
        if rxr:
            words = text.split()
            instruction = {
                "instruction_id": str(ep.index + 1),
                "language": ep.language,
                "annotator_id": str(int(derived_rng(seed, streams.EPISODE, ep.index, 3).integers(0, 200))),
                "edit_distance": round(float(derived_rng(seed, streams.EPISODE, ep.index, 4).uniform(0.02, 0.3)), 6),
                "timed_instruction": [
                    {"end_time": round(0.4 * (j + 1), 3), "word": w, "start_time": round(0.4 * j, 3)}
                    for j, w in enumerate(words)
                ],
                "instruction_text": text,
            }
        else:
            ids = [vocab["word2idx_dict"].get(w, 1) for w in instruction_tokens(text)][:R2R_TOKEN_PAD]
            instruction = {"instruction_text": text, "instruction_tokens": ids + [0] * (R2R_TOKEN_PAD - len(ids))}
        e = {
            "episode_id": eid,
            "trajectory_id": ep.trajectory_id,
            "scene_id": f"mp3d/{ep.scan}/{ep.scan}.glb",
            "start_position": [float32(v) for v in ep.start],
            "start_rotation": yaw_quaternion(ep.yaw),
        }
        if not test_split:
            e["info"] = {"geodesic_distance": float32(geo)}
            e["goals"] = [{"position": list(locs[-1]), "radius": GOAL_RADIUS_M}]
        e["instruction"] = instruction
        if not test_split:
            e["reference_path"] = ref
            gt_json[str(eid)] = {"locations": locs, "actions": list(ep.actions), "forward_steps": n_fwd}
        episodes_json.append(e)
        fx.episode_ids.append(eid)
        fx.actions[eid] = list(ep.actions)
        fx.instructions[eid] = text
        if rxr:
            fx.languages[eid] = ep.language

    base = f"{split}_guide" if rxr else split
    fx.episodes_path = os.path.join(ep_dir, f"{base}.json.gz")
    top = {"episodes": episodes_json}
    if vocab is not None:
        top["instruction_vocab"] = vocab
    write_json_gz(fx.episodes_path, top)
    if not test_split:
        fx.gt_path = os.path.join(ep_dir, f"{base}_gt.json.gz")
        write_json_gz(fx.gt_path, gt_json)

    if frames is not None:
        fx.frames_root = os.path.join(root, "frames", split)
        total = sum(len(ep.actions) for ep in eps)
        src = FrameSource(seed, size, image_format, quality, pool_size, total)
        g = 0
        for ep, eid in zip(eps, fx.episode_ids):
            d = os.path.join(fx.frames_root, str(eid))
            if frames == "streamvln":
                d = os.path.join(d, "rgb")
            os.makedirs(d, exist_ok=True)
            paths = []
            for t, a in enumerate(ep.actions):
                name = f"step_{t:04d}_{ACTION_NAMES[a]}.{src.ext}" if frames == "steps" else f"{t:03d}.{src.ext}"
                p = os.path.join(d, name)
                src.write(p, ep.index, t, g, f"fnav-synth vlnce {split}/{eid}/{name}")
                paths.append(p)
                g += 1
            fx.frames[eid] = paths
        fx.n_frames, fx.frame_bytes = src.n_written, src.bytes_written
    return fx
