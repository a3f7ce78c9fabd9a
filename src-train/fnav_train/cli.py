"""``fnav-train``: train FutureNav from a dataset directory with one command.

Subcommands, one module each in :mod:`fnav_train.commands`: ``train``, ``resume`` (the loop,
:mod:`fnav_train.train.loop`), ``eval`` (open- and closed-loop metrics of a checkpoint,
:mod:`fnav_train.evaluate`), ``export`` (a checkpoint as a released-style model directory,
:mod:`fnav_train.model.export`), ``serve`` (an exported model to robots over HTTP,
:mod:`fnav_train.serve.server`), ``spatial-weights``, ``tokenizer``, ``dagger``, ``plan`` (memory and FLOPs of a recipe,
:mod:`fnav_train.run.plan`), ``plot`` (the
losses and learning rates of ``RUN/log.jsonl``) and ``report`` (runs as a page for the browser,
:mod:`fnav_train.report`). ``eval`` and ``export`` rebuild the model of a
checkpoint with :func:`fnav_train.run.model.load_run_model`, on one process.

Each subcommand's module has one ``add_<name>_command(subcommands)`` function that registers its
parser and sets ``handler``; :data:`COMMANDS` lists them, so a new subcommand is one module and
one line here. Heavy imports (torch, transformers) happen inside the handlers, after the arguments
are read.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable

from fnav_train.commands.common import EXAMPLES, PROG
from fnav_train.commands.dagger import add_dagger_command
from fnav_train.commands.evaluate import add_eval_command
from fnav_train.commands.export import add_export_command
from fnav_train.commands.plan import add_plan_command
from fnav_train.commands.plot import add_plot_command
from fnav_train.commands.report import add_report_command
from fnav_train.commands.train import add_resume_command, add_train_command
from fnav_train.commands.serve import add_serve_command
from fnav_train.commands.spatial_weights import add_spatial_weights_command
from fnav_train.commands.tokenizer import add_tokenizer_command


#: Every subcommand's registration, in the order --help lists them.
COMMANDS: list[Callable] = [add_train_command, add_resume_command, add_eval_command, add_export_command,
                            add_serve_command, add_spatial_weights_command, add_tokenizer_command, add_dagger_command,
                            add_plan_command, add_plot_command, add_report_command]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Train FutureNav (Qwen3-VL + spatial features + world-action heads) from fnav-data "
                    "datasets, on one process or under torchrun; evaluate, export and plot its checkpoints "
                    "and logs.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    subcommands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in COMMANDS:
        register(subcommands)
    return parser


def _reports(error: Exception) -> bool:
    """Whether this process prints ``error``: rank 0 (every rank raises it), or the rank the error
    names (rank 0 may be the one that is gone)."""
    return os.environ.get("RANK", "0") == str(getattr(error, "reporting_rank", 0))


def main(argv: list[str] | None = None) -> int:
    """Runs one subcommand; its exit code. A config error exits 2, any other error of fnav_train's
    (a damaged checkpoint, a run that cannot serve the request, ...) 1, with its message alone."""
    args = build_parser().parse_args(argv)
    from fnav_train.errors import FnavTrainError
    from fnav_train.run.schema import ConfigError

    try:
        return args.handler(args)
    except FnavTrainError as e:
        if _reports(e):
            print(f"{PROG}: error: {e}", file=sys.stderr, flush=True)
        return 2 if isinstance(e, ConfigError) else 1


if __name__ == "__main__":
    sys.exit(main())
