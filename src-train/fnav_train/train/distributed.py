"""This process's place in a training job: joining the ``torchrun`` job (or running alone), and
the ranks' agreement to stop early (a scheduler's SIGTERM). The model made ready for the job
(checkpointing, compile, DDP or FSDP) is :mod:`fnav_train.train.parallel`'s."""

from __future__ import annotations

import os
import signal
import sys
from dataclasses import dataclass
from datetime import timedelta
import torch
import torch.distributed as dist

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

    @property
    def several_ranks(self) -> bool:
        """A process group with other ranks in it: collectives have something to exchange."""
        return self.group and self.world_size > 1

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


class StopRequest:
    """SIGTERM (a scheduler's preemption notice): finish the step, checkpoint, exit. Installed
    while the loop runs (``with StopRequest() as stop``; leaving it puts the previous handler
    back)."""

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
        """Whether any rank was asked to stop (collective: every rank calls it each step)."""
        if not context.several_ranks:
            return self.requested
        flag = torch.tensor([1.0 if self.requested else 0.0], device=context.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def restore(self) -> None:
        if self.previous is not None:
            signal.signal(signal.SIGTERM, self.previous)

    def __enter__(self) -> StopRequest:
        return self

    def __exit__(self, *exc) -> None:
        self.restore()
