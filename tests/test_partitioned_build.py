"""Partitioned builds: `build-shards --part i/N` on N machines, then `merge`, give the dataset one
build of all the inputs gives: the same samples in the same order, with the same frames and
records, the same skipped episodes and counts. Shards are hard-linked, never rewritten."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import fnav_data
from fnav_data import cli, synthetic
from fnav_helpers import SIZE, build, read_json, streamvln_spec, write_json


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two StreamVLN sources of uneven trajectories (two instructions per video)."""
    root = tmp_path_factory.mktemp("inputs")
    a = synthetic.write_streamvln(root / "a", n_videos=7, instructions_per_video=2, size=SIZE, seed=11,
                                  episode_len=(4, 19))
    b = synthetic.write_streamvln(root / "b", n_videos=4, instructions_per_video=1, size=SIZE, seed=12,
                                  episode_len=(5, 9), dataset="RxR")
    return [streamvln_spec(a, prefix="a/"), streamvln_spec(b, prefix="b/")], (a, b)


def build_parts(tmp_path, sources, n, **opts):
    parts = []
    for i in reversed(range(n)):  # any order, as a scheduler runs them
        out, manifest = build(tmp_path, *sources, out=tmp_path / f"parts/{i}", part=f"{i}/{n}", **opts)
        assert manifest["part"]["index"] == i and manifest["part"]["count"] == n
        parts.append(out)
    return parts


def everything(path):
    """All a user can read from a dataset: every sample with its frames and record, every
    episode, and the manifest's account of what went in."""
    ds = fnav_data.open_dataset(path)
    samples = [ds.sample(i) for i in range(len(ds))]
    episodes = [ds.episode(e) for e in range(ds.num_episodes)]
    m = ds.manifest
    for s in samples:
        s.pop("shard")
    for e in episodes:
        e.pop("shard")
    return samples, episodes, m["counts"] | {"shards": None}, m["sources"], m["skipped"], m["options"]


@pytest.mark.parametrize("n", [2, 3, 5])
def test_merged_parts_hold_what_one_build_holds(tmp_path, inputs, n):
    sources, _ = inputs
    whole, _ = build(tmp_path, *sources, out=tmp_path / "whole", shard_bytes=40_000)
    parts = build_parts(tmp_path, sources, n, shard_bytes=40_000)
    merged = fnav_data.merge(parts, tmp_path / "merged")
    assert merged.get("part") is None
    assert everything(tmp_path / "merged") == everything(whole)
    assert fnav_data.verify(tmp_path / "merged")["problems"] == []
    # Every part is a dataset of its own: it opens, and its samples are the merged ones.
    offset, one_build = 0, fnav_data.open_dataset(whole)
    for part in sorted(parts, key=lambda p: int(p.name)):
        ds = fnav_data.open_dataset(part)
        assert ds.sample(0, frames=True)["frames"] == one_build.sample(offset, frames=True)["frames"]
        offset += len(ds)
    assert offset == merged["counts"]["samples"]


def test_parts_balance_frames_and_keep_trajectories_whole(tmp_path, inputs):
    sources, _ = inputs
    parts = build_parts(tmp_path, sources, 3)
    frames = [read_json(p / "manifest.json")["counts"]["frames"] for p in parts]
    trajectories = sorted(tuple(read_json(p / "manifest.json")["part"]["trajectories"]) for p in parts)
    assert trajectories[0][0] == 0 and all(a[0] + a[1] == b[0] for a, b in zip(trajectories, trajectories[1:]))
    assert max(frames) - min(frames) <= 2 * 19  # within about a trajectory of each other


def test_more_parts_than_trajectories_leaves_some_parts_empty_and_merges_all_the_same(tmp_path, inputs):
    sources, _ = inputs
    whole, m = build(tmp_path, *sources, out=tmp_path / "whole")
    n = m["counts"]["trajectories"] + 4
    parts = build_parts(tmp_path, sources, n)
    empty = [p for p in parts if read_json(p / "manifest.json")["counts"]["samples"] == 0]
    assert len(empty) >= 4
    assert len(fnav_data.open_dataset(empty[0])) == 0
    fnav_data.merge(parts, tmp_path / "merged")
    assert everything(tmp_path / "merged") == everything(whole)


def test_shards_are_hard_linked_not_copied_unless_asked(tmp_path, inputs):
    sources, _ = inputs
    parts = build_parts(tmp_path, sources, 2)
    fnav_data.merge(parts, tmp_path / "linked")
    fnav_data.merge(parts, tmp_path / "copied", shards="copy")
    first_part_shard = sorted((parts[-1] / "shards").iterdir())[0]  # part 0 was built last
    linked = sorted((tmp_path / "linked/shards").iterdir())[0]
    copied = sorted((tmp_path / "copied/shards").iterdir())[0]
    assert os.stat(linked).st_ino == os.stat(first_part_shard).st_ino
    assert os.stat(copied).st_ino != os.stat(first_part_shard).st_ino
    assert copied.read_bytes() == first_part_shard.read_bytes()
    # The parts can go: the merged dataset keeps its links.
    for part in parts:
        for f in (part / "shards").iterdir():
            f.unlink()
    assert fnav_data.verify(tmp_path / "linked")["problems"] == []


def test_skipped_episodes_and_counts_match_one_build(tmp_path):
    """A bad frame in a later part, an unreadable entry and a duplicate id (found while reading,
    which every part does alike) are skipped and listed once, as one build lists them."""
    a = synthetic.write_streamvln(tmp_path / "a", n_videos=6, instructions_per_video=2, size=SIZE, seed=5,
                                  episode_len=(5, 9))
    b = synthetic.write_streamvln(tmp_path / "b", n_videos=2, instructions_per_video=1, size=SIZE, seed=6,
                                  episode_len=(5, 9))
    bad = Path(a.frames[a.videos[4]][2])
    bad.write_bytes(bad.read_bytes()[:40])  # truncated: the build's frame check fails
    doc = read_json(a.annotations_path)
    doc[1]["actions"] = "forward"  # the reader fails on this entry
    write_json(a.annotations_path, doc)
    sources = [streamvln_spec(a), streamvln_spec(b, name="b")]  # b's ids repeat a's: duplicates
    whole, m = build(tmp_path, *sources, out=tmp_path / "whole", on_error="skip")
    assert {s["problem"] for s in m["skipped"]} >= {"duplicate_episode", "unreadable_image", "wrong_type"}
    parts = build_parts(tmp_path, sources, 3, on_error="skip")
    merged = fnav_data.merge(parts, tmp_path / "merged")
    assert merged["skipped"] == m["skipped"]
    assert everything(tmp_path / "merged") == everything(whole)


def test_the_wrong_parts_are_refused_by_name(tmp_path, inputs):
    sources, (a, _) = inputs
    parts = build_parts(tmp_path, sources, 3)
    by_index = {int(p.name): p for p in parts}
    with pytest.raises(fnav_data.OptionError, match=r"part 1/3 missing"):
        fnav_data.merge([by_index[0], by_index[2]], tmp_path / "m1")
    with pytest.raises(fnav_data.OptionError, match=r"part 2/3 is given twice"):
        fnav_data.merge(parts + [by_index[2]], tmp_path / "m2")
    whole, _ = build(tmp_path, *sources, out=tmp_path / "whole")
    with pytest.raises(fnav_data.OptionError, match=r"whole dataset, not a part"):
        fnav_data.merge([*parts, whole], tmp_path / "m3")
    other, _ = build(tmp_path, sources[0], out=tmp_path / "other", part="1/3")
    with pytest.raises(fnav_data.OptionError, match=r"other inputs"):
        fnav_data.merge([by_index[0], other, by_index[2]], tmp_path / "m4")
    changed, _ = build(tmp_path, *sources, out=tmp_path / "changed", part="1/3", max_history=4)
    with pytest.raises(fnav_data.OptionError, match=r"other options"):
        fnav_data.merge([by_index[0], changed, by_index[2]], tmp_path / "m5")
    four, _ = build(tmp_path, *sources, out=tmp_path / "four", part="1/4")
    with pytest.raises(fnav_data.OptionError, match=r"different number of parts"):
        fnav_data.merge([by_index[0], four, by_index[2]], tmp_path / "m6")
    for m in ["m1", "m2", "m3", "m4", "m5", "m6"]:
        assert not (tmp_path / m / "manifest.json").exists()
    with pytest.raises(fnav_data.OptionError, match=r"part.*`3/3`"):
        build(tmp_path, *sources, out=tmp_path / "bad", part="3/3")


@pytest.mark.parametrize("where", ["a part", "inside a part", "holding the parts"])
def test_an_output_that_overlaps_a_part_is_refused_and_the_part_survives(tmp_path, inputs, where):
    sources, _ = inputs
    parts = build_parts(tmp_path, sources, 3)
    before = {p: everything(p) for p in parts}
    out = {"a part": parts[-1], "inside a part": parts[0] / "merged", "holding the parts": tmp_path}[where]
    with pytest.raises(fnav_data.OptionError, match=r"would delete the part") as caught:
        fnav_data.merge(parts, out, overwrite=True)
    assert caught.value.option == "out"
    for p in parts:  # nothing read, nothing cleared
        assert everything(p) == before[p]
        assert fnav_data.verify(p)["problems"] == []
    # The same through a path that spells it another way (`..`), from the command line.
    spelled = parts[-1].parent / "x" / ".." / parts[-1].name
    assert cli.main(["merge", *map(str, parts), "--out", str(spelled), "--overwrite", "-q"]) == 1
    assert everything(parts[-1]) == before[parts[-1]]


@pytest.mark.parametrize("damage", ["flipped byte", "truncated"])
def test_a_damaged_part_is_named_before_anything_is_written(tmp_path, inputs, damage, capsys):
    sources, _ = inputs
    parts = build_parts(tmp_path, sources, 3)
    part = next(p for p in parts if p.name == "1")
    shard = sorted((part / "shards").iterdir())[0]
    data = bytearray(shard.read_bytes())
    if damage == "flipped byte":
        data[len(data) // 2] ^= 0x40
    else:
        data = data[: len(data) - 100]
    shard.write_bytes(bytes(data))
    with pytest.raises(fnav_data.CorruptDatasetError, match=r"part 1/3") as caught:
        fnav_data.merge(parts, tmp_path / "merged")
    assert Path(caught.value.file) == shard
    assert caught.value.problem == ("checksum" if damage == "flipped byte" else "truncated")
    assert not (tmp_path / "merged").exists()
    # The command line's hint names the damaged part, not the output that was never written.
    assert cli.main(["merge", *map(str, parts), "--out", str(tmp_path / "merged"), "-q"]) == 1
    err = capsys.readouterr().err
    assert f"fnav-data verify {part}" in err and "merged" not in err.split("hint:")[1]


def test_the_cli_builds_parts_and_merges_them(tmp_path, inputs, capsys):
    sources, _ = inputs
    for i in range(2):
        args = ["build-shards", *(x for s in sources for x in ("--source", s)), "--part", f"{i}/2",
                "--out", str(tmp_path / f"p{i}"), "-q"]
        assert cli.main(args) == 0
        assert f"part {i}/2" in capsys.readouterr().out
    assert cli.main(["merge", str(tmp_path / "p1"), str(tmp_path / "p0"), "--out", str(tmp_path / "m"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "merged 2 part(s)" in out and "hard-linked" in out
    whole, _ = build(tmp_path, *sources, out=tmp_path / "whole")
    assert everything(tmp_path / "m") == everything(whole)
    assert json.loads((tmp_path / "m/manifest.json").read_text())["counts"]["samples"] == len(
        fnav_data.open_dataset(whole))


# ------------------------------------------------------------------------------ the README's examples

README = Path(__file__).resolve().parents[1] / "docs" / "datasets.md"  # its partitioned-build examples


def readme_block(marker: str) -> str:
    """The first fenced code block after ``<!-- marker -->`` in the README."""
    text = README.read_text(encoding="utf-8")
    after = text[text.index(f"<!-- {marker} -->"):]
    start = after.index("```")
    body = after[after.index("\n", start) + 1:]
    return body[:body.index("```")]


@pytest.fixture
def readme_inputs(tmp_path, monkeypatch):
    """The inputs the README's examples name, under ``tmp_path``, and one build of them (from
    there, with the same relative paths)."""
    root = tmp_path / "data/trajectory_data"
    synthetic.write_streamvln(root, n_videos=5, instructions_per_video=2, size=SIZE, seed=21, episode_len=(4, 12),
                              dataset="ScaleVLN")
    synthetic.write_streamvln(root, n_videos=3, instructions_per_video=1, size=SIZE, seed=22, episode_len=(4, 12),
                              dataset="R2R")
    monkeypatch.chdir(tmp_path)
    sources = ["streamvln:data/trajectory_data/ScaleVLN,prefix=scalevln/",
               "streamvln:data/trajectory_data/R2R,prefix=r2r/"]
    whole, _ = build(tmp_path, *sources, out=tmp_path / "whole")
    return tmp_path, whole


def cli_env() -> dict:
    """The environment with this interpreter's scripts (fnav-data) first on PATH."""
    import sys
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def test_the_readme_slurm_array_builds_parts_that_merge_into_one_build(readme_inputs):
    import re
    import subprocess

    cwd, whole = readme_inputs
    script = readme_block("slurm-example")
    tasks = re.search(r"#SBATCH --array=0-(\d+)", script)
    assert tasks, "the README's Slurm script declares its array"
    env = cli_env() | {"SLURM_CPUS_PER_TASK": "1"}
    for task in range(int(tasks.group(1)) + 1):  # what sbatch runs, one array task at a time
        done = subprocess.run(["bash", "-c", script], cwd=cwd, env=env | {"SLURM_ARRAY_TASK_ID": str(task)},
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    merge = re.search(r'--wrap "([^"]+)"', README.read_text())
    done = subprocess.run(["bash", "-c", merge.group(1)], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert everything(cwd / "datasets/full") == everything(whole)


def test_the_readme_ray_program_builds_and_merges_on_a_local_ray_instance(readme_inputs):
    import re
    import subprocess
    import sys

    pytest.importorskip("ray")
    cwd, whole = readme_inputs
    program = readme_block("ray-example")
    # The 2-core CI machine: parts of one CPU each, fewer of them, a local instance kept quiet.
    program = re.sub(r"(?m)^CPUS_PER_PART = \d+$", "CPUS_PER_PART = 1", program)
    program = re.sub(r"(?m)^PARTS = \d+$", "PARTS = 3", program)
    program = program.replace("ray.init()", "ray.init(include_dashboard=False, num_cpus=2, log_to_driver=False)")
    assert "CPUS_PER_PART = 1" in program and "PARTS = 3" in program and "num_cpus=2" in program
    env = cli_env() | {"RAY_USAGE_STATS_ENABLED": "0", "RAY_DISABLE_IMPORT_WARNING": "1"}
    done = subprocess.run([sys.executable, "-c", program], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "samples from 3 parts" in done.stdout
    assert everything(cwd / "datasets/full") == everything(whole)
