"""The run configuration's schema: one typed tree of dataclasses, a default for every field, and
the checks that types cannot make.

Sections: ``model``, ``objectives`` (:class:`fnav_train.model.config.ObjectiveConfig`), ``data``,
``optim``, ``schedule``, ``train``, ``distributed``, ``logging``, ``checkpoint``, ``eval``. Every field has a
default, so a recipe only names what it changes; each section's dataclass keeps its meaning beside
its fields. :func:`check_run_config` checks ranges and combinations, each problem as ``(key,
message)``; reading the tree from YAML and ``--set`` is :mod:`.loading`'s job, what it points to on
disk :mod:`.paths`'.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from fnav_data._core import DEFAULT_PROMPT, DEFAULT_QWEN_SOURCE, VGGT_WIDTH
from fnav_data.pixels import QWEN3_VL_MAX_PIXELS, QWEN3_VL_MIN_PIXELS
from fnav_data.text import DEFAULT_SYSTEM_PROMPT, STEP_FIELD
from fnav_data.world.generate import TUNING_SPLIT

from fnav_train.errors import FnavTrainError
from fnav_train.model.config import FUSION_MODES, REFERENCE_FRAMES, SPATIAL_CONTEXTS, TARGET_NORMS, ObjectiveConfig

__all__ = [
    "TINY_TOKENIZER",
    "CheckpointConfig",
    "ConfigError",
    "DataConfig",
    "DistributedConfig",
    "EvalConfig",
    "LoggingConfig",
    "ModelConfig",
    "OptimConfig",
    "ParamGroupConfig",
    "ParamGroupsConfig",
    "RunConfig",
    "ScheduleConfig",
    "TinyModelConfig",
    "TrainConfig",
    "check_run_config",
    "problems_message",
]

#: ``data.tokenizer`` value of the tiny model's own tokenizer: a word-level vocabulary of the run's
#: datasets' instructions, made when the run starts and kept as ``RUN/tokenizer.json``.
TINY_TOKENIZER = "tiny"


class ConfigError(FnavTrainError, ValueError):
    """A run configuration that cannot be used; the message names the source and the key."""


def _choices(*values: str) -> dict:
    return {"choices": tuple(values)}


# --------------------------------------------------------------------------------- the tree
@dataclass
class TinyModelConfig:
    """Sizes of the random tiny Qwen3-VL (``model.kind: tiny``): tests and smoke runs only."""

    hidden_size: int = 64
    layers: int = 2
    vision_depth: int = 1
    vision_hidden_size: int = 32


@dataclass
class ModelConfig:
    """What to train. ``kind: qwen3vl`` starts from a local Qwen3-VL checkpoint (``path``) and the
    local VGGT-1B weights (``spatial_weights``); ``kind: tiny`` is a random tiny model (tests, the
    built-in world), whose spatial encoder loads ``spatial_weights`` when given (a file from
    ``fnav-train spatial-weights --size tiny``, the same the feature cache was encoded with).
    The remaining fields are :class:`fnav_train.FutureNavConfig`'s (see its docstring)."""

    kind: str = field(default="qwen3vl", metadata=_choices("qwen3vl", "tiny"))
    path: str | None = None
    spatial_weights: str | None = None
    #: The dtype the backbone, merger and heads are held and updated in (any kind; the spatial
    #: encoder stays float32). float32: master weights, as the release's DeepSpeed ZeRO-2 optimizer
    #: keeps them; ``train.precision: bf16`` then computes in bfloat16 (autocast, and FSDP's
    #: mixed-precision policy). bfloat16 halves weights, gradients and AdamW's moments but loses
    #: every update below bfloat16's spacing (2e-5 on a weight near 0.02, whose spacing is 1.2e-4).
    dtype: str = field(default="float32", metadata=_choices("bfloat16", "float32"))
    #: Seed of every random initialisation (merger_vggt, heads; the whole tiny model): the same on
    #: every rank, so all ranks start from the same weights.
    init_seed: int = 0
    #: A checkpoint of an earlier run of this model (``RUN/checkpoints/step-NNNNNNN``): the model
    #: starts from its weights (not its optimizer or data position), e.g. a DAgger round's run from
    #: the round before.
    init_checkpoint: str | None = None
    fusion_alpha: float = 0.2
    fusion_mode: str = field(default="per_frame", metadata=_choices(*FUSION_MODES))
    reference_frame: str = field(default="last", metadata=_choices(*REFERENCE_FRAMES))
    spatial_context: str = field(default="stream", metadata=_choices(*SPATIAL_CONTEXTS))
    target_norm: str = field(default="none", metadata=_choices(*TARGET_NORMS))
    train_visual_merger: bool = True
    train_deepstack_mergers: bool = True
    train_vision_tower: bool = False
    merger_hidden_dim: int = 4096
    tiny: TinyModelConfig = field(default_factory=TinyModelConfig)


@dataclass
class DataConfig:
    """The training data: datasets made by ``fnav-data build-shards`` and how they are loaded.

    Several ``datasets`` are concatenated (one sampler over all their samples). ``features`` names
    the feature cache (``features/<name>``) holding next-frame targets, in every dataset; null
    trains without targets (forward/gen losses masked). ``tokenizer``: a ``tokenizer.json``; null
    means ``<model.path>/tokenizer.json``; ``tiny`` is the tiny model's built-in tokenizer.
    ``batch_size`` is per rank and micro-batch (global batch = batch_size x world size x
    train.grad_accumulation). ``max_history``, when set, must equal what the datasets were built
    with (a build option: ``fnav-data build-shards --max-history``). With ``target_norm`` other than
    ``none`` the statistics come from the first dataset's cache. ``pixel_dtype``: what the loader's
    workers hand over: float32 / bfloat16 image tensors, or the decoded ``uint8`` frames (a twelfth
    of float32's bytes in shared memory, and only the decode on the workers' CPUs) that
    ``fnav_data.loader.to_model_inputs`` turns into the same float32 tensors on the training device."""

    datasets: list[str] = field(default_factory=list)
    features: str | None = None
    tokenizer: str | None = None
    max_unknown_rate: float = 0.05
    batch_size: int = 1
    num_workers: int = 2
    prefetch_factor: int = 2
    seed: int = 0
    shuffle: bool = True
    block_size: int = 1
    drop_last: bool = False
    max_history: int | None = None
    missing_targets: str = field(default="error", metadata=_choices("error", "mask"))
    pixel_dtype: str = field(default="float32", metadata=_choices("float32", "bfloat16", "uint8"))
    qwen_source: str = field(default=DEFAULT_QWEN_SOURCE, metadata=_choices("frame", "vggt"))
    min_pixels: int = QWEN3_VL_MIN_PIXELS
    max_pixels: int = QWEN3_VL_MAX_PIXELS
    vggt_width: int = VGGT_WIDTH
    #: The training prompt; the defaults are the released evaluation prompt (null: no system turn).
    #: The user template may show the current frame's step as ``{step}`` (ours, not released).
    system_prompt: str | None = DEFAULT_SYSTEM_PROMPT
    user_template: str = DEFAULT_PROMPT
    use_human_text: bool = False
    #: Also train on the "\n" after the answer's <|im_end|>, as the released trainer does.
    label_newline: bool = False
    shared_slots: int = 16


@dataclass
class ParamGroupConfig:
    """A parameter group's own learning rate / weight decay; null takes ``optim.lr`` / ``optim.weight_decay``."""

    lr: float | None = None
    weight_decay: float | None = None


@dataclass
class ParamGroupsConfig:
    """``language_model``: the LM and its head; ``merger``: Qwen3-VL's multimodal merger (visual
    merger + deepstack mergers) and ``merger_vggt``; ``heads``: the world-action heads;
    ``vision``: the rest of Qwen3-VL's vision tower (trained only with
    ``model.train_vision_tower``)."""

    language_model: ParamGroupConfig = field(default_factory=ParamGroupConfig)
    merger: ParamGroupConfig = field(default_factory=ParamGroupConfig)
    heads: ParamGroupConfig = field(default_factory=ParamGroupConfig)
    vision: ParamGroupConfig = field(default_factory=ParamGroupConfig)


@dataclass
class OptimConfig:
    """AdamW. ``grad_clip``: max global grad norm (null: no clipping; the norm is still logged).
    ``decay_norms_and_biases: false`` exempts 1-D parameters (biases, norm weights) from weight
    decay, as the Hugging Face Trainer the released code used does."""

    lr: float = 1e-5
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float | None = 1.0
    decay_norms_and_biases: bool = False
    groups: ParamGroupsConfig = field(default_factory=ParamGroupsConfig)


@dataclass
class ScheduleConfig:
    """Learning rate over optimizer steps: linear warmup to each group's lr over ``warmup_steps``,
    then cosine decay to ``min_lr_ratio`` x lr at ``total_steps`` (``kind: constant``: flat after
    warmup). Training stops at ``total_steps``."""

    kind: str = field(default="cosine", metadata=_choices("cosine", "constant"))
    total_steps: int = 1000
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0


@dataclass
class TrainConfig:
    """``device``: ``auto`` = the GPU of this process's LOCAL_RANK when there are GPUs, else the CPU.
    ``precision``: ``auto`` = bf16 autocast on GPU, float32 on CPU. ``seed``: python / numpy /
    torch RNGs (rank r uses seed + r). ``compile`` compiles each language-model decoder layer."""

    device: str = field(default="auto", metadata=_choices("auto", "cpu", "cuda"))
    grad_accumulation: int = 1
    precision: str = field(default="auto", metadata=_choices("auto", "bf16", "fp32"))
    activation_checkpointing: bool = False
    compile: bool = False
    seed: int = 0


@dataclass
class DistributedConfig:
    """``backend: auto`` is nccl on GPU, gloo on CPU. ``strategy``: ``ddp`` (replicated) or
    ``fsdp`` (``torch.distributed.fsdp.fully_shard`` per decoder layer, the vision tower and the rest).
    ``timeout_minutes``: how long a rank waits in a collective (and in joining the job) for a rank
    that does not answer before it stops with an error naming it (fractions allowed: 0.5 is 30 s).
    A rank whose process ended is noticed at once on gloo; one that hangs takes this long."""

    backend: str = field(default="auto", metadata=_choices("auto", "gloo", "nccl"))
    strategy: str = field(default="ddp", metadata=_choices("ddp", "fsdp"))
    timeout_minutes: float = 30.0
    find_unused_parameters: bool = False


@dataclass
class LoggingConfig:
    """Every ``every`` optimizer steps: one line in RUN/log.jsonl, TensorBoard scalars, the progress
    bar. ``sample_indices`` adds each rank's dataset indices of the step to the log line (debugging
    the data order). On a GPU the line also has ``mfu`` (:mod:`fnav_train.train.logger`), against
    ``peak_tflops`` per device when set, else the table's dense bf16 peak for the device (no
    ``mfu`` for a device the table does not know)."""

    every: int = 10
    progress_bar: bool = True
    tensorboard: bool = True
    sample_indices: bool = False
    peak_tflops: float | None = None


@dataclass
class CheckpointConfig:
    """A checkpoint every ``every`` optimizer steps and at the end; the newest ``keep_last`` are kept.
    ``include_frozen: false`` leaves out the frozen weights (vision tower, spatial encoder), which
    resume rebuilds from ``model``'s paths and ``init_seed``."""

    every: int = 1000
    keep_last: int = 3
    include_frozen: bool = False


@dataclass
class EvalConfig:
    """Closed-loop evaluation while training, in a built-in world (``fnav-data synth-world``):
    every ``every`` optimizer steps and at the end, rank 0 drives the model through the first
    ``episodes`` episodes of the world's ``split`` (at most ``max_steps`` actions each, ``parallel``
    side by side) and logs their SR, SPL, OS and NE with the step (``closed_loop`` in log.jsonl: the
    learning curve ``fnav-train plot`` draws); the episodes' records go to
    ``RUN/eval/during_training/step-NNNNNNN/``. ``world: null`` (the default): none. Not with
    FSDP (rank 0 alone holds no whole model there). The default ``split`` is the world's tuning
    split (held-out houses that are not ``val_unseen``'s): what the curve is used to choose then
    leaves ``val_unseen`` a report."""

    world: str | None = None
    split: str = TUNING_SPLIT
    episodes: int = 24
    every: int = 500
    max_steps: int = 120
    parallel: int = 16


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    objectives: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)



# ------------------------------------------------------------------------------ semantic checks
#: Why a user template without ``{instruction}`` is refused (a run's ``data.user_template``, serve's
#: ``--user-template``).
NO_INSTRUCTION = "has no {instruction} placeholder: the instruction would never reach the model"


def check_run_config(config: RunConfig) -> list[tuple[str, str]]:
    """Problems types cannot catch, as ``(key, message)``; empty when the config is usable."""
    problems: list[tuple[str, str]] = []

    def need(condition: bool, key: str, message: str) -> None:
        if not condition:
            problems.append((key, message))

    model, data, optim, schedule = config.model, config.data, config.optim, config.schedule
    if model.kind == "qwen3vl":
        need(model.path is not None, "model.path", "kind qwen3vl needs the local Qwen3-VL checkpoint directory")
        need(model.spatial_weights is not None, "model.spatial_weights",
             "kind qwen3vl needs the local VGGT-1B weights file (e.g. /models/VGGT-1B/model.safetensors)")
    else:
        need(data.tokenizer is not None, "data.tokenizer",
             f"kind tiny has no checkpoint to take a tokenizer from: set data.tokenizer: {TINY_TOKENIZER} (a word "
             "vocabulary of the datasets, made at the start) or a word-level tokenizer.json (fnav-train tokenizer)")
        for name in ("hidden_size", "layers", "vision_depth", "vision_hidden_size"):
            need(getattr(model.tiny, name) >= 1, f"model.tiny.{name}", "must be >= 1")
        need(model.tiny.hidden_size % 16 == 0, "model.tiny.hidden_size", "must be a multiple of 16 (head size)")
        need(model.tiny.vision_hidden_size % 16 == 0, "model.tiny.vision_hidden_size",
             "must be a multiple of 16 (head size)")
    if data.tokenizer == TINY_TOKENIZER:
        need(model.kind == "tiny", "data.tokenizer", "the built-in tiny tokenizer only fits model.kind tiny")
    need(model.merger_hidden_dim >= 1, "model.merger_hidden_dim", "must be >= 1")
    need(len(data.datasets) >= 1, "data.datasets", "name at least one dataset directory (fnav-data build-shards)")
    for name in ("batch_size", "prefetch_factor", "block_size", "min_pixels", "vggt_width"):
        need(getattr(data, name) >= 1, f"data.{name}", "must be >= 1")
    need(data.num_workers >= 0, "data.num_workers", "must be >= 0")
    need(data.shared_slots >= 0, "data.shared_slots", "must be >= 0")
    need(data.max_pixels >= data.min_pixels, "data.max_pixels", f"must be >= data.min_pixels ({data.min_pixels})")
    need(data.max_history is None or data.max_history >= 0, "data.max_history", "must be >= 0")
    need(0 <= data.max_unknown_rate <= 1, "data.max_unknown_rate", "must be in [0, 1] (1: no check)")
    need("{instruction}" in data.user_template or data.use_human_text, "data.user_template", NO_INSTRUCTION)
    need(not (data.use_human_text and STEP_FIELD in data.user_template), "data.user_template",
         f"shows {STEP_FIELD}, but with data.use_human_text the prompt is the stored human turn")
    need(optim.lr >= 0, "optim.lr", "must be >= 0")
    need(optim.weight_decay >= 0, "optim.weight_decay", "must be >= 0")
    need(all(0 <= b < 1 for b in optim.betas), "optim.betas", "each must be in [0, 1)")
    need(optim.eps > 0, "optim.eps", "must be > 0")
    need(optim.grad_clip is None or optim.grad_clip > 0, "optim.grad_clip", "must be > 0, or null for no clipping")
    for group in ("language_model", "merger", "heads"):
        settings = getattr(optim.groups, group)
        need(settings.lr is None or settings.lr >= 0, f"optim.groups.{group}.lr", "must be >= 0")
        need(settings.weight_decay is None or settings.weight_decay >= 0, f"optim.groups.{group}.weight_decay",
             "must be >= 0")
    need(schedule.total_steps >= 1, "schedule.total_steps", "must be >= 1")
    need(0 <= schedule.warmup_steps < max(schedule.total_steps, 1), "schedule.warmup_steps",
         f"must be in [0, schedule.total_steps = {schedule.total_steps})")
    need(0 <= schedule.min_lr_ratio <= 1, "schedule.min_lr_ratio", "must be in [0, 1]")
    need(config.train.grad_accumulation >= 1, "train.grad_accumulation", "must be >= 1")
    need(config.distributed.timeout_minutes > 0, "distributed.timeout_minutes", "must be > 0")
    need(config.logging.every >= 1, "logging.every", "must be >= 1")
    need(config.logging.peak_tflops is None or config.logging.peak_tflops > 0, "logging.peak_tflops",
         "must be > 0 (TFLOP/s per device), or null for the device table")
    need(config.checkpoint.every >= 1, "checkpoint.every", "must be >= 1")
    evaluation = config.eval
    if evaluation.world is not None:
        for name in ("episodes", "every", "max_steps", "parallel"):
            need(getattr(evaluation, name) >= 1, f"eval.{name}", "must be >= 1")
        need(evaluation.every % config.logging.every == 0, "eval.every",
             f"must be a multiple of logging.every ({config.logging.every}): the figures go into that step's log line")
        need(config.distributed.strategy != "fsdp", "eval.world",
             "closed-loop evaluation while training needs the whole model on rank 0 (ddp); evaluate FSDP runs' "
             "checkpoints with fnav-train eval --world")
    need(config.checkpoint.keep_last >= 1, "checkpoint.keep_last", "must be >= 1")
    objectives = config.objectives
    enabled = [name for name in ("policy", "forward", "inverse", "gen") if getattr(objectives, name)]
    need(bool(enabled), "objectives", "enable at least one objective")
    for name in ("policy", "forward", "inverse", "gen"):
        need(objectives.weight(name) >= 0, f"objectives.{name}_weight", "must be >= 0")
    weights = objectives.policy_class_weights
    need(weights is None or (all(w >= 0 for w in weights) and any(w > 0 for w in weights)),
         "objectives.policy_class_weights", "must be 4 weights >= 0 (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT), "
         "not all 0; or null")
    need(config.model.target_norm == "none" or data.features is not None, "model.target_norm",
         f"{config.model.target_norm!r} needs statistics from a feature cache: set data.features")
    return problems


def problems_message(problems: list[tuple[str, str]], where: Callable[[str], str]) -> str:
    """One message for every ``(key, message)`` problem, each led by ``where(key)``: the file or the
    ``--set`` its value came from."""
    lines = [f"{where(key)}: {key}: {message}" for key, message in problems]
    if len(lines) == 1:
        return lines[0]
    return f"{len(lines)} problems in the run config:\n  " + "\n  ".join(lines)
