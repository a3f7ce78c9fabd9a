"""Spatial encoder (VGGT aggregator) for FutureNav."""

from .aggregator import StreamState, VGGTAggregator
from .config import VGGTConfig
from .encoder import VGGTSpatialEncoder
from .preprocess import preprocess_frames_644, released_frame_size

__all__ = [
    "StreamState",
    "VGGTAggregator",
    "VGGTConfig",
    "VGGTSpatialEncoder",
    "preprocess_frames_644",
    "released_frame_size",
]
