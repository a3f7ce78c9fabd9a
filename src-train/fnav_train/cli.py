"""``fnav-train``: train FutureNav from a dataset directory with one command.

Subcommands: ``train``, ``resume`` (the loop, :mod:`fnav_train.loop`), ``eval`` (open-loop
metrics of a checkpoint, :mod:`fnav_train.open_loop`), ``export`` (a checkpoint as a released-style
model directory, :mod:`fnav_train.export`), ``serve`` (an exported model to robots over HTTP,
:mod:`fnav_train.serve`) and ``plot`` (the losses and learning rates of ``RUN/log.jsonl``).
``eval`` and ``export`` rebuild the model of a checkpoint with
:func:`fnav_train.run_model.load_run_model`, on one process.

Each subcommand lives in one ``add_<name>_command(subcommands)`` function that registers its
parser and sets ``handler``; :data:`COMMANDS` lists them, so a new subcommand is one function
added there. Heavy imports (torch, transformers) happen inside the handlers, after the arguments
are read.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

from .actions import ACTION_NAMES  # a plain module: cheap to import

PROG = "fnav-train"

EXAMPLES = """\
examples:
  # a few steps of a tiny random model on CPU, over a dataset made by fnav-data build-shards
  # with a 64-d feature cache (the tiny spatial encoder's width)
  fnav-data encode-features datasets/mini --encoder random-projection --option dim=64 --name targets
  fnav-train train --config src-train/configs/smoke-cpu.yaml --out runs/smoke \\
      --set 'data.datasets=[datasets/mini]'

  # Qwen3-VL-4B on 8 GPUs of one node (DDP; --set distributed.strategy=fsdp to shard)
  torchrun --nproc-per-node 8 -m fnav_train.cli train --config recipe.yaml --out runs/r1 \\
      --set model.path=/models/Qwen3-VL-4B-Instruct \\
      --set model.spatial_weights=/models/VGGT-1B/model.safetensors

  # check a config and print every resolved setting, without training
  fnav-train train --config recipe.yaml --out runs/r2 --dry-run

  # continue after a stop, a crash or a preemption, with the run's own config.yaml
  fnav-train resume runs/r1

  # open-loop metrics of the newest checkpoint on held-out shards (-> runs/r1/eval/open_loop.json)
  fnav-train eval runs/r1 --dataset datasets/val --max-batches 200

  # the checkpoint as a model directory the agent / released code loads (config.json + safetensors)
  fnav-train export runs/r1 models/futurenav-r1 --dtype bfloat16

  # serve the export to robots over HTTP (one agent session per robot; see fnav-train serve --help)
  FNAV_SERVE_TOKEN=... fnav-train serve models/futurenav-r1 --host 0.0.0.0 --device cuda

  # loss and learning-rate curves (-> runs/r1/plots/losses.png)
  fnav-train plot runs/r1

run directory:
  RUN/config.yaml      the resolved config (every setting; resume reads it)
  RUN/log.jsonl        one line per logged step: every loss (unweighted, weighted), lr per
                       parameter group, grad norm, samples/s, tokens/s
  RUN/tb/              TensorBoard (tensorboard --logdir RUN/tb)
  RUN/checkpoints/     step-NNNNNNN/ (torch.distributed.checkpoint), latest
  RUN/eval/            open_loop.json (fnav-train eval)
  RUN/plots/           losses.png (fnav-train plot)
"""

TRAIN_HELP = """\
Train from --config (a YAML file of the run-config tree: model, objectives, data, optim, schedule,
train, distributed, logging, checkpoint; see fnav_train/run_config.py) into --out. The config is
checked completely before any work: an unknown key, a wrong type or a missing file is an error
naming the key. Run it as one process or under torchrun (one process per GPU)."""

RESUME_HELP = """\
Continue RUN from its newest complete checkpoint, with the config saved in RUN/config.yaml.
A checkpoint that is half-written or damaged is reported and the one before it is used. The
losses continue exactly as if the run had not stopped; a different number of processes
continues the epoch without repeating or skipping samples."""


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _add_until_step(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--until-step", type=_positive_int, metavar="N",
                        help="stop after optimizer step N (a checkpoint is written there), e.g. to fit a job's "
                             "time limit; the schedule still runs to schedule.total_steps")


# ------------------------------------------------------------------------------ train
def _add_command(subcommands, name: str, summary: str, description: str,
                 epilog: str) -> argparse.ArgumentParser:
    """A subcommand's parser: a one-line ``summary`` for ``fnav-train --help``, then its own help
    text and examples, kept as written."""
    return subcommands.add_parser(name, help=summary, description=description, epilog=epilog,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)


def _add_run(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="a run directory made by `fnav-train train`")


def add_train_command(subcommands) -> None:
    parser = _add_command(subcommands, "train", "train a model from a run config", TRAIN_HELP, EXAMPLES)
    parser.add_argument("--config", required=True, metavar="YAML", help="the run config (a recipe)")
    parser.add_argument("--out", required=True, metavar="RUN", help="the run directory to create")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override one setting, the value read as YAML: --set optim.lr=3e-4 "
                             "--set 'data.datasets=[a, b]' (repeatable)")
    parser.add_argument("--dry-run", action="store_true",
                        help="check the config and its paths, print the resolved config and exit")
    _add_until_step(parser)
    parser.set_defaults(handler=run_train)


def run_train(args: argparse.Namespace) -> int:
    from .run_config import load_run_config, run_config_to_dict

    config = load_run_config(args.config, args.overrides, check_paths=True)
    out = Path(args.out)
    if args.dry_run:
        import yaml

        print(yaml.safe_dump(run_config_to_dict(config), sort_keys=False, allow_unicode=True), end="")
        return 0
    from .loop import train

    result = train(config, out, until_step=args.until_step)
    return 0 if result.step >= 1 else 1


# ------------------------------------------------------------------------------ resume
def add_resume_command(subcommands) -> None:
    parser = _add_command(subcommands, "resume", "continue a run from its latest valid checkpoint",
                          RESUME_HELP, EXAMPLES)
    _add_run(parser)
    _add_until_step(parser)
    parser.set_defaults(handler=run_resume)


def run_resume(args: argparse.Namespace) -> int:
    from .run_config import ConfigError, load_run_config

    run = Path(args.run)
    config_path = run / "config.yaml"
    if not config_path.is_file():
        raise ConfigError(f"{run}: not a run directory (no config.yaml); start one with `{PROG} train`")
    config = load_run_config(config_path, check_paths=True)
    from .loop import train

    train(config, run, resume=True, until_step=args.until_step)
    return 0


# ------------------------------------------------------------------------------ shared
def _add_step(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--step", type=_positive_int, metavar="N",
                        help="the checkpoint of optimizer step N (RUN/checkpoints/step-NNNNNNN); default: the "
                             "newest complete one, as resume picks it")


def _print(message: str) -> None:
    print(message, flush=True)


# ------------------------------------------------------------------------------ eval
EVAL_HELP = """\
Open-loop evaluation of a checkpoint of RUN over dataset shards: policy accuracy (teacher-forced
greedy: the exact answer tokens, then the end token), inverse-dynamics accuracy, and the forward /
generation heads' next-frame feature error (MSE, cosine), each beside its baseline (the set's
majority class; chance; copying the current frame's cached feature). See fnav_train/open_loop.py.

The model is rebuilt from RUN/config.yaml and the checkpoint's weights on this one process (GPU
when there is one). The batches come from a loader built as training builds it (the run's prompt,
pixel limits, pixel dtype), but in dataset order, without shuffling, with the current frame's
feature for the copy baseline; samples without a cached target are counted as left out. Without
--dataset the run's own data.datasets are evaluated (its training data, so not held out: the
output says so). The table is printed and the results written to RUN/eval/open_loop.json
(atomically; --out elsewhere).

With --world DIR (a world from `fnav-data synth-world`) the evaluation is closed loop instead:
the checkpoint drives the released-style agent (fnav_train.agent) through the world's --split
episodes, scored with the VLN-CE metrics (NE, OS, SR, SPL, nDTW, SDTW; fastdtw's DTW, as VLN-CE),
beside VLN-CE's random agent and forward-then-stop agent. Per-episode results go to
RUN/eval/closed_loop/SPLIT/AGENT/ as they finish (a rerun resumes), then table.md, summary.json
and maps.png (top-down maps of the first --maps episodes). Under torchrun the episodes are
shared among the ranks."""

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
    parser = _add_command(subcommands, "eval", "open-loop metrics on shards, or closed loop in a world",
                          EVAL_HELP, EVAL_EXAMPLES)
    _add_run(parser)
    _add_step(parser)
    parser.add_argument("--dataset", action="append", metavar="DIR", dest="datasets",
                        help="a dataset made by fnav-data build-shards (repeatable: evaluated as one); default: "
                             "the run's data.datasets")
    parser.add_argument("--features", metavar="NAME",
                        help="the feature cache (features/NAME) of next-frame targets; default: the run's "
                             "data.features")
    parser.add_argument("--max-batches", type=_positive_int, metavar="N",
                        help="stop after N batches (default: the whole dataset)")
    parser.add_argument("--batch-size", type=_positive_int, metavar="B",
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
    closed.add_argument("--episodes", type=_positive_int, metavar="N", help="its first N episodes (default: all)")
    closed.add_argument("--max-steps", type=_positive_int, default=500, metavar="N",
                        help="end an episode after N actions (default %(default)s, VLN-CE's limit)")
    closed.add_argument("--no-baselines", action="store_true", help="leave out the random and forward-then-stop rows")
    closed.add_argument("--maps", type=int, default=4, metavar="K", help="top-down maps of the first K episodes "
                        "(default %(default)s; 0: none)")
    # fnav_train.world_eval.DEFAULT_PARALLEL; not imported here, to keep --help fast.
    closed.add_argument("--parallel", type=_positive_int, default=16, metavar="N",
                        help="episodes run side by side, one batched model call per step (default %(default)s; the "
                             "records do not depend on it)")
    parser.set_defaults(handler=run_eval)


def run_eval(args: argparse.Namespace) -> int:
    if args.world is not None:
        return run_closed_loop_eval(args)
    import dataclasses

    import torch

    from fnav_data.torch import identity, to_model_inputs

    from .loop import ConcatenatedDatasets, _autocast, build_tokenizer, training_dataset
    from .open_loop import evaluate_open_loop, format_open_loop, write_open_loop
    from .run_config import ConfigError, check_run_paths
    from .run_model import load_run_model, read_run_config

    run = Path(args.run)
    config = read_run_config(run)
    data = config.data
    datasets = [str(directory) for directory in args.datasets] if args.datasets else list(data.datasets)
    features = args.features if args.features is not None else data.features
    chosen = f"{PROG} eval --dataset/--features" if args.datasets or args.features else str(run / "config.yaml")
    # The datasets, the cache (present, of the model's width) and the model's paths, before any work.
    check_run_paths(dataclasses.replace(config, data=dataclasses.replace(data, datasets=datasets, features=features)),
                    chosen)
    device = _eval_device(args.device)
    workers = data.num_workers if args.num_workers is None else args.num_workers
    if workers < 0:
        raise ConfigError(f"--num-workers {workers}: must be >= 0")

    model, config, step = load_run_model(run, args.step)
    chat = build_tokenizer(config, run)
    slots = data.shared_slots if len(datasets) == 1 and workers > 0 else 0
    parts = [training_dataset(config, chat, directory, features=features, missing_targets="mask",
                              current_targets=features is not None, shared_slots=slots,
                              shuffle_instructions=args.shuffle_instructions)
             for directory in datasets]
    dataset = parts[0] if len(parts) == 1 else ConcatenatedDatasets(parts, chat.pad_id)
    batch_size = args.batch_size or data.batch_size
    options = {"prefetch_factor": data.prefetch_factor} if workers > 0 else {}
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers,
                                         collate_fn=identity, pin_memory=device.type == "cuda", **options)
    total = len(loader) if args.max_batches is None else min(len(loader), args.max_batches)

    _print(f"{PROG} eval: {run}, checkpoint {_step_name(step)} (step {step}), on {device}")
    if args.datasets:
        _print("  data     --dataset")
    else:
        _print("  data     the run's data.datasets: its training data, not held out (--dataset DIR for held-out "
               "shards)")
    from .word_tokenizer import RATE_SAMPLE_EPISODES, dataset_instructions, unknown_token_rate

    if args.shuffle_instructions:
        _print("  prompts  instructions shuffled across episodes (each prompt holds another episode's)")
    for directory, part in zip(datasets, parts):
        _print(f"  dataset  {directory} ({len(part)} samples)")
        if not data.use_human_text:  # words the run's tokenizer cannot read count as one unknown token
            rate = unknown_token_rate(chat.tokenizer, dataset_instructions(directory, RATE_SAMPLE_EPISODES))
            _print(f"           its instructions: {rate.describe()}")
    if features is None:
        _print("  features none: the run trains without targets; forward/gen have nothing to compare")
    else:
        source = "--features" if args.features is not None else "the run's data.features"
        _print(f"  features {features} ({source}); the copy-current baseline reads the same cache")
    _print(f"  batches  {total} of {len(loader)} ({batch_size} samples each, in dataset order)")

    model.to(device)
    with _autocast(config, device):
        batches = (to_model_inputs(batch, device, qwen_source=data.qwen_source) for batch in _progress(loader, total))
        results = evaluate_open_loop(model, batches, max_batches=args.max_batches)
    results["evaluated"] = {
        "run": str(run), "step": step, "checkpoint": str(run / "checkpoints" / _step_name(step)),
        "datasets": datasets, "datasets_from": "--dataset" if args.datasets else "run config",
        "features": features, "batch_size": batch_size, "max_batches": args.max_batches, "device": str(device),
        "shuffled_instructions": args.shuffle_instructions,
    }
    _print(format_open_loop(results))
    default = "open_loop_shuffled.json" if args.shuffle_instructions else "open_loop.json"
    out = Path(args.out) if args.out else run / "eval" / default
    write_open_loop(results, out)
    _print(f"wrote {out}")
    return 0


def run_closed_loop_eval(args: argparse.Namespace) -> int:
    from fnav_data.world import WorldError, load_world

    from .run_model import RunError, load_run_model, run_agent
    from .world_eval import evaluate_in_world, reference_agents

    if args.datasets or args.features or args.max_batches:
        raise RunError("--world evaluates closed loop; --dataset, --features and --max-batches are open-loop options")
    run = Path(args.run)
    try:
        load_world(args.world)
        baselines = {} if args.no_baselines else reference_agents(args.world)
    except (WorldError, ValueError) as e:
        raise RunError(f"--world: {e}") from None
    device = _eval_device(args.device)
    model, config, step = load_run_model(run, args.step)
    # The run's own prompt, pixel settings and history length: the agent's prompts are the ones training saw.
    agent, history_from = run_agent(model.to(device), config, run, device=device, max_steps=args.max_steps)
    shuffled = "-shuffled" if args.shuffle_instructions else ""
    out = Path(args.out) if args.out else run / "eval" / "closed_loop" / f"{args.split}{shuffled}"
    rank, world_size, barrier = _closed_loop_ranks()
    if rank == 0:
        _print(f"{PROG} eval: {run}, checkpoint {_step_name(step)} (step {step}), closed loop in {args.world} "
               f"({args.split}{f', first {args.episodes} episodes' if args.episodes else ''}) on {device}; "
               f"prompts hold at most {agent.max_history} history frames ({history_from})")
    try:
        result = evaluate_in_world({f"FutureNav step {step}": agent, **baselines}, args.world, args.split, out,
                                   episodes=args.episodes, max_steps=args.max_steps, maps=args.maps, rank=rank,
                                   world_size=world_size, barrier=barrier, report=_print, parallel=args.parallel,
                                   shuffle_instructions=args.shuffle_instructions)
    except WorldError as e:
        raise RunError(f"--world: {e}") from None
    if result is not None:
        _print(result["table"])
        _print(f"wrote {out}/table.md, summary.json" + (", maps.png" if args.maps > 0 else ""))
    return 0


def _closed_loop_ranks():
    """(rank, world size, barrier) under torchrun; one process otherwise."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1, None
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size(), dist.barrier


def _step_name(step: int) -> str:
    from .checkpointing import step_dir_name

    return step_dir_name(step)


def _eval_device(wanted: str):
    import torch

    from .run_config import ConfigError

    if wanted == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but no GPU is visible (CUDA_VISIBLE_DEVICES?); use cpu or auto")
    if wanted == "cuda" or (wanted == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", 0)
    return torch.device("cpu")


def _progress(loader, total: int):
    """The batches, with a progress bar on stderr when it is a terminal."""
    from tqdm import tqdm

    with tqdm(loader, total=total, unit="batch", desc="eval", file=sys.stderr, dynamic_ncols=True,
              disable=None) as bar:
        yield from bar


# ------------------------------------------------------------------------------ export
EXPORT_HELP = """\
Write the model of a checkpoint of RUN to OUT as a released-style FutureNav checkpoint directory:
config.json (the Qwen3-VL config, the released extras and fnav's whole model config) and the
weights as safetensors in the released naming (model.safetensors, or HF-named shards with
model.safetensors.index.json). This is what the agent, the robot server and the released
evaluation code load; fnav_train.load_exported(OUT) loads it back exactly. The tokenizer and
processor files are copied along from the directory of the run's tokenizer (data.tokenizer, or
model.path's tokenizer.json; --assets-from to choose), except for the tiny model's built-in one.

The model is rebuilt from RUN/config.yaml and the checkpoint on this one process (CPU). OUT is
written under a temporary name and renamed into place: a reader never sees half an export."""

EXPORT_EXAMPLES = """\
examples:
  # the newest checkpoint, in bfloat16 (as the released checkpoints are)
  fnav-train export runs/r1 models/futurenav-r1 --dtype bfloat16

  # step 3000, in 2 GB shards, replacing an earlier export
  fnav-train export runs/r1 models/futurenav-r1-3000 --step 3000 --max-shard-size 2GB --overwrite

  # then, in Python:
  #   from fnav_train import load_exported, FutureNavAgent
  #   model, report = load_exported("models/futurenav-r1")
  #   agent = FutureNavAgent(model, "models/futurenav-r1/tokenizer.json")
"""


def _shard_size(text: str) -> str:
    from .export import parse_size

    try:
        parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def add_export_command(subcommands) -> None:
    parser = _add_command(subcommands, "export", "write a checkpoint as a released-style model directory",
                          EXPORT_HELP, EXPORT_EXAMPLES)
    _add_run(parser)
    parser.add_argument("out", metavar="OUT", help="the model directory to write (absent or empty, unless --overwrite)")
    _add_step(parser)
    parser.add_argument("--dtype", choices=("bfloat16", "float32"),
                        help="cast the backbone, merger and heads (the spatial encoder stays float32); default: "
                             "the dtype they trained in")
    parser.add_argument("--max-shard-size", type=_shard_size, default="5GB", metavar="SIZE",
                        help="largest weight file, e.g. 5GB (the default, as the released checkpoints), 500MB, 2GiB")
    parser.add_argument("--assets-from", metavar="DIR",
                        help="copy the tokenizer / processor files from DIR (default: the run's tokenizer's directory)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it holds files")
    parser.set_defaults(handler=run_export)


def export_assets_dir(config, run: Path) -> Path | None:
    """The directory whose tokenizer / processor files an export of ``config``'s model copies:
    the run's tokenizer file's directory (for ``data.tokenizer: tiny`` the run directory), when it
    is a ``tokenizer.json`` (None for a tokenizer file of another name, which the released agent
    would not find)."""
    from .run_config import tokenizer_path

    path = Path(tokenizer_path(config, run))
    return path.parent if path.name == "tokenizer.json" else None


def run_export(args: argparse.Namespace) -> int:
    import torch

    from .export import ExportError, export_released
    from .run_config import tokenizer_path
    from .run_model import RunError, load_run_model

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:  # before the model is built
        raise RunError(f"{out} is not empty; pass --overwrite to replace it")
    model, config, step = load_run_model(args.run, args.step)
    assets = Path(args.assets_from) if args.assets_from else export_assets_dir(config, Path(args.run))
    try:
        report = export_released(model, out, max_shard_size=args.max_shard_size,
                                 dtype=getattr(torch, args.dtype) if args.dtype else None, assets_from=assets,
                                 overwrite=args.overwrite)
    except (ExportError, FileExistsError, FileNotFoundError) as e:
        raise RunError(f"{PROG} export {args.run} {out}: {e}") from None
    _print(f"exported {args.run}, checkpoint {_step_name(step)} (step {step}), to {out}")
    _print(f"  {len(report.weight_files)} weight file(s): {', '.join(report.weight_files)}"
           + (" + model.safetensors.index.json" if len(report.weight_files) > 1 else ""))
    _print(f"  {report.tensors} tensors, {report.total_size / 1e6:.1f} MB; backbone, merger and heads in "
           f"{report.dtype}" + ("; lm_head tied to the embeddings" if report.tied_lm_head else ""))
    _print("  config.json" + (f", {report.target_norm_file}" if report.target_norm_file else ""))
    if report.assets:
        _print(f"  tokenizer / processor files from {assets}: {', '.join(report.assets)}")
    else:
        _print(f"  no tokenizer files: {tokenizer_path(config, args.run)} is not named tokenizer.json (pass "
               "--assets-from DIR)")
    for note in report.notes:
        _print(f"  note: {note}")
    _print(f"load it with: fnav_train.load_exported({str(out)!r})")
    return 0


# ------------------------------------------------------------------------------ plot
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


# ------------------------------------------------------------------------------ serve
SERVE_HELP = """\
Serve the exported model MODEL_DIR (fnav-train export: config.json + safetensors + tokenizer.json)
over HTTP to robots: one FutureNav agent session per robot and episode, each with its own frame
history and streamed spatial cache, as the released agent keeps them (fnav_train.agent). The
robot starts an episode with its instruction, posts one camera frame per step and gets the action
back, then ends the episode. One model answers every session, one step at a time.

endpoints (JSON, except the frame bodies):
  POST   /sessions              {"instruction": "...", "episode_id": "..." (optional)}
                                -> 201 {"session": ID, "step": 0, "episode_id", "max_steps"}
  POST   /sessions/ID/frames    body: one RGB frame as JPEG or PNG bytes (Content-Type image/jpeg
                                or image/png) -> 200 {"action": 0..3, "action_name": "MOVE_FORWARD",
                                "step": frames seen so far, "done": true at STOP, "latency_ms",
                                "text": the policy's raw answer}
  DELETE /sessions/ID           -> 200 {"session": ID, "steps": n}
  GET    /health                -> 200 {"model", "device", "sessions", "max_sessions", ...}

  actions: {actions} (VLN-CE's: forward 0.25 m, turns 15 deg).
  Past --max-steps frames the agent says STOP. Errors are JSON {"error": "..."}: 400 no instruction
  or one too long (16 KiB, 1536 tokens), an empty or undecodable frame, a frame of another size than
  the episode's first; 401 no or a wrong bearer token; 404 an unknown session, or one idle longer
  than --session-timeout (it says it expired); 408 a body slower than 30 s; 409 a frame after STOP,
  or a frame or DELETE before the previous frame's answer; 413 a frame over --max-frame-bytes;
  415 a body that is declared as something other than an image; 503 all --max-sessions sessions
  open. A refused request leaves its session as it was.

  security: with --token (or FNAV_SERVE_TOKEN) every request needs the header
  "Authorization: Bearer TOKEN"; listening on anything but loopback needs a token.""".replace(
    "{actions}", ", ".join(f"{index} {name}" for index, name in enumerate(ACTION_NAMES)))

SERVE_EXAMPLES = """\
examples:
  # on the GPU machine, reachable from the robot's network (every request then carries the token)
  export FNAV_SERVE_TOKEN=$(python -c 'import secrets; print(secrets.token_hex(16))')
  fnav-train serve models/futurenav-r1 --host 0.0.0.0 --port 8765 --device cuda

  # a tiny run's export (its tokenizer.json is the run's own word vocabulary), with the run's prompt
  fnav-train serve models/world-tiny --min-pixels 4096 --max-pixels 4096 --vggt-width 56 --no-system-prompt

  # by hand with curl (the Authorization header only where the server has a token)
  auth="Authorization: Bearer $FNAV_SERVE_TOKEN"
  curl -s -X POST gpu-server:8765/sessions -H "$auth" -H 'Content-Type: application/json' \\
      -d '{"instruction": "Walk past the sofa and stop at the door."}'      # -> {"session": "9f2c...", ...}
  curl -s -X POST gpu-server:8765/sessions/9f2c.../frames -H "$auth" -H 'Content-Type: image/jpeg' \\
      --data-binary @frame.jpg                                              # -> {"action": 1, ...}
  curl -s -X DELETE gpu-server:8765/sessions/9f2c... -H "$auth"

  # the robot's loop in Python (the standard library only; camera and robot are yours)
  import json, os, urllib.request
  TOKEN = os.environ["FNAV_SERVE_TOKEN"]  # the server's
  def call(method, path, body=b"", kind="application/json"):
      headers = {"Content-Type": kind, "Authorization": "Bearer " + TOKEN}
      request = urllib.request.Request("http://gpu-server:8765" + path, body, headers, method=method)
      with urllib.request.urlopen(request) as reply:
          return json.load(reply)
  session = call("POST", "/sessions", json.dumps({"instruction": "Go to the kitchen."}).encode())["session"]
  while True:
      reply = call("POST", f"/sessions/{session}/frames", camera.jpeg(), "image/jpeg")
      if reply["done"]:
          break
      robot.execute(reply["action_name"])
  call("DELETE", f"/sessions/{session}")
"""


def add_serve_command(subcommands) -> None:
    parser = _add_command(subcommands, "serve", "serve an exported model to robots over HTTP",
                          SERVE_HELP, SERVE_EXAMPLES)
    parser.add_argument("model_dir", metavar="MODEL_DIR", help="an exported model directory (fnav-train export)")
    # The defaults are fnav_train.serve's (DEFAULT_*); that module is not imported here, to keep --help fast.
    parser.add_argument("--host", default="127.0.0.1",
                        help="the address to listen on (default %(default)s; 0.0.0.0 for every interface)")
    parser.add_argument("--port", type=int, default=8765, help="the TCP port (default %(default)s)")
    parser.add_argument("--token", metavar="TOKEN",
                        help="the bearer token every request must carry (default: $FNAV_SERVE_TOKEN; required "
                             "unless --host is loopback)")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="where the model runs (auto: the first GPU if there is one)")
    parser.add_argument("--tokenizer", metavar="FILE",
                        help="the tokenizer.json (default: MODEL_DIR/tokenizer.json, which fnav-train export "
                             "writes)")
    parser.add_argument("--max-frame-bytes", type=_positive_int, default=8 * 2**20, metavar="N",
                        help="largest frame body accepted, in bytes (default %(default)s, 8 MiB)")
    parser.add_argument("--session-timeout", type=float, default=300.0, metavar="SECONDS",
                        help="a session idle this long expires (default %(default)s)")
    parser.add_argument("--queue-timeout", type=float, default=60.0, metavar="SECONDS",
                        help="a frame still waiting for the model after this long is answered 503, unused (default "
                             "%(default)s)")
    parser.add_argument("--max-sessions", type=_positive_int, default=64, metavar="N",
                        help="sessions open at once; more are refused with 503 (default %(default)s)")
    parser.add_argument("--max-steps", type=_positive_int, metavar="N",
                        help="the agent says STOP past N frames (default: the released agent's 500)")
    parser.add_argument("--max-encoded-frames", type=_positive_int, metavar="N",
                        help="frames per session whose vision output is kept (default: one prompt's, max history + "
                             "1); others keep only their JPEG bytes and are encoded again when shown")
    prompt = parser.add_argument_group("the agent's prompt (default: the released agent's; set them as the model "
                                       "trained, e.g. a tiny run's data.min_pixels)")
    prompt.add_argument("--max-history", type=_positive_int, metavar="N", help="history frames shown per step")
    prompt.add_argument("--min-pixels", type=_positive_int, metavar="N", help="Qwen image pixels, at least")
    prompt.add_argument("--max-pixels", type=_positive_int, metavar="N", help="Qwen image pixels, at most")
    prompt.add_argument("--vggt-width", type=_positive_int, metavar="N", help="the spatial encoder's image width")
    prompt.add_argument("--no-system-prompt", action="store_true",
                        help="no system turn (for a model trained with data.system_prompt: null, as world-cpu.yaml is)")
    parser.set_defaults(handler=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    from .run_config import ConfigError
    from .run_model import RunError

    if not args.session_timeout > 0:
        raise ConfigError(f"--session-timeout must be > 0, got {args.session_timeout}")
    if not args.queue_timeout > 0:
        raise ConfigError(f"--queue-timeout must be > 0, got {args.queue_timeout}")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be 0..65535, got {args.port}")
    from .checkpoint import CheckpointMismatchError
    from .serve import TOKEN_ENVIRONMENT, serve

    device = _eval_device(args.device)
    settings = {name: getattr(args, name) for name in ("max_steps", "max_history", "min_pixels", "max_pixels",
                                                       "vggt_width", "max_encoded_frames")
                if getattr(args, name) is not None}
    if args.no_system_prompt:
        settings["system_prompt"] = None
    token = args.token if args.token is not None else os.environ.get(TOKEN_ENVIRONMENT) or None
    try:
        serve(args.model_dir, args.host, args.port, device, tokenizer=args.tokenizer,
              max_frame_bytes=args.max_frame_bytes, session_timeout=args.session_timeout,
              max_sessions=args.max_sessions, token=token, queue_timeout=args.queue_timeout, report=_print,
              **settings)
    except (FileNotFoundError, ValueError, CheckpointMismatchError) as e:
        raise RunError(f"{PROG} serve {args.model_dir}: {e}") from None
    except OSError as e:  # the address is in use, or not ours
        raise RunError(f"{PROG} serve: cannot listen on {args.host}:{args.port}: {e}") from None
    return 0


# ------------------------------------------------------------------------------ spatial-weights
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
    parser = _add_command(subcommands, "spatial-weights", "write random spatial-encoder weights (tiny runs)",
                          SPATIAL_HELP, SPATIAL_EXAMPLES)
    parser.add_argument("out", metavar="OUT", help="the .safetensors file to write")
    parser.add_argument("--size", choices=("tiny", "1b"), default="tiny", help="the architecture (default tiny)")
    parser.add_argument("--seed", type=int, default=0, help="the initialisation seed (default 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.set_defaults(handler=run_spatial_weights)


def run_spatial_weights(args: argparse.Namespace) -> int:
    from .run_model import RunError
    from .spatial.registry import write_random_weights

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise RunError(f"{out} exists (pass --overwrite to replace it)")
    write_random_weights(out, args.size, args.seed)
    _print(f"wrote random VGGT-{args.size} weights (seed {args.seed}) to {out}")
    return 0


# ------------------------------------------------------------------------------ dagger
DAGGER_HELP = """\
DAgger in the built-in world: RUN's policy drives the world's train episodes (the training
houses), the world's exact expert labels every state it visits with its shortest-path action to
the goal, and training continues on the expert data and those states together. Per round R:

  1. rollouts of the newest model (round 1: RUN's newest checkpoint), --parallel at once; the
     action taken is the expert's with probability beta**R, else the policy's (a STOP of the
     policy away from the goal is not taken); past --max-steps the expert finishes the route;
  2. the rollouts in the StreamVLN DAgger layout (RUN/dagger/round-R/rollouts/FnavDagger/:
     annotations.json with each frame's label, images/NAME/rgb/NNN.png), their shards
     (fnav-data build-shards, the run's history length) and feature cache (the run's spatial
     encoder, model.spatial_weights, as its targets were made);
  3. --steps optimizer steps of the run's recipe on the run's datasets plus every round's DAgger
     shards so far, from the previous model's weights (model.init_checkpoint): a run of its own,
     RUN/dagger/round-R/run, that eval, export and serve take like any other.

Each stage is kept, so a rerun (after a stop, or with more --rounds) continues where it stopped;
round.json marks a finished round. The same options give the same files. See fnav_train/dagger.py
(what the labels mean for the inverse and forward heads)."""

DAGGER_EXAMPLES = """\
example:
  fnav-train dagger runs/world --world worlds/w0 --rounds 1 --steps 600
  fnav-train eval runs/world/dagger/round-1/run --world worlds/w0 --split val_unseen --episodes 100
"""


def add_dagger_command(subcommands) -> None:
    from .dagger import DaggerOptions

    defaults = DaggerOptions()
    parser = _add_command(subcommands, "dagger", "DAgger rounds in the built-in world (expert-labelled rollouts)",
                          DAGGER_HELP, DAGGER_EXAMPLES)
    _add_run(parser)
    parser.add_argument("--world", required=True, metavar="DIR",
                        help="the world RUN trained in (fnav-data synth-world)")
    parser.add_argument("--rounds", type=_positive_int, default=defaults.rounds,
                        help="rounds to have done (default %(default)s)")
    parser.add_argument("--steps", type=_positive_int, default=defaults.steps,
                        help="optimizer steps per round (default %(default)s)")
    parser.add_argument("--beta", type=float, default=defaults.beta,
                        help="round R takes the expert's action with probability beta**R (default %(default)s)")
    parser.add_argument("--episodes", type=_positive_int, metavar="N",
                        help="roll out the first N train episodes (default: all)")
    parser.add_argument("--max-steps", type=_positive_int, default=defaults.max_steps,
                        help="policy steps per rollout before the expert finishes it (default %(default)s)")
    parser.add_argument("--parallel", type=_positive_int, default=defaults.parallel,
                        help="rollouts side by side, one batched model call per step (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="the mixing's seed (default %(default)s)")
    parser.set_defaults(handler=run_dagger_command)


def run_dagger_command(args: argparse.Namespace) -> int:
    from .dagger import DaggerError, DaggerOptions, run_dagger
    from .run_model import RunError

    if not 0.0 <= args.beta <= 1.0:
        raise RunError(f"--beta must be in [0, 1], got {args.beta}")
    options = DaggerOptions(rounds=args.rounds, steps=args.steps, beta=args.beta, episodes=args.episodes,
                            max_steps=args.max_steps, parallel=args.parallel, seed=args.seed)
    try:
        summaries = run_dagger(args.run, args.world, options, report=_print)
    except DaggerError as e:
        raise RunError(str(e)) from None
    _print(f"DAgger done: {len(summaries)} round(s); the newest model: {summaries[-1].run}")
    return 0


# ------------------------------------------------------------------------------ tokenizer
TOKENIZER_HELP = """\
Write a word-level tokenizer.json for a model trained from scratch (model.kind: tiny): the words of
the prompt (system prompt, user template, chat roles), the action names and every word of the
instructions of DATASET..., each word one token, other words one unknown token; the chat
template's special tokens kept, so the loader and the agent drive it as they drive Qwen's. The
tiny model takes its vocabulary size and special-token ids from it. Then the unknown-token rate
of each dataset's instructions is printed (0% for the datasets it was made from).

A tiny run with data.tokenizer: tiny makes such a file from its own datasets when it starts
(RUN/tokenizer.json); this command makes one to share between runs (e.g. over the training and
the evaluation sets, so both read every word), given as data.tokenizer: FILE."""

TOKENIZER_EXAMPLES = """\
example:
  fnav-train tokenizer datasets/world-train datasets/world-val --out runs/world-tokenizer.json
  fnav-train train --config src-train/configs/world-cpu.yaml --out runs/world \\
      --set 'data.datasets=[datasets/world-train]' --set data.tokenizer=runs/world-tokenizer.json
"""


def add_tokenizer_command(subcommands) -> None:
    parser = _add_command(subcommands, "tokenizer", "write a word-level tokenizer covering datasets (tiny runs)",
                          TOKENIZER_HELP, TOKENIZER_EXAMPLES)
    parser.add_argument("datasets", nargs="+", metavar="DATASET", help="datasets made by fnav-data build-shards")
    parser.add_argument("--out", required=True, metavar="FILE", help="the tokenizer.json to write")
    parser.add_argument("--no-system-prompt", action="store_true",
                        help="leave the released system prompt's words out (for runs with data.system_prompt: null)")
    parser.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    parser.set_defaults(handler=run_tokenizer)


def run_tokenizer(args: argparse.Namespace) -> int:
    import fnav_data

    from .atomic import write_text
    from .run_model import RunError
    from .word_tokenizer import build_word_tokenizer, dataset_instructions, unknown_token_rate

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise RunError(f"{out} exists (pass --overwrite to replace it)")
    texts = {}
    for directory in args.datasets:
        try:
            texts[directory] = dataset_instructions(directory)
        except fnav_data.FnavError as e:
            raise RunError(f"{directory}: {e}") from None
    options = {"system_prompt": None} if args.no_system_prompt else {}
    tokenizer = build_word_tokenizer([text for group in texts.values() for text in group], **options)
    write_text(out, tokenizer.to_str(pretty=True))
    _print(f"wrote {out}: {tokenizer.get_vocab_size()} tokens")
    for directory, group in texts.items():
        _print(f"  {directory}: {unknown_token_rate(tokenizer, group).describe()}")
    return 0


def add_plot_command(subcommands) -> None:
    parser = _add_command(subcommands, "plot", "plot a run's losses and learning rates to a PNG",
                          PLOT_HELP, PLOT_EXAMPLES)
    _add_run(parser)
    parser.add_argument("--out", metavar="PNG", help="the image to write (default: RUN/plots/losses.png)")
    parser.set_defaults(handler=run_plot)


def read_log(path: Path) -> tuple[list[dict], list[str]]:
    """The records of a ``log.jsonl``, one per step (sorted; a repeated step keeps its last line),
    and a note for each line that is not a record (e.g. cut off by a crash while writing)."""
    import json

    from .run_model import RunError

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunError(f"{path}: no such log; is {path.parent} a run directory? (a run writes it from its "
                       "first logged step)") from None
    by_step: dict[int, dict] = {}
    notes = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            step = int(record["step"])
            float(record["loss"])
        except (ValueError, KeyError, TypeError):
            notes.append(f"{path}:{number}: not a log record, skipped: {line[:60]!r}")
            continue
        by_step[step] = record
    return [by_step[step] for step in sorted(by_step)], notes


def plot_log(records: list[dict], out: Path, title: str) -> None:
    """The losses and learning rates of ``records`` (log.jsonl lines) as a PNG at ``out``,
    written under a temporary name and renamed."""
    import math

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    steps = [record["step"] for record in records]

    def series(get) -> list[float]:
        values = []
        for record in records:
            try:
                value = get(record)
            except (KeyError, TypeError):
                value = None
            values.append(math.nan if value is None else float(value))
        return values

    objectives = list(dict.fromkeys(name for record in records for name in record.get("losses", {})))
    groups = list(dict.fromkeys(name for record in records for name in record.get("lr", {})))
    losses = {"total": series(lambda record: record["loss"])}
    losses.update({name: series(lambda record, name=name: record["losses"][name]) for name in objectives})
    lrs = {name: series(lambda record, name=name: record["lr"][name]) for name in groups}

    evaluated = [record for record in records if record.get("closed_loop")]
    figure = Figure(figsize=(10, 10 if evaluated else 7.5), layout="constrained")
    FigureCanvasAgg(figure)
    if evaluated:
        top, bottom, curve = figure.subplots(3, 1, sharex=True, height_ratios=(2, 1, 1.3))
    else:
        top, bottom = figure.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    marker = "o" if len(steps) <= 30 else None
    for name, values in losses.items():
        top.plot(steps, values, label=name, marker=marker, markersize=3,
                 linewidth=2.2 if name == "total" else 1.3, color="black" if name == "total" else None)
    finite = [v for values in losses.values() for v in values if not math.isnan(v)]
    if finite and min(finite) >= 0 and max(finite) > 0:
        # A zero (a step whose micro-batches had no sample for that objective) leaves a gap.
        top.set_yscale("log", nonpositive="mask")
    top.set_ylabel("loss (unweighted; total = weighted sum)")
    top.set_title(title)
    top.grid(True, which="both", alpha=0.3)
    top.legend(loc="best", fontsize="small")
    styles = ("-", "--", ":", "-.")  # groups often share an lr: keep overlapping lines visible
    for index, (name, values) in enumerate(lrs.items()):
        bottom.plot(steps, values, label=name, marker=marker, markersize=3, linestyle=styles[index % len(styles)],
                    linewidth=1.6)
    bottom.set_ylabel("learning rate")
    bottom.xaxis.set_major_locator(MaxNLocator(integer=True))
    bottom.ticklabel_format(axis="y", style="sci", scilimits=(-2, 3))
    bottom.grid(True, alpha=0.3)
    if lrs:
        bottom.legend(loc="best", fontsize="small")
    last = bottom
    if evaluated:  # the learning curve: closed loop in the world (eval.world), while training
        xs = [record["step"] for record in evaluated]
        first = evaluated[-1]["closed_loop"]
        for key, name in (("success", "SR"), ("spl", "SPL"), ("oracle_success", "OS")):
            curve.plot(xs, [100 * record["closed_loop"][key] for record in evaluated], marker="o", markersize=4,
                       label=name)
        curve.set_ylabel(f"closed loop (%), {first['episodes']} {first['split']} episodes")
        curve.set_ylim(0, 100)
        curve.grid(True, alpha=0.3)
        curve.legend(loc="best", fontsize="small")
        last = curve
    last.set_xlabel("optimizer step")

    from .atomic import replace_file

    replace_file(out, lambda temporary: figure.savefig(temporary, format="png", dpi=110))


def run_plot(args: argparse.Namespace) -> int:
    from .run_model import RunError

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
    _print(f"wrote {out}: {len(records)} logged steps ({first} to {last}); losses: {objectives}; lr: {groups}")
    return 0


# ------------------------------------------------------------------------------ entry point
#: Every subcommand's registration, in the order --help lists them.
COMMANDS: list[Callable] = [add_train_command, add_resume_command, add_eval_command, add_export_command,
                            add_serve_command, add_spatial_weights_command, add_tokenizer_command, add_dagger_command,
                            add_plot_command]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Train FutureNav (Qwen3-VL + spatial features + world-action heads) from fnav-data "
                    "datasets, on one process or under torchrun; evaluate, export and plot its checkpoints "
                    "and logs.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    subcommands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in COMMANDS:
        register(subcommands)
    return parser


def _is_main_process() -> bool:
    return os.environ.get("RANK", "0") == "0"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .checkpointing import CheckpointError
    from .run_config import ConfigError
    from .run_model import RunError

    try:
        return args.handler(args)
    except ConfigError as e:
        if _is_main_process():
            print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except (CheckpointError, RunError) as e:
        if _is_main_process():
            print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
