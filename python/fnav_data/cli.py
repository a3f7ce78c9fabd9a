"""The ``fnav-data`` command line: the subcommands' registrations and ``main``.

Subcommands, one module each in :mod:`fnav_data.commands` (what a command parses and prints; the
work is the other folders'). The idiom of both packages' command lines (``fnav-train``'s too):
each subcommand's module has one ``add_<name>_command(subcommands)`` function that registers its
parser and sets ``handler``; :data:`COMMANDS` lists them; ``main`` runs the handler and prints an
error as ``PROG: error:`` with a ``PROG: hint:`` of what to do next
(:mod:`fnav_data.commands.failures`).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from collections.abc import Callable

from fnav_data import _core, errors
from fnav_data.commands.build_shards import add_build_shards_command
from fnav_data.commands import failures
from fnav_data.commands.common import PROG
from fnav_data.commands.encode_features import add_encode_features_command
from fnav_data.commands.export import add_export_command
from fnav_data.commands.feature_stats import add_feature_stats_command
from fnav_data.commands.inspect import add_inspect_command
from fnav_data.commands.make_sample import add_make_sample_command
from fnav_data.commands.merge import add_merge_command
from fnav_data.commands.synth_world import add_synth_world_command
from fnav_data.commands.tokenize import add_tokenize_command
from fnav_data.commands.verify import add_verify_command
from fnav_data.commands.view import add_view_command


#: Every subcommand's registration (each sets its ``handler``), in the order --help lists them.
COMMANDS: list[Callable] = [
    add_build_shards_command,
    add_merge_command,
    add_inspect_command,
    add_verify_command,
    add_export_command,
    add_encode_features_command,
    add_tokenize_command,
    add_feature_stats_command,
    add_synth_world_command,
    add_make_sample_command,
    add_view_command,
]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Turn VLN trajectories into MCAP training shards with a memory-mapped sample index.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            typical flow:
              fnav-data make-sample /tmp/fnav-sample            # synthetic inputs in the real layouts
              fnav-data synth-world /tmp/fnav-world             # a navigable world with expert episodes
              fnav-data build-shards --source ... --out DIR     # shards + index + manifest
              fnav-data merge PART... --out DIR                 # join a partitioned build (--part I/N)
              fnav-data inspect DIR                             # what is in it
              fnav-data encode-features DIR --encoder NAME      # pooled spatial-feature targets
              fnav-data feature-stats DIR NAME                  # their covariance and whitening
              fnav-data verify DIR                              # every CRC and index entry
              fnav-data export DIR --format futurenav-json OUT.json
            run `fnav-data COMMAND --help` for each command's options.

            SIGINT (Ctrl-C) or SIGTERM stops a command, saying where (exit 130 or 143); build-shards, merge
            and encode-features, stopped or failing (a full disk), leave their output complete or absent."""),
    )
    p.add_argument("--version", action="version", version=f"fnav-data {_core.__version__}")
    subcommands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in COMMANDS:
        register(subcommands)
    return p


def main(argv: list[str] | None = None) -> int:
    """Runs one subcommand; its exit code: 1 on an error, with its message and what to do next;
    128 + the signal's number when SIGINT or SIGTERM stopped it."""
    args = build_parser().parse_args(argv)
    stop = failures.StopOnSignals()
    try:
        with stop:
            return args.handler(args)
    except KeyboardInterrupt as e:
        return stop.report(e, args)
    except (errors.FnavError, OSError, ValueError, TypeError) as e:
        print(f"{PROG}: error: {failures.describe(e)}", file=sys.stderr)
        hint = failures.hint(e, args)
        if hint:
            print(f"{PROG}: hint: {hint}", file=sys.stderr)
        return 1
