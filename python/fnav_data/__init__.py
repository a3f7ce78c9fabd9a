"""fnav-data: VLN trajectories (VLN-CE, StreamVLN, per-step chat files) to MCAP shards with a
memory-mapped sample index, and fast loaders over them.

>>> import fnav_data
>>> ds = fnav_data.open_dataset("out/r2r")      # doctest: +SKIP
>>> ds[0]["conversations"][1]["value"]          # doctest: +SKIP
'MOVE_FORWARD'
"""

from fnav_data._core import (
    ACTION_NAMES,
    DEFAULT_PROMPT,
    CorruptDatasetError,
    DatasetExistsError,
    FnavError,
    InputError,
    NotADatasetError,
    OptionError,
    __version__,
)
from fnav_data.dataset import Dataset, open_dataset
from fnav_data.ops import build_shards, export_futurenav_json, inspect, verify

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_PROMPT",
    "CorruptDatasetError",
    "Dataset",
    "DatasetExistsError",
    "FnavError",
    "InputError",
    "NotADatasetError",
    "OptionError",
    "__version__",
    "build_shards",
    "export_futurenav_json",
    "inspect",
    "open_dataset",
    "verify",
]
