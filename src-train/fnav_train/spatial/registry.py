"""Spatial encoders that ``fnav-data encode-features`` can run, found by name.

The data package discovers builders through the ``fnav.feature_encoders`` entry-point group
(see pyproject.toml), so it never imports the trainer directly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from .config import VGGTConfig
from .encoder import VGGTSpatialEncoder
from .preprocess import preprocess_frames_644


class VGGTFeatureEncoder:
    """Turns frames into pooled spatial targets: ``uint8 [N, H, W, 3] -> float32 [N, D]``."""

    name = "vggt"

    def __init__(self, encoder: VGGTSpatialEncoder, device: str | torch.device = "cpu"):
        self.encoder = encoder.to(device)
        self.device = torch.device(device)

    @property
    def feature_dim(self) -> int:
        return self.encoder.feature_dim

    def metadata(self) -> dict:
        """What the feature store records next to the features."""
        return {
            "encoder": self.name,
            "layer": self.encoder.config.feature_layer,
            "input_size": "width 644, height rounded to a multiple of 14, centre crop <= 644",
            "pooling": "mean over patch tokens, each frame encoded alone",
            "feature_dim": self.feature_dim,
            "config": self.encoder.config.to_dict(),
        }

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        tensor = torch.from_numpy(np.ascontiguousarray(frames))
        tensor = preprocess_frames_644(tensor).to(self.device)
        return self.encoder.pooled_features(tensor).float().cpu().numpy()


def build_vggt_feature_encoder(
    weights: str | Path | None = None,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    config: VGGTConfig | None = None,
) -> VGGTFeatureEncoder:
    """VGGT-1B from a local weights file (``weights=None`` gives random weights, for tests)."""
    encoder = VGGTSpatialEncoder(config)
    if weights is not None:
        encoder.load_weights(weights)
    return VGGTFeatureEncoder(encoder.to(dtype), device)


FEATURE_ENCODERS: dict[str, Callable[..., VGGTFeatureEncoder]] = {"vggt": build_vggt_feature_encoder}


def get_feature_encoder(name: str, **options) -> VGGTFeatureEncoder:
    if name not in FEATURE_ENCODERS:
        raise KeyError(f"unknown feature encoder {name!r}; known: {sorted(FEATURE_ENCODERS)}")
    return FEATURE_ENCODERS[name](**options)
