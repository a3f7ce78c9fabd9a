"""The spatial-feature target cache: ``encode_features`` writes one, ``open_features`` reads it.

Layout, resumability and checks live in the native core (``features/<name>/``: targets.npy
float16 [frames, dim], valid.npy, checks.npy, stats.npy, meta.json); this module runs the
encoder loop: prepare frames in a thread pool while the encoder works on the previous batch.

An encoder's ``preprocess`` says what it is given (see :mod:`fnav_data.features.encoders`): ``"uint8"``
frames decoded by Pillow (resized to its ``input_size``), or ``"vggt"``: float32 ``[N, 3, H, W]``
from the native image path with the encoder's ``vggt_width``, bit for bit the ``images_vggt``
the training loader gives the model, so targets and inputs come from one pixel path.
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
from fnav_data.shards import open_dataset
from fnav_data.errors import CorruptDatasetError, EncoderOutputError, ImageError, Interrupted, OptionError

#: Frames per encoder call (``encode-features --batch``).
DEFAULT_ENCODE_BATCH = 64
#: What an encoder may declare as its ``preprocess`` (see :mod:`fnav_data.features.encoders`).
PREPROCESS = ("uint8", "vggt")


def _undecodable(ds, fid: int, error: Exception) -> CorruptDatasetError:
    return CorruptDatasetError(f"{ds.path}: frame {fid} does not decode: {error}", problem="undecodable",
                               file=ds.path, frame=fid)


def _decode_uint8(ds, fid: int, size) -> np.ndarray:
    """uint8 [H, W, 3], decoded by Pillow and resized to ``size`` (W, H) if given."""
    from PIL import Image

    data = ds.frame(fid)  # checked against its checksum
    try:
        im = Image.open(io.BytesIO(data)).convert("RGB")
        if size is not None and im.size != tuple(size):
            im = im.resize(tuple(size), Image.BILINEAR)
    except Exception as e:  # PIL raises many types; name the frame either way
        raise _undecodable(ds, fid, e) from e
    return np.asarray(im)


def _vggt_input(ds, fid: int, width: int) -> np.ndarray:
    """float32 [3, H, W]: the frame through the loader's native path (its ``images_vggt``)."""
    from fnav_data.pixels import process_images

    try:
        # A copy, so the native output buffer goes back to its pool for the next frame.
        return process_images([ds.frame(fid)], qwen=False, vggt=True, vggt_width=width)["images_vggt"][0].copy()
    except ImageError as e:
        raise _undecodable(ds, fid, e) from e


def _prepare(ds, frame_ids: range, encoder) -> list[tuple[int, np.ndarray]]:
    """The encoder's input for these frames, as runs of consecutive frames of one shape:
    ``(offset of the run in the batch, stacked array)`` (frames of different sizes are encoded
    separately, never padded together)."""
    kind = getattr(encoder, "preprocess", "uint8")
    if kind == "uint8":
        size = getattr(encoder, "input_size", None)
        arrays = [_decode_uint8(ds, fid, size) for fid in frame_ids]
    elif kind == "vggt":
        width = int(getattr(encoder, "vggt_width", _core.VGGT_WIDTH))
        arrays = [_vggt_input(ds, fid, width) for fid in frame_ids]
    else:
        raise OptionError.invalid("encoder", f"{encoder.name!r} declares preprocess {kind!r}; known: {PREPROCESS}")
    runs, start = [], 0
    for k in range(1, len(arrays) + 1):
        if k == len(arrays) or arrays[k].shape != arrays[start].shape:
            runs.append((start, np.stack(arrays[start:k])))
            start = k
    return runs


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
    A ``KeyboardInterrupt`` (Ctrl-C) raises :class:`fnav_data.errors.Interrupted` saying how many
    blocks are finished (they are kept; a rerun encodes the others).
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
    name = name or encoder.name
    writer = _core.FeatureWriter(
        dataset, name, json.dumps(spec, sort_keys=True, default=str),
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
    dim = int(encoder.feature_dim)
    try:
        with ThreadPoolExecutor(max_workers=max(1, decode_workers)) as pool:
            ahead = [pool.submit(_prepare, ds, r, encoder) for _, r, _ in batches[:2]]
            for i, (block, frames, last_in_block) in enumerate(batches):
                runs = ahead.pop(0).result()
                if i + 2 < len(batches):
                    ahead.append(pool.submit(_prepare, ds, batches[i + 2][1], encoder))
                for offset, inputs in runs:
                    run = range(frames.start + offset, frames.start + offset + len(inputs))
                    out = _as_float32(encoder(inputs), run, dim, encoder.name)
                    if out.ndim == 3:
                        writer.write_patches(run.start, out, len(run), out.shape[1])
                    else:
                        writer.write_pooled(run.start, out)
                if last_in_block:
                    writer.commit_block(block)
                if progress is not None:
                    progress.advance(len(frames))
    except KeyboardInterrupt as e:
        # Wherever it lands, the cache on disk is sound (as after a kill); this says how far it got.
        total, left = writer.num_blocks(), len(writer.pending_blocks())
        raise Interrupted(
            f"stopped while encoding feature cache `{name}`: {total - left} of {total} blocks "
            f"({block_frames} frames each) are encoded and kept, {left} left"
        ) from e
    return json.loads(writer.finish(progress=progress))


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

    # Second-order statistics (``feature_stats`` computes them): read-only arrays, each file
    # checked against the checksum meta.json records, read once per FeatureCache.

    @property
    def mean(self) -> np.ndarray:
        """float32 [dim]: the per-dimension mean of the valid targets (``stats[0]``)."""
        return self.stats[0]

    @property
    def std(self) -> np.ndarray:
        """float32 [dim]: the per-dimension standard deviation (ddof 0; ``stats[1]``)."""
        return self.stats[1]

    @property
    def covariance_meta(self) -> dict:
        """What meta.json records about the covariance (rows, ddof, eps, dataset_id, checksums);
        :class:`fnav_data.NotFoundError` until :func:`feature_stats` has computed it."""
        return json.loads(self._store.covariance_json())

    def _square(self, data: bytes) -> np.ndarray:
        return np.frombuffer(data, dtype="<f4").reshape(self.dim, self.dim)

    @cached_property
    def covariance(self) -> np.ndarray:
        """float32 [dim, dim]: the covariance of the valid targets (ddof 0, so its diagonal is
        ``std**2``)."""
        return self._square(self._store.covariance())

    @cached_property
    def whitening(self) -> np.ndarray:
        """float32 [dim, dim], symmetric: the ZCA whitening matrix ``W = V diag(1/sqrt(λ + eps)) Vᵀ``;
        ``(x - mean) @ W`` has identity covariance in the directions whose variance is well above
        eps."""
        return self._square(self._store.whitening())

    @cached_property
    def eigenvalues(self) -> np.ndarray:
        """float64 [dim]: the covariance's eigenvalues, descending."""
        return np.frombuffer(self._store.eigenvalues(), dtype="<f8")

    @cached_property
    def eigenvectors(self) -> np.ndarray:
        """float32 [dim, dim]: one unit eigenvector per row, in the order of ``eigenvalues``."""
        return self._square(self._store.eigenvectors())

    def pca(self, k: int) -> np.ndarray:
        """float32 [k, dim]: PCA-k whitening, the top k eigenvectors scaled by 1/sqrt(λ + eps);
        ``(x - mean) @ P.T`` has k uncorrelated unit-variance components."""
        return np.frombuffer(self._store.pca(int(k)), dtype="<f4").reshape(int(k), self.dim)


def open_features(dataset: str | os.PathLike, name: str) -> FeatureCache:
    """Opens ``features/<name>`` of a dataset; refuses a cache made for another dataset."""
    return FeatureCache(dataset, name)


def feature_stats(
    dataset: str | os.PathLike,
    name: str,
    *,
    eps: float = _core.DEFAULT_STATS_EPS,
    threads: int = _core.DEFAULT_STATS_THREADS,
    progress: Any = None,
) -> dict:
    """Computes the covariance of a complete cache's valid targets, its eigendecomposition and
    the ZCA whitening matrix (eigenvalues regularised by ``eps``) in the native core, and stores
    them beside ``stats.npy`` (covariance.npy, whitening.npy, eigenvalues.npy, eigenvectors.npy,
    their checksums in meta.json); returns the cache's meta.json. Every row is checked against
    its checksum as it is read; the output is the same at any ``threads`` (0: one per core).
    ``progress`` is an object with ``stage``/``advance``."""
    return json.loads(_core.feature_stats(os.fspath(dataset), name, eps=eps, threads=threads, progress=progress))
