import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from fnav_train import CheckpointMismatchError, VGGTConfig, VGGTSpatialEncoder


@pytest.fixture
def encoder():
    torch.manual_seed(0)
    model = VGGTSpatialEncoder(VGGTConfig.tiny())
    with torch.no_grad():  # make camera/register tokens matter, unlike their ~1e-6 init
        model.aggregator.camera_token.normal_()
        model.aggregator.register_token.normal_()
    return model


def test_features_have_the_second_to_last_layer_width(encoder):
    frames = torch.rand(2, 3, 3, 28, 42)
    features = encoder.encode(frames)
    assert features.shape == (2, 3, 2 * 3, 2 * 32)
    assert not features.requires_grad


def test_streaming_output_equals_batch_causal_output(encoder):
    frames = torch.rand(2, 4, 3, 28, 42)
    batch_causal = encoder.encode(frames)
    state = None
    for index in range(frames.shape[1]):
        streamed, state = encoder.encode_stream(frames[:, index], state)
        torch.testing.assert_close(streamed, batch_causal[:, index], atol=1e-5, rtol=1e-5)


def test_global_attention_is_causal_over_frames(encoder):
    frames = torch.rand(1, 3, 3, 28, 42)
    changed = frames.clone()
    changed[:, 2] = torch.rand_like(changed[:, 2])
    a, b = encoder.encode(frames), encoder.encode(changed)
    torch.testing.assert_close(a[:, :2], b[:, :2])
    assert not torch.allclose(a[:, 2], b[:, 2])


def test_encoder_is_frozen_and_stays_in_eval_mode(encoder):
    encoder.train()
    assert not encoder.training
    assert not any(p.requires_grad for p in encoder.parameters())


def test_load_weights_ignores_vggt_heads_and_names_missing_keys(tmp_path, encoder):
    state = {f"aggregator.{k}": v.clone() for k, v in encoder.aggregator.state_dict().items()}
    state["camera_head.trunk.0.weight"] = torch.zeros(3)
    state["track_head.x"] = torch.zeros(3)
    save_file(state, str(tmp_path / "model.safetensors"))
    fresh = VGGTSpatialEncoder(VGGTConfig.tiny())
    report = fresh.load_weights(tmp_path)
    assert report.ignored == ["camera_head.trunk.0.weight", "track_head.x"]
    frames = torch.rand(1, 2, 3, 28, 42)
    torch.testing.assert_close(fresh.encode(frames), encoder.encode(frames))

    del state["aggregator.global_blocks.1.ls2.gamma"]
    save_file(state, str(tmp_path / "broken.safetensors"))
    with pytest.raises(CheckpointMismatchError, match="missing 1 keys: aggregator.global_blocks.1.ls2.gamma"):
        fresh.load_weights(tmp_path / "broken.safetensors")


def test_feature_encoder_registered_for_encode_features():
    from importlib.metadata import entry_points

    from fnav_train.model.spatial.registry import get_feature_encoder

    assert "vggt" in {ep.name for ep in entry_points(group="fnav.feature_encoders")}
    encoder = get_feature_encoder("vggt", config=VGGTConfig.tiny())
    assert encoder.preprocess == "vggt" and encoder.vggt_width == 644  # the loader's images_vggt
    frames = np.random.default_rng(0).random((2, 3, 42, 56), dtype=np.float32)
    pooled = encoder(frames)
    assert pooled.shape == (2, 64) and pooled.dtype == np.float32
    assert {"encoder", "layer", "input_size", "pooling", "preprocess", "compute_dtype"} <= set(encoder.metadata())
    assert next(encoder.encoder.parameters()).dtype == torch.float32, "weights stay float32"


def test_autocast_runs_the_encoder_in_its_compute_dtype_with_float32_weights():
    encoder = VGGTSpatialEncoder(VGGTConfig.tiny(), compute_dtype=torch.bfloat16)
    frames = torch.rand(1, 2, 3, 28, 42)
    features = encoder.encode(frames)  # the residual stream stays float32; the matmuls run in bf16
    assert next(encoder.parameters()).dtype == torch.float32
    reference = VGGTSpatialEncoder(VGGTConfig.tiny())
    reference.load_state_dict(encoder.state_dict())
    exact = reference.encode(frames)
    relative = (features.float() - exact).norm() / exact.norm()
    assert 0 < relative < 0.05, relative  # autocast took effect, and changed little
