"""Closed-loop evaluation in the built-in world (``fnav-data synth-world``): agents driven through
:class:`fnav_data.world.WorldEnvironment` by :func:`fnav_train.evaluate.closed_loop.evaluate_closed_loop`,
one table with VLN-CE's reference agents beside them, and top-down maps.

Output (``OUT``, e.g. ``RUN/eval/closed_loop/val_unseen``)::

    {agent}/{episode_id}.json, {agent}/summary.json   per agent (resumable, see closed_loop); the
                                                      directory is the label, [^A-Za-z0-9._-] -> "-"
    table.md                                          the metrics table, one row per agent
    summary.json                                      every agent's summary
    maps.png                                          the first agent's first episodes, top down
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path

from fnav_train.atomic import replace_file, write_text
from fnav_train.evaluate.baselines import ForwardThenStopAgent, RandomAgent
from fnav_train.evaluate.closed_loop import MAX_EPISODE_STEPS, Agent, episode_file, evaluate_closed_loop
from fnav_train.evaluate.metrics import DTW_FASTDTW, format_metrics_table

RANDOM_LABEL = "random"
#: Episodes run side by side by default (measured by bench/bench_closed_loop.py).
DEFAULT_PARALLEL = 16
FORWARD_LABEL = "forward-then-stop"


def reference_agents(world_dir: str | os.PathLike, seed: int = 0) -> dict[str, Agent]:
    """VLN-CE's random agent (the train split's action shares) and the forward-then-stop agent
    (the train split's mean number of forward steps), from the world's own statistics."""
    from fnav_data.world import load_world
    from fnav_data.world.generate import mean_forward_steps

    summary = load_world(world_dir)["summary"]
    if "train" not in summary["splits"]:
        raise ValueError(f"{world_dir}: the world has no train split to take the baselines' statistics from")
    return {RANDOM_LABEL: RandomAgent(summary["splits"]["train"]["action_share"], seed=seed),
            FORWARD_LABEL: ForwardThenStopAgent(mean_forward_steps(summary))}


def evaluate_in_world(
    agents: Mapping[str, Agent],
    world_dir: str | os.PathLike,
    split: str,
    out_dir: str | os.PathLike,
    *,
    episodes: int | None = None,
    max_steps: int = MAX_EPISODE_STEPS,
    maps: int = 4,
    rank: int = 0,
    world_size: int = 1,
    barrier: Callable[[], None] | None = None,
    dtw_variant: str = DTW_FASTDTW,
    report: Callable[[str], None] = print,
    progress: bool = True,
    parallel: int = DEFAULT_PARALLEL,
    shuffle_instructions: bool = False,
) -> dict | None:
    """Runs every agent over the split's first ``episodes`` episodes, ``parallel`` of them side
    by side (one batched model call per step); on rank 0 returns ``{"summaries": {label:
    summary}, "table": markdown}`` and writes the files above. An episode ends at STOP or after
    ``max_steps`` actions (VLN-CE: 500). ``shuffle_instructions``: every episode is given another
    episode's instruction (the control that tells whether an agent reads its instruction)."""
    from fnav_data.world import WorldEnvironment

    env = WorldEnvironment(world_dir, split, max_episodes=episodes, max_steps=max_steps,
                           shuffle_instructions=shuffle_instructions)
    envs = env.parallel(parallel)
    out = Path(out_dir)
    summaries = {}
    for label, agent in agents.items():
        summary = evaluate_closed_loop(agent, envs, agent_dir(out, label), rank=rank, world_size=world_size,
                                       barrier=barrier, max_steps=max_steps,
                                       dtw_variant=dtw_variant, report=report,
                                       progress=f"closed loop {label}" if progress else None)
        if summary is not None:
            summary.pop("table", None)
            summaries[label] = summary
    if rank != 0:
        return None
    table = format_metrics_table(summaries)
    write_text(out / "table.md", table + "\n")
    write_text(out / "summary.json", json.dumps(summaries, indent=1))
    if maps > 0 and agents:
        write_maps(env, agent_dir(out, next(iter(agents))), out / "maps.png", maps)
    return {"summaries": summaries, "table": table}


def agent_dir(out: Path, label: str) -> Path:
    """Where an agent's per-episode results go: its label with characters a path would not
    want replaced by ``-`` ("FutureNav step 600" -> "FutureNav-step-600")."""
    return Path(out) / re.sub(r"[^A-Za-z0-9._-]", "-", label)


def write_maps(env, records_dir: Path, out: Path, count: int) -> Path:
    """Top-down maps of the first ``count`` episodes of ``env`` from their result files."""
    from fnav_data.world.topdown import draw_map, tile

    images = []
    for episode in env.episodes()[:count]:
        record = json.loads(episode_file(records_dir, episode.episode_id).read_text(encoding="utf-8"))
        metrics = record["metrics"]
        title = (f"episode {episode.episode_id}: NE {metrics['distance_to_goal']:.2f} m, "
                 f"SR {metrics['success']:.0f}, SPL {metrics['spl']:.2f}")
        images.append(draw_map(env.houses[episode.house], reference=episode.reference_path,
                               agent=record["trajectory"]["positions"], start=episode.start, goal=episode.goal,
                               title=title))
    sheet = tile(images, columns=2)
    return replace_file(out, lambda path: sheet.save(path, "PNG"))
