"""Training precision as the release's: float32 master weights, bfloat16 compute.

The release trains under DeepSpeed ZeRO-2 with bf16, whose optimizer keeps float32 master weights
and moments. The GPU recipes used to hold the weights themselves in bfloat16, where an AdamW update
at the recipes' lr 2e-5 to a weight near 0.02 (bfloat16 spacing 1.2e-4) rounds away. Here a tiny
model trains on 2 gloo ranks under ``train.precision: bf16`` at an lr whose every update is below
half that spacing: with ``model.dtype: float32`` (the default) the trained weights move, under DDP
and under FSDP's mixed-precision policy; with ``model.dtype: bfloat16`` the same run changes not
one of them.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fnav_helpers import build_with_targets, run_ranks
from fnav_train.run.loading import load_run_config
from fnav_train.run.model import build_model, load_run_model
from fnav_train.run.plan import plan_run

SMOKE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "smoke-cpu.yaml"
RECIPES = Path(__file__).resolve().parents[2] / "src-train" / "configs"
#: Every AdamW update is at most ~3 lr (|m/sqrt(v)| <= (1 - beta1) / sqrt(1 - beta2)), below half the
#: bfloat16 spacing (6.1e-5) of any weight of magnitude >= 1/64.
LR = 1e-5
STEPS = 8
#: Weights this large have a bfloat16 spacing of at least 1.2e-4.
LARGE = 1 / 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_with_targets(tmp_path_factory.mktemp("precision-data"), n_videos=3, seed=7, episode_len=(4, 11))


def _train(dataset, out: Path, *, strategy: str, weights: str) -> Path:
    settings = [f"data.datasets=[{dataset}]", f"distributed.strategy={strategy}", f"model.dtype={weights}",
                "train.precision=bf16", f"optim.lr={LR}", f"optim.groups.heads.lr={LR}", "schedule.kind=constant",
                "schedule.warmup_steps=0", f"schedule.total_steps={STEPS}", f"checkpoint.every={STEPS}",
                "data.num_workers=0", "logging.tensorboard=false"]
    run_ranks(2, ["train", "--config", str(SMOKE), "--out", str(out),
                  *[part for setting in settings for part in ("--set", setting)]])
    return out


def _decoder_weight_moves(run: Path) -> tuple[float, float, torch.dtype]:
    """(share of the large decoder-layer weights that changed, their mean |change|, their dtype)
    between the run's initial model (the same build and init seed) and its last checkpoint."""
    trained, resolved, step = load_run_model(run, report=None)
    assert step == STEPS
    initial = build_model(resolved).state_dict()
    changed = total = 0
    moved = 0.0
    dtypes = set()
    for name, after in trained.state_dict().items():
        if ".language_model.layers." not in name or after.ndim != 2:
            continue
        before = initial[name]
        large = before.abs() >= LARGE
        changed += int((after != before)[large].sum())
        total += int(large.sum())
        moved += float((after.double() - before.double()).abs()[large].sum())
        dtypes.add(after.dtype)
    assert total > 1000 and len(dtypes) == 1
    return changed / total, moved / total, dtypes.pop()


@pytest.mark.parametrize("strategy", ["ddp", "fsdp"])
def test_float32_master_weights_keep_updates_below_bfloat16_spacing(dataset, tmp_path, strategy):
    share, mean_change, dtype = _decoder_weight_moves(_train(dataset, tmp_path / strategy, strategy=strategy,
                                                             weights="float32"))
    assert dtype == torch.float32
    assert share > 0.99, f"{strategy}: only {share:.1%} of the trained weights moved"
    assert mean_change > LR, f"{strategy}: mean |change| {mean_change:.2e} over {STEPS} steps of lr {LR}"


def test_bfloat16_weights_lose_every_update_below_their_spacing(dataset, tmp_path, capfd):
    share, mean_change, dtype = _decoder_weight_moves(_train(dataset, tmp_path / "bf16", strategy="ddp",
                                                             weights="bfloat16"))
    assert dtype == torch.bfloat16
    assert share == 0.0 and mean_change == 0.0
    assert "model.dtype bfloat16: the optimizer updates bfloat16 weights" in capfd.readouterr().err


@pytest.mark.parametrize("recipe", sorted(p.name for p in RECIPES.glob("futurenav-*.yaml")))
def test_gpu_recipes_train_float32_master_weights_in_bfloat16(recipe):
    config = load_run_config(RECIPES / recipe)
    assert config.model.dtype == "float32" and config.train.precision == "bf16"


def test_plan_counts_float32_master_weights_gradients_and_moments():
    config = load_run_config(RECIPES / "futurenav-4b-0k.yaml")
    master = plan_run(config, gpus=1)
    config.model.dtype = "bfloat16"
    pure = plan_run(config, gpus=1)
    # The trainable parts' weights, gradients and both moments at 4 bytes instead of 2.
    trainable = sum(g.parameters for g in master.groups if g.trainable)
    assert master.gradients == 4 * trainable and pure.gradients == 2 * trainable
    assert master.optimizer == 8 * trainable and pure.optimizer == 4 * trainable
    assert master.weights - pure.weights >= 2 * trainable
