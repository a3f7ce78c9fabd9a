"""Built datasets (MCAP shards, the mapped sample index, the manifest): made and read.

- :mod:`.operations`: whole-dataset operations, one native call each: ``build_shards``,
  ``merge`` (the parts of a partitioned build), ``verify``, ``inspect``, ``export_futurenav_json``;
- :mod:`.dataset`: ``open_dataset``, random access to a dataset's samples, episodes and frames."""

from fnav_data.shards.dataset import Dataset, open_dataset
from fnav_data.shards.operations import build_shards, export_futurenav_json, inspect, merge, verify

__all__ = ["Dataset", "build_shards", "export_futurenav_json", "inspect", "merge", "open_dataset", "verify"]
