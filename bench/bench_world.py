"""Speed of the built-in world: rendering, expert episodes, and closed-loop evaluation of trivial
policies (the issue's bar: 100 episodes well under a minute).

    python bench/bench_world.py [--episodes 100] [--repeat 3]

Writes a world (train 40 episodes for the baselines' statistics, val_unseen --episodes) into a
temporary directory, then times, as medians of --repeat runs: rendering one 64x64 frame; the
closed-loop evaluation of the random and forward-then-stop agents over every val_unseen episode
(the metrics included); and, once, the generation itself (episodes/s on one worker and on all
cores). Prints a table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    from fnav_data.world import WorldEnvironment, WorldOptions, synth_world
    from fnav_data.world.generate import houses_for
    from fnav_data.world.render import Renderer
    from fnav_train.evaluate.world import evaluate_in_world, reference_agents

    options = WorldOptions(episodes={"train": 40, "val_unseen": args.episodes})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, None):
            start = time.perf_counter()
            synth_world(Path(tmp) / f"world-{workers}", options, workers=workers, progress=False)
            seconds = time.perf_counter() - start
            total = options.episodes["train"] + args.episodes
            rows.append((f"synth-world, {total} episodes, workers={workers or 'all'}", seconds,
                         f"{total / seconds:.1f} episodes/s"))
        world = Path(tmp) / "world-1"

        renderer = Renderer(houses_for(options)[0], 64, 64)
        rng = np.random.default_rng(0)
        poses = [(rng.uniform(1, 4), rng.uniform(1, 4), rng.uniform(0, 6.3)) for _ in range(200)]
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            for pose in poses:
                renderer.render(*pose)
            times.append((time.perf_counter() - start) / len(poses))
        frame = statistics.median(times)
        rows.append(("render one 64x64 frame", frame, f"{1 / frame:.0f} frames/s"))

        env = WorldEnvironment(world, "val_unseen")
        for label, agent in reference_agents(world).items():
            times = []
            for k in range(args.repeat):
                start = time.perf_counter()
                evaluate_in_world({label: agent}, world, "val_unseen", Path(tmp) / f"eval-{label}-{k}", maps=0,
                                  progress=False, report=lambda message: None)
                times.append(time.perf_counter() - start)
            summary = json.loads((Path(tmp) / f"eval-{label}-0" / label / "summary.json").read_text())
            rows.append((f"closed loop, {len(env.episodes())} episodes, {label}", statistics.median(times),
                         f"{summary['steps_taken'] * summary['episodes'] / statistics.median(times):.0f} steps/s, "
                         f"SR {summary['success']:.2f}"))

    print(f"| {'what':<58} | {'seconds (median)':>16} | {'rate':<28} |")
    print(f"|{'-' * 60}|{'-' * 17}:|{'-' * 30}|")
    for what, seconds, rate in rows:
        print(f"| {what:<58} | {seconds:>16.4f} | {rate:<28} |")


if __name__ == "__main__":
    main()
