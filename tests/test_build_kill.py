"""Build kill and resume: `fnav-data build-shards` SIGKILLed at observed points of every stage
(reading sources, checking frames, writing shards, writing the index, the manifest rename)
leaves no manifest, `open_dataset` refuses the directory, and rerunning the same command in the
same directory gives a tree byte-identical to an uninterrupted build (stale `.tmp` files
included: none may survive).

The build runs as a subprocess (`python -m fnav_data build-shards`, one worker). The kill point
is observed, never guessed from timing alone: the stage's progress bar on stderr, or the build's
own temporary files on disk; after the kill the test asserts that the kill really landed in the
intended stage, so a missed window fails loudly instead of passing. The kill at the manifest
rename itself is made by strace's syscall fault injection (skipped where strace cannot trace).

Inputs: a StreamVLN set (4 instructions per video, so several episodes share each trajectory)
and a per-step chat JSONL, with tiny real JPEGs. Sized so that with `--workers 1` reading takes
~0.3 s, checking frames ~0.2 s, writing the 28 shards (512K of frames each, ~2.9 MB on disk)
~0.8 s, and the four index files stay `.tmp` for ~10 ms; polling every 0.5 ms hits each window.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

import fnav_data
from fnav_helpers import build_shards_cmd, hidden, signal_when, svln_and_chat_specs, tree

SHARD_SIZE = "512K"
POLL_S = 0.0005
TIMEOUT_S = 120
STAGES = ("reading sources", "checking frames", "writing shards", "writing index")


@dataclass
class Inputs:
    specs: list


@dataclass
class Reference:
    """An uninterrupted build of the same command, and its whole tree."""

    out: Path
    tree: dict
    shards: int


def build_cmd(inputs: Inputs, out: Path, *extra: str) -> list:
    # No -q: the progress bars on stderr are how some kill points are observed.
    return build_shards_cmd(inputs.specs, out, "--shard-size", SHARD_SIZE, *extra)


def run_build(cmd: list) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"build failed (exit {proc.returncode}):\n{proc.stderr}"
    assert proc.stdout.startswith("built "), proc.stdout
    return proc


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    root = tmp_path_factory.mktemp("kill-inputs")
    return Inputs(svln_and_chat_specs(root, n_videos=200, instructions_per_video=4, n_episodes=300, seeds=(11, 12)))


def make_reference(inputs: Inputs, out: Path) -> Reference:
    run_build(build_cmd(inputs, out))
    ref_tree = tree(out)
    # The uninterrupted build leaves no temporary files either.
    assert not hidden(ref_tree), ref_tree
    return Reference(out, ref_tree, fnav_data.open_dataset(out).manifest["counts"]["shards"])


@pytest.fixture(scope="module")
def reference(inputs, tmp_path_factory) -> Reference:
    ref = make_reference(inputs, tmp_path_factory.mktemp("kill-reference") / "ds")
    assert ref.shards >= 20, "the inputs must make many shards for the shard-writing kill points"
    return ref


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple:
    """Small inputs and their reference, for the build that runs under strace (every syscall of a
    traced process stops it, so the big inputs would take seconds)."""
    root = tmp_path_factory.mktemp("kill-small-inputs")
    inputs = Inputs(svln_and_chat_specs(root, n_videos=6, instructions_per_video=2, n_episodes=6, seeds=(13, 14),
                                        episode_len=(8, 16)))
    return inputs, make_reference(inputs, tmp_path_factory.mktemp("kill-small-reference") / "ds")


# --------------------------------------------------------------------------------------------
# Observing a running build


@dataclass
class Build:
    """What a (running or killed) build has left: its output directory and its stderr."""

    out: Path
    log: Path
    shards: int  # how many shards the finished build has

    def stderr(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def stages_seen(self) -> list:
        text = self.stderr()
        return [s for s in STAGES if s in text]

    def names(self, sub: str) -> list:
        try:
            return sorted(os.listdir(self.out / sub))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def finished_shards(self) -> list:
        return [n for n in self.names("shards") if n.startswith("shard-") and n.endswith(".mcap")]

    def shard_tmps(self) -> list:
        return [n for n in self.names("shards") if n.startswith(".shard-") and n.endswith(".mcap.tmp")]

    def nonempty_shard_tmp(self) -> bool:
        for n in self.shard_tmps():
            try:
                if (self.out / "shards" / n).stat().st_size > 0:
                    return True
            except FileNotFoundError:
                pass
        return False

    def index_tmps(self) -> list:
        return [n for n in self.names("index") if n.startswith(".") and n.endswith(".bin.tmp")]

    def index_files(self) -> list:
        return [n for n in self.names("index") if not n.startswith(".")]

    def describe(self) -> str:
        return (f"stages on stderr: {self.stages_seen()}; shards/: {self.names('shards')}; "
                f"index/: {self.names('index')}; top level: {self.names('.') if self.out.is_dir() else 'absent'}")


def kill_when(cmd: list, build: Build, observed: Callable[[Build], bool], settle: float = 0.0) -> None:
    """Starts ``cmd`` and SIGKILLs it as soon as ``observed(build)`` holds (``settle`` seconds
    later, if given). Fails if the build ends first, or was not killed by the signal."""
    rc = signal_when(cmd, build.log, lambda: observed(build), signal.SIGKILL, settle=settle, describe=build.describe,
                     poll_s=POLL_S, timeout_s=TIMEOUT_S)
    assert rc == -signal.SIGKILL, f"the build was not killed (exit {rc}): {build.describe()}"


def strace_usable() -> bool:
    if shutil.which("strace") is None:
        return False
    try:
        return subprocess.run(["strace", "-f", "-qq", "-o", os.devnull, "true"], capture_output=True,
                              timeout=30).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def kill_at_manifest_rename(cmd: list, build: Build) -> None:
    """Runs ``cmd`` under strace, which SIGKILLs the build as it calls rename() on
    ``.manifest.json.tmp`` (the rename is failed, so it does not happen): the last step of a build."""
    if not strace_usable():
        pytest.skip("strace is missing or cannot trace here (ptrace not permitted)")
    tmp = build.out / ".manifest.json.tmp"
    renames = "rename,renameat,renameat2"
    # Not --seccomp-bpf: in that mode strace 6.1 fails the rename but never delivers the signal.
    traced = ["strace", "-f", "-qq", "-o", os.devnull, "-P", str(tmp), "-e", f"trace={renames}",
              "-e", f"inject={renames}:error=EIO:signal=KILL", "--", *cmd]
    with open(build.log, "wb") as err:
        proc = subprocess.run(traced, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                              timeout=TIMEOUT_S)
    # strace ends the way its tracee did.
    assert proc.returncode in (-signal.SIGKILL, 128 + signal.SIGKILL), (
        f"the build was not killed at the manifest rename (exit {proc.returncode}): {build.describe()}\n"
        f"stderr:\n{build.stderr()}")


# --------------------------------------------------------------------------------------------
# Kill points: how each is observed, and what must be true afterwards for the kill to count


@dataclass
class KillPoint:
    id: str
    observed: Callable[[Build], bool] | None  # None: the kill comes from strace
    landed: Callable[[Build, Reference], None]
    settle: float = 0.0
    out_exists_before: bool = False  # mkdir --out before the build (as a user may)


def landed_while_reading(b: Build, ref: Reference) -> None:
    assert b.stages_seen() == ["reading sources"], b.describe()
    assert b.names(".") == [], f"reading must not write anything: {b.describe()}"


def landed_while_checking(b: Build, ref: Reference) -> None:
    assert b.stages_seen() == ["reading sources", "checking frames"], b.describe()
    assert not b.out.exists(), f"nothing is written before the shards: {b.describe()}"


def landed_in_first_shards(b: Build, ref: Reference) -> None:
    assert b.shard_tmps(), f"no shard was being written: {b.describe()}"
    assert len(b.finished_shards()) < ref.shards // 2, b.describe()
    assert b.names("index") == [], b.describe()


def landed_midway_through_shards(b: Build, ref: Reference) -> None:
    assert b.nonempty_shard_tmp(), f"no partly written shard: {b.describe()}"
    assert ref.shards // 2 <= len(b.finished_shards()) < ref.shards, b.describe()
    assert b.names("index") == [], b.describe()


def landed_while_writing_index(b: Build, ref: Reference) -> None:
    assert b.index_tmps(), f"no index file was being written: {b.describe()}"
    assert len(b.finished_shards()) == ref.shards and not b.shard_tmps(), b.describe()
    assert not (b.out / ".manifest.json.tmp").exists(), b.describe()


def landed_at_manifest_rename(b: Build, ref: Reference) -> None:
    tmp = b.out / ".manifest.json.tmp"
    assert tmp.exists(), f"not killed at the manifest rename: {b.describe()}"
    # Everything was written, the manifest too (the same bytes as the reference's), bar the rename.
    assert tmp.read_bytes() == (ref.out / "manifest.json").read_bytes()
    assert len(b.finished_shards()) == ref.shards and not b.shard_tmps(), b.describe()
    assert b.index_files() == sorted(n for n in os.listdir(ref.out / "index")) and not b.index_tmps(), b.describe()


READING = KillPoint("reading-sources", lambda b: "reading sources" in b.stderr(), landed_while_reading,
                    settle=0.05, out_exists_before=True)
CHECKING = KillPoint("checking-frames", lambda b: "checking frames" in b.stderr(), landed_while_checking,
                     settle=0.05)
FIRST_SHARDS = KillPoint("writing-shards-first", lambda b: bool(b.shard_tmps()), landed_in_first_shards)
MIDWAY_SHARDS = KillPoint(
    "writing-shards-midway",
    lambda b: len(b.finished_shards()) >= b.shards // 2 and b.nonempty_shard_tmp(),
    landed_midway_through_shards,
)
INDEX = KillPoint("writing-index", lambda b: bool(b.index_tmps()), landed_while_writing_index)
MANIFEST_RENAME = KillPoint("manifest-rename", None, landed_at_manifest_rename)

KILL_POINTS = [READING, CHECKING, FIRST_SHARDS, MIDWAY_SHARDS, INDEX]


def kill(point: KillPoint, cmd: list, build: Build, ref: Reference) -> None:
    """Kills a build of ``cmd`` at ``point`` and checks that the kill landed there."""
    if point.observed is None:
        kill_at_manifest_rename(cmd, build)
    else:
        kill_when(cmd, build, point.observed, point.settle)
    point.landed(build, ref)


def assert_not_a_dataset(out: Path) -> None:
    assert not (out / "manifest.json").exists(), "a killed build left a manifest"
    with pytest.raises(fnav_data.NotADatasetError) as e:
        fnav_data.open_dataset(out)
    message = str(e.value)
    assert str(out) in message
    if out.is_dir():
        assert "no manifest.json" in message and "interrupted build" in message and "rebuild" in message, message
    else:
        assert "no such directory" in message, message


def assert_rerun_is_identical(cmd: list, out: Path, ref: Reference) -> None:
    """The same command (no --overwrite) completes in the same directory, and the tree is the
    reference's, file for file and byte for byte (no stale .tmp left)."""
    run_build(cmd)
    got = tree(out)
    stale = hidden(got)
    assert not stale, f"temporary files of the killed build survived the rerun: {stale}"
    assert got == ref.tree
    assert len(fnav_data.open_dataset(out)) == len(fnav_data.open_dataset(ref.out))


# --------------------------------------------------------------------------------------------
# Tests


@pytest.mark.parametrize("point", KILL_POINTS, ids=[p.id for p in KILL_POINTS])
def test_a_build_killed_at_any_stage_leaves_no_dataset_and_a_rerun_is_byte_identical(
        point, inputs, reference, tmp_path):
    out = tmp_path / "ds"
    if point.out_exists_before:
        out.mkdir()
    cmd = build_cmd(inputs, out)
    kill(point, cmd, Build(out, tmp_path / "killed.log", reference.shards), reference)
    assert_not_a_dataset(out)
    assert_rerun_is_identical(cmd, out, reference)


def test_a_build_killed_at_the_manifest_rename_leaves_no_dataset_and_a_rerun_is_byte_identical(small, tmp_path):
    inputs, reference = small
    out = tmp_path / "ds"
    cmd = build_cmd(inputs, out)
    kill(MANIFEST_RENAME, cmd, Build(out, tmp_path / "killed.log", reference.shards), reference)
    # A complete .manifest.json.tmp is not a manifest.
    assert_not_a_dataset(out)
    assert_rerun_is_identical(cmd, out, reference)


def test_an_overwrite_killed_while_writing_shards_leaves_no_dataset_and_a_rerun_is_byte_identical(
        inputs, reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference.out, out)
    assert tree(out) == reference.tree and len(fnav_data.open_dataset(out)) > 0
    cmd = build_cmd(inputs, out)
    # The old dataset's manifest goes before any shard is replaced, so the half-rebuilt directory
    # is never taken for the old dataset.
    kill(MIDWAY_SHARDS, cmd + ["--overwrite"], Build(out, tmp_path / "killed.log", reference.shards), reference)
    assert_not_a_dataset(out)
    assert_rerun_is_identical(cmd, out, reference)


def test_a_build_killed_twice_in_the_same_directory_still_reruns_byte_identical(inputs, reference, tmp_path):
    out = tmp_path / "ds"
    cmd = build_cmd(inputs, out)
    kill(MIDWAY_SHARDS, cmd, Build(out, tmp_path / "killed-1.log", reference.shards), reference)
    assert_not_a_dataset(out)
    # The second run starts over the first one's leftovers (finished shards, a partial .tmp).
    kill(INDEX, cmd, Build(out, tmp_path / "killed-2.log", reference.shards), reference)
    assert_not_a_dataset(out)
    assert_rerun_is_identical(cmd, out, reference)
