"""The policy learns, and learns from its instruction: a tiny FutureNav trained from scratch for a
few minutes on 2 cores in a small built-in world (the demo's recipe, world-cpu.yaml, with the
released user text: with the step shown, 600 steps leave the policy at the majority class, 0.534
against 0.549 on 2026-12-25, and it overtakes later, as the demo's 2800 steps show), evaluated
open loop on every sample of episodes in held-out houses:

* its action accuracy beats the majority class of that set by a clear margin;
* with the instructions shuffled across episodes (each prompt holds another episode's
  instruction; `fnav-train eval --shuffle-instructions`) its accuracy, and its recall of the turns,
  drop by a clear margin:
  it acts on what its instruction says, not on the frames and the action prior alone. (The test
  this one replaces passed at 0.579 against a majority of 0.560 while 59% of the instruction
  tokens were one unknown token.)
* the world-model heads learn too: inverse dynamics above chance and the majority, forward and
  generation below copying the current frame's feature.

Everything is seeded, so the figures are the same on every run of the same build on the same
CPU; the issue's note records them. The `learning` marker (CI runs it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fnav_data._core import DEFAULT_PROMPT
from fnav_data.world import WorldOptions
from fnav_train import cli
from learning_world import prepare_learning_world

WORLD_CPU = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "world-cpu.yaml"
#: Smaller than the demo's world (fnav-data synth-world's defaults), for minutes, not a quarter hour.
SMALL_WORLD = WorldOptions(seed=0, train_houses=12, unseen_houses=2, episodes={"train": 480, "val_unseen": 40},
                           path_m=(3.0, 6.0))
TRAINING_STEPS = 600
#: What "a clear margin" is: accuracy points over the majority class (~3 standard errors on these
#: ~1400 samples), and lost with shuffling; the turns' recall (which way to turn is in the
#: instruction alone) lost with shuffling. Measured on the 2-core dev machine (2026-12-22, 4.6 min):
#: accuracy 0.609 against a majority of 0.549, 0.562 shuffled; turn recall 0.333, 0.228 shuffled.
MARGIN_OVER_MAJORITY = 0.04
DROP_WHEN_SHUFFLED = 0.025
TURN_RECALL_DROP_WHEN_SHUFFLED = 0.05


@pytest.mark.learning
def test_the_policy_reads_its_instruction_and_beats_the_action_prior_on_held_out_houses(tmp_path):
    prepared = prepare_learning_world(tmp_path, SMALL_WORLD)
    run = tmp_path / "run"
    settings = [f"data.datasets=[{prepared.train}]", f"model.spatial_weights={prepared.weights}",
                f"data.user_template={json.dumps(DEFAULT_PROMPT)}",
                f"schedule.total_steps={TRAINING_STEPS}", "logging.tensorboard=false", "logging.progress_bar=false",
                f"checkpoint.every={TRAINING_STEPS}"]
    assert cli.main(["train", "--config", str(WORLD_CPU), "--out", str(run),
                     *[part for setting in settings for part in ("--set", setting)]]) == 0
    assert cli.main(["eval", str(run), "--dataset", str(prepared.val_unseen), "--batch-size", "32"]) == 0
    assert cli.main(["eval", str(run), "--dataset", str(prepared.val_unseen), "--batch-size", "32",
                     "--shuffle-instructions"]) == 0
    results = json.loads((run / "eval" / "open_loop.json").read_text())
    shuffled = json.loads((run / "eval" / "open_loop_shuffled.json").read_text())

    policy = results["policy"]
    majority = policy["majority_baseline"]["accuracy"]
    assert policy["accuracy"] >= majority + MARGIN_OVER_MAJORITY, policy
    assert shuffled["policy"]["accuracy"] <= policy["accuracy"] - DROP_WHEN_SHUFFLED, (policy, shuffled["policy"])
    assert turn_recall(shuffled["policy"]) <= turn_recall(policy) - TURN_RECALL_DROP_WHEN_SHUFFLED, (
        policy["per_class"], shuffled["policy"]["per_class"])
    inverse = results["inverse"]
    assert inverse["accuracy"] > max(inverse["chance"], inverse["majority_baseline"]["accuracy"]), inverse
    for head in ("forward", "gen"):
        paired = results[head]["copy_current"]
        assert paired["model_mse"] < paired["mse"], (head, paired)


def turn_recall(policy: dict) -> float:
    """The mean recall of TURN_LEFT and TURN_RIGHT in an open-loop policy result."""
    return (policy["per_class"]["TURN_LEFT"]["accuracy"] + policy["per_class"]["TURN_RIGHT"]["accuracy"]) / 2
