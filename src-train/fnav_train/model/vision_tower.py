"""Two of Qwen3-VL's vision-tower modules computed the way CPU training wants them.

Same parameters, same names, same results (tested against transformers' modules):

* :class:`MatmulPatchEmbed`: the patch embedding is a ``Conv3d`` whose kernel equals its stride
  over a patch already cut out, i.e. one linear map of the ``3 x 2 x 16 x 16`` pixels. PyTorch's
  CPU ``Conv3d`` backward took 37 ms for the 1728 patches of a built-in-world batch, the matrix
  product 5 ms (forward and backward).
* :class:`BatchedVisionAttention`: with SDPA, transformers attends within each image by a Python
  loop of one SDPA call per image (108 calls a batch of 8 samples x 17 frames on the world).
  When every image has as many patches, that is one batched call over ``[images, heads, patches,
  dim]``; otherwise (and with any other attention implementation) the module does what
  transformers does.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from transformers.models.qwen3_vl.modeling_qwen3_vl import (
    Qwen3VLVisionAttention,
    Qwen3VLVisionPatchEmbed,
    apply_rotary_pos_emb_vision,
)


class MatmulPatchEmbed(Qwen3VLVisionPatchEmbed):
    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        weight = self.proj.weight
        return F.linear(hidden_states.to(weight.dtype), weight.flatten(1), self.proj.bias)


class BatchedVisionAttention(Qwen3VLVisionAttention):
    def forward(self, hidden_states, cu_seqlens, position_embeddings=None, max_seqlen=None, **kwargs):
        lengths = cu_seqlens[1:] - cu_seqlens[:-1]
        same_size = lengths.numel() > 0 and bool((lengths == lengths[0]).all())
        if self.config._attn_implementation != "sdpa" or kwargs or not same_size:
            return super().forward(hidden_states, cu_seqlens, position_embeddings, max_seqlen, **kwargs)
        seq_length = hidden_states.shape[0]
        images, patches = lengths.numel(), int(lengths[0])
        query, key, value = (
            self.qkv(hidden_states).reshape(seq_length, 3, self.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
        )
        cos, sin = position_embeddings
        query, key = apply_rotary_pos_emb_vision(query, key, cos, sin)

        def per_image(states: torch.Tensor) -> torch.Tensor:  # [seq, heads, dim] -> [images, heads, patches, dim]
            return states.reshape(images, patches, self.num_heads, -1).transpose(1, 2)

        attended = F.scaled_dot_product_attention(
            per_image(query), per_image(key), per_image(value),
            dropout_p=self.attention_dropout if self.training else 0.0, scale=self.scaling,
        )
        return self.proj(attended.transpose(1, 2).reshape(seq_length, -1))


def use_cpu_lean_modules(visual) -> None:
    """Switches a Qwen3-VL vision tower's patch embedding and attention modules to the classes
    above, in place (parameters untouched)."""
    if type(visual.patch_embed) is Qwen3VLVisionPatchEmbed:
        visual.patch_embed.__class__ = MatmulPatchEmbed
    for block in visual.blocks:
        if type(block.attn) is Qwen3VLVisionAttention:
            block.attn.__class__ = BatchedVisionAttention
