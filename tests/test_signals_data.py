"""Signals: SIGINT (Ctrl-C) and SIGTERM stop `fnav-data build-shards` and `encode-features` at a
safe point. The command says where it stopped and what a rerun does, exits 128 + the signal's
number (130, 143), and rerunning the same command gives output byte-identical to an uninterrupted
run's. A stopped build keeps nothing (its output is absent; a rerun starts over, by design: a
shard's bytes come from the frame files, which a resumed build would have to read again to trust
a finished shard); a feature cache keeps its finished blocks, and the rerun encodes only the others.

Each command runs as a subprocess and is signalled once the stage is observed (its progress bar on
stderr, its files on disk), never after a blind sleep; the test then checks from the command's own
report that the signal landed in that stage. The native build runs with the GIL released, so the
signal reaches it through the binding, which runs Python's signal handlers while the core works and
asks the core to stop (`fnav_data.errors.Interrupted`).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import fnav_data
from fnav_data import synthetic
from fnav_helpers import (SIZE, build_shards_cmd, fnav_data_cmd, hidden, run_ok, signal_when, streamvln_spec,
                          svln_and_chat_specs, tree)

SHARD_SIZE = "512K"
TESTS = Path(__file__).resolve().parent
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH")]))}


def assert_stopped(rc: int, log: Path, signum: int, where: str, rerun: str) -> re.Match:
    """The command stopped for ``signum`` with the conventional status, said where (``where``, a
    pattern) and what a rerun does; returns the match of ``where``."""
    stderr = log.read_text(errors="replace")
    assert rc == 128 + signum, f"exit {rc}, not {128 + signum}\n{stderr}"
    found = re.search(f"fnav-data: {signal.Signals(signum).name} received: {where}", stderr)
    assert found, f"not stopped where meant ({where}):\n{stderr}"
    assert f"fnav-data: hint: rerun the same command; {rerun}" in stderr, stderr
    return found


# --------------------------------------------------------------------------------------------
# build-shards


@dataclass
class Reference:
    out: Path
    tree: dict
    shards: int


def build_cmd(specs: list, out: Path) -> list:
    # No -q: the stage bars on stderr are how the reading stage is observed.
    return build_shards_cmd(specs, out, "--shard-size", SHARD_SIZE)


@pytest.fixture(scope="module")
def specs(tmp_path_factory) -> list:
    """Sized as test_build_kill's: with one worker, reading ~0.3 s, writing the shards ~0.8 s."""
    root = tmp_path_factory.mktemp("signal-inputs")
    return svln_and_chat_specs(root, n_videos=200, instructions_per_video=4, n_episodes=300, seeds=(11, 12))


@pytest.fixture(scope="module")
def reference(specs, tmp_path_factory) -> Reference:
    out = tmp_path_factory.mktemp("signal-reference") / "ds"
    run_ok(build_cmd(specs, out))
    shards = fnav_data.open_dataset(out).manifest["counts"]["shards"]
    assert shards >= 20
    return Reference(out, tree(out), shards)


def finished_shards(out: Path) -> int:
    try:
        return sum(n.startswith("shard-") for n in os.listdir(out / "shards"))
    except FileNotFoundError:
        return 0


READING = r"stopped while reading source `(svln|chat)`; nothing was written"
WRITING = r"stopped while writing shards \((\d+) of (\d+) written; the output is removed\)"
#: Where a build is signalled: how that is observed, and what its report must then say.
BUILD_STOPS = {
    "reading-sources-SIGINT": (signal.SIGINT, lambda out, log: "reading sources" in log.read_text(), READING),
    "writing-shards-SIGINT": (signal.SIGINT, lambda out, log: finished_shards(out) >= 3, WRITING),
    "writing-shards-SIGTERM": (signal.SIGTERM, lambda out, log: finished_shards(out) >= 3, WRITING),
}


@pytest.mark.parametrize("stop", BUILD_STOPS)
def test_a_signalled_build_stops_at_a_safe_point_says_where_and_a_rerun_is_byte_identical(
        stop, specs, reference, tmp_path):
    signum, observed, where = BUILD_STOPS[stop]
    out, log = tmp_path / "ds", tmp_path / "stopped.log"
    cmd = build_cmd(specs, out)
    rc = signal_when(cmd, log, lambda: observed(out, log), signum, env=ENV,
                     describe=lambda: f"{finished_shards(out)} shards")
    found = assert_stopped(rc, log, signum, where, "a build starts again from the beginning")
    if found.re.pattern == WRITING:
        written, total = int(found.group(1)), int(found.group(2))
        assert 3 <= written < total == reference.shards, found.group(0)
    # Nothing kept: a stopped build removes what it wrote.
    assert not out.exists()
    run_ok(cmd, env=ENV)
    assert tree(out) == reference.tree


LIBRARY_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    import fnav_data

    class SignalOnceWriting:
        # Sends SIGINT to this process from a build thread, once the shards are being written.
        current, sent = None, False
        def stage(self, name, total):
            self.current = name
        def advance(self, n):
            if self.current == "writing shards" and not self.sent:
                self.sent = True
                os.kill(os.getpid(), signal.SIGINT)

    try:
        fnav_data.build_shards(sys.argv[2:], sys.argv[1], workers=1, shard_bytes=1 << 19,
                               progress=SignalOnceWriting())
    except fnav_data.Interrupted as e:
        print(isinstance(e, KeyboardInterrupt), isinstance(e, Exception), type(e.__cause__).__name__)
        print(e)
""")


def test_ctrl_c_in_a_library_build_raises_interrupted_a_keyboard_interrupt_saying_where(specs, tmp_path):
    out = tmp_path / "ds"
    proc = run_ok([sys.executable, "-c", LIBRARY_SCRIPT, str(out), *specs], env=ENV)
    flags, message = proc.stdout.splitlines()
    # Python's own SIGINT handler raised KeyboardInterrupt while the core ran; it caused the stop.
    assert flags == "True False KeyboardInterrupt", proc.stdout
    assert re.fullmatch(WRITING, message), message
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# encode-features

BLOCK = 64
CACHE = "random-projection"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("signal-dataset")
    s = synthetic.write_streamvln(root / "svln", n_videos=60, instructions_per_video=1, size=SIZE, seed=31,
                                  episode_len=(20, 40))
    out = root / "ds"
    run_ok(build_shards_cmd([streamvln_spec(s)], out, "-q"))
    return out


def encode_cmd(out: Path, encoder: list) -> list:
    return fnav_data_cmd("encode-features", out, *encoder, "--option", "dim=64", "--block-frames", BLOCK,
                         "--batch", 16, "-q")


@pytest.fixture(scope="module")
def encoded(dataset, tmp_path_factory) -> dict:
    """The tree of an uninterrupted encode's cache (the built-in encoder: the paced one's twin)."""
    out = tmp_path_factory.mktemp("signal-encoded") / "ds"
    shutil.copytree(dataset, out)
    run_ok(encode_cmd(out, ["--encoder", CACHE]))
    return tree(out / "features" / CACHE)


def valid_frames(out: Path) -> int:
    try:
        return int(np.load(out / "features" / CACHE / "valid.npy", mmap_mode="r").sum())
    except (OSError, ValueError, EOFError):  # not there yet, or its header not yet written
        return 0


def frames_encoded(log: Path) -> int:
    return sum(int(n) for n in log.read_text().split()) if log.exists() else 0


STOPPED_ENCODING = (rf"stopped while encoding feature cache `{CACHE}`: (\d+) of (\d+) blocks \({BLOCK} frames each\) "
                    rf"are encoded and kept, (\d+) left")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signalled_encode_keeps_its_finished_blocks_and_a_rerun_encodes_only_the_rest_byte_identical(
        signum, dataset, encoded, tmp_path):
    out, log, calls = tmp_path / "ds", tmp_path / "stopped.log", tmp_path / "calls.txt"
    shutil.copytree(dataset, out)
    frames = fnav_data.open_dataset(out).num_frames
    cmd = encode_cmd(out, ["--encoder", "paced_encoder:make", "--option", f"log={calls}"])
    rc = signal_when(cmd, log, lambda: valid_frames(out) >= 3 * BLOCK, signum, env=ENV, poll_s=0.002,
                     describe=lambda: f"{valid_frames(out)} valid frames")
    found = assert_stopped(rc, log, signum, STOPPED_ENCODING, "it keeps the blocks already encoded")
    kept, total, left = map(int, found.groups())
    # It landed mid-encode, and what it says is what the cache holds.
    assert 3 <= kept < total == -(-frames // BLOCK) and kept + left == total, found.group(0)
    assert valid_frames(out) == kept * BLOCK
    assert fnav_data.verify(out)["problems"] == []
    before = frames_encoded(calls)
    assert run_ok(cmd, env=ENV).stdout.rstrip().endswith("frames, complete")
    assert frames_encoded(calls) - before == frames - kept * BLOCK  # only the blocks left
    got = tree(out / "features" / CACHE)
    assert not hidden(got) and got == encoded
