"""State-dict names and shapes match the released FutureNav checkpoint.

Expected names/shapes come from the released FutureNav code (linglingxiansen/FutureNav):
* ``src/qwen_vl/model/modeling_qwen3_vl.py``: ``self.merger_vggt = VGGTMerger(output_dim=h,
  hidden_dim=4096, context_dim=2048, spatial_merge_size=2)`` with ``ln_q = Qwen3RMSNorm(2048)``
  and ``mlp = Sequential(Linear(8192, 4096), GELU(), Linear(4096, h))``; ``self.vggt = VGGT()``
  with ``camera_head`` and ``track_head`` set to None (point/depth heads remain in the file).
* ``src/qwen_vl/model/modeling_qwen3_vl_obshead.py``: ``forward_head`` / ``gen_head`` =
  ``Sequential(LayerNorm(2h), Linear(2h, h), GELU(), Linear(h, 2048))``, ``inverse_head`` =
  ``Sequential(LayerNorm(4h), Linear(4h, h), GELU(), Linear(h, 4))``, ``inverse_next_proj`` =
  ``Sequential(LayerNorm(2048), Linear(2048, h), GELU(), Linear(h, h))``.
* VGGT aggregator: facebookresearch/vggt ``vggt/models/aggregator.py`` and ``vggt/layers``
  (as vendored in JanusVLN): camera_token (1,2,1,C), register_token (1,2,4,C), DINOv2 ViT-L/14
  ``patch_embed`` at img_size 518 (pos_embed 1 + 37*37), Block = norm1, attn.{qkv, q_norm,
  k_norm, proj}, ls1.gamma, norm2, mlp.{fc1, fc2}, ls2.gamma.
Qwen3-VL-4B: text hidden size h = 2560.
"""

import pytest
import torch
from safetensors.torch import save_file

from fnav_train import CheckpointMismatchError, FutureNavConfig, FutureNavModel
from fnav_train.model.presets import qwen3vl_4b_config

H, G = 2560, 2048
RELEASED_MERGER_AND_HEADS = {
    "merger_vggt.ln_q.weight": (G,),
    "merger_vggt.mlp.0.weight": (4096, 4 * G),
    "merger_vggt.mlp.0.bias": (4096,),
    "merger_vggt.mlp.2.weight": (H, 4096),
    "merger_vggt.mlp.2.bias": (H,),
    **{
        f"{head}.{key}": shape
        for head in ("forward_head", "gen_head")
        for key, shape in {
            "0.weight": (2 * H,), "0.bias": (2 * H,), "1.weight": (H, 2 * H), "1.bias": (H,),
            "3.weight": (G, H), "3.bias": (G,),
        }.items()
    },
    "inverse_head.0.weight": (4 * H,),
    "inverse_head.0.bias": (4 * H,),
    "inverse_head.1.weight": (H, 4 * H),
    "inverse_head.1.bias": (H,),
    "inverse_head.3.weight": (4, H),
    "inverse_head.3.bias": (4,),
    "inverse_next_proj.0.weight": (G,),
    "inverse_next_proj.0.bias": (G,),
    "inverse_next_proj.1.weight": (H, G),
    "inverse_next_proj.1.bias": (H,),
    "inverse_next_proj.3.weight": (H, H),
    "inverse_next_proj.3.bias": (H,),
}

C = 1024
BLOCK = {
    "norm1.weight": (C,), "norm1.bias": (C,), "attn.qkv.weight": (3 * C, C), "attn.qkv.bias": (3 * C,),
    "attn.proj.weight": (C, C), "attn.proj.bias": (C,), "ls1.gamma": (C,), "norm2.weight": (C,),
    "norm2.bias": (C,), "mlp.fc1.weight": (4 * C, C), "mlp.fc1.bias": (4 * C,), "mlp.fc2.weight": (C, 4 * C),
    "mlp.fc2.bias": (C,), "ls2.gamma": (C,),
}
QK_NORM = {
    "attn.q_norm.weight": (64,), "attn.q_norm.bias": (64,), "attn.k_norm.weight": (64,), "attn.k_norm.bias": (64,)
}
RELEASED_AGGREGATOR = {
    "aggregator.camera_token": (1, 2, 1, C),
    "aggregator.register_token": (1, 2, 4, C),
    "aggregator.patch_embed.cls_token": (1, 1, C),
    "aggregator.patch_embed.pos_embed": (1, 1 + 37 * 37, C),
    "aggregator.patch_embed.register_tokens": (1, 4, C),
    "aggregator.patch_embed.mask_token": (1, C),
    "aggregator.patch_embed.patch_embed.proj.weight": (C, 3, 14, 14),
    "aggregator.patch_embed.patch_embed.proj.bias": (C,),
    "aggregator.patch_embed.norm.weight": (C,),
    "aggregator.patch_embed.norm.bias": (C,),
    **{f"aggregator.patch_embed.blocks.{i}.{k}": s for i in range(24) for k, s in BLOCK.items()},
    **{f"aggregator.{kind}.{i}.{k}": s for kind in ("frame_blocks", "global_blocks") for i in range(24)
       for k, s in {**BLOCK, **QK_NORM}.items()},
}


@pytest.fixture(scope="module")
def meta_4b_model():
    with torch.device("meta"):  # shapes only, nothing allocated
        return FutureNavModel.from_qwen_config(qwen3vl_4b_config(), FutureNavConfig())


def test_4b_merger_and_head_names_and_shapes_match_the_release(meta_4b_model):
    state = meta_4b_model.state_dict()
    ours = {k: tuple(v.shape) for k, v in state.items() if not k.startswith(("model.", "lm_head.", "vggt."))}
    assert ours == RELEASED_MERGER_AND_HEADS


def test_4b_spatial_encoder_matches_vggt_1b_aggregator(meta_4b_model):
    state = meta_4b_model.vggt.state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == RELEASED_AGGREGATOR


def _released_style_state(model):
    state = {k: v.clone().contiguous() for k, v in model.state_dict().items()}
    # The released file keeps VGGT's DPT heads, which FutureNav never runs.
    state["vggt.point_head.scratch.output_conv2.0.weight"] = torch.zeros(2, 2)
    state["vggt.depth_head.scratch.output_conv2.0.weight"] = torch.zeros(2, 2)
    return state


def test_released_state_dict_loads_with_no_missing_or_unexpected_keys(make_model):
    source = make_model()
    state = _released_style_state(source)
    torch.manual_seed(123)
    target = make_model()
    with torch.no_grad():
        for p in target.parameters():
            p.add_(1.0)
    report = target.load_released_state_dict(state)
    assert report.ignored == [
        "vggt.depth_head.scratch.output_conv2.0.weight", "vggt.point_head.scratch.output_conv2.0.weight"
    ]
    for (name, a), b in zip(source.state_dict().items(), target.state_dict().values()):
        assert torch.equal(a, b), name


def test_mismatched_checkpoint_lists_missing_unexpected_and_misshaped_keys(make_model):
    model = make_model()
    state = _released_style_state(model)
    del state["merger_vggt.ln_q.weight"]
    state["forward_head.9.weight"] = torch.zeros(1)
    state["gen_head.3.bias"] = torch.zeros(5)
    with pytest.raises(CheckpointMismatchError) as error:
        model.load_released_state_dict(state, source="ckpt.safetensors")
    message = str(error.value)
    assert "ckpt.safetensors" in message
    assert "missing 1 keys: merger_vggt.ln_q.weight" in message
    assert "unexpected 1 keys: forward_head.9.weight" in message
    assert "gen_head.3.bias: checkpoint (5,) vs model (64,)" in message


def test_from_released_checkpoint_directory(tmp_path, make_model, qwen_config):
    source = make_model()
    qwen_config.save_pretrained(tmp_path)
    save_file(_released_style_state(source), str(tmp_path / "model.safetensors"))
    from fnav_train.model.tiny import tiny_futurenav_config

    loaded, report = FutureNavModel.from_released_checkpoint(tmp_path, tiny_futurenav_config(fusion_mode="released"))
    assert len(report.ignored) == 2
    for (name, a), b in zip(source.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name


def test_from_qwen3vl_initialises_the_new_modules_explicitly(tmp_path, qwen_config):
    from transformers import Qwen3VLForConditionalGeneration

    from fnav_train.model.tiny import tiny_futurenav_config

    Qwen3VLForConditionalGeneration(qwen_config).save_pretrained(tmp_path)
    model = FutureNavModel.from_qwen3vl(tmp_path, tiny_futurenav_config(), allow_random_spatial_encoder=True)
    for name in ("merger_vggt", "forward_head", "inverse_head", "gen_head", "inverse_next_proj"):
        for key, tensor in getattr(model, name).state_dict().items():
            assert torch.isfinite(tensor).all(), (name, key)
        linear = getattr(model, name).mlp[0] if name == "merger_vggt" else getattr(model, name)[1]
        assert 0.01 < float(linear.weight.detach().std()) < 0.03 and float(linear.bias.detach().abs().max()) == 0.0


def test_released_checkpoint_config_sets_alpha_and_merger_width(tmp_path, qwen_config, monkeypatch):
    from transformers import Qwen3VLConfig

    config = Qwen3VLConfig.from_dict(qwen_config.to_dict())
    config.lam, config.vggt_merger_hidden_dim = 0.3, 48
    config.save_pretrained(tmp_path)
    seen = {}

    def stop_before_the_weights(cls, path, config=None, **kwargs):
        seen["config"] = config
        raise RuntimeError("stop")

    monkeypatch.setattr(FutureNavModel, "from_qwen3vl", classmethod(stop_before_the_weights))
    with pytest.raises(RuntimeError, match="stop"):
        FutureNavModel.from_released_checkpoint(tmp_path)
    assert seen["config"].fusion_mode == "released"
    assert seen["config"].fusion_alpha == 0.3 and seen["config"].merger_hidden_dim == 48
