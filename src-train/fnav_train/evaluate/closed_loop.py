"""Closed-loop evaluation: an agent driven through an environment, episode by episode, scored
with the VLN-CE metrics (:mod:`fnav_train.evaluate.metrics`).

The runner knows no simulator. An environment (the built-in world's, or an adapter over Habitat)
has ``episodes()``, ``reset(episode) -> rgb``, ``step(action) -> (rgb, done)``, ``position()`` and
``geodesic(a, b)``; an agent (``FutureNavAgent``, or any policy) has ``reset(instruction,
episode_id=None)`` and ``act(rgb) -> action``.

Episodes are dealt to ranks round-robin (``episodes[rank::world_size]``). Each finished episode is
written at once to ``OUT/{episode_id}.json`` (through a temporary file and a rename), so an
interrupted evaluation, rerun, skips what is done; an unreadable file is run again, with a message.
A record also says what it was run under (the episode's instruction, goal and reference path, the
step limit, the DTW variant): a directory holding results of another evaluation (another world,
split or ``max_steps``) is refused, naming the file and what differs, never mixed in.
Once every rank is done, rank 0 reads every episode's file, writes ``OUT/summary.json`` and
returns it with a printed table.

An episode ends when the agent says STOP, when the environment says it is done, or after
``max_steps`` actions (VLN-CE: 500); success needs the STOP.
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from fnav_data.conventions import MAX_EPISODE_STEPS  # VLN-CE's episode limit, 500

from fnav_train.actions import ACTION_NAMES, STOP
from fnav_train.atomic import write_text
from fnav_train.evaluate.metrics import (
    DTW_FASTDTW,
    EpisodeTrajectory,
    aggregate_metrics,
    compute_episode_metrics,
    format_metrics_table,
)
from fnav_train.evaluate.metrics import EpisodeMetrics as _EpisodeMetrics
from fnav_train.errors import FnavTrainError

SUMMARY_FILE = "summary.json"


class ClosedLoopError(FnavTrainError, RuntimeError):
    """An agent or environment broke the contract: names the episode and what was wrong."""


@dataclass(frozen=True)
class NavigationEpisode:
    """What an environment's episode carries: the instruction, start and goal positions, the
    reference path nDTW compares against (for VLN-CE numbers, the ground truth ``locations``)
    and the geodesic start-goal length l*."""

    episode_id: str | int
    instruction: str
    start: Sequence[float]
    goal: Sequence[float]
    reference_path: Sequence[Sequence[float]]
    shortest_path_length: float


class Environment(Protocol):
    def episodes(self) -> Sequence[NavigationEpisode]: ...
    def reset(self, episode: NavigationEpisode) -> np.ndarray: ...
    def step(self, action: int) -> tuple[np.ndarray, bool]: ...
    def position(self) -> np.ndarray: ...
    def geodesic(self, a: np.ndarray, b: np.ndarray) -> float: ...


class Agent(Protocol):
    def reset(self, instruction: str, episode_id: Any = None) -> None: ...
    def act(self, rgb: np.ndarray) -> int: ...


class _Running:
    """An episode in progress on one environment."""

    def __init__(self, episode: NavigationEpisode, env: Environment, state: Any, rgb: np.ndarray):
        self.episode, self.env, self.state, self.rgb = episode, env, state, rgb
        self.positions = [np.asarray(env.position(), dtype=np.float64)]
        self.actions: list[int] = []
        self.stopped = False


class _PlainAgents:
    """Episodes of an agent that has only ``reset`` and ``act``: the agent itself when one episode
    runs at a time (as the caller expects of it), else a copy per episode."""

    def __init__(self, agent: Agent, copies: bool):
        self.agent, self.copies = agent, copies

    def start(self, instruction: str, episode_id: Any = None) -> Agent:
        import copy

        own = copy.deepcopy(self.agent) if self.copies else self.agent
        own.reset(instruction, episode_id=episode_id)
        return own

    def act_batch(self, agents: list[Agent], frames: list[np.ndarray]) -> list[int]:
        return [agent.act(rgb) for agent, rgb in zip(agents, frames)]


def batched(agent: Agent, parallel: int) -> Any:
    """The agent's many-episode interface (``start``, ``act_batch``) for ``parallel`` episodes at
    once: its own (FutureNavAgent's), else the agent itself, one episode at a time, or a copy of
    it per episode."""
    if hasattr(agent, "act_batch") and hasattr(agent, "start"):
        return agent
    return _PlainAgents(agent, copies=parallel > 1)


def run_episodes(agent: Agent, envs: Sequence[Environment], episodes: Sequence[NavigationEpisode], *,
                 max_steps: int = MAX_EPISODE_STEPS, dtw_variant: str = DTW_FASTDTW,
                 done: Callable[[dict], None] | None = None) -> list[dict]:
    """Runs ``episodes`` on the environments ``envs`` at once: each environment holds one episode
    at a time and takes the next when its episode ends; every step, the agent acts for all of
    them together (one batched model call for a FutureNavAgent). An episode's record does not
    depend on how many run beside it. ``done`` gets each record as its episode ends; the records
    are returned in the order of ``episodes``."""
    if not envs:
        raise ValueError("run_episodes needs at least one environment")
    many = batched(agent, len(envs))
    waiting = list(enumerate(episodes))
    records: dict[int, dict] = {}
    slots: list[tuple[int, _Running] | None] = [None] * len(envs)
    while waiting or any(slot is not None for slot in slots):
        for k, env in enumerate(envs):
            if slots[k] is None and waiting:
                index, episode = waiting.pop(0)
                rgb = env.reset(episode)
                slots[k] = (index, _Running(episode, env, many.start(episode.instruction,
                                                                        episode_id=episode.episode_id), rgb))
        active = [slot for slot in slots if slot is not None]
        actions = many.act_batch([running.state for _, running in active], [running.rgb for _, running in active])
        for (index, running), action in zip(active, actions):
            episode = running.episode
            if isinstance(action, bool) or not isinstance(action, int | np.integer) or \
                    not 0 <= action < len(ACTION_NAMES):
                raise ClosedLoopError(f"episode {episode.episode_id!r}, step {len(running.actions)}: the agent "
                                      f"returned {action!r}, not an action id 0..{len(ACTION_NAMES) - 1} "
                                      f"{ACTION_NAMES}")
            running.actions.append(int(action))
            running.rgb, env_done = running.env.step(int(action))
            running.positions.append(np.asarray(running.env.position(), dtype=np.float64))
            running.stopped = action == STOP
            if running.stopped or env_done or len(running.actions) >= max_steps:
                record = _episode_record(running, dtw_variant, max_steps)
                records[index] = record
                if done is not None:
                    done(record)
                slots[slots.index((index, running))] = None
    return [records[index] for index in range(len(episodes))]


def _episode_record(running: _Running, dtw_variant: str, max_steps: int) -> dict:
    episode, env = running.episode, running.env
    trajectory = EpisodeTrajectory.from_step_positions(
        episode.episode_id, np.stack(running.positions), stop_called=running.stopped, goal=episode.goal,
        reference_path=episode.reference_path, shortest_path_length=episode.shortest_path_length,
    )
    metrics = compute_episode_metrics(trajectory, distance=env.geodesic, dtw_variant=dtw_variant)
    return {"episode_id": episode.episode_id, "instruction": episode.instruction,
            "actions": [ACTION_NAMES[a] for a in running.actions], "max_steps": max_steps,
            "trajectory": trajectory.to_dict(), "metrics": metrics.to_dict()}


def run_episode(agent: Agent, env: Environment, episode: NavigationEpisode, *,
                max_steps: int = MAX_EPISODE_STEPS, dtw_variant: str = DTW_FASTDTW) -> dict:
    """Runs one episode; returns its record: the actions, the trajectory and the metrics."""
    return run_episodes(agent, [env], [episode], max_steps=max_steps, dtw_variant=dtw_variant)[0]


def episode_file(out_dir: Path, episode_id: str | int) -> Path:
    """``OUT/{episode_id}.json``; characters a file name cannot hold become ``_`` (the record
    inside names the episode exactly, and is checked on reading)."""
    return out_dir / f"{re.sub(r'[^A-Za-z0-9._-]', '_', str(episode_id))}.json"


def _read_record(path: Path, episode: NavigationEpisode, max_steps: int, dtw_variant: str) -> dict | str:
    """The finished record of ``episode``, or why it cannot be read (it is run again). A record
    of another evaluation is an error (:func:`_other_evaluation`): rerunning over it would lose it,
    and using it would mix two evaluations into one summary."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        return f"{path}: unreadable ({e})"
    if not isinstance(record, dict) or record.get("episode_id") != episode.episode_id or "metrics" not in record:
        return f"{path}: not the record of episode {episode.episode_id!r}"
    differences = _other_evaluation(record, episode, max_steps, dtw_variant)
    if differences:
        raise ClosedLoopError(
            f"{path}: a result of another evaluation ({'; '.join(differences)}); a directory holds one "
            f"evaluation's results: write this one to another directory (fnav-train eval --out) or remove "
            f"{path.parent}")
    return record


def _other_evaluation(record: dict, episode: NavigationEpisode, max_steps: int, dtw_variant: str) -> list[str]:
    """What a finished record was run under that this evaluation is not: the episode (another
    world's or split's episode of the same id has another instruction, goal or reference path),
    the step limit or the DTW variant."""
    differences = []
    if record.get("instruction") != episode.instruction:
        differences.append(f"instruction {_short(record.get('instruction'))} against {_short(episode.instruction)}")
    trajectory = record.get("trajectory") if isinstance(record.get("trajectory"), dict) else {}
    for name, value in (("goal", episode.goal), ("reference_path", episode.reference_path),
                        ("shortest_path_length", episode.shortest_path_length)):
        if not _same_numbers(trajectory.get(name), value):
            differences.append(f"{name} {_short(trajectory.get(name))} against {_short(value)}")
    if record.get("max_steps") != max_steps:
        limit = record.get("max_steps", "not recorded (a record written before fnav kept it)")
        differences.append(f"max_steps {limit} against {max_steps}")
    metrics = record.get("metrics") if isinstance(record.get("metrics"), dict) else {}
    if metrics.get("dtw_variant") != dtw_variant:
        differences.append(f"DTW {metrics.get('dtw_variant')!r} against {dtw_variant!r}")
    return differences


def _same_numbers(recorded: Any, expected: Any) -> bool:
    """Whether a record's numbers (through JSON) are the episode's (float32 positions included)."""
    try:
        a, b = np.asarray(recorded, dtype=np.float64), np.asarray(expected, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0.0, atol=1e-6))


def _short(value: Any) -> str:
    """``value``'s repr, cut to 50 characters for a message."""
    text = repr(value)
    return text if len(text) <= 50 else text[:47] + "..."


def _unique_episodes(env: Environment) -> list[NavigationEpisode]:
    episodes = list(env.episodes())
    files: dict[Path, str | int] = {}
    for episode in episodes:
        name = episode_file(Path("."), episode.episode_id)
        if name in files:
            raise ClosedLoopError(f"episodes {files[name]!r} and {episode.episode_id!r} share the result file "
                                  f"{name} (episode ids must be unique)")
        files[name] = episode.episode_id
    return episodes


def evaluate_closed_loop(
    agent: Agent,
    env: Environment | Sequence[Environment],
    out_dir: str | os.PathLike,
    *,
    rank: int = 0,
    world_size: int = 1,
    max_steps: int = MAX_EPISODE_STEPS,
    dtw_variant: str = DTW_FASTDTW,
    barrier: Callable[[], None] | None = None,
    report: Callable[[str], None] = print,
    progress: str | None = None,
) -> dict | None:
    """Runs this rank's unfinished episodes, then (``barrier``, e.g. ``torch.distributed.barrier``,
    between the ranks) rank 0 summarises every episode; returns the summary on rank 0, else None.
    ``env``: one environment, or several that run episodes side by side (:func:`run_episodes`;
    the episodes come from the first).
    The summary: ``aggregate_metrics`` of all episodes, ``table`` (Markdown) and how many episodes
    rank 0 ran and skipped in this call. ``progress``: a label for a progress bar on stderr (shown
    when it is a terminal)."""
    from tqdm import tqdm

    if not 0 <= rank < world_size:
        raise ValueError(f"rank {rank} is not in a world of {world_size}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    envs = list(env) if isinstance(env, Sequence) else [env]
    episodes = _unique_episodes(envs[0])
    skipped = 0
    todo = []
    for episode in episodes[rank::world_size]:
        path = episode_file(out, episode.episode_id)
        if path.exists():
            record = _read_record(path, episode, max_steps, dtw_variant)
            if isinstance(record, dict):
                skipped += 1
                continue
            report(f"{record}; running episode {episode.episode_id!r} again")
        todo.append(episode)
    with tqdm(total=len(todo), desc=progress, unit="episode", file=sys.stderr, dynamic_ncols=True,
              disable=True if progress is None else None) as bar:
        def finished(record: dict) -> None:
            write_text(episode_file(out, record["episode_id"]), json.dumps(record, indent=1))
            bar.update(1)

        run_episodes(agent, envs, todo, max_steps=max_steps, dtw_variant=dtw_variant, done=finished)
    ran = len(todo)
    if barrier is not None:
        barrier()
    if rank != 0:
        return None
    results, missing = [], []
    for episode in episodes:
        record = _read_record(episode_file(out, episode.episode_id), episode, max_steps, dtw_variant)
        if isinstance(record, dict):
            results.append(_EpisodeMetrics(**record["metrics"]))
        else:
            missing.append(record)
    if missing:
        raise ClosedLoopError(f"{len(missing)} of {len(episodes)} episodes have no usable result "
                              f"(did every rank finish?): " + "; ".join(missing[:3]))
    summary = aggregate_metrics(results)
    summary["table"] = format_metrics_table({"closed loop": summary})
    summary["ran"], summary["skipped"] = ran, skipped
    write_text(out / SUMMARY_FILE, json.dumps(summary, indent=1))
    return summary
