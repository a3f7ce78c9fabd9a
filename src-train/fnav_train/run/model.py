"""The model of a run: built from its config for training, rebuilt from a checkpoint for
inference on one process.

>>> from fnav_train.run.model import load_run_model
>>> model, config, step = load_run_model("runs/r1")              # doctest: +SKIP
>>> model, config, step = load_run_model("runs/r1", step=3000)   # doctest: +SKIP

:func:`build_model` makes the model of ``config.model`` (the base weights of ``model.path`` /
``model.spatial_weights``, or the tiny model's ``init_seed``) with the run's tokenizer
(:func:`fnav_train.run.tokenizer.build_tokenizer`).
:func:`load_run_model` rebuilds it from ``RUN/config.yaml`` exactly so, then loads every model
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
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from fnav_train.run.checkpoints import (
    CheckpointError,
    CheckpointManager,
    checkpoint_problem,
    load_checkpoint_weights,
    load_failure,
    step_dir_name,
)
from fnav_train.run.config import (
    CONFIG_NAME,
    ConfigError,
    RunConfig,
    check_run_paths,
    load_run_config,
    tokenizer_path,
)
from fnav_train.errors import FnavTrainError
from fnav_train.run.tokenizer import build_tokenizer

__all__ = ["LOADER_PATCH_SIZE", "RunError", "autocast", "build_model", "checkpoint_path", "compute_dtype",
           "futurenav_config", "load_run_model", "low_precision_weights_warning", "read_run_config", "weights_dtype"]


class RunError(FnavTrainError, RuntimeError):
    """A run directory that cannot serve what was asked (no log yet, an export target in the
    way, ...); the message names the path."""


def _report_to_stderr(message: str) -> None:
    print(f"fnav-train: {message}", file=sys.stderr, flush=True)


def read_run_config(run_dir: str | Path) -> RunConfig:
    """``RUN/config.yaml``, validated (not its paths: see :func:`check_model_paths`)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ConfigError(f"{run}: no such run directory")
    path = run / CONFIG_NAME
    if not path.is_file():
        raise ConfigError(f"{run}: not a run directory (no {CONFIG_NAME}); start one with `fnav-train train`")
    return load_run_config(path)


def check_model_paths(config: RunConfig, source: str) -> None:
    """What building the model reads from disk: the base weights, the tokenizer and, for a
    ``target_norm`` other than none, the first dataset's feature cache (its statistics). The
    other datasets need not exist any more."""
    needed = config.data.datasets[:1] if config.model.target_norm != "none" else []
    check_run_paths(dataclasses.replace(config, data=dataclasses.replace(config.data, datasets=needed)), source)


def checkpoint_path(run_dir: str | Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / step_dir_name(step)


def load_run_model(run_dir: str | Path, step: int | None = None, *,
                   report: Callable[[str], None] | None = _report_to_stderr) -> tuple[nn.Module, RunConfig, int]:
    """``(model, config, step)``: the run's model with the weights of checkpoint ``step`` (default:
    the newest complete one), on the CPU, in eval mode. ``report`` gets a line for each
    checkpoint skipped and one saying what was loaded (None: silent)."""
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
    model = build_model(config, build_tokenizer(config, run))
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
        return model, config, found
    raise CheckpointError(f"{run}: no checkpoint in {manager.directory} loads:\n  " + "\n  ".join(skipped))


#: The data loader patchifies at Qwen3-VL's patch size (pixel_values rows are 3 x 2 x 16 x 16).
LOADER_PATCH_SIZE = 16


def futurenav_config(config: RunConfig, answer_end_token_ids: tuple[int, ...] | None = None):
    """The :class:`FutureNavConfig` of ``config.model`` and ``config.objectives`` (the answer's
    end tokens from the run's tokenizer; the default Qwen ``<|im_end|>`` without one)."""
    from fnav_train.model.config import FutureNavConfig
    from fnav_train.model.spatial.config import VGGTConfig

    settings = config.model
    ends = {} if answer_end_token_ids is None else {"answer_end_token_ids": answer_end_token_ids}
    return FutureNavConfig(
        fusion_alpha=settings.fusion_alpha, fusion_mode=settings.fusion_mode,
        reference_frame=settings.reference_frame, spatial_context=settings.spatial_context,
        target_norm=settings.target_norm,
        train_visual_merger=settings.train_visual_merger, train_deepstack_mergers=settings.train_deepstack_mergers,
        train_vision_tower=settings.train_vision_tower,
        merger_hidden_dim=settings.merger_hidden_dim,
        spatial=VGGTConfig.tiny() if settings.kind == "tiny" else VGGTConfig.vggt_1b(),
        objectives=config.objectives, **ends,
    )


def build_model(config: RunConfig, chat) -> nn.Module:
    """The FutureNav model of ``config.model`` (on the CPU), objectives set, initialised from
    ``model.init_seed`` (so every rank starts from the same weights)."""
    from fnav_train.model.futurenav import FutureNavModel

    settings = config.model
    futurenav = futurenav_config(config, answer_end_token_ids=(chat.im_end_id,))
    torch.manual_seed(settings.init_seed)
    if settings.kind == "tiny":
        from fnav_train.model.tiny import tiny_qwen3vl_config, tiny_vocabulary

        try:
            vocabulary = tiny_vocabulary(chat.tokenizer)
        except ValueError as e:
            raise ConfigError(f"data.tokenizer: {e}") from None
        qwen = tiny_qwen3vl_config(settings.tiny.hidden_size, settings.tiny.layers, settings.tiny.vision_depth,
                                   vocabulary=vocabulary, vision_hidden=settings.tiny.vision_hidden_size)
        qwen.vision_config.patch_size = LOADER_PATCH_SIZE
        model = FutureNavModel.from_qwen_config(qwen, futurenav)
        model.hold_weights_in(weights_dtype(config))
        if settings.spatial_weights is not None:  # e.g. from `fnav-train spatial-weights --size tiny`
            model.vggt.load_weights(settings.spatial_weights)
    else:
        model = FutureNavModel.from_qwen3vl(settings.path, futurenav, spatial_weights=settings.spatial_weights,
                                            dtype=weights_dtype(config))
    qwen = model.qwen_config
    mismatched = [f"{name} {getattr(qwen, name)} vs the tokenizer's {ours}"
                  for name, ours in (("image_token_id", chat.image_pad_id),
                                     ("vision_start_token_id", chat.vision_start_id),
                                     ("vision_end_token_id", chat.vision_end_id))
                  if getattr(qwen, name) != ours]
    if mismatched:
        raise ConfigError(f"data.tokenizer: {tokenizer_path(config)} does not belong to the model "
                          f"({'; '.join(mismatched)})")
    if qwen.vision_config.patch_size != LOADER_PATCH_SIZE:
        raise ConfigError(f"model.path: the vision tower's patch size is {qwen.vision_config.patch_size}; the data "
                          f"loader makes {LOADER_PATCH_SIZE}-pixel patches (Qwen3-VL)")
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


def low_precision_weights_warning(config: RunConfig) -> str | None:
    """What training in ``model.dtype: bfloat16`` loses, said at the start of such a run."""
    if config.model.dtype == "float32":
        return None
    return (f"warning: model.dtype {config.model.dtype}: the optimizer updates {config.model.dtype} weights, and an "
            f"update below their spacing is lost (lr {config.optim.lr:g} on a weight near 0.02, whose bfloat16 "
            "spacing is 1.2e-4); model.dtype float32 keeps float32 master weights (as the release trains)")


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
