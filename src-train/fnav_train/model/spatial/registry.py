"""Spatial encoders that ``fnav-data encode-features`` can run, found by name.

The data package discovers builders through the ``fnav.feature_encoders`` entry-point group
(see pyproject.toml), so it never imports the trainer directly.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from fnav_data._core import VGGT_WIDTH
from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.encoder import VGGTSpatialEncoder


class VGGTFeatureEncoder:
    """Turns frames into pooled spatial targets: ``float32 [N, 3, H, W] -> float32 [N, D]``.

    ``preprocess = "vggt"``: fnav-data gives it each frame through the native image path with
    ``vggt_width``, bit for bit the ``images_vggt`` the training loader gives the model, so the
    targets are computed from exactly the pixels the inputs are.
    """

    name = "vggt"
    preprocess = "vggt"
    vggt_width = VGGT_WIDTH

    def __init__(self, encoder: VGGTSpatialEncoder, device: str | torch.device = "cpu", vggt_width: int | None = None):
        self.encoder = encoder.to(device)
        self.device = torch.device(device)
        if vggt_width is not None:
            self.vggt_width = int(vggt_width)

    @property
    def feature_dim(self) -> int:
        return self.encoder.feature_dim

    def metadata(self) -> dict:
        """What the feature store records next to the features."""
        return {
            "encoder": self.name,
            "layer": self.encoder.config.feature_layer,
            "input_size": (
                f"width {self.vggt_width}, height rounded to a multiple of 14, centre crop <= {self.vggt_width}"
            ),
            "preprocess": "fnav_data native image path (Pillow-exact bicubic), as the loader's images_vggt",
            "compute_dtype": str(self.encoder.compute_dtype or torch.float32).removeprefix("torch."),
            "pooling": "mean over patch tokens, each frame encoded alone",
            "feature_dim": self.feature_dim,
            "config": self.encoder.config.to_dict(),
        }

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        tensor = torch.from_numpy(np.ascontiguousarray(frames, dtype=np.float32)).to(self.device)
        if tensor.ndim != 4 or tensor.shape[1] != 3:
            raise ValueError(f"the vggt encoder takes float32 [N, 3, H, W] frames, got {tuple(tensor.shape)}")
        return self.encoder.pooled_features(tensor).float().cpu().numpy()


def build_vggt_feature_encoder(
    weights: str | Path | None = None,
    device: str = "cpu",
    dtype: torch.dtype | str | None = None,
    config: VGGTConfig | None = None,
    size: str = "1b",
    vggt_width: int | None = None,
) -> VGGTFeatureEncoder:
    """VGGT from a local weights file (``weights=None`` gives random weights, for tests).

    ``size``: ``1b`` (VGGT-1B, frames ``vggt_width`` 518 wide) or ``tiny`` (the tiny model's
    encoder, 56 wide; its weights from ``fnav-train spatial-weights``), unless ``config`` is given.
    Weights stay float32; ``dtype`` is the autocast dtype (default: bfloat16 on a CUDA device
    that supports it, as the release runs VGGT, else float32)."""
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype)
    if dtype is None:
        cuda = str(device).startswith("cuda") and torch.cuda.is_available()
        dtype = torch.bfloat16 if cuda and torch.cuda.is_bf16_supported() else torch.float32
    if config is None:
        config = spatial_config(size)
    encoder = VGGTSpatialEncoder(config, compute_dtype=dtype)
    if weights is not None:
        encoder.load_weights(weights)
    if vggt_width is None and size == "tiny":
        vggt_width = config.img_size
    return VGGTFeatureEncoder(encoder, device, vggt_width)


SPATIAL_SIZES = ("1b", "tiny")


def spatial_config(size: str) -> VGGTConfig:
    """The spatial encoder's architecture by name: ``1b`` (VGGT-1B) or ``tiny``."""
    if size == "1b":
        return VGGTConfig.vggt_1b()
    if size == "tiny":
        return VGGTConfig.tiny()
    raise ValueError(f"size must be one of {', '.join(SPATIAL_SIZES)}, got {size!r}")


def write_random_weights(path: str | Path, size: str = "tiny", seed: int = 0) -> Path:
    """Random VGGT-architecture weights (``aggregator.*``, what ``load_weights`` reads) from
    ``seed``: one frozen spatial encoder that both ``encode-features --encoder vggt`` (the
    targets) and the model (``model.spatial_weights``) load, as FutureNav shares VGGT-1B."""
    from safetensors.torch import save_file

    with torch.random.fork_rng(devices=[]):  # the caller's random stream is left as it was
        torch.manual_seed(seed)
        encoder = VGGTSpatialEncoder(spatial_config(size))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in encoder.state_dict().items()}, str(path),
              metadata={"fnav": f"random VGGT-{size} weights, seed {seed}"})
    return path


FEATURE_ENCODERS: dict[str, Callable[..., VGGTFeatureEncoder]] = {"vggt": build_vggt_feature_encoder}


def get_feature_encoder(name: str, **options) -> VGGTFeatureEncoder:
    if name not in FEATURE_ENCODERS:
        raise KeyError(f"unknown feature encoder {name!r}; known: {sorted(FEATURE_ENCODERS)}")
    return FEATURE_ENCODERS[name](**options)
