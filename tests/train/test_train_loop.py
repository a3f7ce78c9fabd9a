"""`fnav-train` end to end on CPU: the run config, the loop on 2 gloo ranks with DataLoader
workers, DCP checkpoints, exact resume and resume on another world size.

The ranks are forked from this process (``torch.multiprocessing``, start method ``fork``) with
the environment torchrun would give them, so they skip re-importing torch and transformers; one
thread each. The 2-rank run is made once (module fixture) and each test works on a copy.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import pytest
import torch
import yaml

from fnav_data import open_dataset
from fnav_helpers import build_with_targets, run_ranks
from fnav_train import cli
from fnav_train.run.checkpoints import (
    CheckpointError,
    CheckpointManager,
    ObjectState,
    checkpoint_damage,
    checkpoint_problem,
)
from fnav_train.run.loading import load_run_config, run_config_to_dict, save_run_config
from fnav_train.run.model import build_model
from fnav_train.run.resolved import resolve_run
from fnav_train.run.schema import ConfigError
from fnav_train.run.tokenizer import RUN_TOKENIZER
from fnav_train.train.optim import build_optimizer, lr_factor
from fnav_train.train.parallel import compile_decoder_layers
from fnav_train.model.word_tokenizer import build_word_tokenizer

SMOKE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "smoke-cpu.yaml"
LOSSES = ("policy", "forward", "inverse", "gen")
# smoke-cpu.yaml (batch 1 x 2 micro-batches per rank, a checkpoint every 3 steps) run for 12 steps on
# 2 ranks over 36 samples: epoch 0 is steps 1-9, epoch 1 starts at step 10.
SAMPLES, STEPS, PER_STEP = 36, 12, 4


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return build_with_targets(tmp_path_factory.mktemp("train-data"), n_videos=3, seed=7, episode_len=(4, 11))


def smoke_args(dataset, out, *extra):
    return ["train", "--config", str(SMOKE), "--out", str(out), "--set", f"data.datasets=[{dataset}]",
            "--set", "logging.sample_indices=true", *extra]


def read_log(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def two_rank_run(dataset, tmp_path_factory):
    """An uninterrupted 2-rank run of smoke-cpu.yaml; tests copy it before changing it."""
    run = tmp_path_factory.mktemp("runs") / "uninterrupted"
    run_ranks(2, smoke_args(dataset, run, "--set", f"schedule.total_steps={STEPS}", "--set", "checkpoint.keep_last=3"))
    return run, read_log(run)


def copy_run(run: Path, tmp_path: Path, name: str) -> Path:
    target = tmp_path / name
    shutil.copytree(run, target)
    return target


# ------------------------------------------------------------------------------ the run
def indices_of(log: list[dict]) -> list[int]:
    return [i for line in log for rank in line["sample_indices"] for i in rank]


def test_two_ranks_log_every_loss_and_see_disjoint_samples(dataset, two_rank_run):
    run, log = two_rank_run
    assert len(open_dataset(dataset)) == SAMPLES
    assert [line["step"] for line in log] == list(range(1, STEPS + 1))
    for line in log:
        assert set(line["losses"]) == set(line["weighted_losses"]) == set(LOSSES)
        assert line["weighted_losses"]["forward"] == pytest.approx(0.1 * line["losses"]["forward"])
        assert set(line["lr"]) == {"language_model", "merger", "heads"}
        assert line["lr"]["heads"] == pytest.approx(3 * line["lr"]["language_model"])  # its own lr
        for key in ("loss", "grad_norm", "samples_per_s", "tokens_per_s"):
            assert line[key] > 0, key
        rank0, rank1 = line["sample_indices"]
        assert len(rank0) == len(rank1) == 2  # batch 1 x 2 micro-batches
        assert not set(rank0) & set(rank1)
    epoch_steps = SAMPLES // PER_STEP
    assert sorted(indices_of(log[:epoch_steps])) == list(range(SAMPLES))  # epoch 0: every sample once
    assert [line["epoch"] for line in log] == [0] * epoch_steps + [1] * (STEPS - epoch_steps)
    assert len(set(indices_of(log[epoch_steps:]))) == (STEPS - epoch_steps) * PER_STEP
    assert indices_of(log[epoch_steps:]) != indices_of(log[:STEPS - epoch_steps])  # a new order
    assert log[0]["lr"]["language_model"] == pytest.approx(0.5e-3)  # warmup 1/2 of 1e-3
    assert log[-1]["samples_seen"] == STEPS * PER_STEP

    checkpoints = run / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["latest", "step-0000006", "step-0000009",
                                                             "step-0000012"]  # keep_last 3
    assert (checkpoints / "latest").read_text().strip() == "step-0000012"
    assert checkpoint_problem(checkpoints / "step-0000012") is None
    manifest = json.loads((checkpoints / "step-0000012" / "checkpoint.json").read_text())
    assert manifest["world_size"] == 2 and manifest["step"] == STEPS
    assert {"__0_0.distcp", "__1_0.distcp", ".metadata"} <= set(manifest["files"])  # both ranks wrote
    assert list((run / "tb").glob("events.out.tfevents.*"))
    assert run_config_to_dict(load_run_config(run / "config.yaml")) == manifest["config"]


def test_resume_after_corrupt_checkpoints_is_bit_identical(two_rank_run, tmp_path, capfd):
    run, uninterrupted = two_rank_run
    run = copy_run(run, tmp_path, "resumed")
    checkpoints = run / "checkpoints"
    (checkpoints / "step-0000012" / "__1_0.distcp").unlink()  # the newest lost a file,
    metadata = checkpoints / "step-0000009" / ".metadata"
    metadata.write_bytes(b"\0" * metadata.stat().st_size)  # the one before has unreadable metadata
    (checkpoints / ".tmp-step-0000015").mkdir()  # and a later one was being written when it stopped
    capfd.readouterr()

    run_ranks(2, ["resume", str(run)])  # from step 6: the middle of epoch 0

    err = capfd.readouterr().err
    assert "skipping checkpoint step-0000012: file __1_0.distcp is missing" in err
    assert "skipping checkpoint step-0000009: the DCP metadata (.metadata) is unreadable" in err
    assert "ignoring .tmp-step-0000015: half-written" in err
    assert "step-0000006 (step 6, saved by 2 rank(s), now 2)" in err
    resumed = read_log(run)
    print("\nstep  uninterrupted loss   resumed from step 6 (2 ranks, 1 DataLoader worker each)")
    for a, b in zip(uninterrupted, resumed):
        print(f"{a['step']:>4}  {a['loss']!r:<20}  {b['loss']!r:<20}  {a['losses'] == b['losses']}")
    assert [line["step"] for line in resumed] == list(range(1, STEPS + 1))
    for a, b in zip(uninterrupted, resumed):
        for key in ("loss", "losses", "weighted_losses", "grad_norm", "lr", "sample_indices", "samples_seen", "epoch"):
            assert a[key] == b[key], (a["step"], key)  # exact float equality
    assert (checkpoints / "latest").read_text().strip() == "step-0000012"
    assert checkpoint_problem(checkpoints / "step-0000012") is None  # written again, whole
    assert not (checkpoints / ".tmp-step-0000015").exists()


def test_resume_on_one_rank_continues_the_epoch(two_rank_run, tmp_path, capfd):
    run, uninterrupted = two_rank_run
    run = copy_run(run, tmp_path, "one-rank")
    for step in ("step-0000009", "step-0000012"):  # latest now names a missing directory
        shutil.rmtree(run / "checkpoints" / step)
    capfd.readouterr()

    assert cli.main(["resume", str(run)]) == 0  # a plain process: world size 1

    err = capfd.readouterr().err
    assert "latest names step-0000012, which does not exist" in err
    assert "saved by 2 rank(s), now 1" in err
    log = read_log(run)
    assert log[:6] == uninterrupted[:6]
    assert all(len(line["sample_indices"]) == 1 for line in log[6:])
    # 6 steps x 2 ranks x 2 samples, then 6 steps x 1 rank x 2: exactly epoch 0, each sample once.
    assert sorted(indices_of(log)) == list(range(SAMPLES))
    assert [line["epoch"] for line in log] == [0] * STEPS
    assert log[-1]["samples_seen"] == SAMPLES


def test_resume_on_three_ranks_continues_the_epoch(two_rank_run, tmp_path, capfd):
    """More ranks than saved the checkpoint: the rest of the epoch is dealt to all three, each
    sample once, and the new rank's RNG starts from a fresh seed, said so."""
    run, uninterrupted = two_rank_run
    run = copy_run(run, tmp_path, "three-ranks")
    for step in ("step-0000009", "step-0000012"):
        shutil.rmtree(run / "checkpoints" / step)
    (run / "checkpoints" / "latest").write_text("step-0000006\n")
    capfd.readouterr()

    run_ranks(3, ["resume", str(run)])

    err = capfd.readouterr().err
    assert "saved by 2 rank(s), now 3" in err
    assert "ranks 2 to 2 start from fresh seeds" in err
    log = read_log(run)
    assert log[:6] == uninterrupted[:6]
    assert [line["step"] for line in log] == list(range(1, STEPS + 1))
    resumed = log[6:]
    assert all(len(line["sample_indices"]) == 3 for line in resumed)
    assert all(len(rank) == 2 for line in resumed for rank in line["sample_indices"])
    # 6 steps x 4 samples, then 2 steps x 6: epoch 0 ends at step 8, each sample once.
    assert sorted(indices_of(log[:8])) == list(range(SAMPLES))
    assert [line["epoch"] for line in log] == [0] * 8 + [1] * (STEPS - 8)
    assert len(set(indices_of(log[8:]))) == (STEPS - 8) * 6
    assert log[-1]["samples_seen"] == 6 * 4 + 6 * 6


def test_fsdp_with_activation_checkpointing_stops_at_a_step_and_resumes_exactly(dataset, tmp_path, capfd):
    settings = ["distributed.strategy=fsdp", "train.activation_checkpointing=true", "schedule.total_steps=2",
                "schedule.warmup_steps=0", "checkpoint.every=5", "data.num_workers=0", "logging.tensorboard=false"]
    sets = [part for setting in settings for part in ("--set", setting)]
    assert cli.main(smoke_args(dataset, tmp_path / "whole", *sets)) == 0
    assert cli.main(smoke_args(dataset, tmp_path / "parts", *sets, "--until-step", "1")) == 0
    assert "stopped at step 1 of 2; continue with: fnav-train resume" in capfd.readouterr().err
    assert sorted(p.name for p in (tmp_path / "parts" / "checkpoints").iterdir()) == ["latest", "step-0000001"]
    assert cli.main(["resume", str(tmp_path / "parts")]) == 0

    def losses(run):
        return [(line["step"], line["losses"], line["grad_norm"]) for line in read_log(run)]

    whole = losses(tmp_path / "whole")
    assert len(whole) == 2 and all(set(step_losses) == set(LOSSES) for _, step_losses, _ in whole)
    assert losses(tmp_path / "parts") == whole


# ------------------------------------------------------------------------------ parts
def _two_checkpoints(directory: Path, size: int) -> tuple[CheckpointManager, dict, dict]:
    """Checkpoints of steps 1 and 2 (``x`` = the step, a weight of ``size`` values = the step);
    the manager, the progress dict and the state they load into."""
    manager = CheckpointManager(directory, keep_last=3, report=lambda message: None)
    value = {"x": 0}
    state = {"progress": ObjectState(lambda: dict(value), value.update), "weight": torch.zeros(size)}
    for step in (1, 2):
        value["x"] = step
        state["weight"] = torch.full((size,), float(step))
        manager.save(step, state)
    return manager, value, state


def test_checkpoint_with_unreadable_metadata_falls_back_and_none_usable_is_an_error(tmp_path):
    manager, value, state = _two_checkpoints(tmp_path / "checkpoints", 3)
    metadata = tmp_path / "checkpoints" / "step-0000002" / ".metadata"
    metadata.write_bytes(b"\0" * metadata.stat().st_size)  # same size, unreadable
    value["x"] = -1
    loaded = manager.load(state)
    assert loaded.step == 1 and value["x"] == 1 and state["weight"].tolist() == [1.0, 1.0, 1.0]
    assert any("step-0000002: the DCP metadata (.metadata) is unreadable" in note for note in loaded.skipped)
    (tmp_path / "checkpoints" / "step-0000001" / "checkpoint.json").unlink()
    with pytest.raises(CheckpointError, match=r"step-0000001: checkpoint\.json is missing"):
        manager.load(state)


def _flip_inside(checkpoint: Path, fqn_part: str) -> Path:
    """XORs 4 bytes in the middle of the stored tensor whose name contains ``fqn_part``; every size
    stays as written. Returns the DCP file changed."""
    import torch.distributed.checkpoint as dcp

    metadata = dcp.FileSystemReader(str(checkpoint)).read_metadata()
    item, info = next((item, info) for item, info in metadata.storage_data.items() if fqn_part in item.fqn)
    file = checkpoint / info.relative_path
    data = bytearray(file.read_bytes())
    middle = info.offset + info.length // 2
    data[middle:middle + 4] = bytes(b ^ 0x5A for b in data[middle:middle + 4])
    file.write_bytes(bytes(data))
    return file


def test_a_changed_byte_inside_a_weight_is_named_and_every_loader_takes_the_checkpoint_before(
        two_rank_run, tmp_path, capfd):
    from fnav_train.run.model import load_run_model

    run, _ = two_rank_run
    run = copy_run(run, tmp_path, "flipped")
    newest = run / "checkpoints" / "step-0000012"
    changed = _flip_inside(newest, "embed_tokens.weight")
    assert checkpoint_problem(newest) is None  # every size is right: only the checksum sees it
    assert f"file {changed} does not match its sha256" in checkpoint_damage(newest)
    # eval, export and serve load through load_run_model: the one before, saying why.
    notes = []
    _, _, step = load_run_model(run, report=notes.append)
    assert step == 9 and any(f"skipping checkpoint step-0000012: file {changed}" in note for note in notes)
    with pytest.raises(CheckpointError, match=r"step-0000012 cannot be used: file .*does not match its sha256"):
        load_run_model(run, step=12, report=None)
    capfd.readouterr()
    # In this process (one rank): a rank forked after an earlier test ran autograd here cannot run it.
    assert cli.main(["resume", str(run)]) == 0
    err = capfd.readouterr().err
    assert f"skipping checkpoint step-0000012: file {changed} does not match its sha256" in err
    assert "step-0000009 (step 9, saved by 2 rank(s), now 1)" in err
    assert checkpoint_damage(run / "checkpoints" / "step-0000012") is None  # written again, whole


def test_a_checkpoint_that_fails_inside_dcp_falls_back_and_old_checkpoints_without_checksums_load(tmp_path):
    manager, value, state = _two_checkpoints(tmp_path / "checkpoints", 300)
    for step in (1, 2):  # as a version-1 checkpoint was written: no checksums to catch the damage
        manifest_path = tmp_path / "checkpoints" / f"step-000000{step}" / "checkpoint.json"
        manifest = json.loads(manifest_path.read_text())
        manifest.pop("sha256")
        manifest_path.write_text(json.dumps(manifest))
    data = tmp_path / "checkpoints" / "step-0000002" / "__0_0.distcp"
    damaged = bytearray(data.read_bytes())
    damaged[:64] = bytes(b ^ 0xFF for b in damaged[:64])  # an item's header: DCP's read fails
    data.write_bytes(bytes(damaged))
    value["x"] = -1
    loaded = manager.load(state)  # DCP's CheckpointException is a BaseException: caught all the same
    assert loaded.step == 1 and value["x"] == 1 and state["weight"].tolist() == [1.0] * 300
    assert any("step-0000002: loading failed on rank 0:" in note for note in loaded.skipped), loaded.skipped


def test_keep_last_prunes_old_checkpoints(tmp_path):
    manager = CheckpointManager(tmp_path, keep_last=2, report=lambda message: None)
    for step in (1, 2, 3):
        manager.save(step, {"weight": torch.zeros(1)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "step-0000002", "step-0000003"]


def test_warmup_then_cosine():
    config = load_run_config(SMOKE, ["data.datasets=[x]", "schedule.total_steps=10", "schedule.warmup_steps=2",
                                     "schedule.min_lr_ratio=0.1"])
    factors = [lr_factor(step, config) for step in range(10)]
    assert factors[:3] == [0.5, 1.0, 1.0]
    assert all(a >= b for a, b in zip(factors[2:], factors[3:]))
    assert factors[-1] > 0.1 and lr_factor(10, config) == pytest.approx(0.1)


def prompt_only_run(config, directory: Path):
    """The run resolved with the prompt-only tiny vocabulary as its tokenizer, for tests of model
    structure that need no dataset (a run writes its own covering one)."""
    build_word_tokenizer().save(str(directory / RUN_TOKENIZER))
    return resolve_run(config, directory)


def test_parameter_groups_cover_every_trainable_parameter_and_compile_wraps_decoder_layers(tmp_path):
    config = load_run_config(SMOKE, ["data.datasets=[x]"])
    model = build_model(prompt_only_run(config, tmp_path))
    optimizer = build_optimizer(model, config)
    names = [group["name"] for group in optimizer.param_groups]
    assert names == ["language_model", "language_model.no_decay", "merger", "merger.no_decay", "heads",
                     "heads.no_decay"]
    grouped = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert grouped == {id(p) for p in model.parameters() if p.requires_grad}
    assert {g["name"]: g["weight_decay"] for g in optimizer.param_groups}["heads.no_decay"] == 0.0
    compile_decoder_layers(model)  # constructed only: compiling runs on the first call
    assert all(layer._compiled_call_impl is not None for layer in model.model.language_model.layers)


def test_the_vision_tower_trains_in_its_own_group_only_when_asked(tmp_path):
    for train_tower, train_merger in ((False, True), (True, True), (True, False)):
        config = load_run_config(SMOKE, ["data.datasets=[x]", f"model.train_vision_tower={str(train_tower).lower()}",
                                         f"model.train_visual_merger={str(train_merger).lower()}",
                                         "optim.groups.vision.lr=0.5"])
        model = build_model(prompt_only_run(config, tmp_path))
        optimizer = build_optimizer(model, config)
        tower = [p for n, p in model.model.visual.named_parameters() if "merger" not in n]
        assert tower and all(p.requires_grad == train_tower for p in tower)
        assert all(p.requires_grad == train_merger for m in model.visual_mergers() for p in m.parameters())
        vision = [g for g in optimizer.param_groups if g["name"].startswith("vision")]
        assert {id(p) for g in vision for p in g["params"]} == ({id(p) for p in tower} if train_tower else set())
        assert all(g["lr"] == 0.5 for g in vision)
        model.train()
        assert model.model.visual.training == train_tower, "a frozen tower stays in eval mode"


# ------------------------------------------------------------------------------ config
@pytest.mark.parametrize(("yaml_text", "overrides", "message"), [
    ("optim:\n  lrr: 1.0\n", [], r"bad\.yaml: unknown key 'optim\.lrr'; did you mean 'lr'\?"),
    ("data:\n  batch_size: two\n", [], r"bad\.yaml: data\.batch_size: expected an integer, got 'two' \(str\)"),
    ("model:\n  fusion_mode: sideways\n", [], r"model\.fusion_mode: must be one of per_frame, released"),
    ("trian: {}\n", [], r"unknown key 'trian'; did you mean 'train'\?"),
    ("", ["optim.lr"], r"--set optim\.lr: expected KEY=VALUE"),
    ("", ["optim.groups.head.lr=1"], r"--set optim\.groups\.head\.lr=1: unknown key 'optim\.groups\.head'"),
    ("", ["data.num_workers=many"], r"--set data\.num_workers=many: data\.num_workers: expected an integer"),
    ("", ["optim.lr.x=1"], r"--set optim\.lr\.x=1: optim\.lr is a value, not a section"),
    ("", ["schedule.total_steps=0"], r"--set schedule\.total_steps=0: schedule\.total_steps: must be >= 1"),
    ("", ["optim.betas=[0.9]"], r"optim\.betas: expected a list of 2 a numbers"),
])
def test_config_errors_name_the_key(tmp_path, capsys, yaml_text, overrides, message):
    config = tmp_path / "bad.yaml"
    config.write_text(_smoke_with(yaml_text, dataset=tmp_path))
    args = ["train", "--config", str(config), "--out", str(tmp_path / "run")]
    for override in overrides:
        args += ["--set", override]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("fnav-train: error: ")
    assert re.search(message, err), err
    assert not (tmp_path / "run").exists()  # nothing was done


def _smoke_with(yaml_text: str, dataset: Path) -> str:
    """smoke-cpu.yaml with the keys of ``yaml_text`` merged into its sections."""
    values = yaml.safe_load(SMOKE.read_text())
    values["data"]["datasets"] = [str(dataset)]
    for section, entries in (yaml.safe_load(yaml_text) or {}).items():
        values.setdefault(section, {}).update(entries)
    return yaml.safe_dump(values)


def test_missing_paths_are_reported_before_any_work(tmp_path, capsys):
    args = ["train", "--config", str(SMOKE), "--out", str(tmp_path / "run"),
            "--set", f"data.datasets=[{tmp_path / 'nowhere'}]"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert "data.datasets[0]" in err and "nowhere" in err
    assert not (tmp_path / "run").exists()


def test_resolved_config_round_trips(tmp_path, dataset):
    config = load_run_config(SMOKE, [f"data.datasets=[{dataset}]", "optim.lr=2e-4", "data.system_prompt=null"])
    assert config.optim.lr == 2e-4 and config.data.system_prompt is None and config.optim.betas == (0.9, 0.999)
    save_run_config(config, tmp_path / "config.yaml")
    assert load_run_config(tmp_path / "config.yaml") == config
    with pytest.raises(ConfigError, match="no such config file"):
        load_run_config(tmp_path / "absent.yaml")


def test_train_refuses_an_existing_run_and_resume_needs_one(two_rank_run, tmp_path, capsys):
    run, _ = two_rank_run
    config = load_run_config(run / "config.yaml")
    assert cli.main(smoke_args(config.data.datasets[0], run)) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert cli.main(["resume", str(tmp_path)]) == 2
    assert "not a run directory (no config.yaml)" in capsys.readouterr().err


def test_help_teaches_and_the_console_script_exists():
    text = cli.build_parser().format_help()
    assert "train" in text and "resume" in text and "examples:" in text and "torchrun" in text
    assert (Path(sys.executable).parent / "fnav-train").exists()


# ------------------------------------------------------------------------------ MFU
def test_mfu_is_logged_against_the_peak_given(dataset, tmp_path):
    from fnav_train.train.logger import language_model_parameters, peak_tflops

    run = tmp_path / "mfu"
    sets = ["schedule.total_steps=2", "schedule.warmup_steps=0", "checkpoint.every=5", "data.num_workers=0",
            "logging.tensorboard=false", "logging.peak_tflops=1.0e-6"]
    assert cli.main(smoke_args(dataset, run, *[part for s in sets for part in ("--set", s)])) == 0
    config = load_run_config(run / "config.yaml")
    parameters = language_model_parameters(build_model(resolve_run(config, run)))
    for line in read_log(run):
        assert line["mfu"] == pytest.approx(6 * parameters * line["tokens_per_s"] / (1.0e-6 * 1e12), rel=1e-12)
    assert peak_tflops("NVIDIA H100 80GB HBM3") == 989.4 and peak_tflops("NVIDIA H100 PCIe") == 756.0
    assert peak_tflops("NVIDIA H200") == 989.4 and peak_tflops("some CPU") is None
    with pytest.raises(ConfigError, match="logging.peak_tflops"):
        load_run_config(SMOKE, [f"data.datasets=[{dataset}]", "logging.peak_tflops=0"])


def test_uint8_frames_from_workers_train_exactly_as_float32_batches(dataset, tmp_path):
    """data.pixel_dtype uint8: the workers hand over 8-bit frames and the loop makes the float
    inputs on the device (fnav_data.loader.to_model_inputs); the losses are the float32 run's."""
    sets = ["schedule.total_steps=3", "schedule.warmup_steps=0", "checkpoint.every=5", "data.num_workers=1",
            "logging.tensorboard=false"]
    logs = {}
    for dtype in ("float32", "uint8"):
        run = tmp_path / dtype
        extra = [*sets, f"data.pixel_dtype={dtype}"]
        assert cli.main(smoke_args(dataset, run, *[part for s in extra for part in ("--set", s)])) == 0
        logs[dtype] = [(line["step"], line["loss"], line["losses"]) for line in read_log(run)]
    assert len(logs["uint8"]) == 3 and logs["uint8"] == logs["float32"]
