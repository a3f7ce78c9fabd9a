"""InternData-N1 VLN-CE (LeRobot v2.1 scene roots) as a source: it builds, inspects and loads like
any other; the camera setting is chosen by an option; look-down episodes are left out by the
documented rule and counted; bad tables and frames are named."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import fnav_data
from fnav_data import cli, conventions
from fnav_data.testing.lerobot import LEROBOT_CAMERAS, write_lerobot
from fnav_helpers import SIZE, build, needs_qwen_tokenizer, qwen_tokenizer_json

TOKENIZER = qwen_tokenizer_json()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("interndata") / "vln_ce/traj_data/r2r"
    return write_lerobot(root, n_scenes=2, episodes_per_scene=3, instructions_per_episode=2, size=SIZE,
                         seed=4, episode_len=(4, 9), look_down_episodes=(4,))


def lerobot_spec(fx, **options) -> str:
    return conventions.source_spec("lerobot", fx.root, **options)


def test_scene_roots_build_into_one_episode_per_instruction_over_frames_stored_once(tmp_path, scenes):
    out, m = build(tmp_path, lerobot_spec(scenes))
    kept = [k for k in scenes.actions if k not in scenes.look_down]
    assert m["counts"]["episodes"] == 2 * len(kept)
    assert m["counts"]["trajectories"] == len(kept)
    assert m["counts"]["frames"] == sum(len(scenes.actions[k]) for k in kept)
    assert m["counts"]["samples"] == 2 * m["counts"]["frames"]
    (source,) = m["sources"]
    assert source["kind"] == "lerobot" and source["filtered"] == 2  # the look-down episode's two instructions
    ds = fnav_data.open_dataset(out)
    by_id = {e["episode_id"]: e for e in ds.episodes()}
    for scene, index in kept:
        for k, text in enumerate(scenes.instructions[(scene, index)]):
            e = by_id[f"{scene}/{index}_{k}"]
            assert e["instruction"] == text and e["trajectory_id"] == f"{scene}/{index}"
            assert e["actions"] == scenes.actions[(scene, index)]
            assert e["extra"]["camera"] == LEROBOT_CAMERAS[0]
            frames = [ds.frame(e["first_frame"] + f) for f in range(e["num_frames"])]
            assert frames == [Path(p).read_bytes() for p in scenes.frames[(scene, index, "125cm_0deg")]]
    assert fnav_data.verify(out)["problems"] == []
    report = fnav_data.inspect(out)
    assert report["counts"]["episodes"] == m["counts"]["episodes"]


def test_the_camera_option_picks_the_frames_and_an_absent_camera_is_named(tmp_path, scenes):
    out, _ = build(tmp_path, lerobot_spec(scenes, camera="60cm_30deg"))
    ds = fnav_data.open_dataset(out)
    e = next(iter(ds.episodes()))
    scene, index = e["episode_id"].split("/")[0], int(e["episode_id"].split("/")[1].split("_")[0])
    assert ds.frame(e["first_frame"]) == Path(scenes.frames[(scene, index, "60cm_30deg")][0]).read_bytes()
    with pytest.raises(fnav_data.InputError, match=r"camera `125cm_45deg`.*125cm_0deg, 60cm_30deg") as err:
        build(tmp_path, lerobot_spec(scenes, camera="125cm_45deg"), out=tmp_path / "none")
    assert err.value.problem == "missing_frame"


def test_one_scene_root_is_a_source_too(tmp_path, scenes):
    scene = scenes.scenes[0]
    _, m = build(tmp_path, conventions.source_spec("lerobot", Path(scenes.root) / scene))
    assert m["counts"]["trajectories"] == 3 - sum(1 for s, _ in scenes.look_down if s == scene)


@pytest.fixture
def one_scene(tmp_path):
    fx = write_lerobot(tmp_path / "src", n_scenes=1, episodes_per_scene=2, instructions_per_episode=1,
                       size=SIZE, seed=5, episode_len=(4, 6))
    return fx, Path(fx.root) / fx.scenes[0]


def rewrite_actions(table_path: Path, actions=None, drop=False) -> None:
    table = pq.read_table(table_path)
    if drop:
        table = table.drop(["action"])
    else:
        column = pa.array([[a] for a in actions], type=pa.list_(pa.int32(), 1))
        at = table.schema.get_field_index("action")
        table = table.set_column(at, "action", column) if at >= 0 else table.append_column("action", column)
    pq.write_table(table, table_path)


def test_bad_tables_and_frames_are_named_and_can_be_skipped(tmp_path, one_scene):
    fx, scene = one_scene
    table = scene / "data/chunk-000/episode_000001.parquet"
    raw = fx.raw_actions[(fx.scenes[0], 1)]
    rewrite_actions(table, raw[:2] + [7] + raw[3:])
    with pytest.raises(fnav_data.InputError) as err:
        build(tmp_path, lerobot_spec(fx), out=tmp_path / "a")
    assert (err.value.problem, err.value.file, err.value.field) == ("bad_action", str(table), "action[2]")
    _, m = build(tmp_path, lerobot_spec(fx), out=tmp_path / "b", on_error="skip")
    assert [(s["episode"], s["problem"]) for s in m["skipped"]] == [(f"{fx.scenes[0]}/1", "bad_action")]
    rewrite_actions(table, drop=True)
    with pytest.raises(fnav_data.InputError, match="no `action` column") as err:
        build(tmp_path, lerobot_spec(fx), out=tmp_path / "c")
    assert (err.value.problem, err.value.file) == ("bad_table", str(table))
    rewrite_actions(table, raw)
    Path(fx.frames[(fx.scenes[0], 1, "125cm_0deg")][-1]).unlink()
    with pytest.raises(fnav_data.InputError, match="frames") as err:
        build(tmp_path, lerobot_spec(fx), out=tmp_path / "d")
    assert err.value.problem == "frame_count_mismatch"


def _set_info(scene: Path, **changes) -> None:
    info = json.loads((scene / "meta/info.json").read_text())
    (scene / "meta/info.json").write_text(json.dumps(info | changes))


def _refused(tmp_path, fx, name: str) -> fnav_data.InputError:
    with pytest.raises(fnav_data.InputError) as caught:
        build(tmp_path, lerobot_spec(fx), out=tmp_path / name)
    return caught.value


def test_a_path_template_that_is_too_wide_or_leaves_the_root_is_refused(tmp_path, one_scene):
    fx, scene = one_scene
    _set_info(scene, data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:0100000000d}.parquet")
    err = _refused(tmp_path, fx, "wide")  # was a panic
    assert (err.problem, err.field) == ("bad_source_spec", "data_path") and "at most 32" in str(err)
    outside = tmp_path / "outside"
    outside.mkdir()
    for template in ("../../outside/episode_{episode_index:06d}.parquet",
                     str(outside / "episode_{episode_index:06d}.parquet")):
        _set_info(scene, data_path=template)
        err = _refused(tmp_path, fx, "escape")
        assert (err.problem, err.field) == ("path_escapes_root", "data_path"), str(err)


def test_frames_must_be_numbered_once_each_from_zero(tmp_path, one_scene):
    fx, scene = one_scene
    frames = [Path(p) for p in fx.frames[(fx.scenes[0], 1, "125cm_0deg")]]
    renamed = frames[2].with_name("episode_000001_99.jpg")
    frames[2].rename(renamed)
    err = _refused(tmp_path, fx, "gap")  # was a silent reorder that dropped a frame
    assert err.problem == "missing_frame" and "no frame 2: the next is episode_000001_3.jpg" in str(err), str(err)
    renamed.rename(frames[2])
    (frames[1].with_name("episode_000001_01.jpg")).write_bytes(frames[1].read_bytes())
    err = _refused(tmp_path, fx, "twice")  # was a duplicated frame
    assert err.problem == "missing_frame" and "is frame 1 again" in str(err), str(err)


def test_non_regular_files_and_links_out_of_the_root_are_refused(tmp_path, one_scene):
    fx, scene = one_scene
    frames = [Path(p) for p in fx.frames[(fx.scenes[0], 1, "125cm_0deg")]]
    outside = tmp_path / "elsewhere.jpg"
    outside.write_bytes(frames[0].read_bytes())
    kept = frames[0].read_bytes()
    frames[0].unlink()
    frames[0].symlink_to(outside)
    err = _refused(tmp_path, fx, "link")
    assert err.problem == "path_escapes_root" and "outside its source root" in str(err), str(err)
    frames[0].unlink()
    frames[0].write_bytes(kept)
    table = scene / "data/chunk-000/episode_000001.parquet"
    rows = table.read_bytes()
    table.unlink()
    os.mkfifo(table)  # opening it would block the build for ever
    err = _refused(tmp_path, fx, "fifo")
    assert err.problem == "missing_file" and "not a regular file" in str(err) and err.file == str(table)
    table.unlink()
    table.write_bytes(rows)
    frames[3].unlink()
    os.mkfifo(frames[3])
    err = _refused(tmp_path, fx, "fifo-frame")
    assert "not a regular file" in str(err) and str(frames[3]) in str(err)


@pytest.mark.parametrize("length", [-5, "x", 2.5])
def test_a_malformed_length_is_an_error(tmp_path, one_scene, length):
    fx, scene = one_scene
    path = scene / "meta/episodes.jsonl"
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    lines[1]["length"] = length
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    err = _refused(tmp_path, fx, "length")
    assert (err.problem, err.field) == ("wrong_type", "length") and err.file == str(path), str(err)


@pytest.mark.parametrize("size", [(0, 0), (20_000, 20_000)])
def test_a_frame_whose_header_claims_no_or_too_many_pixels_is_refused_at_build(tmp_path, one_scene, size):
    fx, scene = one_scene
    frame = Path(fx.frames[(fx.scenes[0], 0, "125cm_0deg")][1])
    data = bytearray(frame.read_bytes())
    sof = data.index(b"\xff\xc0")  # baseline frame header: length, precision, height, width
    data[sof + 5:sof + 9] = size[1].to_bytes(2, "big") + size[0].to_bytes(2, "big")
    frame.write_bytes(bytes(data))
    err = _refused(tmp_path, fx, "header")
    assert err.problem == "unreadable_image" and str(frame) in str(err), str(err)
    assert f"{size[0]}x{size[1]}" in str(err)


def test_a_v3_root_is_refused_with_what_the_reader_takes(tmp_path, one_scene):
    fx, scene = one_scene
    info = json.loads((scene / "meta/info.json").read_text())
    (scene / "meta/info.json").write_text(json.dumps(info | {"codebase_version": "v3.0"}))
    with pytest.raises(fnav_data.InputError, match="v3.0.*v2.1") as err:
        build(tmp_path, lerobot_spec(fx))
    assert err.value.field == "codebase_version"


@needs_qwen_tokenizer
def test_a_built_interndata_set_trains_through_the_loader(tmp_path, scenes, capsys):
    from fnav_data.loader import FutureNavDataset, make_dataloader

    out = tmp_path / "ds"
    assert cli.main(["build-shards", "--source", lerobot_spec(scenes), "--out", str(out), "-q"]) == 0
    assert "episodes" in capsys.readouterr().out
    data = FutureNavDataset(out, str(TOKENIZER), dtype="uint8")
    batch = next(iter(make_dataloader(data, batch_size=3, num_workers=0, seed=0)))
    assert len(batch["action_labels"]) == 3
