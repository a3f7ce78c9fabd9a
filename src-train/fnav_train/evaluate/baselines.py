"""VLN-CE's reference agents, for the rows beside a trained policy in a closed-loop table.

* :class:`RandomAgent`: each step an action drawn with the training split's action shares
  (VLN-CE's "Random"), from a stream seeded by the episode id (so reruns match).
* :class:`ForwardThenStopAgent`: ``MOVE_FORWARD`` a fixed number of times, then ``STOP``
  (VLN-CE's hand-crafted baseline walks the training split's mean number of forward steps).

Both have the agent interface of :mod:`fnav_train.evaluate.closed_loop`: ``reset(instruction,
episode_id=None)`` then ``act(rgb) -> action``.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import numpy as np

from fnav_train.actions import ACTION_NAMES, MOVE_FORWARD, STOP


class RandomAgent:
    def __init__(self, action_share: Mapping[str, float], seed: int = 0):
        unknown = set(action_share) - set(ACTION_NAMES)
        if unknown:
            raise ValueError(f"unknown action names {sorted(unknown)}; the actions are {ACTION_NAMES}")
        weights = np.array([float(action_share.get(name, 0.0)) for name in ACTION_NAMES])
        if (weights < 0).any() or weights.sum() <= 0:
            raise ValueError(f"action shares must be >= 0 and not all 0, got {dict(action_share)}")
        self.probabilities = weights / weights.sum()
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, instruction: str, episode_id=None) -> None:
        key = zlib.crc32(str(episode_id).encode("utf-8"))
        self._rng = np.random.default_rng([self.seed, key])

    def act(self, rgb) -> int:
        return int(self._rng.choice(len(ACTION_NAMES), p=self.probabilities))


class ForwardThenStopAgent:
    def __init__(self, forward_steps: int):
        if forward_steps < 0:
            raise ValueError(f"forward_steps must be >= 0, got {forward_steps}")
        self.forward_steps = int(forward_steps)
        self._taken = 0

    def reset(self, instruction: str, episode_id=None) -> None:
        self._taken = 0

    def act(self, rgb) -> int:
        if self._taken < self.forward_steps:
            self._taken += 1
            return MOVE_FORWARD
        return STOP


__all__ = ["ForwardThenStopAgent", "RandomAgent"]
