"""The built-in world: floor plans, the action model, the expert, the files it writes (read back
by the real readers), and the closed-loop environment replaying them."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import fnav_data
from fnav_data import _core
from fnav_data.world import WorldEnvironment, WorldError, WorldOptions, load_world, synth_world, world_sources
from fnav_data.world.layout import CELL_M, DOORWAY, WALL, House, Room, generate_house
from fnav_data._core import FORWARD_STEP_M
from fnav_data.world.navigation import AGENT_RADIUS_M, Navigator, Pose
from fnav_data.world.render import Renderer

SMALL = WorldOptions(seed=3, train_houses=2, unseen_houses=1, episodes={"train": 6, "val_unseen": 3},
                     rooms=(1, 3), path_m=(2.0, 6.0))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "w"
    synth_world(out, SMALL, workers=1, progress=False)
    return out


def _tree_digest(root: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def test_houses_are_connected_and_walled():
    house = generate_house(np.random.default_rng(0), "h", rooms=(2, 3))
    nav = Navigator(house)
    assert (house.room_of[0] == WALL).all() and (house.room_of[-1] == WALL).all()
    assert (house.room_of[:, 0] == WALL).all() and (house.room_of[:, -1] == WALL).all()
    # Every room is reachable from the hallway.
    hall = house.rooms[0].bounds
    field = nav.field(((hall[0] + hall[2]) // 2, (hall[1] + hall[3]) // 2))
    for index, room in enumerate(house.rooms):
        cells = np.argwhere((house.room_of == index) & nav.free)
        assert np.isfinite(field[tuple(cells[0])]), room.name
    assert (house.room_of == DOORWAY).sum() >= 6 * 4  # a door per room at least
    names = [obj.name for obj in house.objects]
    assert len(names) == len(set(names)) >= len(house.rooms) - 1
    assert House.from_dict(json.loads(json.dumps(house.to_dict()))).to_dict() == house.to_dict()


def test_action_model_moves_turns_and_collides():
    house = generate_house(np.random.default_rng(1), "h", rooms=(1, 2))
    nav = Navigator(house)
    r0, c0, r1, c1 = house.rooms[1].bounds
    start = Pose((c0 + 0.5) * CELL_M + 0.5, (r0 + r1) / 2 * CELL_M, 0)  # heading 0 looks along -z
    moved, hit = nav.step(start, _core.MOVE_FORWARD)
    assert not hit and math.isclose(moved.z, start.z - FORWARD_STEP_M, abs_tol=1e-6) and moved.x == start.x
    left, _ = nav.step(start, _core.TURN_LEFT)
    right, _ = nav.step(start, _core.TURN_RIGHT)
    assert (left.heading, right.heading) == (1, 23) and (left.x, left.z) == (start.x, start.z)
    # Walk into the room's north wall: the agent stops one radius short and then stays put.
    pose, collisions = start, 0
    for _ in range(40):
        pose, hit = nav.step(pose, _core.MOVE_FORWARD)
        collisions += hit
    assert collisions > 0
    assert pose.z - r0 * CELL_M >= AGENT_RADIUS_M - 1e-6
    assert nav.step(pose, _core.MOVE_FORWARD) == (pose, True)


def _two_rooms() -> House:
    """Two 3 m x 2.5 m rooms side by side (x: columns 1-12 and 14-25), one door at the top of the
    wall between them (rows 1-4 of column 13)."""
    room_of = np.full((12, 27), WALL, dtype=np.int16)
    room_of[1:11, 1:13] = 0
    room_of[1:11, 14:26] = 1
    room_of[1:5, 13] = DOORWAY
    return House("two-rooms", room_of, (Room("office", 4, (1, 1, 11, 13)), Room("kitchen", 0, (1, 14, 11, 26))), ())


def test_geodesic_is_euclidean_in_sight_and_goes_round_walls():
    nav = Navigator(_two_rooms())
    a, b = np.array([1.0, 2.5]), np.array([2.5, 1.0])  # same room
    assert math.isclose(nav.geodesic(a, b), float(np.hypot(*(a - b))), rel_tol=1e-12)
    c = np.array([5.5, 2.5])  # the other room, straight across the wall
    corner = np.array([13 * CELL_M, 5 * CELL_M])  # the door's lower jamb, on the way round
    corner2 = np.array([14 * CELL_M, 5 * CELL_M])
    around = float(np.hypot(*(a - corner)) + CELL_M + np.hypot(*(corner2 - c)))
    assert around > float(np.hypot(*(a - c))) + 0.5
    assert abs(nav.geodesic(a, c) - around) / around < 0.04
    assert abs(nav.geodesic(c, a) - nav.geodesic(a, c)) / around < 0.03


def test_written_world_is_deterministic_and_independent_of_workers(world, tmp_path):
    again = tmp_path / "again"
    synth_world(again, SMALL, workers=2, progress=False)
    assert _tree_digest(world) == _tree_digest(again)
    with pytest.raises(FileExistsError):
        synth_world(again, SMALL, workers=1, progress=False)


def test_files_have_the_vlnce_and_streamvln_layouts(world):
    episodes = json.loads(gzip.decompress((world / "vlnce/train/train.json.gz").read_bytes()))["episodes"]
    gt = json.loads(gzip.decompress((world / "vlnce/train/train_gt.json.gz").read_bytes()))
    assert len(episodes) == 6
    for record in episodes:
        truth = gt[str(record["episode_id"])]
        actions = truth["actions"]
        assert actions[-1] == _core.STOP and _core.STOP not in actions[:-1]
        assert truth["forward_steps"] == actions.count(_core.MOVE_FORWARD) == len(truth["locations"]) - 1
        frames = sorted((world / "frames/train" / str(record["episode_id"])).iterdir())
        assert [f.name for f in frames] == [f"step_{t:04d}_{_core.ACTION_NAMES[a]}.png" for t, a in enumerate(actions)]
        goal = np.array(record["goals"][0]["position"])
        assert np.hypot(*(np.array(truth["locations"][-1]) - goal)[[0, 2]]) < FORWARD_STEP_M  # the expert arrives
        assert record["reference_path"][0] == record["start_position"]
        assert record["reference_path"][-1] == record["goals"][0]["position"]
        assert record["instruction"]["instruction_text"].endswith(".")
        assert len(record["instruction"]["instruction_tokens"]) == 200
    annotations = json.loads((world / "streamvln/FnavWorld/annotations.json").read_text())
    assert [a["actions"] for a in annotations] == [[-1] + gt[str(r["episode_id"])]["actions"][:-1] for r in episodes]
    # val_unseen is in the held-out house only.
    unseen = json.loads(gzip.decompress((world / "vlnce/val_unseen/val_unseen.json.gz").read_bytes()))["episodes"]
    info = load_world(world)
    assert {r["scene_id"].split("/")[1] for r in unseen} == set(info["unseen_houses"])
    assert not set(info["unseen_houses"]) & {r["scene_id"].split("/")[1] for r in episodes}


def test_the_tuning_split_has_houses_of_its_own_and_changes_no_other_split(world, tmp_path):
    # The fixture's world has the default tuning houses and no val_tune episodes; this one fewer
    # tuning houses and some episodes there.
    tuned = replace(SMALL, tune_houses=1, episodes={**SMALL.episodes, "val_tune": 3})
    out = tmp_path / "tuned"
    synth_world(out, tuned, workers=1, progress=False)
    for path in sorted(p for p in world.rglob("*") if p.is_file() and p.name != "world.json"):
        assert path.read_bytes() == (out / path.relative_to(world)).read_bytes(), path.relative_to(world)
    before, after = load_world(world), load_world(out)
    shared = SMALL.train_houses + SMALL.unseen_houses
    assert after["houses"][:shared] == before["houses"][:shared]
    assert (after["train_houses"], after["unseen_houses"]) == (before["train_houses"], before["unseen_houses"])
    assert len(after["tune_houses"]) == 1
    assert not set(after["tune_houses"]) & (set(after["train_houses"]) | set(after["unseen_houses"]))
    tune = json.loads(gzip.decompress((out / "vlnce/val_tune/val_tune.json.gz").read_bytes()))["episodes"]
    assert {r["scene_id"].split("/")[1] for r in tune} == set(after["tune_houses"])
    assert [r["episode_id"] for r in tune] == [300001, 300002, 300003]
    env = WorldEnvironment(out, "val_tune")  # the closed loop replays it like any split
    episode = env.episodes()[0]
    first = sorted((out / "frames/val_tune" / str(episode.episode_id)).iterdir())[0]
    assert np.array_equal(env.reset(episode), np.asarray(Image.open(first)))
    with pytest.raises(ValueError, match="val_tune has episodes but no houses"):
        synth_world(tmp_path / "none", replace(tuned, tune_houses=0), workers=1, progress=False)


def test_instructions_name_the_goal_room_or_landmark(world):
    info = load_world(world)
    houses = {h["name"]: House.from_dict(h) for h in info["houses"]}
    episodes = json.loads(gzip.decompress((world / "vlnce/train/train.json.gz").read_bytes()))["episodes"]
    for record in episodes:
        house = houses[record["scene_id"].split("/")[1]]
        text = record["instruction"]["instruction_text"].lower()
        named = [o.name for o in house.objects] + [r.name for r in house.rooms]
        assert any(name in text for name in named), text


def test_the_readers_build_shards_from_it(world, tmp_path):
    from fnav_data.shards import Dataset

    summary = load_world(world)["summary"]
    sources = world_sources(world, summary)
    out = tmp_path / "ds"
    fnav_data.build_shards([sources["train"]], out, workers=1)
    dataset = Dataset(out)
    assert len(dataset) == summary["splits"]["train"]["steps"]
    svln = tmp_path / "svln"
    fnav_data.build_shards([sources["streamvln"]], svln, workers=1)
    assert len(Dataset(svln)) == len(dataset)


def test_environment_replays_the_expert_frame_for_frame(world):
    env = WorldEnvironment(world, "train")
    episode = env.episodes()[0]
    rgb = env.reset(episode)
    frames = sorted((world / "frames/train" / str(episode.episode_id)).iterdir())
    for t, action in enumerate(episode.expert_actions):
        assert np.array_equal(rgb, np.asarray(Image.open(io.BytesIO(frames[t].read_bytes())))), f"step {t}"
        rgb, done = env.step(action)
        assert done == (action == _core.STOP)
    assert env.collisions == 0
    assert np.allclose(env.trajectory()[-1], episode.reference_path[-1], atol=1e-6)
    assert env.geodesic(env.position(), episode.goal) < FORWARD_STEP_M


def test_environment_ends_at_max_steps_and_checks_its_inputs(world, tmp_path):
    env = WorldEnvironment(world, "val_unseen", max_steps=3)
    env.reset(env.episodes()[0])
    assert [env.step(_core.TURN_LEFT)[1] for _ in range(3)] == [False, False, True]
    with pytest.raises(RuntimeError, match="over"):
        env.step(_core.TURN_LEFT)
    with pytest.raises(WorldError, match="no such file"):
        WorldEnvironment(tmp_path, "train")
    with pytest.raises(WorldError, match="splits"):
        WorldEnvironment(world, "test")


def test_renderer_draws_walls_floor_and_ceiling(world):
    info = load_world(world)
    renderer = Renderer(House.from_dict(info["houses"][0]), 64, 64)
    frame = renderer.render(2.0, 2.0, 0.3)
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 8  # walls, floor tiles, ceiling


def test_environment_names_a_damaged_episode_file(world, tmp_path):
    import shutil

    copy = tmp_path / "w"
    shutil.copytree(world, copy)
    gt = copy / "vlnce/val_unseen/val_unseen_gt.json.gz"
    gt.write_bytes(gt.read_bytes()[:40])
    with pytest.raises(WorldError, match="val_unseen_gt.json.gz: not gzipped JSON"):
        WorldEnvironment(copy, "val_unseen")
    gt.unlink()
    with pytest.raises(WorldError, match="val_unseen_gt.json.gz: no such file"):
        WorldEnvironment(copy, "val_unseen")
    episodes = copy / "vlnce/val_unseen/val_unseen.json.gz"
    data = json.loads(gzip.decompress(episodes.read_bytes()))
    del data["episodes"][1]["goals"]
    episodes.write_bytes(gzip.compress(json.dumps(data).encode()))
    shutil.copy(world / "vlnce/val_unseen/val_unseen_gt.json.gz", gt)
    with pytest.raises(WorldError, match=r"episode 200002: missing or malformed field 'goals'"):
        WorldEnvironment(copy, "val_unseen")
