"""A :class:`FutureNavModel` as a released-style FutureNav model directory, and back:
:func:`export_released` writes it (what ``fnav-train export`` runs; the command line is
``fnav_train.commands.export``), :func:`load_exported` reads it.

What serves (the agent, the robot server, the released evaluation code) loads this, never the
training state (docs/serving.md). The data side's export is another thing: ``fnav-data export``
writes a dataset as the released FutureNav JSON (``fnav_data.shards.export_futurenav_json``).
The directory holds:

* ``config.json``: the Qwen3-VL config plus the extras the released training script writes
  (``lam``, ``reference_frame``, ``forward/inverse/gen_loss_weight``) and the one its model code
  reads (``vggt_merger_hidden_dim``); ``fnav_config`` holds the whole :class:`FutureNavConfig`
  so :func:`load_exported` restores every setting (the released code ignores it).
* ``model.safetensors``, or HF-named shards ``model-0000i-of-0000N.safetensors`` with
  ``model.safetensors.index.json`` (``weight_map``, ``metadata.total_size`` and
  ``total_parameters``), tensors in the released naming (``model.*``, ``lm_head.*``,
  ``vggt.aggregator.*``, ``merger_vggt.*``, the heads). A tied ``lm_head.weight`` is left out, as
  ``save_pretrained`` does (loaders tie it back).
* ``fnav_target_norm.safetensors`` only for ``target_norm != "none"``: the statistics buffers, in
  a file no index names, so the released loader never sees keys it does not know.
* optionally the tokenizer / processor files (``assets_from``), which the released agent loads
  from the checkpoint directory.

The directory is written under a temporary name beside ``out_dir`` and renamed into place, so a
reader never sees half an export.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from transformers import Qwen3VLConfig

from fnav_train.model.weights import CheckpointMismatchError, LoadReport
from fnav_train.model.config import FutureNavConfig
from fnav_train.model.futurenav import FutureNavModel
from fnav_train.errors import FnavTrainError

CONFIG_NAME = "config.json"
SINGLE_WEIGHTS_NAME = "model.safetensors"
INDEX_NAME = "model.safetensors.index.json"
SHARD_NAME = "model-{index:05d}-of-{count:05d}.safetensors"
TARGET_NORM_NAME = "fnav_target_norm.safetensors"
#: The key in config.json holding the full FutureNavConfig (ignored by the released code).
FNAV_CONFIG_KEY = "fnav_config"
#: The key in config.json holding the prompt the model trained with (``system_prompt``,
#: ``user_template``, as a run's ``data`` section holds them): what serve and the Habitat agent
#: prompt with unless told otherwise. Absent from released checkpoints and from exports of a
#: model without a run.
FNAV_PROMPT_KEY = "fnav_prompt"
#: What the released training script saves (``Qwen3VLForFutureNav``; its loaders name the class
#: explicitly, so this only informs ``AutoModel`` users).
RELEASED_ARCHITECTURE = "Qwen3VLForFutureNav"
#: transformers 4.x's default, which the released checkpoints were saved with (5.x uses 50GB).
DEFAULT_MAX_SHARD_SIZE = "5GB"
TIED_LM_HEAD = "lm_head.weight"
TIED_EMBEDDINGS = "model.language_model.embed_tokens.weight"
#: Tokenizer and processor files the released agent reads from the checkpoint directory.
ASSET_FILES = (
    "tokenizer.json", "tokenizer_config.json", "vocab.json", "merges.txt", "special_tokens_map.json",
    "added_tokens.json", "chat_template.json", "chat_template.jinja", "preprocessor_config.json",
    "video_preprocessor_config.json", "generation_config.json",
)
_SAFETENSORS_METADATA = {"format": "pt"}  # transformers refuses a safetensors file without "pt"
_SIZE_UNITS = {"": 1, "B": 1, "KB": 10**3, "MB": 10**6, "GB": 10**9, "TB": 10**12,
               "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


class ExportError(FnavTrainError, ValueError):
    """The model cannot be exported so that it loads back as it is."""


@dataclass
class ExportReport:
    out_dir: str
    weight_files: list[str]
    tensors: int
    total_size: int  # bytes of tensor data in the weight files (the index's metadata.total_size)
    tied_lm_head: bool
    dtype: str
    target_norm_file: str | None = None
    assets: list[str] = field(default_factory=list)
    #: Things a reader of this export should know (what the released code cannot reproduce).
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def __str__(self) -> str:
        files = self.weight_files[0] if len(self.weight_files) == 1 else f"{len(self.weight_files)} shards"
        return (
            f"{self.out_dir}: {self.tensors} tensors, {self.total_size / 1e9:.3f} GB ({self.dtype}) in {files}"
            + (", lm_head tied" if self.tied_lm_head else "")
            + (f", {self.target_norm_file}" if self.target_norm_file else "")
            + "".join(f"; {note}" for note in self.notes)
        )


def parse_size(size: int | str) -> int:
    """Bytes from an int or a size like ``"5GB"`` / ``"500MiB"`` (decimal and binary units, as
    transformers' ``max_shard_size``)."""
    if isinstance(size, int):
        if size <= 0:
            raise ValueError(f"max_shard_size must be positive, got {size}")
        return size
    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([a-zA-Z]*)\s*", str(size))
    unit = match.group(2).upper() if match else None
    if unit not in _SIZE_UNITS:
        raise ValueError(f"max_shard_size {size!r} is not a size (an int, or e.g. '5GB', '500MB', '2GiB')")
    value = int(float(match.group(1)) * _SIZE_UNITS[unit])
    if value <= 0:
        raise ValueError(f"max_shard_size must be positive, got {size!r}")
    return value


# ---------------------------------------------------------------------------------- export
def export_released(
    model: FutureNavModel,
    out_dir: str | os.PathLike,
    *,
    max_shard_size: int | str = DEFAULT_MAX_SHARD_SIZE,
    dtype: torch.dtype | None = None,
    assets_from: str | os.PathLike | None = None,
    overwrite: bool = False,
    prompt: Mapping[str, str | None] | None = None,
) -> ExportReport:
    """Writes ``model`` to ``out_dir`` as a released-style checkpoint (see the module doc).

    ``dtype`` casts the backbone, merger and heads (e.g. fp32 master weights to bfloat16); the
    spatial encoder keeps its own dtype (fnav and the release run it from float32 weights).
    Without it, backbone, merger and heads must already share one dtype, because loaders put
    them in one (``from_qwen3vl`` casts merger and heads to the backbone's).
    ``assets_from``: a directory (e.g. the base Qwen3-VL checkpoint) whose tokenizer and
    processor files are copied along. ``out_dir`` must be absent or empty unless ``overwrite``.
    ``prompt``: the prompt the model trained with (``system_prompt``, ``user_template``), kept in
    config.json for whoever serves it (:func:`exported_prompt`).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} is not empty; pass overwrite=True to replace it")
    assets = _asset_files(Path(assets_from)) if assets_from is not None else []

    state, target_norm, tied = _split_state(model)
    weights_dtype = _weights_dtype(model, state, dtype)
    # Cast while writing, a shard at a time: never a second copy of the whole model.
    dtypes = {key: _written_dtype(key, value, dtype) for key, value in state.items()}
    config = released_config_dict(model, weights_dtype, tied)
    if prompt is not None:
        config[FNAV_PROMPT_KEY] = {"system_prompt": prompt["system_prompt"], "user_template": prompt["user_template"]}
    shards = _plan_shards(state, dtypes, parse_size(max_shard_size))

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        weight_files = _write_weights(state, dtypes, shards, staging)
        _write_json(staging / CONFIG_NAME, config)
        if target_norm:
            metadata = {**_SAFETENSORS_METADATA, "target_norm": model.target_norm.mode}
            _save_safetensors(target_norm, staging / TARGET_NORM_NAME, metadata)
        for asset in assets:
            shutil.copyfile(asset, staging / asset.name)
            _fsync(staging / asset.name)
        _fsync(staging)
        _move_into_place(staging, out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise

    return ExportReport(
        out_dir=str(out_dir),
        weight_files=weight_files,
        tensors=len(state),
        total_size=sum(_nbytes(value, dtypes[key]) for key, value in state.items()),
        tied_lm_head=tied,
        dtype=str(weights_dtype).removeprefix("torch."),
        target_norm_file=TARGET_NORM_NAME if target_norm else None,
        assets=[asset.name for asset in assets],
        notes=_release_notes(model),
    )


def released_qwen_config(qwen_config: Qwen3VLConfig) -> dict:
    """The Qwen3-VL config as a released checkpoint's config.json holds it, which both
    transformers 4.57 (the release's) and 5.x read: the text config's RoPE settings as 4.x's
    ``rope_scaling`` (the type and the M-RoPE sections) and ``rope_theta`` beside it. 4.57 knows no
    ``rope_parameters`` (5.x's name) and fails on a config without ``rope_scaling``; 5.x reads the
    4.x names back into ``rope_parameters``. And ``tie_word_embeddings`` in the text config too:
    4.57 ties the LM head on the text config's flag (default False), 5.x on the top-level one."""
    config = json.loads(qwen_config.to_json_string(use_diff=True))
    text = config.setdefault("text_config", {})
    text["tie_word_embeddings"] = bool(qwen_config.tie_word_embeddings)
    # From the config itself: use_diff leaves out a value equal to 5.x's default.
    rope = dict(getattr(qwen_config.text_config, "rope_parameters", None) or {})
    text.pop("rope_parameters", None)
    if "rope_theta" in rope:
        text["rope_theta"] = rope.pop("rope_theta")
    text["rope_scaling"] = rope
    return config


def released_config_dict(model: FutureNavModel, dtype: torch.dtype, tied: bool) -> dict:
    """config.json as the released training script leaves it: the Qwen3-VL config with ``lam``,
    ``reference_frame``, the loss weights and ``vggt_merger_hidden_dim``, plus ``fnav_config``."""
    config = released_qwen_config(model.qwen_config)
    dtype_name = str(dtype).removeprefix("torch.")
    config["architectures"] = [RELEASED_ARCHITECTURE]
    config["dtype"] = dtype_name
    config["tie_word_embeddings"] = tied
    for sub_config in ("text_config", "vision_config"):  # as from_pretrained sets them
        config.setdefault(sub_config, {})["dtype"] = dtype_name
    config["text_config"]["tie_word_embeddings"] = tied  # 4.x ties on the text config's flag
    settings = model.config
    objectives = settings.objectives
    config.update(
        lam=float(settings.fusion_alpha),
        vggt_merger_hidden_dim=int(settings.merger_hidden_dim),
        reference_frame=settings.reference_frame,
        forward_loss_weight=objectives.forward_weight,
        inverse_loss_weight=objectives.inverse_weight,
        gen_loss_weight=objectives.gen_weight,
    )
    config[FNAV_CONFIG_KEY] = settings.to_dict()
    return config


def _split_state(model: FutureNavModel) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], bool]:
    """(weights in the released naming, target-norm buffers, whether lm_head is tied)."""
    state = dict(model.state_dict())
    target_norm = {key: state.pop(key) for key in list(state) if key.startswith("target_norm.")}
    declared = bool(model.qwen_config.tie_word_embeddings)
    head, embeddings = state.get(TIED_LM_HEAD), state.get(TIED_EMBEDDINGS)
    shared = head is not None and embeddings is not None and _same_storage(head, embeddings)
    if declared and not shared:
        # The loader would tie them and silently replace the trained lm_head.
        raise ExportError(
            f"the Qwen3-VL config says tie_word_embeddings=True but {TIED_LM_HEAD} is not "
            f"{TIED_EMBEDDINGS}; a loader would replace lm_head with the embeddings. Tie them "
            "(model.lm_head.weight = model.model.language_model.embed_tokens.weight) or set "
            "model.qwen_config.tie_word_embeddings = False"
        )
    if declared:
        del state[TIED_LM_HEAD]
    return state, target_norm, declared


def _weights_dtype(model: FutureNavModel, state: dict[str, torch.Tensor], dtype: torch.dtype | None) -> torch.dtype:
    if dtype is not None:
        if not dtype.is_floating_point:
            raise ExportError(f"dtype must be a floating dtype, got {dtype}")
        return dtype
    found: dict[torch.dtype, list[str]] = {}
    for key, value in state.items():
        if value.is_floating_point() and not key.startswith("vggt."):
            found.setdefault(value.dtype, []).append(key)
    if len(found) > 1:
        listed = "; ".join(f"{dt}: {len(keys)} tensors, e.g. {keys[0]}" for dt, keys in found.items())
        raise ExportError(
            f"backbone, merger and heads mix dtypes ({listed}); loaders put them in one dtype, so the "
            "export would not load back as it is. Pass dtype=... to export in one"
        )
    return next(iter(found)) if found else torch.float32


def _written_dtype(key: str, value: torch.Tensor, dtype: torch.dtype | None) -> torch.dtype:
    if dtype is None or key.startswith("vggt.") or not value.is_floating_point():
        return value.dtype
    return dtype


def _release_notes(model: FutureNavModel) -> list[str]:
    notes = []
    settings = model.config
    if settings.fusion_mode != "released":
        notes.append(
            f"fusion_mode {settings.fusion_mode!r}: the released model code fuses only the last streamed "
            "frame ('released'); load with fnav (load_exported) to keep this model's fusion"
        )
    if model.vggt.feature_dim != 2048 or settings.spatial != type(settings.spatial).vggt_1b():
        notes.append("spatial encoder is not VGGT-1B: the released model code cannot build it")
    if settings.target_norm != "none":
        notes.append(
            f"target_norm {settings.target_norm!r}: the heads predict normalised features; their statistics are in "
            f"{TARGET_NORM_NAME}, which only fnav reads (the policy does not need them)"
        )
    notes.append("VGGT's point/depth heads (never run) are not written; the released loader reports them missing")
    return notes


# ----------------------------------------------------------------------------- writing
def _nbytes(tensor: torch.Tensor, dtype: torch.dtype | None = None) -> int:
    return tensor.numel() * (dtype.itemsize if dtype is not None else tensor.element_size())


def _same_storage(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.device == b.device and a.untyped_storage().data_ptr() == b.untyped_storage().data_ptr()


def _plan_shards(state: dict[str, torch.Tensor], dtypes: dict[str, torch.dtype], max_bytes: int) -> list[list[str]]:
    """Keys per shard, in state-dict order, as ``save_pretrained`` splits: a new shard when the
    next tensor would pass ``max_bytes``; a tensor larger than that gets a shard of its own."""
    shards: list[list[str]] = []
    current: list[str] = []
    current_bytes = 0
    for key, value in state.items():
        size = _nbytes(value, dtypes[key])
        if size > max_bytes:
            shards.append([key])
            continue
        if current and current_bytes + size > max_bytes:
            shards.append(current)
            current, current_bytes = [], 0
        current.append(key)
        current_bytes += size
    if current or not shards:
        shards.append(current)
    return shards


def _write_weights(
    state: dict[str, torch.Tensor], dtypes: dict[str, torch.dtype], shards: list[list[str]], directory: Path
) -> list[str]:
    if len(shards) == 1:
        _save_safetensors({key: state[key] for key in shards[0]}, directory / SINGLE_WEIGHTS_NAME, dtypes=dtypes)
        return [SINGLE_WEIGHTS_NAME]
    names = [SHARD_NAME.format(index=i + 1, count=len(shards)) for i in range(len(shards))]
    weight_map = {}
    for name, keys in zip(names, shards):
        # One shard at a time in host memory.
        _save_safetensors({key: state[key] for key in keys}, directory / name, dtypes=dtypes)
        weight_map.update(dict.fromkeys(keys, name))
    index = {
        "metadata": {
            "total_parameters": sum(value.numel() for value in state.values()),
            "total_size": sum(_nbytes(value, dtypes[key]) for key, value in state.items()),
        },
        "weight_map": weight_map,
    }
    _write_json(directory / INDEX_NAME, index)
    return names


def _save_safetensors(
    tensors: dict[str, torch.Tensor], path: Path, metadata: dict | None = None,
    dtypes: dict[str, torch.dtype] | None = None,
) -> None:
    from safetensors.torch import save_file

    host: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for key, value in tensors.items():
        dtype = dtypes[key] if dtypes is not None else value.dtype
        value = value.detach().to("cpu", dtype).contiguous()
        pointer = value.untyped_storage().data_ptr()
        # safetensors refuses shared or partial storage: give such tensors their own copy.
        if pointer in seen or value.untyped_storage().nbytes() != _nbytes(value):
            value = value.clone()
        seen.add(value.untyped_storage().data_ptr())
        host[key] = value
    save_file(host, str(path), metadata=metadata or _SAFETENSORS_METADATA)
    _fsync(path)


def _write_json(path: Path, content: dict) -> None:
    path.write_text(json.dumps(content, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    _fsync(path)


def _fsync(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _move_into_place(staging: Path, out_dir: Path) -> None:
    """Renames ``staging`` to ``out_dir``. An existing ``out_dir`` (empty, or allowed by
    ``overwrite``) is first renamed aside and removed only once the new one is in place."""
    previous = None
    if out_dir.exists():
        previous = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
        os.replace(out_dir, previous)  # replaces the empty placeholder directory
    try:
        os.replace(staging, out_dir)
    except BaseException:
        if previous is not None:
            os.replace(previous, out_dir)
        raise
    _fsync(out_dir.parent)
    if previous is not None:
        shutil.rmtree(previous, ignore_errors=True)


def _asset_files(directory: Path) -> list[Path]:
    if not directory.is_dir():
        raise FileNotFoundError(f"assets_from {directory} is not a directory")
    found = [directory / name for name in ASSET_FILES if (directory / name).is_file()]
    if not found:
        raise FileNotFoundError(f"assets_from {directory} holds none of {list(ASSET_FILES)}")
    return found


# ----------------------------------------------------------------------------- loading
def exported_config(path: str | os.PathLike) -> FutureNavConfig | None:
    """The FutureNavConfig an fnav export carries in config.json (None for a released checkpoint)."""
    file = Path(path) / CONFIG_NAME
    try:
        values = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"no {CONFIG_NAME} in {path}") from None
    settings = values.get(FNAV_CONFIG_KEY)
    if settings is None:
        return None
    try:
        return FutureNavConfig.from_dict(settings)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{file}: {FNAV_CONFIG_KEY} is not a valid FutureNavConfig: {error}") from error


def exported_prompt(path: str | os.PathLike) -> dict[str, str | None]:
    """The prompt settings an fnav export of a run carries (``system_prompt``, ``user_template``),
    as keyword arguments of ``ChatTokenizer``; empty for an export without them (a released
    checkpoint): the released prompt then."""
    file = Path(path) / CONFIG_NAME
    try:
        prompt = json.loads(file.read_text(encoding="utf-8")).get(FNAV_PROMPT_KEY)
    except FileNotFoundError:
        raise FileNotFoundError(f"no {CONFIG_NAME} in {path}") from None
    if prompt is None:
        return {}
    if (not isinstance(prompt, dict) or set(prompt) != {"system_prompt", "user_template"}
            or not isinstance(prompt["user_template"], str)
            or not isinstance(prompt["system_prompt"], str | None)):
        raise ValueError(f"{file}: {FNAV_PROMPT_KEY} must be {{\"system_prompt\": text or null, "
                         f"\"user_template\": text}}, got {prompt!r}")
    return dict(prompt)


def load_exported(
    path: str | os.PathLike, config: FutureNavConfig | None = None, **from_pretrained_kwargs
) -> tuple[FutureNavModel, LoadReport]:
    """Loads an export back exactly: ``FutureNavModel.from_released_checkpoint`` with the
    exported FutureNavConfig (or ``config``), in the exported dtype, plus the target-norm
    statistics from ``fnav_target_norm.safetensors``. A released checkpoint (no ``fnav_config``)
    loads as ``from_released_checkpoint`` loads it."""
    path = Path(path)
    if config is None:
        config = exported_config(path)
    # transformers 5 loads in float32 unless told; "auto" keeps the dtype config.json names.
    from_pretrained_kwargs.setdefault("dtype", "auto")
    model, report = FutureNavModel.from_released_checkpoint(path, config, **from_pretrained_kwargs)
    _load_target_norm(model, path, report)
    return model, report


def _load_target_norm(model: FutureNavModel, path: Path, report: LoadReport) -> None:
    file = path / TARGET_NORM_NAME
    expected = {f"target_norm.{name}": buffer for name, buffer in model.target_norm.named_buffers()}
    if not file.is_file():
        if expected:
            raise CheckpointMismatchError(
                f"{path}: target_norm is {model.target_norm.mode!r} but {TARGET_NORM_NAME} is missing"
            )
        return
    from safetensors.torch import load_file

    stored = load_file(str(file))
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    misshaped = sorted(key for key in set(stored) & set(expected) if stored[key].shape != expected[key].shape)
    if missing or unexpected or misshaped:
        raise CheckpointMismatchError(
            f"{file} does not fit target_norm {model.target_norm.mode!r}: missing {missing}, "
            f"unexpected {unexpected}, misshaped {misshaped}"
        )
    with torch.no_grad():
        for key, value in stored.items():
            expected[key].copy_(value)
    report.loaded.extend(sorted(stored))
    report.notes.append(f"target_norm {model.target_norm.mode!r}: statistics from {TARGET_NORM_NAME}")


__all__ = [
    "DEFAULT_MAX_SHARD_SIZE",
    "ExportError",
    "ExportReport",
    "TARGET_NORM_NAME",
    "export_released",
    "exported_config",
    "exported_prompt",
    "load_exported",
    "parse_size",
    "released_config_dict",
    "released_qwen_config",
]
