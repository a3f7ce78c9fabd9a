"""chat → shards → export reproduces the input records, whatever the id style, file format and
record order; the export is what the released FutureNav/JanusVLN loader reads."""

from __future__ import annotations


import pytest

import fnav_data
from fnav_data import synthetic
from fnav_helpers import SIZE, build, chat_spec, read_json, vlnce_spec


def export(out, path):
    n = fnav_data.export_futurenav_json(out, path)
    records = read_json(path)
    assert n == len(records)
    return records


@pytest.mark.parametrize("jsonl", [False, True], ids=["json", "jsonl"])
@pytest.mark.parametrize("id_style", ["steps", "numbered"])
def test_export_reproduces_the_chat_records(tmp_path, id_style, jsonl):
    fx = synthetic.write_chat(tmp_path / "c", n_episodes=3, jsonl=jsonl, id_style=id_style, size=SIZE, seed=9,
                              episode_len=(4, 14))
    out, _ = build(tmp_path, chat_spec(fx))
    assert export(out, tmp_path / "export.json") == fx.records  # same records, same order
    if id_style == "numbered":
        assert any(r["id"].endswith("/005.jpg") for r in fx.records)


@pytest.mark.parametrize("id_style", ["steps", "numbered"])
def test_shuffled_records_regroup_into_their_episodes(tmp_path, id_style):
    fx = synthetic.write_chat(tmp_path / "c", n_episodes=4, id_style=id_style, shuffle=True, size=SIZE, seed=11,
                              episode_len=(4, 14))
    out, _ = build(tmp_path, chat_spec(fx))
    records = export(out, tmp_path / "export.json")
    assert sorted(records, key=lambda r: r["id"]) == sorted(fx.records, key=lambda r: r["id"])
    # Grouped: each episode's records are consecutive and in step order.
    episodes = [r["id"].rsplit("/", 1)[0] for r in records]
    groups = [e for i, e in enumerate(episodes) if i == 0 or episodes[i - 1] != e]
    assert sorted(groups) == sorted(fx.episodes) and len(groups) == len(fx.episodes)
    for name in fx.episodes:
        ids = [r["id"] for r in records if r["id"].startswith(name + "/")]
        assert [i.rsplit("/", 1)[1] for i in ids] == [f.rsplit("/", 1)[1] for f in fx.frames[name]]


def test_export_rebuilds_into_the_same_samples(tmp_path):
    fx = synthetic.write_chat(tmp_path / "c", n_episodes=3, id_style="numbered", size=SIZE, seed=12,
                              episode_len=(4, 12))
    out, first = build(tmp_path, chat_spec(fx))
    exported = tmp_path / "c" / "exported.json"  # beside the images, so the paths resolve
    export(out, exported)
    again, second = build(tmp_path, f"chat:{exported}", out=tmp_path / "again")
    a, b = fnav_data.open_dataset(out), fnav_data.open_dataset(again)
    assert len(a) == len(b)
    for i in range(len(a)):
        sa, sb = a[i], b[i]
        for key in ("id", "images", "conversations", "frame_ids", "next_frame_id", "action", "prev_action", "frames"):
            assert sa[key] == sb[key], (i, key)


def test_export_of_vlnce_uses_the_released_fields_and_frame_paths(tmp_path, tiny_vlnce):
    out, manifest = build(tmp_path, vlnce_spec(tiny_vlnce))
    records = export(out, tmp_path / "r2r.json")
    assert len(records) == manifest["counts"]["samples"]
    for r in records:
        assert list(r) == ["id", "images", "conversations"]
        assert [t["from"] for t in r["conversations"]] == ["human", "gpt"]
        assert r["conversations"][0]["value"].count("<image>") == len(r["images"])
        episode = r["id"].split("/")[0]
        assert all(img.startswith(episode + "/step_") for img in r["images"])
        assert r["images"][-1] == r["id"]
    stops = [r for r in records if r["conversations"][1]["value"] == "STOP"]
    assert len(stops) == len(tiny_vlnce.episode_ids)


def test_export_leaves_no_temporary_file(tmp_path, tiny_chat):
    out, _ = build(tmp_path, chat_spec(tiny_chat))
    target = tmp_path / "exp" / "train.json"
    target.parent.mkdir()
    export(out, target)
    assert sorted(p.name for p in target.parent.iterdir()) == ["train.json"]
