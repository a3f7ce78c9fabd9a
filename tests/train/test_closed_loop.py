"""Closed-loop evaluation: an agent driven through an environment is scored with the VLN-CE
metrics, one result file per finished episode, so an interrupted run resumes where it stopped;
episodes are shared out over ranks and rank 0 summarises them all."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fnav_train.actions import MOVE_FORWARD, STOP, TURN_LEFT
from fnav_train.evaluate.closed_loop import (
    SUMMARY_FILE,
    ClosedLoopError,
    NavigationEpisode,
    episode_file,
    evaluate_closed_loop,
    run_episode,
)
from fnav_train.evaluate.metrics import EpisodeMetrics, EpisodeTrajectory, aggregate_metrics, compute_episode_metrics

STEP_M, TURN_DEG = 0.25, 15.0


class PlaneWorld:
    """A flat, obstacle-free world with the VLN-CE action space: forward 0.25 m, turns of 15°;
    geodesic = Euclidean. The frame is a tiny image of the step count (the agents here ignore it)."""

    def __init__(self, episodes):
        self._episodes = episodes
        self.resets = []

    def episodes(self):
        return self._episodes

    def reset(self, episode):
        self.resets.append(episode.episode_id)
        self.pos = np.array(episode.start, dtype=np.float64)
        self.heading = 0.0  # degrees; 0 faces -z, as Habitat's forward
        self.steps = 0
        return self._frame()

    def step(self, action):
        self.steps += 1
        if action == MOVE_FORWARD:
            rad = math.radians(self.heading)
            self.pos = self.pos + STEP_M * np.array([-math.sin(rad), 0.0, -math.cos(rad)])
        elif action == TURN_LEFT:
            self.heading += TURN_DEG
        elif action != STOP:
            self.heading -= TURN_DEG
        return self._frame(), action == STOP

    def position(self):
        return self.pos.copy()

    def geodesic(self, a, b):
        return float(np.linalg.norm(np.asarray(b) - np.asarray(a)))

    def _frame(self):
        return np.full((4, 4, 3), self.steps % 256, dtype=np.uint8)


class ScriptedAgent:
    """Plays a fixed action list per instruction (then MOVE_FORWARD); can fail on a given episode."""

    def __init__(self, scripts, fail_on=None):
        self.scripts, self.fail_on, self.episodes = scripts, fail_on, []

    def reset(self, instruction, episode_id=None):
        if episode_id == self.fail_on:
            raise KeyboardInterrupt(f"stopped at episode {episode_id}")
        self.episodes.append(episode_id)
        self.plan = list(self.scripts[instruction])

    def act(self, rgb):
        assert rgb.dtype == np.uint8
        return self.plan.pop(0) if self.plan else MOVE_FORWARD


def straight_episode(episode_id, metres, instruction="forward"):
    """The goal `metres` ahead (-z) of the origin; the reference path every 0.25 m."""
    goal = [0.0, 0.0, -metres]
    reference = [[0.0, 0.0, -STEP_M * k] for k in range(int(round(metres / STEP_M)) + 1)]
    return NavigationEpisode(episode_id, instruction, [0.0, 0.0, 0.0], goal, reference, metres)


def scripts():
    return {
        "forward": [MOVE_FORWARD] * 16 + [STOP],                     # 4 m, exactly to a 4 m goal
        "short": [MOVE_FORWARD] * 8 + [STOP],                        # 2 m: 2 m short of 4 m (< 3: success)
        "turn-first": [TURN_LEFT, TURN_LEFT] + [MOVE_FORWARD] * 4 + [STOP],
        "never-stop": [],
    }


def test_an_episode_is_scored_with_the_vlnce_metrics():
    env, agent = PlaneWorld([]), ScriptedAgent(scripts())
    record = run_episode(agent, env, straight_episode("a", 4.0))
    m = record["metrics"]
    assert record["actions"] == ["MOVE_FORWARD"] * 16 + ["STOP"]
    assert (m["success"], m["oracle_success"], m["steps_taken"]) == (1.0, 1.0, 17)
    assert m["distance_to_goal"] == pytest.approx(0.0, abs=1e-12)
    assert m["path_length"] == pytest.approx(4.0) and m["spl"] == pytest.approx(1.0)
    assert m["ndtw"] == pytest.approx(1.0)
    # The record's trajectory gives the same metrics again.
    trajectory = EpisodeTrajectory.from_dict(record["trajectory"])
    assert len(trajectory.positions) == 17  # start + 16 moves; STOP adds no position
    assert compute_episode_metrics(trajectory, distance=env.geodesic).to_dict() == m

    record = run_episode(agent, env, straight_episode("b", 4.0, "short"))
    assert record["metrics"]["success"] == 1.0 and record["metrics"]["distance_to_goal"] == pytest.approx(2.0)


def test_turns_add_no_positions_and_a_missing_stop_is_no_success():
    env, agent = PlaneWorld([]), ScriptedAgent(scripts())
    record = run_episode(agent, env, straight_episode("t", 1.0, "turn-first"))
    assert len(record["trajectory"]["positions"]) == 5 and record["metrics"]["steps_taken"] == 7
    record = run_episode(agent, env, straight_episode("n", 1.0, "never-stop"), max_steps=30)
    m = record["metrics"]
    assert m["steps_taken"] == 30 and m["success"] == 0.0 and m["oracle_success"] == 1.0  # passed the goal


def test_a_bad_action_names_the_episode_and_step():
    class Bad(ScriptedAgent):
        def act(self, rgb):
            return 7

    with pytest.raises(ClosedLoopError, match=r"episode 'x', step 0: the agent returned 7"):
        run_episode(Bad(scripts()), PlaneWorld([]), straight_episode("x", 1.0))


def test_an_interrupted_evaluation_resumes_and_the_summary_covers_every_episode(tmp_path):
    episodes = [straight_episode(f"ep-{i}", 4.0, ["forward", "short", "turn-first"][i % 3]) for i in range(5)]
    env = PlaneWorld(episodes)
    with pytest.raises(KeyboardInterrupt):
        evaluate_closed_loop(ScriptedAgent(scripts(), fail_on="ep-3"), env, tmp_path, report=lambda m: None)
    assert sorted(p.name for p in tmp_path.glob("*.json")) == ["ep-0.json", "ep-1.json", "ep-2.json"]
    # A damaged result is run again, with a message.
    episode_file(tmp_path, "ep-1").write_text("{not json")
    messages = []
    agent = ScriptedAgent(scripts())
    summary = evaluate_closed_loop(agent, env, tmp_path, report=messages.append)
    assert agent.episodes == ["ep-1", "ep-3", "ep-4"]
    assert len(messages) == 1 and "ep-1.json: unreadable" in messages[0]
    assert (summary["ran"], summary["skipped"], summary["episodes"]) == (3, 2, 5)
    assert json.loads((tmp_path / SUMMARY_FILE).read_text()) == summary
    # The same summary as scoring all five in one go.
    fresh = [run_episode(ScriptedAgent(scripts()), PlaneWorld([]), e)["metrics"] for e in episodes]
    want = aggregate_metrics(EpisodeMetrics(**m) for m in fresh)
    assert {k: summary[k] for k in want} == want
    # ep-2 turns 30° and walks 1 m: still over 3 m from a goal 4 m ahead, the one failure.
    assert "closed loop" in summary["table"] and summary["success"] == pytest.approx(4 / 5)


def test_ranks_share_the_episodes_and_rank_0_summarises(tmp_path):
    episodes = [straight_episode(i, 4.0, "forward") for i in range(7)]
    agents = [ScriptedAgent(scripts()), ScriptedAgent(scripts())]
    assert evaluate_closed_loop(agents[1], PlaneWorld(episodes), tmp_path, rank=1, world_size=2) is None
    summary = evaluate_closed_loop(agents[0], PlaneWorld(episodes), tmp_path, rank=0, world_size=2)
    assert agents[0].episodes == [0, 2, 4, 6] and agents[1].episodes == [1, 3, 5]
    assert summary["episodes"] == 7


def test_rank_0_refuses_to_summarise_episodes_without_results(tmp_path):
    episodes = [straight_episode(i, 4.0, "forward") for i in range(4)]
    with pytest.raises(ClosedLoopError, match="2 of 4 episodes have no usable result"):
        evaluate_closed_loop(ScriptedAgent(scripts()), PlaneWorld(episodes), tmp_path, rank=0, world_size=2)


def test_episode_ids_that_share_a_file_are_refused(tmp_path):
    episodes = [straight_episode("a/b", 1.0), straight_episode("a_b", 1.0)]
    with pytest.raises(ClosedLoopError, match="share the result file"):
        evaluate_closed_loop(ScriptedAgent(scripts()), PlaneWorld(episodes), tmp_path)


def test_results_of_another_evaluation_are_refused_not_mixed_in_or_overwritten(tmp_path):
    episodes = [straight_episode(f"ep-{i}", 4.0, "forward") for i in range(3)]
    evaluate_closed_loop(ScriptedAgent(scripts()), PlaneWorld(episodes), tmp_path, max_steps=20)
    written = {path.name: path.read_text() for path in tmp_path.glob("ep-*.json")}
    assert all(json.loads(text)["max_steps"] == 20 for text in written.values())
    # The same ids in another world (goals elsewhere), or with another instruction, or another step limit.
    elsewhere = [straight_episode(f"ep-{i}", 3.0, "forward") for i in range(3)]
    reworded = [straight_episode(f"ep-{i}", 4.0, "short") for i in range(3)]
    for other, limit, named in ((elsewhere, 20, "goal"), (reworded, 20, "instruction 'forward' against 'short'"),
                                (episodes, 30, "max_steps 20 against 30")):
        agent = ScriptedAgent(scripts())
        with pytest.raises(ClosedLoopError, match="a result of another evaluation") as error:
            evaluate_closed_loop(agent, PlaneWorld(other), tmp_path, max_steps=limit)
        assert "ep-0.json" in str(error.value) and named in str(error.value) and "--out" in str(error.value)
        assert agent.episodes == []
    assert {path.name: path.read_text() for path in tmp_path.glob("ep-*.json")} == written
    # The same evaluation still resumes.
    summary = evaluate_closed_loop(ScriptedAgent(scripts()), PlaneWorld(episodes), tmp_path, max_steps=20)
    assert (summary["ran"], summary["skipped"]) == (0, 3)
