"""``fnav-train train`` (a run from a config) and ``fnav-train resume`` (a run from its latest
valid checkpoint)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fnav_train.commands.common import EXAMPLES, PROG, add_command, add_run, add_until_step


TRAIN_HELP = """\
Train from --config (a YAML file of the run-config tree: model, objectives, data, optim, schedule,
train, distributed, logging, checkpoint; see fnav_train/run/schema.py) into --out. The config is
checked completely before any work: an unknown key, a wrong type or a missing file is an error
naming the key. Run it as one process or under torchrun (one process per GPU). A --out that
holds a run already is refused (continue it with resume), except under torchrun --max-restarts:
a restart of the job that started the run continues it from its newest checkpoint.
SIGTERM or SIGINT (Ctrl-C) stops after the step with a checkpoint (exit status 143 / 130; a
second Ctrl-C stops at once); resume continues from there."""


RESUME_HELP = """\
Continue RUN from its newest complete checkpoint, with the config saved in RUN/config.yaml.
A checkpoint that is half-written or damaged is reported and the one before it is used. The
losses continue exactly as if the run had not stopped; a different number of processes
continues the epoch without repeating or skipping samples."""


def add_train_command(subcommands) -> None:
    parser = add_command(subcommands, "train", "train a model from a run config", TRAIN_HELP, EXAMPLES)
    parser.add_argument("--config", required=True, metavar="YAML", help="the run config (a recipe)")
    parser.add_argument("--out", required=True, metavar="RUN", help="the run directory to create")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override one setting, the value read as YAML: --set optim.lr=3e-4 "
                             "--set 'data.datasets=[a, b]' (repeatable)")
    parser.add_argument("--dry-run", action="store_true",
                        help="check the config and its paths, print the resolved config and exit")
    add_until_step(parser)
    parser.set_defaults(handler=run_train)


def run_train(args: argparse.Namespace) -> int:
    from fnav_train.run.loading import load_run_config, run_config_to_dict

    config = load_run_config(args.config, args.overrides, check_paths=True)
    out = Path(args.out)
    if args.dry_run:
        import yaml

        print(yaml.safe_dump(run_config_to_dict(config), sort_keys=False, allow_unicode=True), end="")
        return 0
    from fnav_train.train.loop import train

    result = train(config, out, until_step=args.until_step)
    if result.stopped_by:
        return _stopped(result.stopped_by)
    return 0 if result.step >= 1 else 1


def _stopped(signum: int) -> int:
    from fnav_train.train.distributed import exit_status

    return exit_status(signum)


def add_resume_command(subcommands) -> None:
    parser = add_command(subcommands, "resume", "continue a run from its latest valid checkpoint",
                          RESUME_HELP, EXAMPLES)
    add_run(parser)
    add_until_step(parser)
    parser.set_defaults(handler=run_resume)


def run_resume(args: argparse.Namespace) -> int:
    from fnav_train.run.loading import load_run_config
    from fnav_train.run.schema import ConfigError

    run = Path(args.run)
    config_path = run / "config.yaml"
    if not config_path.is_file():
        raise ConfigError(f"{run}: not a run directory (no config.yaml); start one with `{PROG} train`")
    config = load_run_config(config_path, check_paths=True)
    from fnav_train.train.loop import train

    result = train(config, run, resume=True, until_step=args.until_step)
    return _stopped(result.stopped_by) if result.stopped_by else 0
