"""target_norm: the forward and generation MSEs are taken in the space the option names (raw,
standardised, whitened with the cache's ZCA matrix), the statistics come from a real feature cache
and travel in the state dict, predictions map back to the feature space, and a missing or
misfitting statistic is a clear error."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import fnav_data
from fnav_data import _core, synthetic
from fnav_data.features import feature_stats, open_features
from fnav_helpers import SIZE, build, streamvln_spec
from fnav_train import FutureNavModel
from fnav_train.model.targets import TargetNormaliser, TargetStatisticsError
from fnav_train.model.tiny import tiny_futurenav_config
from tiny_batches import synthetic_batch

DIM = 64  # the tiny spatial encoder's feature width


def write_cache(dataset, name: str) -> None:
    """A complete float16 cache with correlated, offset, unevenly scaled rows."""
    frames = fnav_data.open_dataset(dataset).num_frames
    rng = np.random.default_rng(0)
    mixing = rng.standard_normal((DIM, DIM)) * np.geomspace(0.05, 5.0, DIM)[:, None]
    rows = (rng.standard_normal((frames, DIM)) @ mixing + rng.uniform(-3, 3, DIM)).astype(np.float32)
    spec = {"encoder": "test", "layer": "", "input": {}, "pooling": "mean", "dim": DIM}
    writer = _core.FeatureWriter(dataset, name, json.dumps(spec))
    for b in writer.pending_blocks():
        start, end = writer.block_range(b)
        writer.write_pooled(start, np.ascontiguousarray(rows[start:end]))
        writer.commit_block(b)
    writer.finish()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A built dataset with two caches written by fnav-data itself: `vggt` with its covariance
    statistics (feature-stats), `plain` with only the first-order ones."""
    root = tmp_path_factory.mktemp("targets")
    fx = synthetic.write_streamvln(root / "src", n_videos=4, instructions_per_video=1, size=SIZE, seed=3,
                                   episode_len=(60, 60))
    out, _ = build(root, streamvln_spec(fx))
    write_cache(out, "vggt")
    feature_stats(out, "vggt", eps=1e-6)
    write_cache(out, "plain")
    return out


@pytest.fixture(scope="module")
def cache(dataset):
    return open_features(dataset, "vggt")


def stored_rows(cache) -> torch.Tensor:
    rows, mask = cache.gather(np.arange(cache.meta["frames"]))
    assert mask.all()
    return torch.from_numpy(np.asarray(rows, dtype=np.float32))


def model_with(qwen_config, target_norm, cache=None):
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen_config, tiny_futurenav_config(target_norm=target_norm))
    if cache is not None:
        model.set_target_statistics(cache)
    return model


def batch_with_targets(qwen_config, targets):
    batch = synthetic_batch(qwen_config, target_dim=DIM)
    batch["next_targets"] = targets[: batch["next_targets"].shape[0]].clone()
    batch["next_target_mask"] = torch.ones(batch["next_targets"].shape[0], dtype=torch.bool)
    return batch


@pytest.mark.parametrize("mode", ["standardise", "whiten"])
def test_normalised_targets_have_unit_statistics_over_the_cache(cache, mode):
    norm = TargetNormaliser(mode, DIM)
    norm.set_from_feature_cache(cache)
    z = norm.normalise(stored_rows(cache)).double()
    assert z.shape[1] == DIM
    np.testing.assert_allclose(z.mean(0).numpy(), 0, atol=2e-3)
    cov = torch.cov(z.T, correction=0).numpy()
    if mode == "standardise":
        np.testing.assert_allclose(np.diag(cov), 1, atol=2e-3)
        assert np.abs(cov - np.diag(np.diag(cov))).max() > 0.1, "standardising keeps the correlations"
    else:
        np.testing.assert_allclose(cov, np.eye(DIM), atol=2e-3)


@pytest.mark.parametrize("mode", ["none", "standardise", "whiten"])
def test_denormalise_inverts_normalise(cache, mode):
    norm = TargetNormaliser(mode, DIM)
    norm.set_from_feature_cache(cache)
    rows = stored_rows(cache)[:50]
    back = norm.denormalise(norm.normalise(rows))
    torch.testing.assert_close(back, rows, rtol=0, atol=1e-3 * float(rows.abs().max()))


@pytest.mark.parametrize("mode", ["none", "standardise", "whiten"])
def test_forward_and_gen_losses_are_taken_in_the_named_space(qwen_config, cache, mode):
    model = model_with(qwen_config, mode, cache if mode != "none" else None)
    targets = stored_rows(cache)
    batch = batch_with_targets(qwen_config, targets)
    out = model(**batch)
    heads = model.predict_world_state(**batch)
    t = batch["next_targets"].double()
    mean, std = torch.tensor(cache.mean, dtype=torch.float64), torch.tensor(cache.std, dtype=torch.float64)
    want_space = {
        "none": t,
        "standardise": (t - mean) / std,
        "whiten": (t - mean) @ torch.tensor(cache.whitening, dtype=torch.float64),
    }[mode]
    for name in ("forward", "gen"):
        prediction = heads[f"{name}_prediction"].double()
        # Every synthetic sample has an action, so the forward mask is the target mask.
        want = F.mse_loss(prediction, want_space)
        torch.testing.assert_close(out.losses[name].double(), want, rtol=1e-4, atol=1e-6)
        features = heads[f"{name}_features"]
        np.testing.assert_allclose(model.target_norm.normalise(features).numpy(), prediction.numpy(),
                                   rtol=1e-3, atol=1e-3)
    if mode == "none":
        assert torch.equal(heads["forward_features"], heads["forward_prediction"])


def test_training_without_statistics_is_refused(qwen_config, batch):
    model = model_with(qwen_config, "whiten")
    with pytest.raises(TargetStatisticsError, match="set_target_statistics"):
        model(**batch)


def test_whiten_needs_the_covariance_statistics(qwen_config, dataset):
    plain = open_features(dataset, "plain")
    model_with(qwen_config, "standardise", plain)  # needs only mean and std
    with pytest.raises(fnav_data.NotFoundError, match="no covariance statistics"):
        model_with(qwen_config, "whiten", plain)


def test_statistics_that_do_not_fit_are_refused():
    norm = TargetNormaliser("standardise", DIM)
    with pytest.raises(TargetStatisticsError, match=r"mean has shape \(8,\)"):
        norm.set_statistics(np.zeros(8), np.ones(8), source="cache x")
    with pytest.raises(TargetStatisticsError, match="non-finite"):
        norm.set_statistics(np.full(DIM, np.nan), np.ones(DIM))
    white = TargetNormaliser("whiten", DIM)
    with pytest.raises(TargetStatisticsError, match="feature-stats"):
        white.set_statistics(np.zeros(DIM))
    with pytest.raises(ValueError, match="target_norm must be one of"):
        TargetNormaliser("pca", DIM)
    with pytest.raises(ValueError, match="target_norm must be one of"):
        tiny_futurenav_config(target_norm="zscore")


def test_a_constant_dimension_is_not_amplified():
    norm = TargetNormaliser("standardise", 3)
    norm.set_statistics(np.array([1.0, 2.0, 3.0]), np.array([2.0, 0.0, 1.0]))
    z = norm.normalise(torch.tensor([[3.0, 2.0, 4.0]]))
    assert torch.equal(z, torch.tensor([[1.0, 0.0, 1.0]]))
    assert torch.equal(norm.denormalise(z), torch.tensor([[3.0, 2.0, 4.0]]))


def test_statistics_travel_in_the_state_dict(qwen_config, cache):
    trained = model_with(qwen_config, "whiten", cache)
    state = trained.state_dict()
    assert {"target_norm.mean", "target_norm.whitening", "target_norm.loaded"} <= set(state)
    fresh = model_with(qwen_config, "whiten")
    fresh.load_state_dict(state)
    assert torch.equal(fresh.target_norm.whitening, torch.tensor(cache.whitening))
    batch = batch_with_targets(qwen_config, stored_rows(cache))
    torch.testing.assert_close(fresh(**batch).losses["gen"], trained(**batch).losses["gen"])


def test_none_adds_nothing_to_the_state_dict(qwen_config):
    model = model_with(qwen_config, "none")
    assert not [key for key in model.state_dict() if key.startswith("target_norm")]
