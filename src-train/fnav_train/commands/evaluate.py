"""``fnav-train eval``: open-loop metrics of a checkpoint over a dataset, or the closed loop in the
built-in world (or any environment) against the reference agents."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from fnav_train.commands.common import PROG, add_command, add_run, add_step, device_of, positive_int, say, step_name


EVAL_HELP = """\
Open-loop evaluation of a checkpoint of RUN over dataset shards: policy accuracy (teacher-forced
greedy: the exact answer tokens, then the end token), inverse-dynamics accuracy, and the forward /
generation heads' next-frame feature error (MSE, cosine), each beside its baseline (the set's
majority class; chance; copying the current frame's cached feature). See fnav_train/evaluate/open_loop.py.

The model is rebuilt from RUN/config.yaml and the checkpoint's weights on this one process (GPU
when there is one). The batches come from a loader built as training builds it (the run's prompt,
pixel limits, pixel dtype), but in dataset order, without shuffling, with the current frame's
feature for the copy baseline; samples without a cached target are counted as left out. Without
--dataset the run's own data.datasets are evaluated (its training data, so not held out: the
output says so). The table is printed and the results written to RUN/eval/open_loop.json
(atomically; --out elsewhere).

With --world DIR (a world from `fnav-data synth-world`) the evaluation is closed loop instead:
the checkpoint drives the released-style agent (fnav_train.serve.agent) through the world's --split
episodes, scored with the VLN-CE metrics (NE, OS, SR, SPL, nDTW, SDTW; fastdtw's DTW, as VLN-CE),
beside VLN-CE's random agent and forward-then-stop agent. Per-episode results go to
RUN/eval/closed_loop/SPLIT/AGENT/ as they finish (a rerun resumes), then table.md, summary.json
and maps.png (top-down maps of the first --maps episodes). A directory holds one evaluation: results
there from another world, split or --max-steps are refused, not mixed in (--out another directory).
Under torchrun the episodes are shared among the ranks."""


EVAL_EXAMPLES = """\
examples:
  # the newest checkpoint on a held-out dataset (same feature cache name as the run's)
  fnav-train eval runs/r1 --dataset datasets/val

  # a given step, two datasets, another cache, the first 50 batches of 8
  fnav-train eval runs/r1 --step 3000 --dataset datasets/val-a --dataset datasets/val-b \\
      --features vggt --max-batches 50 --batch-size 8

  # a quick check on the run's own training data
  fnav-train eval runs/smoke --max-batches 5

  # closed loop in the built-in world: 40 held-out-house episodes, with the two baselines
  fnav-train eval runs/world --world worlds/w0 --split val_unseen --episodes 40
"""


def add_eval_command(subcommands) -> None:
    parser = add_command(subcommands, "eval", "open-loop metrics on shards, or closed loop in a world",
                          EVAL_HELP, EVAL_EXAMPLES)
    add_run(parser)
    add_step(parser)
    parser.add_argument("--dataset", action="append", metavar="DIR", dest="datasets",
                        help="a dataset made by fnav-data build-shards (repeatable: evaluated as one); default: "
                             "the run's data.datasets")
    parser.add_argument("--features", metavar="NAME",
                        help="the feature cache (features/NAME) of next-frame targets; default: the run's "
                             "data.features")
    parser.add_argument("--max-batches", type=positive_int, metavar="N",
                        help="stop after N batches (default: the whole dataset)")
    parser.add_argument("--batch-size", type=positive_int, metavar="B",
                        help="samples per batch (default: the run's data.batch_size)")
    parser.add_argument("--num-workers", type=int, metavar="N",
                        help="DataLoader worker processes (default: the run's data.num_workers)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="where the model runs (auto: the first GPU if there is one)")
    parser.add_argument("--out", metavar="PATH", help="where to write the results (default: RUN/eval/open_loop.json; "
                        "closed loop: the directory RUN/eval/closed_loop/SPLIT; with --shuffle-instructions "
                        "open_loop_shuffled.json and SPLIT-shuffled)")
    parser.add_argument("--shuffle-instructions", action="store_true",
                        help="the control for reading the instruction: every episode is given another episode's "
                             "instruction (a fixed random cycle), open loop and closed loop alike")
    closed = parser.add_argument_group("closed loop (the built-in world)")
    closed.add_argument("--world", metavar="DIR", help="evaluate closed loop in this world (fnav-data synth-world)")
    closed.add_argument("--split", default="val_unseen", help="the world's split (default %(default)s)")
    closed.add_argument("--episodes", type=positive_int, metavar="N", help="its first N episodes (default: all)")
    closed.add_argument("--max-steps", type=positive_int, default=500, metavar="N",
                        help="end an episode after N actions (default %(default)s, VLN-CE's limit)")
    closed.add_argument("--no-baselines", action="store_true", help="leave out the random and forward-then-stop rows")
    closed.add_argument("--maps", type=int, default=4, metavar="K", help="top-down maps of the first K episodes "
                        "(default %(default)s; 0: none)")
    # fnav_train.evaluate.world.DEFAULT_PARALLEL; not imported here, to keep --help fast.
    closed.add_argument("--parallel", type=positive_int, default=16, metavar="N",
                        help="episodes run side by side, one batched model call per step (default %(default)s; the "
                             "records do not depend on it)")
    parser.set_defaults(handler=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    if args.world is not None:
        return run_closed_loop_eval(args)
    import dataclasses

    from fnav_data.loader import make_dataloader

    from fnav_train.evaluate.open_loop import evaluate_open_loop, format_open_loop, write_open_loop
    from fnav_train.run.directory import read_run_config
    from fnav_train.run.model import autocast, load_run_model
    from fnav_train.run.paths import check_run_paths
    from fnav_train.run.schema import ConfigError
    from fnav_train.serve.inference import ActionVocabulary
    from fnav_train.train.data import one_dataset, training_dataset

    run = Path(args.run)
    config = read_run_config(run)
    data = config.data
    datasets = [str(directory) for directory in args.datasets] if args.datasets else list(data.datasets)
    features = args.features if args.features is not None else data.features
    chosen = f"{PROG} eval --dataset/--features" if args.datasets or args.features else str(run / "config.yaml")
    # The datasets, the cache (present, of the model's width) and the model's paths, before any work.
    check_run_paths(dataclasses.replace(config, data=dataclasses.replace(data, datasets=datasets, features=features)),
                    chosen)
    device = device_of(args.device)
    workers = data.num_workers if args.num_workers is None else args.num_workers
    if workers < 0:
        raise ConfigError(f"--num-workers {workers}: must be >= 0")

    model, resolved, step = load_run_model(run, args.step)
    slots = data.shared_slots if len(datasets) == 1 and workers > 0 else 0
    parts = [training_dataset(resolved, directory, features=features, missing_targets="mask",
                              current_targets=features is not None, shared_slots=slots,
                              shuffle_instructions=args.shuffle_instructions)
             for directory in datasets]
    dataset = one_dataset(parts, resolved.chat.pad_id)
    batch_size = args.batch_size or data.batch_size
    options = {"prefetch_factor": data.prefetch_factor} if workers > 0 else {}
    # In dataset order, on this one process.
    loader = make_dataloader(dataset, batch_size=batch_size, num_workers=workers, shuffle=False, num_replicas=1,
                             rank=0, pin_memory=device.type == "cuda", **options)
    total = len(loader) if args.max_batches is None else min(len(loader), args.max_batches)

    say(f"{PROG} eval: {run}, checkpoint {step_name(step)} (step {step}), on {device}")
    if args.datasets:
        say("  data     --dataset")
    else:
        say("  data     the run's data.datasets: its training data, not held out (--dataset DIR for held-out "
               "shards)")
    from fnav_train.model.word_tokenizer import RATE_SAMPLE_EPISODES, dataset_instructions, unknown_token_rate

    if args.shuffle_instructions:
        say("  prompts  instructions shuffled across episodes (each prompt holds another episode's)")
    for directory, part in zip(datasets, parts):
        say(f"  dataset  {directory} ({len(part)} samples)")
        if not data.use_human_text:  # words the run's tokenizer cannot read count as one unknown token
            rate = unknown_token_rate(resolved.chat.tokenizer, dataset_instructions(directory, RATE_SAMPLE_EPISODES))
            say(f"           its instructions: {rate.describe()}")
    if features is None:
        say("  features none: the run trains without targets; forward/gen have nothing to compare")
    else:
        source = "--features" if args.features is not None else "the run's data.features"
        say(f"  features {features} ({source}); the copy-current baseline reads the same cache")
    say(f"  batches  {total} of {len(loader)} ({batch_size} samples each, in dataset order)")

    model.to(device)
    with autocast(config, device):
        batches = (dataset.to_model_inputs(batch, device) for batch in _progress_bar(loader, total))
        results = evaluate_open_loop(model, batches, max_batches=args.max_batches,
                                     action_token_ids=ActionVocabulary.from_chat(resolved.chat).token_ids)
    results["evaluated"] = {
        "run": str(run), "step": step, "checkpoint": str(run / "checkpoints" / step_name(step)),
        "datasets": datasets, "datasets_from": "--dataset" if args.datasets else "run config",
        "features": features, "batch_size": batch_size, "max_batches": args.max_batches, "device": str(device),
        "shuffled_instructions": args.shuffle_instructions,
    }
    say(format_open_loop(results))
    default = "open_loop_shuffled.json" if args.shuffle_instructions else "open_loop.json"
    out = Path(args.out) if args.out else run / "eval" / default
    write_open_loop(results, out)
    say(f"wrote {out}")
    return 0


def run_closed_loop_eval(args: argparse.Namespace) -> int:
    from fnav_data.world import WorldError, load_world

    from fnav_train.run.model import RunError, load_run_model
    from fnav_train.serve.agent import run_agent
    from fnav_train.evaluate.world import evaluate_in_world, reference_agents

    if args.datasets or args.features or args.max_batches:
        raise RunError("--world evaluates closed loop; --dataset, --features and --max-batches are open-loop options")
    run = Path(args.run)
    try:
        load_world(args.world)
        baselines = {} if args.no_baselines else reference_agents(args.world)
    except (WorldError, ValueError) as e:
        raise RunError(f"--world: {e}") from None
    device = device_of(args.device)
    model, resolved, step = load_run_model(run, args.step)
    # The run's own prompt, pixel settings and history length: the agent's prompts are the ones training saw.
    agent = run_agent(model.to(device), resolved, device=device, max_steps=args.max_steps)
    shuffled = "-shuffled" if args.shuffle_instructions else ""
    out = Path(args.out) if args.out else run / "eval" / "closed_loop" / f"{args.split}{shuffled}"
    rank, world_size, barrier = _closed_loop_ranks()
    if rank == 0:
        say(f"{PROG} eval: {run}, checkpoint {step_name(step)} (step {step}), closed loop in {args.world} "
               f"({args.split}{f', first {args.episodes} episodes' if args.episodes else ''}) on {device}; "
               f"prompts hold at most {agent.max_history} history frames ({resolved.history_from})")
    try:
        result = evaluate_in_world({f"FutureNav step {step}": agent, **baselines}, args.world, args.split, out,
                                   episodes=args.episodes, max_steps=args.max_steps, maps=args.maps, rank=rank,
                                   world_size=world_size, barrier=barrier, report=say, parallel=args.parallel,
                                   shuffle_instructions=args.shuffle_instructions)
    except WorldError as e:
        raise RunError(f"--world: {e}") from None
    if result is not None:
        say(result["table"])
        say(f"wrote {out}/table.md, summary.json" + (", maps.png" if args.maps > 0 else ""))
    return 0


def _closed_loop_ranks():
    """(rank, world size, barrier) under torchrun; one process otherwise."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1, None
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size(), dist.barrier


def _progress_bar(loader, total: int):
    """The batches, with a progress bar on stderr when it is a terminal."""
    from tqdm import tqdm

    with tqdm(loader, total=total, unit="batch", desc="eval", file=sys.stderr, dynamic_ncols=True,
              disable=None) as bar:
        yield from bar
