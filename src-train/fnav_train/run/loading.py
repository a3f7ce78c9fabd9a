"""The run configuration read and written: YAML recipes (a ``base:`` chain), ``--set`` overrides,
typed conversion that says where a wrong value came from, and the saved ``RUN/config.yaml``.

>>> from fnav_train.run.loading import load_run_config, save_run_config
>>> config = load_run_config("configs/smoke-cpu.yaml", ["optim.lr=3e-4", "data.batch_size=2"])  # doctest: +SKIP
>>> save_run_config(config, "runs/smoke/config.yaml")                                          # doctest: +SKIP

Rules (the tree itself is :mod:`.schema`):

* an unknown key is an error naming its path (``optim.lrr``) and the keys that section knows;
* a value of the wrong type is an error naming its path, the type wanted and the value given;
  the one leniency is numbers written as strings for float fields (PyYAML reads ``1e-5``, without a
  dot, as a string);
* ``--set a.b=value`` overrides parse ``value`` as YAML (``3e-4``, ``true``, ``null``, ``[a, b]``);
* the loaded tree is checked by :func:`fnav_train.run.schema.check_run_config` (and, when asked,
  by :func:`fnav_train.run.paths.path_problems`) before any work; each problem names its key.

Every error is a :class:`fnav_train.run.schema.ConfigError` whose message starts with where the
value came from: the YAML file, or the ``--set`` argument.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from fnav_train.atomic import write_text
from fnav_train.run.schema import ConfigError, RunConfig, check_run_config, problems_message

__all__ = ["BASE_KEY", "load_run_config", "read_yaml_mapping", "run_config_from_dict", "run_config_to_dict",
           "save_run_config", "settings_differences"]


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
    :func:`fnav_train.run.paths.check_run_paths`). Each problem names the file or the ``--set`` its value came from.
    A file may build on another with ``base: other.yaml`` (relative to it): its values replace
    the base's key by key."""
    source = str(path) if path is not None else "defaults"
    origins = _Origins(source)
    values = _read_with_bases(Path(path), origins) if path is not None else {}
    for text in overrides:
        _apply_override(values, text, origins)
    config = _build(RunConfig, values, "", origins)
    problems = check_run_config(config)
    if not problems and check_paths:
        from fnav_train.run.paths import path_problems

        problems = path_problems(config)
    if problems:
        raise ConfigError(problems_message(problems, origins.of))
    return config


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
