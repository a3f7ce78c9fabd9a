"""The model made ready for the job: activation checkpointing, ``torch.compile`` of the decoder
layers, then DDP or FSDP; and the gradient synchronisation that accumulation skips."""

from __future__ import annotations

import contextlib

from torch import nn

from fnav_train.run.config import RunConfig
from fnav_train.train.distributed import DistributedContext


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
    if context.several_ranks:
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
