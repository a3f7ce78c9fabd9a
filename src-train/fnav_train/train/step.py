"""One optimizer step: ``train.grad_accumulation`` micro-batches of this rank's data stream
(gradients synchronised on the last one only), the global gradient norm clipped, AdamW and the
schedule stepped, the progress counted over all ranks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from fnav_train.run.schema import RunConfig
from fnav_train.train.distributed import DistributedContext
from fnav_train.train.optim import group_lrs
from fnav_train.train.parallel import gradient_sync
from fnav_train.train.state import TrainingState


@dataclass
class StepResult:
    """One optimizer step: the loss sums over its micro-batches (this rank), what it read."""

    loss_sums: dict[str, torch.Tensor]
    indices: list[int]
    global_samples: int
    global_tokens: int
    grad_norm: torch.Tensor
    lrs: dict[str, float]


def optimizer_step(state: TrainingState, module: nn.Module, config: RunConfig, context: DistributedContext,
                   precision) -> StepResult:
    """Trains ``module`` (the parallelised model of ``state``) on the next micro-batches; the
    forward passes run under ``precision`` (:func:`fnav_train.run.model.autocast`)."""
    accumulation = config.train.grad_accumulation
    sums: dict[str, torch.Tensor] = {}
    indices: list[int] = []
    tokens = 0
    for micro in range(accumulation):
        batch, batch_indices = state.stream.next_batch()
        indices.extend(batch_indices)
        tokens += int(batch["attention_mask"].sum())
        batch = state.stream.to_model_inputs(batch, context.device)
        with gradient_sync(module, micro == accumulation - 1):
            with precision:
                output = module(**batch)
            (output.loss / accumulation).backward()
        for name, value in (("total", output.loss), *output.losses.items()):
            sums[name] = sums.get(name, 0.0) + value.detach().float()
    clip = config.optim.grad_clip if config.optim.grad_clip is not None else math.inf
    grad_norm = torch.nn.utils.clip_grad_norm_(state.trainable, clip)
    lrs = group_lrs(state.optimizer)  # the ones this step uses
    state.optimizer.step()
    state.scheduler.step()
    state.optimizer.zero_grad(set_to_none=True)
    counts = torch.tensor([len(indices), tokens], dtype=torch.float64, device=context.device)
    if context.several_ranks:
        dist.all_reduce(counts)
    state.progress["step"] += 1
    state.progress["samples_seen"] += int(counts[0])
    return StepResult(sums, indices, int(counts[0]), int(counts[1]), grad_norm, lrs)
