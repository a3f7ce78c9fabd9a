"""Batched closed loop: episode-steps per second of a trained tiny FutureNav driving the built-in
world, one episode at a time against many side by side (CPU; not CI).

    python bench/bench_closed_loop.py --work /tmp/bench-closed-loop [--run RUN --world WORLD]
        [--episodes 32] [--max-steps 60] [--parallel 1,4,16] [--repeat 3]

Without --run, a small world (160 training episodes) and a 200-step world-cpu run on it are made
under --work once and reused. Then each loop runs the same --episodes val_unseen episodes
(at most --max-steps actions) --repeat times; the table gives the median episode-steps per second
and its ratios to the two one-at-a-time loops:

* ``re-encode``: one episode at a time, every shown frame through the vision tower again at every
  step (its pixels decoded again), as the agent did before frames were kept;
* ``parallel N``: N environments side by side, one batched model call per step, each frame's
  vision-tower and spatial-encoder output computed once (``parallel 1``: the one-at-a-time loop).

Every loop's per-episode records (actions, trajectory, metrics) are compared with the
one-at-a-time loop's and the table says whether they are identical.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "train"))  # learning_world: the test scaffolding
WORLD_CPU = ROOT / "src-train" / "configs" / "world-cpu.yaml"


def prepare(work: Path) -> tuple[Path, Path]:
    from fnav_data.world import WorldOptions
    from fnav_train import cli
    from learning_world import prepare_learning_world

    prepared = prepare_learning_world(work, WorldOptions(episodes={"train": 160, "val_unseen": 40}))
    run = work / "run"
    if not (run / "checkpoints" / "latest").exists():
        settings = [f"data.datasets=[{prepared.train}]", f"model.spatial_weights={prepared.weights}",
                    "schedule.total_steps=200", "checkpoint.every=200", "logging.tensorboard=false"]
        assert cli.main(["train", "--config", str(WORLD_CPU), "--out", str(run),
                         *[part for setting in settings for part in ("--set", setting)]]) == 0
    return run, prepared.world


def make_reencoding(agent_class):
    import torch

    class ReencodingAgent(agent_class):
        """Decides from the shown frames' pixels at every step (the tower over all of them)."""

        @torch.inference_mode()  # as the agent's own act_batch
        def act_batch(self, episodes, frames):
            from fnav_train.serve.inference import predict_action

            assert len(episodes) == 1
            (episode,) = episodes
            episode.frames.extend(self._encode_frames(episodes, frames))
            prediction = predict_action(self.model, self.prompt_of(episode), self.vocabulary,
                                        max_new_tokens=self.max_new_tokens)
            episode.texts.append(prediction.texts[0])
            return [int(prediction.actions[0])]

    return ReencodingAgent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--run", type=Path)
    parser.add_argument("--world", type=Path)
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--max-steps", type=int, default=60)
    parser.add_argument("--parallel", default="1,4,16")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    import torch

    from fnav_data.world import WorldEnvironment
    from fnav_train.serve.agent import FutureNavAgent
    from fnav_train.evaluate.closed_loop import run_episodes
    from fnav_train.run.model import load_run_model
    from fnav_train.serve.agent import run_agent

    torch.set_num_threads(torch.get_num_threads())
    args.work.mkdir(parents=True, exist_ok=True)
    run, world = (args.run, args.world) if args.run else prepare(args.work)
    model, resolved, step = load_run_model(run, report=None)
    agent = run_agent(model, resolved, max_steps=args.max_steps + 1)
    reencoding = make_reencoding(FutureNavAgent)(model, agent.chat, vocabulary=agent.vocabulary,
                                                 max_history=agent.max_history, max_steps=agent.max_steps,
                                                 **agent.image_options)
    env = WorldEnvironment(world, "val_unseen", max_episodes=args.episodes, max_steps=args.max_steps)
    episodes = env.episodes()
    loops = [("re-encode", reencoding, 1)] + [(f"parallel {n}", agent, n) for n in map(int, args.parallel.split(","))]
    rates, records = {}, {}
    for _ in range(args.repeat):
        for label, used, parallel in loops:  # interleaved, so a slow spell of the machine hits every loop
            start = time.perf_counter()
            done = run_episodes(used, env.parallel(parallel), episodes, max_steps=args.max_steps)
            seconds = time.perf_counter() - start
            steps = sum(len(record["actions"]) for record in done)
            rates.setdefault(label, []).append(steps / seconds)
            records.setdefault(label, done)
    before = statistics.median(rates["re-encode"])
    one = statistics.median(rates["parallel 1"])
    print(f"closed loop of {run} (step {step}) in {world}: {len(episodes)} val_unseen episodes, at most "
          f"{args.max_steps} actions, {sum(len(r['actions']) for r in records['parallel 1'])} episode-steps; "
          f"medians of {args.repeat} runs, {torch.get_num_threads()} threads")
    print(f"| {'loop':<12} | {'episode-steps/s (min / median / max)':>38} | {'vs re-encode':>12} | "
          f"{'vs parallel 1':>13} | {'records identical':>17} |")
    print(f"|{'-' * 14}|{'-' * 39}:|{'-' * 13}:|{'-' * 14}:|{'-' * 18}:|")
    for label, values in rates.items():
        spread = f"{min(values):.1f} / {statistics.median(values):.1f} / {max(values):.1f}"
        same = "yes" if records[label] == records["parallel 1"] else "NO"
        median = statistics.median(values)
        print(f"| {label:<12} | {spread:>38} | {median / before:>11.2f}x | {median / one:>12.2f}x | {same:>17} |")

if __name__ == "__main__":
    main()
