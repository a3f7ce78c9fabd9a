"""DINOv2 ViT with registers: VGGT's patch embedding (``aggregator.patch_embed``)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from fnav_train.model.spatial.config import VGGTConfig
from fnav_train.model.spatial.layers import Block


class PatchProjection(nn.Module):
    def __init__(self, patch_size: int, dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)


class DinoV2Backbone(nn.Module):
    """Returns the normalised patch tokens (DINOv2's ``x_norm_patchtokens``)."""

    def __init__(self, config: VGGTConfig):
        super().__init__()
        dim = config.embed_dim
        self.patch_size = config.patch_size
        grid = config.img_size // config.patch_size
        self.patch_embed = PatchProjection(config.patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, config.num_register_tokens, dim))
        # Unused at inference, kept because the released weights carry it.
        self.mask_token = nn.Parameter(torch.zeros(1, dim))
        self.blocks = nn.ModuleList(
            Block(dim, config.backbone_num_heads, config.mlp_ratio, config.backbone_layer_scale_init, norm_eps=1e-6)
            for _ in range(config.backbone_depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.num_register_tokens = config.num_register_tokens
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def _position_embedding(self, rows: int, columns: int) -> torch.Tensor:
        table = self.pos_embed
        stored = table.shape[1] - 1
        side = int(math.sqrt(stored))
        if rows * columns == stored and rows == columns:
            return table
        # Resample the square learned grid to this image's grid, as DINOv2 does
        # (bicubic with antialiasing, in float32).
        patch_table = table[:, 1:].float().reshape(1, side, side, -1).permute(0, 3, 1, 2)
        patch_table = F.interpolate(patch_table, size=(rows, columns), mode="bicubic", antialias=True)
        patch_table = patch_table.permute(0, 2, 3, 1).reshape(1, rows * columns, -1)
        return torch.cat((table[:, :1].float(), patch_table), dim=1).to(table.dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: [N, 3, H, W], already normalised; returns [N, patches, dim]."""
        rows, columns = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        tokens = self.patch_embed(images)
        tokens = torch.cat((self.cls_token.expand(tokens.shape[0], -1, -1), tokens), dim=1)
        tokens = tokens + self._position_embedding(rows, columns).to(tokens.dtype)
        registers = self.register_tokens.expand(tokens.shape[0], -1, -1)
        tokens = torch.cat((tokens[:, :1], registers, tokens[:, 1:]), dim=1)
        for block in self.blocks:
            tokens, _ = block(tokens)
        return self.norm(tokens)[:, 1 + self.num_register_tokens :]
