"""The built-in world through the trainer: baselines, closed-loop evaluation from the command line
(resumable, with the table and maps), on a tiny world and a 2-step run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fnav_data import _core
from fnav_data.world import WorldOptions, synth_world
from fnav_helpers import tiny_world_run
from fnav_train import cli
from fnav_train.evaluate.baselines import ForwardThenStopAgent, RandomAgent
from fnav_train.evaluate.world import FORWARD_LABEL, RANDOM_LABEL, evaluate_in_world, reference_agents

SMOKE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "smoke-cpu.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_forward_then_stop_walks_then_stops():
    agent = ForwardThenStopAgent(3)
    for _ in range(2):
        agent.reset("go", episode_id=1)
        assert [agent.act(None) for _ in range(5)] == [_core.MOVE_FORWARD] * 3 + [_core.STOP] * 2


def test_random_agent_follows_the_shares_and_repeats_per_episode():
    agent = RandomAgent({"STOP": 0.0, "MOVE_FORWARD": 0.75, "TURN_LEFT": 0.25, "TURN_RIGHT": 0.0}, seed=1)
    agent.reset("go", episode_id=7)
    first = [agent.act(None) for _ in range(400)]
    agent.reset("go", episode_id=7)
    assert [agent.act(None) for _ in range(400)] == first
    counts = np.bincount(first, minlength=4)
    assert counts[_core.STOP] == counts[_core.TURN_RIGHT] == 0
    assert 0.65 < counts[_core.MOVE_FORWARD] / 400 < 0.85
    with pytest.raises(ValueError, match="unknown action"):
        RandomAgent({"JUMP": 1.0})


#: The training shards' history length: not the default, so closed-loop evaluation must take it
#: from the dataset the run trained on.
TRAIN_HISTORY = 5


@pytest.fixture(scope="module")
def world_run(tmp_path_factory):
    """A world of a few episodes, its shards with tiny-VGGT targets, and a 2-step run on them."""
    world, _, run = tiny_world_run(
        tmp_path_factory.mktemp("world-run"),
        WorldOptions(seed=5, train_houses=1, unseen_houses=1, tune_houses=1,
                     episodes={"train": 3, "val_unseen": 2, "val_tune": 2}, rooms=(1, 2), path_m=(2.0, 4.0)),
        history=TRAIN_HISTORY, config="smoke-cpu.yaml", settings=["data.num_workers=0"])
    return world, run


def test_closed_loop_eval_from_the_command_line(world_run, capsys):
    world, run = world_run
    args = ["eval", str(run), "--world", str(world), "--split", "val_unseen", "--max-steps", "6", "--maps", "2"]
    assert cli.main(args) == 0
    printed = capsys.readouterr().out
    history = f"prompts hold at most {TRAIN_HISTORY} history frames (what {run.parent / 'train'} was built with)"
    assert history in printed
    out = run / "eval" / "closed_loop" / "val_unseen"
    table = (out / "table.md").read_text()
    for label in ("FutureNav step 2", RANDOM_LABEL, FORWARD_LABEL):
        assert f"| {label}" in table and f"| {label}" in printed
    summaries = json.loads((out / "summary.json").read_text())
    assert {s["episodes"] for s in summaries.values()} == {2}
    assert all(0.0 <= s["success"] <= 1.0 and s["dtw_variant"] == "fastdtw" for s in summaries.values())
    assert (out / "maps.png").read_bytes()[:8] == PNG_MAGIC
    records = sorted((out / "FutureNav-step-2").glob("2*.json"))
    assert len(records) == 2 and all(len(json.loads(r.read_text())["actions"]) <= 6 for r in records)
    # A rerun finds every episode done and runs none again.
    assert cli.main(args) == 0
    again = json.loads((out / "FutureNav-step-2" / "summary.json").read_text())
    assert (again["ran"], again["skipped"]) == (0, 2)
    # Another step limit, or a world of another seed (the same episode ids), into the same directory:
    # refused, naming the file and what differs, the results kept.
    kept = {path: path.read_text() for path in records}
    other_world = world.parent / "world-seed-6"
    synth_world(other_world, WorldOptions(
        seed=6, train_houses=1, unseen_houses=1, tune_houses=1, episodes={"train": 3, "val_unseen": 2},
        rooms=(1, 2), path_m=(2.0, 4.0)), workers=1, progress=False)
    for changed, named in ((["--max-steps", "7"], "max_steps 6 against 7"),
                           (["--world", str(other_world)], "instruction")):
        capsys.readouterr()
        assert cli.main([*args, *changed]) == 1
        error = capsys.readouterr().err
        assert "a result of another evaluation" in error and named in error and "--out" in error, error
    assert {path: path.read_text() for path in records} == kept


def test_closed_loop_eval_refuses_open_loop_options_and_bad_worlds(world_run, tmp_path, capsys):
    world, run = world_run
    assert cli.main(["eval", str(run), "--world", str(world), "--max-batches", "2"]) == 1
    assert "open-loop options" in capsys.readouterr().err
    assert cli.main(["eval", str(run), "--world", str(tmp_path)]) == 1
    assert "synth-world" in capsys.readouterr().err


def test_baselines_score_in_the_world(world_run, tmp_path):
    world, _ = world_run
    result = evaluate_in_world(reference_agents(world), world, "train", tmp_path / "out", maps=1, progress=False,
                               report=lambda message: None)
    summaries = result["summaries"]
    assert set(summaries) == {RANDOM_LABEL, FORWARD_LABEL}
    forward = summaries[FORWARD_LABEL]
    # Forward-then-stop always calls STOP, so its steps are its forward count plus one.
    records = (tmp_path / "out" / FORWARD_LABEL).glob("[0-9]*.json")
    steps = [json.loads(path.read_text())["metrics"]["steps_taken"] for path in records]
    assert len(set(steps)) == 1 and forward["episodes"] == 3


def test_loader_gives_each_samples_previous_frame_gap(world_run):
    """With current_targets=True the batch says how far back the previous shown frame is: 1 while
    the history shows every frame, the linspace spacing after step 8, 0 at an episode's start."""
    from fnav_data.shards import Dataset
    from fnav_data.text import ChatTokenizer
    from fnav_data.loader import FutureNavDataset
    from fnav_train.model.word_tokenizer import build_word_tokenizer

    shards = world_run[1].parent / "train"
    loader = FutureNavDataset(shards, ChatTokenizer(build_word_tokenizer()), features="targets", current_targets=True,
                              min_pixels=4096, max_pixels=4096, vggt_width=56)
    batch = loader.__getitems__(list(range(len(loader))))
    steps = [Dataset(shards)[i]["step"] for i in range(len(loader))]
    expected = []
    for step in steps:
        shown = _core.history_frames(step, TRAIN_HISTORY)
        expected.append(shown[-1] - shown[-2] if len(shown) > 1 else 0)
    assert batch["previous_frame_gap"].tolist() == expected
    assert {gap for step, gap in zip(steps, expected) if 0 < step <= TRAIN_HISTORY} == {1}
    assert max(expected) > 1  # the world's episodes are longer than the history
    plain = FutureNavDataset(shards, ChatTokenizer(build_word_tokenizer()), features="targets", min_pixels=4096,
                             max_pixels=4096, vggt_width=56)
    assert "previous_frame_gap" not in plain.__getitems__([0])


def test_training_refuses_a_learning_curve_split_the_world_lacks_before_the_first_step(world_run, tmp_path,
                                                                                        capsys):
    world, run = world_run
    settings = [f"data.datasets=[{run.parent / 'train'}]",
                f"model.spatial_weights={run.parent / 'vggt-tiny.safetensors'}", f"eval.world={world}",
                "eval.split=val_seen"]
    args = ["train", "--config", str(SMOKE), "--out", str(tmp_path / "run"),
            *[part for setting in settings for part in ("--set", setting)]]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert f"eval.split: {world} has no val_seen episodes (its splits: train, val_tune, val_unseen)" in err
    assert not (tmp_path / "run" / "log.jsonl").exists()


def test_open_loop_splits_inverse_dynamics_by_frame_gap(world_run, capsys):
    _, run = world_run
    assert cli.main(["eval", str(run)]) == 0
    assert "previous shown frame is frame t-1" in capsys.readouterr().out
    results = json.loads((run / "eval" / "open_loop.json").read_text())
    overall, adjacent = results["inverse"], results["inverse_adjacent"]
    assert 0 < adjacent["samples"] < overall["samples"]
    assert adjacent["samples"] + adjacent["excluded"] == overall["samples"]


def test_episodes_side_by_side_give_each_episode_what_it_gets_alone(world_run, tmp_path):
    """The batched closed loop (episodes on several environments, one model call per step, each
    frame encoded once) writes every episode's record exactly as the one-at-a-time loop does, for
    the trained agent and for the reference agents."""
    from fnav_train.run.model import load_run_model
    from fnav_train.serve.agent import run_agent

    world, run = world_run
    model, resolved, _ = load_run_model(run, report=None)
    agent = run_agent(model, resolved, max_steps=12)
    agents = {"model": agent, **reference_agents(world)}
    records = {}
    for parallel in (1, 3):
        out = tmp_path / f"parallel-{parallel}"
        evaluate_in_world(agents, world, "train", out, max_steps=12, maps=0, progress=False, parallel=parallel,
                          report=lambda message: None)
        records[parallel] = {path.relative_to(out): json.loads(path.read_text())
                             for path in sorted(out.glob("*/[0-9]*.json"))}
    assert len(records[1]) == 9 and records[1] == records[3]
    actions = [record["actions"] for name, record in records[1].items() if name.parts[0] == "model"]
    assert len({tuple(a) for a in actions}) > 1 or len(actions[0]) > 1  # the model acted, not a constant


def test_closed_loop_while_training_logs_the_learning_curve_and_leaves_resume_exact(world_run, tmp_path, capsys):
    """eval.world: every eval.every steps the model drives the episodes of the world's tuning split
    (eval.split's default) and the log line of that step carries SR/SPL/OS/NE; plot draws the
    curve. The evaluation draws on no random state, so a run stopped after an evaluation and
    resumed logs the losses of one that was not."""
    world, run = world_run
    train = run.parent / "train"
    weights = run.parent / "vggt-tiny.safetensors"
    settings = [f"data.datasets=[{train}]", f"model.spatial_weights={weights}", "schedule.total_steps=4",
                "schedule.warmup_steps=1", "checkpoint.every=2", "data.num_workers=0", "logging.tensorboard=false",
                "logging.progress_bar=false", "logging.every=1", f"eval.world={world}",
                "eval.episodes=2", "eval.every=2", "eval.max_steps=5"]
    flags = [part for setting in settings for part in ("--set", setting)]
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    assert cli.main(["train", "--config", str(SMOKE), "--out", str(whole), *flags]) == 0
    records = [json.loads(line) for line in (whole / "log.jsonl").read_text().splitlines()]
    curve = {r["step"]: r["closed_loop"] for r in records if "closed_loop" in r}
    assert sorted(curve) == [2, 4] and all(c["episodes"] == 2 and 0 <= c["success"] <= 1 for c in curve.values())
    assert "step 2: closed loop on 2 val_tune episodes" in capsys.readouterr().err
    assert len(list((whole / "eval" / "during_training" / "step-0000004" / "model").glob("3000*.json"))) == 2
    assert cli.main(["plot", str(whole)]) == 0 and (whole / "plots" / "losses.png").read_bytes()[:8] == PNG_MAGIC

    assert cli.main(["train", "--config", str(SMOKE), "--out", str(stopped), *flags, "--until-step", "2"]) == 0
    assert cli.main(["resume", str(stopped)]) == 0
    resumed = [json.loads(line) for line in (stopped / "log.jsonl").read_text().splitlines()]
    assert [(r["step"], r["losses"]) for r in resumed] == [(r["step"], r["losses"]) for r in records]
    assert [r.get("closed_loop") for r in resumed] == [r.get("closed_loop") for r in records]
