"""A full disk while training and evaluating. (The name is not test_disk_full.py: that is the
data side's test of the same kind, and pytest needs unique file names.)

Real ENOSPC: the run directory, or eval's --out, on a small tmpfs mounted for the test (root only;
skipped where mount is refused), sized from an uninterrupted run so that the checkpoint of step 6
fills it part-way on 2 gloo ranks. The save must leave every earlier checkpoint intact and
loadable, no half-written directory for resume to pick, and stop both ranks with an error naming
ENOSPC, the directory, what it needed and what is free, and saying to free space and resume;
with space back, ``fnav-train resume`` continues to an uninterrupted run's losses exactly.
``fnav-train eval`` leaves its output complete or absent.

In process, the writes tmpfs does not reach in a run (checkpoint.json, ``latest``, a log line)
fail through an injected ``OSError(ENOSPC)``, and a write error on a full disk that hides its
ENOSPC (torch's zip writer) still counts as one.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import torch.multiprocessing as mp

from fnav_helpers import log_losses, run_ranks, smoke_train_args
from fnav_train import atomic, cli
from fnav_train.errors import DiskFullError
from fnav_train.run import checkpoints as checkpoints_module
from fnav_train.run.checkpoints import CheckpointError, CheckpointManager, checkpoint_damage, checkpoint_problem
from fnav_train.run.model import load_run_model

PAGE = 4096  # tmpfs gives each file whole pages
UNITS = {"B": 1, "kB": 1e3, "MB": 1e6, "GB": 1e9}  # fnav_train.atomic.byte_count's
# smoke-cpu.yaml: a checkpoint every 3 steps, the newest 2 kept; 6 steps.
SETTINGS = ["schedule.total_steps=6", "logging.progress_bar=false", "logging.tensorboard=false"]


def pages(path: Path) -> int:
    """The bytes tmpfs gives the files under ``path`` (or the file itself)."""
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    return sum(-(-p.stat().st_size // PAGE) * PAGE for p in files)


class SmallDisk:
    """A tmpfs of its own, ``size`` bytes; ``resize`` makes it larger or smaller in place."""

    def __init__(self, root: Path):
        self.root = root

    def resize(self, size: int) -> None:
        subprocess.run(["mount", "-o", f"remount,size={size}", str(self.root)], check=True, capture_output=True)

    def fill(self) -> Path:
        """A file that takes every free byte (the disk is then full)."""
        filler = self.root / "filler"
        with open(filler, "ab", buffering=0) as f:
            while (st := os.statvfs(self.root)).f_bavail:
                f.write(bytes(st.f_bavail * st.f_frsize))
        return filler


@pytest.fixture
def small_disk(tmp_path):
    root = tmp_path / "disk"
    root.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(root)], capture_output=True,
                             text=True) if shutil.which("mount") else None
    if mounted is None or mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip() if mounted else 'no mount'}")
    try:
        yield SmallDisk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], check=True)


@pytest.fixture(scope="module")
def uninterrupted(smoke_dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("disk-full-runs") / "uninterrupted"
    run_ranks(2, smoke_train_args(smoke_dataset, run, SETTINGS))
    return run


def test_a_checkpoint_that_fills_the_disk_keeps_the_earlier_ones_and_resume_continues_exactly(
        smoke_dataset, uninterrupted, small_disk, capfd):
    # Room for everything the run holds when step 6 is saved, and half of that checkpoint.
    checkpoints = uninterrupted / "checkpoints"
    held = pages(uninterrupted) - pages(checkpoints / "step-0000006")
    small_disk.resize(held + pages(checkpoints / "step-0000006") // 2 // PAGE * PAGE)
    run = small_disk.root / "run"
    capfd.readouterr()
    with pytest.raises(mp.ProcessExitedException):  # both ranks stop
        run_ranks(2, smoke_train_args(smoke_dataset, run, SETTINGS))
    err = capfd.readouterr().err
    needs = pages(checkpoints / "step-0000003")
    message = re.search(
        # ENOSPC, or what torch's zip writer makes of it (its "unexpected pos"), on a disk left full
        rf"fnav-train: error: checkpoint step-0000006 could not be written: no space left on device \((ENOSPC|a write "
        rf"failed with .* left there: .*)\) in "
        rf"{re.escape(str(run / 'checkpoints'))}: .* written when it filled; it needs about (.*) \(the size of "
        rf"step-0000003\); .* free there now; its half-written \.tmp-step-0000006 is removed and the checkpoints "
        rf"before it are as they were \(the newest complete: step-0000003\); free space there; then continue with: "
        rf"fnav-train resume {re.escape(str(run))}\n", err)
    assert message, err
    assert err.count("fnav-train: error:") == 1  # rank 0 says it; rank 1 stops with it
    number, unit = message.group(2).split()
    assert abs(float(number) * UNITS[unit] - needs) < 0.1 * needs  # "about" the earlier checkpoint's size
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step-0000003"]  # no half dir
    assert (run / "checkpoints" / "latest").read_text().strip() == "step-0000003"
    assert checkpoint_problem(run / "checkpoints" / "step-0000003") is None
    assert checkpoint_damage(run / "checkpoints" / "step-0000003") is None
    assert load_run_model(run, report=None)[2] == 3  # eval, export and serve take it

    small_disk.resize(64 << 20)  # space is back
    run_ranks(2, ["resume", str(run)])
    assert log_losses(run) == log_losses(uninterrupted)


def test_eval_output_is_complete_or_absent_when_the_disk_fills(uninterrupted, small_disk, tmp_path, capsys):
    out = small_disk.root / "eval" / "open_loop.json"
    evaluate = ["eval", str(uninterrupted), "--max-batches", "2", "--num-workers", "0", "--device", "cpu"]
    assert cli.main([*evaluate, "--out", str(tmp_path / "reference.json")]) == 0
    reference = (tmp_path / "reference.json").read_bytes()
    (small_disk.root / "eval").mkdir()
    filler = small_disk.fill()
    capsys.readouterr()

    assert cli.main([*evaluate, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert re.search(rf"fnav-train: error: cannot write {re.escape(str(out))}: no space left on device \(ENOSPC\) in "
                     rf"{re.escape(str(out.parent))}: 0 B written when it filled; it needs [\d.]+ k?B; 0 B free "
                     r"there now; no file was made \(the temporary file is removed\)\. Free space there and run the "
                     r"command again", err), err
    assert os.listdir(out.parent) == []  # absent, and no temporary file

    filler.unlink()
    assert cli.main([*evaluate, "--out", str(out)]) == 0
    assert out.read_bytes() == reference  # complete
    small_disk.fill()
    assert cli.main([*evaluate, "--out", str(out)]) == 1
    assert "the earlier file is kept as it was" in capsys.readouterr().err
    assert os.listdir(out.parent) == ["open_loop.json"] and out.read_bytes() == reference


# ------------------------------------------------------------------------------ in process
def no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _two_checkpoints(directory: Path) -> CheckpointManager:
    manager = CheckpointManager(directory, keep_last=3, report=lambda message: None)
    for step in (1, 2):
        manager.save(step, {"weight": torch.full((300,), float(step))})
    return manager


def test_a_checkpoint_json_that_finds_no_space_removes_the_half_checkpoint(tmp_path, monkeypatch):
    manager = _two_checkpoints(tmp_path)
    monkeypatch.setattr(atomic.Path, "write_bytes", no_space)  # every atomic write: checkpoint.json first
    with pytest.raises(CheckpointError, match=r"checkpoint step-0000003 could not be written: no space left on device "
                       r"\(ENOSPC\) in .*: .* written when it filled; it needs about .* \(the size of step-0000002\); "
                       r".*; its half-written \.tmp-step-0000003 is removed and the checkpoints before it are as they "
                       r"were \(the newest complete: step-0000002\); free space there"):
        manager.save(3, {"weight": torch.zeros(300)})
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest", "step-0000001", "step-0000002"]
    state = {"weight": torch.zeros(300)}
    assert manager.load(state).step == 2 and state["weight"].tolist() == [2.0] * 300


def test_a_latest_pointer_that_finds_no_space_leaves_a_complete_checkpoint_resume_takes(tmp_path, monkeypatch):
    manager = _two_checkpoints(tmp_path)
    writes = []

    def manifest_then_no_space(path, text):
        writes.append(Path(path).name)
        if Path(path).name == checkpoints_module.LATEST:
            no_space()
        return atomic.write_text(path, text)

    monkeypatch.setattr(checkpoints_module, "write_text", manifest_then_no_space)
    with pytest.raises(CheckpointError, match=r"checkpoint .*step-0000003 is complete, but .*latest could not be "
                       r"written \(no space left on device \(ENOSPC\)\); resume takes the newest complete checkpoint, "
                       r"this one; free space there"):
        manager.save(3, {"weight": torch.full((300,), 3.0)})
    monkeypatch.undo()
    assert writes == ["checkpoint.json", "latest"]
    state = {"weight": torch.zeros(300)}
    loaded = manager.load(state)
    assert loaded.step == 3 and state["weight"].tolist() == [3.0] * 300
    assert any("latest names step-0000002; using the newest complete checkpoint, step-0000003" in note
               for note in loaded.skipped)


def test_a_log_line_that_finds_no_space_leaves_no_half_line(tmp_path, monkeypatch):
    log = tmp_path / "log.jsonl"
    atomic.append_text(log, '{"step": 1}\n')
    real_write = os.write

    def half_then_no_space(fd, data):
        if len(data) > 4:
            return real_write(fd, bytes(data[:4]))  # part of the line reaches the file
        no_space()

    monkeypatch.setattr(atomic.os, "write", half_then_no_space)
    with pytest.raises(DiskFullError, match=r"cannot append to .*log\.jsonl: no space left on device \(ENOSPC\) in .*; "
                       r"the file is as it was before\. Free space there and run the command again"):
        atomic.append_text(log, '{"step": 2, "loss": 0.5}\n')
    monkeypatch.undo()
    assert log.read_text() == '{"step": 1}\n'


def test_a_write_that_fails_on_a_full_disk_without_saying_enospc_counts_as_no_space(tmp_path, monkeypatch):
    """torch's zip writer (DCP's files) turns the ENOSPC it meets into "unexpected pos"."""
    error = RuntimeError("[enforce fail at inline_container.cc:671] . unexpected pos 704 vs 598")
    assert atomic.no_space_reason(error, tmp_path) is None  # room left there: some other failure
    monkeypatch.setattr(atomic.shutil, "disk_usage", lambda path: SimpleNamespace(free=512))
    assert atomic.no_space_reason(error, tmp_path) == (
        "no space left on device (a write failed with 512 B left there: RuntimeError: [enforce fail at "
        "inline_container.cc:671] . unexpected pos 704 vs 598)")
