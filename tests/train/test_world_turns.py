"""bench/world_turns.py, the failure analysis of a world agent's first turns: it counts the turns
in place before the first other action, the agent's against the expert's, from real closed-loop
result files of the built-in world."""

from __future__ import annotations

import importlib.util
import itertools
import json
import subprocess
import sys
from pathlib import Path

from fnav_data.world import WorldEnvironment, WorldOptions, synth_world
from fnav_train.actions import ACTION_NAMES, TURN_LEFT, TURN_RIGHT

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "world_turns.py"
SMALL = WorldOptions(seed=5, train_houses=1, unseen_houses=1, episodes={"train": 2, "val_unseen": 6},
                     rooms=(1, 3), path_m=(2.0, 6.0))


def _module():
    spec = importlib.util.spec_from_file_location("world_turns", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write(agent_dir: Path, episode_id, actions: list[int], success: bool, path_length: float = 4.0,
           stopped: bool = True) -> None:
    record = {"episode_id": episode_id, "instruction": "", "actions": [ACTION_NAMES[a] for a in actions],
              "metrics": {"success": float(success), "oracle_success": float(success), "path_length": path_length},
              "trajectory": {"shortest_path_length": 4.0, "stop_called": stopped}}
    (agent_dir / f"{episode_id}.json").write_text(json.dumps(record))


def _takewhile_turns(actions: list[int]):
    return itertools.takewhile(lambda a: a in (TURN_LEFT, TURN_RIGHT), actions)


def test_first_turns_are_counted_against_the_experts(tmp_path):
    world = tmp_path / "world"
    synth_world(world, SMALL, workers=1, progress=False)
    episodes = WorldEnvironment(world, "val_unseen").episodes()
    turning = [e for e in episodes if e.expert_actions[0] in (TURN_LEFT, TURN_RIGHT)]
    assert len(turning) >= 2, "the world's routes start by turning in place"
    agent_dir = tmp_path / "FutureNav-step-10"
    agent_dir.mkdir()
    over, other_way = turning[0], turning[1]
    for episode in episodes:
        actions = list(episode.expert_actions)
        if episode is over:  # two turns more than the expert before moving on
            actions = [actions[0], actions[0], *actions]
        if episode is other_way:  # the first turns the other way, as many
            count = sum(1 for _ in _takewhile_turns(actions))
            actions = [TURN_LEFT + TURN_RIGHT - a for a in actions[:count]] + actions[count:]
        # The over-turning episode stops after 1 m of a 4 m route: a failure that stopped short.
        _write(agent_dir, episode.episode_id, actions, success=episode is not over,
               path_length=1.0 if episode is over else 4.0)
    (agent_dir / "summary.json").write_text("{}")  # an agent directory holds its summary too

    module = _module()
    expert_turns = module.leading_turns(list(over.expert_actions))[0]
    assert module.leading_turns([TURN_LEFT, TURN_LEFT, 1, TURN_LEFT]) == (2, TURN_LEFT)
    assert module.leading_turns([1, TURN_LEFT]) == (0, None)
    everyone = module.episode_rows(agent_dir, str(world), "val_unseen")
    assert len(everyone) == len(episodes)
    over_row = next(r for r in everyone if r["agent_turns"] == expert_turns + 2 and not r["success"])
    assert over_row["same_direction"] and over_row["expert_turns"] == expert_turns
    assert sum(not r["same_direction"] for r in everyone) == 1 + sum(
        e.expert_actions[0] not in (TURN_LEFT, TURN_RIGHT) for e in episodes)
    assert sum(r["agent_turns"] == r["expert_turns"] for r in everyone) == len(episodes) - 1

    done = subprocess.run([sys.executable, str(SCRIPT), str(agent_dir), "--world", str(world), "--split", "val_unseen"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"{len(episodes)} episodes" in done.stdout and "| expert's first turns |" in done.stdout
    more = [line for line in done.stdout.splitlines() if line.startswith("| ") and line.split("|")[5].strip() == "1"]
    assert len(more) == 1, done.stdout  # the one episode turned further than the expert, in its bin
    assert "how the 1 failures end" in done.stdout
    assert "| stopped short (path < 0.5 x shortest) | 1 | 0 | 0.25 |" in done.stdout
    assert "| not stopped (step limit) | 0 | 0 | - |" in done.stdout


def test_a_directory_without_results_is_an_error(tmp_path):
    world = tmp_path / "world"
    synth_world(world, SMALL, workers=1, progress=False)
    done = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path), "--world", str(world), "--split", "val_unseen"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode != 0 and "no episode results" in done.stderr
