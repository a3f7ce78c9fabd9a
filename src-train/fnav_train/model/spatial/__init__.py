"""Spatial encoder (VGGT aggregator) for FutureNav."""

from fnav_train.model.spatial.aggregator import StreamState, VGGTAggregator
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder
from fnav_train.model.spatial.preprocess import preprocess_frames_644, released_frame_size

__all__ = [
    "StreamState",
    "VGGTAggregator",
    "VGGTConfig",
    "VGGTSpatialEncoder",
    "preprocess_frames_644",
    "released_frame_size",
]
