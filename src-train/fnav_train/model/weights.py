"""Reading state dicts from local files and loading them strictly, with useful errors."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from fnav_train.errors import FnavTrainError


class CheckpointMismatchError(FnavTrainError, ValueError):
    """A state dict does not fit the module: lists every missing, unexpected or misshaped key."""


@dataclass
class LoadReport:
    source: str
    loaded: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    absent_optional: list[str] = field(default_factory=list)
    #: Settings in force that the weights depend on, and where each came from.
    notes: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        return (
            f"{self.source}: loaded {len(self.loaded)} tensors, ignored {len(self.ignored)}"
            + (f" ({_preview(self.ignored)})" if self.ignored else "")
            + "".join(f"; {note}" for note in self.notes)
        )


def _preview(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def weight_files(path: Path) -> list[Path]:
    """The weight files of ``path``: the file itself, a directory's shards (by its index) or its one
    ``model.safetensors`` / ``pytorch_model.bin`` / ``model.pt``."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"no checkpoint at {path} (expected a weights file or a directory)")
    for index_name in ("model.safetensors.index.json", "pytorch_model.bin.index.json"):
        index = path / index_name
        if index.is_file():
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
            return [path / shard for shard in shards]
    for single in ("model.safetensors", "pytorch_model.bin", "model.pt"):
        if (path / single).is_file():
            return [path / single]
    found = sorted(p.name for p in path.iterdir())
    raise FileNotFoundError(f"{path} holds no model.safetensors, shard index, pytorch_model.bin or model.pt; "
                            f"found: {found}")


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a local ``.safetensors`` / ``.bin`` / ``.pt`` file or a (sharded) model directory."""
    state: dict[str, torch.Tensor] = {}
    for file in weight_files(Path(path)):
        if file.suffix == ".safetensors":
            from safetensors.torch import load_file

            part = load_file(str(file))
        else:
            part = torch.load(str(file), map_location="cpu", weights_only=True)
            if isinstance(part, Mapping) and "state_dict" in part and isinstance(part["state_dict"], Mapping):
                part = part["state_dict"]
        state.update(part)
    return state


def load_tensors_with_prefixes(path: str | Path, prefixes: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """Only the tensors whose names start with one of ``prefixes`` (from safetensors shards, the
    other tensors are not read: a checkpoint's backbone is not read twice)."""
    files = weight_files(Path(path))
    if not all(file.suffix == ".safetensors" for file in files):
        state = load_state_dict_file(path)
        return {key: value for key, value in state.items() if key.startswith(prefixes)}
    from safetensors import safe_open

    state: dict[str, torch.Tensor] = {}
    for file in files:
        with safe_open(str(file), framework="pt") as handle:
            for key in handle.keys():
                if key.startswith(prefixes):
                    state[key] = handle.get_tensor(key)
    return state


def load_into_module(
    module: nn.Module,
    state: Mapping[str, torch.Tensor],
    *,
    ignored_prefixes: Iterable[str] = (),
    optional_keys: Iterable[str] = (),
    source: str = "state dict",
) -> LoadReport:
    """Copy ``state`` into ``module``; every module key must be present with the same shape.

    Keys under ``ignored_prefixes`` are dropped (and reported); ``optional_keys`` may be absent
    (e.g. an ``lm_head.weight`` tied to the embeddings and not saved).
    """
    ignored_prefixes = tuple(ignored_prefixes)
    optional = set(optional_keys)
    expected = module.state_dict()
    ignored = sorted(key for key in state if key.startswith(ignored_prefixes))
    provided = {key: value for key, value in state.items() if not key.startswith(ignored_prefixes)}

    missing = sorted(key for key in expected if key not in provided and key not in optional)
    unexpected = sorted(key for key in provided if key not in expected)
    misshaped = sorted(
        f"{key}: checkpoint {tuple(provided[key].shape)} vs model {tuple(expected[key].shape)}"
        for key in provided
        if key in expected and tuple(provided[key].shape) != tuple(expected[key].shape)
    )
    if missing or unexpected or misshaped:
        lines = [f"{source} does not match {type(module).__name__}:"]
        if missing:
            lines.append(f"  missing {len(missing)} keys: {_preview(missing, 20)}")
        if unexpected:
            lines.append(f"  unexpected {len(unexpected)} keys: {_preview(unexpected, 20)}")
        if misshaped:
            lines.append(f"  {len(misshaped)} shape mismatches: {_preview(misshaped, 20)}")
        raise CheckpointMismatchError("\n".join(lines))

    module.load_state_dict(provided, strict=False, assign=False)
    return LoadReport(
        source=source,
        loaded=sorted(provided),
        ignored=ignored,
        absent_optional=sorted(optional - set(provided)),
    )
