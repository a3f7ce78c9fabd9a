"""Bad input: every case fails with an `InputError` that names the file, the record and the
field, and leaves no manifest (so the half-built directory is never taken for a dataset).
`on_error="skip"` goes on and lists every skipped episode with its reason."""

from __future__ import annotations

import gzip
import json
import os
import shutil

import pytest

import fnav_data
from fnav_data import synthetic
from fnav_helpers import (
    SIZE,
    build,
    chat_spec,
    file_bytes,
    no_manifest,
    read_json,
    streamvln_spec,
    vlnce_spec,
    write_json,
)


def refused(tmp_path, *sources, **opts) -> fnav_data.InputError:
    """Builds into tmp_path/ds expecting an InputError; checks that no manifest was left."""
    out = tmp_path / "ds"
    with pytest.raises(fnav_data.InputError) as info:
        build(tmp_path, *sources, out=out, **opts)
    assert no_manifest(out), "a failed build must not leave a manifest"
    err = info.value
    # The message carries the same location as the attributes.
    assert err.file and err.file in str(err)
    if err.record is not None:
        assert err.record in str(err)
    if err.field is not None:
        assert err.field in str(err)
    return err


def rewrite_gz(path, edit):
    with gzip.open(path, "rt", encoding="utf-8") as f:
        doc = json.load(f)
    edit(doc)
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump(doc, f)


def rewrite(path, edit):
    doc = read_json(path)
    edit(doc)
    write_json(path, doc)


def tiny_jpeg(seed=0) -> bytes:
    return synthetic.make_frame(seed, size=SIZE)


# ------------------------------------------------------------------------------ file-level errors


def test_truncated_gzip_names_the_file(tmp_path, tiny_vlnce):
    data = file_bytes(tiny_vlnce.episodes_path)
    with open(tiny_vlnce.episodes_path, "wb") as f:
        f.write(data[: len(data) // 2])
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "gzip"
    assert err.file == tiny_vlnce.episodes_path
    assert "gzip" in str(err)


def test_truncated_ground_truth_gzip_names_the_gt_file(tmp_path, tiny_vlnce):
    data = file_bytes(tiny_vlnce.gt_path)
    with open(tiny_vlnce.gt_path, "wb") as f:
        f.write(data[:-20])
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert (err.problem, err.file) == ("gzip", tiny_vlnce.gt_path)


def test_malformed_json_names_line_and_column(tmp_path, tiny_chat):
    text = open(tiny_chat.path, encoding="utf-8").read().splitlines()
    # Break line 5 of the pretty-printed list: drop the colon after a key.
    line = next(i for i, t in enumerate(text) if '"id":' in t)
    text[line] = text[line].replace('"id":', '"id"', 1)
    with open(tiny_chat.path, "w", encoding="utf-8") as f:
        f.write("\n".join(text) + "\n")
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert err.problem == "json"
    assert err.file == tiny_chat.path
    assert err.record == f"line {line + 1}"
    assert f"line {line + 1}, column " in str(err)


def test_malformed_json_lines_name_the_line(tmp_path):
    fx = synthetic.write_chat(tmp_path / "c", n_episodes=2, jsonl=True, size=SIZE, episode_len=(3, 5))
    lines = open(fx.path, encoding="utf-8").read().splitlines()
    lines[3] = lines[3][: len(lines[3]) // 2]  # cut record 4 in half
    with open(fx.path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
    err = refused(tmp_path, chat_spec(fx))
    assert err.problem == "json"
    assert err.record == "line 4"
    assert "line 4, column " in str(err)


def test_malformed_streamvln_annotations_name_the_file(tmp_path, tiny_streamvln):
    with open(tiny_streamvln.annotations_path, "a", encoding="utf-8") as f:
        f.write("}\n")
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert (err.problem, err.file) == ("json", tiny_streamvln.annotations_path)
    assert "column" in str(err)


# ---------------------------------------------------------------------------- episode-level errors


def test_missing_frame_file_names_the_record_and_the_image(tmp_path, tiny_chat):
    # The last step of episode 1 shows a current frame that does not exist on disk.
    missing = "images/1/step_0099_STOP.jpg"
    last = max(i for i, r in enumerate(tiny_chat.records) if r["id"].startswith("1/"))
    rewrite(tiny_chat.path, lambda recs: recs[last].update(images=recs[last]["images"][:-1] + [missing]))
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert err.problem == "missing_frame"
    assert err.file == tiny_chat.path
    assert err.record == "1"  # the episode
    assert err.field == "frames"
    assert "step_0099_STOP.jpg" in str(err)


def test_deleted_frame_of_a_chat_episode_is_a_missing_frame(tmp_path, tiny_chat):
    os.remove(os.path.join(tiny_chat.images_root, "2", sorted(os.listdir(os.path.join(tiny_chat.images_root, "2")))[0]))
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert (err.problem, err.record, err.field) == ("missing_frame", "2", "frames")


def test_vlnce_episode_without_frames_names_the_episode(tmp_path, tiny_vlnce):
    eid = tiny_vlnce.episode_ids[1]
    shutil.rmtree(os.path.join(tiny_vlnce.frames_root, str(eid)))
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "missing_frame"
    assert (err.file, err.record, err.field) == (tiny_vlnce.episodes_path, str(eid), "episode_id")


def test_streamvln_frame_count_differs_from_action_count(tmp_path, tiny_streamvln):
    video = tiny_streamvln.videos[1]
    os.remove(tiny_streamvln.frames[video][-1])
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert err.problem == "frame_count_mismatch"
    assert err.file == tiny_streamvln.annotations_path
    assert err.record == f"id {tiny_streamvln.ids[video]}"
    assert err.field == "actions"
    n = len(tiny_streamvln.frames[video])
    assert f"{n} actions but {n - 1} frames" in str(err)


def test_vlnce_frame_count_differs_from_gt(tmp_path, tiny_vlnce):
    eid = tiny_vlnce.episode_ids[0]
    os.remove(tiny_vlnce.frames[eid][-1])
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "frame_count_mismatch"
    assert err.field == "frames"
    assert str(eid) in err.file  # the episode's frame folder


def test_gt_action_outside_0_to_3_names_the_step(tmp_path, tiny_vlnce):
    eid = str(tiny_vlnce.episode_ids[2])
    rewrite_gz(tiny_vlnce.gt_path, lambda gt: gt[eid]["actions"].__setitem__(1, 4))
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "bad_action"
    assert (err.file, err.record, err.field) == (tiny_vlnce.gt_path, eid, "actions[1]")
    assert "action 4" in str(err)


def test_streamvln_action_outside_0_to_3_names_the_step(tmp_path, tiny_streamvln):
    rewrite(tiny_streamvln.annotations_path, lambda ann: ann[0]["actions"].__setitem__(2, -3))
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert err.problem == "bad_action"
    assert (err.record, err.field) == (f"id {tiny_streamvln.ids[tiny_streamvln.videos[0]]}", "actions[2]")
    assert "action -3" in str(err)


def test_chat_answer_that_is_not_an_action_names_the_record(tmp_path, tiny_chat):
    rewrite(tiny_chat.path, lambda recs: recs[2]["conversations"][1].update(value="JUMP"))
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert err.problem == "bad_action"
    assert (err.record, err.field) == ("[2]", "conversations.gpt")
    assert "JUMP" in str(err)


def test_empty_vlnce_instruction_names_the_episode(tmp_path, tiny_vlnce):
    rewrite_gz(tiny_vlnce.episodes_path, lambda d: d["episodes"][0]["instruction"].update(instruction_text="  "))
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "empty_instruction"
    assert (err.file, err.record) == (tiny_vlnce.episodes_path, str(tiny_vlnce.episode_ids[0]))
    assert err.field == "instruction"


def test_empty_streamvln_instruction_names_the_instruction(tmp_path, tiny_streamvln):
    rewrite(tiny_streamvln.annotations_path, lambda ann: ann[1]["instructions"].__setitem__(1, ""))
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert err.problem == "empty_instruction"
    vid = tiny_streamvln.ids[tiny_streamvln.videos[1]]
    assert err.record == f"id {vid}, instructions[1]"
    assert err.field == "instruction"


def test_same_episode_id_from_two_sources_is_refused(tmp_path):
    a = synthetic.write_chat(tmp_path / "a", n_episodes=2, size=SIZE, seed=1, episode_len=(3, 5))
    b = synthetic.write_chat(tmp_path / "b", n_episodes=2, size=SIZE, seed=2, episode_len=(3, 5))
    err = refused(tmp_path, chat_spec(a, name="a"), chat_spec(b, name="b"))
    assert err.problem == "duplicate_episode"
    assert (err.file, err.record) == (b.path, "1")
    assert "source `a`" in str(err) and "prefix=" in str(err)


def test_prefix_makes_ids_from_two_sources_unique(tmp_path):
    a = synthetic.write_chat(tmp_path / "a", n_episodes=2, size=SIZE, seed=1, episode_len=(3, 5))
    b = synthetic.write_chat(tmp_path / "b", n_episodes=2, size=SIZE, seed=2, episode_len=(3, 5))
    out, manifest = build(tmp_path, chat_spec(a, name="a"), chat_spec(b, name="b", prefix="b/"))
    ids = [e["episode_id"] for e in fnav_data.open_dataset(out).episodes()]
    assert ids == ["1", "2", "b/1", "b/2"]
    assert manifest["counts"]["skipped"] == 0


def test_garbage_bytes_named_jpg_are_an_unreadable_image(tmp_path, tiny_streamvln):
    video = tiny_streamvln.videos[0]
    bad = tiny_streamvln.frames[video][2]
    with open(bad, "wb") as f:
        f.write(b"this is not an image at all" * 10)
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert err.problem == "unreadable_image"
    assert err.file == tiny_streamvln.dataset_root
    assert err.record == f"{tiny_streamvln.ids[video]}_0"
    assert err.field == "frames"
    assert os.path.basename(bad) in str(err) and "not a JPEG or PNG" in str(err)


def test_truncated_jpeg_is_an_unreadable_image(tmp_path, tiny_vlnce):
    eid = tiny_vlnce.episode_ids[0]
    bad = tiny_vlnce.frames[eid][1]
    data = file_bytes(bad)
    with open(bad, "wb") as f:
        f.write(data[: len(data) * 2 // 3])
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "unreadable_image"
    assert (err.file, err.record, err.field) == (tiny_vlnce.episodes_path, str(eid), "frames")
    assert "truncated JPEG" in str(err) and os.path.basename(bad) in str(err)


def test_truncated_png_is_an_unreadable_image(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=1, image_format="png", size=SIZE, episode_len=(3, 4))
    bad = fx.frames[fx.episode_ids[0]][0]
    data = file_bytes(bad)
    with open(bad, "wb") as f:
        f.write(data[:-30])
    err = refused(tmp_path, vlnce_spec(fx))
    assert err.problem == "unreadable_image"
    assert "truncated PNG" in str(err)


def test_streamvln_video_escaping_its_root_is_refused(tmp_path, tiny_streamvln):
    # A real folder outside the dataset root, so only the path check can refuse it.
    video = tiny_streamvln.videos[0]
    outside = tmp_path / "outside"
    shutil.copytree(os.path.join(tiny_streamvln.dataset_root, video), outside)
    rewrite(tiny_streamvln.annotations_path, lambda ann: ann[0].update(video="../../outside"))
    err = refused(tmp_path, streamvln_spec(tiny_streamvln))
    assert err.problem == "path_escapes_root"
    assert (err.file, err.record, err.field) == (
        tiny_streamvln.annotations_path, f"id {tiny_streamvln.ids[video]}", "video")
    assert "../../outside" in str(err)


@pytest.mark.parametrize("which", ["current", "history"])
def test_chat_image_path_escaping_its_root_is_refused(tmp_path, tiny_chat, which):
    # Record 3 of episode 1 shows frames 0..3; point one of them outside the images root.
    escaped = "../leak.jpg"  # relative to the chat file's folder: tmp_path/leak.jpg exists
    with open(tmp_path / "leak.jpg", "wb") as f:
        f.write(tiny_jpeg())
    k = -1 if which == "current" else 0

    def edit(recs):
        recs[3]["images"][k] = escaped

    rewrite(tiny_chat.path, edit)
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert err.problem == "path_escapes_root"
    assert (err.file, err.record) == (tiny_chat.path, "[3]")
    assert err.field == ("images" if which == "current" else "images[0]")


def test_absolute_image_path_is_refused(tmp_path, tiny_chat):
    rewrite(tiny_chat.path, lambda recs: recs[0].update(images=["/etc/passwd"]))
    err = refused(tmp_path, chat_spec(tiny_chat))
    assert err.problem == "path_escapes_root"


# -------------------------------------------------------------------------------- the output dir


def test_output_that_holds_a_dataset_is_refused_unless_overwrite(tmp_path, tiny_chat):
    out, first = build(tmp_path, chat_spec(tiny_chat))
    before = file_bytes(out / "manifest.json")
    with pytest.raises(fnav_data.DatasetExistsError, match="already holds a dataset") as e:
        build(tmp_path, chat_spec(tiny_chat))
    assert e.value.file == str(out)
    assert file_bytes(out / "manifest.json") == before  # the old dataset is untouched
    _, again = build(tmp_path, chat_spec(tiny_chat), overwrite=True)
    assert again["dataset_id"] == first["dataset_id"]
    assert fnav_data.verify(out)["problems"] == []


def test_failed_overwrite_on_bad_input_keeps_the_old_dataset(tmp_path, tiny_chat):
    out, _ = build(tmp_path, chat_spec(tiny_chat))
    rewrite(tiny_chat.path, lambda recs: recs[0]["conversations"][1].update(value="FLY"))
    with pytest.raises(fnav_data.InputError):
        build(tmp_path, chat_spec(tiny_chat), overwrite=True)
    assert fnav_data.verify(out)["problems"] == []


def test_directory_without_manifest_is_not_a_dataset(tmp_path):
    (tmp_path / "half" / "shards").mkdir(parents=True)
    with pytest.raises(fnav_data.NotADatasetError, match="no manifest.json"):
        fnav_data.open_dataset(tmp_path / "half")
    with pytest.raises(fnav_data.NotADatasetError):
        fnav_data.verify(tmp_path / "missing")


def test_bad_on_error_value_is_an_option_error(tmp_path, tiny_chat):
    with pytest.raises(fnav_data.OptionError, match="fail.*skip"):
        build(tmp_path, chat_spec(tiny_chat), on_error="ignore")


# ----------------------------------------------------------------------------- on_error="skip"


def test_skip_builds_the_good_episodes_and_lists_every_bad_one(tmp_path):
    v = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=4, size=SIZE, seed=1, episode_len=(3, 6))
    s = synthetic.write_streamvln(tmp_path / "s", n_videos=3, instructions_per_video=2, size=SIZE, seed=2,
                                  episode_len=(3, 6))
    c = synthetic.write_chat(tmp_path / "c", n_episodes=3, size=SIZE, seed=3, episode_len=(3, 6))
    # vlnce: episode 1 loses its frames, episode 2 has an empty instruction.
    shutil.rmtree(os.path.join(v.frames_root, "1"))
    rewrite_gz(v.episodes_path, lambda d: d["episodes"][1]["instruction"].update(instruction_text=""))
    # streamvln: video 0 has a bad action (both its episodes go), video 1 one empty instruction.
    rewrite(s.annotations_path, lambda ann: (ann[0]["actions"].__setitem__(1, 9),
                                             ann[1]["instructions"].__setitem__(0, " ")))
    # chat: episode 2's current frame is garbage, episode 3 repeats an id from the vlnce source.
    with open(os.path.join(c.images_root, "2", os.path.basename(c.frames["2"][0])), "wb") as f:
        f.write(b"garbage")
    out, manifest = build(tmp_path, vlnce_spec(v, name="r2r"), streamvln_spec(s, name="svln"),
                          chat_spec(c, name="chat"), on_error="skip")

    got = sorted((x["source"], x["episode"], x["problem"]) for x in manifest["skipped"])
    s0, s1 = s.ids[s.videos[0]], s.ids[s.videos[1]]
    assert got == sorted([
        ("r2r", "1", "missing_frame"),
        ("r2r", "2", "empty_instruction"),
        ("svln", "annotations[0]", "bad_action"),
        ("svln", f"{s1}_0", "empty_instruction"),
        ("chat", "2", "unreadable_image"),
        ("chat", "3", "duplicate_episode"),
    ])
    for x in manifest["skipped"]:
        assert x["reason"], x  # a readable reason naming the file
    c_ = manifest["counts"]
    assert c_["skipped"] == 6
    # vlnce 3 and 4; svln 1_1 and both of video 2; chat 1.
    assert c_["episodes"] == 2 + 3 + 1
    per_source = {x["name"]: (x["episodes"], x["skipped"]) for x in manifest["sources"]}
    assert per_source == {"r2r": (2, 2), "svln": (3, 2), "chat": (1, 2)}
    ds = fnav_data.open_dataset(out)
    ids = {e["episode_id"] for e in ds.episodes()}
    assert ids == {"3", "4", f"{s1}_1", f"{s.ids[s.videos[2]]}_0", f"{s.ids[s.videos[2]]}_1", "1"}
    assert f"{s0}_0" not in ids
    assert len(ds) == sum(e["num_samples"] for e in ds.episodes())
    assert fnav_data.verify(out)["problems"] == []
    # inspect lists the same skipped episodes.
    assert fnav_data.inspect(out)["skipped"] == manifest["skipped"]


def test_skip_with_nothing_left_is_an_option_error_and_leaves_no_manifest(tmp_path, tiny_chat):
    rewrite(tiny_chat.path, lambda recs: [r["conversations"][1].update(value="NOPE") for r in recs])
    with pytest.raises(fnav_data.OptionError, match="no episodes left"):
        build(tmp_path, chat_spec(tiny_chat), on_error="skip")
    assert no_manifest(tmp_path / "ds")


def test_skip_does_not_hide_file_level_errors(tmp_path, tiny_vlnce):
    data = file_bytes(tiny_vlnce.gt_path)
    with open(tiny_vlnce.gt_path, "wb") as f:
        f.write(data[:10])
    err = refused(tmp_path, vlnce_spec(tiny_vlnce), on_error="skip")
    assert err.problem == "gzip"


# ----------------------------------------------------------------------------- numbers out of range
#: A placeholder written by json.dump and replaced by a number no float holds (Python's json reads
#: `1e400` as infinity; serde_json refuses it), so the file is valid JSON syntax throughout.
_PLACEHOLDER = 987654.125


def _out_of_range(text: str) -> str:
    assert repr(_PLACEHOLDER) in text
    return text.replace(repr(_PLACEHOLDER), "1e400")


def test_an_episode_field_out_of_range_is_an_input_error_not_a_panic(tmp_path, tiny_vlnce):
    rewrite_gz(tiny_vlnce.episodes_path, lambda d: d["episodes"][1].update(extra=_PLACEHOLDER))
    with gzip.open(tiny_vlnce.episodes_path, "rt", encoding="utf-8") as f:
        text = f.read()
    with gzip.open(tiny_vlnce.episodes_path, "wt", encoding="utf-8") as f:
        f.write(_out_of_range(text))
    err = refused(tmp_path, vlnce_spec(tiny_vlnce))
    assert err.problem == "json" and (err.record, err.field) == ("episodes[1]", "extra")
    assert err.file.endswith(os.path.basename(tiny_vlnce.episodes_path))
    _, manifest = build(tmp_path, vlnce_spec(tiny_vlnce), out=tmp_path / "skipping", on_error="skip")
    assert [(x["episode"], x["problem"]) for x in manifest["skipped"]] == [("episodes[1]", "json")]
    assert manifest["counts"]["episodes"] == 2


def test_annotation_and_chat_values_out_of_range_name_their_field(tmp_path, tiny_streamvln, tiny_chat):
    rewrite(tiny_streamvln.annotations_path, lambda ann: ann[0].update(extra={"scale": [1, _PLACEHOLDER]}))
    path = tiny_streamvln.annotations_path
    with open(path, encoding="utf-8") as f:
        text = f.read()
    with open(path, "w", encoding="utf-8") as f:
        f.write(_out_of_range(text))
    err = refused(tmp_path / "s", streamvln_spec(tiny_streamvln))
    assert (err.problem, err.record, err.field) == ("json", "annotations[0]", "extra.scale[1]")

    records = read_json(tiny_chat.path)
    records[2]["weight"] = _PLACEHOLDER
    with open(tiny_chat.path, "w", encoding="utf-8") as f:
        f.write(_out_of_range(json.dumps(records)))
    err = refused(tmp_path / "c", chat_spec(tiny_chat))
    assert (err.problem, err.record, err.field) == ("json", "[2]", "weight")
    # The record's id is still read, so its whole episode goes (a bad record spoils its episode).
    _, manifest = build(tmp_path / "c", chat_spec(tiny_chat), out=tmp_path / "c" / "skipping", on_error="skip")
    assert [x["problem"] for x in manifest["skipped"]] == ["json"]
    assert manifest["skipped"][0]["episode"] == records[2]["id"].split("/")[0]
