"""Transformer pieces of the VGGT aggregator, named as in the released weights.

Parameter names (``attn.qkv``, ``attn.q_norm``, ``ls1.gamma``, ``mlp.fc1`` ...) follow
facebookresearch/vggt (``vggt/layers``), so VGGT-1B state dicts load unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RotaryEmbedding2D(nn.Module):
    """2D RoPE: half of each head rotates with the row index, half with the column index."""

    def __init__(self, base_frequency: float = 100.0):
        super().__init__()
        self.base_frequency = base_frequency

    def _rotate_1d(self, features: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        dim = features.shape[-1]
        exponents = torch.arange(0, dim, 2, device=features.device, dtype=torch.float32) / dim
        inv_freq = 1.0 / (self.base_frequency**exponents)
        angles = positions.to(torch.float32)[..., None] * inv_freq  # [B, N, dim/2]
        angles = torch.cat((angles, angles), dim=-1)[:, None]  # [B, 1, N, dim]
        cos, sin = angles.cos().to(features.dtype), angles.sin().to(features.dtype)
        first, second = features.chunk(2, dim=-1)
        rotated = torch.cat((-second, first), dim=-1)
        return features * cos + rotated * sin

    def forward(self, features: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """features: [B, heads, N, head_dim]; positions: [B, N, 2] as (row, column)."""
        rows, columns = features.chunk(2, dim=-1)
        rows = self._rotate_1d(rows, positions[..., 0])
        columns = self._rotate_1d(columns, positions[..., 1])
        return torch.cat((rows, columns), dim=-1)


class Attention(nn.Module):
    def __init__(
        self,
        dim: int,
        num_heads: int,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryEmbedding2D | None = None,
    ):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=True)
        # Held outside the module tree: RoPE has no parameters and is shared by all blocks.
        self._rope = (rope,)

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        past_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """Returns the output and this call's (key, value) so callers can cache them.

        ``past_kv`` holds keys/values of earlier frames; the new queries attend to them and
        to themselves (used by streaming global attention).
        """
        batch, length, width = x.shape
        qkv = self.qkv(x).reshape(batch, length, 3, self.num_heads, self.head_dim)
        query, key, value = qkv.permute(2, 0, 3, 1, 4).unbind(0)
        query, key = self.q_norm(query), self.k_norm(key)
        rope = self._rope[0]
        if rope is not None and positions is not None:
            query, key = rope(query, positions), rope(key, positions)
        new_kv = (key, value)
        if past_kv is not None:
            key = torch.cat((past_kv[0], key), dim=2)
            value = torch.cat((past_kv[1], value), dim=2)
        out = F.scaled_dot_product_attention(query, key, value, attn_mask=attn_mask)
        out = out.transpose(1, 2).reshape(batch, length, width)
        return self.proj(out), new_kv


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_value: float):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with layer scale (DINOv2 / VGGT layout)."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        layer_scale_init: float,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryEmbedding2D | None = None,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, layer_scale_init)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layer_scale_init)

    def forward(
        self,
        x: torch.Tensor,
        positions: torch.Tensor | None = None,
        attn_mask: torch.Tensor | None = None,
        past_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        attended, new_kv = self.attn(self.norm1(x), positions, attn_mask, past_kv)
        x = x + self.ls1(attended)
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x, new_kv
