"""How a world agent's first turns compare with the expert's: the failure analysis behind the
history-length choice of the demo's recipe (issue #40).

Nearly every route of the built-in world starts by turning in place (1 to 12 turns of 15°, the
instruction saying how far: "veer left", "take a left", "turn around"). For each episode of a
closed-loop result directory this counts the turns before the first other action, the agent's
and the expert's, and prints how the two agree, binned by the expert's count; how many
episodes end at each step count (a spike at ``max_history + 1`` is the first step whose prompt
no longer shows every frame); and how the failures end: stopped short (a path under half the
shortest path's length), stopped after as far or farther, or not stopped (the step limit).

    python bench/world_turns.py RUN/eval/closed_loop/val_tune/FutureNav-step-2800 --world WORLD --split val_tune
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import Counter
from pathlib import Path

from fnav_data.world import WorldEnvironment
from fnav_train.actions import ACTION_IDS, TURN_LEFT, TURN_RIGHT

TURNS = (TURN_LEFT, TURN_RIGHT)
EXPERT_BINS = ((1, 2), (3, 5), (6, 8), (9, 12))


def leading_turns(actions: list[int]) -> tuple[int, int | None]:
    """The number of turns before the first other action, and the first turn's direction."""
    count = 0
    while count < len(actions) and actions[count] in TURNS:
        count += 1
    return count, (actions[0] if count else None)


def episode_rows(agent_dir: Path, world: str, split: str) -> list[dict]:
    experts = {episode.episode_id: list(episode.expert_actions)
               for episode in WorldEnvironment(world, split).episodes()}
    rows = []
    for path in sorted(agent_dir.glob("*.json")):
        if path.name == "summary.json":
            continue
        record = json.loads(path.read_text(encoding="utf-8"))
        agent = [ACTION_IDS[name] for name in record["actions"]]
        expert_count, expert_first = leading_turns(experts[record["episode_id"]])
        agent_count, agent_first = leading_turns(agent)
        metrics, trajectory = record["metrics"], record.get("trajectory", {})
        shortest = trajectory.get("shortest_path_length")
        rows.append({"success": bool(metrics["success"]), "steps": len(agent),
                     "expert_turns": expert_count, "agent_turns": agent_count,
                     "same_direction": expert_first is not None and expert_first == agent_first,
                     "stopped": trajectory.get("stop_called"), "oracle_success": metrics.get("oracle_success"),
                     "path_ratio": metrics["path_length"] / shortest if shortest and "path_length" in metrics
                     else None})
    if not rows:
        raise SystemExit(f"{agent_dir}: no episode results (*.json) in it")
    return rows


def report(rows: list[dict]) -> str:
    same = [row for row in rows if row["same_direction"]]
    lines = [f"{len(rows)} episodes, SR {sum(row['success'] for row in rows) / len(rows):.2f}; "
             f"the first turn in the expert's direction in {len(same)}",
             "", "| expert's first turns | episodes | agent's turns: median | exactly as the expert | more | fewer "
             "| SR |", "|---|---:|---:|---:|---:|---:|---:|"]
    for low, high in EXPERT_BINS:
        group = [row for row in same if low <= row["expert_turns"] <= high]
        if not group:
            continue
        turns = [row["agent_turns"] for row in group]
        lines.append(f"| {low}-{high} | {len(group)} | {statistics.median(turns):g} | "
                     f"{sum(row['agent_turns'] == row['expert_turns'] for row in group)} | "
                     f"{sum(row['agent_turns'] > row['expert_turns'] for row in group)} | "
                     f"{sum(row['agent_turns'] < row['expert_turns'] for row in group)} | "
                     f"{sum(row['success'] for row in group) / len(group):.2f} |")
    if len(same) > 1:
        lines += ["", "correlation of the agent's and the expert's first turns (same direction): "
                  f"{statistics.correlation([r['expert_turns'] for r in same], [r['agent_turns'] for r in same]):.2f}"]
    lines += ["", "agent's first turns: " + ", ".join(f"{k}: {v}" for k, v in sorted(Counter(
        row["agent_turns"] for row in rows).items())),
        "episode lengths (actions incl. STOP), the five most common: " + ", ".join(
            f"{k}: {v}" for k, v in Counter(row["steps"] for row in rows).most_common(5))]
    return "\n".join(lines + failure_endings(rows))


def failure_endings(rows: list[dict]) -> list[str]:
    """How the failed episodes end, against the shortest path's length (older result files
    without the trajectory are left out, and said so)."""
    known = [row for row in rows if row["path_ratio"] is not None and row["stopped"] is not None]
    failed = [row for row in known if not row["success"]]
    if not failed:
        return ["", f"how the failures end: no failed episode with its trajectory ({len(rows) - len(known)} "
                    "without one)"]
    stopped = [row for row in failed if row["stopped"]]
    short = [row for row in stopped if row["path_ratio"] < 0.5]
    groups = (("stopped short (path < 0.5 x shortest)", short),
              ("stopped after >= 0.5 x shortest", [row for row in stopped if row["path_ratio"] >= 0.5]),
              ("not stopped (step limit)", [row for row in failed if not row["stopped"]]))
    lines = ["", f"how the {len(failed)} failures end (of {len(known)} episodes with a trajectory):", "",
             "| ending | episodes | passed within the success radius | median path / shortest |",
             "|---|---:|---:|---:|"]
    for name, group in groups:
        median = f"{statistics.median(row['path_ratio'] for row in group):.2f}" if group else "-"
        lines.append(f"| {name} | {len(group)} | {sum(bool(row['oracle_success']) for row in group)} | {median} |")
    successes = [row["path_ratio"] for row in known if row["success"]]
    if successes:
        lines += ["", f"successes: median path / shortest {statistics.median(successes):.2f}"]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agent_dir", type=Path, help="one agent's closed-loop results: {episode_id}.json files")
    parser.add_argument("--world", required=True, help="the world directory (fnav-data synth-world)")
    parser.add_argument("--split", required=True, help="the split those episodes come from, e.g. val_tune")
    args = parser.parse_args()
    print(report(episode_rows(args.agent_dir, args.world, args.split)))


if __name__ == "__main__":
    main()
