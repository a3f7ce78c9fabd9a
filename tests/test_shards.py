"""Interop: the official `mcap` Python package reads every shard (CRC checks on) and gets the
episodes, frames and chat samples out, matching the manifest and the original files."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest
from mcap.stream_reader import CRCValidationError
from mcap.reader import make_reader

import fnav_data
from fnav_helpers import SIZE, build, file_bytes, vlnce_spec
from fnav_data import _core, synthetic

TOPICS = {"episodes": "/fnav/episodes", "samples": "/fnav/samples", "frames": "/fnav/frames"}


def read_shard(path):
    """Every message of a shard as (topic, message encoding, sequence, data), CRCs checked."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        out = [(c.topic, c.message_encoding, m.sequence, m.data) for _, c, m in reader.iter_messages()]
        summary = reader.get_summary()
    return out, summary


@pytest.fixture(scope="module")
def shards(sample):
    return {s["file"]: read_shard(sample.out / "shards" / s["file"]) for s in sample.manifest["shards"]}


def test_every_shard_reads_with_crc_checks_and_counts_match_the_manifest(sample, shards):
    assert sample.manifest["counts"]["shards"] == len(shards) >= 1
    for record in sample.manifest["shards"]:
        messages, summary = shards[record["file"]]
        counts = Counter(topic for topic, *_ in messages)
        assert counts == {TOPICS["episodes"]: record["episodes"], TOPICS["samples"]: record["samples"],
                          TOPICS["frames"]: record["frames"]}
        assert summary.statistics.message_count == len(messages)
        assert len(summary.chunk_indexes) == record["chunks"]
    total = Counter()
    for messages, _ in shards.values():
        total.update(topic for topic, *_ in messages)
    c = sample.manifest["counts"]
    assert total == {TOPICS["episodes"]: c["episodes"], TOPICS["samples"]: c["samples"], TOPICS["frames"]: c["frames"]}


def test_samples_decode_as_released_chat_records(sample, shards):
    n = 0
    for messages, _ in shards.values():
        for topic, encoding, _seq, data in messages:
            if topic != TOPICS["samples"]:
                continue
            assert encoding == "json"
            rec = json.loads(data)
            assert list(rec)[:3] == ["id", "images", "conversations"]
            assert isinstance(rec["id"], str) and rec["images"] and all(isinstance(i, str) for i in rec["images"])
            human, gpt = rec["conversations"]
            assert human["from"] == "human" and gpt["from"] == "gpt"
            assert human["value"].count("<image>") == len(rec["images"])
            assert gpt["value"] in _core.ACTION_NAMES
            assert _core.ACTION_NAMES.index(gpt["value"]) == rec["action"]
            assert len(rec["history"]) == len(rec["images"]) and rec["history"][-1] == rec["step"]
            n += 1
    assert n == sample.manifest["counts"]["samples"]


def test_chat_samples_in_shards_are_the_input_records(sample, shards):
    given = {r["id"]: r for r in sample.chat.records}
    found = {}
    for messages, _ in shards.values():
        for topic, _, _, data in messages:
            rec = json.loads(data) if topic == TOPICS["samples"] else None
            if rec and rec["id"] in given:
                found[rec["id"]] = {k: rec[k] for k in ("id", "images", "conversations")}
    assert found == given


def trajectories(messages):
    """An MCAP-only reader's view of a shard: per trajectory, its frames (in sequence order) and
    the episode and sample records after them, as written."""
    out = []
    for topic, encoding, seq, data in messages:
        if topic == TOPICS["frames"]:
            assert encoding == "fnav.encoded-image"
            if not out or out[-1]["episodes"]:
                out.append({"frames": [], "episodes": [], "samples": []})
            assert seq == len(out[-1]["frames"])  # sequence = the frame's index in its trajectory
            out[-1]["frames"].append(data)
        elif topic == TOPICS["episodes"]:
            assert seq == len(out[-1]["episodes"])
            out[-1]["episodes"].append(json.loads(data))
        else:
            rec = json.loads(data)
            assert seq == rec["step"]
            out[-1]["samples"].append(rec)
    return out


def test_frame_payloads_are_the_original_file_bytes(sample, shards):
    roots = {"r2r": Path(sample.vlnce.frames_root), "svln": Path(sample.streamvln.dataset_root),
             "chat": Path(sample.chat.path).parent}
    n_frames = 0
    for messages, _ in shards.values():
        for t in trajectories(messages):
            n_frames += len(t["frames"])
            for e in t["episodes"]:
                assert len(e["frames"]) == len(t["frames"])
                for k, name in enumerate(e["frames"]):
                    assert t["frames"][k] == file_bytes(roots[e["source"]] / name), (e["episode_id"], name)
    assert n_frames == sample.manifest["counts"]["frames"]


def test_sample_records_name_their_frames_within_the_episode(sample, shards):
    """The index's dataset-wide frame ids are the episode's first frame plus the record's
    trajectory-relative history (what lets merge link shards unchanged)."""
    ds = fnav_data.open_dataset(sample.out)
    by_id = {e["episode_id"]: e for e in ds.episodes()}
    checked = 0
    for messages, _ in shards.values():
        for t in trajectories(messages):
            for rec in t["samples"]:
                e = by_id[rec["episode_id"]]
                indexed = ds.sample(e["first_sample"] + rec["step"], record=False)
                assert indexed["frame_ids"] == [e["first_frame"] + k for k in rec["history"]]
                want_next = None if rec["next_frame"] is None else e["first_frame"] + rec["next_frame"]
                assert indexed["next_frame_id"] == want_next
                checked += 1
    assert checked == len(ds)


def test_frames_sit_verbatim_in_the_file_so_one_frame_reads_without_decompression(sample):
    shard = file_bytes(sample.out / "shards" / sample.manifest["shards"][0]["file"])
    for paths in list(sample.vlnce.frames.values())[:2]:
        for p in paths:
            assert file_bytes(p) in shard


def test_episode_records_name_their_samples(sample, shards):
    for messages, _ in shards.values():
        for t in trajectories(messages):
            samples = {(r["episode_id"], r["step"]): r for r in t["samples"]}
            # Whole episodes per shard: all of its samples follow it in this shard.
            for e in t["episodes"]:
                for step in range(e["num_samples"]):
                    assert (e["episode_id"], step) in samples
            assert len(samples) == sum(e["num_samples"] for e in t["episodes"])


def test_small_shard_size_writes_several_shards_of_whole_episodes(tmp_path):
    fx = synthetic.write_vlnce(tmp_path / "r2r", n_episodes=6, size=SIZE, seed=7, episode_len=(4, 8))
    out, manifest = build(tmp_path, vlnce_spec(fx), shard_bytes=8_000)
    assert manifest["counts"]["shards"] >= 3
    assert sum(s["episodes"] for s in manifest["shards"]) == 6
    ds = fnav_data.open_dataset(out)
    seen = set()
    for record in manifest["shards"]:
        messages, _ = read_shard(out / "shards" / record["file"])
        ep_ids = {json.loads(d)["episode_id"] for t, _, _, d in messages if t == TOPICS["episodes"]}
        sample_eps = {json.loads(d)["episode_id"] for t, _, _, d in messages if t == TOPICS["samples"]}
        assert ep_ids == sample_eps
        assert not ep_ids & seen  # no episode is split over two shards
        seen |= ep_ids
    assert seen == {str(i) for i in fx.episode_ids}
    for e in ds.episodes():
        assert ds.sample(e["first_sample"])["shard"] == e["shard"]


def test_no_temporary_files_are_left(sample):
    leftovers = [p for p in sample.out.rglob("*") if p.name.endswith(".tmp")]
    assert leftovers == []
    assert sorted(os.listdir(sample.out)) == ["index", "manifest.json", "shards"]


def test_official_reader_detects_a_corrupted_chunk(tmp_path, tiny_vlnce):
    out, manifest = build(tmp_path, vlnce_spec(tiny_vlnce))
    path = out / "shards" / manifest["shards"][0]["file"]
    data = bytearray(file_bytes(path))
    frame = file_bytes(tiny_vlnce.frames[tiny_vlnce.episode_ids[0]][0])
    at = bytes(data).index(frame) + len(frame) // 2
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CRCValidationError):
        read_shard(path)
