"""``fnav-train export``: a checkpoint as a released-style FutureNav model directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from fnav_train.commands.common import PROG, add_command, add_run, add_step, say, step_name


EXPORT_HELP = """\
Write the model of a checkpoint of RUN to OUT as a released-style FutureNav checkpoint directory:
config.json (the Qwen3-VL config, the released extras and fnav's whole model config) and the
weights as safetensors in the released naming (model.safetensors, or HF-named shards with
model.safetensors.index.json). This is what the agent, the robot server and the released
evaluation code load; fnav_train.load_exported(OUT) loads it back exactly. The tokenizer and
processor files are copied along from the directory of the run's tokenizer (data.tokenizer, or
model.path's tokenizer.json; --assets-from to choose), except for the tiny model's built-in one.

The model is rebuilt from RUN/config.yaml and the checkpoint on this one process (CPU). OUT is
written under a temporary name and renamed into place: a reader never sees half an export.
config.json also keeps the run's prompt (data.system_prompt, data.user_template): fnav-train
serve and the Habitat agent prompt with it unless told otherwise."""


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
    from fnav_train.model.export import parse_size

    try:
        parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def add_export_command(subcommands) -> None:
    parser = add_command(subcommands, "export", "write a checkpoint as a released-style model directory",
                          EXPORT_HELP, EXPORT_EXAMPLES)
    add_run(parser)
    parser.add_argument("out", metavar="OUT", help="the model directory to write (absent or empty, unless --overwrite)")
    add_step(parser)
    parser.add_argument("--dtype", choices=("bfloat16", "float32"),
                        help="cast the backbone, merger and heads (the spatial encoder stays float32); default: "
                             "the dtype they trained in")
    parser.add_argument("--max-shard-size", type=_shard_size, default="5GB", metavar="SIZE",
                        help="largest weight file, e.g. 5GB (the default, as the released checkpoints), 500MB, 2GiB")
    parser.add_argument("--assets-from", metavar="DIR",
                        help="copy the tokenizer / processor files from DIR (default: the run's tokenizer's directory)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it holds files")
    parser.set_defaults(handler=run_export)


def export_assets_dir(tokenizer_file: str) -> Path | None:
    """The directory whose tokenizer / processor files an export of a run's model copies: that of
    the run's tokenizer file (for ``data.tokenizer: tiny`` the run directory), when it is a
    ``tokenizer.json`` (None for a tokenizer file of another name, which the released agent
    would not find)."""
    path = Path(tokenizer_file)
    return path.parent if path.name == "tokenizer.json" else None


def run_prompt(run) -> dict[str, str | None]:
    """The prompt a resolved run trained with, as an export keeps it."""
    data = run.config.data
    return {"system_prompt": data.system_prompt, "user_template": data.user_template}


def run_export(args: argparse.Namespace) -> int:
    import torch

    from fnav_train.model.export import ExportError, export_released
    from fnav_train.run.model import RunError, load_run_model

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:  # before the model is built
        raise RunError(f"{out} is not empty; pass --overwrite to replace it")
    model, run, step = load_run_model(args.run, args.step)
    assets = Path(args.assets_from) if args.assets_from else export_assets_dir(run.tokenizer_file)
    try:
        report = export_released(model, out, max_shard_size=args.max_shard_size,
                                 dtype=getattr(torch, args.dtype) if args.dtype else None, assets_from=assets,
                                 overwrite=args.overwrite, prompt=run_prompt(run))
    except (ExportError, FileExistsError, FileNotFoundError) as e:
        raise RunError(f"{PROG} export {args.run} {out}: {e}") from None
    say(f"exported {args.run}, checkpoint {step_name(step)} (step {step}), to {out}")
    say(f"  {len(report.weight_files)} weight file(s): {', '.join(report.weight_files)}"
           + (" + model.safetensors.index.json" if len(report.weight_files) > 1 else ""))
    say(f"  {report.tensors} tensors, {report.total_size / 1e6:.1f} MB; backbone, merger and heads in "
           f"{report.dtype}" + ("; lm_head tied to the embeddings" if report.tied_lm_head else ""))
    say("  config.json" + (f", {report.target_norm_file}" if report.target_norm_file else "")
        + " (with the run's prompt, which serve and the Habitat agent use)")
    if report.assets:
        say(f"  tokenizer / processor files from {assets}: {', '.join(report.assets)}")
    else:
        say(f"  no tokenizer files: {run.tokenizer_file} is not named tokenizer.json (pass "
               "--assets-from DIR)")
    for note in report.notes:
        say(f"  note: {note}")
    say(f"load it with: fnav_train.load_exported({str(out)!r})")
    return 0
