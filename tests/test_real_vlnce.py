"""Readers on the real VLN-CE R2R files in ../shared/data/vlnce-r2r (skipped where that folder is
absent, as in a fresh clone). The files hold no frames, so the tests render tiny steps-layout
frames from the real ground-truth actions."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import pytest

import fnav_data
from fnav_data import _core, synthetic
from fnav_data.conventions import derived_rng, source_spec
from fnav_helpers import build, file_bytes

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "vlnce-r2r"
MINI = REAL / "mini"
VAL_SEEN = REAL / "R2R_VLNCE_v1-3_preprocessed" / "val_seen" / "val_seen.json.gz"
VAL_SEEN_GT = VAL_SEEN.with_name("val_seen_gt.json.gz")
MINIMAL = REAL / "R2R_VLNCE_v1-3" / "val_seen" / "val_seen.json.gz"


@pytest.fixture(scope="module", autouse=True)
def real_data():
    if not REAL.is_dir():
        pytest.skip(f"real VLN-CE files not present at {REAL}")


def load(path):
    with gzip.open(path, "rt", encoding="utf-8") as f:
        return json.load(f)


_BASE = {}


def write_frames(frames_root: Path, episode_id, actions) -> list[Path]:
    """Steps-layout frames for one episode: one small JPEG, made unique per file by a tag."""
    if "jpeg" not in _BASE:
        _BASE["jpeg"] = synthetic.make_frame(0, size=(64, 48))
    d = frames_root / str(episode_id)
    d.mkdir(parents=True)
    paths = []
    for t, a in enumerate(actions):
        p = d / f"step_{t:04d}_{_core.ACTION_NAMES[a]}.jpg"
        p.write_bytes(synthetic.tag_image(_BASE["jpeg"], f"real {episode_id} {t}"))
        paths.append(p)
    return paths


def test_mini5_val_seen_builds_with_the_real_gt(tmp_path):
    episodes_path = MINI / "r2r_preprocessed_val_seen_mini5.json.gz"
    doc = load(episodes_path)
    gt = load(MINI / "r2r_preprocessed_val_seen_mini5_gt.json.gz")
    frames = tmp_path / "frames"
    paths = {str(e["episode_id"]): write_frames(frames, e["episode_id"], gt[str(e["episode_id"])]["actions"])
             for e in doc["episodes"]}
    out, manifest = build(tmp_path, source_spec("vlnce", episodes_path, frames=frames))  # gt=auto
    assert manifest["counts"]["samples"] == sum(len(v["actions"]) for v in gt.values())
    assert manifest["counts"]["episodes"] == 5
    ds = fnav_data.open_dataset(out)
    eps = list(ds.episodes())
    assert [e["episode_id"] for e in eps] == [str(e["episode_id"]) for e in doc["episodes"]] == list(gt)
    for e, real in zip(eps, doc["episodes"]):
        assert e["instruction"] == real["instruction"]["instruction_text"]
        assert e["actions"] == gt[e["episode_id"]]["actions"]
        assert e["scene_id"] == real["scene_id"]
        assert e["trajectory_id"] == str(real["trajectory_id"])
        assert e["extra"]["goals"] == real["goals"]
        assert e["extra"]["start_rotation"] == real["start_rotation"]
        assert ds.frame(e["first_frame"] + 3) == file_bytes(paths[e["episode_id"]][3])
    assert fnav_data.verify(out)["problems"] == []


def test_mini5_test_split_without_gt_loads_actions_from_frame_names(tmp_path):
    episodes_path = MINI / "r2r_preprocessed_test_mini5.json.gz"
    doc = load(episodes_path)
    assert all("goals" not in e and "reference_path" not in e for e in doc["episodes"])
    frames = tmp_path / "frames"
    actions = {}
    for i, e in enumerate(doc["episodes"]):
        actions[str(e["episode_id"])] = synthetic.make_actions(derived_rng(5, i), 10 + i)
        write_frames(frames, e["episode_id"], actions[str(e["episode_id"])])
    out, manifest = build(tmp_path, source_spec("vlnce", episodes_path, frames=frames))
    eps = {e["episode_id"]: e for e in fnav_data.open_dataset(out).episodes()}
    assert {k: e["actions"] for k, e in eps.items()} == actions
    for real in doc["episodes"]:
        assert eps[str(real["episode_id"])]["instruction"] == real["instruction"]["instruction_text"]
    assert manifest["counts"]["samples"] == sum(map(len, actions.values()))


@pytest.mark.parametrize("episodes_path", [VAL_SEEN, MINIMAL], ids=["preprocessed", "minimal"])
def test_full_val_seen_parses_and_lists_episodes_without_frames(tmp_path, episodes_path):
    gt = load(VAL_SEEN_GT)
    doc = load(episodes_path)
    assert len(doc["episodes"]) == 778
    handful = [str(e["episode_id"]) for e in doc["episodes"][:4]]
    frames = tmp_path / "frames"
    for eid in handful:
        write_frames(frames, eid, gt[eid]["actions"])
    spec = source_spec("vlnce", episodes_path, gt=VAL_SEEN_GT, frames=frames)
    out, manifest = build(tmp_path, spec, on_error="skip")
    assert manifest["counts"]["episodes"] == len(handful)
    assert manifest["counts"]["samples"] == sum(len(gt[e]["actions"]) for e in handful)
    skipped = manifest["skipped"]
    assert len(skipped) == manifest["counts"]["skipped"] == 778 - len(handful)
    assert {s["problem"] for s in skipped} == {"missing_frame"}
    assert {s["episode"] for s in skipped} == {str(e["episode_id"]) for e in doc["episodes"]} - set(handful)
    ids = [e["episode_id"] for e in fnav_data.open_dataset(out).episodes()]
    assert ids == handful


def test_full_val_seen_without_skip_stops_at_the_first_episode_without_frames(tmp_path):
    frames = tmp_path / "frames"
    write_frames(frames, 1, load(MINI / "r2r_preprocessed_val_seen_mini5_gt.json.gz")["1"]["actions"])
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, source_spec("vlnce", VAL_SEEN, frames=frames))
    assert (err.value.problem, err.value.file, err.value.record) == ("missing_frame", str(VAL_SEEN), "2")
    assert not (tmp_path / "ds" / "manifest.json").exists()
