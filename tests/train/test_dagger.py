"""DAgger in the built-in world: rollouts of the policy labelled by the world's expert, written in
the StreamVLN layout the readers take, built and encoded, then a round's run trained on the union
from the previous weights; resumable, deterministic, the same side by side as one at a time."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from PIL import Image

import fnav_data
from fnav_data.world import WorldEnvironment, WorldOptions
from fnav_helpers import tiny_world_run
from fnav_train import cli
from fnav_train.actions import STOP
from fnav_train.train.dagger import roll_out
from fnav_train.run.directory import read_run_config
from fnav_train.run.model import load_run_model
from fnav_train.serve.agent import run_agent


@pytest.fixture(scope="module")
def world_run(tmp_path_factory):
    world, _, run = tiny_world_run(
        tmp_path_factory.mktemp("dagger"),
        WorldOptions(seed=7, train_houses=1, unseen_houses=1, episodes={"train": 3, "val_unseen": 1}, rooms=(1, 2),
                     path_m=(2.0, 3.5)),
        history=4)
    return world, run


def _rollouts(world, run, parallel, beta=0.5, max_steps=6):
    model, resolved, _ = load_run_model(run, report=None)
    agent = run_agent(model, resolved)
    env = WorldEnvironment(world, "train", max_steps=500)
    return env, roll_out(agent, env.parallel(parallel), env.episodes(), beta=beta, seed=0, round_index=1,
                         max_steps=max_steps)


def test_rollouts_are_labelled_by_the_expert_at_every_visited_pose(world_run):
    world, run = world_run
    env, rollouts = _rollouts(world, run, parallel=2)
    assert all(rollout is not None for rollout in rollouts)
    replay = WorldEnvironment(world, "train", max_steps=500)
    policy_steps = 0
    for episode, rollout in zip(replay.episodes(), rollouts):
        assert rollout.labels[-1] == STOP and STOP not in rollout.labels[:-1]
        rgb, previous = replay.reset(episode), None
        for frame, label, taken in zip(rollout.frames, rollout.labels, rollout.taken):
            assert np.array_equal(np.asarray(Image.open(io.BytesIO(frame))), rgb)  # the frame visited
            assert label == replay.expert_action(previous=previous)  # the expert's action there
            policy_steps += taken != label
            if label == STOP:
                break
            rgb, _ = replay.step(taken)
            previous = taken
    assert policy_steps > 0  # the policy drove some steps: DAgger states, not the expert's route
    # side by side or one at a time, the same rollouts; all expert (beta 1): the expert's route
    _, alone = _rollouts(world, run, parallel=1)
    assert [(r.frames, r.labels, r.taken) for r in alone] == [(r.frames, r.labels, r.taken) for r in rollouts]
    _, expert = _rollouts(world, run, parallel=2, beta=1.0, max_steps=500)
    for episode, rollout in zip(replay.episodes(), expert):
        assert rollout.labels == rollout.taken == list(episode.expert_actions)


def test_a_round_writes_the_streamvln_layout_builds_it_and_trains_on_the_union(world_run, capsys):
    world, run = world_run
    args = ["dagger", str(run), "--world", str(world), "--rounds", "1", "--steps", "2", "--max-steps", "6",
            "--parallel", "2"]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "round 1 (beta 0.5): 3 rollouts" in out and "0 left out" in out
    round_dir = run / "dagger" / "round-1"
    annotations = json.loads((round_dir / "rollouts" / "FnavDagger" / "annotations.json").read_text())
    assert len(annotations) == 3
    for entry in annotations:
        frames = sorted((round_dir / "rollouts" / "FnavDagger" / entry["video"] / "rgb").iterdir())
        assert entry["actions"][0] == -1 and len(entry["actions"]) == len(frames)
    shards = fnav_data.open_dataset(round_dir / "shards")
    assert len(shards) == sum(len(entry["actions"]) for entry in annotations)
    # Labels are the expert's; the previous action and the next frame follow what was taken.
    index, policy_steps = 0, 0
    for entry in annotations:
        labels, taken = entry["actions"][1:] + [STOP], entry["taken_actions"][1:] + [STOP]
        for t, (label, did) in enumerate(zip(labels, taken)):
            sample = shards.sample(index, frames=False, record=False)
            assert sample["action"] == label and sample["prev_action"] == (taken[t - 1] if t else -1)
            assert (sample["next_frame_id"] is None) == (did != label)
            policy_steps += did != label
            index += 1
    assert policy_steps > 0
    assert shards.manifest["options"]["max_history"] == 4  # the run's history length
    assert json.loads((round_dir / "shards" / "features" / "targets" / "meta.json").read_text())["complete"]
    config = read_run_config(round_dir / "run")
    assert config.data.datasets == [*read_run_config(run).data.datasets, str(round_dir / "shards")]
    assert config.model.init_checkpoint == str(run / "checkpoints" / "step-0000002")
    assert (round_dir / "run" / "checkpoints" / "step-0000002").is_dir()
    # A rerun finds the round done and changes nothing.
    stamp = (round_dir / "round.json").stat().st_mtime_ns
    assert cli.main(args) == 0
    assert "(done before)" in capsys.readouterr().out
    assert (round_dir / "round.json").stat().st_mtime_ns == stamp
    # Under other --steps the kept round is refused (its weights are another length's), not reused.
    other = list(args)
    other[other.index("--steps") + 1] = "3"
    assert cli.main(other) == 1
    err = capsys.readouterr().err
    assert str(round_dir) in err and "training is 2 steps long" in err and "--steps 3" in err
    assert (round_dir / "round.json").stat().st_mtime_ns == stamp
    assert not (round_dir / "run" / "checkpoints" / "step-0000003").exists()


def test_a_run_starts_from_an_earlier_checkpoint_and_a_misfit_one_is_named(world_run, tmp_path, capsys):
    world, run = world_run
    config = read_run_config(run)
    checkpoint = run / "checkpoints" / "step-0000002"
    base = ["--set", f"model.init_checkpoint={checkpoint}", "--set", "schedule.total_steps=1", "--set",
            "schedule.warmup_steps=0", "--set", "checkpoint.every=1",
            "--set", f"data.tokenizer={run / 'tokenizer.json'}"]
    assert cli.main(["train", "--config", str(run / "config.yaml"), "--out", str(tmp_path / "a"), *base,
                     "--set", "optim.lr=0.0", "--set", "optim.groups.heads.lr=0.0"]) == 0
    before, _, _ = load_run_model(run, report=None)
    after, _, _ = load_run_model(tmp_path / "a", report=None)
    assert all((a == b).all() for a, b in zip(before.state_dict().values(), after.state_dict().values()))
    assert config.model.tiny.hidden_size == 96
    assert cli.main(["train", "--config", str(run / "config.yaml"), "--out", str(tmp_path / "b"), *base,
                     "--set", "model.tiny.hidden_size=64"]) == 1
    err = capsys.readouterr().err
    assert str(checkpoint) in err and "other shapes" in err
