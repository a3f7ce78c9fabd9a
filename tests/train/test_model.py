import pytest
import torch

from fnav_train import BatchContractError, ObjectiveConfig
from fnav_data.loader import BATCH_KEYS
from fnav_train.model.tiny import IM_END
from tiny_batches import synthetic_batch


def test_synthetic_batch_has_exactly_the_loader_keys(batch):
    assert set(batch) == set(BATCH_KEYS)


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
    from fnav_train.model.batch import locate_sequence_layout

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
    mergers = ("model.visual.merger.", "model.visual.deepstack_merger_list.")
    assert not any(name.startswith(frozen_prefixes) and not name.startswith(mergers) for name in trainable)
    for prefix in ("model.language_model.", "lm_head.", "merger_vggt.", "forward_head.", "inverse_head.", "gen_head.",
                   *mergers):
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
    model = make_model(
        objectives=ObjectiveConfig(policy_weight=0.0, forward_weight=1.0, inverse_weight=0.0, gen_weight=0.0)
    )
    output = model(**batch)
    assert torch.allclose(output.loss, output.losses["forward"])


def test_policy_loss_is_cross_entropy_on_the_labelled_action_tokens_only(make_model, batch):
    model = make_model()
    policy = model(**batch).losses["policy"]
    logits = model(**{k: v for k, v in batch.items() if k != "labels"}).logits
    labels = batch["labels"]
    supervised = labels[:, 1:] != -100
    # Only the answer is labelled: 2 tokens each for MOVE_FORWARD and TURN_LEFT, plus the
    # <|im_end|> closing each answer (the loader's default).
    assert int(supervised.sum()) == 6
    assert int((labels == IM_END).sum()) == 2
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


@pytest.mark.parametrize("reference_frame", ["first", "last"])
def test_per_frame_fusion_uses_each_images_own_frame(make_model, batch, reference_frame):
    model = make_model(fusion_mode="per_frame", reference_frame=reference_frame)
    from fnav_train.model.batch import locate_sequence_layout

    def fused(images_vggt):
        layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                        batch["mm_token_type_ids"], batch["image_grid_thw"], 2)
        fused = model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], images_vggt, layout)
        return fused.pooler_output

    base = fused(batch["images_vggt"])
    # The encoder is causal over the frames it streams: in time order ("first") frame 1 cannot
    # change image 0; newest first ("last") frame 0 cannot change image 1.
    unseen, seen = (1, 0) if reference_frame == "first" else (0, 1)
    frame_changed = batch["images_vggt"].clone()
    frame_changed[0, unseen] = torch.rand_like(frame_changed[0, unseen])
    changed = fused(frame_changed)
    assert torch.equal(changed[seen], base[seen])
    assert not torch.equal(changed[unseen], base[unseen])  # the changed frame's own image
    assert torch.equal(changed[2], base[2])  # sample 1


def test_released_fusion_reads_only_the_current_frame(make_model, batch):
    model = make_model(fusion_mode="released")
    first = model(**batch).losses["policy"]
    changed = dict(batch)
    changed["images_vggt"] = batch["images_vggt"].clone()
    changed["images_vggt"][1, 1] = 0.5  # padding frame of sample 1 (it has one image)
    assert torch.equal(model(**changed).losses["policy"], first)


def test_forward_head_reads_the_last_action_token_not_a_labelled_im_end(make_model, qwen_config):
    from fnav_train.model.batch import locate_sequence_layout

    model = make_model()
    with_end = synthetic_batch(qwen_config, label_im_end=True)
    without_end = synthetic_batch(qwen_config, label_im_end=False)
    layouts = [
        locate_sequence_layout(b["input_ids"], b["attention_mask"], b["labels"], b["mm_token_type_ids"],
                               b["image_grid_thw"], 2, model.config.answer_end_token_ids)
        for b in (with_end, without_end)
    ]
    end_positions = (with_end["input_ids"] == IM_END).nonzero()[:, 1]
    assert layouts[0].action_index.tolist() == (end_positions - 1).tolist()
    assert torch.equal(layouts[0].action_index, layouts[1].action_index)
    assert torch.equal(layouts[0].context_index, layouts[1].context_index)
    # h_act is causal up to the last action token: what follows it cannot change L_forward.
    changed = {k: v.clone() for k, v in with_end.items()}
    changed["input_ids"][changed["input_ids"] == IM_END] = 7
    reference = model(**with_end).losses["forward"]
    assert torch.equal(model(**changed).losses["forward"], reference)
    assert torch.equal(model(**without_end).losses["forward"], reference)


def _positions_from_tokens(batch, qwen_config):
    """Where the heads must read, found from the raw tokens (independently of the model)."""
    rows = []
    for ids, labels in zip(batch["input_ids"], batch["labels"]):
        image = (ids == qwen_config.image_token_id).nonzero()[:, 0].tolist()
        spans, start = [], image[0]
        for a, b in zip(image, image[1:] + [None]):
            if b != a + 1:
                spans.append((start, a + 1))
                start = b
        labelled = (labels != -100).nonzero()[:, 0]
        actions = [int(p) for p in labelled if int(labels[p]) != IM_END]
        rows.append(dict(current=spans[-1], previous=spans[-2] if len(spans) > 1 else spans[-1],
                         context=int(labelled[0]) - 1, action=actions[-1]))
    return rows


def test_heads_read_exactly_the_designed_summaries(make_model, batch, qwen_config):
    model = make_model()
    inputs = {}
    for name in ("forward_head", "inverse_head", "gen_head"):
        getattr(model, name).register_forward_hook(
            lambda module, args, output, name=name: inputs.__setitem__(name, args[0].detach())
        )
    model(**batch)
    from fnav_train.model.batch import locate_sequence_layout

    layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                    batch["mm_token_type_ids"], batch["image_grid_thw"], 2, (IM_END,))
    with torch.no_grad():
        hidden = model._hidden_states(batch["input_ids"], batch["attention_mask"], batch["mm_token_type_ids"],
                                      batch["pixel_values"], batch["image_grid_thw"], batch["images_vggt"], layout)
    for row, where in enumerate(_positions_from_tokens(batch, qwen_config)):
        h = hidden[row]
        current = h[slice(*where["current"])].mean(0)
        previous = h[slice(*where["previous"])].mean(0)
        context, action, observation = h[where["context"]], h[where["action"]], h[where["current"][1] - 1]
        torch.testing.assert_close(inputs["inverse_head"][row],
                                   torch.cat((context, previous, current, current - previous)))
        torch.testing.assert_close(inputs["forward_head"][row], torch.cat((observation, action)))
        torch.testing.assert_close(inputs["gen_head"][row], torch.cat((context, current)))
    # Sample 0 has a history: its "previous" image is the second-to-last one, not the current.
    assert not torch.allclose(inputs["inverse_head"][0, 64:128], inputs["inverse_head"][0, 128:192])
