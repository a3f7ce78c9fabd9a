"""The run configuration of ``fnav-train``: one typed tree, loaded from YAML, validated up front.

>>> from fnav_train.run.config import load_run_config, save_run_config
>>> config = load_run_config("configs/smoke-cpu.yaml", ["optim.lr=3e-4", "data.batch_size=2"])  # doctest: +SKIP
>>> save_run_config(config, "runs/smoke/config.yaml")                                          # doctest: +SKIP

Sections: ``model``, ``objectives`` (:class:`fnav_train.model.config.ObjectiveConfig`), ``data``,
``optim``, ``schedule``, ``train``, ``distributed``, ``logging``, ``checkpoint``, ``eval``. Every field has a
default, so a recipe only names what it changes. Rules:

* an unknown key is an error naming its path (``optim.lrr``) and the keys that section knows;
* a value of the wrong type is an error naming its path, the type wanted and the value given;
  the one leniency is numbers written as strings for float fields (PyYAML reads ``1e-5``, without a
  dot, as a string);
* ``--set a.b=value`` overrides parse ``value`` as YAML (``3e-4``, ``true``, ``null``, ``[a, b]``);
* :func:`check_run_config` checks what types cannot (ranges, combinations) and
  :func:`check_run_paths` what needs the file system (datasets, caches, weights), both before any
  work; each problem names its key.

Every error is a :class:`ConfigError` whose message starts with where the value came from: the
YAML file, or the ``--set`` argument.

Why one module of ~790 lines: the run config is one typed tree; each section's dataclass keeps
its validation beside its fields, and loading, ``--set`` overrides, saving and what starting a run
resolves from it (:class:`RunStart`) walk the whole tree.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fnav_data._core import DEFAULT_PROMPT, DEFAULT_QWEN_SOURCE, VGGT_WIDTH
from fnav_data.pixels import QWEN3_VL_MAX_PIXELS, QWEN3_VL_MIN_PIXELS
from fnav_data.text import DEFAULT_SYSTEM_PROMPT

from fnav_train.atomic import write_text
from fnav_train.model.config import FUSION_MODES, REFERENCE_FRAMES, SPATIAL_CONTEXTS, TARGET_NORMS, ObjectiveConfig
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.errors import FnavTrainError

__all__ = [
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
    "check_run_paths",
    "load_run_config",
    "run_config_from_dict",
    "run_config_to_dict",
    "save_run_config",
]

#: ``data.tokenizer`` value of the tiny model's own tokenizer: a word-level vocabulary of the run's
#: datasets' instructions, made when the run starts and kept as ``RUN/tokenizer.json``.
TINY_TOKENIZER = "tiny"
#: Where a run keeps its own tokenizer (``data.tokenizer: tiny``).
RUN_TOKENIZER = "tokenizer.json"
#: The resolved config a run directory holds (every setting the run used).
CONFIG_NAME = "config.yaml"
#: The file of a run started under torchrun that names its job
#: (:func:`fnav_train.train.distributed.torchrun_job`): a restart of that job continues the run.
TORCHRUN_JOB_NAME = "torchrun-job"


class ConfigError(FnavTrainError, ValueError):
    """A run configuration that cannot be used; the message names the source and the key."""


def training_history(config: RunConfig) -> tuple[int | None, str]:
    """The history length the run's prompts had: ``data.max_history``, else what its first
    dataset was built with; (None, why) when neither is known (the agent's default applies)."""
    import fnav_data

    if config.data.max_history is not None:
        return config.data.max_history, "the run's data.max_history"
    for directory in config.data.datasets[:1]:
        try:
            built = fnav_data.open_dataset(directory).built_max_history
        except fnav_data.FnavError as e:
            return None, f"the default: the run's dataset cannot be read to learn its max_history: {e}"
        if built is not None:
            return built, f"what {directory} was built with"
    return None, "the default: the run names no dataset that records its max_history"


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
    FSDP (rank 0 alone holds no whole model there)."""

    world: str | None = None
    split: str = "val_unseen"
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


# ------------------------------------------------------------------------- typed conversion
class _Origins:
    """Where each key's value came from (the YAML file or a ``--set``), for error messages."""

    def __init__(self, default: str):
        self.default = default
        self.by_key: dict[str, str] = {}

    def of(self, key: str) -> str:
        # A --set of a section (``--set optim={lr: 1}``) covers the keys inside it.
        parts = key.split(".")
        for n in range(len(parts), 0, -1):
            origin = self.by_key.get(".".join(parts[:n]))
            if origin is not None:
                return origin
        return self.default


def _describe(value: Any) -> str:
    return f"{value!r} ({type(value).__name__})"


def _type_name(kind: Any) -> str:
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(arg) for arg in typing.get_args(kind))
    if kind is type(None):
        return "null"
    if origin in (list, tuple):
        args = typing.get_args(kind)
        inner = _type_name(args[0]) if args else "value"
        return f"a list of {len(args)} {inner}s" if origin is tuple else f"a list of {inner}s"
    names = {bool: "true/false", int: "an integer", float: "a number", str: "a string"}
    if dataclasses.is_dataclass(kind):
        return "a mapping"
    return names.get(kind, getattr(kind, "__name__", str(kind)))


def _convert(value: Any, kind: Any, key: str, origins: _Origins, choices: tuple[str, ...] | None = None) -> Any:
    def fail(expected: str) -> ConfigError:
        return ConfigError(f"{origins.of(key)}: {key}: expected {expected}, got {_describe(value)}")

    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(kind)
        if value is None:
            if type(None) in options:
                return None
            raise fail(_type_name(kind))
        concrete = [option for option in options if option is not type(None)]
        return _convert(value, concrete[0], key, origins, choices)
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise fail("a mapping")
        return _build(kind, value, key, origins)
    if origin is list:
        if not isinstance(value, list):
            raise fail(_type_name(kind))
        (item,) = typing.get_args(kind)
        return [_convert(v, item, f"{key}[{i}]", origins) for i, v in enumerate(value)]
    if origin is tuple:
        items = typing.get_args(kind)
        if not isinstance(value, (list, tuple)) or len(value) != len(items):
            raise fail(_type_name(kind))
        return tuple(_convert(v, t, f"{key}[{i}]", origins) for i, (v, t) in enumerate(zip(value, items)))
    if kind is bool:
        if not isinstance(value, bool):
            raise fail("true or false")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail("an integer")
        return value
    if kind is float:
        if isinstance(value, str):  # PyYAML reads 1e-5 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise fail("a number") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail("a number")
        if not math.isfinite(value):
            raise fail("a finite number")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise fail("a string")
        if choices is not None and value not in choices:
            options = ", ".join(choices)
            raise ConfigError(f"{origins.of(key)}: {key}: must be one of {options}; got {value!r}")
        return value
    raise TypeError(f"{key}: unsupported config type {kind!r}")  # a bug in this module, not user input


def _unknown_key(cls: type, name: Any, key: str, origins: _Origins) -> ConfigError:
    known = [f.name for f in dataclasses.fields(cls)]
    close = difflib.get_close_matches(str(name), known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    section = f" in {key}" if key else ""
    return ConfigError(f"{origins.of(_join(key, str(name)))}: unknown key {_join(key, str(name))!r}{hint} "
                       f"(known keys{section}: {', '.join(known)})")


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _build(cls: type, values: dict, prefix: str, origins: _Origins) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in values.items():
        if name not in known:
            raise _unknown_key(cls, name, prefix, origins)
        spec = known[name]
        kwargs[name] = _convert(value, hints[name], _join(prefix, name), origins, spec.metadata.get("choices"))
    return cls(**kwargs)


def run_config_from_dict(values: dict, source: str = "config") -> RunConfig:
    """A :class:`RunConfig` from a plain mapping (as YAML gives it); errors start with ``source``."""
    if values is None:
        values = {}
    if not isinstance(values, dict):
        raise ConfigError(f"{source}: expected a mapping of sections at the top, got {_describe(values)}")
    return _build(RunConfig, values, "", _Origins(source))


def run_config_to_dict(config: RunConfig) -> dict:
    """Plain YAML-able values (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


# ------------------------------------------------------------------------------ overrides
def _parse_override(text: str) -> tuple[list[str], Any]:
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text}: expected KEY=VALUE, e.g. --set optim.lr=3e-4")
    parts = key.split(".")
    if any(not part for part in parts):
        raise ConfigError(f"--set {text}: {key!r} is not a dotted key path like optim.lr")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as e:
        raise ConfigError(f"--set {text}: the value is not valid YAML: {e}") from None
    return parts, value


def _apply_override(values: dict, text: str, origins: _Origins) -> None:
    parts, value = _parse_override(text)
    cls: Any = RunConfig
    node = values
    for depth, name in enumerate(parts):
        prefix = ".".join(parts[:depth])
        if not dataclasses.is_dataclass(cls):
            raise ConfigError(f"--set {text}: {prefix} is a value, not a section: it has no key {name!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        if name not in known:
            origins.by_key[_join(prefix, name)] = f"--set {text}"
            raise _unknown_key(cls, name, prefix, origins)
        cls = typing.get_type_hints(cls)[name]
        if typing.get_origin(cls) in (typing.Union, types.UnionType):
            cls = next(arg for arg in typing.get_args(cls) if arg is not type(None))
        if depth == len(parts) - 1:
            node[name] = value
        else:
            child = node.get(name)
            if not isinstance(child, dict):
                child = {}
                node[name] = child
            node = child
    origins.by_key[".".join(parts)] = f"--set {text}"


# ------------------------------------------------------------------------------ load / save
def read_yaml_mapping(path: str | Path) -> dict:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the config file: {e}") from None
    try:
        values = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping of sections (model:, data:, ...) at the top, "
                          f"got {_describe(values)}")
    return values


#: A recipe's top-level key naming the recipe it builds on (a path relative to the recipe).
BASE_KEY = "base"


def _read_with_bases(path: Path, origins: _Origins, seen: tuple[Path, ...] = ()) -> dict:
    """The file's mapping over its ``base:`` chain: each file's values replace the base's, key by
    key inside sections; every key remembers the file it came from."""
    resolved = path.resolve()
    if resolved in seen:
        chain = " -> ".join(str(p) for p in (*seen, resolved))
        raise ConfigError(f"{path}: {BASE_KEY}: the recipes build on each other in a loop ({chain})")
    values = read_yaml_mapping(path)
    base = values.pop(BASE_KEY, None)
    if base is None:
        _record_origins(values, "", str(path), origins)
        return values
    if not isinstance(base, str):
        raise ConfigError(f"{path}: {BASE_KEY}: expected the path of a recipe, got {_describe(base)}")
    merged = _read_with_bases(path.parent / base, origins, (*seen, resolved))
    _record_origins(values, "", str(path), origins)
    return _deep_merge(merged, values)


def _record_origins(values: dict, prefix: str, source: str, origins: _Origins) -> None:
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            _record_origins(value, f"{name}.", source, origins)
        else:
            origins.by_key[name] = source


def _deep_merge(base: dict, values: dict) -> dict:
    out = dict(base)
    for key, value in values.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def load_run_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), *,
                    check_paths: bool = False) -> RunConfig:
    """The YAML file (or the defaults, for ``None``) with ``overrides`` (``a.b=value``) applied,
    type-checked and checked by :func:`check_run_config` (and, with ``check_paths``, by
    :func:`check_run_paths`). Each problem names the file or the ``--set`` its value came from.
    A file may build on another with ``base: other.yaml`` (relative to it): its values replace
    the base's key by key."""
    source = str(path) if path is not None else "defaults"
    origins = _Origins(source)
    values = _read_with_bases(Path(path), origins) if path is not None else {}
    for text in overrides:
        _apply_override(values, text, origins)
    config = _build(RunConfig, values, "", origins)
    problems = check_run_config(config)
    if problems:
        raise ConfigError(_problems_message(source, problems, origins))
    if check_paths:
        _check_paths(config, source, origins)
    return config


def _problems_message(source: str, problems: list[tuple[str, str]], origins: _Origins | None = None) -> str:
    lines = []
    for key, message in problems:
        where = origins.of(key) if origins is not None else source
        lines.append(f"{where}: {key}: {message}")
    if len(lines) == 1:
        return lines[0]
    return f"{len(lines)} problems in the run config:\n  " + "\n  ".join(lines)


def settings_differences(saved: dict, current: dict) -> list[str]:
    """``key: old -> new`` for each setting that differs between two configs as
    :func:`run_config_to_dict` gives them (say, the one a checkpoint was trained with and this
    run's)."""
    differences: list[str] = []

    def walk(a: Any, b: Any, key: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for name in sorted(set(a) | set(b)):
                walk(a.get(name), b.get(name), f"{key}.{name}" if key else name)
        elif a != b:
            differences.append(f"{key}: {a!r} -> {b!r}")

    walk(saved, current, "")
    return differences


def save_run_config(config: RunConfig, path: str | Path) -> None:
    """Writes the resolved config (every field) through a temporary file and a rename."""
    text = "# fnav-train resolved run config: every setting this run used.\n" + yaml.safe_dump(
        run_config_to_dict(config), sort_keys=False, allow_unicode=True, width=100)
    write_text(path, text)


@dataclass(frozen=True)
class RunStart:
    """What starting (or resuming) a run resolves once: ``settings``, the config as plain values
    (``config.yaml``, and the copy each checkpoint keeps); ``tokenizer``, the tokenizer file it
    uses (:func:`tokenizer_path`); ``history``, the history length of its prompts
    (:func:`training_history`, for the agent that evaluates it while training); ``resume``, whether
    it continues from its checkpoints (asked for, or a torchrun restart of the job that started it)."""

    settings: dict
    tokenizer: str
    history: int | None
    resume: bool = False


def start_run_directory(config: RunConfig, run_dir: Path, context, *, resume: bool) -> RunStart:
    """Makes ``run_dir`` and writes its ``config.yaml`` (rank 0), refusing a directory that holds
    a run already unless ``resume``. One exception: torchrun ``--max-restarts`` re-launches every
    worker with the same ``train`` command, so a restart (``context.restart`` > 0) of the torchrun
    job that started the run (``RUN/`` :data:`TORCHRUN_JOB_NAME`) continues it from its newest
    checkpoint, said so; a restart of another job (a rerun of ``train`` into a used ``--out``) is
    refused as any start is. Collective: rank 0 decides and ``context`` (a
    :class:`fnav_train.train.distributed.DistributedContext`) tells every rank."""
    refusal, restarted = context.broadcast(_existing_run(run_dir, context) if context.is_main and not resume
                                           else (None, None))
    if refusal is not None:
        raise ConfigError(refusal)
    if restarted is not None:
        context.print(restarted)
        resume = True
    if context.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_run_config(config, run_dir / CONFIG_NAME)
            if context.job is not None:
                write_text(run_dir / TORCHRUN_JOB_NAME, context.job + "\n")
    context.barrier()
    return RunStart(run_config_to_dict(config), tokenizer_path(config, run_dir), training_history(config)[0],
                    resume=resume)


def _existing_run(run_dir: Path, context) -> tuple[str | None, str | None]:
    """For ``train`` into ``run_dir``: (why it is refused, None), (None, the line saying a torchrun
    restart continues it), or (None, None) for a new run."""
    if not (run_dir / CONFIG_NAME).exists():
        return None, None
    refusal = (f"{run_dir}: already holds a run ({CONFIG_NAME}); continue it with `fnav-train resume {run_dir}`, "
               "or choose a new --out")
    if context.restart == 0:
        return refusal, None
    try:
        started_by = (run_dir / TORCHRUN_JOB_NAME).read_text(encoding="utf-8").strip()
    except OSError:
        started_by = None
    if started_by != context.job:
        other = f"job {started_by}" if started_by else "no torchrun job (no torchrun-job file)"
        return (f"{refusal} (this is restart {context.restart} of torchrun job {context.job}; the run was started "
                f"by {other})"), None
    return None, (f"torchrun restart {context.restart} of at most {context.max_restarts} (job {context.job}): "
                  f"continuing {run_dir} from its newest complete checkpoint")


# ------------------------------------------------------------------------------ semantic checks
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
    need("{instruction}" in data.user_template or data.use_human_text, "data.user_template",
         "has no {instruction} placeholder: the instruction would never reach the model")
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


def tokenizer_path(config: RunConfig, run_dir: str | Path | None = None) -> str:
    """The tokenizer file the run uses; for ``tiny``, ``RUN/tokenizer.json`` (or ``tiny`` when no
    run directory is given)."""
    if config.data.tokenizer == TINY_TOKENIZER:
        return TINY_TOKENIZER if run_dir is None else str(Path(run_dir) / RUN_TOKENIZER)
    if config.data.tokenizer is not None:
        return config.data.tokenizer
    return str(Path(config.model.path or ".") / "tokenizer.json")


def check_run_paths(config: RunConfig, source: str = "config") -> None:
    """Checks everything the config points to on disk before any work: the datasets (complete, with
    the feature cache and the history length asked for), the tokenizer and the model weights.
    Raises one :class:`ConfigError` listing every problem with its key."""
    _check_paths(config, source, None)


def _check_paths(config: RunConfig, source: str, origins: _Origins | None) -> None:
    import fnav_data
    from fnav_data.features import open_features

    problems: list[tuple[str, str]] = []
    model = config.model
    if config.eval.world is not None and not (Path(config.eval.world) / "world.json").is_file():
        problems.append(("eval.world", f"{config.eval.world}: not a world (no world.json; fnav-data synth-world)"))
    if model.init_checkpoint is not None and not (Path(model.init_checkpoint) / ".metadata").is_file():
        problems.append(("model.init_checkpoint", f"{model.init_checkpoint}: not a checkpoint directory (no .metadata; "
                         "a run's RUN/checkpoints/step-NNNNNNN)"))
    if model.kind == "qwen3vl":
        if model.path is not None and not (Path(model.path) / "config.json").is_file():
            problems.append(("model.path", f"{model.path}: not a Qwen3-VL checkpoint directory (no config.json)"))
        if model.spatial_weights is not None and not Path(model.spatial_weights).is_file():
            problems.append(("model.spatial_weights", f"{model.spatial_weights}: no such file"))
    tokenizer = tokenizer_path(config)
    if tokenizer != TINY_TOKENIZER and not Path(tokenizer).is_file():
        default = "" if config.data.tokenizer is not None else " (the default, <model.path>/tokenizer.json)"
        problems.append(("data.tokenizer", f"{tokenizer}: no such tokenizer file{default}"))
    spatial = VGGTConfig.tiny() if model.kind == "tiny" else VGGTConfig.vggt_1b()  # what build_model uses
    feature_dim = spatial.feature_dim
    for i, directory in enumerate(config.data.datasets):
        key = f"data.datasets[{i}]"
        try:
            dataset = fnav_data.open_dataset(directory)
        except fnav_data.FnavError as e:
            problems.append((key, str(e)))
            continue
        if len(dataset) == 0:
            problems.append((key, f"{directory}: the dataset has no samples"))
        built_with = dataset.built_max_history
        wanted = config.data.max_history
        if wanted is not None and built_with is not None and built_with != wanted:
            problems.append(("data.max_history", f"{wanted}, but {directory} was built with max_history {built_with} "
                             "(a build option: rebuild with fnav-data build-shards --max-history)"))
        if config.data.features is not None:
            try:
                cache = open_features(directory, config.data.features)
            except fnav_data.FnavError as e:
                problems.append(("data.features", f"{directory}: {e}"))
                continue
            if cache.dim != feature_dim:
                problems.append(("data.features", f"{directory}: cache {config.data.features!r} holds {cache.dim}-d "
                                 f"features; the {model.kind} model's spatial encoder gives {feature_dim}-d"))
    if problems:
        raise ConfigError(_problems_message(source, problems, origins))
