"""``fnav-data make-sample``: the built-in synthetic sample sources."""

from __future__ import annotations

import sys


def add_make_sample_command(subcommands) -> None:
    m = subcommands.add_parser("make-sample",
                               help="write the built-in synthetic sample sources (VLN-CE, StreamVLN, chat)")
    m.add_argument("out")
    m.add_argument("--print-sources", action="store_true",
                   help="also print each --source spec on its own line (stderr)")
    m.set_defaults(handler=_cmd_make_sample)


def _cmd_make_sample(args) -> int:
    from fnav_data.synthetic import write_sample

    specs = write_sample(args.out)
    print(f"wrote the built-in sample sources under {args.out}; build them with:")
    print("  fnav-data build-shards " + " ".join(f"--source {s}" for s in specs) + " --out DIR")
    if args.print_sources:
        for s in specs:
            print(s, file=sys.stderr)
    return 0
