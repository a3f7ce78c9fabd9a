"""Synthetic VLN inputs for tests, the demo and benchmarks.

Writes small (or, for benchmarks, large) datasets in the three input layouts the readers
accept (DESIGN.md §3), with the exact field layout of the real files:

* VLN-CE episodes (R2R ``{split}.json.gz`` with ``instruction_vocab``, or RxR
  ``{split}_guide.json.gz``), ground truth ``*_gt.json.gz`` and rendered frames in the
  ``step_{NNNN}_{ACTION}`` or the StreamVLN ``rgb/NNN`` layout (:func:`write_vlnce`);
* StreamVLN trajectory data, ``annotations.json`` + ``images/<name>/rgb/NNN.jpg``
  (:func:`write_streamvln`);
* per-step chat training files (JanusVLN/FutureNav), JSON or JSONL (:func:`write_chat`);
* InternData-N1 VLN-CE scenes in the LeRobot v2.1 layout (:func:`write_lerobot`);
* the built-in demo dataset, all three at once (:func:`write_sample`).

The VLN-CE facts and file conventions these writers share with the built-in world live in
:mod:`fnav_data.conventions`; this module holds the synthetic content (frames, actions,
instructions) and the fixtures' writers.

Every writer is deterministic: the same arguments and seed give byte-identical files (no time
stamps, gzip ``mtime=0``, a fixed key order). Episodes are *prefix-stable*: episode ``i`` depends
only on ``(seed, i)``, so ``n_episodes=1000`` writes exactly the first 1000 episodes of
``n_episodes=2000`` (frame contents too when ``pool_size`` is given explicitly).

Frames are real JPEG/PNG files (gradient, shapes, low-frequency texture and fine noise) that a
640×480 quality-90 JPEG encodes to ~40–60 KB, like a real render. For large runs a pool of
distinct frames is rendered once and every file is made unique cheaply: a JPEG COM segment (or a
PNG ``tEXt`` chunk) carrying the frame's id, so files differ byte-wise and still decode.

Why one module of ~900 lines: the writers of the five layouts share one synthetic content (frames,
actions, instructions, scans, prefix-stable episodes); each writer is one function.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import struct
import sys
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageChops, ImageDraw

from fnav_data._core import (
    ACTION_NAMES,
    DEFAULT_MAX_HISTORY,
    DEFAULT_PROMPT,
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
)
from fnav_data.conventions import (
    FORWARD_STEP_M,
    GOAL_RADIUS_M,
    R2R_TOKEN_PAD,
    TURN_ANGLE_DEG,
    derived_rng,
    float32,
    instruction_tokens,
    instruction_vocab,
    source_spec,
    write_json_gz,
    yaw_quaternion,
)

__all__ = [
    "STOP",
    "MOVE_FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "ACTION_NAMES",
    "PROMPT_TEMPLATE",
    "make_frame",
    "make_actions",
    "history_indices",
    "tag_image",
    "VlnceFixture",
    "StreamVlnFixture",
    "ChatFixture",
    "LeRobotFixture",
    "write_vlnce",
    "write_streamvln",
    "write_chat",
    "write_lerobot",
    "write_sample",
    "main",
]

#: The evaluation prompt of the released agent (user turn after the images).
PROMPT_TEMPLATE = DEFAULT_PROMPT

_EXT = {"jpeg": "jpg", "png": "png"}

# Namespaces for derived random streams (so adding a stream never shifts another one).
_NS_EPISODE = 1
_NS_FRAME = 2
_NS_POOL = 3
_NS_SCENES = 4
_NS_SHUFFLE = 5
_NS_VOCAB = 6

def _fmt(image_format: str) -> str:
    f = image_format.lower()
    if f in ("jpg", "jpeg"):
        return "jpeg"
    if f == "png":
        return "png"
    raise ValueError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")


# --------------------------------------------------------------------------------------------
# Frames


def _render(rng: np.random.Generator, size: tuple[int, int]) -> Image.Image:
    """A smooth-ish synthetic "room": ceiling/wall/floor gradient, texture, shapes, fine noise."""
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ValueError(f"size must be positive, got {size!r}")
    sw, sh = max(4, (w + 1) // 2), max(4, (h + 1) // 2)  # build at half size, upsample (soft edges)
    top = rng.uniform(120, 235, 3)
    mid = rng.uniform(60, 200, 3)
    bot = rng.uniform(30, 150, 3)
    hz = rng.uniform(0.45, 0.65)
    y = np.linspace(0.0, 1.0, sh, dtype=np.float32)[:, None]
    t1 = np.clip(y / hz, 0, 1)
    t2 = np.clip((y - hz) / (1 - hz), 0, 1)
    col = np.where(y < hz, top * (1 - t1) + mid * t1, mid * (1 - t2) + bot * t2).astype(np.float32)
    xg = np.linspace(-1.0, 1.0, sw, dtype=np.float32)[None, :, None]
    img = col[:, None, :] * (1.0 - np.float32(0.15 * rng.uniform(-1, 1)) * xg)
    lo = rng.normal(0.0, 10.0, (max(2, sh // 12), max(2, sw // 12), 3))
    lo_im = Image.fromarray(np.clip(lo + 128.0, 0, 255).astype(np.uint8)).resize((sw, sh), Image.BILINEAR)
    img = img + (np.asarray(lo_im, dtype=np.float32) - 128.0)
    im = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(im)
    for _ in range(int(rng.integers(4, 9))):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x0, y0 = rng.uniform(-0.1, 1.0) * sw, rng.uniform(0.0, 1.0) * sh
        x1, y1 = x0 + rng.uniform(0.05, 0.4) * sw, y0 + rng.uniform(0.05, 0.5) * sh
        kind = int(rng.integers(0, 3))
        if kind == 0:
            draw.rectangle([x0, y0, x1, y1], fill=c)
        elif kind == 1:
            draw.ellipse([x0, y0, x1, y1], fill=c)
        else:
            draw.polygon([(x0, y1), ((x0 + x1) / 2, y0), (x1, y1)], fill=c)
    if (sw, sh) != (w, h):
        im = im.resize((w, h), Image.BILINEAR)
    # Fine sensor-like noise, amplitude varying per frame: sets the JPEG size (~40-60 KB at 640x480 q90).
    amp = int(rng.integers(9, 17))
    lut = ((np.arange(256, dtype=np.uint16) * amp) >> 8).astype(np.uint8)
    noise = Image.frombytes("RGB", (w, h), lut[np.frombuffer(rng.bytes(w * h * 3), np.uint8)].tobytes())
    return ImageChops.add(im, noise, 1.0, -(amp // 2))  # saturating add in C


def _encode(im: Image.Image, image_format: str, quality: int) -> bytes:
    buf = io.BytesIO()
    if image_format == "jpeg":
        im.save(buf, "JPEG", quality=int(quality))
    else:
        im.save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def make_frame(rng_or_seed, size=(640, 480), image_format="jpeg", quality=90) -> bytes:
    """One encoded frame (JPEG or PNG bytes) of synthetic content.

    ``rng_or_seed`` is a ``numpy.random.Generator`` (advanced) or an int seed. ``size`` is
    ``(width, height)``. A 640x480 quality-90 JPEG is about 40-60 KB; a PNG about 0.5 MB.
    """
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else derived_rng(int(rng_or_seed), _NS_FRAME)
    return _encode(_render(rng, size), _fmt(image_format), quality)


def tag_image(data: bytes, tag: str | bytes) -> bytes:
    """Return ``data`` with ``tag`` embedded as metadata; the image still decodes the same.

    JPEG: a COM segment right after SOI (after the JFIF APP0 segment when there is one).
    PNG: a ``tEXt`` chunk (keyword ``fnav``) just before ``IEND``.
    """
    t = tag.encode("utf-8") if isinstance(tag, str) else bytes(tag)
    if data[:2] == b"\xff\xd8":
        t = t[:65533]
        pos = 2
        if data[2:4] == b"\xff\xe0":  # keep JFIF APP0 first, as the spec wants
            pos = 4 + struct.unpack(">H", data[4:6])[0]
        seg = b"\xff\xfe" + struct.pack(">H", len(t) + 2) + t
        return data[:pos] + seg + data[pos:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if data[-12:-8] != b"\x00\x00\x00\x00" or data[-8:-4] != b"IEND":
            raise ValueError("PNG data does not end with an IEND chunk")
        body = b"tEXt" + b"fnav\x00" + t.replace(b"\x00", b" ")
        chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
        return data[:-12] + chunk + data[-12:]
    raise ValueError("not a JPEG or PNG image")


class _FrameSource:
    """Produces the bytes of frame ``(episode index, step)``: rendered one by one, or drawn from a
    pool of distinct renders and made unique with :func:`tag_image`."""

    def __init__(self, seed, size, image_format, quality, pool_size, n_frames_total):
        self.seed = int(seed)
        self.size = (int(size[0]), int(size[1]))
        self.fmt = _fmt(image_format)
        self.ext = _EXT[self.fmt]
        self.quality = int(quality)
        if pool_size is None:  # auto: distinct renders for small fixtures, a pool for big ones
            pool_size = 0 if n_frames_total <= 1024 else 128
        self.pool_size = int(pool_size)
        self._pool: list[bytes] = []
        self.bytes_written = 0
        self.n_written = 0

    def _pool_frame(self, i: int) -> bytes:
        while len(self._pool) <= i:
            k = len(self._pool)
            rng = derived_rng(self.seed, _NS_POOL, self.size[0], self.size[1], k)
            self._pool.append(_encode(_render(rng, self.size), self.fmt, self.quality))
        return self._pool[i]

    def frame(self, ep_index: int, step: int, global_index: int, tag: str) -> bytes:
        if self.pool_size > 0:
            return tag_image(self._pool_frame(global_index % self.pool_size), tag)
        rng = derived_rng(self.seed, _NS_FRAME, ep_index, step)
        return _encode(_render(rng, self.size), self.fmt, self.quality)

    def write(self, path: str, ep_index: int, step: int, global_index: int, tag: str) -> None:
        data = self.frame(ep_index, step, global_index, tag)
        with open(path, "wb") as f:
            f.write(data)
        self.bytes_written += len(data)
        self.n_written += 1


# --------------------------------------------------------------------------------------------
# Actions, trajectories, instructions


def make_actions(rng: np.random.Generator, n_frames: int) -> list[int]:
    """A plausible expert action sequence of ``n_frames`` actions (one per frame), ending in a
    single STOP: ~65% MOVE_FORWARD in runs, turns in same-direction runs (as in R2R-CE gt)."""
    n = int(n_frames)
    if n < 1:
        raise ValueError("an episode needs at least one frame")
    moves: list[int] = []
    if rng.random() < 0.6:  # orient first, like most expert paths
        moves += [int(rng.choice((TURN_LEFT, TURN_RIGHT)))] * int(rng.integers(1, 9))
    while len(moves) < n - 1:
        moves += [MOVE_FORWARD] * int(rng.integers(2, 11))
        r = rng.random()
        if r < 0.6:
            moves += [int(rng.choice((TURN_LEFT, TURN_RIGHT)))] * int(rng.integers(1, 8))
        elif r < 0.75:  # a small correction
            moves += [int(rng.choice((TURN_LEFT, TURN_RIGHT)))]
    moves = moves[: n - 1]
    if n >= 2 and MOVE_FORWARD not in moves:
        moves[-1] = MOVE_FORWARD
    return moves + [STOP]


def _locations(start: Sequence[float], yaw: float, actions: Sequence[int]) -> list[list[float]]:
    """Start plus one point per MOVE_FORWARD (0.25 m along the heading, forward is -Z)."""
    x, y, z = (float(v) for v in start)
    pts = [[float32(x), float32(y), float32(z)]]
    turn = math.radians(TURN_ANGLE_DEG)
    for a in actions:
        if a == TURN_LEFT:
            yaw += turn
        elif a == TURN_RIGHT:
            yaw -= turn
        elif a == MOVE_FORWARD:
            x -= FORWARD_STEP_M * math.sin(yaw)
            z -= FORWARD_STEP_M * math.cos(yaw)
            pts.append([float32(x), float32(y), float32(z)])
    return pts


_EN = {
    "verb": ["Walk", "Go", "Head", "Move", "Proceed", "Continue"],
    "obj": ["table", "couch", "bed", "rug", "piano", "bench", "fireplace", "painting", "sink",
            "refrigerator", "plant", "lamp", "mirror", "chair", "dresser", "door", "window",
            "staircase", "counter", "television"],
    "place": ["hallway", "kitchen", "bedroom", "bathroom", "living room", "dining room", "doorway",
              "office", "closet", "foyer", "laundry room", "balcony", "entrance"],
    "path": ["straight ahead", "forward", "past the {obj}", "through the {place}",
             "down the stairs", "up the stairs", "into the {place}", "out of the {place}",
             "towards the {obj}", "around the {obj}", "along the {place}"],
    "turn": ["turn left", "turn right", "take a sharp left", "take a slight right", "veer left",
             "make a right"],
    "stop": ["stop next to the {obj}", "wait near the {obj}", "stop in the {place}",
             "wait at the entrance to the {place}", "stop once you reach the {obj}",
             "stand in front of the {obj}"],
}
_HI = {  # Devanagari: exercises non-ASCII text in RxR-style files
    "path": ["सीधे आगे चलें", "सीढ़ियों से नीचे जाएं", "गलियारे से होकर जाएं", "रसोई में जाएं",
             "मेज़ के पास से निकलें", "दरवाज़े की ओर बढ़ें"],
    "turn": ["बाएं मुड़ें", "दाएं मुड़ें", "थोड़ा बाएं मुड़ें", "थोड़ा दाएं मुड़ें"],
    "stop": ["सोफ़े के पास रुकें", "बिस्तर के सामने रुकें", "दरवाज़े पर रुकें", "खिड़की के पास रुकें"],
}
_TE = {
    "path": ["నేరుగా ముందుకు నడవండి", "మెట్లు దిగండి", "వంటగదిలోకి వెళ్ళండి", "తలుపు వైపు వెళ్ళండి"],
    "turn": ["ఎడమవైపు తిరగండి", "కుడివైపు తిరగండి"],
    "stop": ["మంచం దగ్గర ఆగండి", "తలుపు దగ్గర ఆగండి", "కిటికీ దగ్గర ఆగండి"],
}


def _pick(rng: np.random.Generator, items: Sequence[str]) -> str:
    return items[int(rng.integers(0, len(items)))]


def _fill(rng: np.random.Generator, s: str) -> str:
    return s.replace("{obj}", _pick(rng, _EN["obj"])).replace("{place}", _pick(rng, _EN["place"]))


def _instruction(rng: np.random.Generator, language: str = "en") -> str:
    lang = language.split("-")[0].lower()
    if lang in ("hi", "te"):
        p = _HI if lang == "hi" else _TE
        parts = [_pick(rng, p["path"]), _pick(rng, p["turn"]), _pick(rng, p["path"]), _pick(rng, p["stop"])]
        sep = "। " if lang == "hi" else ". "
        return sep.join(parts[: int(rng.integers(2, 4))] + [parts[3]]) + ("।" if lang == "hi" else ".")
    sents = []
    for _ in range(int(rng.integers(1, 3))):
        clause = f"{_pick(rng, _EN['verb'])} {_fill(rng, _pick(rng, _EN['path']))}"
        if rng.random() < 0.7:
            clause += f" and {_pick(rng, _EN['turn'])}"
        sents.append(clause + ".")
    sents.append(_fill(rng, _pick(rng, _EN["stop"])).capitalize() + ".")
    return " ".join(sents)


def _vocab() -> dict:
    """An ``instruction_vocab`` with the real layout (word_list, word2idx_dict, stoi, itos, ...)."""
    words: set[str] = set()
    for key in ("verb", "obj", "place", "path", "turn", "stop"):
        for s in _EN[key]:
            words.update(instruction_tokens(s.replace("{obj}", "").replace("{place}", "")))
    for s in _EN["obj"] + _EN["place"]:
        words.update(instruction_tokens(s))
    words.update(["and", ".", ","])
    return instruction_vocab(words)


def _scan_names(seed: int, n: int = 61) -> list[str]:
    """Matterport3D-looking scan ids (11 alphanumerics), fixed per seed."""
    rng = derived_rng(seed, _NS_SCENES)
    alphabet = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))
    return ["".join(rng.choice(alphabet, 11)) for _ in range(n)]


@dataclass
class _Episode:
    index: int
    scan: str
    start: list[float]
    yaw: float
    actions: list[int]
    instruction: str
    language: str
    trajectory_id: int


def _episode(seed: int, i: int, episode_len: tuple[int, int], scans: list[str], language: str = "en") -> _Episode:
    lo, hi = int(episode_len[0]), int(episode_len[1])
    if not 1 <= lo <= hi:
        raise ValueError(f"episode_len must be (lo, hi) with 1 <= lo <= hi, got {episode_len!r}")
    rng = derived_rng(seed, _NS_EPISODE, i)
    n = int(rng.integers(lo, hi + 1))
    actions = make_actions(rng, n)
    start = [float(rng.uniform(-10, 10)), float(rng.choice([-1.6, 0.12, 0.17, 2.9, 3.4]) + rng.uniform(-0.05, 0.05)),
             float(rng.uniform(-10, 10))]
    yaw = math.radians(TURN_ANGLE_DEG) * int(rng.integers(0, 24))
    scan = scans[int(rng.integers(0, len(scans)))]
    instr_rng = derived_rng(seed, _NS_EPISODE, i, 1)
    return _Episode(i, scan, start, yaw, actions, _instruction(instr_rng, language), language,
                    int(rng.integers(1, 8000)))


def history_indices(t: int, max_history: int = DEFAULT_MAX_HISTORY) -> list[int]:
    """Frame indices shown at step ``t``: ``0..t`` if ``t <= max_history``, else
    ``floor(linspace(0, t, max_history + 1))`` (the current frame last)."""
    if max_history < 1:
        return [t]
    if t <= max_history:
        return list(range(t + 1))
    return [int(v) for v in np.floor(np.linspace(0, t, max_history + 1))]


# --------------------------------------------------------------------------------------------
# Output helpers


def _write_text(path: str, text: str) -> None:
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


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
    scans = _scan_names(seed)
    langs = tuple(languages) if rxr else ("en",)
    eps = [_episode(seed, i, episode_len, scans, langs[i % len(langs)]) for i in range(int(n_episodes))]

    vocab = None if rxr else _vocab()
    episodes_json, gt_json = [], {}
    fx = VlnceFixture("", None, None, [], {}, {}, {})
    for ep in eps:
        eid = str(ep.index + 1) if rxr else ep.index + 1
        locs = _locations(ep.start, ep.yaw, ep.actions)
        n_fwd = len(locs) - 1
        text = ep.instruction
        if not rxr and derived_rng(seed, _NS_EPISODE, ep.index, 2).random() < 0.3:
            text += " "  # many real R2R instructions end in a space
        k = min(len(locs), 5 + ep.index % 3)
        ref = [locs[int(j)] for j in np.unique(np.round(np.linspace(0, len(locs) - 1, k)).astype(int))]
        geo = sum(math.dist(a, b) for a, b in zip(ref, ref[1:]))
        if rxr:
            words = text.split()
            instruction = {
                "instruction_id": str(ep.index + 1),
                "language": ep.language,
                "annotator_id": str(int(derived_rng(seed, _NS_EPISODE, ep.index, 3).integers(0, 200))),
                "edit_distance": round(float(derived_rng(seed, _NS_EPISODE, ep.index, 4).uniform(0.02, 0.3)), 6),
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
        src = _FrameSource(seed, size, image_format, quality, pool_size, total)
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


# --------------------------------------------------------------------------------------------
# StreamVLN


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
    scans = _scan_names(seed)
    eps = [_episode(seed, i, episode_len, scans) for i in range(int(n_videos))]
    total = sum(len(ep.actions) for ep in eps)
    src = _FrameSource(seed, size, image_format, quality, pool_size, total)
    fx = StreamVlnFixture(ds_root, os.path.join(ds_root, "annotations.json"), [], {}, {})
    ann = []
    g = 0
    for ep in eps:
        name = f"{ep.scan}_{dataset.lower()}_{ep.index:06d}"
        video = f"images/{name}"
        instrs = [ep.instruction] + [
            _instruction(derived_rng(seed, _NS_EPISODE, ep.index, 10 + j))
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
    _write_text(fx.annotations_path, json.dumps(ann, ensure_ascii=False, indent=2) + "\n")
    fx.n_frames, fx.frame_bytes = src.n_written, src.bytes_written
    return fx


# --------------------------------------------------------------------------------------------
# InternData-N1 VLN-CE: LeRobot v2.1 scene roots


#: The camera settings InternData-N1 renders each episode from.
LEROBOT_CAMERAS = ("125cm_0deg", "125cm_30deg", "125cm_45deg", "60cm_15deg", "60cm_30deg")
LEROBOT_INSTRUCTION_SEP = "<INSTRUCTION_SEP>"
LEROBOT_LOOK_DOWN = 5


@dataclass
class LeRobotFixture:
    root: str  # the folder of scene roots
    scenes: list  # scene names, in name order
    actions: dict = field(default_factory=dict)  # (scene, episode_index) -> per-frame actions ending in STOP
    raw_actions: dict = field(default_factory=dict)  # (scene, episode_index) -> the parquet `action` column
    instructions: dict = field(default_factory=dict)  # (scene, episode_index) -> list of instructions
    frames: dict = field(default_factory=dict)  # (scene, episode_index, camera) -> frame paths in order
    look_down: set = field(default_factory=set)  # (scene, episode_index) with a look-down step
    n_frames: int = 0


def write_lerobot(
    root,
    *,
    n_scenes=2,
    episodes_per_scene=3,
    instructions_per_episode=2,
    cameras=("125cm_0deg", "60cm_30deg"),
    size=(640, 480),
    seed=0,
    episode_len=(6, 20),
    look_down_episodes=(),
    quality=90,
) -> LeRobotFixture:
    """Write InternData-N1-style VLN-CE scene roots ``{root}/{scene}/`` in the LeRobot v2.1
    layout: ``meta/info.json``, ``meta/episodes.jsonl`` (instructions joined with
    ``<INSTRUCTION_SEP>`` in ``tasks[0]``), ``meta/tasks.jsonl``, one parquet table per episode
    ``data/chunk-000/episode_NNNNNN.parquet`` (``action`` int32 [1]: -1 first, STOP not stored;
    ``pose.S``, ``goal.S``, ``relative_goal_frame_id.S`` per camera, the standard index columns,
    and an undeclared column), and JPEG frames per camera
    ``videos/chunk-000/observation.images.rgb.S/episode_NNNNNN_{frame}.jpg``. Episodes numbered
    in ``look_down_episodes`` (global, 0-based) get a look-down step (5) in the middle.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = os.fspath(root)
    scans = _scan_names(seed)
    scenes = sorted(scans[:n_scenes])
    total = n_scenes * episodes_per_scene
    eps = [_episode(seed, i, episode_len, scans) for i in range(total)]
    src = _FrameSource(seed, size, "jpeg", quality, None, sum(len(e.actions) for e in eps) * len(cameras))
    fx = LeRobotFixture(root, scenes)
    g = 0
    for s, scene in enumerate(scenes):
        base = os.path.join(root, scene)
        os.makedirs(os.path.join(base, "meta"), exist_ok=True)
        os.makedirs(os.path.join(base, "data", "chunk-000"), exist_ok=True)
        features = {"action": {"dtype": "int32", "shape": [1]}}
        for cam in cameras:
            features[f"pose.{cam}"] = {"dtype": "float32", "shape": [4, 4]}
            features[f"goal.{cam}"] = {"dtype": "int32", "shape": [2]}
            features[f"relative_goal_frame_id.{cam}"] = {"dtype": "int32", "shape": [1]}
        for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            features[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1]}
        episodes_meta, tasks = [], []
        n_frames_scene = 0
        for e in range(episodes_per_scene):
            ep = eps[s * episodes_per_scene + e]
            raw = [-1] + list(ep.actions[:-1])
            if s * episodes_per_scene + e in look_down_episodes:
                raw.insert(len(raw) // 2, LEROBOT_LOOK_DOWN)
                fx.look_down.add((scene, e))
            n = len(raw)
            instrs = [ep.instruction] + [
                _instruction(derived_rng(seed, _NS_EPISODE, ep.index, 10 + j))
                for j in range(1, int(instructions_per_episode))
            ]
            columns = {
                "action": pa.array([[a] for a in raw], type=pa.list_(pa.int32(), 1)),
                "timestamp": pa.array([k / 30 for k in range(n)], type=pa.float32()),
                "frame_index": pa.array(range(n), type=pa.int64()),
                "episode_index": pa.array([e] * n, type=pa.int64()),
                "index": pa.array(range(n_frames_scene, n_frames_scene + n), type=pa.int64()),
                "task_index": pa.array([e] * n, type=pa.int64()),
                "collision": pa.array([False] * n),  # undeclared, as the real files carry
            }
            for cam in cameras:
                columns[f"pose.{cam}"] = pa.array([[[float(i == j) for j in range(4)] for i in range(4)]] * n,
                                                  type=pa.list_(pa.list_(pa.float32(), 4), 4))
                columns[f"goal.{cam}"] = pa.array([[-1, -1]] * n, type=pa.list_(pa.int32(), 2))
                columns[f"relative_goal_frame_id.{cam}"] = pa.array([[n - 1]] * n, type=pa.list_(pa.int32(), 1))
            pq.write_table(pa.table(columns), os.path.join(base, "data", "chunk-000", f"episode_{e:06d}.parquet"))
            for cam in cameras:
                d = os.path.join(base, "videos", "chunk-000", f"observation.images.rgb.{cam}")
                os.makedirs(d, exist_ok=True)
                paths = []
                for k in range(n):
                    p = os.path.join(d, f"episode_{e:06d}_{k}.jpg")
                    src.write(p, ep.index, k, g, f"fnav-synth lerobot {scene} {cam} {e}/{k}")
                    paths.append(p)
                    g += 1
                fx.frames[(scene, e, cam)] = paths
            episodes_meta.append({"episode_index": e, "tasks": [LEROBOT_INSTRUCTION_SEP.join(instrs)], "length": n})
            tasks.append({"task_index": e, "task": LEROBOT_INSTRUCTION_SEP.join(instrs)})
            fx.actions[(scene, e)] = list(ep.actions)
            fx.raw_actions[(scene, e)] = raw
            fx.instructions[(scene, e)] = instrs
            n_frames_scene += n
        info = {"codebase_version": "v2.1", "robot_type": "unknown", "fps": 30, "total_episodes": episodes_per_scene,
                "total_frames": n_frames_scene, "total_videos": 0, "chunks_size": 1000,
                "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                "features": features}
        _write_text(os.path.join(base, "meta", "info.json"), json.dumps(info, indent=2) + "\n")
        _write_text(os.path.join(base, "meta", "episodes.jsonl"), "".join(json.dumps(m) + "\n" for m in episodes_meta))
        _write_text(os.path.join(base, "meta", "tasks.jsonl"), "".join(json.dumps(t) + "\n" for t in tasks))
    fx.n_frames = src.n_written
    return fx


# --------------------------------------------------------------------------------------------
# Per-step chat JSON / JSONL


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
    scans = _scan_names(seed)
    eps = [_episode(seed, i, episode_len, scans) for i in range(int(n_episodes))]
    total = sum(len(ep.actions) for ep in eps)
    src = _FrameSource(seed, size, image_format, quality, pool_size, total)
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
                     "value": "<image>\n" * len(imgs) + PROMPT_TEMPLATE.format(instruction=instruction)},
                    {"from": "gpt", "value": ACTION_NAMES[a]},
                ],
            })
        fx.episodes[name] = list(ep.actions)
        fx.instructions[name] = instruction
        fx.frames[name] = rel
    if shuffle:
        perm = derived_rng(seed, _NS_SHUFFLE).permutation(len(fx.records))
        fx.records = [fx.records[int(i)] for i in perm]
    os.makedirs(root, exist_ok=True)
    if jsonl:
        _write_text(fx.path, "".join(json.dumps(r, ensure_ascii=False) + "\n" for r in fx.records))
    else:
        _write_text(fx.path, json.dumps(fx.records, ensure_ascii=False, indent=2) + "\n")
    fx.n_frames, fx.frame_bytes = src.n_written, src.bytes_written
    return fx


# --------------------------------------------------------------------------------------------
# Demo dataset


def write_sample(root) -> list[str]:
    """The built-in demo dataset (20 episodes, 320x240 frames) under ``root``; returns the
    ``--source`` specs for ``fnav-data build-shards``."""
    root = os.fspath(root)
    small = (320, 240)
    v = write_vlnce(os.path.join(root, "r2r"), n_episodes=8, split="val_seen", frames="steps",
                    size=small, seed=0, episode_len=(6, 16))
    s = write_streamvln(os.path.join(root, "streamvln"), n_videos=4, instructions_per_video=2,
                        numbering_start=1, size=small, seed=1, episode_len=(6, 16), dataset="ScaleVLN")
    c = write_chat(os.path.join(root, "chat"), n_episodes=4, jsonl=True, id_style="numbered",
                   size=small, seed=2, episode_len=(6, 16))
    return [
        source_spec("vlnce", v.episodes_path, gt=v.gt_path, frames=v.frames_root, name="r2r"),
        source_spec("streamvln", s.dataset_root, name="scalevln"),
        source_spec("chat", c.path, name="chat"),
    ]


# --------------------------------------------------------------------------------------------
# CLI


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
        prog="python -m fnav_data.synth",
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
