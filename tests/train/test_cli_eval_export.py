"""`fnav-train eval`, `export` and `plot`, and `load_run_model`, on a 2-step tiny run (one process).

The run (smoke-cpu.yaml, a checkpoint after each step) is made once per module; tests that damage
it work on a copy. The reference for "the checkpoint's model" is the training path itself: a
fresh ``build_model`` loaded through ``CheckpointManager`` + ``ModelOptimizerState``, as resume does.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors import safe_open

from fnav_data.loader import FutureNavDataset, identity
from fnav_helpers import build_with_targets
from fnav_train import cli
from fnav_train.commands.export import export_assets_dir
from fnav_train.run.checkpoints import CheckpointError, CheckpointManager, ModelOptimizerState
from fnav_train.model.export import exported_prompt, load_exported
from fnav_train.run.model import build_model
from fnav_train.run.resolved import resolve_run
from fnav_train.run.tokenizer import build_tokenizer, tokenizer_path
from fnav_train.serve.inference import ActionVocabulary
from fnav_train.train.optim import build_optimizer
from fnav_train.evaluate.open_loop import evaluate_open_loop
from fnav_train.run.loading import load_run_config
from fnav_train.run.model import load_run_model

SMOKE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "smoke-cpu.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_with_targets(tmp_path_factory.mktemp("eval-data"), n_videos=2, seed=3, episode_len=(4, 7))


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    settings = [f"data.datasets=[{dataset}]", "schedule.total_steps=2", "schedule.warmup_steps=1",
                "checkpoint.every=1", "data.num_workers=0", "logging.tensorboard=false", "logging.progress_bar=false"]
    assert cli.main(["train", "--config", str(SMOKE), "--out", str(run),
                     *[part for setting in settings for part in ("--set", setting)]]) == 0
    return run


def checkpoint_model(run: Path) -> torch.nn.Module:
    """The newest checkpoint's model as training's resume loads it."""
    config = load_run_config(run / "config.yaml")
    model = build_model(resolve_run(config, run))
    state = {"weights": ModelOptimizerState(model, build_optimizer(model, config))}
    loaded = CheckpointManager(run / "checkpoints", keep_last=3, report=lambda message: None).load(state)
    assert loaded is not None
    return model.eval()


@pytest.fixture(scope="module")
def reference(run):
    return checkpoint_model(run)


def eval_batches(run: Path, dataset: Path, batch_size: int, count: int) -> list[dict]:
    """The first ``count`` batches in dataset order, with the copy baseline's current targets."""
    config = load_run_config(run / "config.yaml")
    data = config.data
    part = FutureNavDataset(dataset, build_tokenizer(config, run), features=data.features, min_pixels=data.min_pixels,
                            max_pixels=data.max_pixels, vggt_width=data.vggt_width, missing_targets="mask",
                            current_targets=True, shared_slots=0)
    loader = torch.utils.data.DataLoader(part, batch_size=batch_size, collate_fn=identity)
    return [batch for batch, _ in zip(loader, range(count))]


def assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    state_a, state_b = a.state_dict(), b.state_dict()
    assert list(state_a) == list(state_b)
    for key, value in state_a.items():
        assert value.dtype == state_b[key].dtype and torch.equal(value, state_b[key]), key


# ------------------------------------------------------------------------------ load_run_model
def test_load_run_model_is_the_checkpoints_model_on_one_process(run, reference, capsys):
    model, resolved, step = load_run_model(run)
    assert step == 2 and resolved.config == load_run_config(run / "config.yaml") and not model.training
    assert_same_state(model, reference)
    err = capsys.readouterr().err
    assert "fnav-train: loaded " in err and "step-0000002 (step 2): " in err

    first, _, step = load_run_model(run, step=1, report=None)
    assert step == 1
    trained = {name for name, p in first.named_parameters() if p.requires_grad}
    changed = {key for key, value in first.state_dict().items() if not torch.equal(value, model.state_dict()[key])}
    assert changed and changed <= trained  # step 1 differs in trained weights only

    with pytest.raises(CheckpointError, match=r"tiny: checkpoint step 5 \(step-0000005\) cannot be used: the "
                                              r"directory does not exist \(checkpoints in .*: 1, 2\)"):
        load_run_model(run, step=5)


def test_load_run_model_skips_a_damaged_checkpoint_and_names_the_run(run, tmp_path, capsys):
    damaged = tmp_path / "damaged"
    shutil.copytree(run, damaged)
    (damaged / "checkpoints" / "step-0000002" / "__0_0.distcp").unlink()
    model, _, step = load_run_model(damaged)
    assert step == 1
    err = capsys.readouterr().err
    assert "skipping checkpoint step-0000002: file __0_0.distcp is missing" in err
    with pytest.raises(CheckpointError, match=r"damaged: checkpoint step 2 .*file __0_0\.distcp is missing"):
        load_run_model(damaged, step=2)
    shutil.rmtree(damaged / "checkpoints")
    with pytest.raises(CheckpointError, match=r"damaged: no usable checkpoint .*no checkpoint yet"):
        load_run_model(damaged)
    assert cli.main(["export", str(tmp_path / "elsewhere"), str(tmp_path / "out")]) == 2
    assert "elsewhere: no such run directory" in capsys.readouterr().err


# ------------------------------------------------------------------------------ export
def test_export_loads_back_with_the_checkpoints_tensors_and_predictions(run, dataset, reference, tmp_path, capsys):
    out = tmp_path / "export"
    assert cli.main(["export", str(run), str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"checkpoint step-0000002 (step 2), to {out}" in printed
    assert "model.safetensors" in printed and f"tokenizer / processor files from {run}: tokenizer.json" in printed
    # The run's own word vocabulary travels with the model: serve and the released agent read it.
    assert (out / "tokenizer.json").read_bytes() == (run / "tokenizer.json").read_bytes()
    # So does its prompt, which serve and the Habitat agent then prompt with.
    data = load_run_config(run / "config.yaml").data
    assert exported_prompt(out) == {"system_prompt": data.system_prompt, "user_template": data.user_template}

    exported, _ = load_exported(out)
    exported.eval()
    assert_same_state(exported, reference)
    with safe_open(str(out / "model.safetensors"), framework="pt") as handle:
        state = reference.state_dict()
        for key in handle.keys():
            assert torch.equal(handle.get_tensor(key), state[key]), key

    batch = eval_batches(run, dataset, batch_size=3, count=1)[0]
    batch = {key: value for key, value in batch.items() if not key.startswith("current_")}
    with torch.no_grad():
        a, b = reference(**batch), exported(**batch)
        assert torch.equal(a.loss, b.loss) and a.losses and a.losses.keys() == b.losses.keys()
        assert all(torch.equal(a.losses[k], b.losses[k]) for k in a.losses)
        assert a.predictions.keys() == b.predictions.keys()
        assert all(torch.equal(a.predictions[k], b.predictions[k]) for k in a.predictions)
        world_a, world_b = reference.predict_world_state(**batch), exported.predict_world_state(**batch)
        assert world_a.keys() == world_b.keys() and all(torch.equal(world_a[k], world_b[k]) for k in world_a)

    assert cli.main(["export", str(run), str(out), "--dtype", "bfloat16"]) == 1
    assert "is not empty; pass --overwrite to replace it" in capsys.readouterr().err
    assert cli.main(["export", str(run), str(out), "--dtype", "bfloat16", "--step", "1", "--overwrite",
                     "--max-shard-size", "500KB"]) == 0
    assert "step-0000001 (step 1)" in capsys.readouterr().out
    config = json.loads((out / "config.json").read_text())
    assert config["dtype"] == "bfloat16"
    assert json.loads((out / "model.safetensors.index.json").read_text())["weight_map"]
    half, _ = load_exported(out)
    assert half.lm_head.weight.dtype == torch.bfloat16


def test_export_copies_the_tokenizer_files_of_a_real_tokenizer(tmp_path):
    config = load_run_config(SMOKE, ["data.datasets=[x]"])
    run = tmp_path / "run"
    assert export_assets_dir(tokenizer_path(config, run)) == run  # the tiny run's own RUN/tokenizer.json
    model_dir = tmp_path / "Qwen3-VL"
    qwen = dataclasses.replace(config, model=dataclasses.replace(config.model, kind="qwen3vl", path=str(model_dir)),
                               data=dataclasses.replace(config.data, tokenizer=None))
    assert export_assets_dir(tokenizer_path(qwen, run)) == model_dir  # <model.path>/tokenizer.json
    own = dataclasses.replace(qwen, data=dataclasses.replace(qwen.data,
                                                             tokenizer=str(tmp_path / "t" / "tokenizer.json")))
    assert export_assets_dir(tokenizer_path(own, run)) == tmp_path / "t"
    other = dataclasses.replace(qwen, data=dataclasses.replace(qwen.data, tokenizer=str(tmp_path / "vocab.json")))
    assert export_assets_dir(tokenizer_path(other, run)) is None  # the released agent would not find it


# ------------------------------------------------------------------------------ eval
def test_eval_on_the_runs_data_prints_the_table_and_writes_open_loop_json(run, dataset, reference, capsys):
    assert cli.main(["eval", str(run), "--max-batches", "3", "--batch-size", "2"]) == 0
    printed = capsys.readouterr().out
    print(printed)
    assert "checkpoint step-0000002 (step 2), on cpu" in printed
    assert "the run's data.datasets: its training data, not held out" in printed
    assert f"dataset  {dataset} (" in printed and "features targets (the run's data.features)" in printed
    assert "open-loop evaluation: 6 samples in 3 batches" in printed
    assert f"wrote {run / 'eval' / 'open_loop.json'}" in printed

    results = json.loads((run / "eval" / "open_loop.json").read_text())
    evaluated = results.pop("evaluated")
    assert evaluated["step"] == 2 and evaluated["datasets"] == [str(dataset)] and evaluated["features"] == "targets"
    assert results["forward"]["copy_current"] is not None  # the baseline's current targets were read
    # The same numbers as the checkpoint's model over the first batches in dataset order.
    actions = ActionVocabulary.from_chat(build_tokenizer(load_run_config(run / "config.yaml"), run)).token_ids
    expected = evaluate_open_loop(reference, eval_batches(run, dataset, batch_size=2, count=3),
                                  action_token_ids=actions)
    assert results == json.loads(json.dumps(expected))
    assert sum(sum(row.values()) for row in results["policy"]["confusion"].values()) == 6


def test_eval_of_a_given_step_on_a_given_dataset(run, dataset, tmp_path, capsys):
    out = tmp_path / "val.json"
    assert cli.main(["eval", str(run), "--step", "1", "--dataset", str(dataset), "--features", "targets",
                     "--max-batches", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "(step 1)" in printed and "data     --dataset" in printed and "features targets (--features)" in printed
    assert "open-loop evaluation: 1 samples in 1 batches" in printed  # the run's batch size, 1
    results = json.loads(out.read_text())
    assert results["evaluated"]["step"] == 1 and results["evaluated"]["datasets_from"] == "--dataset"

    assert cli.main(["eval", str(run), "--features", "nope", "--max-batches", "1"]) == 2
    assert "data.features" in capsys.readouterr().err
    assert cli.main(["eval", str(run), "--dataset", str(tmp_path / "absent")]) == 2
    assert "data.datasets[0]" in capsys.readouterr().err


# ------------------------------------------------------------------------------ plot
def test_plot_writes_a_png_of_losses_and_learning_rates(run, tmp_path, capsys):
    assert cli.main(["plot", str(run)]) == 0
    png = run / "plots" / "losses.png"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 20_000
    printed = capsys.readouterr().out
    assert "2 logged steps (1 to 2); losses: total, policy, forward, gen, inverse" in printed
    assert "lr: language_model, merger, heads" in printed

    copy = tmp_path / "run"
    copy.mkdir()
    (copy / "log.jsonl").write_text((run / "log.jsonl").read_text() + '{"step": 3, "lo')  # cut off mid-line
    assert cli.main(["plot", str(copy), "--out", str(tmp_path / "p.png")]) == 0
    assert "log.jsonl:3: not a log record, skipped" in capsys.readouterr().err
    assert (tmp_path / "p.png").read_bytes()[:8] == PNG_MAGIC

    (copy / "log.jsonl").write_text("")
    assert cli.main(["plot", str(copy)]) == 1
    assert "log.jsonl holds no logged step yet" in capsys.readouterr().err
    (copy / "log.jsonl").unlink()
    assert cli.main(["plot", str(copy)]) == 1
    assert "log.jsonl: no such log" in capsys.readouterr().err


def test_help_of_every_command_teaches():
    parser = cli.build_parser()
    text = parser.format_help()
    for command in ("train", "resume", "eval", "export", "plot"):
        assert command in text
    subcommands = next(action for action in parser._actions if action.dest == "command").choices
    for command in ("eval", "export", "plot"):
        help_text = subcommands[command].format_help()
        assert "examples:" in help_text and f"fnav-train {command} runs/" in help_text, command
