"""``fnav-data verify``: every checksum, chunk CRC and index entry of a dataset (exit 1 on problems)."""

from __future__ import annotations

import json
import sys

from fnav_data.commands.common import TqdmProgress


def add_verify_command(subcommands) -> None:
    v = subcommands.add_parser("verify", help="check every checksum, chunk CRC and index entry (exit 1 on problems)")
    v.add_argument("path")
    v.add_argument("--json", action="store_true")
    v.add_argument("--max-problems", type=int, default=20, help="problems to list (default 20)")
    v.add_argument("-q", "--quiet", action="store_true")
    v.set_defaults(handler=_cmd_verify)


def _cmd_verify(args) -> int:
    from fnav_data.shards import verify

    progress = TqdmProgress(not args.quiet)
    try:
        report = verify(args.path, progress=progress)
    finally:
        progress.close()
    problems = report["problems"]
    if args.json:
        print(json.dumps(report, indent=2))
    elif not problems:
        print(f"ok: {report['shards']} shards, {report['chunks']} chunks, {report['messages']} messages, "
              f"{report['samples']} samples, {report['frames']} frames and "
              f"{report['feature_caches']} feature cache(s) checked")
    else:
        print(f"{len(problems)} problem(s) in {args.path}:", file=sys.stderr)
        for p in problems[: args.max_problems]:
            print(f"  {p}", file=sys.stderr)
        if len(problems) > args.max_problems:
            print(f"  ... and {len(problems) - args.max_problems} more", file=sys.stderr)
    return 1 if problems else 0
