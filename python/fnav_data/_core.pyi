"""Type stubs for the native extension ``fnav_data._core`` (crates/fnav-py).

Use the Python API (``fnav_data.open_dataset``, ``fnav_data.build_shards``, ...) rather than
these functions directly; they are the thin layer it calls.
"""

from typing import Any, Protocol, Sequence

__version__: str
ACTION_NAMES: list[str]
DEFAULT_PROMPT: str

class FnavError(Exception): ...

class InputError(FnavError):
    problem: str
    file: str
    record: str | None
    field: str | None

class DatasetExistsError(FnavError): ...
class NotADatasetError(FnavError): ...
class CorruptDatasetError(FnavError): ...
class OptionError(FnavError): ...

class _Progress(Protocol):
    def stage(self, name: str, total: int) -> None: ...
    def advance(self, n: int) -> None: ...

def build_shards(
    sources: list[str],
    out: str,
    *,
    workers: int = 0,
    shard_bytes: int = ...,
    max_history: int = 8,
    on_error: str = "fail",
    overwrite: bool = False,
    progress: _Progress | None = None,
) -> str:
    """Builds a dataset; returns manifest.json's text."""

def verify(path: str, *, progress: _Progress | None = None) -> str:
    """Returns the verify report as JSON (``problems`` empty when sound)."""

def inspect(path: str) -> str:
    """Returns the inspection as JSON."""

def export_futurenav_json(path: str, out: str, *, progress: _Progress | None = None) -> int: ...

class Dataset:
    def __init__(self, path: str) -> None: ...
    def __len__(self) -> int: ...
    @property
    def num_episodes(self) -> int: ...
    @property
    def num_frames(self) -> int: ...
    def manifest_json(self) -> str: ...
    def sample(self, i: int) -> dict[str, Any]:
        """index, episode, step, action, prev_action, frame_ids, next_frame_id, shard, json (bytes)."""
    def episode(self, i: int) -> dict[str, Any]:
        """index, shard, source, first_frame, num_frames, first_sample, num_samples, json (bytes)."""
    def frame(self, id: int) -> bytes: ...
    def frames(self, ids: Sequence[int]) -> list[bytes]: ...
    def sample_columns(self) -> dict[str, tuple[bytes, str]]: ...
    def episode_columns(self) -> dict[str, tuple[bytes, str]]: ...

class FeatureWriter:
    def __init__(
        self,
        dataset: str,
        name: str,
        spec_json: str,
        *,
        block_frames: int = 4096,
        threads: int = 0,
        overwrite: bool = False,
    ) -> None: ...
    def meta_json(self) -> str: ...
    def pending_blocks(self) -> list[int]: ...
    def block_range(self, block: int) -> tuple[int, int]: ...
    def write_patches(self, first: int, patches: Any, n: int, n_patches: int) -> None:
        """``patches``: a C-contiguous float32 buffer of shape [n, n_patches, dim]."""
    def write_pooled(self, first: int, rows: Any) -> None:
        """``rows``: a C-contiguous float32 buffer of shape [n, dim]."""
    def commit_block(self, block: int) -> None: ...
    def finish(self) -> str: ...

class FeatureStore:
    """Supports the buffer protocol: ``np.asarray(store)`` is the float16 [frames, dim] array,
    read-only and zero-copy."""

    def __init__(self, dataset: str, name: str) -> None: ...
    def meta_json(self) -> str: ...
    @property
    def dim(self) -> int: ...
    def valid_mask(self) -> list[bool]: ...
    def gather(self, frames: Sequence[int]) -> tuple[bytearray, list[bool]]: ...

def process_images(
    images: Sequence[bytes],
    *,
    qwen: bool = True,
    vggt: bool = True,
    patch_size: int = 16,
    temporal_patch_size: int = 2,
    merge_size: int = 2,
    min_pixels: int = 65536,
    max_pixels: int = 16777216,
    image_mean: Sequence[float] = (0.5, 0.5, 0.5),
    image_std: Sequence[float] = (0.5, 0.5, 0.5),
    qwen_source: str = "frame",
    vggt_width: int = 644,
    threads: int = 1,
) -> dict[str, Any]:
    """Decodes, resizes, normalises and patchifies a batch; buffers + shapes (see fnav_data.pixels)."""

def smart_resize(
    height: int, width: int, factor: int = 32, min_pixels: int = 65536, max_pixels: int = 16777216
) -> tuple[int, int]: ...
def decode_rgb(image: bytes) -> tuple[bytes, int, int]: ...

class Permutation:
    """A keyed permutation of range(n) with O(1) memory (see fnav_data.sampler)."""

    def __init__(self, n: int, seed: int, epoch: int, *, block_size: int = 1, shuffle: bool = True) -> None: ...
    def __len__(self) -> int: ...
    def __getitem__(self, position: int) -> int: ...
    def take(self, positions: Sequence[int]) -> list[int]: ...
    def progression(self, start: int, step: int, count: int) -> list[int]: ...

def permute(seed: int, epoch: int, n: int, positions: Sequence[int], *, block_size: int = 1) -> list[int]: ...
