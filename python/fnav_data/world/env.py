"""The closed-loop environment over a world written by ``fnav-data synth-world``.

``WorldEnvironment(world_dir, split)`` has what ``fnav_train.evaluate.closed_loop`` drives:
``episodes()``, ``reset(episode) -> rgb``, ``step(action) -> (rgb, done)``, ``position()`` and
``geodesic(a, b)`` (grid shortest path, :mod:`fnav_data.world.navigation`). An episode ends at
STOP or after ``max_steps`` actions (VLN-CE: 500). The frames are rendered exactly as the
generator rendered the training frames. ``trajectory()`` is the episode's positions so far (one
per step) and ``collisions`` the forward steps that hit something.

Each episode's reference path is its ground-truth ``locations`` (what VLN-CE's nDTW compares
against) and its shortest-path length the episode file's ``info.geodesic_distance``.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from dataclasses import dataclass

import numpy as np

from fnav_data._core import STOP, TURN_ANGLE_DEG
from fnav_data.conventions import MAX_EPISODE_STEPS

from .generate import WORLD_FILE, WORLD_FORMAT, WORLD_VERSION
from .layout import House
from .navigation import HEADINGS, Navigator, Pose
from .render import Renderer


class WorldError(ValueError):
    """A world directory or episode file that cannot be used: names the file and the field."""


@dataclass(frozen=True)
class WorldEpisode:
    """A ``fnav_train.evaluate.closed_loop.NavigationEpisode`` (same fields) plus the house it is in."""

    episode_id: int
    instruction: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]
    reference_path: tuple[tuple[float, float, float], ...]
    shortest_path_length: float
    house: str
    start_heading: int
    expert_actions: tuple[int, ...]


def load_world(world_dir: str | os.PathLike) -> dict:
    path = os.path.join(os.fspath(world_dir), WORLD_FILE)
    try:
        with open(path, encoding="utf-8") as f:
            world = json.load(f)
    except FileNotFoundError:
        raise WorldError(f"{path}: no such file (make a world with `fnav-data synth-world DIR`)") from None
    except ValueError as e:
        raise WorldError(f"{path}: not JSON ({e})") from None
    if world.get("format") != WORLD_FORMAT or world.get("version") != WORLD_VERSION:
        raise WorldError(f"{path}: format {world.get('format')!r} version {world.get('version')!r}, "
                         f"expected {WORLD_FORMAT!r} version {WORLD_VERSION}")
    return world


def _yaw_of(rotation, where: str) -> int:
    """The heading (multiples of 15°) of a Habitat yaw quaternion ``[x, y, z, w]``."""
    try:
        _, y, _, w = (float(v) for v in rotation)
    except (TypeError, ValueError):
        raise WorldError(f"{where}: start_rotation must be [x, y, z, w], got {rotation!r}") from None
    yaw = 2.0 * math.atan2(y, w)
    heading = yaw / math.radians(TURN_ANGLE_DEG)
    if abs(heading - round(heading)) > 1e-3:
        raise WorldError(f"{where}: start_rotation is not a multiple of {TURN_ANGLE_DEG}° about +y")
    return int(round(heading)) % HEADINGS


def _read_json_gz(path: str) -> dict:
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise WorldError(f"{path}: no such file") from None
    except (OSError, EOFError, ValueError) as e:
        raise WorldError(f"{path}: not gzipped JSON ({e})") from None
    if not isinstance(data, dict):
        raise WorldError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


class WorldEnvironment:
    def __init__(self, world_dir: str | os.PathLike, split: str = "val_unseen", *, max_episodes: int | None = None,
                 max_steps: int = MAX_EPISODE_STEPS, shuffle_instructions: bool = False):
        """``shuffle_instructions``: an evaluation control, every episode carries the instruction
        of another of the (first ``max_episodes``) episodes (``fnav_data.text.instruction_donors``)."""
        self.world_dir = os.fspath(world_dir)
        world = load_world(world_dir)
        self.width, self.height = int(world["frame"]["width"]), int(world["frame"]["height"])
        self.houses = {h["name"]: House.from_dict(h) for h in world["houses"]}
        # Worlds written before the option had no sliding.
        self.sliding = bool(world.get("options", {}).get("sliding", False))
        self.max_steps = int(max_steps)
        self._episodes = self._read_split(split)[:max_episodes]
        if shuffle_instructions:
            from dataclasses import replace

            from fnav_data.text import instruction_donors

            donors = instruction_donors(len(self._episodes))
            self._episodes = [replace(episode, instruction=self._episodes[donor].instruction)
                              for episode, donor in zip(self._episodes, donors)]
        self._navs: dict[str, Navigator] = {}
        self._renderers: dict[str, Renderer] = {}
        self._episode: WorldEpisode | None = None
        self._pose: Pose | None = None
        self._steps = 0
        self._trajectory: list[np.ndarray] = []
        self.collisions = 0

    def fork(self) -> WorldEnvironment:
        """Another environment over the same world and episodes, with an episode state of its own
        (the houses, navigators and renderers are shared): for running episodes side by side."""
        import copy

        other = copy.copy(self)
        other._episode, other._pose, other._steps, other._trajectory, other.collisions = None, None, 0, [], 0
        return other

    def parallel(self, count: int) -> list[WorldEnvironment]:
        """This environment and ``count - 1`` forks of it."""
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        return [self] + [self.fork() for _ in range(count - 1)]

    def _read_split(self, split: str) -> list[WorldEpisode]:
        base = os.path.join(self.world_dir, "vlnce", split)
        episodes_path, gt_path = os.path.join(base, f"{split}.json.gz"), os.path.join(base, f"{split}_gt.json.gz")
        if not os.path.exists(episodes_path):
            have = sorted(os.listdir(os.path.join(self.world_dir, "vlnce"))) if os.path.isdir(
                os.path.join(self.world_dir, "vlnce")) else []
            raise WorldError(f"{episodes_path}: no such file; this world has the splits {have}")
        records = _read_json_gz(episodes_path).get("episodes")
        if not isinstance(records, list):
            raise WorldError(f"{episodes_path}: no 'episodes' list")
        gt = _read_json_gz(gt_path)
        episodes = []
        for i, record in enumerate(records):
            where = f"{episodes_path}: episode {record.get('episode_id', f'#{i}')}"
            try:
                house = record["scene_id"].split("/")[1]
                if house not in self.houses:
                    raise WorldError(f"{where}: scene_id names house {house!r}, which {WORLD_FILE} does not have")
                truth = gt[str(record["episode_id"])]
                episodes.append(WorldEpisode(
                    episode_id=record["episode_id"],
                    instruction=record["instruction"]["instruction_text"],
                    start=tuple(float(v) for v in record["start_position"]),
                    goal=tuple(float(v) for v in record["goals"][0]["position"]),
                    reference_path=tuple(tuple(float(v) for v in p) for p in truth["locations"]),
                    shortest_path_length=float(record["info"]["geodesic_distance"]),
                    house=house,
                    start_heading=_yaw_of(record["start_rotation"], where),
                    expert_actions=tuple(int(a) for a in truth["actions"]),
                ))
            except (KeyError, IndexError, TypeError) as e:
                raise WorldError(f"{where}: missing or malformed field {e}") from None
        return episodes

    # -- the environment protocol ------------------------------------------------------------

    def episodes(self) -> list[WorldEpisode]:
        return list(self._episodes)

    def navigator(self, house: str) -> Navigator:
        nav = self._navs.get(house)
        if nav is None:
            nav = self._navs[house] = Navigator(self.houses[house], sliding=self.sliding)
        return nav

    def renderer(self, house: str) -> Renderer:
        renderer = self._renderers.get(house)
        if renderer is None:
            renderer = self._renderers[house] = Renderer(self.houses[house], self.width, self.height)
        return renderer

    def reset(self, episode: WorldEpisode) -> np.ndarray:
        self._episode = episode
        self._pose = Pose(episode.start[0], episode.start[2], episode.start_heading)
        self._steps = 0
        self.collisions = 0
        self._trajectory = [self.position()]
        return self._render()

    def step(self, action: int) -> tuple[np.ndarray, bool]:
        if self._episode is None or self._pose is None:
            raise RuntimeError("call reset(episode) before step(action)")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"episode {self._episode.episode_id!r} is over ({self.max_steps} steps)")
        self._pose, collided = self.navigator(self._episode.house).step(self._pose, int(action))
        self.collisions += int(collided)
        self._steps += 1
        self._trajectory.append(self.position())
        return self._render(), int(action) == STOP or self._steps >= self.max_steps

    def position(self) -> np.ndarray:
        if self._pose is None:
            raise RuntimeError("call reset(episode) first")
        return self._pose.position()

    def pose(self) -> Pose:
        if self._pose is None:
            raise RuntimeError("call reset(episode) first")
        return self._pose

    def expert_action(self, previous: int | None = None) -> int:
        """The world expert's action from the current pose to the episode's goal (``previous``:
        the action taken before, see :meth:`Navigator.expert_action`): what labels a state a
        policy visits (DAgger)."""
        if self._episode is None or self._pose is None:
            raise RuntimeError("call reset(episode) first")
        goal = np.array([self._episode.goal[0], self._episode.goal[2]])
        return self.navigator(self._episode.house).expert_action(self._pose, goal, previous)

    def trajectory(self) -> np.ndarray:
        return np.stack(self._trajectory)

    def geodesic(self, a, b) -> float:
        if self._episode is None:
            raise RuntimeError("call reset(episode) first: distances are measured in its house")
        return self.navigator(self._episode.house).geodesic(a, b)

    def _render(self) -> np.ndarray:
        assert self._episode is not None and self._pose is not None
        return self.renderer(self._episode.house).render(self._pose.x, self._pose.z, self._pose.yaw)
