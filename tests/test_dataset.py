"""`open_dataset`: O(1) samples with the released history rule, labels, links, frame bytes,
episodes and the sample/episode tables."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

import fnav_data
from fnav_data import _core, synthetic
from fnav_helpers import SIZE, build, file_bytes, vlnce_spec


def vlnce_episodes(ds):
    return [e for e in ds.episodes() if e["source"] == "r2r"]


def test_len_and_counts_match_the_manifest(sample, sample_ds):
    c = sample.manifest["counts"]
    assert len(sample_ds) == c["samples"]
    assert sample_ds.num_episodes == c["episodes"]
    assert sample_ds.num_frames == c["frames"]
    assert "samples" in repr(sample_ds)


def test_sample_has_chat_record_labels_and_frames(sample_ds):
    s = sample_ds[3]
    for key in ("id", "images", "conversations", "action", "label", "prev_action", "frame_ids",
                "next_frame_id", "frames", "episode", "step", "episode_id"):
        assert key in s, key
    assert s["label"] == _core.ACTION_NAMES[s["action"]] == s["conversations"][1]["value"]
    assert len(s["frames"]) == len(s["frame_ids"]) == len(s["images"])
    assert all(isinstance(f, bytes) and f[:3] == b"\xff\xd8\xff" for f in s["frames"])
    assert sample_ds[-1]["index"] == len(sample_ds) - 1
    assert "frames" not in sample_ds.sample(0, frames=False)


def test_out_of_range_sample_is_an_index_error(sample_ds):
    with pytest.raises(IndexError):
        sample_ds[len(sample_ds)]
    with pytest.raises(IndexError):
        sample_ds.episode(sample_ds.num_episodes)


def test_history_follows_the_released_rule(sample_ds):
    long_steps = 0
    for e in sample_ds.episodes():
        if e["source"] == "chat":
            continue  # chat histories are the records' own images (checked in test_export)
        for t in range(e["num_samples"]):
            s = sample_ds.sample(e["first_sample"] + t, frames=False)
            if t <= 8:
                want = list(range(t + 1))
            else:
                want = [int(v) for v in np.floor(np.linspace(0, t, 9))]
                long_steps += 1
            assert s["frame_ids"] == [e["first_frame"] + k for k in want], (e["episode_id"], t)
            assert s["frame_ids"][-1] == e["first_frame"] + t  # the current frame last
            assert s["conversations"][0]["value"].startswith("<image>\n" * len(want))
    assert long_steps > 0, "the fixture must have steps past the 8-frame history"


def test_max_history_option_changes_the_history(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=1, size=SIZE, seed=4, episode_len=(12, 12))
    out, manifest = build(tmp_path, vlnce_spec(fx), max_history=3)
    assert manifest["options"]["max_history"] == 3
    ds = fnav_data.open_dataset(out)
    assert ds[11]["frame_ids"] == synthetic.history_indices(11, 3) == [0, 3, 7, 11]
    assert ds[2]["frame_ids"] == [0, 1, 2]


def test_prev_action_is_minus_one_at_the_start_then_the_last_action(sample_ds):
    for e in sample_ds.episodes():
        for t in range(e["num_samples"]):
            s = sample_ds.sample(e["first_sample"] + t, frames=False)
            assert s["action"] == e["actions"][t]
            assert s["prev_action"] == (-1 if t == 0 else e["actions"][t - 1])
            assert s["episode_id"] == e["episode_id"] and s["step"] == t


def test_next_frame_is_the_following_frame_and_the_current_one_for_the_final_stop(sample_ds):
    for e in sample_ds.episodes():
        n, first = e["num_samples"], e["first_frame"]
        for t in range(n):
            s = sample_ds.sample(e["first_sample"] + t, frames=False)
            assert s["next_frame_id"] == (first + t + 1 if t + 1 < n else first + t)
        assert e["actions"][-1] == _core.STOP


def test_frame_bytes_equal_the_source_files(sample, sample_ds):
    for e in vlnce_episodes(sample_ds):
        paths = sample.vlnce.frames[int(e["episode_id"])]
        for t in range(e["num_samples"]):
            s = sample_ds[e["first_sample"] + t]
            want = [synthetic.history_indices(t)[k] for k in range(len(s["frames"]))]
            assert s["frames"] == [file_bytes(paths[k]) for k in want]
            assert s["images"][-1] == f"{e['episode_id']}/{Path(paths[t]).name}"
            assert s["id"] == f"{e['episode_id']}/{Path(paths[t]).name}"
        assert sample_ds.frame(e["first_frame"]) == file_bytes(paths[0])


def test_vlnce_prompt_carries_the_instruction(sample, sample_ds):
    e = vlnce_episodes(sample_ds)[0]
    human = sample_ds[e["first_sample"]]["conversations"][0]["value"]
    assert sample.vlnce.instructions[int(e["episode_id"])].strip() in human
    assert human == "<image>\n" + fnav_data.DEFAULT_PROMPT.replace("{instruction}", e["instruction"])


def test_episodes_iterate_in_dataset_order_with_their_sources(sample, sample_ds):
    eps = list(sample_ds.episodes())
    assert len(eps) == sample_ds.num_episodes
    assert [e["index"] for e in eps] == list(range(len(eps)))
    assert [e["source"] for e in eps] == ["r2r"] * 4 + ["svln"] * 6 + ["chat"] * 3
    assert [e["source_index"] for e in eps] == [0] * 4 + [1] * 6 + [2] * 3
    assert sum(e["num_samples"] for e in eps) == len(sample_ds)
    starts = [e["first_sample"] for e in eps]
    assert starts == sorted(starts) and starts[0] == 0


def test_sample_table_is_a_pyarrow_table_with_one_row_per_sample(sample_ds):
    t = sample_ds.sample_table()
    assert isinstance(t, pa.Table)
    assert t.num_rows == len(sample_ds)
    assert len(set(t.column_names)) == len(t.column_names)
    for name in ("episode", "step", "action", "prev_action", "next_frame_id", "shard"):
        assert name in t.column_names
    actions = t.column("action").to_pylist()
    assert actions == [sample_ds.sample(i, frames=False)["action"] for i in range(len(sample_ds))]
    assert t.column("prev_action").to_pylist().count(-1) == sample_ds.num_episodes


def test_episode_table_has_one_row_per_episode_with_ids_and_sources(sample_ds):
    t = sample_ds.episode_table()
    assert isinstance(t, pa.Table)
    assert t.num_rows == sample_ds.num_episodes
    # Unique names, so pandas, polars or DuckDB can query it.
    assert len(set(t.column_names)) == len(t.column_names), t.column_names
    eps = list(sample_ds.episodes())
    assert t.column("episode_id").to_pylist() == [e["episode_id"] for e in eps]
    assert t.column("source").to_pylist() == [e["source"] for e in eps]
    assert t.column("source_index").to_pylist() == [e["source_index"] for e in eps]
    assert t.column("num_samples").to_pylist() == [e["num_samples"] for e in eps]
    assert t.column("instruction").to_pylist() == [e["instruction"] for e in eps]


def test_open_dataset_refuses_a_directory_that_is_not_a_dataset(tmp_path):
    with pytest.raises(fnav_data.NotADatasetError):
        fnav_data.open_dataset(tmp_path)


def test_dataset_with_a_truncated_index_is_refused_naming_the_file(tmp_path, tiny_vlnce):
    out, _ = build(tmp_path, vlnce_spec(tiny_vlnce))
    index_file = out / "index" / "samples.bin"
    index_file.write_bytes(index_file.read_bytes()[:-4])
    with pytest.raises(fnav_data.CorruptDatasetError, match="samples.bin"):
        fnav_data.open_dataset(out)
