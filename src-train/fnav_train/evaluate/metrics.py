"""VLN-CE episode metrics from recorded trajectories, defined as VLN-CE's Habitat measures define them.

What each number must equal (VLN-CE ``habitat_extensions/measures.py`` plus habitat-lab's
``DistanceToGoal``/``Success``/``SPL`` in ``habitat/tasks/nav/nav.py``):

- Recorded positions: the start, then every position that differs (exact comparison) from the last
  recorded one, as VLN-CE's ``NDTW`` measure records them. A turn or a blocked step adds none.
  ``recorded_positions`` builds them from per-step positions.
- NE (``distance_to_goal``): distance from the final position to the goal.
- SR (``success``): STOP was called AND NE < 3 m (strictly; 3.0 m is a failure).
- OS (``oracle_success``): some recorded position (the start included) has distance < 3 m.
- TL (``path_length``): the sum of *Euclidean* distances between consecutive positions, as both
  VLN-CE's ``PathLength`` and habitat-lab's ``SPL`` accumulate it (not geodesic).
- SPL: ``SR * l* / max(l*, TL)`` with ``l*`` the geodesic start-goal distance.
- nDTW: ``exp(-DTW(recorded positions, reference) / (len(reference) * 3 m))``, DTW over
  Euclidean point distances. VLN-CE's reference is the ground-truth ``locations`` of
  ``{split}_gt.json.gz`` (start + one point per forward step, ~40 points in R2R), not the episode's
  ``reference_path`` waypoints (~6): pass the former to reproduce published numbers.
- SDTW: ``SR * nDTW``. Steps (``steps_taken``): actions taken, STOP included.

DTW comes in two variants and every result names the one it used:

- ``"fastdtw"`` (``DTW_FASTDTW``, VLN-CE's default ``FDTW: True``): the value that the ``fastdtw``
  package (0.3.4, its pure-Python ``fastdtw/fastdtw.py``) returns for
  ``fastdtw(path, reference, dist=euclidean)`` with its default radius 1, reimplemented here
  (coarsen by averaging pairs, recurse, widen the coarse path by the radius, DTW restricted to that
  window, same tie-breaking), so it agrees on every input. The package's optional compiled
  extension, used instead where pip could build it, breaks ties the other way and widens the last
  row of odd-length inputs a little more: it can differ in rare cases, by a tiny amount.
- ``"exact"`` (``DTW_EXACT``): full dynamic programming, as some newer toolkits report.

The goal distance comes from the caller (a simulator's or a grid's geodesic); Euclidean is the
fallback. This module never imports a simulator.

Why one module of ~630 lines: every metric reads the same validated episode record (one
``MetricsInputError`` for all), and the two DTW variants are nDTW/SDTW's inner loops; split, each
part would import the other's record and error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from fnav_data.conventions import GOAL_RADIUS_M
from fnav_train.errors import FnavTrainError

#: VLN-CE's SUCCESS_DISTANCE for R2R-CE and RxR-CE (success, oracle success, nDTW scale).
#: The ``fastdtw`` package's DTW approximation with its default radius (VLN-CE's choice).
DTW_FASTDTW = "fastdtw"
#: Exact DTW by full dynamic programming.
DTW_EXACT = "exact"
DTW_VARIANTS: tuple[str, ...] = (DTW_FASTDTW, DTW_EXACT)
#: ``fastdtw.fastdtw``'s default radius; VLN-CE does not pass one.
FASTDTW_RADIUS = 1
#: Positions, goals and reference points are (x, y, z) in metres.
POSITION_DIM = 3
#: The per-episode numbers that ``aggregate_metrics`` averages (VLN-CE's measure names).
AVERAGED_METRICS: tuple[str, ...] = (
    "success",
    "oracle_success",
    "distance_to_goal",
    "spl",
    "ndtw",
    "sdtw",
    "path_length",
    "steps_taken",
)

#: ``distance(a, b) -> metres`` between two points given as float64 arrays of shape (3,).
DistanceFn = Callable[[np.ndarray, np.ndarray], float]

EpisodeId = str | int


class MetricsInputError(FnavTrainError, ValueError):
    """A trajectory cannot be scored: names the episode, the field and what is wrong with it."""

    def __init__(self, episode_id: EpisodeId | None, field: str, problem: str):
        self.episode_id = episode_id
        self.field = field
        self.problem = problem
        where = f"episode {episode_id!r}, " if episode_id is not None else ""
        super().__init__(f"{where}field {field!r}: {problem}")

    def __reduce__(self):
        # DataLoader workers and process pools send errors through pickle.
        return (type(self), (self.episode_id, self.field, self.problem))


# --------------------------------------------------------------------------------------------
# Point distances
# --------------------------------------------------------------------------------------------


def euclidean_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Euclidean distance with VLN-CE's arithmetic: ``np.linalg.norm(b - a)`` is the square root of
    the dot product (BLAS ``ddot``, possibly fused multiply-adds), and so is this, bit for bit."""
    difference = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
    return math.sqrt(float(np.dot(difference, difference)))


def _euclidean_rows(differences: np.ndarray) -> np.ndarray:
    """Norms of many difference vectors at once, bit-identical to ``euclidean_distance``: a stacked
    ``(1, d) @ (d, 1)`` matmul runs numpy's dot kernel, unlike ``einsum`` or ``(d * d).sum()``,
    which round differently in ~10% of cases and would flip DTW tie-breaks."""
    differences = np.ascontiguousarray(differences, dtype=np.float64)
    squared = np.matmul(differences[:, None, :], differences[:, :, None])[:, 0, 0]
    return np.sqrt(squared)


# --------------------------------------------------------------------------------------------
# DTW
# --------------------------------------------------------------------------------------------

_FROM_ABOVE, _FROM_LEFT, _FROM_DIAGONAL = 0, 1, 2


def _as_sequence(points: Any, name: str) -> np.ndarray:
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: not an array of numbers ({error})") from None
    if array.ndim != 2 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{name}: expected a non-empty (n, d) array of points, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: holds non-finite coordinates")
    return array


def _band_distances(
    path: np.ndarray,
    reference: np.ndarray,
    lows: Sequence[int],
    highs: Sequence[int],
    point_distance: DistanceFn | None,
) -> list[list[float]]:
    """Point distances of the window cells, one list per path row (columns lows[i]..highs[i])."""
    widths = np.asarray(highs, dtype=np.int64) - np.asarray(lows, dtype=np.int64) + 1
    rows = np.repeat(np.arange(len(widths)), widths)
    starts = np.cumsum(widths) - widths
    columns = np.arange(int(widths.sum())) - np.repeat(starts - np.asarray(lows, dtype=np.int64), widths)
    if point_distance is None:
        # VLN-CE's euclidean_distance(path point, reference point) is norm(reference - path).
        flat = _euclidean_rows(reference[columns] - path[rows]).tolist()
    else:
        flat = [float(point_distance(path[i], reference[j])) for i, j in zip(rows.tolist(), columns.tolist())]
        if not all(math.isfinite(d) and d >= 0.0 for d in flat):
            raise ValueError("point_distance returned a negative or non-finite distance")
    ends = np.cumsum(widths).tolist()
    return [flat[start:end] for start, end in zip(starts.tolist(), ends)]


def _dtw_in_window(
    path: np.ndarray,
    reference: np.ndarray,
    lows: Sequence[int],
    highs: Sequence[int],
    point_distance: DistanceFn | None,
) -> tuple[float, list[tuple[int, int]]]:
    """DTW cost and warping path with every path row i restricted to reference columns
    lows[i]..highs[i]. Ties go to the cell above, then the left, then the diagonal, and the sums
    (not the predecessors) are compared: the ``fastdtw`` package's ``min(..., key=...)`` order,
    which decides the warping path and therefore the next finer window."""
    n, m = len(path), len(reference)
    distances = _band_distances(path, reference, lows, highs, point_distance)
    inf = math.inf
    # previous[j + 1] is the cost of (i - 1, j); index 0 is the virtual column before the first.
    previous = [0.0] + [inf] * m
    moves: list[bytearray] = []
    for i in range(n):
        current = [inf] * (m + 1)
        low = lows[i]
        row_distances = distances[i]
        row_moves = bytearray(len(row_distances))
        for k, step in enumerate(row_distances):
            j = low + k + 1
            from_above = previous[j] + step
            from_left = current[j - 1] + step
            from_diagonal = previous[j - 1] + step
            if from_above <= from_left and from_above <= from_diagonal:
                current[j] = from_above
                row_moves[k] = _FROM_ABOVE
            elif from_left <= from_diagonal:
                current[j] = from_left
                row_moves[k] = _FROM_LEFT
            else:
                current[j] = from_diagonal
                row_moves[k] = _FROM_DIAGONAL
        moves.append(row_moves)
        previous = current
    total = previous[m]
    if not math.isfinite(total):
        raise RuntimeError("DTW window does not connect the first and last points (a bug in this module)")
    warping: list[tuple[int, int]] = []
    i, j = n - 1, m - 1
    while i >= 0 and j >= 0:
        warping.append((i, j))
        move = moves[i][j - lows[i]]
        if move == _FROM_ABOVE:
            i -= 1
        elif move == _FROM_LEFT:
            j -= 1
        else:
            i, j = i - 1, j - 1
    warping.reverse()
    return total, warping


def _window_around(coarse_warping: list[tuple[int, int]], n: int, m: int, radius: int) -> tuple[list[int], list[int]]:
    """Per fine row, the column range of the coarse warping path widened by ``radius`` coarse cells in
    every direction and projected to the 2x finer grid. Each fine row's cells form one interval
    (the coarse path is monotone and connected), so an interval per row is the package's set."""
    coarse_rows = coarse_warping[-1][0] + 1
    path_low = [m] * coarse_rows
    path_high = [-1] * coarse_rows
    for ci, cj in coarse_warping:
        path_low[ci] = min(path_low[ci], cj)
        path_high[ci] = max(path_high[ci], cj)
    lows: list[int] = []
    highs: list[int] = []
    for i in range(n):
        coarse_row = i // 2
        first = max(0, coarse_row - radius)
        last = min(coarse_rows - 1, coarse_row + radius)
        low = 2 * (min(path_low[first : last + 1]) - radius)
        high = 2 * (max(path_high[first : last + 1]) + radius) + 1
        lows.append(max(low, 0))
        highs.append(min(high, m - 1))
    return lows, highs


def _halve(points: np.ndarray) -> np.ndarray:
    """Average neighbouring pairs; an odd last point is dropped (the package's coarsening)."""
    even = len(points) - len(points) % 2
    return (points[0:even:2] + points[1:even:2]) / 2


def _fastdtw(
    path: np.ndarray, reference: np.ndarray, radius: int, point_distance: DistanceFn | None
) -> tuple[float, list[tuple[int, int]]]:
    n, m = len(path), len(reference)
    if n < radius + 2 or m < radius + 2:
        return _dtw_in_window(path, reference, [0] * n, [m - 1] * n, point_distance)
    _, coarse_warping = _fastdtw(_halve(path), _halve(reference), radius, point_distance)
    lows, highs = _window_around(coarse_warping, n, m, radius)
    return _dtw_in_window(path, reference, lows, highs, point_distance)


def fastdtw_distance(
    path: Any, reference: Any, *, radius: int = FASTDTW_RADIUS, point_distance: DistanceFn | None = None
) -> float:
    """What ``fastdtw.fastdtw(path, reference, radius=radius, dist=...)[0]`` returns (the package's
    pure-Python implementation), without importing it. ``point_distance(path_point, reference_point)``
    defaults to VLN-CE's Euclidean distance. ``path`` and ``reference`` are (n, d) arrays."""
    path = _as_sequence(path, "path")
    reference = _as_sequence(reference, "reference")
    if path.shape[1] != reference.shape[1]:
        raise ValueError(f"path has {path.shape[1]}-d points but reference has {reference.shape[1]}-d points")
    if isinstance(radius, bool) or not isinstance(radius, int) or radius < 1:
        # The package itself fails on odd lengths at radius 0 (a fine row without window cells).
        raise ValueError(f"radius must be an integer >= 1, got {radius!r}")
    return _fastdtw(path, reference, radius, point_distance)[0]


def exact_dtw_distance(path: Any, reference: Any, *, point_distance: DistanceFn | None = None) -> float:
    """Exact DTW (full dynamic programming; equals ``fastdtw.dtw(path, reference, dist=...)[0]``)."""
    path = _as_sequence(path, "path")
    reference = _as_sequence(reference, "reference")
    if path.shape[1] != reference.shape[1]:
        raise ValueError(f"path has {path.shape[1]}-d points but reference has {reference.shape[1]}-d points")
    n, m = len(path), len(reference)
    return _dtw_in_window(path, reference, [0] * n, [m - 1] * n, point_distance)[0]


def dtw_distance(
    path: Any, reference: Any, *, variant: str = DTW_FASTDTW, point_distance: DistanceFn | None = None
) -> float:
    """DTW between a path and a reference with the named variant (``DTW_VARIANTS``)."""
    if variant == DTW_FASTDTW:
        return fastdtw_distance(path, reference, point_distance=point_distance)
    if variant == DTW_EXACT:
        return exact_dtw_distance(path, reference, point_distance=point_distance)
    raise ValueError(f"unknown DTW variant {variant!r}; choose one of {DTW_VARIANTS}")


# --------------------------------------------------------------------------------------------
# Episode input
# --------------------------------------------------------------------------------------------


def _points(value: Any, episode_id: EpisodeId | None, field: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise MetricsInputError(episode_id, field, f"not a list of {POSITION_DIM}-d points ({error})") from None
    if array.size == 0:
        raise MetricsInputError(episode_id, field, "is empty")
    if array.ndim != 2 or array.shape[1] != POSITION_DIM:
        raise MetricsInputError(
            episode_id, field, f"expected shape (n, {POSITION_DIM}) (a list of [x, y, z]), got {array.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if bad.size:
        raise MetricsInputError(episode_id, field, f"point {int(bad[0])} has a non-finite coordinate")
    array.setflags(write=False)
    return array


def _point(value: Any, episode_id: EpisodeId, field: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise MetricsInputError(episode_id, field, f"not an [x, y, z] point ({error})") from None
    if array.shape != (POSITION_DIM,):
        raise MetricsInputError(episode_id, field, f"expected one [x, y, z] point, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise MetricsInputError(episode_id, field, "has a non-finite coordinate")
    array.setflags(write=False)
    return array


def _unchanged_steps(points: np.ndarray) -> np.ndarray:
    """Indices k >= 1 whose point equals point k-1 (exact comparison, as VLN-CE's list ``==``)."""
    return np.flatnonzero((points[1:] == points[:-1]).all(axis=1)) + 1


def recorded_positions(step_positions: Any, *, episode_id: EpisodeId | None = None) -> np.ndarray:
    """The positions VLN-CE records from per-step positions (start first, then the position after
    each action): the start, then every position that differs from the last one recorded."""
    return _drop_unchanged(_points(step_positions, episode_id, "step_positions"))


def _drop_unchanged(points: np.ndarray) -> np.ndarray:
    keep = np.ones(len(points), dtype=bool)
    keep[_unchanged_steps(points)] = False
    recorded = points[keep]
    recorded.setflags(write=False)
    return recorded


@dataclass(frozen=True)
class EpisodeTrajectory:
    """One finished episode, as the metrics need it (validated on construction).

    ``positions``: recorded positions, start first, a new one only when the agent moved
    (``recorded_positions`` / ``from_step_positions`` build them). ``reference_path``: the points
    nDTW compares against; for VLN-CE numbers, the ground-truth ``locations`` of
    ``{split}_gt.json.gz``. ``shortest_path_length``: l*, the geodesic start-goal distance
    (``info.geodesic_distance``). ``steps_taken``: actions taken, STOP included.
    """

    episode_id: EpisodeId
    positions: np.ndarray
    stop_called: bool
    goal: np.ndarray
    reference_path: np.ndarray
    shortest_path_length: float
    steps_taken: int

    def __post_init__(self) -> None:
        episode_id = self.episode_id
        if isinstance(episode_id, bool) or not isinstance(episode_id, str | int):
            raise MetricsInputError(None, "episode_id", f"must be a str or an int, got {episode_id!r}")
        positions = _points(self.positions, episode_id, "positions")
        unchanged = _unchanged_steps(positions)
        if unchanged.size:
            raise MetricsInputError(
                episode_id,
                "positions",
                f"position {int(unchanged[0])} repeats the one before; positions are recorded only when "
                "they change (build them with recorded_positions() or EpisodeTrajectory.from_step_positions())",
            )
        goal = _point(self.goal, episode_id, "goal")
        reference = _points(self.reference_path, episode_id, "reference_path")
        if not isinstance(self.stop_called, bool | np.bool_):
            raise MetricsInputError(episode_id, "stop_called", f"must be a bool, got {self.stop_called!r}")
        try:
            shortest = float(self.shortest_path_length)
        except (TypeError, ValueError):
            raise MetricsInputError(
                episode_id, "shortest_path_length", f"must be a number, got {self.shortest_path_length!r}"
            ) from None
        if not math.isfinite(shortest) or shortest <= 0.0:
            # SPL divides by max(l*, l); an l* of 0 or inf means the episode or the navmesh is wrong.
            raise MetricsInputError(episode_id, "shortest_path_length", f"must be finite and > 0, got {shortest!r}")
        steps = self.steps_taken
        if isinstance(steps, bool) or not isinstance(steps, int | np.integer):
            raise MetricsInputError(episode_id, "steps_taken", f"must be an int, got {steps!r}")
        if steps < len(positions) - 1:
            raise MetricsInputError(
                episode_id,
                "steps_taken",
                f"{int(steps)} actions cannot produce {len(positions)} recorded positions (each move is one action)",
            )
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "reference_path", reference)
        object.__setattr__(self, "stop_called", bool(self.stop_called))
        object.__setattr__(self, "shortest_path_length", shortest)
        object.__setattr__(self, "steps_taken", int(steps))

    @classmethod
    def from_step_positions(
        cls,
        episode_id: EpisodeId,
        step_positions: Any,
        *,
        stop_called: bool,
        goal: Any,
        reference_path: Any,
        shortest_path_length: float,
    ) -> EpisodeTrajectory:
        """From one position per step: ``step_positions[0]`` is the start, ``step_positions[k]`` the
        position after action k (STOP included), so ``steps_taken = len(step_positions) - 1``."""
        points = _points(step_positions, episode_id, "step_positions")
        return cls(
            episode_id=episode_id,
            positions=_drop_unchanged(points),
            stop_called=stop_called,
            goal=goal,
            reference_path=reference_path,
            shortest_path_length=shortest_path_length,
            steps_taken=len(points) - 1,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; ``EpisodeTrajectory.from_dict`` reads it back."""
        return {
            "episode_id": self.episode_id,
            "positions": self.positions.tolist(),
            "stop_called": self.stop_called,
            "goal": self.goal.tolist(),
            "reference_path": self.reference_path.tolist(),
            "shortest_path_length": self.shortest_path_length,
            "steps_taken": self.steps_taken,
        }

    @classmethod
    def from_dict(cls, record: Mapping[str, Any]) -> EpisodeTrajectory:
        fields = ("episode_id", "positions", "stop_called", "goal", "reference_path", "shortest_path_length")
        episode_id = record.get("episode_id")
        for name in (*fields, "steps_taken"):
            if name not in record:
                raise MetricsInputError(episode_id, name, "is missing from the record")
        return cls(**{name: record[name] for name in (*fields, "steps_taken")})


# --------------------------------------------------------------------------------------------
# Episode metrics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's VLN-CE metrics (names as VLN-CE's measures; NE is ``distance_to_goal``)."""

    episode_id: EpisodeId
    success: float
    oracle_success: float
    distance_to_goal: float
    spl: float
    ndtw: float
    sdtw: float
    path_length: float
    steps_taken: int
    dtw_variant: str
    dtw_distance: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _goal_distance(
    distance: DistanceFn, position: np.ndarray, goal: np.ndarray, episode_id: EpisodeId
) -> float:
    value = float(distance(position, goal))
    if not math.isfinite(value) or value < 0.0:
        # Habitat's geodesic is inf for an unreachable goal: a wrong scene or navmesh, not a score.
        raise MetricsInputError(
            episode_id, "distance", f"returned {value!r} from {position.tolist()} to the goal; expected finite >= 0"
        )
    return value


def compute_episode_metrics(
    trajectory: EpisodeTrajectory,
    *,
    distance: DistanceFn | None = None,
    dtw_variant: str = DTW_FASTDTW,
    dtw_point_distance: DistanceFn | None = None,
) -> EpisodeMetrics:
    """VLN-CE metrics of one episode.

    ``distance(position, goal)`` gives NE, SR and OS (VLN-CE: the simulator's geodesic); None means
    Euclidean. ``dtw_point_distance(path_point, reference_point)`` is DTW's point distance; None
    means Euclidean, VLN-CE's. Path length is always Euclidean, as in VLN-CE.
    """
    if dtw_variant not in DTW_VARIANTS:
        raise ValueError(f"unknown DTW variant {dtw_variant!r}; choose one of {DTW_VARIANTS}")
    episode_id = trajectory.episode_id
    goal_distance = distance if distance is not None else euclidean_distance
    positions = trajectory.positions

    distance_to_goal = _goal_distance(goal_distance, positions[-1], trajectory.goal, episode_id)
    success = 1.0 if trajectory.stop_called and distance_to_goal < GOAL_RADIUS_M else 0.0
    oracle_success = 0.0
    for position in positions:
        if _goal_distance(goal_distance, position, trajectory.goal, episode_id) < GOAL_RADIUS_M:
            oracle_success = 1.0
            break

    path_length = 0.0
    for step in _euclidean_rows(positions[1:] - positions[:-1]).tolist():
        path_length += step  # accumulated step by step, as Habitat's PathLength and SPL do
    shortest = trajectory.shortest_path_length
    spl = success * (shortest / max(shortest, path_length))

    try:
        dtw = dtw_distance(positions, trajectory.reference_path, variant=dtw_variant, point_distance=dtw_point_distance)
    except ValueError as error:
        raise MetricsInputError(episode_id, "dtw_point_distance", str(error)) from None
    ndtw = float(np.exp(-dtw / (len(trajectory.reference_path) * GOAL_RADIUS_M)))

    return EpisodeMetrics(
        episode_id=episode_id,
        success=success,
        oracle_success=oracle_success,
        distance_to_goal=distance_to_goal,
        spl=spl,
        ndtw=ndtw,
        sdtw=success * ndtw,
        path_length=path_length,
        steps_taken=trajectory.steps_taken,
        dtw_variant=dtw_variant,
        dtw_distance=dtw,
    )


# --------------------------------------------------------------------------------------------
# Aggregation and display
# --------------------------------------------------------------------------------------------


def aggregate_metrics(results: Iterable[EpisodeMetrics]) -> dict[str, Any]:
    """Mean of each of ``AVERAGED_METRICS`` over the episodes, with ``episodes`` (the count),
    ``dtw_variant`` and ``intervals`` (the 95% bootstrap interval of each of ``INTERVAL_METRICS``).
    Sums are exact (``math.fsum``) and the bootstrap resamples in episode-id order, so the order
    of episodes does not matter."""
    results = list(results)
    if not results:
        raise ValueError("no episode results to aggregate")
    variants = sorted({result.dtw_variant for result in results})
    if len(variants) > 1:
        raise ValueError(f"episode results mix DTW variants {variants}; nDTW/SDTW means would be meaningless")
    seen: set[EpisodeId] = set()
    for result in results:
        if result.episode_id in seen:
            raise ValueError(f"episode {result.episode_id!r} appears twice; each episode counts once")
        seen.add(result.episode_id)
    count = len(results)
    summary: dict[str, Any] = {"episodes": count, "dtw_variant": variants[0]}
    for name in AVERAGED_METRICS:
        summary[name] = math.fsum(float(getattr(result, name)) for result in results) / count
    # In episode-id order, so the resampling does not depend on the order results came in.
    ordered = sorted(results, key=lambda result: (type(result.episode_id).__name__, str(result.episode_id)))
    summary["intervals"] = {name: bootstrap_interval([float(getattr(result, name)) for result in ordered])
                            for name in INTERVAL_METRICS}
    return summary


#: Metrics whose 95% bootstrap interval a summary carries (``summary["intervals"][name]``).
INTERVAL_METRICS = ("success", "spl", "ndtw")
BOOTSTRAP_RESAMPLES = 2000


def bootstrap_interval(values: list[float], level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                       seed: int = 0) -> list[float]:
    """The percentile bootstrap interval of the mean of ``values`` (episodes resampled with
    replacement, ``resamples`` times, from a fixed seed: the same values give the same interval)."""
    import numpy as np

    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        raise ValueError("no values to bootstrap")
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, data.size, size=(resamples, data.size))].mean(axis=1)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return [float(low), float(high)]


# (summary key, column header, scale, decimals): rates as percentages, as VLN papers print them.
_TABLE_COLUMNS: tuple[tuple[str, str, float, int], ...] = (
    ("path_length", "TL (m)", 1.0, 2),
    ("distance_to_goal", "NE (m)", 1.0, 2),
    ("oracle_success", "OS (%)", 100.0, 2),
    ("success", "SR (%)", 100.0, 2),
    ("spl", "SPL (%)", 100.0, 2),
    ("ndtw", "nDTW (%)", 100.0, 2),
    ("sdtw", "SDTW (%)", 100.0, 2),
    ("steps_taken", "Steps", 1.0, 1),
)


def format_metrics_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """A Markdown table (readable as plain text), one row per named summary from
    ``aggregate_metrics``, e.g. ``format_metrics_table({"val_unseen": summary})``."""
    if not summaries:
        raise ValueError("no summaries to format")
    intervals = all("intervals" in summary for summary in summaries.values())
    header = ["", "Episodes", *(title for _, title, _, _ in _TABLE_COLUMNS), "DTW"]
    if intervals:
        header += ["SR 95% CI (%)", "SPL 95% CI (%)"]
    rows = []
    for label, summary in summaries.items():
        missing = [key for key in ("episodes", "dtw_variant", *AVERAGED_METRICS) if key not in summary]
        if missing:
            raise ValueError(f"summary {label!r} lacks {missing}; build it with aggregate_metrics()")
        cells = [str(label), str(summary["episodes"])]
        cells += [f"{float(summary[key]) * scale:.{decimals}f}" for key, _, scale, decimals in _TABLE_COLUMNS]
        cells.append(str(summary["dtw_variant"]))
        if intervals:
            intervals = summary["intervals"]
            cells += ["{:.1f}-{:.1f}".format(*(100 * v for v in intervals[key])) for key in ("success", "spl")]
        rows.append(cells)
    widths = [max(len(row[k]) for row in (header, *rows)) for k in range(len(header))]

    def line(cells: list[str]) -> str:
        # The label column reads left-aligned, the numbers right-aligned (also in plain text).
        padded = [cell.rjust(width) if k else cell.ljust(width) for k, (cell, width) in enumerate(zip(cells, widths))]
        return "| " + " | ".join(padded) + " |"

    rule = "|" + "|".join("-" * (width + 1) + ":" if k else "-" * (width + 2) for k, width in enumerate(widths)) + "|"
    return "\n".join([line(header), rule, *(line(row) for row in rows)])
