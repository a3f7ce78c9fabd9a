"""Open-loop evaluation: hand-checkable accuracies, baselines, masks, merging and output."""

import json
import math

import pytest
import torch

from fnav_train import BatchContractError, ObjectiveConfig
from fnav_data.text import IGNORE_INDEX
from fnav_train.evaluate.open_loop import (
    OpenLoopAccumulator,
    evaluate_open_loop,
    format_open_loop,
    merge_open_loop,
    write_open_loop,
)
from fnav_train.model.tiny import IM_END
from tiny_batches import TINY_ACTION_TOKENS, synthetic_batch

# Tiny answer tokens (tests/train/tiny_batches.py, TINY_ACTION_TOKENS): STOP [10], MOVE_FORWARD [11, 12],
# TURN_LEFT [13, 14], TURN_RIGHT [13, 15]; one LM-head slot each, so a hidden state picks its argmax.
SLOT_OF_TOKEN = {10: 0, 11: 1, 12: 2, 13: 3, 14: 4, 15: 5, IM_END: 6}
DIM = 64  # the tiny spatial encoder's feature width


def steer_policy(model, monkeypatch, emitted_per_batch):
    """From the answer position on, the policy's argmax emits ``emitted[b]`` for sample b (one list
    per batch); no backbone runs. The heads see zeros (tests that read them replace the heads)."""
    with torch.no_grad():
        model.lm_head.weight.zero_()
        for token, slot in SLOT_OF_TOKEN.items():
            model.lm_head.weight[token, slot] = 1.0
    queue = list(emitted_per_batch)

    def hidden_states(input_ids, attention_mask, mm_token_type_ids, pixel_values, image_grid_thw, images_vggt,
                      layout, **_):
        hidden = torch.zeros(*input_ids.shape, model.qwen_config.text_config.hidden_size)
        for row, tokens in enumerate(queue.pop(0)):
            start = int(layout.context_index[row])
            for offset, token in enumerate(tokens):
                if start + offset < input_ids.shape[1]:
                    hidden[row, start + offset, SLOT_OF_TOKEN[token]] = 10.0
        return hidden

    monkeypatch.setattr(model, "_hidden_states", hidden_states)


class FixedOutputs(torch.nn.Module):
    """A head that returns preset outputs, one tensor per call."""

    def __init__(self, *outputs):
        super().__init__()
        self.outputs = list(outputs)

    def forward(self, inputs):
        return self.outputs.pop(0)


def unit(index, scale=1.0):
    vector = torch.zeros(DIM)
    vector[index] = scale
    return vector


def drop_answer(batch, row):
    batch["labels"][row] = IGNORE_INDEX


@pytest.mark.parametrize("label_im_end", [True, False])
def test_policy_accuracy_per_class_and_majority_baseline(make_model, qwen_config, monkeypatch, label_im_end):
    model = make_model()
    first = synthetic_batch(qwen_config, images_per_sample=(1, 1, 1, 1), actions=(0, 1, 2, 2),
                            prev_actions=(-1, 0, 1, 2), label_im_end=label_im_end)
    second = synthetic_batch(qwen_config, images_per_sample=(1, 1, 1), actions=(1, 1, 3),
                             prev_actions=(1, 1, 1), label_im_end=label_im_end, seed=1)
    drop_answer(second, 2)  # no answer: left out of the policy accuracy, and counted
    steer_policy(model, monkeypatch, [
        [[10, IM_END],  # STOP: right
         [11, 12, IM_END],  # MOVE_FORWARD: right
         [13, 15, IM_END],  # TURN_RIGHT for TURN_LEFT: wrong, though its first token is TURN_LEFT's
         [13, 14, 11]],  # TURN_LEFT without the end token: wrong (greedy would go on)
        [[11, 12, IM_END], [11, 12, IM_END], [13, 15, IM_END]],
    ])
    results = evaluate_open_loop(model, [first, second], action_token_ids=TINY_ACTION_TOKENS)
    policy = results["policy"]
    assert (policy["samples"], policy["correct"], policy["excluded"]) == (6, 4, 1)
    # The diagonal is the correct samples; the wrong TURN_RIGHT text is named by its second token
    # (the first is both turns'); the answer without its end token is nobody's.
    nothing = dict.fromkeys(("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT", "other"), 0)
    assert policy["confusion"] == {"STOP": nothing | {"STOP": 1}, "MOVE_FORWARD": nothing | {"MOVE_FORWARD": 3},
                                   "TURN_LEFT": nothing | {"TURN_RIGHT": 1, "other": 1}, "TURN_RIGHT": nothing}
    assert "predicted (share of each true class's samples)" in format_open_loop(results)
    assert policy["accuracy"] == pytest.approx(4 / 6)
    assert {name: (row["samples"], row["correct"]) for name, row in policy["per_class"].items()} == {
        "STOP": (1, 1), "MOVE_FORWARD": (3, 3), "TURN_LEFT": (2, 0), "TURN_RIGHT": (0, 0)
    }
    assert policy["per_class"]["TURN_RIGHT"]["accuracy"] is None
    assert policy["majority_baseline"] == {"class": "MOVE_FORWARD", "accuracy": 0.5}
    assert results["samples"] == 7 and results["batches"] == 2


def test_inverse_accuracy_skips_episode_starts(make_model, qwen_config, monkeypatch):
    model = make_model(objectives=ObjectiveConfig(forward=False, gen=False))
    batch = synthetic_batch(qwen_config, images_per_sample=(2, 1, 2, 2), actions=(1, 1, 1, 1),
                            prev_actions=(3, -1, 0, 2))
    steer_policy(model, monkeypatch, [[[]] * 4])
    logits = torch.zeros(4, 4)
    logits[[0, 1, 2, 3], [3, 0, 1, 2]] = 1.0  # right, (episode start), wrong, right
    monkeypatch.setattr(model, "inverse_head", FixedOutputs(logits))
    inverse = evaluate_open_loop(model, [batch])["inverse"]
    assert (inverse["samples"], inverse["correct"], inverse["excluded"]) == (3, 2, 1)
    assert inverse["chance"] == 0.25
    assert inverse["per_class"]["STOP"] == {"samples": 1, "correct": 0, "accuracy": 0.0}
    assert inverse["confusion"]["STOP"] == {"STOP": 0, "MOVE_FORWARD": 1, "TURN_LEFT": 0, "TURN_RIGHT": 0}
    assert inverse["confusion"]["TURN_RIGHT"]["TURN_RIGHT"] == 1 and inverse["confusion"]["TURN_LEFT"]["TURN_LEFT"] == 1
    # Every class once: the first of the tied classes.
    assert inverse["majority_baseline"] == {"class": "STOP", "accuracy": pytest.approx(1 / 3)}


def _world_batch(qwen_config):
    batch = synthetic_batch(qwen_config, images_per_sample=(1, 1, 1, 1), actions=(1, 2, 3, 0),
                            prev_actions=(1, 1, 1, 1))
    batch["next_targets"] = torch.stack([unit(0, 3.0), unit(1, 5.0), unit(2, 2.0), unit(3, 1.0)])
    batch["next_target_mask"] = torch.tensor([True, False, True, True])  # sample 1: no next frame
    drop_answer(batch, 3)  # forward_head reads the last action token: sample 3 has none
    forward = torch.stack([unit(0, 3.0) + unit(1, 4.0), unit(1, 9.0), unit(2, 2.0), unit(3, 7.0)])
    gen = -batch["next_targets"]
    return batch, forward, gen


def test_forward_and_gen_mse_cosine_and_masks(make_model, qwen_config, monkeypatch):
    model = make_model()
    batch, forward, gen = _world_batch(qwen_config)
    steer_policy(model, monkeypatch, [[[]] * 4])
    monkeypatch.setattr(model, "forward_head", FixedOutputs(forward))
    monkeypatch.setattr(model, "gen_head", FixedOutputs(gen))
    results = evaluate_open_loop(model, [batch])

    # forward: samples 0 (error (0, 4): 16, cosine 3/5) and 2 (exact: 0, cosine 1).
    assert results["forward"]["samples"] == 2
    assert results["forward"]["mse"] == pytest.approx(16 / (2 * DIM))
    assert results["forward"]["cosine"] == pytest.approx(0.8)
    assert (results["forward"]["excluded_no_target"], results["forward"]["excluded_no_action"]) == (1, 1)
    # gen needs no action: samples 0, 2, 3, each predicted as -target (errors 36, 16, 4; cosine -1).
    assert results["gen"]["samples"] == 3
    assert results["gen"]["mse"] == pytest.approx((36 + 16 + 4) / (3 * DIM))
    assert results["gen"]["cosine"] == pytest.approx(-1.0)
    assert results["gen"]["head_space_mse"] == results["gen"]["mse"]  # target_norm "none"
    assert results["forward"]["copy_current"] is None and results["gen"]["copy_current"] is None


def test_copy_current_baseline_is_zero_when_the_next_frame_is_the_current_one(make_model, qwen_config, monkeypatch):
    model = make_model()
    batch, forward, gen = _world_batch(qwen_config)
    batch["current_targets"] = batch["next_targets"].clone()
    steer_policy(model, monkeypatch, [[[]] * 4])
    monkeypatch.setattr(model, "forward_head", FixedOutputs(forward))
    monkeypatch.setattr(model, "gen_head", FixedOutputs(gen))
    baseline = evaluate_open_loop(model, [batch])["forward"]["copy_current"]
    assert baseline["samples"] == 2 and baseline["excluded_no_current_target"] == 0
    assert (baseline["mse"], baseline["cosine"]) == (0.0, pytest.approx(1.0))
    assert baseline["model_mse"] == pytest.approx(16 / (2 * DIM))


def test_copy_current_baseline_respects_its_mask_and_pairs_the_model(make_model, qwen_config, monkeypatch):
    model = make_model()
    batch, forward, gen = _world_batch(qwen_config)
    batch["current_targets"] = torch.stack([unit(1, 3.0), unit(0, 1.0), unit(2, 2.0), unit(3, 2.0)])
    batch["current_target_mask"] = torch.tensor([True, True, False, True])  # sample 2: no cached current
    steer_policy(model, monkeypatch, [[[]] * 4])
    monkeypatch.setattr(model, "forward_head", FixedOutputs(forward))
    monkeypatch.setattr(model, "gen_head", FixedOutputs(gen))
    results = evaluate_open_loop(model, [batch])

    forward = results["forward"]["copy_current"]
    # Only sample 0: current 3·e1 against next 3·e0 (error 9 + 9, orthogonal); the model there: 16, 0.6.
    assert (forward["samples"], forward["excluded_no_current_target"]) == (1, 1)
    assert forward["mse"] == pytest.approx(18 / DIM) and forward["cosine"] == pytest.approx(0.0)
    assert forward["model_mse"] == pytest.approx(16 / DIM) and forward["model_cosine"] == pytest.approx(0.6)
    gen = results["gen"]["copy_current"]
    # Samples 0 and 3 (current 2·e3 against next e3: error 1, cosine 1).
    assert gen["samples"] == 2
    assert gen["mse"] == pytest.approx((18 + 1) / (2 * DIM)) and gen["cosine"] == pytest.approx(0.5)
    assert gen["model_mse"] == pytest.approx((36 + 4) / (2 * DIM))
    assert results["forward"]["samples"] == 2  # the unpaired metrics keep every sample with a target


def test_real_model_matches_its_logits_and_world_state_predictions(make_model, qwen_config):
    model = make_model(target_norm="standardise").eval()
    model.target_norm.set_statistics(torch.randn(DIM).numpy(), (torch.rand(DIM) + 0.5).numpy())
    batch = synthetic_batch(qwen_config, images_per_sample=(2, 1, 1), actions=(1, 2, 0), prev_actions=(3, -1, 2))
    batch["next_target_mask"] = torch.tensor([True, True, False])
    batch["current_targets"] = torch.randn(3, DIM)
    results = evaluate_open_loop(model, [dict(batch)])

    with torch.no_grad():
        logits = model(**{k: v for k, v in batch.items() if k not in ("labels", "current_targets")}).logits
        heads = model.predict_world_state(**{k: v for k, v in batch.items() if k != "current_targets"})
    labels = batch["labels"]
    expected_correct = 0
    for row in range(3):
        answer = [int(p) for p in (labels[row] != IGNORE_INDEX).nonzero().flatten() if labels[row, p] != IM_END]
        emitted = [int(logits[row, p - 1].argmax()) for p in answer] + [int(logits[row, answer[-1]].argmax())]
        expected_correct += emitted == [int(batch["input_ids"][row, p]) for p in answer] + [IM_END]
    assert results["policy"]["correct"] == expected_correct and results["policy"]["samples"] == 3

    known = batch["prev_action_labels"] >= 0
    inverse_right = (heads["inverse_logits"].argmax(-1) == batch["prev_action_labels"])[known]
    assert results["inverse"]["correct"] == int(inverse_right.sum())
    mask = batch["next_target_mask"]
    for name in ("forward", "gen"):
        features, targets = heads[f"{name}_features"][mask].double(), batch["next_targets"][mask].double()
        assert results[name]["mse"] == pytest.approx(float((features - targets).pow(2).mean()), rel=1e-5)
        normalised = model.target_norm.normalise(batch["next_targets"][mask]).double()
        head_mse = float((heads[f"{name}_prediction"][mask].double() - normalised).pow(2).mean())
        assert results[name]["head_space_mse"] == pytest.approx(head_mse, rel=1e-5)
    copy = batch["current_targets"][mask].double()
    assert results["gen"]["copy_current"]["mse"] == pytest.approx(float((copy - targets).pow(2).mean()), rel=1e-6)


def test_disabled_heads_are_not_evaluated(make_model, qwen_config, monkeypatch):
    model = make_model(objectives=ObjectiveConfig(forward=False, inverse=False, gen=False))
    steer_policy(model, monkeypatch, [[[11, 12, IM_END], [13, 14, IM_END]]])
    results = evaluate_open_loop(model, [synthetic_batch(qwen_config)])
    assert results["inverse"] is None and results["forward"] is None and results["gen"] is None
    assert results["policy"]["correct"] == 2
    assert "inverse" not in format_open_loop(results)


def test_merging_parts_equals_evaluating_all(make_model, qwen_config):
    model = make_model().eval()
    batches = [synthetic_batch(qwen_config, seed=seed) for seed in range(2)]
    for batch in batches:
        batch["current_targets"] = torch.randn(2, DIM)
    whole = evaluate_open_loop(model, batches, action_token_ids=TINY_ACTION_TOKENS)
    parts = [evaluate_open_loop(model, [batch], action_token_ids=TINY_ACTION_TOKENS) for batch in batches]
    merged = merge_open_loop(parts)
    assert merged["policy"]["per_class"] == whole["policy"]["per_class"]
    assert merged["policy"]["confusion"] == whole["policy"]["confusion"]
    assert sum(map(sum, whole["policy"]["raw"]["confusion"])) == whole["policy"]["samples"]
    assert merged["inverse"]["raw"] == whole["inverse"]["raw"]
    for name in ("forward", "gen"):
        for key in ("samples", "mse", "cosine"):
            assert merged[name][key] == pytest.approx(whole[name][key], rel=1e-9), (name, key)
        assert merged[name]["copy_current"]["mse"] == pytest.approx(whole[name]["copy_current"]["mse"])


def test_results_are_written_atomically_as_json_and_printed(tmp_path, make_model, qwen_config):
    model = make_model().eval()
    batch = synthetic_batch(qwen_config)
    batch["current_targets"] = torch.randn(2, DIM)
    results = evaluate_open_loop(model, [batch])
    path = write_open_loop(results, tmp_path / "eval" / "open_loop.json")
    assert json.loads(path.read_text()) == json.loads(json.dumps(results))
    assert [p.name for p in path.parent.iterdir()] == ["open_loop.json"]  # no temporary file left
    table = format_open_loop(results)
    for text in ("policy", "MOVE_FORWARD", "majority class", "inverse dynamics", "chance 0.25", "forward", "gen",
                 "copying the current frame", "copy MSE", "without a next-frame target"):
        assert text in table, text
    with pytest.raises(ValueError):
        write_open_loop({"nan": math.nan}, tmp_path / "bad.json")
    assert not (tmp_path / "bad.json").exists()


def test_batches_outside_the_contract_are_refused(make_model, qwen_config):
    model = make_model()
    accumulator = OpenLoopAccumulator(model)
    batch = synthetic_batch(qwen_config)
    with pytest.raises(BatchContractError, match="unknown batch keys"):
        accumulator.add_batch({**batch, "extra": torch.zeros(2)})
    with pytest.raises(BatchContractError, match="'labels'"):
        accumulator.add_batch({k: v for k, v in batch.items() if k != "labels"})
    bad_action = {**batch, "action_labels": torch.tensor([1, 7])}
    with pytest.raises(BatchContractError, match="action_labels holds values outside"):
        accumulator.add_batch(bad_action)
    assert accumulator.batches == 0 and accumulator.policy.samples == [0, 0, 0, 0]
