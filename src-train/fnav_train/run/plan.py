"""What a recipe needs before any GPU is rented: parameters by group, memory per rank, the largest
micro-batch that fits, and the FLOPs of an optimizer step (``fnav-train plan``).

The model is built on PyTorch's ``meta`` device (shapes, no memory), from the checkpoint's own
``config.json`` at ``model.path`` when it is there, else from the built-in Qwen3-VL-4B/8B shapes
that the path's name asks for (:mod:`fnav_train.model.presets`), so the parameter counts are the
model's real ``numel()``s. The rest is arithmetic on those shapes, with these rules:

* Bytes per parameter: the backbone, the VGGT merger and the heads in ``model.dtype`` (float32
  master weights, the default), the spatial encoder in float32 (as :meth:`FutureNavModel.hold_weights_in`
  keeps them). Gradients and AdamW's two moments take the trainable parameters' dtype (PyTorch's
  AdamW keeps its state in the parameter's dtype).
* The compute dtype is ``train.precision``'s (``auto``: bfloat16, the plan being for GPUs).
  Autocast keeps a compute-dtype copy of each float32 trainable weight it casts, from its first use
  in the forward pass to the backward pass: every trainable weight under ``ddp``, the root group's
  under ``fsdp`` (its decoder layers are gathered in the compute dtype already).
* ``ddp``: every rank holds all weights, gradients, DDP's reduction buckets (another copy of the
  gradients) and the optimizer state. ``fsdp`` (``fully_shard`` per decoder layer, the vision
  tower and the rest; :mod:`fnav_train.train.parallel`): each rank holds a 1/N shard of all of
  them, plus two decoder layers gathered whole in the compute dtype (the one computing and the one
  prefetched) and, on several ranks, the root group gathered whole in float32 (embeddings, LM head,
  merger, heads, the spatial encoder) with its unsharded gradients.
* Activations kept for the backward pass, per sample of ``L`` tokens (``L`` = the images' tokens
  at the recipe's history, pixel limits and frame size, plus ``text_tokens``): per decoder layer
  and token, the inputs of its norms, projections, attention and SwiGLU (:func:`layer_activation_bytes`,
  checked against a tiny model's saved tensors by ``tests/train/test_plan.py``), in the compute
  dtype; under ``ddp`` autocast over float32 weights keeps the residual stream, the norms' outputs
  and the rotated queries and keys in float32. With activation
  checkpointing only each layer's input is kept, and one layer's activations exist at a time in
  the backward pass. The frozen vision tower and spatial encoder keep nothing for backward; the
  trainable merger keeps its input.
* FLOPs: ``6 N`` per token for the decoder stack's ``N`` parameters (``8 N`` with activation
  checkpointing, which runs the forward again), attention's ``12 · layers · L^2 · heads ·
  head_dim`` per sample (``16`` with checkpointing), and ``2 N`` per token for the frozen vision
  tower and spatial encoder forward passes (:func:`decoder_flops`, checked against PyTorch's
  FLOP counter on a tiny model).
* The largest micro-batch leaves ``reserve`` (default 10%) of the card for the CUDA context,
  the allocator's fragmentation and communication buffers.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from fnav_data._core import DEFAULT_MAX_HISTORY

from fnav_train.run.schema import ConfigError, RunConfig

#: Frame size (width, height) the activations are planned for: VLN-CE's R2R/RxR renders.
DEFAULT_FRAME = (640, 480)
#: Text tokens of one sample besides the images: the released prompt and a long R2R instruction.
DEFAULT_TEXT_TOKENS = 200
#: The share of the card kept free when sizing the micro-batch.
DEFAULT_RESERVE = 0.10
GIB = 1024**3


@dataclass
class ParameterGroup:
    name: str
    trainable: bool
    parameters: int
    bytes: int


@dataclass
class RunPlan:
    """The figures ``fnav-train plan`` prints (bytes per rank unless said otherwise)."""

    shapes: str  # where the model's shapes came from
    gpus: int
    gpu_memory: int
    strategy: str
    groups: list[ParameterGroup]
    weights: int
    gradients: int
    optimizer: int
    gathered_layers: int  # fsdp: the decoder layers gathered whole (and the root group, on several ranks)
    autocast_copies: int  # compute-dtype copies of float32 trainable weights that autocast keeps
    sequence_tokens: int
    image_tokens: int
    activations_per_sample: int
    micro_batch: int
    largest_micro_batch: int
    flops_per_sample: float
    samples_per_step: int
    notes: list[str] = field(default_factory=list)

    @property
    def static(self) -> int:
        return self.weights + self.gradients + self.optimizer + self.gathered_layers + self.autocast_copies

    @property
    def at_micro_batch(self) -> int:
        return self.static + self.micro_batch * self.activations_per_sample

    @property
    def flops_per_step(self) -> float:
        return self.flops_per_sample * self.samples_per_step


def qwen_shapes(config: RunConfig, model_config: str | Path | None = None):
    """The Qwen3-VL config to plan for and where it came from: ``model_config`` (a
    ``config.json``), else ``model.path``'s ``config.json``, else the built-in shapes of the size
    the path names (4B or 8B); a tiny model's from its recipe (with the prompt-only vocabulary)."""
    from transformers import Qwen3VLConfig

    from fnav_train.model import presets

    if config.model.kind == "tiny":
        from fnav_train.model.tiny import tiny_qwen3vl_config, tiny_vocabulary
        from fnav_train.model.word_tokenizer import build_word_tokenizer
        from fnav_data import _core

        tiny = config.model.tiny
        qwen = tiny_qwen3vl_config(tiny.hidden_size, tiny.layers, tiny.vision_depth,
                                   vocabulary=tiny_vocabulary(build_word_tokenizer()),
                                   vision_hidden=tiny.vision_hidden_size)
        qwen.vision_config.patch_size = _core.PATCH_SIZE
        return qwen, "the recipe's tiny model (vocabulary: the prompt's words; a run adds its datasets')"
    candidates = [Path(model_config)] if model_config is not None else []
    if config.model.path is not None:
        candidates.append(Path(config.model.path) / "config.json")
    for candidate in candidates:
        if candidate.is_file():
            return Qwen3VLConfig.from_json_file(str(candidate)), str(candidate)
    if model_config is not None:
        raise ConfigError(f"--model-config: {model_config} is not a file")
    name = str(config.model.path or "")
    for size, make in (("8b", presets.qwen3vl_8b_config), ("4b", presets.qwen3vl_4b_config)):
        if re.search(rf"(?<![0-9.]){size}\b", name.lower()):
            return make(), f"the built-in Qwen3-VL-{size.upper()} shapes (no config.json at {name})"
    raise ConfigError(f"model.path: no config.json at {name!r} and its name says neither 4B nor 8B; "
                      "pass --model-config CONFIG.json")


def meta_model(config: RunConfig, qwen):
    """The run's FutureNav model on the meta device (no memory), its trainable policy applied."""
    import torch

    from fnav_train.model.futurenav import FutureNavModel
    from fnav_train.run.facts import futurenav_config

    with torch.device("meta"):
        model = FutureNavModel.from_qwen_config(qwen, futurenav_config(config))
    model.apply_trainable_policy()
    return model


def parameter_groups(model, weight_bytes: int) -> list[ParameterGroup]:
    """Trainable parameters by optimizer group, frozen ones by part, each tied tensor once."""
    from fnav_train.model.parameters import PARAM_GROUPS, param_group_of

    counts: dict[tuple[str, bool], list[int]] = {}
    for name, parameter in model.named_parameters():  # tied weights are listed once
        if parameter.requires_grad:
            group = param_group_of(name)
        elif name.startswith("vggt."):
            group = "spatial encoder"
        elif name.startswith("model.visual."):
            group = "vision tower"
        else:
            group = name.split(".")[0]
        size = 4 if name.startswith("vggt.") else weight_bytes
        entry = counts.setdefault((group, parameter.requires_grad), [0, 0])
        entry[0] += parameter.numel()
        entry[1] += parameter.numel() * size
    order = {name: k for k, name in enumerate(PARAM_GROUPS)}
    keys = sorted(counts, key=lambda key: (not key[1], order.get(key[0], len(order)), key[0]))
    return [ParameterGroup(name, trainable, *counts[(name, trainable)]) for name, trainable in keys]


def layer_activation_bytes(text_config, tokens: int, element_bytes: int, float32_weights: bool = False) -> int:
    """Bytes one Qwen3 decoder layer keeps for its backward pass over ``tokens`` tokens: in the
    compute dtype, the q/k/v and MLP projections' inputs, the rotated q and k and v that attention
    saves with its output, the output projection's input, SwiGLU's gate and up outputs, activation
    and product, and the four RMSNorms' outputs; in float32 (the norms upcast), each norm's input
    and inverse norm, and attention's log-sum-exp. ``float32_weights``: autocast over float32
    weights, where the norms' outputs (their float32 weight times the normalised input) and the
    queries and keys rotated from them stay float32 (the projections save their own casts)."""
    h, i = text_config.hidden_size, text_config.intermediate_size
    heads, kv_heads = text_config.num_attention_heads, text_config.num_key_value_heads
    d = getattr(text_config, "head_dim", None) or h // heads
    q, kv = heads * d, kv_heads * d
    in_dtype = 4 * h + 4 * q + 3 * kv + 4 * i
    in_float32 = 2 * (h + 1) + q + heads + kv + kv_heads + heads
    promoted = (2 * h + 2 * q + 2 * kv) if float32_weights else 0
    return tokens * (in_dtype * element_bytes + in_float32 * 4 + promoted * (4 - element_bytes))


def language_model_activation_bytes(text_config, tokens: int, element_bytes: int, checkpointing: bool,
                                    float32_weights: bool = False) -> int:
    """What the decoder stack keeps for backward over ``tokens`` tokens, at the backward pass's
    peak: every layer's activations, or with checkpointing every layer's input plus one layer's;
    and the final norm's. ``float32_weights``: autocast over float32 weights (see
    :func:`layer_activation_bytes`; the residual stream between layers is float32 then)."""
    h = text_config.hidden_size
    layers = text_config.num_hidden_layers
    one_layer = layer_activation_bytes(text_config, tokens, element_bytes, float32_weights)
    stream = 4 if float32_weights else element_bytes
    final_norm = tokens * ((h + 1) * 4 + h * stream)
    if checkpointing:
        return layers * tokens * h * stream + one_layer + final_norm
    return layers * one_layer + final_norm


def image_tokens(config: RunConfig, qwen, frame: tuple[int, int]) -> tuple[int, int]:
    """(merged tokens per image, patches per image) of a ``frame`` (width, height) under the
    recipe's pixel limits."""
    from fnav_data.pixels import smart_resize

    vision = qwen.vision_config
    factor = vision.patch_size * vision.spatial_merge_size
    width, height = frame
    resized_h, resized_w = smart_resize(height, width, factor, config.data.min_pixels, config.data.max_pixels)
    patches = (resized_h // vision.patch_size) * (resized_w // vision.patch_size)
    return patches // vision.spatial_merge_size**2, patches


def attention_flops(text_config, tokens: int) -> float:
    """Forward FLOPs of the decoder stack's attention scores and weighted sums (causal masking not
    subtracted), over one sequence of ``tokens``."""
    d = getattr(text_config, "head_dim", None) or text_config.hidden_size // text_config.num_attention_heads
    return 4.0 * text_config.num_hidden_layers * tokens**2 * text_config.num_attention_heads * d


def decoder_flops(model, text_config, tokens: int, checkpointing: bool) -> float:
    """FLOPs of one sample's forward and backward through the decoder stack: ``6 N`` per token
    for its ``N`` parameters (``4 N`` when frozen: no weight gradients) plus attention, a third
    more with activation checkpointing (the forward runs again). The LM head runs on the answer's
    few tokens only and is left out."""
    layers = model.model.language_model.layers
    parameters = sum(p.numel() for p in layers.parameters())
    trainable = any(p.requires_grad for p in layers.parameters())
    forward = 2.0 * parameters * tokens + attention_flops(text_config, tokens)
    backward = forward * (2.0 if trainable else 1.0)
    return forward + backward + (forward if checkpointing else 0.0)


def plan_run(config: RunConfig, *, gpus: int = 1, gpu_memory_gib: float = 80.0,
             frame: tuple[int, int] = DEFAULT_FRAME, text_tokens: int = DEFAULT_TEXT_TOKENS,
             model_config: str | Path | None = None, reserve: float = DEFAULT_RESERVE) -> RunPlan:
    """The plan of ``config`` on ``gpus`` cards of ``gpu_memory_gib`` each (see the module doc)."""
    if gpus < 1:
        raise ConfigError(f"--gpus must be at least 1, got {gpus}")
    if gpu_memory_gib <= 0:
        raise ConfigError(f"--gpu-memory must be positive, got {gpu_memory_gib}")
    qwen, shapes = qwen_shapes(config, model_config)
    model = meta_model(config, qwen)
    element = 4 if config.model.dtype == "float32" else 2
    import torch

    from fnav_train.run.model import compute_dtype

    # The plan is for GPUs: train.precision as it resolves on one (auto: bfloat16).
    lower = compute_dtype(config, torch.device("cuda"))
    compute = lower.itemsize if lower is not None else element
    groups = parameter_groups(model, element)
    trainable_bytes = sum(g.bytes for g in groups if g.trainable)
    all_bytes = sum(g.bytes for g in groups)
    strategy = config.distributed.strategy
    shards = gpus if strategy == "fsdp" else 1
    text = qwen.text_config
    weights = math.ceil(all_bytes / shards)
    gradients = math.ceil(trainable_bytes / shards) * (2 if strategy == "ddp" and gpus > 1 else 1)
    optimizer = math.ceil(2 * trainable_bytes / shards)
    gathered, autocast_copies = _gathered_and_autocast_bytes(model, strategy, gpus, element, compute)

    per_image, patches = image_tokens(config, qwen, frame)
    history = DEFAULT_MAX_HISTORY if config.data.max_history is None else config.data.max_history
    images = history + 1
    sequence = images * (per_image + 2) + text_tokens
    checkpointing = config.train.activation_checkpointing
    # Under fsdp the gathered layers compute wholly in the compute dtype (their inputs are cast too).
    autocast_over_float32 = strategy == "ddp" and compute < element
    activations = language_model_activation_bytes(text, sequence, compute, checkpointing, autocast_over_float32)
    merger_input = images * patches * qwen.vision_config.hidden_size * compute
    activations += merger_input

    vision_parameters = sum(g.parameters for g in groups if g.name == "vision tower")
    spatial_parameters = sum(g.parameters for g in groups if g.name == "spatial encoder")
    flops = (decoder_flops(model, text, sequence, checkpointing)
             + 2.0 * vision_parameters * images * patches
             + 2.0 * spatial_parameters * images * _vggt_tokens(config, model, frame))
    memory = int(gpu_memory_gib * GIB)
    static = weights + gradients + optimizer + gathered + autocast_copies
    room = memory * (1 - reserve) - static
    largest = max(0, int(room // activations)) if activations else 0
    notes = [] if config.data.max_history is not None else [
        f"data.max_history is unset (the datasets' own): planned at {history}, the default build's"]
    notes += [f"sequence: {images} images x ({per_image} tokens + 2 markers) at {frame[0]}x{frame[1]} + "
             f"{text_tokens} text tokens"]
    if largest < config.data.batch_size:
        notes.append(f"data.batch_size {config.data.batch_size} does not fit: lower it (and raise "
                     f"train.grad_accumulation), switch distributed.strategy to fsdp, or turn on "
                     f"train.activation_checkpointing")
    return RunPlan(shapes=shapes, gpus=gpus, gpu_memory=memory, strategy=strategy, groups=groups,
                   weights=weights, gradients=gradients, optimizer=optimizer, gathered_layers=gathered,
                   autocast_copies=autocast_copies,
                   sequence_tokens=sequence, image_tokens=images * per_image, activations_per_sample=activations,
                   micro_batch=config.data.batch_size, largest_micro_batch=largest, flops_per_sample=flops,
                   samples_per_step=config.data.batch_size * config.train.grad_accumulation * gpus, notes=notes)


def _gathered_and_autocast_bytes(model, strategy: str, gpus: int, element: int, compute: int) -> tuple[int, int]:
    """(bytes fsdp gathers whole on a rank, bytes of autocast's compute-dtype weight copies): see
    the module doc. Tied weights count once."""
    parameters = {id(p): (name, p) for name, p in model.named_parameters()}.values()
    sharded_apart = ("model.language_model.layers.", "model.visual.")
    root = [(name, p) for name, p in parameters if not name.startswith(sharded_apart)]
    trainable_root = sum(p.numel() for _, p in root if p.requires_grad)
    trainable = sum(p.numel() for _, p in parameters if p.requires_grad)
    casts = compute < element
    if strategy == "ddp":
        return 0, trainable * compute if casts else 0
    layer = sum(p.numel() for p in model.model.language_model.layers[0].parameters())
    gathered = 2 * layer * compute if (casts or gpus > 1) else 0
    if gpus > 1:  # the root group's weights, and its gradients before they are reduce-scattered
        gathered += sum(p.numel() * (4 if name.startswith("vggt.") else element) for name, p in root)
        gathered += trainable_root * element
    return gathered, trainable_root * compute if casts else 0


def _vggt_tokens(config: RunConfig, model, frame: tuple[int, int]) -> int:
    """Patch tokens the spatial encoder sees per frame (its resized, cropped frame)."""
    from fnav_data.pixels import vggt_geometry

    patch = model.vggt.config.patch_size
    _, width, _, height = vggt_geometry(frame[1], frame[0], config.data.vggt_width)
    return (height // patch) * (width // patch)


def _bytes(n: float) -> str:
    return f"{n / GIB:.2f} GiB" if n >= GIB else f"{n / 1024**2:.1f} MiB"


def _count(n: float) -> str:
    return f"{n / 1e9:.3f} B" if n >= 1e9 else f"{n / 1e6:.2f} M"


def _flops(n: float) -> str:
    return f"{n / 1e15:,.2f} PFLOP" if n >= 1e15 else f"{n / 1e12:,.3f} TFLOP" if n >= 1e12 else f"{n / 1e9:,.2f} GFLOP"


def format_plan(plan: RunPlan, peak_tflops: float | None = None, utilisation: float = 0.4) -> str:
    """The plan as the tables ``fnav-train plan`` prints."""
    lines = [f"model shapes: {plan.shapes}", "",
             "| parameters | group | count | bytes |", "|---|---|---:|---:|"]
    for group in plan.groups:
        lines.append(f"| {'trainable' if group.trainable else 'frozen'} | {group.name} | "
                     f"{_count(group.parameters)} | {_bytes(group.bytes)} |")
    trainable = sum(g.parameters for g in plan.groups if g.trainable)
    frozen = sum(g.parameters for g in plan.groups if not g.trainable)
    lines += [f"| all | trainable {_count(trainable)}, frozen {_count(frozen)} | {_count(trainable + frozen)} | "
              f"{_bytes(sum(g.bytes for g in plan.groups))} |", ""]
    lines += [f"memory per rank ({plan.strategy}, {plan.gpus} GPU{'s' if plan.gpus > 1 else ''} of "
              f"{_bytes(plan.gpu_memory)}):", "", "| what | bytes |", "|---|---:|",
              f"| weights | {_bytes(plan.weights)} |", f"| gradients | {_bytes(plan.gradients)} |",
              f"| optimizer (AdamW, 2 moments) | {_bytes(plan.optimizer)} |"]
    if plan.gathered_layers:
        root = ", the root group" if plan.gpus > 1 else ""
        lines.append(f"| fsdp: 2 decoder layers{root} gathered | {_bytes(plan.gathered_layers)} |")
    if plan.autocast_copies:
        lines.append(f"| autocast's copies of float32 trainable weights | {_bytes(plan.autocast_copies)} |")
    lines += [f"| activations per sample ({plan.sequence_tokens} tokens) | {_bytes(plan.activations_per_sample)} |",
              f"| total at data.batch_size {plan.micro_batch} | {_bytes(plan.at_micro_batch)} |",
              f"| largest micro-batch that fits | {plan.largest_micro_batch} |", ""]
    lines.append(f"FLOPs: {_flops(plan.flops_per_sample)} per sample, {_flops(plan.flops_per_step)} per optimizer "
                 f"step ({plan.samples_per_step} samples)")
    if peak_tflops:
        seconds = plan.flops_per_step / (plan.gpus * peak_tflops * 1e12 * utilisation)
        lines.append(f"  about {seconds:,.1f} s per step at {utilisation:.0%} of {peak_tflops:g} TFLOP/s per GPU")
    lines += [f"note: {note}" for note in plan.notes]
    return "\n".join(lines)


__all__ = ["DEFAULT_FRAME", "DEFAULT_RESERVE", "DEFAULT_TEXT_TOKENS", "ParameterGroup", "RunPlan", "decoder_flops",
           "format_plan",
           "image_tokens", "language_model_activation_bytes", "layer_activation_bytes", "meta_model",
           "parameter_groups", "plan_run", "qwen_shapes"]
