"""SIGTERM and SIGINT stop training and a DAgger round at a safe point, say where a rerun
continues, and the rerun continues there to the end an uninterrupted run reaches.

Each command runs as a subprocess (``python -m fnav_train.cli``) and is signalled once the test
has seen it reach the point (a logged step, a rollout's record on disk; process_watch.py), and
the test then checks the stop landed there (the step it stopped after, the rollouts kept, no
later stage's files), so a missed window fails instead of passing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest
import torch

from fnav_data.world import WorldOptions
from fnav_helpers import log_losses, read_log, smoke_train_args, tiny_world_run
from fnav_train import cli
from fnav_train.run.checkpoints import checkpoint_problem
from fnav_train.run.model import load_run_model
from fnav_train.train.distributed import StopRequest
from process_watch import Watched

STEPS = 10
# A checkpoint only at the end: the one a stop writes is the only one before it.
SETTINGS = [f"schedule.total_steps={STEPS}", "checkpoint.every=100", "logging.progress_bar=false",
            "logging.tensorboard=false"]


def fnav_train(*args: str) -> list[str]:
    return [sys.executable, "-m", "fnav_train.cli", *args]


@pytest.fixture(scope="module")
def uninterrupted(smoke_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("signal-runs") / "uninterrupted"
    assert cli.main(smoke_train_args(smoke_dataset, run, SETTINGS)) == 0
    return log_losses(run)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_training_after_the_step_with_a_checkpoint_and_resume_continues_exactly(
        smoke_dataset, uninterrupted, tmp_path, signum):
    name = signal.Signals(signum).name
    run = tmp_path / "run"
    watched = Watched(fnav_train(*smoke_train_args(smoke_dataset, run, SETTINGS)), tmp_path)
    watched.wait_for(lambda: len(read_log(run)) >= 2, "two logged steps")
    os.kill(watched.pid, signum)
    assert watched.finish() == 128 + signum, watched.err  # 130 / 143, as a shell reports a signal's end
    err = watched.err
    again = " (Ctrl-C again stops at once, without it)" if signum == signal.SIGINT else ""
    assert f"fnav-train: {name}: stopping at the end of this step, with a checkpoint{again}\n" in err
    stopped = re.search(rf"stopped by {name} after step (\d+); continue with: fnav-train resume {re.escape(str(run))}",
                        err)
    assert stopped, err
    step = int(stopped.group(1))
    assert 2 <= step < STEPS  # signalled after step 2 was logged, stopped before the end
    checkpoints = run / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["latest", f"step-{step:07d}"]  # the stop's own
    assert checkpoint_problem(checkpoints / f"step-{step:07d}") is None
    assert [line["step"] for line in read_log(run)] == list(range(1, step + 1))

    assert cli.main(["resume", str(run)]) == 0
    assert log_losses(run) == uninterrupted  # exact: every loss, norm and learning rate


def deliver(signum: int) -> None:
    os.kill(os.getpid(), signum)
    time.sleep(0.05)  # Python runs the handler here (sleep checks for signals)


def test_the_first_sigint_asks_for_a_stop_and_a_second_interrupts_at_once(capfd):
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with StopRequest() as stop:
        deliver(signal.SIGINT)
        assert stop.signal == signal.SIGINT and stop.requested  # no KeyboardInterrupt: a stop at the step's end
        deliver(signal.SIGTERM)  # a later signal does not change which one asked
        assert stop.signal == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            deliver(signal.SIGINT)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before  # put back
    err = capfd.readouterr().err
    assert "fnav-train: SIGINT: stopping at the end of this step, with a checkpoint (Ctrl-C again stops at once" in err


# ------------------------------------------------------------------------------ DAgger
DAGGER = ["--rounds", "1", "--steps", "4", "--max-steps", "6", "--parallel", "1"]


@pytest.fixture(scope="module")
def world_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("signal-dagger")
    world, _, run = tiny_world_run(
        root, WorldOptions(seed=7, train_houses=1, unseen_houses=1, episodes={"train": 3, "val_unseen": 1},
                           rooms=(1, 2), path_m=(2.0, 3.5)),
        history=4, settings=["logging.every=1"])  # the round's run logs each step: its progress is seen
    return world, run


def round_files(run: Path) -> dict:
    """What a round writes that does not name where it lives: the rollouts (frames, records and
    annotations), their counts, the shard files and the round run's log."""
    round_dir = run / "dagger" / "round-1"
    files = {str(p.relative_to(round_dir)): p.read_bytes() for p in sorted((round_dir / "rollouts").rglob("*"))
             if p.is_file()}
    files["rollouts.json"] = (round_dir / "rollouts.json").read_bytes()
    files.update({str(p.relative_to(round_dir)): p.read_bytes() for p in sorted((round_dir / "shards").rglob("*"))
                  if p.is_file() and p.suffix != ".json"})  # manifest, meta: they hold absolute paths
    files["log"] = log_losses(round_dir / "run")
    return files


def round_summary(run: Path) -> dict:
    summary = json.loads((run / "dagger" / "round-1" / "round.json").read_text())
    return {key: value for key, value in summary.items() if key not in ("shards", "run", "checkpoint")}  # paths


def test_a_dagger_round_stopped_while_rolling_out_and_while_training_continues_to_the_same_end(
        world_run, tmp_path, capsys):
    world, base = world_run
    reference = shutil.copytree(base, tmp_path / "reference")
    assert cli.main(["dagger", str(reference), "--world", str(world), *DAGGER]) == 0
    capsys.readouterr()
    run = shutil.copytree(base, tmp_path / "stopped")
    round_dir = run / "dagger" / "round-1"
    ended = round_dir / "rollouts" / "ended"
    command = fnav_train("dagger", str(run), "--world", str(world), *DAGGER)

    # 1. SIGINT once the first rollout has ended: the others are dropped, the ended one kept.
    first = Watched(command, tmp_path, "first")
    first.wait_for(lambda: ended.is_dir() and any(ended.glob("*.json")), "a rollout's record")
    os.kill(first.pid, signal.SIGINT)
    assert first.finish() == 130, first.err
    kept = re.search(r"round 1 stopped by SIGINT while rolling out; rerun the same command to continue: (\d) of 3 "
                     r"rollouts ended and are kept", first.out)
    assert kept, first.out
    count = int(kept.group(1))
    assert 1 <= count < 3 and len(list(ended.glob("*.json"))) == count
    assert not (round_dir / "rollouts" / "FnavDagger" / "annotations.json").exists()  # it stopped mid-collection
    assert "fnav-train: SIGINT: stopping at the next safe point of the DAgger round" in first.err
    # Rollouts kept from other options are not mixed into the round.
    assert cli.main(["dagger", str(run), "--world", str(world), *DAGGER, "--seed", "1"]) == 1
    assert re.search(r"this rollout was made for episode .* with \{'beta': 0\.5, 'seed': 0, 'max_steps': 6\}, this "
                     r"run asks for .* with \{'beta': 0\.5, 'seed': 1, 'max_steps': 6\}; rerun with the options it "
                     r"was made with, or remove .*round-1 to make the round anew", capsys.readouterr().err)

    # 2. The rerun rolls out only the others; SIGTERM once its training has logged a step.
    second = Watched(command, tmp_path, "second")
    second.wait_for(lambda: len(read_log(round_dir / "run")) >= 1, "the round's first training step")
    os.kill(second.pid, signal.SIGTERM)
    assert second.finish() == 143, second.err
    assert f"on {3 - count} of 3 train episodes of {world} ({count} ended before)" in second.out
    trained = re.search(r"round 1 stopped by SIGTERM while training .*: its training resumes from step (\d) of 4",
                        second.out)
    assert trained, second.out
    step = int(trained.group(1))
    assert 1 <= step < 4 and not (round_dir / "round.json").exists()
    assert checkpoint_problem(round_dir / "run" / "checkpoints" / f"step-{step:07d}") is None
    # A half-trained round is not trained on to another --steps than it started with.
    other = list(DAGGER)
    other[other.index("--steps") + 1] = "5"
    assert cli.main(["dagger", str(run), "--world", str(world), *other]) == 1
    assert "this round's training is 4 steps long, this run asks for --steps 5" in capsys.readouterr().err
    assert not (round_dir / "run" / "checkpoints" / "step-0000005").exists()

    # 3. The last rerun trains on from there; the round ends where the uninterrupted one did.
    assert cli.main(["dagger", str(run), "--world", str(world), *DAGGER]) == 0
    assert f"resuming from {round_dir / 'run' / 'checkpoints' / f'step-{step:07d}'}" in capsys.readouterr().err
    assert round_files(run) == round_files(reference)
    assert round_summary(run) == round_summary(reference)
    ends = [load_run_model(r / "dagger" / "round-1" / "run", report=None)[0].state_dict() for r in (run, reference)]
    assert all(torch.equal(ends[0][key], ends[1][key]) for key in ends[1])
