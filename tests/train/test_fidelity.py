"""Training optimises exactly the model the paper describes: no sample sees another sample's
frames, the multimodal merger trains, the spatial encoder's reference frame is the released one
(and said), and a model is never silently built on a random spatial encoder."""

from __future__ import annotations

import pytest
import torch

from fnav_train import FutureNavModel
from fnav_train.model.batch import locate_sequence_layout
from fnav_train.model.tiny import tiny_futurenav_config
from tiny_batches import synthetic_batch

MODES = [("per_frame", "last"), ("per_frame", "first"), ("released", "last"), ("released", "first")]


def three_samples(qwen_config, seed=0):
    return synthetic_batch(qwen_config, images_per_sample=(3, 1, 2), actions=(1, 2, 3), prev_actions=(2, -1, 1),
                           seed=seed)


def per_sample_outputs(model, batch):
    """Everything sample-specific the model computes: its fused image embeddings, its logits and
    its head outputs, one entry per sample."""
    with torch.no_grad():
        layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                        batch["mm_token_type_ids"], batch["image_grid_thw"], model.merge_size,
                                        model.config.answer_end_token_ids)
        embeds = model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], batch["images_vggt"],
                                            layout).pooler_output
        logits = model(**{**batch, "labels": None}).logits
        heads = model.predict_world_state(**batch)
    per_sample, start = [], 0
    for b, count in enumerate(layout.images_per_sample):
        per_sample.append({
            "embeddings": torch.cat(embeds[start:start + count]),
            "logits": logits[b, : int(batch["attention_mask"][b].sum())],
            **{k: v[b] for k, v in heads.items()},
        })
        start += count
    return per_sample


@pytest.mark.parametrize(("fusion_mode", "reference_frame"), MODES)
def test_no_sample_sees_another_samples_frames(make_model, qwen_config, fusion_mode, reference_frame):
    model = make_model(fusion_mode=fusion_mode, reference_frame=reference_frame)
    batch = three_samples(qwen_config)
    before = per_sample_outputs(model, batch)
    changed = dict(batch)
    changed["images_vggt"] = batch["images_vggt"].clone()
    changed["images_vggt"][1, 0] = torch.rand_like(changed["images_vggt"][1, 0])  # sample 1's only frame
    after = per_sample_outputs(model, changed)
    for b in (0, 2):
        for key, value in before[b].items():
            assert torch.equal(value, after[b][key]), (b, key)
    assert not torch.equal(before[1]["embeddings"], after[1]["embeddings"]), "sample 1 does see its own frame"


@pytest.mark.parametrize(("fusion_mode", "reference_frame"), MODES)
def test_a_samples_outputs_do_not_depend_on_the_rest_of_the_batch(make_model, qwen_config, fusion_mode,
                                                                   reference_frame):
    model = make_model(fusion_mode=fusion_mode, reference_frame=reference_frame)
    batch = three_samples(qwen_config)
    together = per_sample_outputs(model, batch)
    alone = synthetic_batch(qwen_config, images_per_sample=(3,), actions=(1,), prev_actions=(2,), seed=0)
    n = int(batch["attention_mask"][0].sum())
    for key in ("input_ids", "attention_mask", "labels", "mm_token_type_ids"):
        alone[key] = batch[key][:1, :n]
    alone["pixel_values"] = batch["pixel_values"][: 3 * 16]
    alone["image_grid_thw"] = batch["image_grid_thw"][:3]
    alone["images_vggt"] = batch["images_vggt"][:1, :3]
    single = per_sample_outputs(model, alone)[0]
    for key, value in single.items():
        torch.testing.assert_close(together[0][key], value, rtol=1e-5, atol=1e-5, msg=key)


@pytest.mark.parametrize("reference_frame", ["last", "first"])
def test_released_fusion_equals_the_released_algorithm_at_batch_size_1(make_model, qwen_config, reference_frame):
    """The release: stream the sample's frames (newest first for reference_frame "last"), keep
    the last streamed frame's features, 2x2-merge them, stretch linearly over all image tokens,
    add alpha times that to the Qwen image embeddings."""
    model = make_model(fusion_mode="released", reference_frame=reference_frame)
    with torch.no_grad():
        model.vggt.aggregator.camera_token.normal_()
        model.vggt.aggregator.register_token.normal_()
    batch = synthetic_batch(qwen_config, images_per_sample=(3,), actions=(1,), prev_actions=(2,),
                            vggt_size=(70, 98))
    layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                    batch["mm_token_type_ids"], batch["image_grid_thw"], 2)
    with torch.no_grad():
        ours = torch.cat(model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"],
                                                    batch["images_vggt"], layout).pooler_output)
        qwen = torch.cat(model.model.get_image_features(batch["pixel_values"], batch["image_grid_thw"],
                                                        return_dict=True).pooler_output)
        rows, columns, merger = 70 // 14, 98 // 14, model.merger_vggt
        streamed = [2, 1, 0] if reference_frame == "last" else [0, 1, 2]
        state = None
        for k in streamed:
            features, state = model.vggt.encode_stream(batch["images_vggt"][0:1, k], state)
        grid = features.view(1, rows, columns, -1)[:, :4, :6].reshape(1, 2, 2, 3, 2, -1).permute(0, 1, 3, 2, 4, 5)
        spatial = merger.mlp(merger.ln_q(grid).reshape(-1, 4 * grid.shape[-1]))  # 2x3 merged tokens
        assert spatial.shape[0] == 6 and qwen.shape[0] == 3 * 4
        stretched = torch.nn.functional.interpolate(spatial.T[None], size=12, mode="linear", align_corners=False)[0].T
    torch.testing.assert_close(ours, qwen + 0.2 * stretched)


def test_per_frame_fusion_gives_each_image_its_own_frame_whatever_the_reference(make_model, qwen_config):
    """With reference "last" the frames are streamed newest first; each image must still get the
    features of its own frame, as the encoder computed them in that order."""
    model = make_model(reference_frame="last")
    batch = synthetic_batch(qwen_config, images_per_sample=(3,), actions=(1,), prev_actions=(2,))
    with torch.no_grad():
        reversed_features = model.vggt.encode(batch["images_vggt"][:, [2, 1, 0]])
        layout = locate_sequence_layout(batch["input_ids"], batch["attention_mask"], batch["labels"],
                                        batch["mm_token_type_ids"], batch["image_grid_thw"], 2)
        qwen = model.model.get_image_features(batch["pixel_values"], batch["image_grid_thw"],
                                              return_dict=True).pooler_output
        ours = model.fused_image_features(batch["pixel_values"], batch["image_grid_thw"], batch["images_vggt"],
                                          layout).pooler_output
        rows, columns = 56 // 14, 84 // 14
        for k in range(3):  # image k's spatial part comes from streamed position 2 - k
            merged = model.merger_vggt(reversed_features[0, 2 - k][None], rows, columns)[0]
            grid = merged.reshape(*model.merger_vggt.merged_grid(rows, columns), -1).permute(2, 0, 1)[None]
            expected = torch.nn.functional.interpolate(grid, size=(2, 2), mode="bilinear", align_corners=False)
            torch.testing.assert_close(ours[k], qwen[k] + 0.2 * expected[0].flatten(1).T)


def test_the_multimodal_merger_trains_by_default_and_can_be_frozen(make_model, qwen_config):
    batch = synthetic_batch(qwen_config)
    for train_merger in (True, False):
        model = make_model(train_visual_merger=train_merger)
        merger_params = [p for m in model.visual_mergers() for p in m.parameters()]
        assert len(model.visual_mergers()) == 1 + len(qwen_config.vision_config.deepstack_visual_indexes)
        trainable = {id(p) for p in model.trainable_parameters()}
        assert all((id(p) in trainable) == train_merger for p in merger_params)
        model(**batch).loss.backward()
        assert all((p.grad is not None and bool(p.grad.abs().sum() > 0)) == train_merger for p in merger_params)
        tower = [p for n, p in model.model.visual.named_parameters() if "merger" not in n]
        assert tower and all(not p.requires_grad and p.grad is None for p in tower), "the tower stays frozen"


def test_the_deepstack_mergers_can_stay_frozen_as_the_released_training_script_leaves_them(make_model, qwen_config):
    """The released ``set_model`` unfreezes ``visual.merger`` alone; ``train_deepstack_mergers=False``
    trains that, the default trains the deepstack mergers too (tests/train/test_released_model.py
    compares both with the release itself)."""
    batch = synthetic_batch(qwen_config)
    for deepstack in (True, False):
        model = make_model(train_deepstack_mergers=deepstack)
        model(**batch).loss.backward()
        merger, *deepstack_mergers = model.visual_mergers()
        assert deepstack_mergers
        assert all(p.requires_grad and p.grad is not None for p in merger.parameters())
        assert all(p.requires_grad == deepstack and (p.grad is not None) == deepstack
                   for m in deepstack_mergers for p in m.parameters())


def test_from_qwen3vl_refuses_a_random_spatial_encoder(tmp_path, qwen_config):
    from transformers import Qwen3VLForConditionalGeneration

    Qwen3VLForConditionalGeneration(qwen_config).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="spatial_weights"):
        FutureNavModel.from_qwen3vl(tmp_path, tiny_futurenav_config())
    FutureNavModel.from_qwen3vl(tmp_path, tiny_futurenav_config(), allow_random_spatial_encoder=True)


@pytest.mark.parametrize("in_config", [None, "first", "last"])
def test_a_released_checkpoint_sets_and_reports_its_reference_frame(tmp_path, qwen_config, in_config):
    from safetensors.torch import save_file
    from transformers import Qwen3VLConfig

    config = Qwen3VLConfig.from_dict(qwen_config.to_dict())
    config.lam, config.vggt_merger_hidden_dim = 0.3, 64
    if in_config is not None:
        config.reference_frame = in_config
    config.save_pretrained(tmp_path)
    expected = in_config or "first"  # the released model code's default when config.json is silent
    settings, notes = FutureNavModel.released_config(tmp_path, base=tiny_futurenav_config())
    assert (settings.reference_frame, settings.fusion_mode, settings.fusion_alpha) == (expected, "released", 0.3)
    assert settings.spatial == tiny_futurenav_config().spatial, "the rest of the base config is kept"
    assert any(f"reference_frame {expected!r}" in n for n in notes)
    assert any("does not say" in n for n in notes) == (in_config is None)
    torch.manual_seed(0)
    source = FutureNavModel.from_qwen_config(qwen_config, settings)
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(tmp_path / "model.safetensors"))
    model, report = FutureNavModel.from_released_checkpoint(tmp_path, settings)
    assert model.config.reference_frame == expected and f"reference_frame {expected!r}" in str(report)
