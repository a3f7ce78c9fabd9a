"""``fnav-train plan``: parameters, memory per rank, the largest micro-batch and the FLOPs of a
recipe, before any GPU is rented (:mod:`fnav_train.run.plan`)."""

from __future__ import annotations

import argparse

from fnav_train.commands.common import add_command

PLAN_HELP = """\
Print what a recipe needs: parameters by group (trainable and frozen) with their bytes, the
weights, gradients and AdamW state each rank holds under the recipe's distributed.strategy (ddp:
all of them; fsdp: a 1/N shard), the activations one sample keeps for the backward pass at the
recipe's history, pixel limits and activation checkpointing, the largest micro-batch that fits a
card of --gpu-memory GiB (10% kept free), and the FLOPs of one optimizer step. The model's shapes
come from --model-config, else model.path's config.json, else the built-in Qwen3-VL-4B/8B shapes
the path's name asks for: nothing is downloaded and no weights are read."""

PLAN_EXAMPLES = """\
examples:
  fnav-train plan --config src-train/configs/futurenav-4b-0k.yaml --gpus 8 --gpu-memory 80
  fnav-train plan --config src-train/configs/futurenav-8b-full.yaml --gpus 1 --gpu-memory 80 \\
      --set distributed.strategy=fsdp
"""


def _frame(text: str) -> tuple[int, int]:
    width, _, height = text.partition("x")
    try:
        size = (int(width), int(height))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a frame size is WIDTHxHEIGHT, e.g. 640x480, not {text!r}") from None
    if min(size) < 1:
        raise argparse.ArgumentTypeError(f"a frame size must be positive, not {text!r}")
    return size


def add_plan_command(subcommands) -> None:
    from fnav_train.run.plan import DEFAULT_FRAME, DEFAULT_TEXT_TOKENS

    parser = add_command(subcommands, "plan", "memory per rank, largest micro-batch and FLOPs of a recipe",
                         PLAN_HELP, PLAN_EXAMPLES)
    parser.add_argument("--config", required=True, metavar="RECIPE", help="a recipe YAML (src-train/configs/)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a setting, as for train (repeatable)")
    parser.add_argument("--gpus", type=int, default=1, help="ranks of the run (default %(default)s)")
    parser.add_argument("--gpu-memory", type=float, default=80.0, metavar="GIB",
                        help="memory of one card in GiB (default %(default)s)")
    parser.add_argument("--peak-tflops", type=float, metavar="TFLOPS",
                        help="a card's dense bf16 peak, to print seconds per step at 40%% of it")
    parser.add_argument("--model-config", metavar="CONFIG.json", help="a Qwen3-VL config.json to plan for")
    parser.add_argument("--frame", type=_frame, default=DEFAULT_FRAME, metavar="WxH",
                        help="frame size of the data (default %(default)s: VLN-CE's renders)")
    parser.add_argument("--text-tokens", type=int, default=DEFAULT_TEXT_TOKENS,
                        help="text tokens of a sample besides the images (default %(default)s)")
    parser.set_defaults(handler=run_plan)


def run_plan(args: argparse.Namespace) -> int:
    from fnav_train.run.loading import load_run_config
    from fnav_train.run.plan import format_plan, plan_run

    # A plan reads no data: a recipe that leaves its datasets to --set still plans.
    config = load_run_config(args.config, ["data.datasets=[no-data-read-by-plan]", *args.set])
    plan = plan_run(config, gpus=args.gpus, gpu_memory_gib=args.gpu_memory, frame=args.frame,
                    text_tokens=args.text_tokens, model_config=args.model_config)
    print(format_plan(plan, peak_tflops=args.peak_tflops))
    return 0
