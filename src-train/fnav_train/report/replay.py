"""A closed-loop episode record replayed in the built-in world (``fnav-data synth-world``): the
frames the agent saw, rendered by the world at the agent's poses (pixel for pixel the frames it
was given), and the episode's top-down map (:mod:`fnav_data.world.topdown`).

The record holds the actions and the recorded positions, not the frames; replaying the actions
from the episode's start must give those positions again, else the world is not the one the
evaluation ran in, and the replay says so, naming the record."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fnav_train.actions import ACTION_IDS
from fnav_train.evaluate.metrics import recorded_positions
from fnav_train.report.evaluations import EpisodeRecord, ReportError

# A replay takes the recorded actions, however many the evaluation allowed (its --max-steps).
_NO_STEP_LIMIT = 1 << 30


class WorldReplay:
    """Replays records in the world at ``world_dir``, whichever split their episodes are in (the
    world's episode ids are unique across its splits)."""

    def __init__(self, world_dir: str | os.PathLike):
        self.world_dir = Path(world_dir)
        self._episodes: dict | None = None

    def _find(self, item: EpisodeRecord):
        from fnav_data.world import WorldEnvironment, WorldError, load_world

        if self._episodes is None:
            try:
                splits = load_world(self.world_dir)["summary"]["splits"]
                self._episodes = {}
                for split in splits:
                    env = WorldEnvironment(self.world_dir, split, max_steps=_NO_STEP_LIMIT)
                    self._episodes.update({episode.episode_id: (env, episode) for episode in env.episodes()})
            except WorldError as e:
                raise ReportError(f"the world {self.world_dir}: {e} (--world names the one the evaluation ran in)") \
                    from None
        found = self._episodes.get(item.record["episode_id"])
        if found is None:
            raise ReportError(f"{item.path}: episode {item.record['episode_id']!r} is not in the world "
                              f"{self.world_dir} (was it evaluated in another? --world names the one)")
        return found

    def frames(self, item: EpisodeRecord) -> list[np.ndarray]:
        """The frame the agent was given before each of its actions (one per action)."""
        env, episode = self._find(item)
        actions = item.record["actions"]
        frames = [env.reset(episode)]
        positions = [env.position()]
        for k, name in enumerate(actions):
            if name not in ACTION_IDS:
                raise ReportError(f"{item.path}: action {k} is {name!r}, not one of {list(ACTION_IDS)}")
            rgb, _ = env.step(ACTION_IDS[name])
            positions.append(env.position())
            if k + 1 < len(actions):
                frames.append(rgb)
        recorded = np.asarray(item.record["trajectory"]["positions"], dtype=np.float64)
        replayed = recorded_positions(np.stack(positions))
        if replayed.shape != recorded.shape or not np.allclose(replayed, recorded, atol=1e-6):
            raise ReportError(f"{item.path}: replaying its {len(actions)} actions in {self.world_dir} does not give "
                              f"its recorded positions: the evaluation ran in another world (--world names it)")
        return frames

    def map(self, item: EpisodeRecord):
        """The top-down map: the reference path, the agent's path, the start, the goal and its circle."""
        from fnav_data.world.topdown import draw_map

        env, episode = self._find(item)
        trajectory = item.record["trajectory"]
        return draw_map(env.houses[episode.house], reference=trajectory["reference_path"],
                        agent=trajectory["positions"], start=trajectory["positions"][0], goal=trajectory["goal"])
