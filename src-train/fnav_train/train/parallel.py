"""The model made ready for the job: activation checkpointing, ``torch.compile`` of the decoder
layers, then DDP or FSDP; and the gradient synchronisation that accumulation skips.

Precision as the release trains (DeepSpeed ZeRO-2, bf16): the weights the optimizer updates stay
in ``model.dtype`` (float32 master weights) and the passes compute in ``train.precision``'s dtype.
Under ``ddp`` that is autocast alone. Under ``fsdp`` the decoder layers and the vision tower are
also gathered in the compute dtype (FSDP2's mixed-precision policy: the float32 shards are cast
once per gather, half the communication and the gathered memory), their gradients reduced in
float32; the root group (embeddings, LM head, merger, heads and the frozen spatial encoder) is
gathered in float32, so the spatial encoder keeps float32 weights under autocast as released.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from fnav_train.run.schema import RunConfig
from fnav_train.run.model import compute_dtype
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
        from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

        mesh = init_device_mesh(context.device.type, (context.world_size,))
        gathered = MixedPrecisionPolicy(param_dtype=compute_dtype(config, context.device), reduce_dtype=torch.float32)
        for layer in decoder_layers(model):
            fully_shard(layer, mesh=mesh, mp_policy=gathered)
        fully_shard(model.model.visual, mesh=mesh, mp_policy=gathered)
        # The spatial encoder (called through encode(), not forward) stays in the root group.
        fully_shard(model, mesh=mesh, mp_policy=MixedPrecisionPolicy(reduce_dtype=torch.float32))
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
