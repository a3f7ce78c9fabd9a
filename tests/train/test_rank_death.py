"""A rank dies (SIGKILL) or hangs (SIGSTOP) in the middle of a step of a 2-rank gloo job under
torchrun (``python -m torch.distributed.run --standalone``):

* with ``--max-restarts 1`` torchrun re-launches both workers with the same ``train`` command,
  which continues the run from its newest complete checkpoint, saying so; the losses from there
  are an uninterrupted run's, exactly;
* without restarts the rank still there stops within a bound with a message naming the lost rank
  (beside torchrun's own report), and ``fnav-train resume`` continues to the same losses; a rank
  that hangs instead is named once ``distributed.timeout_minutes`` has passed, not later;
* a restart never continues a run its torchrun job did not start (a plain rerun of ``train``
  into a used --out stays refused).

The worker is found among the torchrun agent's children by its RANK, and hit once step 4 is in
the log (the checkpoint of step 3 written), so in the middle of step 5; the survivor's message
says which collective failed, which the test checks is there (so a kill that missed its window
fails the test).
"""

from __future__ import annotations

import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest
import torch

from fnav_helpers import log_losses, read_log, run_ranks, smoke_train_args
from fnav_train.train.distributed import DistributedContext, restart_store_warning
from process_watch import Watched, torchrun_workers

TIMEOUT_MINUTES = 0.25
TIMEOUT_S = TIMEOUT_MINUTES * 60
# smoke-cpu.yaml: a checkpoint every 3 steps, a log line every step; 6 steps on 2 ranks.
SETTINGS = ["schedule.total_steps=6", "logging.progress_bar=false", "logging.tensorboard=false",
            f"distributed.timeout_minutes={TIMEOUT_MINUTES}"]
# The collective the survivor is in when its peer goes, once step 4 is logged: step 5's, or (a
# kill just after the log line) the agreement after step 4 whether to stop.
IN_STEP_5 = r"(step 5|the agreement after step 4 whether to stop)"
# torch's shared rendezvous store keeps a dead attempt's addresses; the trainer warns without this.
SEPARATE_STORES = {"TORCH_DISABLE_SHARE_RDZV_TCP_STORE": "1"}


def torchrun(dataset: Path, run: Path, restarts: int) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
            "--max-restarts", str(restarts), "-m", "fnav_train.cli", *smoke_train_args(dataset, run, SETTINGS)]


@pytest.fixture(scope="module")
def uninterrupted(smoke_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("rank-death-runs") / "uninterrupted"
    run_ranks(2, smoke_train_args(smoke_dataset, run, SETTINGS))
    return log_losses(run)


def hit_rank_1_in_step_5(watched: Watched, run: Path, signum: int) -> tuple[float, int]:
    """Sends ``signum`` to rank 1 once step 4 is logged; when, and its process id."""
    watched.wait_for(lambda: len(read_log(run)) >= 4, "step 4 in the log")
    workers = torchrun_workers(watched.pid)
    assert sorted(workers) == [0, 1], workers
    os.kill(workers[1], signum)
    return time.monotonic(), workers[1]


def test_a_torchrun_restart_continues_from_the_newest_checkpoint_to_the_same_losses(smoke_dataset, uninterrupted,
                                                                                     tmp_path):
    run = tmp_path / "run"
    watched = Watched(torchrun(smoke_dataset, run, restarts=1), tmp_path, env=SEPARATE_STORES)
    hit_rank_1_in_step_5(watched, run, signal.SIGKILL)
    assert watched.finish() == 0, watched.err
    err = watched.err
    assert re.search(rf"rank 1 of 2 is gone \(its process ended\): rank 0's collective in {IN_STEP_5} failed", err), err
    assert (f"the newest complete checkpoint is {run / 'checkpoints' / 'step-0000003'}; torchrun restarts the job "
            "from it (restart 1 of at most 1)") in err
    assert "exitcode: -9" in err  # torchrun's own account of the worker it lost
    assert "TORCH_DISABLE_SHARE_RDZV_TCP_STORE" not in err  # set: no warning
    assert re.search(rf"torchrun restart 1 of at most 1 \(job [^)]+\): continuing {re.escape(str(run))} from its "
                     "newest complete checkpoint", err), err
    assert f"resuming from {run / 'checkpoints' / 'step-0000003'} (step 3, saved by 2 rank(s), now 2)" in err
    assert log_losses(run) == uninterrupted  # exact, steps 4-6 included


def test_without_restarts_the_survivor_names_the_lost_rank_in_time_and_resume_continues(
        smoke_dataset, uninterrupted, tmp_path):
    run = tmp_path / "run"
    watched = Watched(torchrun(smoke_dataset, run, restarts=0), tmp_path)
    killed, _ = hit_rank_1_in_step_5(watched, run, signal.SIGKILL)
    assert watched.finish() == 1, watched.err
    assert time.monotonic() - killed < TIMEOUT_S  # the peer's closed connection, not the timeout, ends it
    err = watched.err
    assert re.search(rf"fnav-train: error: rank 1 of 2 is gone \(its process ended\): rank 0's collective in "
                     rf"{IN_STEP_5} failed \(.*Connection (reset|closed) by peer.*\); "  # gloo says either
                     rf"the newest complete checkpoint is {re.escape(str(run / 'checkpoints' / 'step-0000003'))}; "
                     r"continue with: fnav-train resume "
                     rf"{re.escape(str(run))}\n", err), err
    assert re.search(r"Root Cause.*\n(.*\n)*?\s+rank\s+: 1 .*\n(.*\n)*?\s+exitcode\s+: -9", err), err  # torchrun's
    assert [line["step"] for line in read_log(run)] == [1, 2, 3, 4]  # step 5 never ended
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step-0000003"]

    run_ranks(2, ["resume", str(run)])
    assert log_losses(run) == uninterrupted


def test_a_rank_that_hangs_is_named_once_the_timeout_has_passed(smoke_dataset, tmp_path):
    run = tmp_path / "run"
    watched = Watched(torchrun(smoke_dataset, run, restarts=0), tmp_path)
    stopped, rank_1 = hit_rank_1_in_step_5(watched, run, signal.SIGSTOP)
    try:
        watched.wait_for(lambda: "rank 1 of 2 is gone" in watched.err, "the survivor's message", timeout_s=120)
        waited = time.monotonic() - stopped
    finally:  # torchrun's SIGTERM would wait 30 s on the stopped process
        os.kill(rank_1, signal.SIGKILL)
    assert watched.finish() == 1
    assert TIMEOUT_S <= waited < TIMEOUT_S + 5 + 10  # the timeout, the roll call's 5 s, the rest
    assert re.search(rf"rank 1 of 2 is gone \(it did not answer within 5 s\): rank 0's collective in {IN_STEP_5} "
                     r"failed \(Timed out waiting 15000ms", watched.err), watched.err


def test_a_restart_of_another_job_does_not_continue_a_run_it_did_not_start(smoke_dataset, tmp_path):
    """``train`` into a used --out is refused; under --max-restarts the restart that follows is
    refused too (the run's torchrun-job file does not name this job), and the run is untouched."""
    run = tmp_path / "run"
    run_ranks(2, smoke_train_args(smoke_dataset, run, SETTINGS))  # a run of its own, not started by torchrun
    before = {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}
    watched = Watched(torchrun(smoke_dataset, run, restarts=1), tmp_path, env=SEPARATE_STORES)
    assert watched.finish() != 0
    err = watched.err
    refusal = f"fnav-train: error: {run}: already holds a run (config.yaml); continue it with `fnav-train resume {run}`"
    assert err.count(refusal) == 2, err  # the first attempt and the restart
    assert re.search(r"\(this is restart 1 of torchrun job [^;]+; the run was started by no torchrun job", err), err
    assert {p: p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()} == before


def test_a_job_torchrun_may_restart_through_its_shared_store_is_warned(monkeypatch):
    context = DistributedContext(0, 2, 0, torch.device("cpu"), group=False, restart=0, max_restarts=1, job="a job")
    monkeypatch.setenv("TORCHELASTIC_USE_AGENT_STORE", "True")
    assert "start torchrun with TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1" in restart_store_warning(context)
    monkeypatch.setenv("TORCHELASTIC_USE_AGENT_STORE", "False")
    assert restart_store_warning(context) is None
