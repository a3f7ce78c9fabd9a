"""A full disk: `build-shards`, `merge` and `encode-features` write to a small tmpfs, mounted for
the test (root only: skipped where mount is refused), with a filler file that leaves only so many
bytes free, so that a write fails with ENOSPC at a chosen stage, as on a real disk. Each command
must leave its output complete or absent (no manifest, no index, no temporary file: nothing a
reader or a rerun trusts, and none of the space it took), leave what it reads or resumes untouched
(the merged parts, the dataset under a feature cache, the cache's finished blocks), and stop with
an error naming ENOSPC and the file and saying to free space and rerun the same command; once
space is freed, the rerun's output is byte-identical to an uninterrupted run's.

tmpfs counts a file's space in whole 4 KiB pages and directories not at all, so the free space
that lets a run reach a stage is the pages of the files written before it, measured on the
uninterrupted run.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import fnav_data
from fnav_data import synthetic
from fnav_data.features import open_features
from fnav_helpers import (SIZE, build_shards_cmd, fnav_data_cmd, hidden, run_ok, streamvln_spec,
                          svln_and_chat_specs, tree)

PAGE = 4096
DISK_BYTES = 32 << 20
SHARD_SIZE = "256K"
TIMEOUT_S = 120
CACHE = "random-projection"
#: encode-features: 256-d rows (8 to a page), 29 blocks of 64 frames.
ENCODE = ["--encoder", CACHE, "--option", "dim=256", "--block-frames", "64", "--batch", "16", "-q"]


class Disk:
    """The mounted tmpfs, and a filler file on it that leaves a chosen number of bytes free."""

    def __init__(self, root: Path):
        self.root = root
        self.filler = root / "filler"

    def available(self) -> int:
        st = os.statvfs(self.root)
        return st.f_bavail * st.f_frsize

    def leave(self, free: int) -> None:
        self.release()
        assert free % PAGE == 0 and self.available() >= free, (free, self.available())
        with open(self.filler, "wb") as f:
            f.write(bytes(self.available() - free))
        assert self.available() == free

    def release(self) -> None:
        self.filler.unlink(missing_ok=True)

    def entries(self) -> dict:
        """What is on the disk besides the filler."""
        return {p: v for p, v in tree(self.root).items() if p != self.filler.name}


@pytest.fixture
def disk(tmp_path):
    root = tmp_path / "disk"
    root.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command to make a small file system")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs", str(root)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mounted.stderr.strip()}")
    try:
        yield Disk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], check=True)


def pages(root: Path, under: str = "") -> int:
    """The bytes tmpfs gives the files under ``root/under``: whole pages."""
    sizes = [entry[0] for path, entry in tree(root).items() if entry != "dir" and path.startswith(under)]
    return sum(-(-size // PAGE) * PAGE for size in sizes)


def run(cmd: list) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)


def assert_out_of_space(proc: subprocess.CompletedProcess, where: str, rerun: str) -> None:
    """The command failed for the full disk, writing a file that matches ``where`` (the stage the
    test meant), and says what happened, where, and what to do."""
    assert proc.returncode == 1, f"exit {proc.returncode}\n{proc.stderr}"
    found = re.search(r"fnav-data: error: (\S+): No space left on device \(ENOSPC\)", proc.stderr)
    assert found, proc.stderr
    assert re.search(where, found.group(1)), f"ran out of space writing {found.group(1)}, not {where}"
    assert "fnav-data: hint: free space on the file system of " in proc.stderr, proc.stderr
    assert f"then rerun the same command; {rerun}" in proc.stderr, proc.stderr


def assert_not_a_dataset(out: Path) -> None:
    with pytest.raises(fnav_data.NotADatasetError):
        fnav_data.open_dataset(out)


# --------------------------------------------------------------------------------------------
# Inputs and uninterrupted runs (on the ordinary disk)


@dataclass
class Reference:
    """An uninterrupted run's output, its tree, and the pages its shards and index take."""

    out: Path
    tree: dict
    shard_pages: int
    index_pages: int


def reference(out: Path) -> Reference:
    ref_tree = tree(out)
    assert not hidden(ref_tree), ref_tree
    return Reference(out, ref_tree, pages(out, "shards/"), pages(out, "index/"))


def build_cmd(specs: list, out: Path, *extra: str) -> list:
    return build_shards_cmd(specs, out, "-q", "--shard-size", SHARD_SIZE, *extra)


@pytest.fixture(scope="module")
def specs(tmp_path_factory) -> list:
    root = tmp_path_factory.mktemp("disk-full-inputs")
    return svln_and_chat_specs(root, n_videos=30, instructions_per_video=2, n_episodes=30, seeds=(21, 22))


@pytest.fixture(scope="module")
def built(specs, tmp_path_factory) -> Reference:
    out = tmp_path_factory.mktemp("disk-full-build") / "ds"
    run_ok(build_cmd(specs, out))
    ref = reference(out)
    assert fnav_data.open_dataset(out).manifest["counts"]["shards"] >= 10
    assert ref.shard_pages + ref.index_pages < DISK_BYTES // 2, "the disk must hold the parts and a merge"
    return ref


@pytest.fixture(scope="module")
def parts(specs, tmp_path_factory) -> tuple[list, Reference]:
    """The inputs built as 3 parts, and their uninterrupted merge (copied: the test disk is
    another file system)."""
    root = tmp_path_factory.mktemp("disk-full-parts")
    paths = [root / "parts" / str(i) for i in range(3)]
    for i, part in enumerate(paths):
        run_ok(build_cmd(specs, part, "--part", f"{i}/3"))
    run_ok(fnav_data_cmd("merge", *paths, "--out", root / "merged", "--shards", "copy", "-q"))
    return paths, reference(root / "merged")


@pytest.fixture(scope="module")
def many_frames(tmp_path_factory) -> Path:
    """A dataset of over 4096 frames: a feature cache's validity mask spans two pages."""
    root = tmp_path_factory.mktemp("disk-full-many")
    s = synthetic.write_streamvln(root / "svln", n_videos=140, instructions_per_video=1, size=SIZE, seed=23,
                                  episode_len=(28, 34))
    run_ok(build_shards_cmd([streamvln_spec(s)], root / "ds", "-q"))
    assert fnav_data.open_dataset(root / "ds").num_frames > PAGE
    return root / "ds"


@pytest.fixture(scope="module")
def encoded(built, tmp_path_factory) -> Path:
    """The feature cache of an uninterrupted encode-features on a copy of the built dataset."""
    out = tmp_path_factory.mktemp("disk-full-encoded") / "ds"
    shutil.copytree(built.out, out)
    run_ok(fnav_data_cmd("encode-features", out, *ENCODE))
    return out / "features" / CACHE


# --------------------------------------------------------------------------------------------
# Tests

#: The file encode-features runs out of space writing (rows, checksums, the mask), and its hint.
ENCODE_WHERE = rf"/ds/features/{CACHE}/(targets|checks|valid)\.npy$"
RERUN_ENCODE = "it keeps the blocks already encoded"

RERUN_BUILD = "a build starts again from the beginning"

#: Where the build runs out of space: the free space that lets it get there, and the file it is
#: writing then.
BUILD_STAGES = {
    "shards": (lambda ref: ref.shard_pages // 2 // PAGE * PAGE, r"/shards/\.shard-\d{5}\.mcap\.tmp$"),
    "index": (lambda ref: ref.shard_pages + ref.index_pages // 2 // PAGE * PAGE, r"/index/\.\w+\.bin\.tmp$"),
    "manifest": (lambda ref: ref.shard_pages + ref.index_pages, r"/ds/\.manifest\.json\.tmp$"),
}


@pytest.mark.parametrize("stage", BUILD_STAGES)
def test_build_shards_out_of_space_leaves_no_output_and_a_rerun_with_space_is_byte_identical(
        stage, specs, built, disk):
    free, where = BUILD_STAGES[stage]
    out = disk.root / "ds"
    disk.leave(free(built))
    assert_out_of_space(run(build_cmd(specs, out)), where, RERUN_BUILD)
    # Absent, and none of the space it took kept: no shard, index, manifest or temporary file.
    assert disk.entries() == {} and disk.available() == free(built)
    assert_not_a_dataset(out)
    disk.release()
    run_ok(build_cmd(specs, out))
    assert tree(out) == built.tree


#: How the parts reach the merge, where they lie, where the merge runs out of space (the free
#: space that lets it get there) and the file it is writing then.
MERGE_CASES = {
    # Linked shards take no space: the index is the first thing that does.
    "link": (True, lambda ref: ref.index_pages // 2 // PAGE * PAGE, r"/merged/index/\.\w+\.bin\.tmp$"),
    "copy": (False, lambda ref: ref.shard_pages // 2 // PAGE * PAGE, r"/merged/shards/\.shard-\d{5}\.mcap\.tmp$"),
}


@pytest.mark.parametrize("how", MERGE_CASES)
def test_merge_out_of_space_leaves_the_parts_and_no_output_and_a_rerun_with_space_is_byte_identical(
        how, parts, disk):
    paths, ref = parts
    on_disk, free, where = MERGE_CASES[how]
    if on_disk:
        paths = [shutil.copytree(p, disk.root / "parts" / p.name) for p in paths]
    before = [tree(p) for p in paths]
    out = disk.root / "merged"
    cmd = fnav_data_cmd("merge", *paths, "--out", out, "--shards", how, "-q")
    disk.leave(free(ref))
    assert_out_of_space(run(cmd), where, "the parts are untouched")
    assert [tree(p) for p in paths] == before
    assert not out.exists() and disk.available() == free(ref)
    assert_not_a_dataset(out)
    disk.release()
    run_ok(cmd)
    assert tree(out) == ref.tree
    assert [tree(p) for p in paths] == before


def valid_blocks(out: Path) -> tuple[int, np.ndarray]:
    """How many frames of the cache are valid (whole blocks, from the first), and its rows."""
    cache = open_features(out, CACHE)
    assert not cache.meta["complete"]
    n = int(cache.valid.sum())
    assert cache.valid[:n].all() and not cache.valid[n:].any() and n % 64 == 0, "blocks in order"
    return n, np.array(cache.targets[:n])


def test_encode_features_out_of_space_keeps_the_dataset_and_finished_blocks_and_resumes_byte_identical(
        specs, built, encoded, disk):
    out = disk.root / "ds"
    run_ok(build_cmd(specs, out))
    dataset = tree(out)
    reference_rows = np.load(encoded / "targets.npy")
    frames = len(reference_rows)
    # Room for the new cache's headers and metadata, and about a third of its rows.
    disk.leave(80 * PAGE)
    assert_out_of_space(run(fnav_data_cmd("encode-features", out, *ENCODE)), ENCODE_WHERE, RERUN_ENCODE)
    assert {p: v for p, v in tree(out).items() if not p.startswith("features")} == dataset
    first, rows = valid_blocks(out)
    assert 0 < first < frames
    np.testing.assert_array_equal(rows, reference_rows[:first])
    assert fnav_data.verify(out)["problems"] == []  # every valid row checks against its checksum

    # A rerun still short of space resumes the cache, and leaves its finished blocks as they were.
    disk.leave(80 * PAGE)
    assert_out_of_space(run(fnav_data_cmd("encode-features", out, *ENCODE)), ENCODE_WHERE, RERUN_ENCODE)
    second, rows = valid_blocks(out)
    assert first < second < frames
    np.testing.assert_array_equal(rows, reference_rows[:second])

    disk.release()
    assert run_ok(fnav_data_cmd("encode-features", out, *ENCODE)).stdout.rstrip().endswith("frames, complete")
    cache = out / "features" / CACHE
    assert tree(cache) == tree(encoded)
    assert open_features(out, CACHE).meta["complete"]


READ_WHOLE_CACHE = """
import sys
from fnav_data.features import open_features
cache = open_features(sys.argv[1], sys.argv[2])
valid = cache.valid  # the mask, read whole
rows, mask = cache.gather(range(len(valid)))  # every valid row checked, the others zeros
print(int(valid.sum()), int(mask.sum()), int((rows[~mask] != 0).sum()))
"""


def test_an_unfinished_cache_reads_whole_while_its_disk_is_still_full(many_frames, disk):
    # tmpfs gives a page to a read of a never-written one: a mask left sparse would fault (SIGBUS).
    out = shutil.copytree(many_frames, disk.root / "ds")
    disk.leave(16 * PAGE)  # the new cache's headers, mask and checksums, and a few blocks
    encode = fnav_data_cmd("encode-features", out, "--encoder", CACHE, "--option", "dim=64", "--block-frames", 64, "-q")
    assert_out_of_space(run(encode), ENCODE_WHERE, RERUN_ENCODE)
    reader = subprocess.run([sys.executable, "-c", READ_WHOLE_CACHE, str(out), CACHE], capture_output=True, text=True,
                            timeout=TIMEOUT_S)
    assert reader.returncode == 0, f"reading the cache failed (exit {reader.returncode}):\n{reader.stderr}"
    valid, gathered, nonzero = map(int, reader.stdout.split())
    assert 0 < valid == gathered < fnav_data.open_dataset(out).num_frames and nonzero == 0
