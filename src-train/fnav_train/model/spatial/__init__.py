"""Spatial encoder (VGGT aggregator) for FutureNav.

- :mod:`.encoder`: ``VGGTSpatialEncoder``, the frozen encoder (features for fusion and targets);
- :mod:`.aggregator`, :mod:`.dinov2`, :mod:`.layers`: the VGGT aggregator, its DINOv2 patch
  embedding and the transformer blocks;
- :mod:`.config`: ``VGGTConfig`` (VGGT-1B and tiny sizes);
- :mod:`.registry`: the spatial encoders ``fnav-data encode-features`` finds by name.

The frames come 644 wide (``fnav_data._core.VGGT_WIDTH``) through the data core's pixel path
(``fnav_data.pixels.process_images``, ``vggt_geometry``): the loader's ``images_vggt``."""

from fnav_train.model.spatial.aggregator import StreamState, VGGTAggregator
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder

__all__ = [
    "StreamState",
    "VGGTAggregator",
    "VGGTConfig",
    "VGGTSpatialEncoder",
]
