"""The CPU-lean vision modules give transformers' results with the same parameters."""

import copy

import pytest
import torch
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionAttention, Qwen3VLVisionPatchEmbed

from fnav_train.model.positions import VisionGridInputs
from fnav_train.model.vision_tower import BatchedVisionAttention, MatmulPatchEmbed, use_cpu_lean_modules


def _released(visual):
    """A copy of the tower with transformers' own classes back."""
    released = copy.deepcopy(visual)
    released.patch_embed.__class__ = Qwen3VLVisionPatchEmbed
    for block in released.blocks:
        block.attn.__class__ = Qwen3VLVisionAttention
    return released


def test_the_model_uses_them(make_model):
    visual = make_model().model.visual
    assert type(visual.patch_embed) is MatmulPatchEmbed
    assert all(type(block.attn) is BatchedVisionAttention for block in visual.blocks)


@pytest.mark.parametrize("grids", [[(1, 4, 4)] * 6, [(1, 4, 4), (1, 4, 6), (1, 6, 4)]], ids=["same-size", "mixed"])
def test_the_tower_gives_transformers_features_and_gradients(make_model, grids):
    model = make_model(train_vision_tower=True)
    visual = model.model.visual
    released = _released(visual)
    config = visual.config
    grid_thw = torch.tensor(grids)
    patches = int(grid_thw.prod(-1).sum())
    pixels = torch.randn(patches, config.in_channels * config.temporal_patch_size * config.patch_size**2)

    ours = visual(pixels, grid_thw=grid_thw, **{k.removeprefix("image_"): v for k, v in
                                                VisionGridInputs(visual)(grid_thw).items()})
    theirs = released(pixels, grid_thw=grid_thw)
    torch.testing.assert_close(ours.pooler_output, theirs.pooler_output, rtol=1e-5, atol=1e-5)
    for a, b in zip(ours.deepstack_features, theirs.deepstack_features):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    ours.pooler_output.square().sum().backward()
    theirs.pooler_output.square().sum().backward()
    for (name, a), b in zip(visual.named_parameters(), released.parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-5, msg=name)


def test_same_size_images_take_one_attention_call(make_model, monkeypatch):
    visual = make_model().model.visual
    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention",
                        lambda *a, **k: calls.append(a[0].shape) or sdpa(*a, **k))
    grid_thw = torch.tensor([(1, 4, 4)] * 5)
    config = visual.config
    pixels = torch.randn(80, config.in_channels * config.temporal_patch_size * config.patch_size**2)
    visual(pixels, grid_thw=grid_thw)
    assert len(calls) == len(visual.blocks)
    assert all(shape[0] == 5 for shape in calls)  # [images, heads, patches, dim]


def test_the_patch_embedding_keeps_the_conv3d_parameter_names(qwen_config):
    embed = Qwen3VLVisionPatchEmbed(qwen_config.vision_config)
    names = list(embed.state_dict())
    holder = torch.nn.Module()
    holder.patch_embed, holder.blocks = embed, []
    use_cpu_lean_modules(holder)
    assert type(embed) is MatmulPatchEmbed and list(embed.state_dict()) == names == ["proj.weight", "proj.bias"]
