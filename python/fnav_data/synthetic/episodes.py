"""Synthetic episodes: expert-like action sequences, the points they pass, instructions (English,
Hindi, Telugu), Matterport3D-like scan names, and the history frames a step shows.

Episodes are *prefix-stable*: episode ``i`` depends only on ``(seed, i)``, so ``n_episodes=1000``
writes exactly the first 1000 episodes of ``n_episodes=2000``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fnav_data._core import (
    DEFAULT_MAX_HISTORY,
    FORWARD_STEP_M,
    MOVE_FORWARD,
    STOP,
    TURN_ANGLE_DEG,
    TURN_LEFT,
    TURN_RIGHT,
)
from fnav_data.conventions import derived_rng, float32, instruction_tokens, instruction_vocab
from fnav_data.synthetic import streams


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


def forward_locations(start: Sequence[float], yaw: float, actions: Sequence[int]) -> list[list[float]]:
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


def make_instruction(rng: np.random.Generator, language: str = "en") -> str:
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


def r2r_vocab() -> dict:
    """An ``instruction_vocab`` with the real layout (word_list, word2idx_dict, stoi, itos, ...)."""
    words: set[str] = set()
    for key in ("verb", "obj", "place", "path", "turn", "stop"):
        for s in _EN[key]:
            words.update(instruction_tokens(s.replace("{obj}", "").replace("{place}", "")))
    for s in _EN["obj"] + _EN["place"]:
        words.update(instruction_tokens(s))
    words.update(["and", ".", ","])
    return instruction_vocab(words)


def scan_names(seed: int, n: int = 61) -> list[str]:
    """Matterport3D-looking scan ids (11 alphanumerics), fixed per seed."""
    rng = derived_rng(seed, streams.SCENES)
    alphabet = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"))
    return ["".join(rng.choice(alphabet, 11)) for _ in range(n)]


@dataclass
class Episode:
    index: int
    scan: str
    start: list[float]
    yaw: float
    actions: list[int]
    instruction: str
    language: str
    trajectory_id: int


def make_episode(seed: int, i: int, episode_len: tuple[int, int], scans: list[str], language: str = "en") -> Episode:
    lo, hi = int(episode_len[0]), int(episode_len[1])
    if not 1 <= lo <= hi:
        raise ValueError(f"episode_len must be (lo, hi) with 1 <= lo <= hi, got {episode_len!r}")
    rng = derived_rng(seed, streams.EPISODE, i)
    n = int(rng.integers(lo, hi + 1))
    actions = make_actions(rng, n)
    start = [float(rng.uniform(-10, 10)), float(rng.choice([-1.6, 0.12, 0.17, 2.9, 3.4]) + rng.uniform(-0.05, 0.05)),
             float(rng.uniform(-10, 10))]
    yaw = math.radians(TURN_ANGLE_DEG) * int(rng.integers(0, 24))
    scan = scans[int(rng.integers(0, len(scans)))]
    instr_rng = derived_rng(seed, streams.EPISODE, i, 1)
    return Episode(i, scan, start, yaw, actions, make_instruction(instr_rng, language), language,
                    int(rng.integers(1, 8000)))


def history_indices(t: int, max_history: int = DEFAULT_MAX_HISTORY) -> list[int]:
    """Frame indices shown at step ``t``: ``0..t`` if ``t <= max_history``, else
    ``floor(linspace(0, t, max_history + 1))`` (the current frame last)."""
    if max_history < 1:
        return [t]
    if t <= max_history:
        return list(range(t + 1))
    return [int(v) for v in np.floor(np.linspace(0, t, max_history + 1))]
