"""``fnav-data export``: the per-step JSON the released FutureNav/JanusVLN loader reads."""

from __future__ import annotations

from fnav_data.commands.common import TqdmProgress


def add_export_command(subcommands) -> None:
    e = subcommands.add_parser("export", help="write the per-step JSON the released FutureNav/JanusVLN loader reads")
    e.add_argument("path")
    e.add_argument("out", help="output .json file")
    e.add_argument("--format", choices=["futurenav-json"], default="futurenav-json")
    e.add_argument("-q", "--quiet", action="store_true")
    e.set_defaults(handler=_cmd_export)


def _cmd_export(args) -> int:
    from fnav_data.shards import export_futurenav_json

    progress = TqdmProgress(not args.quiet)
    try:
        n = export_futurenav_json(args.path, args.out, progress=progress)
    finally:
        progress.close()
    print(f"wrote {n} records to {args.out}")
    return 0
