"""The spatial-feature target cache: ``encode_features`` writes one, ``open_features`` reads it.

Layout, resumability and checks live in the native core (``features/<name>/``: targets.npy
float16 [frames, dim], valid.npy, stats.npy, meta.json); this module runs the encoder loop:
decode frames in a thread pool while the encoder works on the previous batch.
"""

from __future__ import annotations

import io
import json
import os
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from typing import Any

import numpy as np

from fnav_data import _core
from fnav_data.dataset import open_dataset
from fnav_data.errors import CorruptDatasetError, EncoderOutputError, OptionError

#: Frames per encoder call (``encode-features --batch``).
DEFAULT_ENCODE_BATCH = 64


def _decode(ds, frame_ids: range, size) -> np.ndarray:
    from PIL import Image

    images = []
    for fid in frame_ids:
        data = ds.frame(fid)  # checked against its checksum
        try:
            im = Image.open(io.BytesIO(data))
            im = im.convert("RGB")
            if size is not None and im.size != tuple(size):
                im = im.resize(tuple(size), Image.BILINEAR)
        except Exception as e:  # PIL raises many types; name the frame either way
            raise CorruptDatasetError(f"{ds.path}: frame {fid} does not decode: {e}", problem="undecodable",
                                      file=ds.path, frame=fid) from e
        images.append(np.asarray(im))
    shapes = {a.shape for a in images}
    if len(shapes) > 1:
        raise EncoderOutputError(
            f"frames {frame_ids.start}..{frame_ids.stop - 1} have different sizes {sorted(shapes)}; "
            "give the encoder an input_size"
        )
    return np.stack(images)


def _as_float32(out: Any, frames: range, dim: int, encoder: str) -> np.ndarray:
    if hasattr(out, "detach"):  # a torch tensor
        out = out.detach().float().cpu().numpy()
    out = np.asarray(out)
    where = f"encoder {encoder!r} on frames {frames.start}..{frames.stop - 1}"
    if out.dtype.kind != "f":
        raise EncoderOutputError(f"{where} returned dtype {out.dtype}; expected floating point")
    n = len(frames)
    if not (out.ndim in (2, 3) and out.shape[0] == n and out.shape[-1] == dim):
        raise EncoderOutputError(f"{where} returned shape {tuple(out.shape)}; expected [{n}, P, {dim}] or [{n}, {dim}]")
    return np.ascontiguousarray(out, dtype=np.float32)


def encode_features(
    dataset: str | os.PathLike,
    encoder: Any,
    *,
    name: str | None = None,
    batch: int = DEFAULT_ENCODE_BATCH,
    block_frames: int = _core.DEFAULT_BLOCK_FRAMES,
    threads: int = _core.DEFAULT_POOL_THREADS,
    decode_workers: int = 2,
    overwrite: bool = False,
    progress: Any = None,
) -> dict:
    """Encodes every frame of a dataset not yet in the cache; returns the cache's meta.json.

    Resumable: finished blocks are skipped on a rerun; a killed run never leaves a block marked
    valid whose rows are not on disk. ``progress`` is an object with ``stage``/``advance``.
    """
    if batch < 1:
        raise OptionError.invalid("batch", f"must be at least 1, not {batch}")
    dataset = os.fspath(dataset)
    ds = open_dataset(dataset)
    meta = encoder.metadata() if hasattr(encoder, "metadata") else {}
    pooling = getattr(encoder, "pooling", "mean")
    spec = {
        "encoder": encoder.name,
        "layer": str(meta.get("layer", "")),
        "input": meta,
        "pooling": pooling,
        "dim": int(encoder.feature_dim),
    }
    writer = _core.FeatureWriter(
        dataset, name or encoder.name, json.dumps(spec, sort_keys=True, default=str),
        block_frames=block_frames, threads=threads, overwrite=overwrite,
    )
    pending = writer.pending_blocks()
    batches = []
    for block in pending:
        start, end = writer.block_range(block)
        for first in range(start, end, batch):
            batches.append((block, range(first, min(first + batch, end)), first + batch >= end))
    if progress is not None:
        progress.stage("encoding frames", sum(len(r) for _, r, _ in batches))
    size = getattr(encoder, "input_size", None)
    dim = int(encoder.feature_dim)
    with ThreadPoolExecutor(max_workers=max(1, decode_workers)) as pool:
        ahead = [pool.submit(_decode, ds, r, size) for _, r, _ in batches[:2]]
        for i, (block, frames, last_in_block) in enumerate(batches):
            decoded = ahead.pop(0).result()
            if i + 2 < len(batches):
                ahead.append(pool.submit(_decode, ds, batches[i + 2][1], size))
            out = _as_float32(encoder(decoded), frames, dim, encoder.name)
            if out.ndim == 3:
                writer.write_patches(frames.start, out, len(frames), out.shape[1])
            else:
                writer.write_pooled(frames.start, out)
            if last_in_block:
                writer.commit_block(block)
            if progress is not None:
                progress.advance(len(frames))
    return json.loads(writer.finish())


class FeatureCache:
    """A feature cache opened for reading. ``gather`` copies a batch of rows, each checked against
    its checksum; ``targets`` is the whole float16 [frames, dim] array as a read-only, zero-copy
    numpy view of the mapped file, whose valid rows are all checked once when it is first asked
    for (a pass over the file)."""

    def __init__(self, dataset: str | os.PathLike, name: str):
        self.dataset = os.fspath(dataset)
        self.name = name
        self._store = _core.FeatureStore(self.dataset, name)
        self.meta = json.loads(self._store.meta_json())

    @property
    def dim(self) -> int:
        return self._store.dim

    @cached_property
    def targets(self) -> np.ndarray:
        self._store.check_rows()
        return np.asarray(self._store)

    @cached_property
    def valid(self) -> np.ndarray:
        return np.array(self._store.valid_mask(), dtype=bool)

    def gather(self, frame_ids) -> tuple[np.ndarray, np.ndarray]:
        """float16 [n, dim] rows (zeros where invalid, writeable) and the bool validity mask. A row
        that fails its checksum raises :class:`fnav_data.CorruptDatasetError` naming the file,
        offset and frame."""
        ids = [int(i) for i in frame_ids]
        data, mask = self._store.gather(ids)
        return np.frombuffer(data, dtype=np.float16).reshape(len(ids), self.dim), np.array(mask, dtype=bool)

    @cached_property
    def stats(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension (mean, std) of the valid targets, for optional normalisation (a complete
        cache only; checked against its checksum)."""
        mean, std = self._store.stats()
        return np.frombuffer(mean, dtype="<f4"), np.frombuffer(std, dtype="<f4")


def open_features(dataset: str | os.PathLike, name: str) -> FeatureCache:
    """Opens ``features/<name>`` of a dataset; refuses a cache made for another dataset."""
    return FeatureCache(dataset, name)
