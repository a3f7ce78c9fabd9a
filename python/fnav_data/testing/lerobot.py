"""A synthetic InternData-N1 VLN-CE root in the LeRobot v2.1 layout, for the LeRobot reader's tests."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

from fnav_data.conventions import derived_rng, write_text
from fnav_data.synthetic import streams
from fnav_data.synthetic.episodes import make_episode, make_instruction, scan_names
from fnav_data.synthetic.frames import FrameSource


#: The camera settings InternData-N1 renders each episode from.
LEROBOT_CAMERAS = ("125cm_0deg", "125cm_30deg", "125cm_45deg", "60cm_15deg", "60cm_30deg")


LEROBOT_INSTRUCTION_SEP = "<INSTRUCTION_SEP>"


LEROBOT_LOOK_DOWN = 5


@dataclass
class LeRobotFixture:
    root: str  # the folder of scene roots
    scenes: list  # scene names, in name order
    actions: dict = field(default_factory=dict)  # (scene, episode_index) -> per-frame actions ending in STOP
    raw_actions: dict = field(default_factory=dict)  # (scene, episode_index) -> the parquet `action` column
    instructions: dict = field(default_factory=dict)  # (scene, episode_index) -> list of instructions
    frames: dict = field(default_factory=dict)  # (scene, episode_index, camera) -> frame paths in order
    look_down: set = field(default_factory=set)  # (scene, episode_index) with a look-down step
    n_frames: int = 0


def write_lerobot(
    root,
    *,
    n_scenes=2,
    episodes_per_scene=3,
    instructions_per_episode=2,
    cameras=("125cm_0deg", "60cm_30deg"),
    size=(640, 480),
    seed=0,
    episode_len=(6, 20),
    look_down_episodes=(),
    quality=90,
) -> LeRobotFixture:
    """Write InternData-N1-style VLN-CE scene roots ``{root}/{scene}/`` in the LeRobot v2.1
    layout: ``meta/info.json``, ``meta/episodes.jsonl`` (instructions joined with
    ``<INSTRUCTION_SEP>`` in ``tasks[0]``), ``meta/tasks.jsonl``, one parquet table per episode
    ``data/chunk-000/episode_NNNNNN.parquet`` (``action`` int32 [1]: -1 first, STOP not stored;
    ``pose.S``, ``goal.S``, ``relative_goal_frame_id.S`` per camera, the standard index columns,
    and an undeclared column), and JPEG frames per camera
    ``videos/chunk-000/observation.images.rgb.S/episode_NNNNNN_{frame}.jpg``. Episodes numbered
    in ``look_down_episodes`` (global, 0-based) get a look-down step (5) in the middle.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = os.fspath(root)
    scans = scan_names(seed)
    scenes = sorted(scans[:n_scenes])
    total = n_scenes * episodes_per_scene
    eps = [make_episode(seed, i, episode_len, scans) for i in range(total)]
    src = FrameSource(seed, size, "jpeg", quality, None, sum(len(e.actions) for e in eps) * len(cameras))
    fx = LeRobotFixture(root, scenes)
    g = 0
    for s, scene in enumerate(scenes):
        base = os.path.join(root, scene)
        os.makedirs(os.path.join(base, "meta"), exist_ok=True)
        os.makedirs(os.path.join(base, "data", "chunk-000"), exist_ok=True)
        features = {"action": {"dtype": "int32", "shape": [1]}}
        for cam in cameras:
            features[f"pose.{cam}"] = {"dtype": "float32", "shape": [4, 4]}
            features[f"goal.{cam}"] = {"dtype": "int32", "shape": [2]}
            features[f"relative_goal_frame_id.{cam}"] = {"dtype": "int32", "shape": [1]}
        for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            features[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1]}
        episodes_meta, tasks = [], []
        n_frames_scene = 0
        for e in range(episodes_per_scene):
            ep = eps[s * episodes_per_scene + e]
            raw = [-1] + list(ep.actions[:-1])
            if s * episodes_per_scene + e in look_down_episodes:
                raw.insert(len(raw) // 2, LEROBOT_LOOK_DOWN)
                fx.look_down.add((scene, e))
            n = len(raw)
            instrs = [ep.instruction] + [
                make_instruction(derived_rng(seed, streams.EPISODE, ep.index, 10 + j))
                for j in range(1, int(instructions_per_episode))
            ]
            columns = {
                "action": pa.array([[a] for a in raw], type=pa.list_(pa.int32(), 1)),
                "timestamp": pa.array([k / 30 for k in range(n)], type=pa.float32()),
                "frame_index": pa.array(range(n), type=pa.int64()),
                "episode_index": pa.array([e] * n, type=pa.int64()),
                "index": pa.array(range(n_frames_scene, n_frames_scene + n), type=pa.int64()),
                "task_index": pa.array([e] * n, type=pa.int64()),
                "collision": pa.array([False] * n),  # undeclared, as the real files carry
            }
            for cam in cameras:
                columns[f"pose.{cam}"] = pa.array([[[float(i == j) for j in range(4)] for i in range(4)]] * n,
                                                  type=pa.list_(pa.list_(pa.float32(), 4), 4))
                columns[f"goal.{cam}"] = pa.array([[-1, -1]] * n, type=pa.list_(pa.int32(), 2))
                columns[f"relative_goal_frame_id.{cam}"] = pa.array([[n - 1]] * n, type=pa.list_(pa.int32(), 1))
            pq.write_table(pa.table(columns), os.path.join(base, "data", "chunk-000", f"episode_{e:06d}.parquet"))
            for cam in cameras:
                d = os.path.join(base, "videos", "chunk-000", f"observation.images.rgb.{cam}")
                os.makedirs(d, exist_ok=True)
                paths = []
                for k in range(n):
                    p = os.path.join(d, f"episode_{e:06d}_{k}.jpg")
                    src.write(p, ep.index, k, g, f"fnav-synth lerobot {scene} {cam} {e}/{k}")
                    paths.append(p)
                    g += 1
                fx.frames[(scene, e, cam)] = paths
            episodes_meta.append({"episode_index": e, "tasks": [LEROBOT_INSTRUCTION_SEP.join(instrs)], "length": n})
            tasks.append({"task_index": e, "task": LEROBOT_INSTRUCTION_SEP.join(instrs)})
            fx.actions[(scene, e)] = list(ep.actions)
            fx.raw_actions[(scene, e)] = raw
            fx.instructions[(scene, e)] = instrs
            n_frames_scene += n
        info = {"codebase_version": "v2.1", "robot_type": "unknown", "fps": 30, "total_episodes": episodes_per_scene,
                "total_frames": n_frames_scene, "total_videos": 0, "chunks_size": 1000,
                "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                "features": features}
        write_text(os.path.join(base, "meta", "info.json"), json.dumps(info, indent=2) + "\n")
        write_text(os.path.join(base, "meta", "episodes.jsonl"), "".join(json.dumps(m) + "\n" for m in episodes_meta))
        write_text(os.path.join(base, "meta", "tasks.jsonl"), "".join(json.dumps(t) + "\n" for t in tasks))
    fx.n_frames = src.n_written
    return fx
