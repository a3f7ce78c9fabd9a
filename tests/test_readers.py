"""The three readers on fixtures in the real layouts: what goes in comes out as episodes."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import pytest

import fnav_data
from fnav_data import _core, synthetic
from fnav_helpers import SIZE, build, chat_spec, file_bytes, streamvln_spec, vlnce_spec, write_json
from fnav_data.conventions import source_spec


def episodes_by_id(out):
    ds = fnav_data.open_dataset(out)
    return ds, {e["episode_id"]: e for e in ds.episodes()}


# ---------------------------------------------------------------------------------------- VLN-CE


@pytest.mark.parametrize("layout", ["steps", "streamvln"])
def test_vlnce_episodes_keep_ids_instructions_and_gt_actions(tmp_path, layout):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=3, frames=layout, size=SIZE, seed=1, episode_len=(4, 9))
    out, manifest = build(tmp_path, vlnce_spec(fx))
    ds, eps = episodes_by_id(out)
    assert sorted(eps) == sorted(str(i) for i in fx.episode_ids)
    for eid in fx.episode_ids:
        e = eps[str(eid)]
        assert e["instruction"] == fx.instructions[eid]
        assert e["actions"] == fx.actions[eid]
        assert e["num_frames"] == len(fx.frames[eid]) == e["num_samples"]
        assert e["scene_id"].startswith("mp3d/") and e["scene_id"].endswith(".glb")
        for key in ("start_position", "start_rotation", "goals", "reference_path", "info"):
            assert key in e["extra"], key
        # The stored frames are the rendered files, in step order.
        for k, path in enumerate(fx.frames[eid]):
            assert ds.frame(e["first_frame"] + k) == file_bytes(path)
    assert manifest["counts"]["samples"] == sum(len(a) for a in fx.actions.values())


def test_vlnce_kept_fields_round_trip_exactly(tmp_path):
    # Poses and goals are float32 values printed in full; they must come back bit for bit.
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=6, size=SIZE, seed=2, episode_len=(3, 4))
    with gzip.open(fx.episodes_path, "rt") as f:
        given = {str(e["episode_id"]): e for e in json.load(f)["episodes"]}
    out, _ = build(tmp_path, vlnce_spec(fx))
    for e in fnav_data.open_dataset(out).episodes():
        for key in ("start_position", "start_rotation", "goals", "reference_path", "info"):
            assert e["extra"][key] == given[e["episode_id"]][key], key


def test_vlnce_png_frames_are_stored_as_png(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=2, image_format="png", size=SIZE, episode_len=(3, 5))
    out, _ = build(tmp_path, vlnce_spec(fx))
    ds = fnav_data.open_dataset(out)
    assert ds.frame(0).startswith(b"\x89PNG\r\n\x1a\n")
    assert ds.frame(0) == file_bytes(fx.frames[fx.episode_ids[0]][0])


def test_vlnce_ground_truth_is_found_beside_the_episodes(tmp_path, tiny_vlnce):
    spec = source_spec("vlnce", tiny_vlnce.episodes_path, frames=tiny_vlnce.frames_root)  # gt=auto
    out, _ = build(tmp_path, spec)
    _, eps = episodes_by_id(out)
    assert {k: e["actions"] for k, e in eps.items()} == {str(k): v for k, v in tiny_vlnce.actions.items()}


def test_vlnce_test_split_without_goals_or_gt_loads_actions_from_frame_names(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=3, split="test", test_split=True, size=SIZE,
                               episode_len=(3, 7))
    assert fx.gt_path is None
    out, manifest = build(tmp_path, source_spec("vlnce", fx.episodes_path, frames=fx.frames_root))
    _, eps = episodes_by_id(out)
    assert {k: e["actions"] for k, e in eps.items()} == {str(k): v for k, v in fx.actions.items()}
    assert all("goals" not in e["extra"] for e in eps.values())
    assert manifest["counts"]["skipped"] == 0


def test_vlnce_streamvln_layout_without_gt_is_refused_naming_the_episode(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=2, frames="streamvln", test_split=True, size=SIZE,
                               episode_len=(3, 5))
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, source_spec("vlnce", fx.episodes_path, frames=fx.frames_root))
    assert err.value.file == fx.episodes_path
    assert err.value.record == str(fx.episode_ids[0])
    assert "gt" in str(err.value)


def test_vlnce_gt_disagreeing_with_frame_names_is_refused(tmp_path, tiny_vlnce):
    eid = tiny_vlnce.episode_ids[0]
    first = tiny_vlnce.frames[eid][0]
    action = tiny_vlnce.actions[eid][0]
    other = _core.ACTION_NAMES[_core.TURN_RIGHT if action != _core.TURN_RIGHT else _core.TURN_LEFT]
    os.rename(first, first.replace(_core.ACTION_NAMES[action], other))
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.value.problem == "inconsistent_records"
    assert err.value.field == "frame 0"


def test_vlnce_without_frames_option_is_a_source_spec_error_naming_the_field(tmp_path, tiny_vlnce):
    with pytest.raises(fnav_data.InputError, match="frames=") as e:
        build(tmp_path, source_spec("vlnce", tiny_vlnce.episodes_path))
    assert (e.value.problem, e.value.field) == ("bad_source_spec", "frames")


def test_rxr_guide_files_are_filtered_by_language(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "rxr", n_episodes=6, rxr=True, size=SIZE, episode_len=(3, 5))
    assert fx.episodes_path.endswith("_guide.json.gz")
    english = sorted(k for k, lang in fx.languages.items() if lang in ("en-US", "en-IN"))
    out, manifest = build(tmp_path, source_spec("vlnce", fx.episodes_path, frames=fx.frames_root))
    _, eps = episodes_by_id(out)
    assert sorted(eps) == english  # RxR ids are strings
    assert manifest["sources"][0]["filtered"] == len(fx.episode_ids) - len(english)
    assert {e["extra"]["language"] for e in eps.values()} <= {"en-US", "en-IN"}


def test_rxr_language_option_selects_other_languages(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "rxr", n_episodes=6, rxr=True, size=SIZE, episode_len=(3, 5))
    out, _ = build(tmp_path, source_spec("vlnce", fx.episodes_path, frames=fx.frames_root, languages="hi-IN"))
    _, eps = episodes_by_id(out)
    assert sorted(eps) == sorted(k for k, lang in fx.languages.items() if lang == "hi-IN")
    # Non-ASCII instructions survive untouched.
    for k, e in eps.items():
        assert e["instruction"] == fx.instructions[k]


# ------------------------------------------------------------------------------------- StreamVLN


@pytest.mark.parametrize("start", [0, 1])
def test_streamvln_frames_are_sorted_whatever_the_first_number(tmp_path, start):
    fx = synthetic.write_streamvln(tmp_path / "s", n_videos=2, instructions_per_video=1, numbering_start=start,
                                   size=SIZE, episode_len=(4, 12))
    out, _ = build(tmp_path, streamvln_spec(fx))
    ds = fnav_data.open_dataset(out)
    for e in ds.episodes():
        video = e["extra"]["video"]
        assert e["frames"] == [f"{video}/rgb/{os.path.basename(p)}" for p in fx.frames[video]]
        for k, path in enumerate(fx.frames[video]):
            assert ds.frame(e["first_frame"] + k) == file_bytes(path)


def test_streamvln_each_instruction_is_an_episode_over_frames_stored_once(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "s", n_videos=3, instructions_per_video=3, size=SIZE, episode_len=(4, 8))
    out, manifest = build(tmp_path, streamvln_spec(fx))
    c = manifest["counts"]
    assert c["episodes"] == 9
    assert c["trajectories"] == 3
    assert c["frames"] == fx.n_frames  # not 3x
    assert c["samples"] == 3 * fx.n_frames
    ds = fnav_data.open_dataset(out)
    for e in ds.episodes():
        video = e["extra"]["video"]
        k = e["extra"]["instruction_index"]
        assert e["episode_id"] == f"{fx.ids[video]}_{k}"
        assert e["instruction"] == fx.instructions[video][k]
        assert e["trajectory_id"] == str(fx.ids[video])


def test_streamvln_final_stop_is_implied(tmp_path, tiny_streamvln):
    out, _ = build(tmp_path, streamvln_spec(tiny_streamvln))
    for e in fnav_data.open_dataset(out).episodes():
        video = e["extra"]["video"]
        raw = tiny_streamvln.raw_actions[video]
        assert raw[0] == -1 and _core.STOP not in raw[1:]
        assert e["actions"] == raw[1:] + [_core.STOP]
        assert len(e["actions"]) == len(raw) == e["num_frames"]


def test_streamvln_taken_actions_give_previous_actions_and_cut_next_frames_where_not_the_label(tmp_path,
                                                                                            tiny_streamvln):
    """DAgger data (``taken_actions``, written by fnav-train dagger): the labels stay the
    ``actions``; the previous action is what was taken; a step whose taken action is not its
    label has no next frame (its next frame is the outcome of another action)."""
    path = Path(tiny_streamvln.annotations_path)
    entries = json.loads(path.read_text())
    for entry in entries:
        taken = list(entry["actions"])
        taken[2] = 3 if taken[2] != 3 else 1  # the agent did something else after frame 1
        entry["taken_actions"] = taken
    path.write_text(json.dumps(entries))
    out, _ = build(tmp_path, streamvln_spec(tiny_streamvln))
    ds = fnav_data.open_dataset(out)
    labels_seen = 0
    for i in range(len(ds)):
        sample = ds.sample(i, frames=False, record=False)
        entry = next(e for e in entries if ds.episode(sample["episode"])["trajectory_id"] == str(e["id"]))
        t = sample["step"]
        labels = entry["actions"][1:] + [_core.STOP]
        taken = entry["taken_actions"][1:] + [_core.STOP]
        assert sample["action"] == labels[t]
        assert sample["prev_action"] == (taken[t - 1] if t else -1)
        assert (sample["next_frame_id"] is None) == (t == 1)
        labels_seen += 1
    assert labels_seen == len(ds)

    entries[0]["taken_actions"] = entries[0]["taken_actions"][:-1]
    path.write_text(json.dumps(entries))
    with pytest.raises(fnav_data.InputError, match=r"taken_actions.*taken actions but .* actions") as info:
        build(tmp_path, streamvln_spec(tiny_streamvln), out=tmp_path / "short")
    assert info.value.problem == "frame_count_mismatch"
    entries[0]["taken_actions"] = [-1] + [7] * (len(entries[0]["actions"]) - 1)
    path.write_text(json.dumps(entries))
    with pytest.raises(fnav_data.InputError, match=r"taken_actions\[1\]"):
        build(tmp_path, streamvln_spec(tiny_streamvln), out=tmp_path / "bad")


def test_streamvln_accepts_the_annotations_file_itself(tmp_path, tiny_streamvln):
    out, manifest = build(tmp_path, source_spec("streamvln", tiny_streamvln.annotations_path))
    assert manifest["counts"]["frames"] == tiny_streamvln.n_frames


# ------------------------------------------------------------------------------------------ chat


@pytest.mark.parametrize("jsonl", [False, True])
@pytest.mark.parametrize("id_style", ["steps", "numbered"])
def test_chat_records_regroup_into_episodes_with_next_frame_links(tmp_path, jsonl, id_style):
    fx = synthetic.write_chat(tmp_path / "c", n_episodes=3, jsonl=jsonl, id_style=id_style, size=SIZE,
                              episode_len=(4, 12), shuffle=True)
    out, manifest = build(tmp_path, chat_spec(fx))
    ds = fnav_data.open_dataset(out)
    eps = {e["episode_id"]: e for e in ds.episodes()}
    assert sorted(eps) == sorted(fx.episodes)
    assert manifest["counts"]["samples"] == len(fx.records)
    for name, e in eps.items():
        assert e["actions"] == fx.episodes[name]
        assert e["instruction"] == fx.instructions[name]
        assert e["frames"] == fx.frames[name]
        first, n = e["first_frame"], e["num_frames"]
        for t in range(n):
            s = ds.sample(e["first_sample"] + t, frames=False)
            assert s["step"] == t
            assert s["frame_ids"][-1] == first + t
            # Every step links to the next one (the released loader loses these for 123/005.jpg).
            assert s["next_frame_id"] == first + min(t + 1, n - 1)
            assert s["prev_action"] == (-1 if t == 0 else fx.episodes[name][t - 1])


def test_chat_images_default_to_the_files_folder_and_images_option_overrides(tmp_path, tiny_chat):
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    os.rename(tiny_chat.images_root, moved / "images")
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, chat_spec(tiny_chat))
    assert err.value.problem == "missing_frame"
    out, manifest = build(tmp_path, chat_spec(tiny_chat, images=moved))
    assert manifest["counts"]["frames"] == tiny_chat.n_frames


def test_chat_gap_in_steps_is_refused_naming_the_record(tmp_path, tiny_chat):
    records = [r for r in tiny_chat.records if not r["id"].startswith("1/step_0002_")]
    assert len(records) == len(tiny_chat.records) - 1
    write_json(tiny_chat.path, records)
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, chat_spec(tiny_chat))
    assert err.value.file == tiny_chat.path
    assert err.value.problem == "inconsistent_records"
    assert err.value.field == "id"
    assert "gap" in str(err.value)


# ---------------------------------------------------------------------------------- source specs


def test_unknown_source_kind_is_refused():
    with pytest.raises(fnav_data.InputError) as err:
        fnav_data.build_shards(["rosbag:x.mcap"], "/nonexistent/out")
    assert err.value.problem == "bad_source_spec"
    assert "vlnce, streamvln, chat" in str(err.value)


def test_unknown_source_option_lists_the_valid_ones(tmp_path):
    with pytest.raises(fnav_data.InputError, match="unknown option `frames`.*images"):
        fnav_data.build_shards(["chat:x.json,frames=y"], tmp_path / "out")


def test_two_sources_with_one_name_are_refused(tmp_path, tiny_chat):
    with pytest.raises(fnav_data.OptionError, match="distinct name="):
        build(tmp_path, chat_spec(tiny_chat, name="a"), chat_spec(tiny_chat, name="a", prefix="x/"))
