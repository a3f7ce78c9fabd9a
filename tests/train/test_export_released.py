"""export_released writes a released-style FutureNav directory that loads back exactly."""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from fnav_train import CheckpointMismatchError, FutureNavModel
from fnav_train.model.export import (
    FNAV_CONFIG_KEY,
    INDEX_NAME,
    SINGLE_WEIGHTS_NAME,
    TARGET_NORM_NAME,
    ExportError,
    export_released,
    exported_config,
    load_exported,
    parse_size,
)
from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config
from tiny_batches import synthetic_batch

SETTINGS = dict(fusion_alpha=0.3, merger_hidden_dim=48, reference_frame="first", target_norm="standardise")


def _model_with_statistics(make_model, **overrides):
    model = make_model(**{**SETTINGS, **overrides})
    dim = model.vggt.feature_dim
    if model.config.target_norm == "standardise":
        rng = np.random.default_rng(0)
        model.target_norm.set_statistics(rng.normal(size=dim), rng.uniform(0.5, 2.0, size=dim))
    return model.eval()


def _file_keys(directory):
    keys = {}
    for file in sorted(directory.glob("model*.safetensors")):
        with safe_open(str(file), framework="pt") as handle:
            keys.update(dict.fromkeys(handle.keys(), file.name))
    return keys


def _assert_same_tensors(a, b):
    state_a, state_b = a.state_dict(), b.state_dict()
    assert list(state_a) == list(state_b)
    for key, value in state_a.items():
        assert value.dtype == state_b[key].dtype, key
        assert torch.equal(value, state_b[key]), key


def test_round_trip_keeps_every_tensor_setting_and_prediction(tmp_path, make_model, qwen_config):
    model = _model_with_statistics(make_model)
    report = export_released(model, tmp_path / "export")
    out = tmp_path / "export"

    assert report.weight_files == [SINGLE_WEIGHTS_NAME] and report.target_norm_file == TARGET_NORM_NAME
    assert sorted(p.name for p in out.iterdir()) == ["config.json", TARGET_NORM_NAME, SINGLE_WEIGHTS_NAME]
    config = json.loads((out / "config.json").read_text())
    assert (config["lam"], config["vggt_merger_hidden_dim"], config["reference_frame"]) == (0.3, 48, "first")
    assert config["architectures"] == ["Qwen3VLForFutureNav"] and config["model_type"] == "qwen3_vl"
    assert config["tie_word_embeddings"] is False and config["text_config"]["tie_word_embeddings"] is False
    # Released naming only: target-norm statistics stay out of the files the released loader reads.
    keys = _file_keys(out)
    assert set(keys) == {k for k in model.state_dict() if not k.startswith("target_norm.")}
    assert {k.split(".")[0] for k in keys} == {
        "model", "lm_head", "vggt", "merger_vggt", "forward_head", "inverse_head", "gen_head", "inverse_next_proj"
    }

    loaded, load_report = load_exported(out)
    assert loaded.config == model.config
    # A loaded export exports to the same config.json (the extras it read back are replaced, not doubled).
    export_released(loaded, tmp_path / "again")
    assert json.loads((tmp_path / "again" / "config.json").read_text()) == config
    _assert_same_tensors(model, loaded)
    assert "target_norm.mean" in load_report.loaded
    loaded.eval()
    batch = synthetic_batch(qwen_config)
    with torch.no_grad():
        expected, got = model(**batch), loaded(**batch)
        for name in expected.losses:
            assert torch.equal(expected.losses[name], got.losses[name]), name
        predicted = loaded.predict_world_state(**batch)
        for name, value in model.predict_world_state(**batch).items():
            assert torch.equal(value, predicted[name]), name


def test_released_loader_path_reads_the_released_fields(tmp_path, make_model):
    model = _model_with_statistics(make_model, target_norm="none", fusion_mode="released")
    export_released(model, tmp_path)
    # What the released config carries, read the way released checkpoints are read.
    settings, notes = FutureNavModel.released_config(tmp_path, base=tiny_futurenav_config())
    assert (settings.fusion_alpha, settings.merger_hidden_dim, settings.reference_frame) == (0.3, 48, "first")
    assert settings.fusion_mode == "released" and "from config.json" in notes[0]
    assert exported_config(tmp_path) == model.config
    loaded, report = FutureNavModel.from_released_checkpoint(tmp_path, settings)
    _assert_same_tensors(model, loaded)
    assert not report.ignored


def test_shards_and_index_like_save_pretrained(tmp_path, make_model):
    model = _model_with_statistics(make_model)
    report = export_released(model, tmp_path / "sharded", max_shard_size="200KB")
    out = tmp_path / "sharded"
    count = len(report.weight_files)
    assert count > 2
    assert report.weight_files == [f"model-{i:05d}-of-{count:05d}.safetensors" for i in range(1, count + 1)]
    assert not (out / SINGLE_WEIGHTS_NAME).exists()

    index = json.loads((out / INDEX_NAME).read_text())
    assert index["weight_map"] == _file_keys(out)
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("target_norm.")}
    assert index["metadata"]["total_size"] == sum(v.numel() * v.element_size() for v in state.values())
    assert index["metadata"]["total_parameters"] == sum(v.numel() for v in state.values())
    sizes = {}
    for file in report.weight_files:
        with safe_open(str(out / file), framework="pt") as handle:
            assert handle.metadata() == {"format": "pt"}
            sizes[file] = sum(handle.get_tensor(k).numel() * handle.get_tensor(k).element_size() for k in handle.keys())
    # Only a single tensor larger than the limit may pass it (it gets a shard of its own).
    for file, size in sizes.items():
        assert size <= 200_000 or len([k for k, f in index["weight_map"].items() if f == file]) == 1, file

    loaded, _ = load_exported(out)
    _assert_same_tensors(model, loaded)


def test_tied_embeddings_are_written_once_and_tied_back(tmp_path):
    qwen = tiny_qwen3vl_config()
    qwen.tie_word_embeddings = True
    torch.manual_seed(0)
    model = FutureNavModel.from_qwen_config(qwen, tiny_futurenav_config()).eval()
    assert model.lm_head.weight is model.model.language_model.embed_tokens.weight
    report = export_released(model, tmp_path)
    assert report.tied_lm_head
    assert "lm_head.weight" not in _file_keys(tmp_path)
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["tie_word_embeddings"] is True and config["text_config"]["tie_word_embeddings"] is True

    loaded, _ = load_exported(tmp_path)
    assert loaded.lm_head.weight.data_ptr() == loaded.model.language_model.embed_tokens.weight.data_ptr()
    _assert_same_tensors(model, loaded)


def test_a_config_claiming_tied_weights_that_differ_is_refused(tmp_path):
    model = FutureNavModel.from_qwen_config(tiny_qwen3vl_config(), tiny_futurenav_config())
    model.qwen_config.tie_word_embeddings = True  # claimed after the weights were built untied
    with pytest.raises(ExportError, match="lm_head"):
        export_released(model, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []  # nothing left behind


def test_refuses_a_non_empty_directory_unless_overwrite(tmp_path, make_model):
    model = _model_with_statistics(make_model, target_norm="none")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    with pytest.raises(FileExistsError, match="not empty"):
        export_released(model, out)
    assert (out / "keep.txt").read_text() == "precious"

    export_released(model, out, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / SINGLE_WEIGHTS_NAME).is_file()
    # Only the export is left beside it: no staging or old directories.
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_bfloat16_export_loads_back_in_bfloat16(tmp_path, make_model):
    model = _model_with_statistics(make_model, target_norm="none")
    report = export_released(model, tmp_path, dtype=torch.bfloat16)
    assert report.dtype == "bfloat16"
    assert report.total_size == sum(
        v.numel() * (v.element_size() if k.startswith("vggt.") else 2) for k, v in model.state_dict().items())
    loaded, _ = load_exported(tmp_path)
    for key, value in model.state_dict().items():
        got = loaded.state_dict()[key]
        # The spatial encoder keeps float32, as fnav and the release run it.
        want = value if key.startswith("vggt.") else value.to(torch.bfloat16)
        assert got.dtype == want.dtype and torch.equal(got, want), key


def test_mixed_dtypes_without_dtype_are_refused(tmp_path, make_model):
    model = make_model()
    model.gen_head.to(torch.bfloat16)
    with pytest.raises(ExportError, match="mix dtypes"):
        export_released(model, tmp_path / "out")


def test_missing_target_statistics_file_is_an_error(tmp_path, make_model):
    export_released(_model_with_statistics(make_model), tmp_path)
    (tmp_path / TARGET_NORM_NAME).unlink()
    with pytest.raises(CheckpointMismatchError, match=TARGET_NORM_NAME):
        load_exported(tmp_path)


def test_assets_are_copied_and_fnav_config_is_in_config_json(tmp_path, make_model):
    base = tmp_path / "base"
    base.mkdir()
    (base / "tokenizer.json").write_text("{}")
    (base / "preprocessor_config.json").write_text("{}")
    (base / "model.safetensors").write_text("not copied")
    report = export_released(make_model(), tmp_path / "out", assets_from=base)
    assert report.assets == ["tokenizer.json", "preprocessor_config.json"]
    assert (tmp_path / "out" / "tokenizer.json").read_text() == "{}"
    assert FNAV_CONFIG_KEY in json.loads((tmp_path / "out" / "config.json").read_text())


def test_parse_size():
    assert parse_size("5GB") == 5 * 10**9
    assert parse_size("2MiB") == 2 * 2**20
    assert parse_size(123) == 123
    with pytest.raises(ValueError, match="not a size"):
        parse_size("lots")


def test_config_json_holds_rope_as_the_released_loader_reads_it(tmp_path, make_model):
    """transformers 4.57 (the release's) reads a text config's RoPE from rope_scaling + rope_theta
    and fails without rope_scaling; 5.x reads those names back into rope_parameters."""
    model = make_model()
    export_released(model, tmp_path)
    text = json.loads((tmp_path / "config.json").read_text())["text_config"]
    rope = dict(model.qwen_config.text_config.rope_parameters)
    assert "rope_parameters" not in text
    assert text["rope_theta"] == rope.pop("rope_theta") and text["rope_scaling"] == rope
    loaded, _ = load_exported(tmp_path)
    assert loaded.qwen_config.text_config.rope_parameters == model.qwen_config.text_config.rope_parameters
