"""ROS 2 recordings (MCAP bags written with the official packages) as training episodes: the
discretised actions, the frame each step gets, the compressions and camera message types, and
every kind of bad recording with the error that names it."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

import fnav_data
from fnav_data.cli import main
from fnav_helpers import build
from ros2_bags import SQUARE_ACTIONS, Drive, frame_index, write_bag


def source(path, **options) -> str:
    return ",".join([f"ros2:{path}", *(f"{k}={v}" for k, v in options.items())])


def refused(tmp_path, spec, **opts) -> fnav_data.InputError:
    with pytest.raises(fnav_data.InputError) as caught:
        build(tmp_path, spec, **opts)
    return caught.value


def frame_ids(episode) -> range:
    return range(episode["first_frame"], episode["first_frame"] + episode["num_frames"])


def decoded(ds, frame_id) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(ds.frame(frame_id))).convert("RGB"))


def test_a_recording_becomes_an_episode_that_inspect_and_the_loader_read(tmp_path, capsys):
    bag = tmp_path / "walk_01.mcap"
    write_bag(bag)
    out, manifest = build(tmp_path, source(bag))
    ds = fnav_data.open_dataset(out)
    assert (ds.num_episodes, len(ds)) == (1, len(SQUARE_ACTIONS))
    episode = ds.episode(0)
    assert episode["episode_id"] == "walk_01"
    assert episode["instruction"] == "walk ahead, turn left, then right"
    assert episode["actions"] == SQUARE_ACTIONS
    report = episode["extra"]["ros2"]
    assert report["camera_topic"] == "/camera/color/image_raw/compressed" and report["pose_topic"] == "/odom"
    assert report["deviation_max_m"] < 1e-9  # the route runs along the discrete steps
    assert report["reordered_messages"] == 0
    assert manifest["sources"][0]["kind"] == "ros2"

    assert main(["inspect", str(out)]) == 0
    text = capsys.readouterr().out
    assert "episodes 1  samples 13  frames 13" in text
    assert "ros2" in text and "TURN_LEFT             3" in text and "TURN_RIGHT            2" in text

    torch = pytest.importorskip("torch")
    from fnav_data.loader import FutureNavDataset
    from fnav_helpers import NO_QWEN_TOKENIZER, qwen_tokenizer_json

    tokenizer = qwen_tokenizer_json()
    if tokenizer is None:
        pytest.skip(NO_QWEN_TOKENIZER)
    batch = FutureNavDataset(out, str(tokenizer), vggt_width=56).__getitems__([0, 4, len(ds) - 1])
    assert batch["action_labels"].tolist() == [SQUARE_ACTIONS[0], SQUARE_ACTIONS[4], 0]
    assert batch["pixel_values"].dtype == torch.float32 and batch["pixel_values"].shape[0] > 0


def test_each_step_gets_the_frame_nearest_the_moment_the_robot_was_there(tmp_path):
    bag = tmp_path / "walk.mcap"
    drive = write_bag(bag, camera="compressed", image_format="png")  # lossless: colours name frames
    out, _ = build(tmp_path, source(bag))
    ds = fnav_data.open_dataset(out)
    episode = ds.episode(0)
    chosen = [drive.frame_times()[frame_index(decoded(ds, f))] for f in frame_ids(episode)]
    # When the robot is exactly at each discrete state, along the route (0.5 m/s, 45°/s).
    at = [0.0, 0.5, 1.0, 1.5, 2.0, 2 + 1 / 3, 2 + 2 / 3, 3.0, 3.5, 4.0, 4 + 1 / 3, 4 + 2 / 3, 5.0 + 1 / 6]
    assert len(chosen) == len(at)
    for k, (got, want) in enumerate(zip(chosen, at)):
        # Poses at 20 Hz, frames at 10 Hz: the nearest frame to the nearest pose.
        assert abs(got - want) <= 0.05 + 0.025 + 1e-9, (k, got, want)


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_lz4_and_uncompressed_chunks_give_the_same_episode_as_zstd(tmp_path, compression):
    write_bag(tmp_path / "zstd.mcap", compression="zstd")
    write_bag(tmp_path / "other.mcap", compression=compression)
    a = fnav_data.open_dataset(build(tmp_path, source(tmp_path / "zstd.mcap"), out=tmp_path / "a")[0])
    b = fnav_data.open_dataset(build(tmp_path, source(tmp_path / "other.mcap"), out=tmp_path / "b")[0])
    assert a.episode(0)["actions"] == b.episode(0)["actions"]
    assert [a.frame(i) for i in range(a.num_frames)] == [b.frame(i) for i in range(b.num_frames)]


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_raw_images_are_stored_as_jpeg_with_their_colours(tmp_path, encoding):
    bag = tmp_path / "raw.mcap"
    drive = write_bag(bag, camera=encoding, drive=Drive(size=(48, 32)))
    out, _ = build(tmp_path, source(bag))
    ds = fnav_data.open_dataset(out)
    assert ds.frame(0)[:2] == b"\xff\xd8"
    episode = ds.episode(0)
    assert episode["actions"] == SQUARE_ACTIONS and episode["frames"][0].endswith(".jpg")
    first = decoded(ds, episode["first_frame"])
    assert first.shape == (32, 48, 3)
    # Frame 0's colour survives (bgr8 is turned the right way round); JPEG is near, not exact.
    assert frame_index(first) == 0 and drive.frame_times()[0] < 0.05


def test_a_raw_image_without_pixels_is_an_error_not_a_panic(tmp_path):
    bag = tmp_path / "empty.mcap"
    write_bag(bag, camera="rgb8", drive=Drive(size=(0, 0)))
    err = refused(tmp_path, source(bag))
    assert str(bag) in str(err) and "0×0 image holds no pixels" in str(err), str(err)


def test_isolated_dropped_frames_are_fine_and_reported(tmp_path):
    bag = tmp_path / "drops.mcap"
    drive = write_bag(bag, drop_frames={k for k in range(60) if k % 3 == 1})
    out, manifest = build(tmp_path, source(bag))
    report = fnav_data.open_dataset(out).episode(0)["extra"]["ros2"]
    assert fnav_data.open_dataset(out).episode(0)["actions"] == SQUARE_ACTIONS
    assert 0.05 < report["frame_lag_max_s"] <= 1 / drive.camera_hz + 1e-9
    assert manifest["counts"]["skipped"] == 0


def test_a_long_camera_gap_is_an_error_naming_the_file_and_the_step(tmp_path):
    bag = tmp_path / "blind.mcap"
    write_bag(bag, drop_frames=set(range(15, 32)))  # no frame from 1.42 s to 3.12 s
    err = refused(tmp_path, source(bag))
    assert err.problem == "time_gap"
    assert str(bag) in str(err) and "frames dropped" in str(err) and "max_frame_gap=0.5" in str(err)
    # With a looser bound it builds; under --on-error skip it is counted, not lost silently.
    build(tmp_path, source(bag, max_frame_gap=1.0), out=tmp_path / "loose")
    write_bag(tmp_path / "good.mcap")
    _, manifest = build(tmp_path, source(tmp_path / "good.mcap"), source(bag, name="blind"), out=tmp_path / "skip",
                        on_error="skip")
    assert manifest["counts"]["episodes"] == 1 and manifest["counts"]["skipped"] == 1
    assert manifest["skipped"][0]["episode"] == "blind" and manifest["skipped"][0]["problem"] == "time_gap"


def test_out_of_order_messages_give_the_same_episode_as_in_order(tmp_path):
    write_bag(tmp_path / "ordered.mcap")
    write_bag(tmp_path / "shuffled.mcap", shuffle=3)
    a = fnav_data.open_dataset(build(tmp_path, source(tmp_path / "ordered.mcap"), out=tmp_path / "a")[0])
    b = fnav_data.open_dataset(build(tmp_path, source(tmp_path / "shuffled.mcap"), out=tmp_path / "b")[0])
    assert b.episode(0)["actions"] == a.episode(0)["actions"] == SQUARE_ACTIONS
    assert [a.frame(i) for i in range(a.num_frames)] == [b.frame(i) for i in range(b.num_frames)]
    assert b.episode(0)["extra"]["ros2"]["reordered_messages"] > 10


def test_an_odometry_gap_is_an_error_not_a_split(tmp_path):
    bag = tmp_path / "gap.mcap"
    write_bag(bag, pose_gap=(1.2, 3.3))
    err = refused(tmp_path, source(bag))
    assert err.problem == "time_gap" and err.field == "/odom"
    assert str(bag) in str(err) and "from 1.200 s to 3.300 s" in str(err) and "not split" in str(err)
    # The bound is an option: a recording with slower odometry can allow longer gaps.
    out, _ = build(tmp_path, source(bag, max_pose_gap=3), out=tmp_path / "loose")
    assert fnav_data.open_dataset(out).num_episodes == 1


@pytest.mark.parametrize("glitch", ["10 km jump", "1e308", "nan"])
def test_an_odometry_glitch_is_an_error_not_thousands_of_steps(tmp_path, glitch):
    """A reset or a glitch in the pose would otherwise become ~40,000 MOVE_FORWARD steps (or an
    allocation without bound); the bound is per pose, so the discretiser's work is bounded too."""
    bag = tmp_path / "glitch.mcap"

    def edit(t, pose):
        x, y, yaw = pose
        if t < 1.0:
            return pose
        return {"10 km jump": (x + 10_000.0, y, yaw), "1e308": (1e308, y, yaw), "nan": (x, float("nan"), yaw)}[glitch]

    write_bag(bag, edit_pose=edit)
    err = refused(tmp_path, source(bag))
    expected = {"10 km jump": ("pose_jump", "max_pose_jump=2"), "1e308": ("pose_jump", "max_pose_jump=2"),
                "nan": ("bad_recording", "not a finite pose")}[glitch]
    assert (err.problem, str(bag) in str(err)) == (expected[0], True) and expected[1] in str(err), str(err)
    # Under --on-error skip it is counted and named, not built.
    write_bag(tmp_path / "good.mcap")
    _, manifest = build(tmp_path, source(tmp_path / "good.mcap"), source(bag, name="glitch"),
                        out=tmp_path / "skip", on_error="skip")
    assert manifest["counts"]["episodes"] == 1 and manifest["skipped"][0]["problem"] == expected[0]


def test_the_pose_jump_bound_is_an_option(tmp_path):
    bag = tmp_path / "hop.mcap"
    write_bag(bag, edit_pose=lambda t, pose: (pose[0] + 3.0, pose[1], pose[2]) if t >= 1.0 else pose)
    assert "jumps 3.0" in str(refused(tmp_path, source(bag)))
    out, _ = build(tmp_path, source(bag, max_pose_jump=5), out=tmp_path / "loose")
    assert fnav_data.open_dataset(out).episode(0)["actions"].count(1) > SQUARE_ACTIONS.count(1) + 10


def test_unset_header_stamps_are_an_error_that_points_to_log_times(tmp_path):
    bag = tmp_path / "unstamped.mcap"
    write_bag(bag, unset_stamps=True)
    err = refused(tmp_path, source(bag))
    assert err.problem == "time_gap" and "header stamp 0 ns" in str(err) and "time=log" in str(err)
    out, _ = build(tmp_path, source(bag, time="log"), out=tmp_path / "log-times")
    assert fnav_data.open_dataset(out).episode(0)["actions"] == SQUARE_ACTIONS


def _chunk_offsets(path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_a_corrupted_chunk_is_an_error_naming_the_file_and_the_chunk(tmp_path, compression):
    bag = tmp_path / "corrupt.mcap"
    write_bag(bag, compression=compression)
    chunks = _chunk_offsets(bag)
    start, length = chunks[3]
    data = bytearray(bag.read_bytes())
    data[start + length - 40] ^= 0xFF  # inside the chunk's records, past its header
    bag.write_bytes(bytes(data))
    err = refused(tmp_path, source(bag))
    assert err.problem == "bad_recording" and err.file == str(bag)
    assert f"chunk 3 at bytes {start}..{start + length}" in str(err)
    if compression == "none":
        assert "CRC mismatch" in str(err)


@pytest.mark.parametrize("damage", ["opcode", "compressed byte", "declared size"])
def test_a_damaged_chunk_is_an_error_before_anything_in_it_is_allocated(tmp_path, damage):
    """Found by the fuzz suite: a flipped byte at a chunk's start panicked, and one in its
    compressed data made the reader allocate an exabyte and abort the process."""
    bag = tmp_path / "damaged.mcap"
    write_bag(bag, compression="zstd")
    start, _ = _chunk_offsets(bag)[0]
    data = bytearray(bag.read_bytes())
    if damage == "opcode":
        data[start] ^= 0xFF  # an unknown record now: readers skip it, so its messages go missing
    elif damage == "compressed byte":
        data[start + 60] ^= 0xFF  # inside the zstd frame
    else:  # uncompressed_size, after the opcode, the record length and the two times
        data[start + 25:start + 33] = (2**60).to_bytes(8, "little")
    bag.write_bytes(bytes(data))
    err = refused(tmp_path, source(bag))
    assert err.problem == "bad_recording" and err.file == str(bag), str(err)
    if damage == "opcode":  # the summary's message count tells the skipped chunk
        assert "statistics count 170 messages but 167 were read" in str(err), str(err)


def test_a_recording_without_a_camera_names_its_topics(tmp_path):
    bag = tmp_path / "blind.mcap"
    write_bag(bag, camera="none")
    err = refused(tmp_path, source(bag))
    assert err.problem == "missing_topic" and err.field == "camera"
    assert "no camera topic" in str(err) and "/odom (nav_msgs/msg/Odometry)" in str(err)


def test_two_cameras_need_a_choice_and_camera_makes_it(tmp_path):
    bag = tmp_path / "two.mcap"
    write_bag(bag, extra_camera="/camera/left/compressed")
    err = refused(tmp_path, source(bag))
    assert err.problem == "missing_topic" and "choose one with camera=TOPIC" in str(err)
    out, _ = build(tmp_path, source(bag, camera="/camera/left/compressed"), out=tmp_path / "left")
    assert fnav_data.open_dataset(out).episode(0)["extra"]["ros2"]["camera_topic"] == "/camera/left/compressed"
    err = refused(tmp_path, source(bag, camera="/odom"))
    assert "has schema `nav_msgs/msg/Odometry`" in str(err)


def test_segment_markers_make_one_episode_each_with_their_text(tmp_path):
    bag = tmp_path / "session.mcap"
    write_bag(bag, instruction=None, segments=[(0.0, "walk forward one metre"), (2.0, "turn left, then go on")])
    out, _ = build(tmp_path, source(bag, segments="/fnav/segment"))
    ds = fnav_data.open_dataset(out)
    episodes = list(ds.episodes())
    assert [e["episode_id"] for e in episodes] == ["session/0", "session/1"]
    assert [e["instruction"] for e in episodes] == ["walk forward one metre", "turn left, then go on"]
    assert episodes[0]["actions"] == [1, 1, 1, 1, 0]
    assert episodes[1]["actions"] == SQUARE_ACTIONS[4:]


def test_instructions_file_and_a_missing_instruction(tmp_path):
    bag = tmp_path / "mute.mcap"
    write_bag(bag, instruction=None)
    err = refused(tmp_path, source(bag))
    assert err.problem == "empty_instruction" and "metadata record" in str(err) and "instructions=" in str(err)
    table = tmp_path / "instructions.json"
    table.write_text(json.dumps({"mute": "go to the door"}))
    out, _ = build(tmp_path, source(bag, instructions=table), out=tmp_path / "told")
    assert fnav_data.open_dataset(out).episode(0)["instruction"] == "go to the door"


def test_build_shards_prints_each_recordings_deviation(tmp_path, capsys):
    write_bag(tmp_path / "straight.mcap")
    write_bag(tmp_path / "drift.mcap", drive=Drive(route=[(1.0, 0), (0, 8), (1.0, 0)]))  # 8°: short of a turn
    code = main(["build-shards", "-q", "--out", str(tmp_path / "ds"), "--source", source(tmp_path)])
    assert code == 0
    rows = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines() if line.startswith("  ")}
    assert float(rows["straight"][2]) == 0.0
    # The second leg runs 8° off the agent's heading: its end strays 1 m × sin 8° ≈ 0.139 m.
    assert 0.13 < float(rows["drift"][2]) < 0.15


def test_a_pose_stamped_topic_and_other_step_sizes(tmp_path):
    bag = tmp_path / "mocap.mcap"
    write_bag(bag, pose_schema="geometry_msgs/msg/PoseStamped", pose_topic="/mocap/pose")
    out, _ = build(tmp_path, source(bag, forward=0.5, turn=45))
    episode = fnav_data.open_dataset(out).episode(0)
    # 1 m, 45° left, 0.5 m, 30° right (past 0.6 of a 45° step, so the agent faces 0° and the robot
    # 15°), then 0.25 m at 15°: 0.24 m along the agent's heading, short of half a step.
    assert episode["actions"] == [1, 1, 2, 1, 3, 0]
    assert episode["extra"]["ros2"]["pose_topic"] == "/mocap/pose"


def test_a_folder_of_recordings_is_one_source_with_ids_from_paths(tmp_path):
    (tmp_path / "bags" / "day2").mkdir(parents=True)
    write_bag(tmp_path / "bags" / "day2" / "b.mcap")
    write_bag(tmp_path / "bags" / "a.mcap", drive=Drive(route=[(0.5, 0), (0, -15)]))
    out, _ = build(tmp_path, source(tmp_path / "bags", prefix="go2/"))
    episodes = list(fnav_data.open_dataset(out).episodes())
    assert [e["episode_id"] for e in episodes] == ["go2/a", "go2/day2/b"]
    assert episodes[0]["actions"] == [1, 1, 3, 0]


def test_the_build_is_byte_identical_at_any_thread_count(tmp_path):
    (tmp_path / "bags").mkdir()
    for k in range(3):
        write_bag(tmp_path / "bags" / f"r{k}.mcap", drive=Drive(route=[(0.25 * (k + 1), 0), (0, 30)]))
    a, _ = build(tmp_path, source(tmp_path / "bags"), out=tmp_path / "a", workers=1)
    b, _ = build(tmp_path, source(tmp_path / "bags"), out=tmp_path / "b", workers=2)
    assert (a / "manifest.json").read_bytes() == (b / "manifest.json").read_bytes()
