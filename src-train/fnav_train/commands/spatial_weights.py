"""``fnav-train spatial-weights``: a random spatial encoder's weights, for runs and feature caches
that must share one encoder."""

from __future__ import annotations

import argparse
from pathlib import Path

from fnav_train.commands.common import add_command, say


SPATIAL_HELP = """\
Write random weights of the VGGT-architecture spatial encoder to OUT (safetensors, the names
VGGT-1B's file uses). FutureNav uses one frozen VGGT twice: as the model's spatial encoder and
to make the forward/generation targets. For a model trained from scratch (kind tiny: the
built-in world, tests) this file is that one encoder: encode the targets with it and give it to
the run as model.spatial_weights. Real runs use VGGT-1B's own weights instead."""


SPATIAL_EXAMPLES = """\
example:
  fnav-train spatial-weights runs/vggt-tiny.safetensors --size tiny --seed 0
  fnav-data encode-features datasets/world-train --encoder vggt --name targets \\
      --option weights=runs/vggt-tiny.safetensors --option size=tiny
  fnav-train train --config src-train/configs/world-cpu.yaml --out runs/world \\
      --set 'data.datasets=[datasets/world-train]' --set model.spatial_weights=runs/vggt-tiny.safetensors
"""


def add_spatial_weights_command(subcommands) -> None:
    parser = add_command(subcommands, "spatial-weights", "write random spatial-encoder weights (tiny runs)",
                          SPATIAL_HELP, SPATIAL_EXAMPLES)
    parser.add_argument("out", metavar="OUT", help="the .safetensors file to write")
    parser.add_argument("--size", choices=("tiny", "1b"), default="tiny", help="the architecture (default tiny)")
    parser.add_argument("--seed", type=int, default=0, help="the initialisation seed (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.set_defaults(handler=run_spatial_weights)


def run_spatial_weights(args: argparse.Namespace) -> int:
    from fnav_train.run.model import RunError
    from fnav_train.model.spatial.registry import write_random_weights

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise RunError(f"{out} exists (pass --overwrite to replace it)")
    write_random_weights(out, args.size, args.seed)
    say(f"wrote random VGGT-{args.size} weights (seed {args.seed}) to {out}")
    return 0
