"""The FutureNav training loop on ``torch.distributed`` (no Hugging Face Trainer).

>>> from fnav_train.loop import train
>>> from fnav_train.run_config import load_run_config
>>> train(load_run_config("src-train/configs/smoke-cpu.yaml"), "runs/smoke")     # doctest: +SKIP

One plain process (no ``torchrun`` environment: world size 1) or one process per rank under
``torchrun`` (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``). Each optimizer step takes
``train.grad_accumulation`` micro-batches of ``data.batch_size`` samples per rank from the elastic,
rank-aware :class:`fnav_data.sampler.ElasticSampler` (epochs follow one another without a gap;
gradients are synchronised on the last micro-batch only), clips the global gradient norm and steps
AdamW (parameter groups ``language_model`` / ``merger`` / ``heads``) and the warmup + cosine
schedule.

Exact resume: a checkpoint holds the model, the optimizer, the schedule, the data position (the
sampler's epoch and the samples consumed) and every rank's RNG states; the loop has no other state.
So stopping after step N and resuming gives, step for step, the losses of an uninterrupted run;
on another world size the epoch continues where it stopped (no sample repeated or skipped beyond
the sampler's padding). See ``tests/train/test_train_loop.py``.

The run directory::

    RUN/config.yaml            the resolved config (every field)
    RUN/log.jsonl              one JSON line per logged step
    RUN/tb/                    TensorBoard scalars
    RUN/checkpoints/step-NNNNNNN/, RUN/checkpoints/latest    (fnav_train.checkpointing)
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import sys
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from fnav_data.model_inputs import to_model_inputs

from .mfu import language_model_parameters, model_flops_utilisation, peak_tflops
from .checkpointing import CheckpointManager, ModelOptimizerState, ObjectState, saved_keys, step_dir_name
from .run_config import (
    RUN_TOKENIZER,
    TINY_TOKENIZER,
    ConfigError,
    RunConfig,
    run_config_to_dict,
    save_run_config,
    tokenizer_path,
)

__all__ = [
    "PARAM_GROUPS",
    "DistributedContext",
    "TrainResult",
    "apply_activation_checkpointing",
    "build_model",
    "build_optimizer",
    "build_tokenizer",
    "compile_decoder_layers",
    "lr_factor",
    "param_group_of",
    "train",
]

PARAM_GROUPS = ("language_model", "merger", "heads", "vision")
#: The data loader patchifies at Qwen3-VL's patch size (pixel_values rows are 3 x 2 x 16 x 16).
LOADER_PATCH_SIZE = 16


# ============================================================================ distributed
@dataclass
class DistributedContext:
    """This process's place in the run: rank, world size, device; ``group`` tells whether a
    process group is initialised (world size 1 without torchrun needs none, unless FSDP)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    group: bool

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def print(self, message: str) -> None:
        """A message for the user, once (rank 0), on stderr (the progress bar's stream)."""
        if self.is_main:
            print(f"fnav-train: {message}", file=sys.stderr, flush=True)

    def barrier(self) -> None:
        if self.group:
            dist.barrier()

    def close(self) -> None:
        if self.group and dist.is_initialized():
            dist.destroy_process_group()


def init_distributed(config: RunConfig) -> DistributedContext:
    """Joins the torchrun job described by the environment, or runs as a single process."""
    settings = config.distributed
    under_torchrun = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    rank = int(os.environ.get("RANK", 0)) if under_torchrun else 0
    world_size = int(os.environ.get("WORLD_SIZE", 1)) if under_torchrun else 1
    local_rank = int(os.environ.get("LOCAL_RANK", 0)) if under_torchrun else 0
    wanted = config.train.device
    if wanted == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: cuda, but no GPU is visible (CUDA_VISIBLE_DEVICES?); use cpu or auto")
    if wanted == "cuda" or (wanted == "auto" and torch.cuda.is_available()):
        if local_rank >= torch.cuda.device_count():
            raise ConfigError(f"train.device: LOCAL_RANK {local_rank} has no GPU of its own "
                              f"({torch.cuda.device_count()} visible): start one process per GPU")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    backend = settings.backend
    if backend == "auto":
        backend = "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl" and device.type != "cuda":
        raise ConfigError("distributed.backend: nccl needs GPUs, and none is visible; use gloo or auto")
    timeout = timedelta(minutes=settings.timeout_minutes)
    group = False
    if under_torchrun:
        dist.init_process_group(backend, timeout=timeout)
        group = True
    elif settings.strategy == "fsdp":
        # FSDP needs a process group even alone: one of size 1 needs no rendezvous.
        dist.init_process_group(backend, store=dist.HashStore(), rank=0, world_size=1, timeout=timeout)
        group = True
    return DistributedContext(rank, world_size, local_rank, device, group)


def _all_reduce_mean(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    if context.group and context.world_size > 1:
        dist.all_reduce(values)
        values = values / context.world_size
    return values


# ============================================================================ tokenizer
def build_tokenizer(config: RunConfig, run_dir: str | Path):
    """The :class:`fnav_data.text.ChatTokenizer` of the run in ``run_dir``, with the configured
    prompt (``data.tokenizer: tiny``: the run's own ``RUN/tokenizer.json``)."""
    from fnav_data.text import ChatTokenizer

    path = tokenizer_path(config, run_dir)
    if config.data.tokenizer == TINY_TOKENIZER and not Path(path).is_file():
        raise ConfigError(f"{run_dir}: the run's tokenizer {path} is missing (data.tokenizer: {TINY_TOKENIZER}: "
                          "a run writes it when it starts)")
    data = config.data
    # The first dataset's text cache (fnav-data tokenize), where it has one, spares the parse.
    return ChatTokenizer(path, system_prompt=data.system_prompt, user_template=data.user_template,
                         use_human_text=data.use_human_text, dataset=data.datasets[0] if data.datasets else None)


def write_run_tokenizer(config: RunConfig, run_dir: Path) -> Path | None:
    """For ``data.tokenizer: tiny``: the word vocabulary of every dataset's instructions and the
    run's prompt, written to ``RUN/tokenizer.json`` unless a resumed run has it already."""
    if config.data.tokenizer != TINY_TOKENIZER:
        return None
    from .atomic import write_text
    from .word_tokenizer import build_word_tokenizer, dataset_instructions

    path = run_dir / RUN_TOKENIZER
    if not path.exists():
        texts = [text for directory in config.data.datasets for text in dataset_instructions(directory)]
        tokenizer = build_word_tokenizer(texts, system_prompt=config.data.system_prompt,
                                         user_template=config.data.user_template)
        write_text(path, tokenizer.to_str(pretty=True))
    return path


def check_instructions_readable(config: RunConfig, chat, say) -> None:
    """Reports the share of unknown tokens in every dataset's instructions (a sample of
    ``RATE_SAMPLE_EPISODES`` each) and refuses the run above ``data.max_unknown_rate``."""
    from .word_tokenizer import RATE_SAMPLE_EPISODES, dataset_instructions, unknown_token_rate

    if config.data.use_human_text:
        return  # the prompts are the stored human turns, not instructions in a template
    problems = []
    for directory in config.data.datasets:
        rate = unknown_token_rate(chat.tokenizer, dataset_instructions(directory, RATE_SAMPLE_EPISODES))
        say(f"instructions of {directory}: {rate.describe()}")
        if rate.rate > config.data.max_unknown_rate:
            problems.append(f"{directory}: {rate.describe()}")
    if problems:
        raise ConfigError(
            f"data.tokenizer: {tokenizer_path(config)} cannot read the instructions (more than data.max_unknown_rate "
            f"= {100 * config.data.max_unknown_rate:g}% unknown tokens): " + "; ".join(problems) + ". A model "
            "that cannot read its instruction learns the action prior and nothing else: use the model's own "
            f"tokenizer, data.tokenizer: {TINY_TOKENIZER} for a tiny model, or raise data.max_unknown_rate")


# ============================================================================ model
def build_model(config: RunConfig, chat) -> nn.Module:
    """The FutureNav model of ``config.model`` (on the CPU), objectives set, initialised from
    ``model.init_seed`` (so every rank starts from the same weights)."""
    from .config import FutureNavConfig
    from .model import FutureNavModel
    from .spatial.config import VGGTConfig

    settings = config.model
    futurenav = FutureNavConfig(
        fusion_alpha=settings.fusion_alpha, fusion_mode=settings.fusion_mode,
        reference_frame=settings.reference_frame, spatial_context=settings.spatial_context,
        target_norm=settings.target_norm,
        train_visual_merger=settings.train_visual_merger, train_vision_tower=settings.train_vision_tower,
        merger_hidden_dim=settings.merger_hidden_dim,
        answer_end_token_ids=(chat.im_end_id,),
        spatial=VGGTConfig.tiny() if settings.kind == "tiny" else VGGTConfig.vggt_1b(),
        objectives=config.objectives,
    )
    torch.manual_seed(settings.init_seed)
    if settings.kind == "tiny":
        from .tiny import tiny_qwen3vl_config, tiny_vocabulary

        try:
            vocabulary = tiny_vocabulary(chat.tokenizer)
        except ValueError as e:
            raise ConfigError(f"data.tokenizer: {e}") from None
        qwen = tiny_qwen3vl_config(settings.tiny.hidden_size, settings.tiny.layers, settings.tiny.vision_depth,
                                   vocabulary=vocabulary, vision_hidden=settings.tiny.vision_hidden_size)
        qwen.vision_config.patch_size = LOADER_PATCH_SIZE
        model = FutureNavModel.from_qwen_config(qwen, futurenav)
        if settings.spatial_weights is not None:  # e.g. from `fnav-train spatial-weights --size tiny`
            model.vggt.load_weights(settings.spatial_weights)
    else:
        model = FutureNavModel.from_qwen3vl(settings.path, futurenav, spatial_weights=settings.spatial_weights,
                                            dtype=getattr(torch, settings.dtype))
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
        from .run_model import load_checkpoint_weights

        load_checkpoint_weights(model, Path(settings.init_checkpoint))
    return model


def apply_activation_checkpointing(model: nn.Module) -> None:
    """Recompute each decoder layer's activations in the backward pass (non-reentrant)."""
    backbone = model.model
    kwargs = {"use_reentrant": False}
    if hasattr(backbone, "activation_checkpointing_enable"):  # the new name (transformers >= 5.x)
        backbone.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
    else:
        backbone.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)


def decoder_layers(model: nn.Module) -> list[nn.Module]:
    return list(model.model.language_model.layers)


def compile_decoder_layers(model: nn.Module) -> None:
    """``torch.compile`` each language-model decoder layer in place (names and state dict keys
    stay as they are; one layer's graph is reused by all of them)."""
    for layer in decoder_layers(model):
        layer.compile()


def parallelize(model: nn.Module, config: RunConfig, context: DistributedContext) -> nn.Module:
    """Activation checkpointing, compile, then DDP or FSDP (``fully_shard`` per decoder layer, the
    vision tower, then the rest); returns the module to call."""
    if config.train.activation_checkpointing:
        apply_activation_checkpointing(model)
    if config.train.compile:
        compile_decoder_layers(model)
    model.to(context.device)
    if config.distributed.strategy == "fsdp":
        from torch.distributed.device_mesh import init_device_mesh
        from torch.distributed.fsdp import fully_shard

        mesh = init_device_mesh(context.device.type, (context.world_size,))
        for layer in decoder_layers(model):
            fully_shard(layer, mesh=mesh)
        fully_shard(model.model.visual, mesh=mesh)
        # The spatial encoder (called through encode(), not forward) stays in the root group.
        fully_shard(model, mesh=mesh)
        return model
    if context.group and context.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        device_ids = [context.device.index] if context.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=device_ids,
                                       find_unused_parameters=config.distributed.find_unused_parameters)
    return model


# ============================================================================ optimizer
def param_group_of(name: str) -> str | None:
    """The parameter group a (trainable) parameter belongs to, by its name in FutureNavModel."""
    if name.startswith(("model.language_model.", "lm_head.")):
        return "language_model"
    if name.startswith(("model.visual.merger.", "model.visual.deepstack_merger_list.", "merger_vggt.")):
        return "merger"
    if name.startswith("model.visual."):
        return "vision"
    if name.startswith(("forward_head.", "inverse_head.", "gen_head.")):
        return "heads"
    return None


def build_optimizer(model: nn.Module, config: RunConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters in the groups ``language_model``, ``merger``, ``heads``,
    ``vision`` (each split into decayed and, unless ``optim.decay_norms_and_biases``, undecayed 1-D
    parameters). Each group's ``name`` is ``<group>`` or ``<group>.no_decay``."""
    optim = config.optim
    buckets: dict[str, list[nn.Parameter]] = {}
    for name, parameter in model.named_parameters():
        if not parameter.requires_grad:
            continue
        group = param_group_of(name)
        if group is None:
            raise AssertionError(f"trainable parameter {name} belongs to no parameter group")
        if parameter.ndim < 2 and not optim.decay_norms_and_biases:
            group += ".no_decay"
        buckets.setdefault(group, []).append(parameter)
    groups = []
    for group in PARAM_GROUPS:
        settings = getattr(optim.groups, group)
        lr = optim.lr if settings.lr is None else settings.lr
        decay = optim.weight_decay if settings.weight_decay is None else settings.weight_decay
        for name, weight_decay in ((group, decay), (f"{group}.no_decay", 0.0)):
            if buckets.get(name):
                groups.append({"params": buckets[name], "name": name, "lr": lr, "weight_decay": weight_decay})
    # foreach: one kernel per group, not one per tensor (PyTorch picks it by itself on GPUs only;
    # on CPU the per-tensor loop was 15 ms of a 320 ms step on the built-in world).
    return torch.optim.AdamW(groups, lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps,
                             weight_decay=optim.weight_decay, foreach=True)


def lr_factor(step: int, config: RunConfig) -> float:
    """The multiplier of every group's lr for optimizer step ``step`` (0-based): linear warmup
    (1/W .. 1 over W steps, never 0), then cosine to ``min_lr_ratio`` (or constant)."""
    schedule = config.schedule
    if step < schedule.warmup_steps:
        return (step + 1) / schedule.warmup_steps
    if schedule.kind == "constant":
        return 1.0
    progress = min(1.0, (step - schedule.warmup_steps) / max(1, schedule.total_steps - schedule.warmup_steps))
    return schedule.min_lr_ratio + (1 - schedule.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# ============================================================================ data
class ConcatenatedDatasets(torch.utils.data.Dataset):
    """Several :class:`fnav_data.torch.FutureNavDataset` as one index space; a batch is read from
    each dataset its samples are in (one native call each) and joined (text right-padded)."""

    def __init__(self, parts: list, pad_id: int):
        self.parts = parts
        self.pad_id = pad_id
        self.offsets = np.cumsum([0] + [len(part) for part in parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitems__(self, indices):
        owner = np.searchsorted(self.offsets, np.asarray(indices), side="right") - 1
        batches = []
        for part in range(len(self.parts)):
            local = [int(i) - int(self.offsets[part]) for i, o in zip(indices, owner) if o == part]
            if local:
                batches.append(self.parts[part].__getitems__(local))
        return batches[0] if len(batches) == 1 else _join_batches(batches, self.pad_id)


def _join_batches(batches: list[dict], pad_id: int) -> dict:
    from fnav_data.text import IGNORE_INDEX

    width = max(batch["input_ids"].shape[1] for batch in batches)
    fills = {"input_ids": pad_id, "labels": IGNORE_INDEX, "mm_token_type_ids": 0, "attention_mask": 0}
    joined = {}
    for key in batches[0]:
        tensors = [batch[key] for batch in batches]
        if key in fills:
            tensors = [nn.functional.pad(t, (0, width - t.shape[1]), value=fills[key]) for t in tensors]
        elif key == "images_vggt":
            frames = max(t.shape[1] for t in tensors)
            if len({tuple(t.shape[2:]) for t in tensors}) > 1:
                raise ValueError("data.datasets: the datasets' frames give images_vggt of different sizes "
                                 f"({sorted({tuple(t.shape[2:]) for t in tensors})}); one batch needs one size")
            tensors = [nn.functional.pad(t, (0, 0, 0, 0, 0, 0, 0, frames - t.shape[1])) for t in tensors]
        joined[key] = torch.cat(tensors)
    return joined


def _leave_launcher_process_group(worker_id: int) -> None:
    """A DataLoader worker in a process group of its own: torchrun signals a rank's whole group on
    shutdown, and a worker killed by that SIGTERM would fail the step the rank finishes before
    it checkpoints. The rank still stops its workers itself, and they exit when it dies."""
    os.setpgrp()


def training_dataset(config: RunConfig, chat, directory: str, **overrides):
    """The :class:`fnav_data.torch.FutureNavDataset` of one of the run's datasets, made as training
    makes it (the run's features, pixel settings, pixel dtype and prompt); ``overrides`` change
    its other options (evaluation asks for the current frame's targets, say)."""
    from fnav_data.torch import FutureNavDataset

    data = config.data
    options = dict(features=data.features, qwen_source=data.qwen_source, min_pixels=data.min_pixels,
                   max_pixels=data.max_pixels, vggt_width=data.vggt_width, missing_targets=data.missing_targets,
                   dtype=data.pixel_dtype, shared_slots=data.shared_slots)
    return FutureNavDataset(directory, chat, **{**options, **overrides})


class DataStream:
    """Micro-batches for this rank, epoch after epoch, and the position to resume from.

    The position is the sampler's epoch and the samples this rank has trained on in the current
    sampler iteration; :meth:`state` turns it into the sampler's (world-size independent)
    ``state_dict``. Batches the DataLoader prefetched past it are simply read again on resume."""

    def __init__(self, config: RunConfig, chat, context: DistributedContext):
        from fnav_data.sampler import ElasticSampler
        from fnav_data.torch import identity

        data = config.data
        # Joined batches are copies: shared-memory slots would only be claimed and never sent.
        slots = data.shared_slots if len(data.datasets) == 1 else 0
        parts = [training_dataset(config, chat, directory, shared_slots=slots) for directory in data.datasets]
        self.dataset = parts[0] if len(parts) == 1 else ConcatenatedDatasets(parts, chat.pad_id)
        self.sampler = ElasticSampler(len(self.dataset), seed=data.seed, shuffle=data.shuffle,
                                      num_replicas=context.world_size, rank=context.rank,
                                      drop_last=data.drop_last, block_size=data.block_size)
        workers = data.num_workers
        options: dict[str, Any] = {}
        if workers > 0:
            options.update(prefetch_factor=data.prefetch_factor, persistent_workers=True,
                           worker_init_fn=_leave_launcher_process_group)
        # Its own generator: creating an iterator must not draw from the global RNG (exact resume).
        self.loader = torch.utils.data.DataLoader(
            self.dataset, batch_size=data.batch_size, sampler=self.sampler, num_workers=workers,
            collate_fn=identity, pin_memory=context.device.type == "cuda",
            generator=torch.Generator().manual_seed(data.seed), **options)
        self.epoch = 0
        self.consumed = 0  # samples this rank took from the current sampler iteration
        self._iteration_start = 0  # the global position the current sampler iteration started at
        self._iterator = None

    def __len__(self) -> int:
        return len(self.dataset)

    def next_batch(self) -> tuple[dict, list[int]]:
        """The next micro-batch and its dataset indices."""
        for _ in range(3):  # an iteration resumed at its very end is empty: go on to the next epoch
            if self._iterator is None:
                self.sampler.set_epoch(self.epoch)
                self._iteration_start = self.sampler.state_dict(consumed=0)["consumed"]
                self._iterator = iter(self.loader)
            try:
                batch = next(self._iterator)
            except StopIteration:
                self._iterator = None
                self.epoch += 1
                self.consumed = 0
                continue
            size = len(batch["action_labels"])
            indices = self._indices(size)
            self.consumed += size
            return batch, indices
        raise RuntimeError(f"the sampler yields no samples for rank {self.sampler.rank} "
                           f"(dataset of {len(self.dataset)} samples)")

    def _indices(self, size: int) -> list[int]:
        """This rank's dataset indices of the next ``size`` samples (the sampler's rule: rank r of W
        takes global positions start + j*W + r)."""
        world, rank = self.sampler.num_replicas, self.sampler.rank
        first = self._iteration_start + self.consumed * world
        return self.sampler.global_order(first, size * world)[rank::world]

    def state(self) -> dict:
        return {"epoch": self.epoch, "sampler": self.sampler.state_dict(consumed=self.consumed)}

    def load_state(self, state: dict) -> None:
        self.epoch = int(state["epoch"])
        self.sampler.set_epoch(self.epoch)
        self.sampler.load_state_dict(state["sampler"])
        self.consumed = 0
        self._iterator = None


# ============================================================================ logging
class RunLogger:
    """RUN/log.jsonl, TensorBoard under RUN/tb/ and the tqdm bar; rank 0 only."""

    def __init__(self, run_dir: Path, config: RunConfig, context: DistributedContext, start_step: int,
                 resumed: bool):
        self.enabled = context.is_main
        self.log_path = run_dir / "log.jsonl"
        self.writer = None
        self.bar = None
        if not self.enabled:
            return
        _truncate_log(self.log_path, start_step)
        if config.logging.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # A resumed run drops the events a stopped one wrote after its checkpoint.
            self.writer = SummaryWriter(str(run_dir / "tb"), purge_step=start_step + 1 if resumed else None)
        if config.logging.progress_bar:
            from tqdm import tqdm

            self.bar = tqdm(total=config.schedule.total_steps, initial=start_step, unit="step", dynamic_ncols=True,
                            desc="train", file=sys.stderr)

    def step_done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def log(self, record: dict) -> None:
        if not self.enabled:
            return
        with open(self.log_path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
        step = record["step"]
        if self.writer is not None:
            self.writer.add_scalar("loss/total", record["loss"], step)
            for name, value in record["losses"].items():
                self.writer.add_scalar(f"loss/{name}", value, step)
            for name, value in record["weighted_losses"].items():
                self.writer.add_scalar(f"loss_weighted/{name}", value, step)
            for name, value in record["lr"].items():
                self.writer.add_scalar(f"lr/{name}", value, step)
            self.writer.add_scalar("grad_norm", record["grad_norm"], step)
            self.writer.add_scalar("throughput/samples_per_s", record["samples_per_s"], step)
            self.writer.add_scalar("throughput/tokens_per_s", record["tokens_per_s"], step)
            if "mfu" in record:
                self.writer.add_scalar("throughput/mfu", record["mfu"], step)
            for name, value in (record.get("closed_loop") or {}).items():
                if name not in ("split", "episodes"):
                    self.writer.add_scalar(f"closed_loop/{name}", value, step)
        if self.bar is not None:
            postfix = {"loss": f"{record['loss']:.4g}"}
            postfix.update({name: f"{value:.4g}" for name, value in record["losses"].items()})
            postfix.update({"samples/s": f"{record['samples_per_s']:.3g}", "tok/s": f"{record['tokens_per_s']:.3g}"})
            if "mfu" in record:
                postfix["mfu"] = f"{record['mfu']:.1%}"
            self.bar.set_postfix(postfix, refresh=False)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.bar is not None:
            self.bar.close()


def _truncate_log(path: Path, last_step: int) -> None:
    """Drops log lines past ``last_step`` (written after the checkpoint a resume starts from)."""
    if not path.exists():
        return
    kept = [line for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip() and json.loads(line)["step"] <= last_step]
    path.write_text("".join(f"{line}\n" for line in kept), encoding="utf-8")


# ============================================================================ RNG
def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def capture_rng() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def rng_key(rank: int) -> str:
    return f"rng_rank{rank:05d}"


# ============================================================================ the loop
@dataclass
class TrainResult:
    step: int
    stopped_early: bool
    run_dir: Path


class _StopRequest:
    """SIGTERM (a scheduler's preemption notice): finish the step, checkpoint, exit."""

    def __init__(self):
        self.requested = False
        self.previous = None
        if hasattr(signal, "SIGTERM"):
            try:
                self.previous = signal.signal(signal.SIGTERM, self._handle)
            except ValueError:  # not the main thread
                self.previous = None

    def _handle(self, signum, frame) -> None:
        self.requested = True

    def agreed(self, context: DistributedContext) -> bool:
        if not (context.group and context.world_size > 1):
            return self.requested
        flag = torch.tensor([1.0 if self.requested else 0.0], device=context.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)


def _autocast(config: RunConfig, device: torch.device):
    precision = config.train.precision
    if precision == "auto":
        precision = "bf16" if device.type == "cuda" else "fp32"
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _gradient_sync(module: nn.Module, sync: bool):
    """No gradient all-reduce on micro-batches before the last one of a step."""
    if hasattr(module, "no_sync") and not sync:  # DDP
        return module.no_sync()
    if hasattr(module, "set_requires_gradient_sync"):  # FSDP2
        module.set_requires_gradient_sync(sync)
    return contextlib.nullcontext()


def train(config: RunConfig, run_dir: str | Path, *, resume: bool = False,
          until_step: int | None = None) -> TrainResult:
    """Trains to ``schedule.total_steps`` (or ``until_step``), writing the run directory.

    ``resume=True`` continues from the newest usable checkpoint in ``run_dir/checkpoints`` (the
    config should be the run's own config.yaml). Collective: every rank calls it."""
    run_dir = Path(run_dir)
    context = init_distributed(config)
    try:
        return _train(config, run_dir, context, resume=resume, until_step=until_step)
    finally:
        context.close()


def _train(config: RunConfig, run_dir: Path, context: DistributedContext, *, resume: bool,
           until_step: int | None) -> TrainResult:
    if not resume and (run_dir / "config.yaml").exists():  # every rank checks before anyone writes
        raise ConfigError(f"{run_dir}: already holds a run (config.yaml); continue it with "
                          f"`fnav-train resume {run_dir}`, or choose a new --out")
    context.barrier()
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_run_config(config, run_dir / "config.yaml")
        write_run_tokenizer(config, run_dir)
    context.barrier()

    trainer = _Trainer(config, run_dir, context)
    if resume:
        trainer.restore()
    total_steps = config.schedule.total_steps
    last_step = total_steps if until_step is None else min(total_steps, until_step)
    step = trainer.progress["step"]
    if step >= last_step:
        context.print(f"already at step {step} of {total_steps}: nothing to do")
        return TrainResult(step, stopped_early=step < total_steps, run_dir=run_dir)

    logger = RunLogger(run_dir, config, context, step, resumed=resume)
    stop = _StopRequest()
    throughput = _Throughput()
    try:
        while step < last_step:
            result = trainer.optimizer_step()
            step = trainer.progress["step"]
            throughput.add(result.global_samples, result.global_tokens)
            logger.step_done()
            evaluate = config.eval.world is not None and (step % config.eval.every == 0 or step == last_step)
            if step % config.logging.every == 0 or step == last_step or evaluate:
                record = trainer.log_record(result, throughput.rates())
                if evaluate:
                    record["closed_loop"] = trainer.closed_loop(step)
                    throughput.rates()  # the evaluation's time is not training time
                logger.log(record)
            stopping = stop.agreed(context)
            if step % config.checkpoint.every == 0 or step == last_step or stopping:
                trainer.save()
            if stopping:
                context.print(f"stopped by SIGTERM after step {step}; continue with: fnav-train resume {run_dir}")
                break
    finally:
        stop.restore()
        logger.close()
    if step < total_steps:
        context.print(f"stopped at step {step} of {total_steps}; continue with: fnav-train resume {run_dir}")
    else:
        context.print(f"finished: {total_steps} steps; checkpoint {trainer.manager.directory / step_dir_name(step)}")
    return TrainResult(step, stopped_early=step < total_steps, run_dir=run_dir)


@dataclass
class _StepResult:
    """One optimizer step: the loss sums over its micro-batches (this rank), what it read."""

    loss_sums: dict[str, torch.Tensor]
    indices: list[int]
    global_samples: int
    global_tokens: int
    grad_norm: torch.Tensor
    lrs: dict[str, float]


class _Throughput:
    """Samples and tokens per second since the last logged step."""

    def __init__(self):
        self.start, self.samples, self.tokens = time.perf_counter(), 0, 0

    def add(self, samples: int, tokens: int) -> None:
        self.samples += samples
        self.tokens += tokens

    def rates(self) -> tuple[float, float]:
        elapsed = max(time.perf_counter() - self.start, 1e-9)
        rates = (self.samples / elapsed, self.tokens / elapsed)
        self.start, self.samples, self.tokens = time.perf_counter(), 0, 0
        return rates


class _Trainer:
    """The run's parts (data, model, optimizer, schedule, checkpoints) and one optimizer step.

    Everything a step depends on is in ``app_state``, which is what a checkpoint holds."""

    def __init__(self, config: RunConfig, run_dir: Path, context: DistributedContext):
        self.config, self.run_dir, self.context = config, run_dir, context
        chat = build_tokenizer(config, run_dir)
        check_instructions_readable(config, chat, context.print)
        self.stream = DataStream(config, chat, context)
        self.model = build_model(config, chat)
        seed_everything(config.train.seed + context.rank)
        self.module = parallelize(self.model, config, context)
        self.model.train()
        self.optimizer = build_optimizer(self.model, config)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda step: lr_factor(step, config))
        self.trainable = [parameter for parameter in self.model.parameters() if parameter.requires_grad]
        self.progress = {"step": 0, "samples_seen": 0}
        self.app_state = {
            "weights": ModelOptimizerState(self.model, self.optimizer, include_frozen=config.checkpoint.include_frozen),
            "scheduler": ObjectState(self.scheduler.state_dict, self.scheduler.load_state_dict),
            "progress": ObjectState(self._progress_state, self._load_progress),
            rng_key(context.rank): ObjectState(capture_rng, restore_rng),
        }
        self.manager = CheckpointManager(run_dir / "checkpoints", config.checkpoint.keep_last, report=context.print)
        self.peak_tflops = config.logging.peak_tflops
        if self.peak_tflops is None and context.device.type == "cuda":
            self.peak_tflops = peak_tflops(torch.cuda.get_device_name(context.device))
        self.lm_parameters = language_model_parameters(self.model)

    # -- state ----------------------------------------------------------------------------
    def _progress_state(self) -> dict:
        return {**self.progress, "data": self.stream.state()}

    def _load_progress(self, state: dict) -> None:
        self.progress.update(step=int(state["step"]), samples_seen=int(state["samples_seen"]))
        self.stream.load_state(state["data"])

    def save(self) -> None:
        extra = {"world_size": self.context.world_size, "config": run_config_to_dict(self.config)}
        self.manager.save(self.progress["step"], self.app_state, extra)

    def restore(self) -> None:
        """Loads the newest usable checkpoint (reporting what it skipped), if there is one."""
        context = self.context
        loaded = self.manager.load(self.app_state)
        if loaded is None:
            context.print(f"{self.run_dir}: no checkpoint yet; starting from step 0")
            return
        for note in loaded.skipped:
            context.print(note)
        step, saved_world = self.progress["step"], loaded.manifest.get("world_size")
        context.print(f"resuming from {loaded.path} (step {step}, saved by {saved_world} rank(s), "
                      f"now {context.world_size})")
        if rng_key(context.rank) not in _saved_rng_keys(loaded.path):
            seed_everything(self.config.train.seed + context.rank + 1_000_003 * step)
        if isinstance(saved_world, int) and saved_world < context.world_size:
            context.print(f"RNG states: the checkpoint has {saved_world} rank(s)' states; ranks {saved_world} to "
                          f"{context.world_size - 1} start from fresh seeds")
        elif isinstance(saved_world, int) and saved_world > context.world_size:
            context.print(f"RNG states: those of ranks {context.world_size} to {saved_world - 1} are not used")
        _check_same_config(loaded.manifest.get("config"), self.config, context)

    # -- one step -------------------------------------------------------------------------
    def optimizer_step(self) -> _StepResult:
        config, context = self.config, self.context
        accumulation = config.train.grad_accumulation
        sums: dict[str, torch.Tensor] = {}
        indices: list[int] = []
        tokens = 0
        for micro in range(accumulation):
            batch, batch_indices = self.stream.next_batch()
            indices.extend(batch_indices)
            tokens += int(batch["attention_mask"].sum())
            # Float batches are moved; 8-bit ones (data.pixel_dtype uint8) become the float inputs there.
            batch = to_model_inputs(batch, context.device, qwen_source=config.data.qwen_source)
            with _gradient_sync(self.module, micro == accumulation - 1):
                with _autocast(config, context.device):
                    output = self.module(**batch)
                (output.loss / accumulation).backward()
            for name, value in (("total", output.loss), *output.losses.items()):
                sums[name] = sums.get(name, 0.0) + value.detach().float()
        clip = config.optim.grad_clip if config.optim.grad_clip is not None else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.trainable, clip)
        lrs = _group_lrs(self.optimizer)  # the ones this step uses
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        counts = torch.tensor([len(indices), tokens], dtype=torch.float64, device=context.device)
        if context.group and context.world_size > 1:
            dist.all_reduce(counts)
        self.progress["step"] += 1
        self.progress["samples_seen"] += int(counts[0])
        return _StepResult(sums, indices, int(counts[0]), int(counts[1]), grad_norm, lrs)

    def closed_loop(self, step: int) -> dict | None:
        """``eval``'s closed-loop figures of the model as it is at ``step`` (rank 0 evaluates, the
        other ranks wait; None there). Uses no random state, so a resumed run is unchanged."""
        from .checkpointing import step_dir_name
        from .run_model import run_agent
        from .world_eval import evaluate_in_world

        settings, figures = self.config.eval, None
        if self.context.is_main:
            agent, _ = run_agent(self.model, self.config, self.run_dir, device=self.context.device,
                                 max_steps=settings.max_steps)
            out = self.run_dir / "eval" / DURING_TRAINING_DIR / step_dir_name(step)
            with _autocast(self.config, self.context.device):
                result = evaluate_in_world({"model": agent}, settings.world, settings.split, out,
                                           episodes=settings.episodes, max_steps=settings.max_steps, maps=0,
                                           progress=False, parallel=settings.parallel, report=self.context.print)
            self.model.train()
            summary = result["summaries"]["model"]
            figures = {"split": settings.split, "episodes": summary["episodes"],
                       **{key: summary[key] for key in ("success", "spl", "oracle_success", "distance_to_goal")}}
            self.context.print(f"step {step}: closed loop on {summary['episodes']} {settings.split} episodes: "
                               f"SR {summary['success']:.3f}, SPL {summary['spl']:.3f}, "
                               f"NE {summary['distance_to_goal']:.2f} m")
        self.context.barrier()
        return figures

    def log_record(self, result: _StepResult, rates: tuple[float, float]) -> dict:
        """The log line of a step: losses averaged over micro-batches and ranks. Collective."""
        names = list(result.loss_sums)
        stacked = torch.stack([result.loss_sums[name] for name in names]) / self.config.train.grad_accumulation
        losses = dict(zip(names, _all_reduce_mean(stacked, self.context).tolist()))
        objectives = self.config.objectives
        record = {
            "step": self.progress["step"],
            "epoch": self.stream.epoch,
            "samples_seen": self.progress["samples_seen"],
            "loss": losses.pop("total"),
            "losses": losses,
            "weighted_losses": {name: objectives.weight(name) * value for name, value in losses.items()},
            "lr": result.lrs,
            "grad_norm": _as_float(result.grad_norm),
            "samples_per_s": rates[0],
            "tokens_per_s": rates[1],
        }
        if self.peak_tflops is not None:
            record["mfu"] = model_flops_utilisation(rates[1], self.lm_parameters, self.context.world_size,
                                                    self.peak_tflops)
        if self.config.logging.sample_indices:
            record["sample_indices"] = _gather_indices(result.indices, self.context)
        return record


#: Where a run's closed-loop evaluations while training go (``eval.world``).
DURING_TRAINING_DIR = "during_training"


def _group_lrs(optimizer: torch.optim.Optimizer) -> dict[str, float]:
    lrs = {}
    for group in optimizer.param_groups:
        name = group["name"].removesuffix(".no_decay")
        lrs.setdefault(name, float(group["lr"]))
    return lrs


def _as_float(value: torch.Tensor) -> float:
    if hasattr(value, "full_tensor"):  # a DTensor (FSDP)
        value = value.full_tensor()
    return float(value)


def _gather_indices(indices: list[int], context: DistributedContext) -> list[list[int]]:
    if not (context.group and context.world_size > 1):
        return [indices]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, indices)
    return gathered


def _saved_rng_keys(path: Path) -> set[str]:
    return {key for key in saved_keys(path) if key.startswith("rng_rank")}


def _check_same_config(saved: dict | None, config: RunConfig, context: DistributedContext) -> None:
    """Names the settings that differ from the ones the checkpoint was trained with."""
    if saved is None:
        return
    current = run_config_to_dict(config)
    differences = []

    def walk(a: Any, b: Any, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                walk(a.get(name), b.get(name), f"{key}.{name}" if key else name)
        elif a != b:
            differences.append(f"{key}: {a!r} -> {b!r}")

    walk(saved, current, "")
    if differences:
        context.print("the config differs from the one the checkpoint was trained with: " + "; ".join(differences))
