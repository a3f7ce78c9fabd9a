"""``fnav-train dagger``: rounds of DAgger in the built-in world on top of a run."""

from __future__ import annotations

import argparse

from fnav_train.commands.common import add_command, add_run, positive_int, say


DAGGER_HELP = """\
DAgger in the built-in world: RUN's policy drives the world's train episodes (the training
houses), the world's exact expert labels every state it visits with its shortest-path action to
the goal, and training continues on the expert data and those states together. Per round R:

  1. rollouts of the newest model (round 1: RUN's newest checkpoint), --parallel at once; the
     action taken is the expert's with probability beta**R, else the policy's (a STOP of the
     policy away from the goal is not taken); past --max-steps the expert finishes the route;
  2. the rollouts in the StreamVLN DAgger layout (RUN/dagger/round-R/rollouts/FnavDagger/:
     annotations.json with each frame's label, images/NAME/rgb/NNN.png), their shards
     (fnav-data build-shards, the run's history length) and feature cache (the run's spatial
     encoder, model.spatial_weights, as its targets were made);
  3. --steps optimizer steps of the run's recipe on the run's datasets plus every round's DAgger
     shards so far, from the previous model's weights (model.init_checkpoint): a run of its own,
     RUN/dagger/round-R/run, that eval, export and serve take like any other.

Each stage is kept (each rollout as it ends), so a rerun (after a stop, or with more --rounds)
continues where it stopped; round.json marks a finished round. SIGTERM or SIGINT (Ctrl-C) stops
at a safe point (the rollouts that ended are kept, training stops after its step with a
checkpoint; exit status 143 / 130), saying where a rerun continues; a second Ctrl-C stops at
once. The same options give the same files. See fnav_train/train/dagger.py (what the labels mean
for the inverse and forward heads)."""


DAGGER_EXAMPLES = """\
example:
  fnav-train dagger runs/world --world worlds/w0 --rounds 1 --steps 600
  fnav-train eval runs/world/dagger/round-1/run --world worlds/w0 --split val_unseen --episodes 100
"""


def add_dagger_command(subcommands) -> None:
    from fnav_train.train.dagger import DaggerOptions

    defaults = DaggerOptions()
    parser = add_command(subcommands, "dagger", "DAgger rounds in the built-in world (expert-labelled rollouts)",
                          DAGGER_HELP, DAGGER_EXAMPLES)
    add_run(parser)
    parser.add_argument("--world", required=True, metavar="DIR",
                        help="the world RUN trained in (fnav-data synth-world)")
    parser.add_argument("--rounds", type=positive_int, default=defaults.rounds,
                        help="rounds to have done (default %(default)s)")
    parser.add_argument("--steps", type=positive_int, default=defaults.steps,
                        help="optimizer steps per round (default %(default)s)")
    parser.add_argument("--beta", type=float, default=defaults.beta,
                        help="round R takes the expert's action with probability beta**R (default %(default)s)")
    parser.add_argument("--episodes", type=positive_int, metavar="N",
                        help="roll out the first N train episodes (default: all)")
    parser.add_argument("--max-steps", type=positive_int, default=defaults.max_steps,
                        help="policy steps per rollout before the expert finishes it (default %(default)s)")
    parser.add_argument("--parallel", type=positive_int, default=defaults.parallel,
                        help="rollouts side by side, one batched model call per step (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="the mixing's seed (default %(default)s)")
    parser.set_defaults(handler=run_dagger_command)


def run_dagger_command(args: argparse.Namespace) -> int:
    from fnav_train.train.dagger import DaggerError, DaggerOptions, run_dagger
    from fnav_train.run.model import RunError

    if not 0.0 <= args.beta <= 1.0:
        raise RunError(f"--beta must be in [0, 1], got {args.beta}")
    options = DaggerOptions(rounds=args.rounds, steps=args.steps, beta=args.beta, episodes=args.episodes,
                            max_steps=args.max_steps, parallel=args.parallel, seed=args.seed)
    try:
        outcome = run_dagger(args.run, args.world, options, report=say)
    except DaggerError as e:
        raise RunError(str(e)) from None
    if outcome.stopped_by:
        from fnav_train.train.distributed import exit_status

        return exit_status(outcome.stopped_by)
    say(f"DAgger done: {len(outcome.rounds)} round(s); the newest model: {outcome.rounds[-1].run}")
    return 0
