import pytest
import torch

from fnav_train import BatchContractError, ObjectiveConfig
from fnav_train.batch import BATCH_KEYS
from fnav_train.tiny import synthetic_batch

LOADER_KEYS = {
    "input_ids", "attention_mask", "labels", "mm_token_type_ids", "pixel_values", "image_grid_thw",
    "images_vggt", "action_labels", "prev_action_labels", "next_targets", "next_target_mask",
}


def test_synthetic_batch_has_exactly_the_loader_keys(batch):
    assert set(batch) == LOADER_KEYS
    assert LOADER_KEYS <= set(BATCH_KEYS)


def test_forward_returns_every_enabled_loss_finite(make_model, batch):
    output = make_model()(**batch)
    assert set(output.losses) == {"policy", "forward", "inverse", "gen"}
    assert all(torch.isfinite(loss) for loss in output.losses.values())
    expected = output.losses["policy"] + 0.1 * (
        output.losses["forward"] + output.losses["inverse"] + output.losses["gen"]
    )
    assert torch.allclose(output.loss, expected)


def test_fused_image_features_have_one_row_per_image_token(make_model, batch):
    model = make_model()
    from fnav_train.batch import locate_sequence_layout

    layout = locate_sequence_layout(
        batch["input_ids"], batch["attention_mask"], batch["labels"], batch["mm_token_type_ids"],
        batch["image_grid_thw"], model.merge_size,
    )
    fused = model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], batch["images_vggt"], layout)
    assert [tuple(x.shape) for x in fused.pooler_output] == [(4, 64)] * 3
    assert layout.images_per_sample == [2, 1]


def test_world_state_prediction_shapes(make_model, batch):
    predictions = make_model().predict_world_state(**{k: v for k, v in batch.items()})
    assert predictions["forward_prediction"].shape == (2, 64)
    assert predictions["gen_prediction"].shape == (2, 64)
    assert predictions["inverse_logits"].shape == (2, 4)


def test_gradients_reach_exactly_the_trainable_parameters(make_model, batch):
    model = make_model()
    model.train()
    model(**batch).loss.backward()
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    with_grad = {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    assert with_grad == trainable
    frozen_prefixes = ("model.visual.", "vggt.", "inverse_next_proj.")
    assert not any(name.startswith(frozen_prefixes) for name in trainable)
    for prefix in ("model.language_model.", "lm_head.", "merger_vggt.", "forward_head.", "inverse_head.", "gen_head."):
        assert any(name.startswith(prefix) for name in trainable), prefix
    assert not model.model.visual.training and not model.vggt.training


def test_losses_decrease_on_a_fixed_batch(make_model, batch):
    model = make_model()
    model.train()
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=3e-3)
    history = []
    for _ in range(6):
        optimizer.zero_grad()
        output = model(**batch)
        output.loss.backward()
        optimizer.step()
        history.append({name: float(loss.detach()) for name, loss in output.losses.items()})
    for name in ("policy", "forward", "inverse", "gen"):
        assert history[-1][name] < history[0][name], (name, history)


@pytest.mark.parametrize("objective", ["policy", "forward", "inverse", "gen"])
def test_each_objective_switch_changes_only_its_own_loss(make_model, batch, objective):
    reference = make_model()(**batch).losses
    model = make_model(objectives=ObjectiveConfig(**{objective: False}))
    output = model(**batch)
    assert objective not in output.losses
    for name, value in reference.items():
        if name != objective:
            assert torch.equal(output.losses[name], value), name
    head = {"forward": "forward_head", "inverse": "inverse_head", "gen": "gen_head"}.get(objective)
    if head is not None:
        assert not any(p.requires_grad for p in getattr(model, head).parameters())


def test_objective_weights_are_configurable(make_model, batch):
    model = make_model(objectives=ObjectiveConfig(policy_weight=0.0, forward_weight=1.0, inverse_weight=0.0, gen_weight=0.0))
    output = model(**batch)
    assert torch.allclose(output.loss, output.losses["forward"])


def test_policy_loss_is_cross_entropy_on_the_labelled_action_tokens_only(make_model, batch):
    model = make_model()
    policy = model(**batch).losses["policy"]
    logits = model(**{k: v for k, v in batch.items() if k != "labels"}).logits
    labels = batch["labels"]
    supervised = labels[:, 1:] != -100
    # Only the action tokens are labelled: 2 tokens each for MOVE_FORWARD and TURN_LEFT.
    assert int(supervised.sum()) == 4
    manual = torch.nn.functional.cross_entropy(logits[:, :-1][supervised], labels[:, 1:][supervised])
    assert torch.allclose(policy, manual, atol=1e-5)


def test_padding_and_prompt_tokens_are_never_supervised(make_model, batch):
    model = make_model()
    changed = {k: v.clone() for k, v in batch.items()}
    padded = batch["attention_mask"] == 0
    assert (batch["labels"][padded] == -100).all()
    changed["input_ids"][padded] = 7
    assert torch.allclose(model(**changed).losses["policy"], model(**batch).losses["policy"], atol=1e-6)


def test_inverse_ignores_episode_start_and_forward_ignores_masked_targets(make_model, qwen_config):
    model = make_model()
    batch = synthetic_batch(qwen_config, prev_actions=(-1, -1))
    output = model(**batch)
    assert output.losses["inverse"] == 0
    batch["next_target_mask"] = torch.zeros(2, dtype=torch.bool)
    output = model(**batch)
    assert output.losses["forward"] == 0 and output.losses["gen"] == 0
    output.loss.backward()  # still connected to the graph (DDP needs every head's grads)
    assert model.forward_head[3].weight.grad is not None


def test_masked_targets_are_never_used(make_model, batch):
    model = make_model()
    changed = dict(batch)
    changed["next_targets"] = batch["next_targets"].clone()
    changed["next_targets"][1] += 100.0  # sample 1 has next_target_mask False
    assert torch.equal(model(**changed).losses["forward"], model(**batch).losses["forward"])


def test_online_targets_from_the_frozen_encoder(make_model, batch):
    model = make_model()
    online = {k: v for k, v in batch.items() if k not in ("next_targets", "next_target_mask")}
    online["next_images_vggt"] = batch["images_vggt"][:, -1]
    output = model(**online)
    assert torch.isfinite(output.losses["forward"]) and torch.isfinite(output.losses["gen"])


def test_missing_targets_and_unknown_keys_are_clear_errors(make_model, batch):
    model = make_model()
    with pytest.raises(BatchContractError, match="next_targets"):
        model(**{k: v for k, v in batch.items() if k != "next_targets"})
    with pytest.raises(BatchContractError, match="unknown batch keys.*'boxes'"):
        model(**batch, boxes=torch.zeros(1))


def test_per_frame_fusion_uses_each_images_own_frame(make_model, batch):
    model = make_model(fusion_mode="per_frame")
    from fnav_train.batch import locate_sequence_layout

    def fused(images_vggt):
        layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                        batch["mm_token_type_ids"], batch["image_grid_thw"], 2)
        return model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], images_vggt, layout).pooler_output

    base = fused(batch["images_vggt"])
    later_frame_changed = batch["images_vggt"].clone()
    later_frame_changed[0, 1] = torch.rand_like(later_frame_changed[0, 1])
    changed = fused(later_frame_changed)
    assert torch.equal(changed[0], base[0])  # image 0 of sample 0 (frame-causal encoder)
    assert not torch.equal(changed[1], base[1])  # image 1 of sample 0
    assert torch.equal(changed[2], base[2])  # sample 1


def test_released_fusion_reads_only_the_current_frame(make_model, batch):
    model = make_model(fusion_mode="released")
    first = model(**batch).losses["policy"]
    changed = dict(batch)
    changed["images_vggt"] = batch["images_vggt"].clone()
    changed["images_vggt"][1, 1] = 0.5  # padding frame of sample 1 (it has one image)
    assert torch.equal(model(**changed).losses["policy"], first)
