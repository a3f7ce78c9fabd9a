"""Spatial encoder (VGGT aggregator) for FutureNav.

- :mod:`.encoder`: ``VGGTSpatialEncoder``, the frozen encoder (features for fusion and targets);
- :mod:`.aggregator`, :mod:`.dinov2`, :mod:`.layers`: the VGGT aggregator, its DINOv2 patch
  embedding and the transformer blocks;
- :mod:`.config`: ``VGGTConfig`` (VGGT-1B and tiny sizes); :mod:`.preprocess`: the released
  644-pixel frames;
- :mod:`.registry`: the spatial encoders ``fnav-data encode-features`` finds by name."""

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
