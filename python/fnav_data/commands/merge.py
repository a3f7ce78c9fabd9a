"""``fnav-data merge``: the parts of a partitioned build (``build-shards --part``) as one dataset."""

from __future__ import annotations

import argparse
import textwrap

from fnav_data import _core
from fnav_data.commands.common import TqdmProgress


def add_merge_command(subcommands) -> None:
    g = subcommands.add_parser(
        "merge", help="join the parts of a partitioned build (build-shards --part) into one dataset",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            The result holds the same samples, in the same order, with the same frames and records,
            as one build of all the inputs. Parts may be given in any order (a shell glob is fine);
            all N parts of one build must be there, once each. Shards are hard-linked under their
            new names (no frame bytes are copied; delete the parts afterwards if you like) and only
            the index is rewritten, each record checked as it is read. Every part's shards are checked
            against their checksums first (a damaged part is named, and nothing is written); the
            output may not be, hold or lie inside a part.

            example:
              fnav-data merge parts/* --out data/full"""))
    g.add_argument("parts", nargs="+", metavar="PART", help="a part dataset (build-shards --part I/N --out PART)")
    g.add_argument("--out", required=True, help="output dataset directory")
    g.add_argument("--shards", choices=_core.SHARD_TRANSFER_CHOICES, default=_core.SHARD_TRANSFER_CHOICES[0],
                   help="link: hard links, same file system (default); copy: for another file system")
    g.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    g.set_defaults(handler=_cmd_merge)


def _cmd_merge(args) -> int:
    from fnav_data.shards import merge

    progress = TqdmProgress(not args.quiet)
    try:
        manifest = merge(args.parts, args.out, shards=args.shards, overwrite=args.overwrite, progress=progress)
    finally:
        progress.close()
    c = manifest["counts"]
    how = "hard-linked" if args.shards == "link" else "copied"
    print(
        f"merged {len(args.parts)} part(s) into {args.out}: {c['episodes']} episodes, {c['samples']} samples, "
        f"{c['frames']} frames in {c['shards']} shard(s) ({how}), {c['skipped']} skipped"
    )
    return 0
