"""The optimiser of a run: AdamW over the parameter groups ``language_model``, ``merger``,
``heads`` and ``vision`` (each with its own lr and weight decay), and the warmup + cosine
schedule."""

from __future__ import annotations

import math

import torch
from torch import nn

from fnav_train.model.parameters import PARAM_GROUPS, param_group_of
from fnav_train.run.schema import RunConfig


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
    # On GPUs the fused kernel: foreach (PyTorch's GPU default) makes a sqrt(v) copy of every trained
    # tensor at once, 4 bytes a parameter (15.8 GiB for the 4B recipe) that fused AdamW never holds.
    # On CPU foreach: one kernel per group, not one per tensor (the per-tensor loop was 15 ms of a
    # 320 ms step on the built-in world).
    on_gpu = any(p.is_cuda for group in groups for p in group["params"])
    implementation = {"fused": True} if on_gpu else {"foreach": True}
    return torch.optim.AdamW(groups, lr=optim.lr, betas=tuple(optim.betas), eps=optim.eps,
                             weight_decay=optim.weight_decay, **implementation)


def build_schedule(optimizer: torch.optim.Optimizer, config: RunConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """The warmup + cosine schedule of :func:`lr_factor` over ``optimizer``'s groups."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, config))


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


def group_lrs(optimizer: torch.optim.Optimizer) -> dict[str, float]:
    lrs = {}
    for group in optimizer.param_groups:
        name = group["name"].removesuffix(".no_decay")
        lrs.setdefault(name, float(group["lr"]))
    return lrs
