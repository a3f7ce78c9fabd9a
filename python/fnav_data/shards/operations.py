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
    part: str | None = None,
    progress: Any = None,
) -> dict:
    """Builds a dataset from ``KIND:PATH[,key=value...]`` sources; returns its manifest.

    ``workers=0`` uses one thread per core; the output is byte-identical at any worker count.
    An existing dataset in ``out`` is refused (:class:`fnav_data.DatasetExistsError`) unless
    ``overwrite=True``.
    ``part="i/N"`` builds part ``i`` of ``N`` (0-based): every part reads all the inputs, then
    checks and writes only its own run of whole trajectories (balanced by frames). Each part is a
    dataset of its own; :func:`merge` joins all ``N`` into the dataset one build would make.
    ``progress`` is an object with ``stage(name, total)`` and ``advance(n)`` (see the CLI).
    Ctrl-C (a signal handler that raises) stops it at a safe point and raises
    :class:`fnav_data.Interrupted`; a stopped or failed build (a full disk) removes what it wrote.
    """
    manifest = _core.build_shards(
        [str(s) for s in sources],
        os.fspath(out),
        workers=workers,
        shard_bytes=shard_bytes,
        max_history=max_history,
        on_error=on_error,
        overwrite=overwrite,
        part=part,
        progress=progress,
    )
    return json.loads(manifest)


def merge(
    parts: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    shards: str = _core.SHARD_TRANSFER_CHOICES[0],
    overwrite: bool = False,
    progress: Any = None,
) -> dict:
    """Joins the parts of a partitioned build (``build_shards(..., part="i/N")``, given in any
    order) into one dataset; returns its manifest. It holds the same samples in the same order,
    with the same frames and records, as one build of all the inputs. Shards are hard-linked
    (``shards="link"``, no bytes copied; the parts may be deleted afterwards) or copied
    (``shards="copy"``, for another file system); only the index is rewritten. Parts of other
    builds, a missing or repeated part, a whole dataset, or an output that is, holds or lies
    inside a part raise :class:`fnav_data.OptionError`; a part's shard that does not match its
    manifest's size or checksum raises :class:`fnav_data.CorruptDatasetError` naming the shard and
    its part. Both before anything is written. Ctrl-C raises :class:`fnav_data.Interrupted`; a
    stopped or failed merge (a full disk) removes what it wrote, and never writes to the parts.
    """
    manifest = _core.merge([os.fspath(p) for p in parts], os.fspath(out), shards=shards,
                           overwrite=overwrite, progress=progress)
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
