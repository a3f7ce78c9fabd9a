"""``fnav-data synth-world``: houses, expert episodes and their frames in the real VLN-CE and
StreamVLN layouts.

Output (``OUT``)::

    world.json                                   houses, frame geometry, splits (the environment
                                                 of fnav_data.world.env reads it back)
    vlnce/{split}/{split}.json.gz                R2R-CE episodes: start pose, goal, reference path,
                                                 instruction (text, R2R tokens), geodesic distance
    vlnce/{split}/{split}_gt.json.gz             ground truth: actions, locations, forward_steps
    frames/{split}/{episode_id}/step_NNNN_ACTION.png   the frame before each action
    streamvln/FnavWorld/annotations.json         the train split as StreamVLN trajectory data
    streamvln/FnavWorld/images/{name}/rgb/NNN.png

Splits: ``train`` and ``val_seen`` draw episodes in the training houses, ``val_unseen`` in
held-out houses, ``val_tune`` in held-out houses of its own (neither the training houses nor
``val_unseen``'s): recipes and hyper-parameters are chosen on ``val_tune`` so that ``val_unseen``
is only reported. Episode ids are ints, ``train`` from 1, ``val_seen`` from 100001,
``val_unseen`` from 200001, ``val_tune`` from 300001. Everything is deterministic by seed: the
same options write byte-identical files, and the tuning houses and episodes change no house or
episode of the other splits (they come after them and draw from their own streams).

Every expert route is checked: an episode whose follower collides or does not stop is drawn
again (counted in the summary, never silently dropped).
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from PIL import Image

from fnav_data._core import ACTION_NAMES, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
from fnav_data.conventions import (
    GOAL_RADIUS_M,
    R2R_TOKEN_PAD,
    derived_rng,
    float32,
    instruction_tokens,
    instruction_vocab,
    source_spec,
    write_json_gz,
    yaw_quaternion,
)

from .instructions import TEMPLATES, describe_route
from .layout import OBJECT_KINDS, ROOM_KINDS, House, generate_house
from .navigation import ExpertFailure, Navigator, Pose
from .render import CAMERA_HEIGHT_M, HFOV_DEG, Renderer

WORLD_FILE = "world.json"
WORLD_FORMAT = "fnav-world"
WORLD_VERSION = 1
SPLITS = ("train", "val_seen", "val_unseen", "val_tune")
#: The split every recipe choice and tuned hyper-parameter is measured on (``val_unseen`` is only
#: reported).
TUNING_SPLIT = "val_tune"
EPISODE_ID_BASE = {"train": 0, "val_seen": 100_000, "val_unseen": 200_000, "val_tune": 300_000}
STREAMVLN_DATASET = "FnavWorld"
_SPLIT_CODE = {"train": 0, "val_seen": 1, "val_unseen": 2, "val_tune": 3}
_NS_HOUSE, _NS_EPISODE, _NS_INSTRUCTION = 21, 22, 23
_DRAWS_PER_EPISODE = 200
_ROOMY_M = 0.5  # starts and goals keep this far from walls and objects


@dataclass(frozen=True)
class WorldOptions:
    seed: int = 0
    # The defaults are the demo's world (issue 25's measurements): with 6 houses and 160 episodes a
    # policy learned from scratch never generalised to new houses; 40 houses and 1600 episodes of
    # 3-6 m (about 40k samples) it does within 15 minutes of CPU training.
    train_houses: int = 40
    unseen_houses: int = 4
    tune_houses: int = 4
    episodes: dict[str, int] = field(default_factory=lambda: {"train": 1600, "val_seen": 40, "val_unseen": 200,
                                                              "val_tune": 200})
    rooms: tuple[int, int] = (2, 3)
    width: int = 64
    height: int = 64
    image_format: str = "png"
    path_m: tuple[float, float] = (3.0, 6.0)  # geodesic start-goal distance
    streamvln: bool = True
    #: A blocked forward step slides along the wall (Habitat's default, R2R-CE's setting) rather
    #: than leaving the agent where it is (RxR-Habitat's rule); the expert routes never collide,
    #: so it changes only what a policy's collisions do.
    sliding: bool = True

    def validate(self) -> None:
        unknown = set(self.episodes) - set(SPLITS)
        if unknown:
            raise ValueError(f"unknown split(s) {sorted(unknown)}; the splits are {', '.join(SPLITS)}")
        if any(n < 0 for n in self.episodes.values()):
            raise ValueError(f"episode counts must be >= 0, got {self.episodes}")
        if min(self.train_houses, self.unseen_houses, self.tune_houses) < 0:
            raise ValueError(f"house counts must be >= 0, got train {self.train_houses}, unseen "
                             f"{self.unseen_houses}, tune {self.tune_houses}")
        for split in SPLITS:
            if self.episodes.get(split, 0) and not len(split_houses(self, split)):
                raise ValueError(f"{split} has episodes but no houses (see --train-houses, --unseen-houses, "
                                 "--tune-houses)")
        if not 0 < self.path_m[0] <= self.path_m[1]:
            raise ValueError(f"path_m must be (lo, hi) with 0 < lo <= hi, got {self.path_m}")
        rows, columns = self.rooms
        if rows not in (1, 2) or columns < 1 or rows * columns > len(ROOM_KINDS):
            raise ValueError(f"rooms must be 1 or 2 rows of rooms off the hallway, at most {len(ROOM_KINDS)} rooms "
                             f"(one per room kind), got {rows}x{columns}")
        if min(self.width, self.height) < 8:
            raise ValueError(f"frames must be at least 8x8 pixels, got {self.width}x{self.height}")
        if self.image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format must be png or jpeg, got {self.image_format!r}")


@dataclass
class Episode:
    episode_id: int
    house: int
    start: Pose
    goal: np.ndarray  # [x, z]
    actions: list[int]
    poses: list[Pose]  # one before each action, plus the last
    instruction: str
    geodesic: float


def split_houses(options: WorldOptions, split: str) -> range:
    """The indices (into :func:`houses_for`) of the houses ``split``'s episodes are drawn in."""
    unseen_end = options.train_houses + options.unseen_houses
    if split == "val_unseen":
        return range(options.train_houses, unseen_end)
    if split == "val_tune":
        return range(unseen_end, unseen_end + options.tune_houses)
    return range(options.train_houses)


def houses_for(options: WorldOptions) -> list[House]:
    """Training houses first, then the held-out ones of ``val_unseen``, then ``val_tune``'s."""
    total = options.train_houses + options.unseen_houses + options.tune_houses
    return [generate_house(derived_rng(options.seed, _NS_HOUSE, k), f"house_{k:03d}", rooms=options.rooms)
            for k in range(total)]


def _roomy_cells(nav: Navigator) -> list[tuple[int, int]]:
    cells = [tuple(int(v) for v in cell) for cell in np.argwhere(nav.free)]
    ok = nav.clearance_ok(np.array([nav.centre(cell) for cell in cells]), _ROOMY_M)
    return [cell for cell, good in zip(cells, ok) if good]


def plan_episode(options: WorldOptions, split: str, index: int,
                 site: Callable[[int], tuple[House, Navigator, list[tuple[int, int]]]]) -> tuple[Episode, int]:
    """Episode ``index`` of ``split`` and how many drawn routes were rejected before it; ``site(k)``
    gives house ``k``, its navigator and its roomy cells."""
    pool = split_houses(options, split)
    house_index = pool[index % len(pool)]
    house, nav, cells = site(house_index)
    rng = derived_rng(options.seed, _NS_EPISODE, _SPLIT_CODE[split], index)
    rejected = 0
    for _ in range(_DRAWS_PER_EPISODE):
        start_cell = cells[int(rng.integers(0, len(cells)))]
        goal_cell = cells[int(rng.integers(0, len(cells)))]
        start, goal = nav.centre(start_cell), nav.centre(goal_cell)
        heading = int(rng.integers(0, 24))
        if house.room_at(*start) == house.room_at(*goal) and rng.random() < 0.8:
            continue  # most routes lead to another room, as in R2R
        geodesic = nav.geodesic(start, goal)
        if not options.path_m[0] <= geodesic <= options.path_m[1]:
            continue
        start_pose = Pose(float32(start[0]), float32(start[1]), heading)
        try:
            actions, poses = nav.expert(start_pose, goal)
        except ExpertFailure:
            rejected += 1
            continue
        instruction = describe_route(derived_rng(options.seed, _NS_INSTRUCTION, _SPLIT_CODE[split], index), house,
                                     poses, actions, goal)
        episode_id = EPISODE_ID_BASE[split] + index + 1
        return Episode(episode_id, house_index, start_pose, goal, actions, poses, instruction, geodesic), rejected
    raise ValueError(f"{split} episode {index}: no route of {options.path_m[0]}-{options.path_m[1]} m found in "
                       f"{house.name} after {_DRAWS_PER_EPISODE} draws (rooms too small for path_m?)")


def _vocab() -> dict:
    """An R2R ``instruction_vocab`` with the world's words."""
    words: set[str] = {"and", "then", ",", ".", "the", "doorway", "hallway"}
    for options in TEMPLATES:
        for text in options:
            words.update(instruction_tokens(text.replace("{", " ").replace("}", " ")))
    for name, *_ in ROOM_KINDS + OBJECT_KINDS:
        words.update(instruction_tokens(name))
    return instruction_vocab(words)


def _position(x: float, z: float) -> list[float]:
    return [float32(x), 0.0, float32(z)]


def _locations(poses: list[Pose]) -> list[list[float]]:
    """The start and every position the route moves to (VLN-CE gt ``locations``)."""
    out = [_position(poses[0].x, poses[0].z)]
    for before, after in zip(poses, poses[1:]):
        if (after.x, after.z) != (before.x, before.z):
            out.append(_position(after.x, after.z))
    return out


def _reference_path(poses: list[Pose], actions: list[int], goal: np.ndarray) -> list[list[float]]:
    """R2R-style sparse waypoints: the start, each place the route turns after moving, the goal."""
    points = [_position(poses[0].x, poses[0].z)]
    moved = False
    for pose, action in zip(poses, actions):
        if action == MOVE_FORWARD:
            moved = True
        elif action in (TURN_LEFT, TURN_RIGHT) and moved:
            points.append(_position(pose.x, pose.z))
            moved = False
    points.append(_position(float(goal[0]), float(goal[1])))
    return points


def _encode(rgb: np.ndarray, image_format: str) -> bytes:
    buffer = io.BytesIO()
    if image_format == "png":
        Image.fromarray(rgb).save(buffer, "PNG")
    else:
        Image.fromarray(rgb).save(buffer, "JPEG", quality=95)
    return buffer.getvalue()


def _episode_record(episode: Episode, house: House, vocab: dict) -> tuple[dict, dict]:
    ids = [vocab["word2idx_dict"].get(w, 1) for w in instruction_tokens(episode.instruction)][:R2R_TOKEN_PAD]
    record = {
        "episode_id": episode.episode_id,
        "trajectory_id": episode.episode_id,
        "scene_id": f"fnav-world/{house.name}/{house.name}.glb",
        "start_position": _position(episode.start.x, episode.start.z),
        "start_rotation": yaw_quaternion(episode.start.yaw),
        "info": {"geodesic_distance": float32(episode.geodesic)},
        "goals": [{"position": _position(float(episode.goal[0]), float(episode.goal[1])), "radius": GOAL_RADIUS_M}],
        "instruction": {"instruction_text": episode.instruction,
                        "instruction_tokens": ids + [0] * (R2R_TOKEN_PAD - len(ids))},
        "reference_path": _reference_path(episode.poses, episode.actions, episode.goal),
    }
    locations = _locations(episode.poses)
    gt = {"locations": locations, "actions": list(episode.actions), "forward_steps": len(locations) - 1}
    return record, gt


class _Builder:
    """Houses, navigators and renderers of one world (one per worker process)."""

    def __init__(self, options: WorldOptions):
        self.options = options
        self.houses = houses_for(options)
        # Built on first use: a worker only pays for the houses of the episodes it draws.
        self.sites: dict[int, tuple[House, Navigator, list[tuple[int, int]]]] = {}
        self.renderers: dict[int, Renderer] = {}

    def site(self, k: int) -> tuple[House, Navigator, list[tuple[int, int]]]:
        if k not in self.sites:
            nav = Navigator(self.houses[k], sliding=self.options.sliding)
            self.sites[k] = (self.houses[k], nav, _roomy_cells(nav))
        return self.sites[k]

    def episode(self, split: str, index: int) -> tuple[Episode, int, list[bytes]]:
        episode, rejected = plan_episode(self.options, split, index, self.site)
        renderer = self.renderers.get(episode.house)
        if renderer is None:
            renderer = self.renderers[episode.house] = Renderer(self.houses[episode.house], self.options.width,
                                                                self.options.height)
        frames = [_encode(renderer.render(p.x, p.z, p.yaw), self.options.image_format)
                  for p in episode.poses[:len(episode.actions)]]
        return episode, rejected, frames


_WORKER: _Builder | None = None


def _init_worker(options: WorldOptions) -> None:
    global _WORKER
    _WORKER = _Builder(options)


def _worker_episode(job: tuple[str, int]) -> tuple[Episode, int, list[bytes]]:
    assert _WORKER is not None
    return _WORKER.episode(*job)


def synth_world(out: str | os.PathLike, options: WorldOptions | None = None, *, overwrite: bool = False,
                workers: int | None = None, progress: bool | None = None,
                report: Callable[[str], None] | None = None) -> dict:
    """Writes the world to ``out``; returns the summary (also in ``world.json``): counts per split,
    rejected expert routes and the action shares (:func:`world_sources` gives the ``--source``
    specs for ``build-shards``).
    ``workers`` processes plan and render episodes (default: one per core); the files do not
    depend on it."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    options = options or WorldOptions()
    options.validate()
    out = os.fspath(out)
    if os.path.isdir(out) and os.listdir(out):
        if not overwrite:
            raise FileExistsError(f"{out} is not empty (pass overwrite=True / --overwrite to replace it)")
        shutil.rmtree(out)
    os.makedirs(out, exist_ok=True)
    workers = max(1, int(workers if workers is not None else (os.cpu_count() or 1)))
    jobs = [(split, index) for split in SPLITS for index in range(int(options.episodes.get(split, 0)))]
    # With workers, each builds its own navigators and renderers; this process needs the houses only.
    builder = _Builder(options) if workers == 1 else None
    houses = builder.houses if builder is not None else houses_for(options)
    pool = ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(options,)) if builder is None else None
    try:
        made = (pool.map(_worker_episode, jobs, chunksize=4) if pool is not None
                else (builder.episode(*job) for job in jobs))
        made = tqdm(made, total=len(jobs), desc="synth-world", unit="episode", file=sys.stderr,
                    disable=None if progress is None else not progress, dynamic_ncols=True)
        summary = _write(out, options, houses, jobs, made, report)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    world = {
        "format": WORLD_FORMAT, "version": WORLD_VERSION,
        "options": {**asdict(options), "rooms": list(options.rooms), "path_m": list(options.path_m)},
        "frame": {"width": options.width, "height": options.height, "hfov_deg": HFOV_DEG,
                  "camera_height_m": CAMERA_HEIGHT_M},
        "houses": [house.to_dict() for house in houses],
        "train_houses": [h.name for h in houses[:options.train_houses]],
        "unseen_houses": [houses[k].name for k in split_houses(options, "val_unseen")],
        "tune_houses": [houses[k].name for k in split_houses(options, "val_tune")],
        "summary": summary,
    }
    with open(os.path.join(out, WORLD_FILE), "w", encoding="utf-8", newline="\n") as f:
        f.write(json.dumps(world, separators=(",", ":")) + "\n")
    return summary


def _write(out: str, options: WorldOptions, houses: list[House], jobs: list[tuple[str, int]], made,
           report: Callable[[str], None] | None) -> dict:
    """Writes the episodes as they arrive (in job order) and each split's files at its end."""
    vocab = _vocab()
    ext = "png" if options.image_format == "png" else "jpg"
    summary: dict = {"splits": {}, "streamvln": False}
    annotations: list[dict] = []
    per_split: dict[str, dict] = {}
    for (split, _), (episode, rejected, frames) in zip(jobs, made):
        state = per_split.setdefault(split, {"records": [], "gts": {}, "rejected": 0, "houses": set(),
                                             "actions": np.zeros(len(ACTION_NAMES), dtype=np.int64)})
        house = houses[episode.house]
        record, gt = _episode_record(episode, house, vocab)
        state["records"].append(record)
        state["gts"][str(episode.episode_id)] = gt
        state["rejected"] += rejected
        state["houses"].add(house.name)
        state["actions"] += np.bincount(episode.actions, minlength=len(ACTION_NAMES))
        episode_dir = os.path.join(out, "frames", split, str(episode.episode_id))
        os.makedirs(episode_dir, exist_ok=True)
        for t, (action, data) in enumerate(zip(episode.actions, frames)):
            with open(os.path.join(episode_dir, f"step_{t:04d}_{ACTION_NAMES[action]}.{ext}"), "wb") as f:
                f.write(data)
        if split == "train" and options.streamvln:
            name = f"{house.name}_{episode.episode_id:06d}"
            rgb_dir = os.path.join(out, "streamvln", STREAMVLN_DATASET, "images", name, "rgb")
            os.makedirs(rgb_dir, exist_ok=True)
            for t, data in enumerate(frames):
                with open(os.path.join(rgb_dir, f"{t:03d}.{ext}"), "wb") as f:
                    f.write(data)
            annotations.append({"id": episode.episode_id, "video": f"images/{name}",
                                "instructions": [episode.instruction], "actions": [-1] + episode.actions[:-1]})
    for split, state in per_split.items():
        episodes_dir = os.path.join(out, "vlnce", split)
        os.makedirs(episodes_dir, exist_ok=True)
        episodes_path = os.path.join(episodes_dir, f"{split}.json.gz")
        write_json_gz(episodes_path, {"episodes": state["records"], "instruction_vocab": vocab})
        write_json_gz(os.path.join(episodes_dir, f"{split}_gt.json.gz"), state["gts"])
        steps = int(state["actions"].sum())
        count = len(state["records"])
        summary["splits"][split] = {
            "episodes": count, "steps": steps, "rejected_routes": state["rejected"], "houses": sorted(state["houses"]),
            "action_share": {name: round(int(n) / max(steps, 1), 4) for name, n in zip(ACTION_NAMES, state["actions"])},
            "mean_geodesic_m": round(float(np.mean([r["info"]["geodesic_distance"] for r in state["records"]])), 3),
        }
        if report:
            report(f"{split}: {count} episodes, {steps} steps in {len(state['houses'])} houses, "
                   f"{state['rejected']} expert routes drawn again")
    if annotations:
        path = os.path.join(out, "streamvln", STREAMVLN_DATASET, "annotations.json")
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            f.write(json.dumps(annotations, indent=1) + "\n")
        summary["streamvln"] = True
    return summary


def world_sources(world_dir: str | os.PathLike, summary: dict) -> dict[str, str]:
    """The ``--source`` spec of each split (and of the StreamVLN copy) of a world, for
    ``build-shards``; paths under ``world_dir`` as given."""
    out = os.fspath(world_dir)
    sources = {split: source_spec("vlnce", os.path.join(out, "vlnce", split, f"{split}.json.gz"),
                                  frames=os.path.join(out, "frames", split), name=f"world-{split.replace('_', '-')}")
               for split in summary["splits"]}
    if summary.get("streamvln"):
        sources["streamvln"] = source_spec("streamvln", os.path.join(out, "streamvln", STREAMVLN_DATASET),
                                           name="world-streamvln")
    return sources


def mean_forward_steps(summary: dict, split: str = "train") -> int:
    """The mean number of MOVE_FORWARD actions per episode of ``split`` (for the
    forward-then-stop baseline)."""
    info = summary["splits"][split]
    return int(math.floor(info["action_share"]["MOVE_FORWARD"] * info["steps"] / info["episodes"] + 0.5))
