"""The model of a run: built from its config for training, rebuilt from a checkpoint for
inference on one process.

>>> from fnav_train.run.model import load_run_model
>>> model, run, step = load_run_model("runs/r1")              # doctest: +SKIP
>>> model, run, step = load_run_model("runs/r1", step=3000)   # doctest: +SKIP

:func:`build_model` makes the model of a resolved run (:class:`fnav_train.run.resolved.ResolvedRun`:
the base weights of ``model.path`` / ``model.spatial_weights``, or the tiny model's ``init_seed``;
its model config and its tokenizer). :func:`load_run_model` resolves the run of
``RUN/config.yaml`` and rebuilds its model exactly so, then loads every model
tensor the checkpoint holds over it. The frozen weights (vision tower, spatial encoder) are not in
a checkpoint unless ``checkpoint.include_frozen``; they come from that same build, as on resume.
The optimizer state is not read.

No process group is needed: ``torch.distributed.checkpoint`` reads the files on this process alone
(``no_dist``), whatever the number of ranks (DDP or FSDP) that wrote them; sharded tensors come
back whole. The model is on the CPU, in eval mode, in the dtype it trained in.

Which checkpoint: the newest complete one, as ``fnav-train resume`` chooses it (a half-written or
damaged one is reported and the one before it used), or exactly ``step``. Errors name the run
directory and the checkpoint.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from fnav_data import _core
from torch import nn

from fnav_train.errors import FnavTrainError
from fnav_train.run.checkpoints import (
    CheckpointError,
    CheckpointManager,
    checkpoint_problem,
    load_checkpoint_weights,
    load_failure,
    step_dir_name,
)
from fnav_train.run.directory import CONFIG_NAME, read_run_config
from fnav_train.run.paths import check_model_paths
from fnav_train.run.resolved import ResolvedRun, resolve_run
from fnav_train.run.schema import ConfigError, RunConfig
from fnav_train.run.tokenizer import tokenizer_path

__all__ = ["RunError", "autocast", "build_model", "checkpoint_path", "compute_dtype",
           "load_run_model", "weights_dtype"]


class RunError(FnavTrainError, RuntimeError):
    """A run directory that cannot serve what was asked (no log yet, an export target in the
    way, ...); the message names the path."""


def _report_to_stderr(message: str) -> None:
    print(f"fnav-train: {message}", file=sys.stderr, flush=True)


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / step_dir_name(step)


def load_run_model(run_dir: str | Path, step: int | None = None, *,
                   report: Callable[[str], None] | None = _report_to_stderr) -> tuple[nn.Module, ResolvedRun, int]:
    """``(model, run, step)``: the run's model with the weights of checkpoint ``step`` (default:
    the newest complete one), on the CPU, in eval mode, and the run it belongs to, resolved
    (:class:`fnav_train.run.resolved.ResolvedRun`: its config, tokenizer, pixel settings, ...).
    ``report`` gets a line for each checkpoint skipped and one saying what was loaded (None:
    silent)."""
    run = Path(run_dir)
    say = report or (lambda message: None)
    config = read_run_config(run)
    manager = CheckpointManager(run / "checkpoints", keep_last=1, report=say)
    if step is not None:
        path = checkpoint_path(run, step)
        problem = checkpoint_problem(path)
        if problem is not None:
            steps = [found for found, _ in manager.step_dirs()]
            listed = ", ".join(str(found) for found in reversed(steps)) or "none"
            raise CheckpointError(f"{run}: checkpoint step {step} ({path.name}) cannot be used: {problem} "
                                  f"(checkpoints in {manager.directory}: {listed})")
        candidates, notes = [(step, path)], []
    else:
        candidates, notes = manager.candidates()
        if not candidates:
            detail = ("; ".join(notes) if notes else "no checkpoint yet (checkpoint.every steps, and at the end "
                      "or on stop)")
            raise CheckpointError(f"{run}: no usable checkpoint in {manager.directory}: {detail}")
    check_model_paths(config, str(run / CONFIG_NAME))
    resolved = resolve_run(config, run)
    model = build_model(resolved)
    skipped = list(notes)
    for found, path in candidates:
        try:
            loaded, rebuilt = load_checkpoint_weights(model, path)
        except BaseException as e:  # a damaged file: report it and take the one before, as resume does
            why = str(e) if isinstance(e, CheckpointError) else load_failure(e)
            if step is not None:
                raise CheckpointError(f"{run}: checkpoint {path.name} cannot be used: {why}") from e
            skipped.append(f"skipping checkpoint {path.name}: {why}")
            continue
        for note in skipped:
            say(note)
        kept = (f"; {rebuilt} frozen tensors from the model's build (checkpoint.include_frozen: false)"
                if rebuilt else "")
        say(f"loaded {path} (step {found}): {loaded} tensors{kept}")
        model.eval()
        return model, resolved, found
    raise CheckpointError(f"{run}: no checkpoint in {manager.directory} loads:\n  " + "\n  ".join(skipped))


def build_model(run: ResolvedRun) -> nn.Module:
    """The FutureNav model of the run's ``model`` settings (on the CPU), of its model config
    (``run.futurenav``: objectives set) and tokenizer, initialised from ``model.init_seed`` (so
    every rank starts from the same weights)."""
    from fnav_train.model.futurenav import FutureNavModel

    config, chat, futurenav = run.config, run.chat, run.futurenav
    settings, dtype = config.model, weights_dtype(config)
    torch.manual_seed(settings.init_seed)
    if settings.kind == "tiny":
        from fnav_train.model.tiny import tiny_qwen3vl_config, tiny_vocabulary

        try:
            vocabulary = tiny_vocabulary(chat.tokenizer)
        except ValueError as e:
            raise ConfigError(f"data.tokenizer: {e}") from None
        qwen = tiny_qwen3vl_config(settings.tiny.hidden_size, settings.tiny.layers, settings.tiny.vision_depth,
                                   vocabulary=vocabulary, vision_hidden=settings.tiny.vision_hidden_size)
        qwen.vision_config.patch_size = _core.PATCH_SIZE
        model = FutureNavModel.from_qwen_config(qwen, futurenav)
        model.hold_weights_in(dtype)
        if settings.spatial_weights is not None:  # e.g. from `fnav-train spatial-weights --size tiny`
            model.vggt.load_weights(settings.spatial_weights)
    else:
        model = FutureNavModel.from_qwen3vl(settings.path, futurenav, spatial_weights=settings.spatial_weights,
                                            dtype=dtype)
    qwen = model.qwen_config
    mismatched = [f"{name} {getattr(qwen, name)} vs the tokenizer's {ours}"
                  for name, ours in (("image_token_id", chat.image_pad_id),
                                     ("vision_start_token_id", chat.vision_start_id),
                                     ("vision_end_token_id", chat.vision_end_id))
                  if getattr(qwen, name) != ours]
    if mismatched:
        raise ConfigError(f"data.tokenizer: {tokenizer_path(config)} does not belong to the model "
                          f"({'; '.join(mismatched)})")
    if qwen.vision_config.patch_size != _core.PATCH_SIZE:
        raise ConfigError(f"model.path: the vision tower's patch size is {qwen.vision_config.patch_size}; the data "
                          f"loader makes {_core.PATCH_SIZE}-pixel patches (Qwen3-VL)")
    if settings.target_norm != "none":
        from fnav_data.features import open_features

        model.set_target_statistics(open_features(config.data.datasets[0], config.data.features))
    if settings.init_checkpoint is not None:
        load_checkpoint_weights(model, Path(settings.init_checkpoint))
    return model


def weights_dtype(config: RunConfig) -> torch.dtype:
    """The dtype the model's trained weights are held and updated in (``model.dtype``): float32
    master weights by default, as the release's DeepSpeed optimizer keeps them."""
    return getattr(torch, config.model.dtype)


def compute_dtype(config: RunConfig, device: torch.device) -> torch.dtype | None:
    """The lower precision the forward and backward passes compute in (``train.precision``;
    ``auto``: bfloat16 on GPUs, float32 on CPU), or None for the weights' own dtype."""
    precision = config.train.precision
    if precision == "auto":
        precision = "bf16" if device.type == "cuda" else "fp32"
    return torch.bfloat16 if precision == "bf16" else None


def autocast(config: RunConfig, device: torch.device):
    """The autocast context of :func:`compute_dtype` (none for float32)."""
    dtype = compute_dtype(config, device)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)
