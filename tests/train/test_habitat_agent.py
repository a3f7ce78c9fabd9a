"""fnav's agent as a Habitat VLN-CE agent (`fnav_train.serve.habitat`), driven by the observation
dicts a VLN-CE task gives (`"rgb"` uint8 [H, W, 3], `"instruction"` {"text", "tokens",
"trajectory_id"}) built from the built-in world's frames, on a tiny trained world run:

- `HabitatAgent` (in process) gives the FutureNavAgent's prompts and actions on the same frames,
  and in the release's loop (`evaluate_vlnce`, over a habitat-like Env of the world) the actions
  and metrics of fnav's own closed loop;
- `reset()` starts a new episode; a missed one, or a malformed observation, is a clear error;
- `RemoteHabitatAgent` (the release's Python 3.9 side) acts as the agent `fnav-train serve` runs,
  over real loopback HTTP, from this Python and, where one is installed, from a Python 3.9;
- without habitat, habitat_sim or VLN-CE the entry says which is missing.
Habitat itself is not installed here: what needs `habitat_sim` (the Env, the MP3D scenes) only
runs on a machine set up as docs/habitat.md says."""

from __future__ import annotations

import asyncio
import glob
import json
import pickle
import subprocess
import sys
import threading
import types
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from fnav_data._core import DEFAULT_PROMPT
from fnav_data.world import WorldEnvironment, WorldOptions
from fnav_helpers import tiny_world_run
from fnav_train import cli
from fnav_train.actions import ACTION_IDS, STOP
from fnav_train.errors import FnavTrainError, HabitatObservationError, HabitatUnavailableError
from fnav_train.evaluate.closed_loop import run_episodes
from fnav_train.run.model import load_run_model
from fnav_train.serve import habitat
from fnav_train.serve.agent import run_agent
from fnav_train.serve.habitat import HabitatAgent, RemoteHabitatAgent, evaluate_vlnce, read_observation

ROOT = Path(__file__).resolve().parents[2]
#: Short, so that steps past it show the linspace-spread history.
HISTORY = 4
#: The agents say STOP from frame MAX_STEPS + 1 on, so an untrained policy's episodes stay short.
MAX_STEPS = 9
#: No early stop: fnav's closed loop has none.
NO_EARLY_STOP = dict(early_stop_rotation=10_000, early_stop_steps=10_000)


@pytest.fixture(scope="module")
def world_run(tmp_path_factory):
    # The released user text (world-cpu.yaml's shows the step): with it the 2-step model starts an
    # episode by turning in place, which the release loop's rotation rule needs to be seen.
    return tiny_world_run(
        tmp_path_factory.mktemp("habitat"),
        WorldOptions(seed=3, train_houses=1, unseen_houses=1, episodes={"train": 3, "val_unseen": 3}, rooms=(1, 2),
                     path_m=(2.0, 4.0)),
        history=HISTORY, settings=(f"data.user_template={json.dumps(DEFAULT_PROMPT)}",))


@pytest.fixture(scope="module")
def reference(world_run):
    """The run's own FutureNavAgent (what `fnav-train eval --world` drives) and its config."""
    _, _, run = world_run
    model, resolved, _ = load_run_model(run, report=None)
    return run_agent(model, resolved, max_steps=MAX_STEPS), resolved


def vlnce_observations(rgb: np.ndarray, episode, tokens=None) -> dict:
    """What a VLN-CE task's observations hold for the release's configs: RGB_SENSOR's frame and
    habitat's InstructionSensor (R2R's tokens are ids padded to 200)."""
    return {"rgb": rgb, "instruction": {"text": episode.instruction,
                                        "tokens": tokens if tokens is not None else [5, 17, 2] + [0] * 197,
                                        "trajectory_id": str(episode.episode_id)}}


class WorldAsHabitatEnv:
    """What `habitat.Env` shows the release's loop, over the built-in world: `episodes`,
    `reset() -> observations` (the next episode in order), `step({"action": id})`,
    `episode_over` (at STOP or after 500 steps), `current_episode` (VLN-CE's ids are strings)
    and `get_metrics()` with the measures of the release's R2R config, computed as habitat's
    DistanceToGoal, Success, SPL, PathLength and VLN-CE's OracleSuccess do."""

    def __init__(self, world: WorldEnvironment):
        self.world = world
        self.episodes = world.episodes()
        self.current_episode = None
        self.episode_over = True
        self.actions_taken: list[list[int]] = []
        self._next = 0

    def reset(self):
        episode = self.episodes[self._next % len(self.episodes)]
        self._next += 1
        self.current_episode = types.SimpleNamespace(episode_id=str(episode.episode_id), source=episode)
        rgb = self.world.reset(episode)
        self.positions, self.stopped, self.episode_over = [self.world.position()], False, False
        self.actions_taken.append([])
        return vlnce_observations(rgb, episode)

    def step(self, action):
        assert not self.episode_over, "a step after the episode ended"
        action = int(action["action"])
        self.actions_taken[-1].append(action)
        rgb, _ = self.world.step(action)
        self.positions.append(self.world.position())
        self.stopped = action == STOP
        self.episode_over = self.stopped or len(self.actions_taken[-1]) >= 500
        return vlnce_observations(rgb, self.current_episode.source)

    def get_metrics(self) -> dict:
        episode = self.current_episode.source
        distances = [self.world.geodesic(p, np.asarray(episode.goal)) for p in self.positions]
        length = sum(float(np.linalg.norm(b - a)) for a, b in zip(self.positions, self.positions[1:]))
        success = float(self.stopped and distances[-1] < 3.0)
        return {"distance_to_goal": distances[-1], "success": success, "oracle_success": float(min(distances) < 3.0),
                "path_length": length,
                "spl": success * episode.shortest_path_length / max(episode.shortest_path_length, length),
                "steps_taken": len(self.actions_taken[-1])}

    def close(self):
        pass


# ----------------------------------------------------------------------------- the in-process agent
def test_the_habitat_agent_prompts_and_acts_as_the_fnav_agent_on_the_same_frames(world_run, reference):
    world, _, run = world_run
    reference_agent, _ = reference
    agent = HabitatAgent.load(run, max_steps=MAX_STEPS, device="cpu")
    assert isinstance(agent.agent, type(reference_agent)) and agent.agent.max_history == HISTORY
    env = WorldEnvironment(world, "train")
    spread = 0
    for episode in env.episodes():
        agent.reset()
        reference_agent.reset(episode.instruction, episode_id=episode.episode_id)
        rgb = env.reset(episode)
        for t, expert_action in enumerate(episode.expert_actions):  # the expert's frames, whatever the policy says
            action = agent.act(vlnce_observations(rgb, episode))
            assert action == {"action": reference_agent.act(rgb)} and type(action["action"]) is int, t
            # The same prompt went to the model: tokens, the history rule's frames, pixels.
            ours, theirs = agent.agent.prompt(), reference_agent.prompt()
            assert ours.keys() == theirs.keys()
            for key in ours:
                assert torch.equal(ours[key], theirs[key]), (episode.episode_id, t, key)
            assert agent.agent.texts == reference_agent.texts and agent.step == t + 1
            spread += t > HISTORY
            rgb, _ = env.step(expert_action)
    assert spread > 0  # the linspace history was shown


def test_the_release_loop_with_the_habitat_agent_takes_fnav_closed_loop_actions_and_metrics(world_run, reference,
                                                                                               tmp_path):
    world, _, run = world_run
    reference_agent, _ = reference
    episodes = WorldEnvironment(world, "val_unseen").episodes()
    closed_loop = run_episodes(reference_agent, [WorldEnvironment(world, "val_unseen")], episodes)

    env = WorldAsHabitatEnv(WorldEnvironment(world, "val_unseen"))
    summary = evaluate_vlnce(HabitatAgent.from_run(run, max_steps=MAX_STEPS), env, tmp_path, split_id=3,
                             report=lambda line: None, **NO_EARLY_STOP)
    assert summary["new_episodes"] == summary["total_completed"] == len(episodes) and summary["skipped"] == 0
    for record, taken in zip(closed_loop, env.actions_taken):
        stats = json.loads((tmp_path / "log" / f"stats_{record['episode_id']}.json").read_text())
        assert stats["actions"] == taken == [ACTION_IDS[name] for name in record["actions"]], record["episode_id"]
        assert stats["id"] == str(record["episode_id"]) and stats["steps"] == len(taken)
        # The release's result file holds fnav's metrics of the same trajectory.
        for key in ("distance_to_goal", "success", "oracle_success", "path_length", "spl"):
            assert stats[key] == pytest.approx(record["metrics"][key], abs=1e-9), (record["episode_id"], key)
    assert len({len(taken) for taken in env.actions_taken}) >= 1 and max(map(len, env.actions_taken)) > 1
    written = json.loads((tmp_path / "summary_split_3.json").read_text())
    assert written["avg_success"] == pytest.approx(np.mean([r["metrics"]["success"] for r in closed_loop]))
    assert written["avg_path_length"] == pytest.approx(np.mean([r["metrics"]["path_length"] for r in closed_loop]))

    # A rerun skips the finished episodes, ending each with STOP, as the release does.
    again = WorldAsHabitatEnv(WorldEnvironment(world, "val_unseen"))
    summary = evaluate_vlnce(HabitatAgent.from_run(run), again, tmp_path, split_id=3, report=lambda line: None)
    assert summary["skipped"] == len(episodes) and summary["new_episodes"] == 0
    assert again.actions_taken == [[STOP]] * len(episodes) and summary["total_completed"] == len(episodes)


def test_the_release_loop_stops_the_agent_after_its_step_limit(world_run, reference, tmp_path):
    world, _, run = world_run
    reference_agent, _ = reference
    episodes = WorldEnvironment(world, "val_unseen").episodes()
    closed_loop = run_episodes(reference_agent, [WorldEnvironment(world, "val_unseen")], episodes)
    env = WorldAsHabitatEnv(WorldEnvironment(world, "val_unseen"))
    evaluate_vlnce(HabitatAgent.from_run(run, max_steps=MAX_STEPS), env, tmp_path, early_stop_steps=2,
                   early_stop_rotation=10_000, report=lambda line: None)
    for record, taken in zip(closed_loop, env.actions_taken):
        fnav = [ACTION_IDS[name] for name in record["actions"]]
        # run.py's rule: past step 2 (the fourth action) STOP, whatever the agent said.
        assert taken == (fnav if len(fnav) <= 3 else fnav[:3] + [STOP]), record["episode_id"]

    # The other rule: STOP once distance_to_goal has stayed the same for more than 2 steps (turning
    # in place), whatever the agent said; episodes that move on are unchanged.
    env = WorldAsHabitatEnv(WorldEnvironment(world, "val_unseen"))
    evaluate_vlnce(HabitatAgent.from_run(run, max_steps=MAX_STEPS), env, tmp_path / "rotation", early_stop_steps=10_000,
                   early_stop_rotation=2, report=lambda line: None)
    turning = 0
    for record, taken in zip(closed_loop, env.actions_taken):
        fnav = [ACTION_IDS[name] for name in record["actions"]]
        if all(action in (ACTION_IDS["TURN_LEFT"], ACTION_IDS["TURN_RIGHT"]) for action in fnav[:4]):
            turning += 1
            assert taken == fnav[:3] + [STOP], record["episode_id"]
        else:
            assert taken[:-1] == fnav[:len(taken) - 1] and taken[-1] == STOP, record["episode_id"]
    assert turning > 0


def test_reset_starts_a_new_episode_and_a_missed_reset_is_an_error(world_run, reference):
    world, _, run = world_run
    reference_agent, _ = reference
    agent = HabitatAgent.from_run(run, max_steps=MAX_STEPS)
    env = WorldEnvironment(world, "train")
    first, second = env.episodes()[:2]
    rgb = env.reset(first)
    for action in first.expert_actions[:3]:
        agent.act(vlnce_observations(rgb, first))
        rgb, _ = env.step(action)
    assert agent.step == 3
    agent.act(vlnce_observations(rgb, first))  # the same episode goes on without reset
    assert agent.step == 4

    second_rgb = env.reset(second)
    with pytest.raises(HabitatObservationError, match=r'\["instruction"\]\["text"\] changed within an episode.*'
                                                       r"call reset\(\)"):
        agent.act(vlnce_observations(second_rgb, second))
    assert agent.step == 4  # refused: nothing changed

    agent.reset()
    reference_agent.reset(second.instruction, episode_id=second.episode_id)
    rgb = second_rgb
    for t, action in enumerate(second.expert_actions[:HISTORY + 2]):
        assert agent.act(vlnce_observations(rgb, second), {"distance_to_goal": 1.0}, str(second.episode_id)) == \
            {"action": reference_agent.act(rgb)}
        assert agent.step == t + 1 and agent.agent.shown_frames() == reference_agent.shown_frames()
        assert torch.equal(agent.agent.prompt()["pixel_values"], reference_agent.prompt()["pixel_values"])
        rgb, _ = env.step(action)


# ----------------------------------------------------------------------------- malformed observations
class RecordingAgent:
    """A FutureNavAgent's reset/act/step, recording the calls: the checks come before any."""

    def __init__(self):
        self.calls = []
        self.step = 0

    def reset(self, instruction, episode_id=None):
        self.calls.append(("reset", instruction))

    def act(self, rgb):
        self.calls.append(("act", rgb.shape))
        return 1


FRAME = np.zeros((6, 8, 3), np.uint8)
GOOD = {"rgb": FRAME, "instruction": {"text": "go to the kitchen", "tokens": [1, 2], "trajectory_id": 4}}


@pytest.mark.parametrize(("observations", "field"), [
    ([FRAME], "observations must be a dict"),
    ({"instruction": GOOD["instruction"]}, 'observations has no "rgb"'),
    ({**GOOD, "rgb": FRAME.astype(np.float32)}, r'observations\["rgb"\] must be an RGB frame, uint8 \[H, W, 3\], '
                                                r"got float32 \[6, 8, 3\]"),
    ({**GOOD, "rgb": FRAME[..., 0]}, r'observations\["rgb"\] .* got uint8 \[6, 8\]'),
    ({**GOOD, "rgb": np.zeros((6, 8, 4), np.uint8)}, r'observations\["rgb"\] .* got uint8 \[6, 8, 4\]'),
    ({**GOOD, "rgb": np.zeros((0, 8, 3), np.uint8)}, r'observations\["rgb"\] .* got uint8 \[0, 8, 3\]'),
    ({**GOOD, "rgb": FRAME.tolist()}, r'observations\["rgb"\] .* got list \[\]'),
    ({"rgb": FRAME}, 'observations has no "instruction".*INSTRUCTION_SENSOR'),
    ({**GOOD, "instruction": "go to the kitchen"}, r'observations\["instruction"\] must be a dict with "text"'),
    ({**GOOD, "instruction": {"tokens": [1]}}, r'observations\["instruction"\] must be a dict with "text"'),
    ({**GOOD, "instruction": {"text": "  "}}, r'observations\["instruction"\]\["text"\] must be a non-empty string'),
    ({**GOOD, "instruction": {"text": [1, 2]}}, r'observations\["instruction"\]\["text"\] must be a non-empty str'),
])
def test_a_malformed_observation_is_refused_naming_the_field(observations, field):
    inner = RecordingAgent()
    agent = HabitatAgent(inner)
    with pytest.raises(HabitatObservationError, match=field) as caught:
        agent.act(observations)
    assert inner.calls == []  # refused before the agent saw anything
    assert isinstance(caught.value, ValueError) and isinstance(caught.value, FnavTrainError)
    restored = pickle.loads(pickle.dumps(caught.value))
    assert type(restored) is HabitatObservationError and str(restored) == str(caught.value)
    with pytest.raises(HabitatObservationError, match=field):
        RemoteHabitatAgent("http://127.0.0.1:9").act(observations)  # the same check, before any request
    assert agent.act(GOOD) == {"action": 1} and inner.calls == [("reset", "go to the kitchen"), ("act", (6, 8, 3))]


def test_read_observation_takes_habitat_observations_as_they_come():
    class Observations(dict):  # habitat.core.simulator.Observations is a dict subclass
        pass

    rgb, text = read_observation(Observations(GOOD, progress=np.array([0.5])))
    assert rgb is FRAME and text == "go to the kitchen"


def test_the_png_of_a_frame_decodes_to_its_pixels():
    from fnav_data.errors import ImageError
    from fnav_data.pixels import decode_rgb

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    for rgb in (frame, frame[::-1, ::2], np.ascontiguousarray(frame.transpose(1, 0, 2))):
        assert np.array_equal(decode_rgb(habitat.png_bytes(rgb)), rgb)
    broken = bytearray(habitat.png_bytes(frame))
    broken[-20] ^= 0xFF  # the comparison can fail: a damaged PNG is refused or gives other pixels
    try:
        decoded = decode_rgb(bytes(broken))
    except ImageError:
        decoded = None
    assert decoded is None or not np.array_equal(decoded, frame)


# ----------------------------------------------------------------------------- the remote agent
@contextmanager
def served(server):
    """``server`` on a free loopback port, in a thread of its own; yields its address."""
    from aiohttp import web

    from fnav_train.serve.server import make_app

    loop = asyncio.new_event_loop()
    runner = web.AppRunner(make_app(server))
    loop.run_until_complete(runner.setup())
    site = web.TCPSite(runner, "127.0.0.1", 0)
    loop.run_until_complete(site.start())
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{runner.addresses[0][1]}"
    finally:
        asyncio.run_coroutine_threadsafe(runner.cleanup(), loop).result(timeout=30)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=30)
        loop.close()


@pytest.fixture(scope="module")
def exported(world_run, reference, tmp_path_factory):
    """The run exported, and the agent options it trained with (fnav-train serve's)."""
    _, _, run = world_run
    _, resolved = reference
    out = tmp_path_factory.mktemp("export") / "model"
    assert cli.main(["export", str(run), str(out)]) == 0
    options = dict(resolved.image_options, max_history=HISTORY, max_steps=MAX_STEPS, system_prompt=None)
    return out, options


def _episode_frames(world, count: int):
    env = WorldEnvironment(world, "train")
    episode = env.episodes()[1]
    frames = [env.reset(episode)]
    for action in episode.expert_actions[:count - 1]:
        frames.append(env.step(action)[0])
    return episode, frames


def test_an_export_loads_as_a_habitat_agent_with_the_prompt_it_trained_with(exported):
    from fnav_train.model.export import exported_prompt

    out, options = exported
    # Not told: the export's, the run's prompt (no system turn, as world-cpu.yaml; the released text).
    assert exported_prompt(out) == {"system_prompt": None, "user_template": DEFAULT_PROMPT}
    agent = habitat.HabitatAgent.from_export(out, **options)
    assert agent.agent.chat.system_prompt is None and agent.agent.chat.user_template == DEFAULT_PROMPT
    assert agent.agent.max_history == HISTORY
    assert habitat.HabitatAgent.from_export(out).agent.chat.system_prompt is None
    template = "Step {step}: {instruction}"
    told = habitat.HabitatAgent.from_export(out, user_template=template, system_prompt="Be brief.", **{
        key: value for key, value in options.items() if key != "system_prompt"})
    assert (told.agent.chat.system_prompt, told.agent.chat.user_template) == ("Be brief.", template)
    assert told.agent.chat.shows_step


def test_the_remote_agent_acts_as_the_agent_fnav_train_serve_runs(world_run, exported):
    from fnav_train.serve.server import RobotServer

    world, _, _ = world_run
    model_dir, options = exported
    local = HabitatAgent.load(model_dir, **options)
    assert local.agent.chat.system_prompt is None and local.agent.max_history == HISTORY
    episode, frames = _episode_frames(world, HISTORY + 3)
    server = RobotServer.from_model_dir(model_dir, **options)
    try:
        with served(server) as address:
            with RemoteHabitatAgent(address) as remote:
                for round_ in range(2):  # the second: after reset(), a new session from the first frame
                    remote.reset()
                    local.reset()
                    for t, rgb in enumerate(frames):
                        observations = vlnce_observations(rgb, episode)
                        assert remote.act(observations, None, f"ep-{round_}") == local.act(observations), t
                        assert remote.replies[-1]["step"] == t + 1
                    assert [reply["text"] for reply in remote.replies] == local.agent.texts
                    assert len(server.sessions) == 1
            assert not server.sessions  # closed on leaving
            with pytest.raises(FnavTrainError, match=r"POST /sessions/nope/frames answered 404"):
                gone = RemoteHabitatAgent(address)
                gone.session, gone._instruction.text = "nope", episode.instruction
                gone.act(vlnce_observations(frames[0], episode))
    finally:
        server.close()
    with pytest.raises(FnavTrainError, match="cannot reach fnav-train serve at http://127.0.0.1:9"):
        RemoteHabitatAgent("http://127.0.0.1:9", timeout=5).act(vlnce_observations(frames[0], episode))


def _python39() -> str | None:
    found = sorted(glob.glob(str(Path.home() / ".pyenv" / "versions" / "3.9*" / "bin" / "python3.9")))
    return found[-1] if found else None


RELEASED_SIDE = """
import json, sys
from fnav_train.serve.habitat import RemoteHabitatAgent

class Frame:  # the release's environment has numpy; this script needs only shape, dtype, tobytes
    def __init__(self, data, shape):
        self.data, self.shape, self.dtype = data, tuple(shape), "uint8"
    def tobytes(self):
        return self.data

address, frames_file = sys.argv[1:]
spec = json.load(open(frames_file))
agent = RemoteHabitatAgent(address)
actions = []
for path in spec["frames"]:
    frame = Frame(open(path, "rb").read(), spec["shape"])
    actions.append(agent.act({"rgb": frame, "instruction": {"text": spec["text"], "tokens": [], "trajectory_id": 1}},
                             {}, "7")["action"])
agent.reset()
print(json.dumps({"actions": actions, "version": list(sys.version_info[:2])}))
"""


@pytest.mark.skipif(_python39() is None, reason="no Python 3.9 at ~/.pyenv/versions/3.9* (the release's Habitat "
                                                "environment's Python)")
def test_the_remote_agent_runs_on_the_releases_python_3_9(world_run, exported, tmp_path):
    from fnav_train.serve.server import RobotServer

    world, _, _ = world_run
    model_dir, options = exported
    episode, frames = _episode_frames(world, HISTORY + 2)
    paths = []
    for k, rgb in enumerate(frames):
        paths.append(str(tmp_path / f"frame-{k}.rgb"))
        Path(paths[-1]).write_bytes(rgb.tobytes())
    spec = tmp_path / "frames.json"
    spec.write_text(json.dumps({"frames": paths, "shape": list(frames[0].shape), "text": episode.instruction}))
    local = HabitatAgent.load(model_dir, **options)
    expected = [local.act(vlnce_observations(rgb, episode))["action"] for rgb in frames]
    server = RobotServer.from_model_dir(model_dir, **options)
    try:
        with served(server) as address:
            done = subprocess.run([_python39(), "-c", RELEASED_SIDE, address, str(spec)], capture_output=True,
                                  text=True, timeout=300, env={"PYTHONPATH": str(ROOT / "src-train"), "PATH": ""})
    finally:
        server.close()
    assert done.returncode == 0, done.stderr
    reply = json.loads(done.stdout)
    assert reply == {"actions": expected, "version": [3, 9]}


# ----------------------------------------------------------------------------- without habitat
ENTRY = ["--exp-config", "eval/config/futurenav_r2r.yaml", "--result-path", "out", "--server", habitat.DEFAULT_SERVER]


def test_without_habitat_the_entry_says_which_package_is_missing(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "habitat_sim", None)  # None in sys.modules: the import fails
    with pytest.raises(HabitatUnavailableError, match=r"habitat_sim cannot be imported .* needs habitat-sim 0\.1\.7 "
                                                      r".*docs/habitat\.md") as caught:
        habitat.require_habitat()
    assert isinstance(caught.value, ImportError)
    restored = pickle.loads(pickle.dumps(caught.value))
    assert type(restored) is HabitatUnavailableError and str(restored) == str(caught.value)
    assert habitat.main(ENTRY) == 1
    assert "habitat_sim cannot be imported" in capsys.readouterr().err

    monkeypatch.setitem(sys.modules, "habitat_sim", types.ModuleType("habitat_sim"))
    monkeypatch.setitem(sys.modules, "habitat", None)
    assert habitat.main(ENTRY) == 1
    assert "habitat cannot be imported" in capsys.readouterr().err
    with pytest.raises(HabitatUnavailableError, match=r"habitat cannot be imported .* habitat-lab 0\.1\.7"):
        habitat.require_habitat()

    monkeypatch.setitem(sys.modules, "habitat", types.ModuleType("habitat"))
    monkeypatch.setitem(sys.modules, "vlnce_baselines", None)
    assert habitat.main(ENTRY) == 1
    assert "VLN-CE's vlnce_baselines cannot be imported" in capsys.readouterr().err


def test_the_module_imports_no_simulator_and_runs_on_the_standard_library():
    """Importing the agents costs no habitat import (the tests run without it) and, in a fresh
    interpreter, loads neither torch nor numpy: the release's Python 3.9 side needs neither."""
    code = ("import sys, fnav_train.serve.habitat as h; "
            "print(sorted(m for m in ('habitat', 'habitat_sim', 'torch', 'numpy', 'fnav_data') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip() == "[]"
    assert habitat.HABITAT_STOP == STOP
    from fnav_train.serve.server import TOKEN_ENVIRONMENT

    assert habitat.TOKEN_ENVIRONMENT == TOKEN_ENVIRONMENT
