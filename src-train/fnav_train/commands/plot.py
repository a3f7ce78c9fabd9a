"""``fnav-train plot``: the losses, learning rates and closed-loop figures of ``RUN/log.jsonl``
as a picture."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fnav_train.commands.common import PROG, add_command, add_run, say
from fnav_train.report.curves import plot_log, read_log


PLOT_HELP = """\
Plot RUN/log.jsonl into a PNG (default RUN/plots/losses.png): the total loss and every
objective's unweighted loss over optimizer steps (log scale; a zero leaves a gap), and the
learning rate of each parameter group (language_model, merger, heads) below. Works on a run in
progress (what is logged so far) and on a resumed one (its log holds each step once)."""


PLOT_EXAMPLES = """\
examples:
  fnav-train plot runs/r1                    # -> runs/r1/plots/losses.png
  fnav-train plot runs/r1 --out r1-losses.png
"""


def add_plot_command(subcommands) -> None:
    parser = add_command(subcommands, "plot", "plot a run's losses and learning rates to a PNG",
                          PLOT_HELP, PLOT_EXAMPLES)
    add_run(parser)
    parser.add_argument("--out", metavar="PNG", help="the image to write (default: RUN/plots/losses.png)")
    parser.set_defaults(handler=run_plot)


def run_plot(args: argparse.Namespace) -> int:
    from fnav_train.run.model import RunError

    run = Path(args.run)
    if not run.is_dir():
        raise RunError(f"{run}: no such run directory")
    records, notes = read_log(run / "log.jsonl")
    for note in notes:
        print(f"{PROG}: {note}", file=sys.stderr)
    if not records:
        raise RunError(f"{run / 'log.jsonl'} holds no logged step yet (a line is written every logging.every steps)")
    out = Path(args.out) if args.out else run / "plots" / "losses.png"
    first, last = records[0]["step"], records[-1]["step"]
    plot_log(records, out, f"{run.resolve().name}: steps {first}-{last} ({len(records)} logged)")
    objectives = ", ".join(["total", *dict.fromkeys(n for r in records for n in r.get("losses", {}))])
    groups = ", ".join(dict.fromkeys(n for r in records for n in r.get("lr", {}))) or "none"
    say(f"wrote {out}: {len(records)} logged steps ({first} to {last}); losses: {objectives}; lr: {groups}")
    return 0
