"""``merger_vggt`` and the world-action heads, with the released parameter layout.

Layouts from the released FutureNav code (``src/qwen_vl/model/modeling_qwen3_vl.py`` and
``modeling_qwen3_vl_obshead.py``): ``merger_vggt = {ln_q: RMSNorm(2048), mlp: [Linear(8192,
4096), GELU, Linear(4096, h)]}``; each head is ``Sequential(LayerNorm, Linear, GELU, Linear)``
so its keys are ``.0`` (LayerNorm), ``.1`` and ``.3`` (Linear).
"""

from __future__ import annotations

import torch
from torch import nn

from fnav_train.actions import NUM_ACTIONS


class RMSNorm(nn.Module):
    """RMSNorm computed in float32, as in the released merger."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dtype = x.dtype
        x32 = x.float()
        x32 = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * x32.to(dtype)


class SpatialMerger(nn.Module):
    """Groups ``merge x merge`` neighbouring spatial patches and projects them to the LM width."""

    def __init__(self, feature_dim: int, hidden_dim: int, output_dim: int, merge_size: int = 2):
        super().__init__()
        self.merge_size = merge_size
        self.feature_dim = feature_dim
        self.ln_q = RMSNorm(feature_dim)
        self.mlp = nn.Sequential(
            nn.Linear(feature_dim * merge_size**2, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, output_dim)
        )

    def merged_grid(self, rows: int, columns: int) -> tuple[int, int]:
        return rows // self.merge_size, columns // self.merge_size

    def forward(self, patch_features: torch.Tensor, rows: int, columns: int) -> torch.Tensor:
        """patch_features: [N, rows*columns, D] row-major -> [N, rows//m * columns//m, out].

        Odd trailing rows/columns are dropped, as in the released code.
        """
        count = patch_features.shape[0]
        m = self.merge_size
        merged_rows, merged_columns = self.merged_grid(rows, columns)
        grid = patch_features.reshape(count, rows, columns, -1)[:, : merged_rows * m, : merged_columns * m]
        groups = grid.reshape(count, merged_rows, m, merged_columns, m, -1).permute(0, 1, 3, 2, 4, 5)
        groups = self.ln_q(groups).reshape(count, merged_rows * merged_columns, -1)
        return self.mlp(groups)


def two_layer_head(input_dim: int, hidden_dim: int, output_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.LayerNorm(input_dim), nn.Linear(input_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, output_dim)
    )


def build_world_action_heads(hidden: int, feature_dim: int) -> dict[str, nn.Sequential]:
    """The four heads by their released attribute names (top-level in the model)."""
    return {
        # [h_obs; h_act] -> next pooled spatial feature
        "forward_head": two_layer_head(2 * hidden, hidden, feature_dim),
        # [h_ctx; mean prev image; mean current image; difference] -> previous action
        "inverse_head": two_layer_head(4 * hidden, hidden, NUM_ACTIONS),
        # [h_ctx; mean current image] -> next pooled spatial feature, no action input
        "gen_head": two_layer_head(2 * hidden, hidden, feature_dim),
        # In the released checkpoint but used by no released loss; kept loadable.
        "inverse_next_proj": two_layer_head(feature_dim, hidden, hidden),
    }


@torch.no_grad()
def init_new_module(module: nn.Module, std: float = 0.02) -> None:
    """Explicit initialisation for parameters a base Qwen3-VL checkpoint lacks."""
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            nn.init.normal_(sub.weight, std=std)
            if sub.bias is not None:
                nn.init.zeros_(sub.bias)
        elif isinstance(sub, nn.LayerNorm):
            nn.init.ones_(sub.weight)
            nn.init.zeros_(sub.bias)
        elif isinstance(sub, RMSNorm):
            nn.init.ones_(sub.weight)
