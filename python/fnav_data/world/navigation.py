"""Moving through a house: VLN-CE's action model, geodesic distances on the free-space grid and
the shortest-path expert.

* **Action model** (VLN-CE): ``MOVE_FORWARD`` 0.25 m along the heading, ``TURN_LEFT`` /
  ``TURN_RIGHT`` 15°, ``STOP``. The agent is a disc of radius 0.1 m; a forward step that would
  bring it closer than that to a wall or object is a collision. With ``sliding`` (Habitat's
  default, which R2R-CE keeps: ``ALLOW_SLIDING: True``) the agent then slides along what it hit:
  it takes the step's component along the wall (the walls are axis-aligned, so the component
  along x or along z, the longer one that is clear); without (RxR-Habitat's rule) it stays where
  it is.
* **Geodesic distance**: two points in line of sight are their Euclidean distance apart; else a
  distance field over the free cells (16-neighbour moves, no corner cutting; within ~1.5% of the
  true shortest path on open floor) joins the cells within 1 m in sight of either end, whose
  straight distances to their end are exact.
* **Expert** (like VLN-CE's shortest-path follower): at every step, the farthest point of the
  grid's shortest path still in sight with 0.3 m clearance is the target; turn (15° at a time)
  until the heading is the one closest to it, step forward, and ``STOP`` within one step
  (0.25 m) of the goal.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from fnav_data._core import FORWARD_STEP_M, MOVE_FORWARD, STOP, TURN_ANGLE_DEG, TURN_LEFT, TURN_RIGHT

from .layout import CELL_M, House

HEADINGS = int(round(360 / TURN_ANGLE_DEG))
AGENT_RADIUS_M = 0.1
EXPERT_CLEARANCE_M = 0.3
STOP_RADIUS_M = 0.25  # one forward step: the follower passes within half a step of the goal
_SIGHT_STEP_M = 0.1
_NEAR_WALL_COST = 4.0
_EXACT_M = 1.0  # geodesic: the grid is left for straight lines this close to either end
# Keep going straight while the wanted heading is within this many headings of the current one
# (hysteresis: no left-right dithering when the target lies between two headings).
_KEEP_HEADING = 1.0

# 16-neighbour moves (dr, dc), cost in cells, and the cells that must be free besides the target.
_MOVES: list[tuple[int, int, float, tuple[tuple[int, int], ...]]] = []
for _dr, _dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
    _MOVES.append((_dr, _dc, 1.0, ()))
for _dr, _dc in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
    _MOVES.append((_dr, _dc, math.sqrt(2), ((_dr, 0), (0, _dc))))
for _dr, _dc in ((1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)):
    _sr, _sc = (1 if _dr > 0 else -1), (1 if _dc > 0 else -1)
    # The straight line to a knight's-move cell crosses two cells: one step along the long axis,
    # then the diagonal.
    _via = ((_sr, 0), (_sr, _dc)) if abs(_dr) == 2 else ((0, _sc), (_dr, _sc))
    _MOVES.append((_dr, _dc, math.sqrt(5), _via))


@dataclass(frozen=True)
class Pose:
    x: float
    z: float
    heading: int  # yaw = heading * 15°, counter-clockwise seen from above (turning left adds one)

    @property
    def yaw(self) -> float:
        return math.radians(TURN_ANGLE_DEG * self.heading)

    def position(self) -> np.ndarray:
        """Habitat's ``[x, y, z]`` (the floor is ``y = 0``)."""
        return np.array([self.x, 0.0, self.z])


def forward_vector(heading: int) -> tuple[float, float]:
    yaw = math.radians(TURN_ANGLE_DEG * heading)
    return -math.sin(yaw), -math.cos(yaw)


def heading_towards(dx: float, dz: float) -> float:
    """The (fractional) heading whose forward vector points along ``(dx, dz)``."""
    return math.degrees(math.atan2(-dx, -dz)) / TURN_ANGLE_DEG


def _shift(array: np.ndarray, dr: int, dc: int, fill) -> np.ndarray:
    """``out[r, c] = array[r + dr, c + dc]`` (``fill`` outside)."""
    out = np.full_like(array, fill)
    rows, columns = array.shape
    out[max(0, -dr):rows - max(0, dr), max(0, -dc):columns - max(0, dc)] = \
        array[max(0, dr):rows - max(0, -dr), max(0, dc):columns - max(0, -dc)]
    return out


class Navigator:
    """Collision checks, geodesic distances and the expert for one house."""

    def __init__(self, house: House, *, cached_fields: int = 64, sliding: bool = False):
        self.house = house
        self.sliding = sliding
        self.blocked = house.blocked()
        self.free = ~self.blocked
        self._fields: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self._cached_fields = cached_fields
        free = self.free
        self._sight_maps: dict[float, np.ndarray] = {}
        self._last_path: tuple[tuple, list] | None = None
        self._descents: dict[tuple[int, int], np.ndarray] = {}
        self._move_costs: dict[bool, list[np.ndarray]] = {}
        centres = np.stack(np.meshgrid(np.arange(free.shape[1]), np.arange(free.shape[0])), axis=-1)
        centres = (centres.reshape(-1, 2) + 0.5) * CELL_M
        roomy = self.clearance_ok(centres, EXPERT_CLEARANCE_M).reshape(free.shape)
        # The expert's paths keep off the walls where they can: leaving a cell closer than the
        # expert's clearance to a wall costs _NEAR_WALL_COST times as much.
        self._weights = {False: np.ones(free.shape), True: np.where(roomy, 1.0, _NEAR_WALL_COST)}
        # Per move, the cells it may start from: it, its target and the cells it crosses are free.
        self._allowed = [
            np.logical_and.reduce([free, _shift(free, dr, dc, False), *(_shift(free, vr, vc, False) for vr, vc in via)])
            for dr, dc, _, via in _MOVES
        ]

    # -- geometry ----------------------------------------------------------------------------

    def clearance_ok(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Per point ``[N, 2]`` (x, z): no blocked cell (or the outside) within ``radius``."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        reach = int(math.ceil(radius / CELL_M))
        rows, columns = self.blocked.shape
        r = np.floor(points[:, 1] / CELL_M).astype(np.int64)
        c = np.floor(points[:, 0] / CELL_M).astype(np.int64)
        ok = (r >= 0) & (r < rows) & (c >= 0) & (c < columns)
        for dr in range(-reach, reach + 1):
            for dc in range(-reach, reach + 1):
                rr, cc = r + dr, c + dc
                inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < columns)
                hit = ~inside | self.blocked[np.clip(rr, 0, rows - 1), np.clip(cc, 0, columns - 1)]
                # Distance from the point to the cell's square.
                nx = np.clip(points[:, 0], cc * CELL_M, (cc + 1) * CELL_M)
                nz = np.clip(points[:, 1], rr * CELL_M, (rr + 1) * CELL_M)
                near = np.hypot(points[:, 0] - nx, points[:, 1] - nz) < radius
                ok &= ~(hit & near)
        return ok

    def _point_clear(self, x: float, z: float, radius: float = AGENT_RADIUS_M) -> bool:
        """``clearance_ok`` for one point, without numpy (the per-step collision check)."""
        rows, columns = self.blocked.shape
        r0, r1 = math.floor((z - radius) / CELL_M), math.floor((z + radius) / CELL_M)
        c0, c1 = math.floor((x - radius) / CELL_M), math.floor((x + radius) / CELL_M)
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if 0 <= r < rows and 0 <= c < columns and not self.blocked[r, c]:
                    continue
                nx = min(max(x, c * CELL_M), (c + 1) * CELL_M)
                nz = min(max(z, r * CELL_M), (r + 1) * CELL_M)
                if math.hypot(x - nx, z - nz) < radius:
                    return False
        return True

    def line_of_sight(self, a: np.ndarray, b: np.ndarray, clearance: float = AGENT_RADIUS_M) -> bool:
        """Whether the straight segment a-b keeps ``clearance`` from every wall and object."""
        return bool(self.in_sight(a, np.asarray(b, dtype=np.float64)[None, :2], clearance)[0])

    def in_sight(self, origin: np.ndarray, targets: np.ndarray, clearance: float, skip_m: float = 0.0) -> np.ndarray:
        """Per target ``[K, 2]``: whether the segment from ``origin`` (less its first ``skip_m``
        metres) keeps ``clearance``; checked every 10 cm or closer on a 10 cm map of the clear
        points (one per clearance, computed once)."""
        origin = np.asarray(origin, dtype=np.float64)[:2]
        targets = np.asarray(targets, dtype=np.float64)
        clear = self._sight_map(clearance)
        lengths = np.hypot(*(targets - origin).T)
        n = max(2, int(math.ceil(float(lengths.max(initial=0.0)) / _SIGHT_STEP_M)) + 1)
        start = np.minimum(1.0, skip_m / np.maximum(lengths, 1e-9))[:, None]
        t = (start + (1.0 - start) * np.linspace(0.0, 1.0, n)[None, :])[..., None]
        points = origin * (1.0 - t) + targets[:, None, :] * t
        r = np.rint(points[..., 1] * (1 / _SIGHT_STEP_M)).astype(np.int64)
        c = np.rint(points[..., 0] * (1 / _SIGHT_STEP_M)).astype(np.int64)
        inside = (r >= 0) & (r < clear.shape[0]) & (c >= 0) & (c < clear.shape[1])
        ok = inside & clear[np.where(inside, r, 0), np.where(inside, c, 0)]
        return ok.all(axis=1)

    def _sight_map(self, clearance: float) -> np.ndarray:
        clear = self._sight_maps.get(clearance)
        if clear is None:
            rows, columns = self.blocked.shape
            zs = np.arange(int(rows * CELL_M / _SIGHT_STEP_M) + 1) * _SIGHT_STEP_M
            xs = np.arange(int(columns * CELL_M / _SIGHT_STEP_M) + 1) * _SIGHT_STEP_M
            grid = np.stack(np.meshgrid(xs, zs), axis=-1).reshape(-1, 2)
            # Half a map step more than asked: a point between two samples is covered too.
            clear = self.clearance_ok(grid, clearance + _SIGHT_STEP_M / 2).reshape(len(zs), len(xs))
            self._sight_maps[clearance] = clear
        return clear

    def cell_of(self, x: float, z: float) -> tuple[int, int]:
        return int(math.floor(z / CELL_M)), int(math.floor(x / CELL_M))

    @staticmethod
    def centre(cell: tuple[int, int]) -> np.ndarray:
        return np.array([(cell[1] + 0.5) * CELL_M, (cell[0] + 0.5) * CELL_M])

    # -- actions -----------------------------------------------------------------------------

    def step(self, pose: Pose, action: int) -> tuple[Pose, bool]:
        """The pose after ``action`` and whether a forward step was blocked."""
        if action == TURN_LEFT:
            return Pose(pose.x, pose.z, (pose.heading + 1) % HEADINGS), False
        if action == TURN_RIGHT:
            return Pose(pose.x, pose.z, (pose.heading - 1) % HEADINGS), False
        if action == MOVE_FORWARD:
            fx, fz = forward_vector(pose.heading)
            moved = self._move(pose, FORWARD_STEP_M * fx, FORWARD_STEP_M * fz)
            if moved is not None:
                return moved, False
            if self.sliding:  # along the wall: the longer clear axis component of the step
                components = sorted(((abs(fx), FORWARD_STEP_M * fx, 0.0), (abs(fz), 0.0, FORWARD_STEP_M * fz)),
                                    key=lambda c: -c[0])
                for size, dx, dz in components:
                    slid = self._move(pose, dx, dz) if size > 1e-9 else None
                    if slid is not None:
                        return slid, True
            return pose, True
        if action == STOP:
            return pose, False
        raise ValueError(f"unknown action {action!r}")

    def _move(self, pose: Pose, dx: float, dz: float) -> Pose | None:
        """``pose`` moved by ``(dx, dz)`` if the end and the midpoint are clear, else None."""
        clear = self._point_clear(pose.x + dx, pose.z + dz) and self._point_clear(pose.x + 0.5 * dx, pose.z + 0.5 * dz)
        if not clear:
            return None
        # float32, as positions are stored in the episode files
        return Pose(float(np.float32(pose.x + dx)), float(np.float32(pose.z + dz)), pose.heading)

    # -- geodesic distance -------------------------------------------------------------------

    def field(self, goal_cell: tuple[int, int], expert: bool = False) -> np.ndarray:
        """Grid distance (metres) of every free cell to ``goal_cell``'s centre; inf if unreachable.
        ``expert=True``: the expert's costs (cells near walls cost more to leave)."""
        if not self.free[goal_cell]:
            raise ValueError(f"{self.house.name}: cell {goal_cell} is not free")
        seeds = np.full(self.free.shape, np.inf)
        seeds[goal_cell] = 0.0
        return self._relaxed(("cell", goal_cell, expert), seeds, expert)

    def _goal_field(self, goal: np.ndarray) -> np.ndarray:
        """Distance of every free cell to the point ``goal``: the cells in its sight (within
        ``_EXACT_M``) start at their straight distance, the rest follow the grid."""
        key = ("point", round(float(goal[0]), 4), round(float(goal[1]), 4))
        cached = self._fields.get(key)
        if cached is not None:
            self._fields.move_to_end(key)
            return cached
        cells, centres = self._cells_near(goal)
        seeds = np.full(self.free.shape, np.inf)
        if len(cells):
            seen = self.in_sight(goal, centres, AGENT_RADIUS_M)
            seeds[cells[seen, 0], cells[seen, 1]] = np.hypot(*(centres[seen] - goal).T)
        if not np.isfinite(seeds).any():
            seeds[self._nearest_free_cell(goal)] = 0.0
        return self._relaxed(key, seeds, False)

    def _cells_near(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Free cells whose centre is within ``_EXACT_M`` of ``point``, and the centres."""
        reach = int(math.ceil(_EXACT_M / CELL_M))
        r, c = self.cell_of(*point)
        rows = np.arange(max(r - reach, 0), min(r + reach + 1, self.free.shape[0]))
        columns = np.arange(max(c - reach, 0), min(c + reach + 1, self.free.shape[1]))
        grid = np.stack(np.meshgrid(rows, columns, indexing="ij"), axis=-1).reshape(-1, 2)
        grid = grid[self.free[grid[:, 0], grid[:, 1]]]
        centres = (grid[:, ::-1] + 0.5) * CELL_M
        near = np.hypot(*(centres - point).T) <= _EXACT_M
        return grid[near], centres[near]

    def _relaxed(self, key, seeds: np.ndarray, expert: bool) -> np.ndarray:
        cached = self._fields.get(key)
        if cached is not None:
            self._fields.move_to_end(key)
            return cached
        rows, columns = self.free.shape
        padded = np.full((rows + 4, columns + 4), np.inf)  # two cells of inf around: knight moves
        distance = padded[2:-2, 2:-2]
        distance[:] = seeds
        step_costs = self._step_costs(expert)
        candidate = np.empty_like(distance)
        while True:
            before = distance.copy()
            # Moves applied one after another, in place: each sees the others' improvements.
            for (dr, dc, _, _), step_cost in zip(_MOVES, step_costs):
                np.add(padded[2 + dr:2 + dr + rows, 2 + dc:2 + dc + columns], step_cost, out=candidate)
                np.minimum(distance, candidate, out=distance)
            if np.array_equal(before, distance):
                break
        distance = distance.copy()
        self._fields[key] = distance
        if len(self._fields) > self._cached_fields:
            self._fields.popitem(last=False)
        return distance

    def geodesic(self, a, b) -> float:
        """Shortest-path distance in metres between two points (``[x, y, z]`` or ``[x, z]``):
        straight when they see each other, else the best way through the grid between a cell in
        sight of ``a`` and one in sight of ``b`` (each end within 1 m measured exactly)."""
        a2, b2 = _xz(a), _xz(b)
        if self.line_of_sight(a2, b2):
            return float(np.hypot(*(a2 - b2)))
        field = self._goal_field(b2)
        cells, centres = self._cells_near(a2)
        if len(cells):
            seen = self.in_sight(a2, centres, AGENT_RADIUS_M)
            if seen.any():
                return float(np.min(field[cells[seen, 0], cells[seen, 1]] + np.hypot(*(centres[seen] - a2).T)))
        cell = self._nearest_free_cell(a2)
        return float(field[cell] + np.hypot(*(self.centre(cell) - a2)))

    def _nearest_free_cell(self, point: np.ndarray) -> tuple[int, int]:
        r, c = self.cell_of(*point)
        for reach in range(0, 3):
            options = [(r + dr, c + dc) for dr in range(-reach, reach + 1) for dc in range(-reach, reach + 1)
                       if 0 <= r + dr < self.free.shape[0] and 0 <= c + dc < self.free.shape[1]
                       and self.free[r + dr, c + dc]]
            if options:
                return min(options, key=lambda cell: (float(np.hypot(*(point - self.centre(cell)))), cell))
        raise ValueError(f"{self.house.name}: ({point[0]:.2f}, {point[1]:.2f}) is not near free space")

    # -- the expert --------------------------------------------------------------------------

    def _step_costs(self, expert: bool) -> list[np.ndarray]:
        """Per move, what it costs to take it from each cell (inf where it is not allowed)."""
        costs = self._move_costs.get(expert)
        if costs is None:
            weight = self._weights[expert] * CELL_M
            costs = [np.where(allowed, cost * weight, np.inf)
                     for (_, _, cost, _), allowed in zip(_MOVES, self._allowed)]
            self._move_costs[expert] = costs
        return costs

    def _descent(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """Per cell, the flat index of the next cell down the expert's field (-1: none)."""
        cached = self._descents.get(goal_cell)
        if cached is not None:
            return cached
        field = self.field(goal_cell, expert=True)
        rows, columns = field.shape
        best = np.full(field.shape, np.inf)
        target = np.full(field.shape, -1, dtype=np.int64)
        flat = np.arange(rows * columns).reshape(rows, columns)
        for (dr, dc, cost, _), allowed in zip(_MOVES, self._allowed):
            neighbour = _shift(field, dr, dc, np.inf)
            value = np.where(allowed & (neighbour < field), neighbour + cost * self._weights[True] * CELL_M, np.inf)
            better = value < best
            best = np.where(better, value, best)
            target = np.where(better, _shift(flat, dr, dc, -1), target)
        self._descents[goal_cell] = target
        if len(self._descents) > self._cached_fields:
            self._descents.pop(next(iter(self._descents)))
        return target

    def grid_path(self, start_cell: tuple[int, int], goal_cell: tuple[int, int]) -> list[tuple[int, int]]:
        """The expert's cells from start to goal, each step down its distance field."""
        if not np.isfinite(self.field(goal_cell, expert=True)[start_cell]):
            raise ValueError(f"{self.house.name}: no path from {start_cell} to {goal_cell}")
        descent = self._descent(goal_cell)
        columns = self.free.shape[1]
        path = [start_cell]
        while path[-1] != goal_cell:
            following = int(descent[path[-1]])
            if following < 0:
                raise ValueError(f"{self.house.name}: the distance field has no descent at {path[-1]}")
            path.append(divmod(following, columns))
        return path

    def next_waypoint(self, here: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The farthest point of the expert's grid path from ``here`` still in sight with the
        expert's clearance (the goal itself once it is in sight)."""
        cells = self._expert_path(self.cell_of(*here), self.cell_of(*goal))
        # Every other cell is candidate enough (0.5 m apart at most) and halves the checks.
        points = np.array([self.centre(cell) for cell in cells[2:-1:2]] + [np.asarray(goal, dtype=np.float64)])
        agent = self.in_sight(here, points, AGENT_RADIUS_M)
        for clearance in (EXPERT_CLEARANCE_M, AGENT_RADIUS_M):
            # From beside a wall the first stretch cannot keep the clearance; it has the agent's.
            visible = agent & self.in_sight(here, points, clearance, skip_m=clearance)
            first_hidden = len(points) if visible.all() else int(np.argmin(visible))
            if first_hidden > 0:
                return points[first_hidden - 1]
        return points[0]

    def _expert_path(self, start_cell: tuple[int, int], goal_cell: tuple[int, int]) -> list[tuple[int, int]]:
        key = (start_cell, goal_cell)
        if self._last_path is None or self._last_path[0] != key:
            self._last_path = (key, self.grid_path(start_cell, goal_cell))
        return self._last_path[1]

    def expert_action(self, pose: Pose, goal, previous: int | None = None) -> int:
        """The expert's next action from ``pose`` (``previous``: the action before it, which
        decides whether a forward run keeps its heading): STOP within ``STOP_RADIUS_M`` of the
        goal, else a turn towards the next waypoint of the shortest path, else forward. From any
        pose, so it labels the states a policy visits (DAgger) as it drives the expert's routes."""
        goal = _xz(goal)
        here = np.array([pose.x, pose.z])
        if float(np.hypot(*(goal - here))) < STOP_RADIUS_M:
            return STOP
        dx, dz = self.next_waypoint(here, goal) - here
        turn = (heading_towards(dx, dz) - pose.heading + HEADINGS / 2) % HEADINGS - HEADINGS / 2
        if abs(turn) < (_KEEP_HEADING if previous == MOVE_FORWARD else 0.5):
            return MOVE_FORWARD
        return TURN_LEFT if turn > 0 else TURN_RIGHT

    def expert(self, start: Pose, goal, max_actions: int = 400) -> tuple[list[int], list[Pose]]:
        """The expert's actions (ending in STOP) and the poses: the start, then one after each
        action (STOP included)."""
        goal = _xz(goal)
        pose, poses, actions = start, [start], []
        while len(actions) < max_actions:
            here = np.array([pose.x, pose.z])
            action = self.expert_action(pose, goal, actions[-1] if actions else None)
            if action == STOP:
                actions.append(STOP)
                poses.append(pose)
                return actions, poses
            pose, collided = self.step(pose, action)
            if collided:
                raise ExpertFailure(f"collision at ({here[0]:.2f}, {here[1]:.2f})")
            actions.append(action)
            poses.append(pose)
        raise ExpertFailure(f"no STOP within {max_actions} actions")


class ExpertFailure(RuntimeError):
    """The follower could not reach the goal (the generator draws another episode)."""


def _xz(point) -> np.ndarray:
    p = np.asarray(point, dtype=np.float64).ravel()
    if p.size == 3:
        return p[[0, 2]]
    if p.size == 2:
        return p
    raise ValueError(f"a point is [x, y, z] or [x, z], got {point!r}")
