"""Whole-dataset operations: build, verify, inspect, export. Each calls the native core once
with the GIL released; results come back as plain Python data."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import Any

from fnav_data import _core


def build_shards(
    sources: Sequence[str],
    out: str | os.PathLike,
    *,
    workers: int = _core.DEFAULT_WORKERS,
    shard_bytes: int = _core.DEFAULT_SHARD_BYTES,
    max_history: int = _core.DEFAULT_MAX_HISTORY,
    on_error: str = _core.DEFAULT_ON_ERROR,
    overwrite: bool = False,
    progress: Any = None,
) -> dict:
    """Builds a dataset from ``KIND:PATH[,key=value...]`` sources; returns its manifest.

    ``workers=0`` uses one thread per core; the output is byte-identical at any worker count.
    An existing dataset in ``out`` is refused (:class:`fnav_data.DatasetExistsError`) unless
    ``overwrite=True``.
    ``progress`` is an object with ``stage(name, total)`` and ``advance(n)`` (see the CLI).
    """
    manifest = _core.build_shards(
        [str(s) for s in sources],
        os.fspath(out),
        workers=workers,
        shard_bytes=shard_bytes,
        max_history=max_history,
        on_error=on_error,
        overwrite=overwrite,
        progress=progress,
    )
    return json.loads(manifest)


def verify(path: str | os.PathLike, *, progress: Any = None) -> dict:
    """Checks every checksum, chunk CRC and index entry; ``report["problems"]`` is empty when sound."""
    return json.loads(_core.verify(os.fspath(path), progress=progress))


def inspect(path: str | os.PathLike) -> dict:
    """Sources, counts, bytes, action histogram, episode lengths, shards and skipped episodes."""
    return json.loads(_core.inspect(os.fspath(path)))


def export_futurenav_json(path: str | os.PathLike, out: str | os.PathLike, *, progress: Any = None) -> int:
    """Writes the per-step JSON list the released FutureNav/JanusVLN loader reads; returns the count."""
    return _core.export_futurenav_json(os.fspath(path), os.fspath(out), progress=progress)
