"""What every writer of the real input layouts shares: VLN-CE's action model and episode limits,
the R2R files' conventions (float32 positions, Habitat yaw quaternions, instruction tokens and
``instruction_vocab``, gzip without a time stamp, text with ``\n`` line ends), the ``--source``
spec syntax, and the seeded random streams that make the writers deterministic.

Its users: the built-in world (``fnav_data.world``, which writes a VLN-CE and a StreamVLN
dataset), the synthetic inputs of ``make-sample``, tests and benchmarks (``fnav_data.synthetic``),
the trainer's closed loop and DAgger rollouts (``MAX_EPISODE_STEPS``, ``source_spec``).
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Iterable

import numpy as np

__all__ = [
    "GOAL_RADIUS_M",
    "MAX_EPISODE_STEPS",
    "R2R_TOKEN_PAD",
    "derived_rng",
    "float32",
    "instruction_tokens",
    "instruction_vocab",
    "source_spec",
    "write_json_gz",
    "write_text",
    "yaw_quaternion",
]

# VLN-CE's limits (docs/design.md, "Actions and samples"); its action model's step sizes are the
# core's (_core.FORWARD_STEP_M, _core.TURN_ANGLE_DEG: the ROS 2 reader discretises with them).
# GOAL_RADIUS_M is also the success distance: an episode succeeds when STOP comes closer to the
# goal than this.
GOAL_RADIUS_M = 3.0
MAX_EPISODE_STEPS = 500  # VLN-CE ends an episode after 500 actions (MAX_EPISODE_STEPS)
R2R_TOKEN_PAD = 200  # instruction_tokens are padded to 200 in R2R_VLNCE_v1-3_preprocessed

_U32 = 0xFFFFFFFF


def derived_rng(seed: int, *keys: int) -> np.random.Generator:
    """A Generator for the stream ``(seed, *keys)``; independent streams for distinct keys (so
    adding a stream never shifts another one)."""
    return np.random.default_rng([int(seed) & _U32, (int(seed) >> 32) & _U32, *map(int, keys)])


def float32(x: float) -> float:
    """Round through float32, as the real files do (positions are float32 values)."""
    return float(np.float32(x))


def yaw_quaternion(yaw: float) -> list[float]:
    """Habitat rotation about +Y as [x, y, z, w] (yaw only; x and z are -0.0 as in the files)."""
    return [-0.0, math.sin(yaw / 2.0), -0.0, math.cos(yaw / 2.0)]


def instruction_tokens(text: str) -> list[str]:
    """R2R's instruction tokens: lower-cased words (letters, digits, apostrophes) and every other
    non-space character on its own."""
    out, word = [], []
    for ch in text.lower():
        if ch.isalnum() or ch == "'":
            word.append(ch)
            continue
        if word:
            out.append("".join(word))
            word = []
        if not ch.isspace():
            out.append(ch)
    if word:
        out.append("".join(word))
    return out


def instruction_vocab(words: Iterable[str]) -> dict:
    """R2R's ``instruction_vocab`` layout over ``words`` (sorted, after ``<pad>`` and ``<unk>``)."""
    word_list = ["<pad>", "<unk>"] + sorted(set(words))
    w2i = {w: i for i, w in enumerate(word_list)}
    return {
        "word_list": word_list,
        "word2idx_dict": w2i,
        "stoi": dict(w2i),
        "itos": list(word_list),
        "num_vocab": len(word_list),
        "UNK_INDEX": 1,
        "PAD_INDEX": 0,
    }


def write_json_gz(path: str, obj) -> None:
    """``obj`` as gzipped JSON, byte-identical run to run (no file name or time stamp)."""
    data = json.dumps(obj).encode("utf-8")
    with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=6) as gz:
        gz.write(data)


def write_text(path: str, text: str) -> None:
    """``text`` as a UTF-8 file with ``\\n`` line ends on every platform (JSON, JSONL)."""
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def source_spec(kind: str, path: str, **options) -> str:
    """A ``--source`` spec for the CLI: ``KIND:PATH[,key=value...]`` (options in given order;
    ``None`` values are left out). The one place on the Python side that writes the syntax the
    core parses."""
    opts = "".join(f",{k}={v}" for k, v in options.items() if v is not None)
    return f"{kind}:{path}{opts}"
