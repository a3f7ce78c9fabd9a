"""`open_dataset`: random access to samples, episodes and frames of a built dataset."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from functools import cached_property

from fnav_data import _core
from fnav_data.errors import OutOfRangeError


class Dataset:
    """A built dataset. ``ds[i]`` is one per-step sample; every lookup is O(1) through the
    memory-mapped index and reads only the bytes it returns. Safe to use in forked workers."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self._core = _core.Dataset(self.path)

    def __len__(self) -> int:
        return len(self._core)

    def __repr__(self) -> str:
        return (
            f"Dataset({self.path!r}: {len(self)} samples, {self.num_episodes} episodes, "
            f"{self.num_frames} frames)"
        )

    @property
    def num_episodes(self) -> int:
        return self._core.num_episodes

    @property
    def num_frames(self) -> int:
        return self._core.num_frames

    @cached_property
    def manifest(self) -> dict:
        return json.loads(self._core.manifest_json())

    @property
    def built_max_history(self) -> int | None:
        """The ``max_history`` the dataset was built with (the past frames a sample's prompt shows
        at most: a build option its manifest records); None where the manifest has none."""
        built = self.manifest.get("options", {}).get("max_history")
        return None if built is None else int(built)

    def _index(self, i: int, n: int, what: str) -> int:
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise OutOfRangeError(f"{what} {i} is out of range (the dataset has {n})", what=what + "s", index=i, len=n)
        return i

    def sample(self, i: int, *, frames: bool = True, record: bool = True) -> dict:
        """Sample ``i``: its chat record (``id``, ``images``, ``conversations``; left unread with
        ``record=False``, which a loader that builds its prompts from the episode's instruction
        does: the records are most of a large set's shard bytes), ``action`` (the label) and
        ``label`` (its name), ``prev_action``, ``frame_ids`` (history, the current frame last),
        ``next_frame_id``, and with ``frames=True`` the encoded bytes of its frames (``frames``)
        in ``frame_ids`` order. Every byte read is checked against its checksum first: a mismatch
        raises :class:`fnav_data.CorruptDatasetError` naming the file, offset, sample and frame."""
        raw = self._core.sample(self._index(i, len(self), "sample"), frames=frames, record=record)
        out = json.loads(raw.pop("json")) if record else {}
        out.update(raw)
        out["label"] = _core.ACTION_NAMES[out["action"]]
        return out

    def __getitem__(self, i: int) -> dict:
        return self.sample(i)

    def episode(self, i: int) -> dict:
        """Episode ``i``: id, source (its name; ``source_index`` is its position), instruction,
        actions, frame names and ids, samples, extras."""
        raw = self._core.episode(self._index(i, self.num_episodes, "episode"))
        record = json.loads(raw.pop("json"))
        raw["source_index"] = raw.pop("source")  # keep the record's source name under `source`
        record.update(raw)
        return record

    def episodes(self) -> Iterator[dict]:
        for i in range(self.num_episodes):
            yield self.episode(i)

    def frame(self, frame_id: int) -> bytes:
        """The original encoded bytes (JPEG or PNG) of a frame, checked against its checksum."""
        return self._core.frame(frame_id)

    def sample_table(self):
        """One row per sample as a ``pyarrow.Table`` (query with pandas, polars or DuckDB)."""
        return _columns_to_table(self._core.sample_columns())

    def episode_table(self):
        """One row per episode as a ``pyarrow.Table``, with ids, sources and instructions."""
        import pyarrow as pa

        table = _columns_to_table(self._core.episode_columns())
        # The index's numeric source becomes `source_index`; `source` is the source's name.
        table = table.rename_columns(["source_index" if n == "source" else n for n in table.column_names])
        records = [json.loads(self._core.episode(i)["json"]) for i in range(self.num_episodes)]
        for name in ("episode_id", "source", "instruction", "scene_id", "trajectory_id"):
            table = table.append_column(name, pa.array([r.get(name) for r in records], pa.string()))
        return table


def _columns_to_table(columns: dict):
    import numpy as np
    import pyarrow as pa

    return pa.table({name: np.frombuffer(data, dtype=dtype) for name, (data, dtype) in columns.items()})


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Opens a dataset directory made by ``fnav-data build-shards``."""
    return Dataset(path)
