"""``fnav-train report``: one or several runs as a page to open in a browser (the work is
:mod:`fnav_train.report.run_page`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from fnav_train.commands.common import add_command, positive_int, say


REPORT_HELP = """\
Write a self-contained page, OUT/index.html with its images beside it (no network, no external
scripts or fonts: open it from the file system), showing each RUN: its recipe in brief; its
losses, learning rates and closed-loop learning curve (the picture of fnav-train plot); the table
of every closed-loop evaluation under RUN/eval/closed_loop/ (as its table.md, with the 95%
intervals); and one card per episode and agent: the top-down map (reference path, the agent's
path, the goal's circle), the instruction, the frames the agent saw with the action it took under
each (replayed in the world from the episode's record), NE / SR / SPL / nDTW, and which runs
solved it. Filters (solved / failed, agent, evaluation, run) and sorting (NE, length) work
without a server. Several runs (an ablation's, a run and its DAgger round) are shown side by side."""

REPORT_EXAMPLES = """\
examples:
  fnav-train report runs/world                                 # -> runs/world/report/index.html
  fnav-train report runs/world runs/world/dagger/round-1/run --out reports/dagger
  fnav-train report runs/a runs/b --world worlds/w0 --evaluation val_unseen --episodes 24 --out reports/ab
"""


def add_report_command(subcommands) -> None:
    parser = add_command(subcommands, "report", "a run's recipe, curves, tables and episodes as a page",
                         REPORT_HELP, REPORT_EXAMPLES)
    parser.add_argument("runs", nargs="+", metavar="RUN", help="run directories made by `fnav-train train`")
    parser.add_argument("--out", metavar="DIR", help="where the page goes (default: the first RUN/report)")
    parser.add_argument("--world", metavar="DIR", help="the world the closed loop ran in (default: each run's "
                        "eval.world)")
    parser.add_argument("--evaluation", action="append", metavar="NAME", dest="evaluations",
                        help="a directory of RUN/eval/closed_loop/ to show (repeatable; default: all)")
    parser.add_argument("--episodes", type=positive_int, metavar="N",
                        help="cards for the first N episodes of each evaluation (default: all; the tables cover all)")
    parser.set_defaults(handler=run_report)


def run_report(args: argparse.Namespace) -> int:
    from fnav_train.report.run_page import write_report

    out = Path(args.out) if args.out else Path(args.runs[0]) / "report"
    report = write_report(args.runs, out, world=args.world, evaluations=args.evaluations, episodes=args.episodes)
    for note in report.notes:
        say(f"note: {note}")
    say(f"wrote {report.page}: {report.runs} run(s), {report.evaluations} closed-loop evaluation(s), "
        f"{report.cards} episode cards; open {report.page.resolve().as_uri()} in a browser")
    return 0
