"""The four objectives learn: a tiny FutureNav trained from scratch on the built-in world, then
evaluated open loop on episodes in held-out houses, beats every baseline the issue names.

* inverse dynamics: accuracy >= 0.6 (chance 0.25);
* forward and generation heads: next-frame feature MSE below copying the current frame's;
* policy: action accuracy above the majority class of the evaluated set.

The world and shards are `fnav_train.learning_world`'s (2-5 m paths, a 16-frame history: why,
there); the model and its training are world-cpu.yaml's, for 2500 steps.

About 12 minutes of training on 2 cores (the `learning` marker; CI runs it). Everything is
seeded, so the numbers are the same on every run of the same build on the same CPU; the note on
the issue records them.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fnav_train import cli
from fnav_train.learning_world import prepare_learning_world

WORLD_CPU = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "world-cpu.yaml"
TRAINING_STEPS = 2500


@pytest.mark.learning
def test_objectives_beat_their_baselines_on_held_out_houses(tmp_path):
    prepared = prepare_learning_world(tmp_path)
    run = tmp_path / "run"
    settings = [f"data.datasets=[{prepared.train}]", f"model.spatial_weights={prepared.weights}",
                f"schedule.total_steps={TRAINING_STEPS}", "logging.tensorboard=false", "logging.progress_bar=false",
                f"checkpoint.every={TRAINING_STEPS}"]
    assert cli.main(["train", "--config", str(WORLD_CPU), "--out", str(run),
                     *[part for setting in settings for part in ("--set", setting)]]) == 0
    assert cli.main(["eval", str(run), "--dataset", str(prepared.val_unseen)]) == 0
    results = json.loads((run / "eval" / "open_loop.json").read_text())

    inverse = results["inverse"]
    assert inverse["accuracy"] >= 0.6 > inverse["chance"], inverse
    for head in ("forward", "gen"):
        paired = results[head]["copy_current"]
        assert paired["model_mse"] < paired["mse"], (head, paired)
    policy = results["policy"]
    assert policy["accuracy"] > policy["majority_baseline"]["accuracy"], policy
