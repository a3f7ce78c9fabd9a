"""Hostile checkpoints, generated (``hypothesis``, as ``tests/test_fuzz.py`` does for the data
formats): one byte of the newest checkpoint changed, or a file cut short, anywhere in it. Resume
must load the newest checkpoint with exactly its values or fall back to the one before, naming the
damaged checkpoint — never load changed values, and never fail with a bare exception."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
from collections import Counter
from pathlib import Path

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fnav_train.run.checkpoints import CheckpointManager, ObjectState  # noqa: E402

OUTCOMES: Counter = Counter()


@atexit.register
def _write_counts() -> None:  # beside tests/test_fuzz.py's, in the same FNAV_FUZZ_COUNTS file
    target = os.environ.get("FNAV_FUZZ_COUNTS")
    if target and OUTCOMES:
        path = Path(target)
        counts = json.loads(path.read_text()) if path.exists() else {}
        counts["checkpoints"] = dict(sorted(OUTCOMES.items()))
        path.write_text(json.dumps(counts, indent=1))


FUZZ = settings(max_examples=int(os.environ.get("FNAV_FUZZ_EXAMPLES", "12")), deadline=None,
                derandomize="FNAV_FUZZ_SEED" not in os.environ, suppress_health_check=[HealthCheck.too_slow],
                database=None)


def _state(step: int) -> tuple[dict, dict]:
    progress = {"step": step, "epoch": step // 2, "seed": 7}
    return progress, {"progress": ObjectState(lambda: dict(progress), progress.update),
                      "weight": torch.arange(600, dtype=torch.float32) * step}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    directory = tmp_path_factory.mktemp("fuzz-checkpoints") / "checkpoints"
    manager = CheckpointManager(directory, keep_last=3, report=lambda message: None)
    for step in (1, 2):
        manager.save(step, _state(step)[1])
    return directory


@FUZZ
@given(kind=st.sampled_from(["flip", "truncate"]), which=st.integers(0, 2**16), offset=st.integers(0, 2**31),
       xor=st.integers(1, 255))
@example(kind="flip", which=0, offset=21429307, xor=1)  # .metadata unpickled to a wrong object: AttributeError
def test_a_damaged_newest_checkpoint_loads_exactly_or_falls_back_naming_it(saved, kind, which, offset, xor):
    with tempfile.TemporaryDirectory() as work:
        directory = Path(work) / "checkpoints"
        shutil.copytree(saved, directory, symlinks=True)
        newest = directory / "step-0000002"
        files = sorted(p for p in newest.iterdir() if p.is_file() and p.stat().st_size)
        victim = files[which % len(files)]
        data = victim.read_bytes()
        at = offset % len(data)
        victim.write_bytes(data[:at] + bytes([data[at] ^ xor]) + data[at + 1:] if kind == "flip" else data[:at])
        progress, state = _state(0)
        state["weight"].zero_()
        loaded = CheckpointManager(directory, keep_last=3, report=lambda message: None).load(state)
        assert loaded is not None and loaded.step in (1, 2)
        expected_progress, expected = _state(loaded.step)
        assert progress == expected_progress and torch.equal(state["weight"], expected["weight"]), \
            f"{victim.name} {kind} at {at}: step {loaded.step} loaded with other values"
        if loaded.step == 1:
            assert any("step-0000002" in note for note in loaded.skipped), loaded.skipped
            OUTCOMES["fell back, naming it"] += 1
        else:
            OUTCOMES["identical"] += 1  # loading the damaged one is fine only where the change cannot matter
            assert victim.name == "checkpoint.json" and json.loads(victim.read_text())["step"] == 2, \
                f"{victim.name} {kind} at {at}: the damaged checkpoint was loaded"
