"""Shape settings of the VGGT aggregator (the frozen spatial encoder)."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class VGGTConfig:
    """Sizes of a VGGT aggregator.

    Defaults are VGGT-1B (facebook/VGGT-1B): a DINOv2 ViT-L/14 with 4 registers as patch
    embedding, then 24 frame-attention and 24 global-attention blocks of width 1024.
    Each aggregator layer outputs ``[frame tokens; global tokens]``, i.e. ``2 * embed_dim``.
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    rope_frequency: float = 100.0
    layer_scale_init: float = 0.01
    # The DINOv2 patch-embedding backbone.
    backbone_depth: int = 24
    backbone_num_heads: int = 16
    backbone_layer_scale_init: float = 1.0
    # Which aggregator output FutureNav reads (released code: aggregated_tokens[-2]).
    feature_layer: int = -2

    @property
    def feature_dim(self) -> int:
        return 2 * self.embed_dim

    @property
    def patch_start_idx(self) -> int:
        """Patch tokens follow one camera token and the register tokens."""
        return 1 + self.num_register_tokens

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> VGGTConfig:
        return cls(**values)

    @classmethod
    def vggt_1b(cls) -> VGGTConfig:
        return cls()

    @classmethod
    def tiny(cls) -> VGGTConfig:
        """A few-thousand-parameter aggregator for tests; same structure as VGGT-1B."""
        return cls(
            img_size=56,
            embed_dim=32,
            depth=3,
            num_heads=2,
            num_register_tokens=2,
            backbone_depth=1,
            backbone_num_heads=2,
        )
