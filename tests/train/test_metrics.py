"""VLN-CE episode metrics: hand-computed cases for every rule a published table depends on, and the
fastdtw variant checked against the `fastdtw` package itself (imported here only)."""

from __future__ import annotations

import gzip
import json
import math
import pickle
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
# The package's pure-Python module by name: where pip compiled its optional C++ extension,
# `from fastdtw import fastdtw` is that one instead, which breaks ties differently.
from fastdtw.fastdtw import dtw as package_dtw
from fastdtw.fastdtw import fastdtw as package_fastdtw

from fnav_data.conventions import GOAL_RADIUS_M
from fnav_train.evaluate.metrics import (
    AVERAGED_METRICS,
    DTW_EXACT,
    DTW_FASTDTW,
    EpisodeMetrics,
    EpisodeTrajectory,
    MetricsInputError,
    aggregate_metrics,
    compute_episode_metrics,
    dtw_distance,
    euclidean_distance,
    exact_dtw_distance,
    fastdtw_distance,
    format_metrics_table,
    recorded_positions,
)

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "vlnce-r2r"
REAL_VAL_SEEN = REAL / "R2R_VLNCE_v1-3_preprocessed" / "val_seen"


def vlnce_euclidean(position_a, position_b):
    """VLN-CE's `euclidean_distance`, the `dist` its NDTW measure hands to fastdtw."""
    return np.linalg.norm(np.array(position_b) - np.array(position_a), ord=2)


def x_axis(*values):
    """Points along x (metres), so every distance between them is a plain difference."""
    return [[float(v), 0.0, 0.0] for v in values]


def trajectory(positions, *, goal, stop=True, reference=None, shortest=None, steps=None, episode_id="ep"):
    reference = positions if reference is None else reference
    return EpisodeTrajectory(
        episode_id=episode_id,
        positions=positions,
        stop_called=stop,
        goal=goal,
        reference_path=reference,
        shortest_path_length=shortest if shortest is not None else 10.0,
        steps_taken=steps if steps is not None else len(positions) - 1,
    )


# --- success, oracle success, NE ------------------------------------------------------------


def test_stop_at_exactly_three_metres_fails_and_at_2_99_succeeds():
    assert GOAL_RADIUS_M == 3.0
    at_three = compute_episode_metrics(trajectory(x_axis(0, 1), goal=[4.0, 0.0, 0.0]))
    assert at_three.distance_to_goal == 3.0
    assert at_three.success == 0.0 and at_three.spl == 0.0 and at_three.sdtw == 0.0
    assert at_three.oracle_success == 0.0  # "within 3 m" is strict for oracle success too

    just_inside = compute_episode_metrics(trajectory(x_axis(0, 1), goal=[3.99, 0.0, 0.0]))
    assert just_inside.distance_to_goal == pytest.approx(2.99)
    assert just_inside.success == 1.0 and just_inside.oracle_success == 1.0


def test_no_stop_means_no_success_even_at_the_goal():
    result = compute_episode_metrics(trajectory(x_axis(0, 5, 10), goal=[10.0, 0.0, 0.0], stop=False))
    assert result.distance_to_goal == 0.0
    assert result.success == 0.0 and result.spl == 0.0 and result.sdtw == 0.0
    assert result.oracle_success == 1.0
    assert result.ndtw == 1.0  # nDTW does not need STOP


def test_oracle_success_counts_the_start_position():
    # Starts 2.5 m from the goal, walks away and stops 7.5 m from it.
    result = compute_episode_metrics(trajectory(x_axis(0, -2, -5), goal=[2.5, 0.0, 0.0]))
    assert result.oracle_success == 1.0
    assert result.success == 0.0
    assert result.distance_to_goal == 7.5


# --- path length and SPL ----------------------------------------------------------------------


def test_spl_with_a_detour():
    # l* = 10 m (straight). The agent goes (0,0) -> (4,3) -> (8,0) -> (10,0) in the x-z plane:
    # 5 + 5 + 2 = 12 m, stops on the goal: SPL = 10 / max(10, 12) = 5/6.
    positions = [[0.0, 0.0, 0.0], [4.0, 0.0, 3.0], [8.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
    result = compute_episode_metrics(trajectory(positions, goal=[10.0, 0.0, 0.0], shortest=10.0, steps=48))
    assert result.path_length == 12.0
    assert result.success == 1.0
    assert result.spl == pytest.approx(5.0 / 6.0, abs=1e-15)
    assert result.steps_taken == 48


def test_spl_is_one_when_the_agent_stops_short_but_inside_the_radius():
    # 8 m walked, l* = 10 m, stopped 2 m short: success, and max(l*, l) = l* caps SPL at 1.
    result = compute_episode_metrics(trajectory(x_axis(0, 8), goal=[10.0, 0.0, 0.0], shortest=10.0))
    assert (result.success, result.path_length, result.spl) == (1.0, 8.0, 1.0)


def test_path_length_is_euclidean_between_positions_even_with_a_geodesic_distance():
    def doubled(a, b):
        return 2.0 * euclidean_distance(a, b)

    result = compute_episode_metrics(trajectory(x_axis(0, 3, 4), goal=[4.0, 0.0, 0.0]), distance=doubled)
    assert result.path_length == 4.0  # VLN-CE sums Euclidean steps, not the goal distance


# --- recorded positions -------------------------------------------------------------------------


def test_positions_are_recorded_only_when_they_change():
    # start, TURN_LEFT, FORWARD, TURN_RIGHT, TURN_RIGHT, FORWARD, STOP: 6 actions, 3 distinct positions.
    step_positions = [[0, 0, 0], [0, 0, 0], [0.25, 0, 0], [0.25, 0, 0], [0.25, 0, 0], [0.5, 0, 0], [0.5, 0, 0]]
    assert recorded_positions(step_positions).tolist() == x_axis(0, 0.25, 0.5)

    episode = EpisodeTrajectory.from_step_positions(
        "turns",
        step_positions,
        stop_called=True,
        goal=[0.5, 0.0, 0.0],
        reference_path=x_axis(0, 0.25, 0.5),
        shortest_path_length=0.5,
    )
    assert episode.positions.tolist() == x_axis(0, 0.25, 0.5)
    assert episode.steps_taken == 6
    result = compute_episode_metrics(episode)
    assert result.ndtw == 1.0  # the turns did not stretch the path the DTW sees
    assert result.path_length == 0.5 and result.spl == 1.0 and result.steps_taken == 6


def test_returning_to_an_earlier_position_is_recorded_again():
    # VLN-CE compares with the last recorded position only.
    assert recorded_positions(x_axis(0, 1, 1, 0)).tolist() == x_axis(0, 1, 0)


def test_repeated_positions_are_refused_with_a_hint():
    with pytest.raises(MetricsInputError, match=r"episode 'dup'.*'positions'.*recorded_positions") as caught:
        trajectory(x_axis(0, 1, 1), goal=[1.0, 0.0, 0.0], episode_id="dup")
    assert caught.value.field == "positions"


# --- nDTW, SDTW ------------------------------------------------------------------------------------


def test_ndtw_and_sdtw_on_a_small_path():
    # Reference along x; the agent drifts 1 m sideways (z) after the start:
    #            r0=(0,0,0)  r1=(1,0,0)  r2=(2,0,0)
    # p0=(0,0,0)      0           1           2
    # p1=(1,0,1)     √2           1          √2
    # p2=(2,0,1)     √5          √2           1
    # The diagonal 0 + 1 + 1 = 2 is the cheapest warping: DTW = 2, nDTW = exp(-2 / (3 · 3 m)).
    reference = x_axis(0, 1, 2)
    positions = [[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]]
    expected_ndtw = math.exp(-2.0 / 9.0)
    for variant in (DTW_FASTDTW, DTW_EXACT):
        stopped = compute_episode_metrics(
            trajectory(positions, goal=[2.0, 0.0, 0.0], reference=reference), dtw_variant=variant
        )
        assert stopped.dtw_distance == pytest.approx(2.0, abs=1e-12)
        assert stopped.ndtw == pytest.approx(expected_ndtw, abs=1e-12)
        assert stopped.success == 1.0 and stopped.sdtw == stopped.ndtw
        assert stopped.dtw_variant == variant

        not_stopped = compute_episode_metrics(
            trajectory(positions, goal=[2.0, 0.0, 0.0], reference=reference, stop=False), dtw_variant=variant
        )
        assert not_stopped.ndtw == stopped.ndtw and not_stopped.sdtw == 0.0


def test_fastdtw_and_exact_dtw_differ_where_the_coarse_window_misses_the_best_warping():
    # path x = 0 1 1 1 0 0, reference y = 1 0 0 0 1 0 (metres along x).
    # Exact: x0-y0 costs 1 (the warping must start there); then y1..y3 on x0, x1..x3 on y4 and
    # x4, x5 on y5 cost 0: DTW = 1.
    # fastdtw, radius 1: halving gives x' = 0.5 1 0, y' = 0.5 0 0.5; halving again gives single
    # points, so the 3x3 level is solved in full. |x'_i - y'_j| = [[0, .5, 0], [.5, 1, .5], [.5, 0, .5]];
    # its only cheapest warping is (0,0) (1,0) (2,1) (2,2) = 1.0. Widened by one coarse cell and
    # doubled, rows 0-1 of the 6x6 grid keep columns 0..3 only, so x1 cannot meet y4. Best inside
    # the window: x0-y0 costs 1, and the ones x1..x3 then pay 1 more, whether they align with y0
    # (leaving the zeros y1..y3 to x4/x5 and y4 = 1 to a zero) or with a zero of y1..y3: DTW = 2.
    path = x_axis(0, 1, 1, 1, 0, 0)
    reference = x_axis(1, 0, 0, 0, 1, 0)
    assert exact_dtw_distance(path, reference) == 1.0
    assert fastdtw_distance(path, reference) == 2.0
    assert dtw_distance(path, reference, variant=DTW_EXACT) == 1.0
    assert dtw_distance(path, reference, variant=DTW_FASTDTW) == 2.0
    assert package_fastdtw(path, reference, dist=vlnce_euclidean)[0] == 2.0
    assert package_dtw(path, reference, dist=vlnce_euclidean)[0] == 1.0


def _random_paths(rng, n, m, dim, kind):
    if kind == "gaussian":
        return rng.normal(size=(n, dim)), rng.normal(size=(m, dim))
    if kind == "walk":
        return np.cumsum(rng.normal(size=(n, dim)), 0), np.cumsum(rng.normal(size=(m, dim)), 0)
    # 0.25 m lattice walks: equal distances everywhere, so the tie-breaking order is exercised.
    return (
        np.cumsum(rng.integers(-1, 2, size=(n, dim)), 0) * 0.25,
        np.cumsum(rng.integers(-1, 2, size=(m, dim)), 0) * 0.25,
    )


def test_fastdtw_variant_equals_the_fastdtw_package_on_random_paths():
    rng = np.random.default_rng(20260516)
    kinds = ("gaussian", "walk", "lattice")
    cases = [(int(rng.integers(1, 50)), int(rng.integers(1, 50))) for _ in range(36)]
    cases += [(int(rng.integers(50, 301)), int(rng.integers(50, 301))) for _ in range(9)]
    cases += [(int(rng.integers(50, 301)), int(rng.integers(5, 60))) for _ in range(6)]  # long path, short reference
    cases += [(1, 1), (1, 7), (2, 2), (3, 3), (3, 300), (4, 5), (7, 4), (64, 64), (65, 63)]
    for index, (n, m) in enumerate(cases):
        dim = 2 + index % 2
        path, reference = _random_paths(rng, n, m, dim, kinds[index % 3])
        expected = package_fastdtw(path, reference, dist=vlnce_euclidean)[0]
        assert abs(fastdtw_distance(path, reference) - expected) <= 1e-9, (n, m, dim, kinds[index % 3])
    for n, m, radius in ((40, 37, 2), (29, 60, 3), (8, 9, 2)):
        path, reference = _random_paths(rng, n, m, 3, "lattice")
        expected = package_fastdtw(path, reference, radius=radius, dist=vlnce_euclidean)[0]
        assert abs(fastdtw_distance(path, reference, radius=radius) - expected) <= 1e-9, (n, m, radius)


def test_exact_variant_equals_the_packages_full_dtw():
    rng = np.random.default_rng(7)
    for index in range(12):
        n, m = int(rng.integers(1, 30)), int(rng.integers(1, 30))
        path, reference = _random_paths(rng, n, m, 3, ("gaussian", "lattice")[index % 2])
        assert abs(exact_dtw_distance(path, reference) - package_dtw(path, reference, dist=vlnce_euclidean)[0]) <= 1e-9


def test_default_euclidean_is_vlnce_arithmetic_bit_for_bit():
    # Bit-identical distances keep DTW tie-breaking identical to the package's; einsum-style
    # sums round differently on about one pair in ten.
    rng = np.random.default_rng(3)
    path, reference = rng.normal(size=(40, 3)) * 7, rng.normal(size=(40, 3)) * 7
    for a, b in zip(path, reference):
        assert euclidean_distance(a, b) == vlnce_euclidean(a, b)
    assert exact_dtw_distance(path, reference) == package_dtw(path, reference, dist=vlnce_euclidean)[0]


def test_real_vlnce_ground_truth_paths():
    """The expert's own locations score nDTW 1 and SR 1; other episodes' locations in the same scene
    give the package's fastdtw value (real 0.25 m steps, identical trajectories, ties)."""
    if not REAL_VAL_SEEN.is_dir():
        pytest.skip(f"{REAL} is absent (a fresh clone without the shared data)")
    with gzip.open(REAL_VAL_SEEN / "val_seen.json.gz", "rt") as handle:
        episodes = json.load(handle)["episodes"][:40]
    with gzip.open(REAL_VAL_SEEN / "val_seen_gt.json.gz", "rt") as handle:
        ground_truth = json.load(handle)
    by_scene = defaultdict(list)
    for episode in episodes:
        locations = ground_truth[str(episode["episode_id"])]["locations"]
        expert = EpisodeTrajectory(
            episode_id=episode["episode_id"],
            positions=locations,
            stop_called=True,
            goal=episode["goals"][0]["position"],
            reference_path=locations,
            shortest_path_length=episode["info"]["geodesic_distance"],
            steps_taken=len(ground_truth[str(episode["episode_id"])]["actions"]),
        )
        result = compute_episode_metrics(expert)
        assert (result.success, result.oracle_success, result.ndtw, result.sdtw) == (1.0, 1.0, 1.0, 1.0)
        assert result.spl == pytest.approx(
            episode["info"]["geodesic_distance"] / max(episode["info"]["geodesic_distance"], result.path_length)
        )
        by_scene[episode["scene_id"]].append(locations)
    pairs = [(a, b) for paths in by_scene.values() for a, b in zip(paths, paths[1:] + paths[:1])]
    assert len(pairs) >= 10
    for path, reference in pairs:
        expected = package_fastdtw(path, reference, dist=vlnce_euclidean)[0]
        assert abs(fastdtw_distance(path, reference) - expected) <= 1e-9


# --- distance functions ------------------------------------------------------------------------------


def test_a_custom_goal_distance_is_used():
    calls = []

    def manhattan_on_floor(position, goal):  # a grid's geodesic in the x-z plane
        calls.append((position.tolist(), goal.tolist()))
        return abs(position[0] - goal[0]) + abs(position[2] - goal[2])

    positions = [[0.0, 0.0, 0.0], [2.0, 0.0, 2.0]]
    episode = trajectory(positions, goal=[0.0, 0.0, 0.0], reference=positions, shortest=4.0)
    # The final position is 2.83 m away in a straight line (a success) but 4 m along the grid.
    assert compute_episode_metrics(episode).success == 1.0
    result = compute_episode_metrics(episode, distance=manhattan_on_floor)
    assert result.distance_to_goal == 4.0
    assert result.success == 0.0
    assert result.oracle_success == 1.0  # the start is the goal
    assert calls[0] == ([2.0, 0.0, 2.0], [0.0, 0.0, 0.0])  # (position, goal)


def test_a_custom_dtw_point_distance_is_used_in_both_variants():
    def manhattan(a, b):
        return float(np.abs(a - b).sum())

    rng = np.random.default_rng(11)
    path, reference = rng.normal(size=(70, 3)), rng.normal(size=(55, 3))
    episode = trajectory(path, goal=[0.0, 0.0, 0.0], reference=reference)
    fast = compute_episode_metrics(episode, dtw_point_distance=manhattan)
    assert fast.dtw_distance == pytest.approx(package_fastdtw(path, reference, dist=manhattan)[0], abs=1e-9)
    exact = compute_episode_metrics(episode, dtw_variant=DTW_EXACT, dtw_point_distance=manhattan)
    assert exact.dtw_distance == pytest.approx(package_dtw(path, reference, dist=manhattan)[0], abs=1e-9)
    assert fast.dtw_distance != compute_episode_metrics(episode).dtw_distance


def test_a_distance_function_returning_inf_names_the_episode():
    episode = trajectory(x_axis(0, 1), goal=[1.0, 0.0, 0.0], episode_id=17)
    with pytest.raises(MetricsInputError, match=r"episode 17, field 'distance'"):
        compute_episode_metrics(episode, distance=lambda position, goal: math.inf)


# --- input errors --------------------------------------------------------------------------------------


def _fields(**overrides):
    fields = {
        "episode_id": "val_seen/42",
        "positions": x_axis(0, 1),
        "stop_called": True,
        "goal": [1.0, 0.0, 0.0],
        "reference_path": x_axis(0, 1),
        "shortest_path_length": 1.0,
        "steps_taken": 2,
    }
    fields.update(overrides)
    return fields


@pytest.mark.parametrize(
    ("field", "value", "problem"),
    [
        ("positions", [], "is empty"),
        ("reference_path", [], "is empty"),
        ("positions", [[0.0, 0.0, 0.0], [1.0, math.nan, 0.0]], "point 1 has a non-finite"),
        ("reference_path", [[0.0, 0.0, math.inf]], "point 0 has a non-finite"),
        ("positions", [[0.0, 0.0], [1.0, 0.0]], r"expected shape \(n, 3\)"),
        ("positions", [0.0, 0.0, 0.0], r"expected shape \(n, 3\)"),
        ("positions", [[0.0, 0.0, 0.0], [1.0, 0.0]], "not a list of 3-d points"),
        ("reference_path", [[[0.0, 0.0, 0.0]]], r"expected shape \(n, 3\)"),
        ("goal", [[1.0, 0.0, 0.0]], "expected one"),
        ("goal", [1.0, 0.0], "expected one"),
        ("goal", [1.0, math.nan, 0.0], "non-finite"),
        ("stop_called", 1, "must be a bool"),
        ("shortest_path_length", 0.0, "finite and > 0"),
        ("shortest_path_length", math.nan, "finite and > 0"),
        ("steps_taken", 0, "cannot produce 2 recorded positions"),
        ("steps_taken", 2.0, "must be an int"),
    ],
)
def test_bad_input_names_the_episode_and_the_field(field, value, problem):
    with pytest.raises(MetricsInputError, match=rf"episode 'val_seen/42', field '{field}': .*{problem}") as caught:
        EpisodeTrajectory(**_fields(**{field: value}))
    assert isinstance(caught.value, ValueError)
    assert (caught.value.episode_id, caught.value.field) == ("val_seen/42", field)
    restored = pickle.loads(pickle.dumps(caught.value))
    assert (type(restored), str(restored), restored.field) == (MetricsInputError, str(caught.value), field)


def test_bad_step_positions_name_the_episode():
    with pytest.raises(MetricsInputError, match=r"episode 5, field 'step_positions': is empty"):
        EpisodeTrajectory.from_step_positions(
            5, [], stop_called=True, goal=[0, 0, 0], reference_path=x_axis(0), shortest_path_length=1.0
        )


def test_unknown_dtw_variant_is_refused():
    with pytest.raises(ValueError, match="unknown DTW variant 'dtaidistance'"):
        compute_episode_metrics(EpisodeTrajectory(**_fields()), dtw_variant="dtaidistance")


# --- records, aggregation, table ---------------------------------------------------------------------


def test_records_are_json_serialisable_and_trajectories_round_trip():
    episode = EpisodeTrajectory(**_fields())
    assert EpisodeTrajectory.from_dict(json.loads(json.dumps(episode.to_dict()))).to_dict() == episode.to_dict()
    result = compute_episode_metrics(episode)
    record = json.loads(json.dumps(result.to_dict()))
    assert record["dtw_variant"] == DTW_FASTDTW and record["episode_id"] == "val_seen/42"
    assert EpisodeMetrics(**record) == result
    with pytest.raises(MetricsInputError, match=r"field 'goal': is missing"):
        EpisodeTrajectory.from_dict({k: v for k, v in episode.to_dict().items() if k != "goal"})


def test_aggregation_averages_each_metric_over_episodes():
    goal = [10.0, 0.0, 0.0]
    episodes = [
        # success, straight: SR 1, OS 1, NE 0, SPL 1, nDTW 1, TL 10, 40 steps
        trajectory(x_axis(0, 10), goal=goal, episode_id=1, steps=40),
        # no STOP, ends 5 m short: SR 0, OS 0, NE 5, SPL 0, TL 5, 25 steps
        trajectory(x_axis(0, 5), goal=goal, stop=False, episode_id=2, steps=25),
        # detour success: TL 12 (as in the SPL test), SPL 5/6, 61 steps
        trajectory(
            [[0.0, 0.0, 0.0], [4.0, 0.0, 3.0], [8.0, 0.0, 0.0], [10.0, 0.0, 0.0]], goal=goal, episode_id=3, steps=61
        ),
    ]
    results = [compute_episode_metrics(episode) for episode in episodes]
    summary = aggregate_metrics(results)
    assert summary["episodes"] == 3 and summary["dtw_variant"] == DTW_FASTDTW
    assert set(AVERAGED_METRICS) <= set(summary)
    assert summary["success"] == pytest.approx(2 / 3)
    assert summary["oracle_success"] == pytest.approx(2 / 3)
    assert summary["distance_to_goal"] == pytest.approx(5 / 3)
    assert summary["spl"] == pytest.approx((1 + 0 + 5 / 6) / 3)
    assert summary["path_length"] == pytest.approx(27 / 3)
    assert summary["steps_taken"] == pytest.approx(42.0)
    assert summary["ndtw"] == pytest.approx(1.0)  # each episode is its own reference here
    assert summary["sdtw"] == pytest.approx(2 / 3)
    assert aggregate_metrics(reversed(results)) == summary  # order-independent sums
    json.dumps(summary)

    table = format_metrics_table({"val_unseen": summary})
    header, rule, row = (line.strip("|").split("|") for line in table.splitlines())
    assert set("".join(rule)) <= set("-:")
    cells = dict(zip((cell.strip() for cell in header), (cell.strip() for cell in row)))
    assert cells == {
        "": "val_unseen",
        "Episodes": "3",
        "TL (m)": "9.00",
        "NE (m)": "1.67",
        "OS (%)": "66.67",
        "SR (%)": "66.67",
        "SPL (%)": "61.11",
        "nDTW (%)": "100.00",
        "SDTW (%)": "66.67",
        "Steps": "42.0",
        "DTW": DTW_FASTDTW,
        # Three episodes: any of them may be drawn three times over.
        "SR 95% CI (%)": "0.0-100.0",
        "SPL 95% CI (%)": "0.0-100.0",
    }


def test_the_bootstrap_interval_of_a_rate_is_about_the_binomial_one_and_repeats():
    from fnav_train.evaluate.metrics import bootstrap_interval

    values = [1.0] * 40 + [0.0] * 60
    low, high = bootstrap_interval(values)
    half = 1.96 * (0.4 * 0.6 / 100) ** 0.5  # the normal approximation: 0.096
    assert low == pytest.approx(0.4 - half, abs=0.02) and high == pytest.approx(0.4 + half, abs=0.02)
    assert bootstrap_interval(values) == [low, high] and bootstrap_interval([0.5]) == [0.5, 0.5]


def test_aggregation_refuses_mixed_variants_duplicates_and_nothing():
    episode = EpisodeTrajectory(**_fields())
    fast = compute_episode_metrics(episode)
    exact = compute_episode_metrics(episode, dtw_variant=DTW_EXACT)
    with pytest.raises(ValueError, match="mix DTW variants"):
        aggregate_metrics([fast, exact])
    with pytest.raises(ValueError, match="appears twice"):
        aggregate_metrics([fast, fast])
    with pytest.raises(ValueError, match="no episode results"):
        aggregate_metrics([])
