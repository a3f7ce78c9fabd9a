"""``fnav-data encode-features``: pooled spatial-feature targets for every frame (resumable)."""

from __future__ import annotations

import argparse
import textwrap

from fnav_data import _core
from fnav_data.commands.common import TqdmProgress
from fnav_data.features import DEFAULT_ENCODE_BATCH
from fnav_data.features.encoders import DEFAULT_DEVICE


def add_encode_features_command(subcommands) -> None:
    f = subcommands.add_parser(
        "encode-features",
        help="compute pooled spatial-feature targets for every frame (resumable)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=textwrap.dedent("""\
            encoders: a built-in name (random-projection: a fixed random patch projection, for demos
            and tests only), a name an installed package registers under the fnav.feature_encoders
            entry points (the trainer registers vggt), or MODULE:FACTORY. --option key=value pairs go
            to the factory, e.g. --option weights=/models/VGGT-1B/model.safetensors.

            output: DIR/features/NAME/{targets.npy (float16 [frames, dim]), valid.npy, stats.npy, meta.json}.
            A rerun skips finished blocks; a killed run never leaves a block marked valid that is not.
            SIGINT or SIGTERM stops it after the current batch, its finished blocks kept (exit 130 or 143).

            examples:
              fnav-data encode-features data/r2r --encoder random-projection
              fnav-data encode-features data/r2r --encoder vggt --option weights=/models/vggt.safetensors \\
                  --device cuda --batch 32"""),
    )
    f.add_argument("path")
    f.add_argument("--encoder", required=True, help="built-in name, entry-point name or MODULE:FACTORY")
    f.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="an option for the encoder factory (repeatable)")
    f.add_argument("--name", help="cache name under features/ (default: the encoder's name)")
    f.add_argument("--batch", type=int, default=DEFAULT_ENCODE_BATCH,
                   help="frames per encoder call (default %(default)s)")
    f.add_argument("--device", default=DEFAULT_DEVICE,
                   help="cpu or cuda (passed to encoders that take a device; default %(default)s)")
    f.add_argument("--block-frames", type=int, default=_core.DEFAULT_BLOCK_FRAMES,
                   help="frames per resumable block (default %(default)s)")
    f.add_argument("--threads", type=int, default=_core.DEFAULT_POOL_THREADS,
                   help="pooling threads (default %(default)s: one per core)")
    f.add_argument("--overwrite", action="store_true", help="discard an existing cache of this name")
    f.add_argument("-q", "--quiet", action="store_true")
    f.set_defaults(handler=_cmd_encode)


def _cmd_encode(args) -> int:
    from fnav_data.features import encode_features, encoders

    encoder = encoders.resolve(args.encoder, device=args.device, **encoders.parse_options(args.option))
    progress = TqdmProgress(not args.quiet)
    try:
        meta = encode_features(
            args.path, encoder, name=args.name, batch=args.batch, block_frames=args.block_frames,
            threads=args.threads, overwrite=args.overwrite, progress=progress,
        )
    finally:
        progress.close()
    state = "complete" if meta["complete"] else "incomplete (rerun to resume)"
    print(f"feature cache {meta['name']} ({meta['encoder']}, {meta['dim']}-d, {meta['pooling']}): "
          f"{meta['frames']} frames, {state}")
    return 0
