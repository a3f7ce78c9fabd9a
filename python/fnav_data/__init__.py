"""fnav-data: VLN trajectories (VLN-CE, StreamVLN, per-step chat files) to MCAP shards with a
memory-mapped sample index, and fast loaders over them.

>>> import fnav_data
>>> ds = fnav_data.open_dataset("out/r2r")      # doctest: +SKIP
>>> ds[0]["conversations"][1]["value"]          # doctest: +SKIP
'MOVE_FORWARD'

Every exception is defined in :mod:`fnav_data.errors` and exported here; the facts and defaults
the core owns (action names, the prompt, pixel limits, ...) are constants of ``fnav_data._core``.
"""

from fnav_data._core import (
    ACTION_NAMES,
    DEFAULT_PROMPT,
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    __version__,
)
from fnav_data.shards import Dataset, build_shards, export_futurenav_json, inspect, merge, open_dataset, verify
from fnav_data import errors
from fnav_data.errors import *  # noqa: F403 (every exception; errors.__all__ lists them)

__all__ = [
    "ACTION_NAMES",
    "DEFAULT_PROMPT",
    "MOVE_FORWARD",
    "STOP",
    "TURN_LEFT",
    "TURN_RIGHT",
    "Dataset",
    *errors.__all__,
    "__version__",
    "build_shards",
    "merge",
    "export_futurenav_json",
    "inspect",
    "open_dataset",
    "verify",
]
