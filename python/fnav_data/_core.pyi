"""Type stubs for the native extension ``fnav_data._core`` (crates/fnav-py).

Use the Python API (``fnav_data.open_dataset``, ``fnav_data.build_shards``, ...) rather than
these functions directly; they are the thin layer it calls.
"""

import os
from collections.abc import Sequence
from typing import Any, Protocol, Self, TypeAlias, final

import numpy as np
from typing_extensions import Buffer

# The runtime module's __all__ (pyo3 fills it in registration order).
__all__ = [
    "__version__",
    "ACTION_NAMES",
    "STOP",
    "MOVE_FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "NO_PREVIOUS_ACTION",
    "FORWARD_STEP_M",
    "TURN_ANGLE_DEG",
    "DEFAULT_PROMPT",
    "DEFAULT_MAX_HISTORY",
    "DEFAULT_SHARD_BYTES",
    "DEFAULT_WORKERS",
    "DEFAULT_ON_ERROR",
    "ON_ERROR_CHOICES",
    "SHARD_TRANSFER_CHOICES",
    "DEFAULT_RXR_LANGUAGES",
    "DEFAULT_BLOCK_FRAMES",
    "DEFAULT_POOL_THREADS",
    "POOLINGS",
    "DEFAULT_STATS_EPS",
    "DEFAULT_STATS_THREADS",
    "PATCH_SIZE",
    "TEMPORAL_PATCH_SIZE",
    "MERGE_SIZE",
    "QWEN3_VL_MIN_PIXELS",
    "QWEN3_VL_MAX_PIXELS",
    "IMAGE_MEAN",
    "IMAGE_STD",
    "DEFAULT_QWEN_SOURCE",
    "VGGT_WIDTH",
    "VGGT_MULTIPLE",
    "FRAME_GEOMETRY_COLUMNS",
    "RESAMPLE_PRECISION_BITS",
    "build_shards",
    "merge",
    "verify",
    "inspect",
    "export_futurenav_json",
    "record_checksum",
    "history_frames",
    "Dataset",
    "FeatureWriter",
    "FeatureStore",
    "feature_stats",
    "ImagePlan",
    "SharedSlots",
    "SlotLease",
    "decode_rgb",
    "check_image",
    "output_buffer",
    "smart_resize",
    "vggt_geometry",
    "sample_tables",
    "float_resample_taps",
    "fixed_resample_taps",
    "Permutation",
    "_permutation",
    "permute",
]

# Paths: the core takes PathBuf, which accepts str and os.PathLike[str].
_Path: TypeAlias = str | os.PathLike[str]
# A float32 buffer (PyBuffer<f32>); numpy arrays are Buffers to type checkers only on Python 3.12+.
_Float32Buffer: TypeAlias = Buffer | np.ndarray[Any, np.dtype[np.float32]]

__version__: str

# Facts and defaults the core owns (one definition each; see crates/fnav-py/src/lib.rs).
ACTION_NAMES: tuple[str, ...]
STOP: int
MOVE_FORWARD: int
TURN_LEFT: int
TURN_RIGHT: int
NO_PREVIOUS_ACTION: int
FORWARD_STEP_M: float
TURN_ANGLE_DEG: float
DEFAULT_PROMPT: str
DEFAULT_MAX_HISTORY: int
DEFAULT_SHARD_BYTES: int
DEFAULT_WORKERS: int
DEFAULT_ON_ERROR: str
ON_ERROR_CHOICES: tuple[str, ...]
SHARD_TRANSFER_CHOICES: tuple[str, ...]
DEFAULT_RXR_LANGUAGES: str
DEFAULT_BLOCK_FRAMES: int
DEFAULT_POOL_THREADS: int
POOLINGS: tuple[str, ...]
DEFAULT_STATS_EPS: float
DEFAULT_STATS_THREADS: int
PATCH_SIZE: int
TEMPORAL_PATCH_SIZE: int
MERGE_SIZE: int
QWEN3_VL_MIN_PIXELS: int
QWEN3_VL_MAX_PIXELS: int
IMAGE_MEAN: tuple[float, float, float]
IMAGE_STD: tuple[float, float, float]
DEFAULT_QWEN_SOURCE: str
VGGT_WIDTH: int
VGGT_MULTIPLE: int
FRAME_GEOMETRY_COLUMNS: tuple[str, ...]
RESAMPLE_PRECISION_BITS: int

# Exceptions are defined in fnav_data.errors; the core raises those classes.

class _Progress(Protocol):
    def stage(self, name: str, total: int) -> None: ...
    def advance(self, n: int) -> None: ...

def build_shards(
    sources: Sequence[str],
    out: _Path,
    *,
    workers: int = ...,
    shard_bytes: int = ...,
    max_history: int = ...,
    on_error: str = ...,
    overwrite: bool = False,
    part: str | None = None,
    progress: _Progress | None = None,
) -> str:
    """Builds a dataset (or part ``"i/N"`` of one); returns manifest.json's text. A signal whose
    handler raises (Ctrl-C) stops it at a safe point: ``fnav_data.errors.Interrupted``."""

def merge(
    parts: Sequence[_Path],
    out: _Path,
    *,
    shards: str = ...,
    overwrite: bool = False,
    progress: _Progress | None = None,
) -> str:
    """Joins the parts of a partitioned build; returns the merged manifest.json's text. A signal
    whose handler raises stops it: ``fnav_data.errors.Interrupted``."""

def verify(path: _Path, *, progress: _Progress | None = None) -> str:
    """Returns the verify report as JSON (``problems`` empty when sound)."""

def inspect(path: _Path) -> str:
    """Returns the inspection as JSON."""

def export_futurenav_json(path: _Path, out: _Path, *, progress: _Progress | None = None) -> int: ...

def record_checksum(data: bytes) -> int:
    """The checksum the core records for every stored record (low 32 bits of xxh3-64)."""

def history_frames(t: int, max_history: int = ...) -> list[int]:
    """The frames a sample at step ``t`` shows (the released history rule, current frame last)."""

# The classes are PyO3 classes: built by __new__ (no __init__), not subclassable (@final).

@final
class Dataset:
    def __new__(cls, path: _Path) -> Self: ...
    def __len__(self) -> int: ...
    @property
    def num_episodes(self) -> int: ...
    @property
    def num_frames(self) -> int: ...
    def manifest_json(self) -> str: ...
    def sample(self, i: int, *, frames: bool = False, record: bool = True) -> dict[str, Any]:
        """index, episode, step, action, prev_action, frame_ids, next_frame_id, shard, with
        ``record`` json (bytes), with ``frames`` the frames' bytes (``frames``); every byte read checked."""
    def episode(self, i: int) -> dict[str, Any]:
        """index, shard, source, first_frame, num_frames, first_sample, num_samples, json (bytes)."""
    def frame(self, id: int) -> bytes: ...
    def sample_columns(self) -> dict[str, tuple[bytes, str]]: ...
    def episode_columns(self) -> dict[str, tuple[bytes, str]]: ...

@final
class FeatureWriter:
    def __new__(
        cls,
        dataset: _Path,
        name: str,
        spec_json: str,
        *,
        block_frames: int = ...,
        threads: int = ...,
        overwrite: bool = False,
    ) -> Self: ...
    def meta_json(self) -> str: ...
    def num_blocks(self) -> int: ...
    def pending_blocks(self) -> list[int]: ...
    def block_range(self, block: int) -> tuple[int, int]: ...
    def write_patches(self, first: int, patches: _Float32Buffer, n: int, n_patches: int) -> None:
        """``patches``: a C-contiguous float32 buffer of shape [n, n_patches, dim]."""
    def write_pooled(self, first: int, rows: _Float32Buffer) -> None:
        """``rows``: a C-contiguous float32 buffer of shape [n, dim]."""
    def commit_block(self, block: int) -> None: ...
    def finish(self, *, progress: _Progress | None = None) -> str:
        """Statistics and ``complete`` once every block is valid; a signal whose handler raises
        stops it (``fnav_data.errors.Interrupted``), the blocks kept."""

@final
class FeatureStore:
    """Supports the buffer protocol: ``np.asarray(store)`` is the float16 [frames, dim] array,
    read-only and zero-copy."""

    def __new__(cls, dataset: _Path, name: str) -> Self: ...
    def meta_json(self) -> str: ...
    @property
    def dim(self) -> int: ...
    def valid_mask(self) -> list[bool]: ...
    def check_rows(self) -> None: ...
    def stats(self) -> tuple[bytes, bytes]: ...
    def covariance_json(self) -> str:
        """meta.json's ``covariance`` record; NotFoundError before feature_stats computed it."""
    def covariance(self) -> bytes:
        """float32 [dim, dim] little-endian, checked (so are the other matrices)."""
    def whitening(self) -> bytes: ...
    def eigenvalues(self) -> bytes:
        """float64 [dim], descending."""
    def eigenvectors(self) -> bytes:
        """float32 [dim, dim], one eigenvector per row."""
    def pca(self, k: int) -> bytes:
        """float32 [k, dim]."""
    def gather(self, frames: Sequence[int]) -> tuple[bytearray, list[bool]]: ...
    def __buffer__(self, flags: int, /) -> memoryview: ...
    def __release_buffer__(self, buffer: memoryview, /) -> None: ...

def feature_stats(
    dataset: _Path,
    name: str,
    *,
    eps: float = ...,
    threads: int = ...,
    progress: _Progress | None = None,
) -> str:
    """Covariance, eigendecomposition and whitening of a complete cache, stored beside stats.npy
    (GIL released); returns meta.json's text."""

@final
class ImagePlan:
    """One batch's output layout, read from the image headers (see fnav_data.pixels)."""

    def __new__(
        cls,
        images: Sequence[bytes],
        *,
        qwen: bool = True,
        vggt: bool = True,
        patch_size: int = ...,
        temporal_patch_size: int = ...,
        merge_size: int = ...,
        min_pixels: int = ...,
        max_pixels: int = ...,
        image_mean: Sequence[float] = ...,
        image_std: Sequence[float] = ...,
        qwen_source: str = ...,
        vggt_width: int = ...,
        threads: int = 1,
        dtype: str = "float32",
    ) -> Self: ...
    @property
    def pixel_values_shape(self) -> tuple[int, int]: ...
    @property
    def images_vggt_shape(self) -> list[int]: ...
    @property
    def frame_geometry(self) -> bytes:
        """Per image, FRAME_GEOMETRY_COLUMNS as int64 bytes (``[n, 8]``), for ``dtype="uint8"``."""
    @property
    def pixel_values_nbytes(self) -> int: ...
    @property
    def images_vggt_nbytes(self) -> int: ...
    @property
    def nbytes(self) -> int:
        """Output memory the batch needs: pixel_values at 0, images_vggt at ``images_vggt_at``."""
    @property
    def images_vggt_at(self) -> int: ...
    @property
    def image_grid_thw(self) -> bytes: ...
    def fill(self, images: Sequence[bytes], out: _OutputBuffer | SlotLease) -> None:
        """Decodes into fnav output memory nothing views (GIL released, exclusive while it runs)."""

# Not a module attribute at runtime: only output_buffer() makes one.
@final
class _OutputBuffer:
    """Writable, page-aligned output memory (buffer protocol); counts its views."""

    def __len__(self) -> int: ...
    def __buffer__(self, flags: int, /) -> memoryview: ...
    def __release_buffer__(self, buffer: memoryview, /) -> None: ...

def output_buffer(nbytes: int) -> _OutputBuffer:
    """Writable, page-aligned output memory, reused from dropped buffers of the same size."""

@final
class SharedSlots:
    """Shared memory for batches made in forked DataLoader workers (see fnav_data.loader.batches)."""

    def __new__(cls, slots: int, slot_bytes: int) -> Self: ...
    @property
    def slots(self) -> int: ...
    @property
    def slot_bytes(self) -> int: ...
    def claim(self, nbytes: int) -> SlotLease | None: ...
    def receive(self, slot: int, generation: int, pid: int) -> _SlotMemory: ...
    def status(self, slot: int) -> tuple[int, int]: ...

@final
class SlotLease:
    """A claimed slot's writable memory (buffer protocol), in the claiming process only. Made by
    SharedSlots.claim, not constructible."""

    @property
    def slot(self) -> int: ...
    @property
    def generation(self) -> int: ...
    @property
    def address(self) -> int: ...
    def abandon(self) -> None: ...
    def __len__(self) -> int: ...
    def __buffer__(self, flags: int, /) -> memoryview: ...
    def __release_buffer__(self, buffer: memoryview, /) -> None: ...

# Not a module attribute at runtime: only SharedSlots.receive() makes one.
@final
class _SlotMemory:
    """A received slot's memory in the main process; handed back when dropped."""

    def __len__(self) -> int: ...
    def __buffer__(self, flags: int, /) -> memoryview: ...
    def __release_buffer__(self, buffer: memoryview, /) -> None: ...

def smart_resize(
    height: int, width: int, factor: int = ..., min_pixels: int = ..., max_pixels: int = ...
) -> tuple[int, int]: ...
def vggt_geometry(height: int, width: int, vggt_width: int = ...) -> tuple[int, int, int, int]: ...
def check_image(image: bytes) -> tuple[str, int, int]: ...
def decode_rgb(image: bytes) -> tuple[bytes, int, int]: ...
def sample_tables(image_mean: Sequence[float] = ..., image_std: Sequence[float] = ...) -> tuple[bytes, bytes]:
    """float32 bytes of the Frame source's [3, 256] pixel_values table and images_vggt's [256] one."""
def fixed_resample_taps(in_size: int, out_size: int) -> tuple[list[int], list[int], int, bytes]:
    """Pillow's 8-bit resample taps: (starts, counts, ksize, int32 weights [out_size, ksize])."""

def float_resample_taps(in_size: int, out_size: int) -> tuple[list[int], list[int], int, bytes]:
    """(starts, counts, ksize, float32 weights [out_size, ksize]) of the float resample of one axis."""

@final
class Permutation:
    """A keyed permutation of range(n) with O(1) memory (see fnav_data.loader.sampler)."""

    def __new__(cls, n: int, seed: int, epoch: int, *, block_size: int = 1, shuffle: bool = True) -> Self: ...
    def __len__(self) -> int: ...
    def __getitem__(self, position: int, /) -> int: ...
    def take(self, positions: Sequence[int]) -> list[int]: ...
    def progression(self, start: int, step: int, count: int) -> list[int]: ...

def _permutation(n: int, seed: int, epoch: int, block_size: int, shuffle: bool) -> Permutation:
    """Positional constructor used by pickling (Permutation.__reduce__)."""

def permute(seed: int, epoch: int, n: int, positions: Sequence[int], *, block_size: int = 1) -> list[int]: ...
