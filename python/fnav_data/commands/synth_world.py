"""``fnav-data synth-world``: the built-in world's houses and expert episodes (``fnav_data.world``)."""

from __future__ import annotations

import argparse
import textwrap
import time


def add_synth_world_command(subcommands) -> None:
    w = subcommands.add_parser(
        "synth-world", help="a procedural indoor world: expert episodes in the VLN-CE and StreamVLN layouts",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.dedent("""\
            Generate houses (rooms off a hallway, doors, coloured walls, landmark objects), expert
            routes on the free-space grid with VLN-CE's actions (0.25 m forward, 15 degree turns,
            collisions), templated instructions that name rooms, landmarks and turns, and the
            frames along each route, rendered by ray casting. Written in the real VLN-CE layout
            (episodes json.gz, _gt.json.gz, step_NNNN_ACTION frames) and, for the train split, the
            StreamVLN layout; world.json lets fnav_data.world.WorldEnvironment (closed loop) and
            `fnav-train eval --world` replay it. Deterministic by --seed at any --workers.
            val_unseen episodes are in held-out houses; val_tune episodes in held-out houses of
            their own, neither the training houses nor val_unseen's: choose recipes and
            hyper-parameters on val_tune and only report val_unseen."""),
        epilog=textwrap.dedent("""\
            example:
              fnav-data synth-world worlds/w0 --episodes train=160,val_seen=24,val_unseen=40
              fnav-data build-shards --source vlnce:worlds/w0/vlnce/train/train.json.gz,frames=worlds/w0/frames/train \\
                  --out datasets/w0-train"""))
    w.add_argument("out", help="the directory to write (empty or absent, unless --overwrite)")
    from fnav_data.world.generate import WorldOptions

    world = WorldOptions()  # the defaults' one home
    episodes = ",".join(f"{split}={n}" for split, n in world.episodes.items())
    w.add_argument("--episodes", type=_split_counts, default=dict(world.episodes), metavar="SPLIT=N,...",
                   help=f"episodes per split: train, val_seen, val_unseen, val_tune (default {episodes})")
    w.add_argument("--seed", type=int, default=world.seed, help="the world's seed (default %(default)s)")
    w.add_argument("--train-houses", type=int, default=world.train_houses,
                   help="houses of train and val_seen (default %(default)s)")
    w.add_argument("--unseen-houses", type=int, default=world.unseen_houses,
                   help="held-out houses of val_unseen (default %(default)s)")
    w.add_argument("--tune-houses", type=int, default=world.tune_houses,
                   help="held-out houses of val_tune, the tuning split (default %(default)s)")
    w.add_argument("--rooms", type=_pair(int), default=world.rooms, metavar="ROWSxCOLUMNS",
                   help="rooms per house: 1 or 2 rows off the hallway (default {}x{})".format(*world.rooms))
    w.add_argument("--size", type=_pair(int), default=(world.width, world.height), metavar="WxH",
                   help=f"frame size (default {world.width}x{world.height})")
    w.add_argument("--path-m", type=_pair(float), default=world.path_m, metavar="LO,HI",
                   help="geodesic start-goal distance in metres (default {:g},{:g})".format(*world.path_m))
    w.add_argument("--image-format", choices=("png", "jpeg"), default=world.image_format,
                   help="frame files (default png: the closed loop renders the same pixels)")
    w.add_argument("--no-streamvln", action="store_true", help="do not write the StreamVLN copy of the train split")
    w.add_argument("--no-sliding", action="store_true",
                   help="a blocked forward step leaves the agent where it is (RxR-Habitat's rule) instead of "
                        "sliding along the wall (Habitat's default, R2R-CE's)")
    w.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    w.add_argument("--overwrite", action="store_true", help="replace OUT if it holds files")
    w.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    w.set_defaults(handler=_cmd_synth_world)


def _cmd_synth_world(args) -> int:
    from fnav_data.world.generate import WorldOptions, synth_world, world_sources

    options = WorldOptions(seed=args.seed, train_houses=args.train_houses, unseen_houses=args.unseen_houses,
                           tune_houses=args.tune_houses, episodes=args.episodes, rooms=args.rooms,
                           width=args.size[0], height=args.size[1],
                           image_format=args.image_format, path_m=args.path_m, streamvln=not args.no_streamvln,
                           sliding=not args.no_sliding)
    started = time.perf_counter()
    summary = synth_world(args.out, options, overwrite=args.overwrite, workers=args.workers,
                          progress=False if args.quiet else None, report=print)
    print(f"wrote the world to {args.out} in {time.perf_counter() - started:.1f} s; build shards with e.g.:")
    for split, spec in world_sources(args.out, summary).items():
        print(f"  fnav-data build-shards --source {spec} --out DATASETS/{split}")
    return 0


def _split_counts(text: str) -> dict[str, int]:
    """``train=160,val_seen=24,val_unseen=40`` (a split left out gets no episodes)."""
    counts = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        if not sep or not value.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected SPLIT=N[,SPLIT=N...], got {part!r}")
        counts[name.strip()] = int(value)
    return counts


def _pair(kind):
    def parse(text: str):
        parts = text.lower().replace("x", ",").split(",")
        try:
            a, b = (kind(v) for v in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected two numbers as AxB or A,B, got {text!r}") from None
        return a, b
    return parse
