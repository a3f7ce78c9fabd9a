"""What every ``fnav-train`` subcommand shares: the program's name and examples, argument types
and the arguments several subcommands take."""

from __future__ import annotations

import argparse


PROG = "fnav-train"


EXAMPLES = """\
examples:
  # a few steps of a tiny random model on CPU, over a dataset made by fnav-data build-shards
  # with a 64-d feature cache (the tiny spatial encoder's width)
  fnav-data encode-features datasets/mini --encoder random-projection --option dim=64 --name targets
  fnav-train train --config src-train/configs/smoke-cpu.yaml --out runs/smoke \\
      --set 'data.datasets=[datasets/mini]'

  # what a recipe needs per GPU (memory, largest micro-batch, FLOPs), before renting any
  fnav-train plan --config src-train/configs/futurenav-4b-0k.yaml --gpus 8 --gpu-memory 80

  # Qwen3-VL-4B on 8 GPUs of one node (DDP; --set distributed.strategy=fsdp to shard); the
  # recipe names model.path and model.spatial_weights, --set points them at your copies
  torchrun --nproc-per-node 8 -m fnav_train.cli train --config src-train/configs/futurenav-4b-0k.yaml \\
      --out runs/r1 --set model.path=/models/Qwen3-VL-4B-Instruct \\
      --set model.spatial_weights=/models/VGGT-1B/model.safetensors

  # check a config and print every resolved setting, without training
  fnav-train train --config src-train/configs/futurenav-4b-0k.yaml --out runs/r2 --dry-run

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


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_until_step(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--until-step", type=positive_int, metavar="N",
                        help="stop after optimizer step N (a checkpoint is written there), e.g. to fit a job's "
                             "time limit; the schedule still runs to schedule.total_steps")


def add_command(subcommands, name: str, summary: str, description: str,
                 epilog: str) -> argparse.ArgumentParser:
    """A subcommand's parser: a one-line ``summary`` for ``fnav-train --help``, then its own help
    text and examples, kept as written."""
    return subcommands.add_parser(name, help=summary, description=description, epilog=epilog,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)


def add_run(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", metavar="RUN", help="a run directory made by `fnav-train train`")


def add_step(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--step", type=positive_int, metavar="N",
                        help="the checkpoint of optimizer step N (RUN/checkpoints/step-NNNNNNN); default: the "
                             "newest complete one, as resume picks it")


def say(message: str) -> None:
    print(message, flush=True)


def step_name(step: int) -> str:
    """The checkpoint directory name of optimizer step ``step``."""
    from fnav_train.run.checkpoints import step_dir_name

    return step_dir_name(step)


def device_of(wanted: str):
    """The device for ``--device`` (cpu, cuda or auto: the first GPU if there is one)."""
    import torch

    from fnav_train.run.schema import ConfigError

    if wanted == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda, but no GPU is visible (CUDA_VISIBLE_DEVICES?); use cpu or auto")
    if wanted == "cuda" or (wanted == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", 0)
    return torch.device("cpu")
