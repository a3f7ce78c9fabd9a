"""This process's place in a training job: joining the ``torchrun`` job (or running alone), and
the model made ready for it (activation checkpointing, ``torch.compile``, DDP or FSDP)."""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from fnav_train.run.config import ConfigError, RunConfig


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


def all_reduce_mean(values: torch.Tensor, context: DistributedContext) -> torch.Tensor:
    if context.group and context.world_size > 1:
        dist.all_reduce(values)
        values = values / context.world_size
    return values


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


def gradient_sync(module: nn.Module, sync: bool):
    """No gradient all-reduce on micro-batches before the last one of a step."""
    if hasattr(module, "no_sync") and not sync:  # DDP
        return module.no_sync()
    if hasattr(module, "set_requires_gradient_sync"):  # FSDP2
        module.set_requires_gradient_sync(sync)
    return contextlib.nullcontext()


def gather_indices(indices: list[int], context: DistributedContext) -> list[list[int]]:
    if not (context.group and context.world_size > 1):
        return [indices]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, indices)
    return gathered
