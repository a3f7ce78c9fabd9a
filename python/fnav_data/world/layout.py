"""Procedural floor plans: rooms off a hallway, doors, coloured walls and landmark objects.

A house is a grid of square cells (``CELL_M`` = 0.25 m). A cell is a wall or free; free cells
belong to a room, the hallway, or a doorway. The layout is a row of rooms, a hallway across the
whole house, and another row of rooms (``rooms=(2, 3)``: two rows of three); every room has a
door to the hallway and, sometimes, one to its neighbour. Room kinds (kitchen, bedroom, ...) and
landmark objects (red sofa, blue cabinet, ...) have a fixed look everywhere, so an instruction
that names them can be grounded in the pixels of a house never seen in training.

World coordinates are Habitat's: ``x`` east, ``y`` up, ``z`` south; the floor is ``y = 0`` and
cell ``(row, column)`` spans ``x in [column, column + 1) * CELL_M`` and ``z in [row, row + 1) *
CELL_M``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CELL_M = 0.25
WALL_HEIGHT_M = 2.5
DOOR_CELLS = 4  # 1 m doorways

#: Room kinds: (name, wall RGB, floor RGB, wall stripe period in metres). Fixed for every house.
ROOM_KINDS: tuple[tuple[str, tuple[int, int, int], tuple[int, int, int], float], ...] = (
    ("kitchen", (232, 214, 96), (176, 176, 170), 0.25),
    ("bedroom", (120, 150, 220), (150, 110, 80), 0.5),
    ("bathroom", (110, 205, 200), (225, 225, 232), 0.125),
    ("living room", (205, 120, 90), (125, 85, 60), 1.0),
    ("office", (150, 150, 150), (90, 100, 120), 0.5),
    ("dining room", (170, 100, 170), (160, 120, 90), 0.25),
    ("laundry room", (235, 235, 235), (120, 140, 120), 1.0),
    ("library", (90, 140, 90), (110, 70, 50), 0.125),
)
HALLWAY = ("hallway", (215, 200, 170), (100, 95, 90), 2.0)
DOOR_FRAME_RGB = (110, 70, 35)

#: Landmark objects: (name, RGB, footprint cells (rows, columns), height m).
OBJECT_KINDS: tuple[tuple[str, tuple[int, int, int], tuple[int, int], float], ...] = (
    ("red sofa", (200, 30, 30), (2, 3), 0.8),
    ("blue cabinet", (30, 60, 200), (2, 2), 1.8),
    ("green plant", (40, 170, 50), (1, 1), 1.2),
    ("yellow lamp", (250, 220, 20), (1, 1), 1.6),
    ("white table", (245, 245, 245), (3, 3), 0.75),
    ("black piano", (25, 25, 25), (2, 3), 1.1),
    ("orange chair", (245, 130, 20), (2, 2), 0.9),
    ("purple bookshelf", (130, 40, 160), (1, 3), 2.0),
)

WALL = -1  # room index of wall cells
DOORWAY = -2  # room index of doorway cells


@dataclass(frozen=True)
class Room:
    name: str  # the kind's name ("kitchen"); unique within a house
    kind: int  # index into ROOM_KINDS, or -1 for the hallway
    bounds: tuple[int, int, int, int]  # row0, col0, row1, col1 (exclusive) of the interior


@dataclass(frozen=True)
class PlacedObject:
    name: str
    kind: int  # index into OBJECT_KINDS
    room: int  # index into House.rooms
    bounds: tuple[int, int, int, int]  # row0, col0, row1, col1 (exclusive)

    @property
    def height(self) -> float:
        return OBJECT_KINDS[self.kind][3]

    def centre(self) -> np.ndarray:
        r0, c0, r1, c1 = self.bounds
        return np.array([(c0 + c1) / 2 * CELL_M, (r0 + r1) / 2 * CELL_M])


@dataclass(frozen=True)
class House:
    """A floor plan: ``room_of[row, column]`` is a room index, ``WALL`` or ``DOORWAY``."""

    name: str
    room_of: np.ndarray  # int16 [rows, columns]
    rooms: tuple[Room, ...]
    objects: tuple[PlacedObject, ...]

    @property
    def shape(self) -> tuple[int, int]:
        return self.room_of.shape  # type: ignore[return-value]

    def blocked(self) -> np.ndarray:
        """Cells an agent cannot enter: walls and object footprints."""
        blocked = self.room_of == WALL
        for obj in self.objects:
            r0, c0, r1, c1 = obj.bounds
            blocked[r0:r1, c0:c1] = True
        return blocked

    def room_at(self, x: float, z: float) -> int:
        """Room index at a world point (``WALL``/``DOORWAY`` too; ``WALL`` outside the house)."""
        r, c = int(np.floor(z / CELL_M)), int(np.floor(x / CELL_M))
        if not (0 <= r < self.shape[0] and 0 <= c < self.shape[1]):
            return WALL
        return int(self.room_of[r, c])

    def room_look(self, room: int) -> tuple[str, tuple[int, int, int], tuple[int, int, int], float]:
        kind = self.rooms[room].kind
        return HALLWAY if kind < 0 else ROOM_KINDS[kind]

    # -- serialisation (world.json) ----------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "room_of": [[int(v) for v in row] for row in self.room_of],
            "rooms": [{"name": r.name, "kind": r.kind, "bounds": list(r.bounds)} for r in self.rooms],
            "objects": [{"name": o.name, "kind": o.kind, "room": o.room, "bounds": list(o.bounds)}
                        for o in self.objects],
        }

    @classmethod
    def from_dict(cls, data: dict) -> House:
        return cls(
            name=str(data["name"]),
            room_of=np.asarray(data["room_of"], dtype=np.int16),
            rooms=tuple(Room(r["name"], int(r["kind"]), tuple(r["bounds"])) for r in data["rooms"]),
            objects=tuple(PlacedObject(o["name"], int(o["kind"]), int(o["room"]), tuple(o["bounds"]))
                          for o in data["objects"]),
        )


def generate_house(rng: np.random.Generator, name: str, rooms: tuple[int, int] = (2, 3),
                   room_cells: tuple[int, int] = (12, 18), hallway_cells: tuple[int, int] = (5, 7)) -> House:
    """One house: ``rooms[0]`` rows (1 or 2) of ``rooms[1]`` rooms with the hallway between them
    (above the single row when ``rooms[0] == 1``), room sides drawn from ``room_cells``."""
    n_rows, n_columns = int(rooms[0]), int(rooms[1])
    if n_rows not in (1, 2) or not 1 <= n_columns or n_rows * n_columns > len(ROOM_KINDS):
        raise ValueError(f"rooms must be (1 or 2, n) with at most {len(ROOM_KINDS)} rooms, got {rooms!r}")
    lo, hi = int(room_cells[0]), int(room_cells[1])
    if not DOOR_CELLS + 4 <= lo <= hi:
        raise ValueError(f"room_cells must be (lo, hi) with {DOOR_CELLS + 4} <= lo <= hi, got {room_cells!r}")
    widths = [int(rng.integers(lo, hi + 1)) for _ in range(n_columns)]
    depths = [int(rng.integers(lo, hi + 1)) for _ in range(n_rows)]
    hallway = int(rng.integers(hallway_cells[0], hallway_cells[1] + 1))
    band_heights = [hallway, depths[0]] if n_rows == 1 else [depths[0], hallway, depths[1]]
    total_rows = 1 + sum(h + 1 for h in band_heights)
    total_columns = 1 + sum(w + 1 for w in widths)
    room_of = np.full((total_rows, total_columns), WALL, dtype=np.int16)

    kinds = rng.permutation(len(ROOM_KINDS))[: n_rows * n_columns]
    room_list: list[Room] = []
    band_top, row = [], 1
    for h in band_heights:
        band_top.append(row)
        row += h + 1
    hallway_band = 0 if n_rows == 1 else 1
    room_bands = [b for b in range(len(band_heights)) if b != hallway_band]

    hallway_bounds = (band_top[hallway_band], 1, band_top[hallway_band] + band_heights[hallway_band], total_columns - 1)
    room_list.append(Room(HALLWAY[0], -1, hallway_bounds))
    grid_rooms: dict[tuple[int, int], int] = {}
    for i, band in enumerate(room_bands):
        column = 1
        for j, w in enumerate(widths):
            kind = int(kinds[i * n_columns + j])
            bounds = (band_top[band], column, band_top[band] + band_heights[band], column + w)
            grid_rooms[(i, j)] = len(room_list)
            room_list.append(Room(ROOM_KINDS[kind][0], kind, bounds))
            column += w + 1
    for index, room in enumerate(room_list):
        r0, c0, r1, c1 = room.bounds
        room_of[r0:r1, c0:c1] = index

    def door_span(a0: int, a1: int) -> tuple[int, int]:
        start = int(rng.integers(a0 + 1, a1 - DOOR_CELLS))  # at least one cell from the corners
        return start, start + DOOR_CELLS

    h0, _, h1, _ = hallway_bounds
    for (i, j), index in grid_rooms.items():
        r0, c0, r1, c1 = room_list[index].bounds
        d0, d1 = door_span(c0, c1)
        wall_row = r1 if r0 < h0 else r0 - 1  # the wall between the room and the hallway
        room_of[wall_row, d0:d1] = DOORWAY
        right = grid_rooms.get((i, j + 1))
        if right is not None and rng.random() < 0.35:
            e0, e1 = door_span(r0, r1)
            room_of[e0:e1, c1] = DOORWAY

    objects = _place_objects(rng, room_of, room_list)
    return House(name=name, room_of=room_of, rooms=tuple(room_list), objects=tuple(objects))


def _place_objects(rng: np.random.Generator, room_of: np.ndarray, rooms: list[Room]) -> list[PlacedObject]:
    """One or two landmarks per room, against a wall, never in front of a doorway, and each kind
    at most once per house (so "the red sofa" names one object)."""
    kinds = list(rng.permutation(len(OBJECT_KINDS)))
    placed: list[PlacedObject] = []
    taken = np.zeros(room_of.shape, dtype=bool)
    doorway = room_of == DOORWAY
    near_door = doorway.copy()
    for _ in range(2):  # keep two cells clear in front of every doorway
        grown = near_door.copy()
        grown[1:] |= near_door[:-1]
        grown[:-1] |= near_door[1:]
        grown[:, 1:] |= near_door[:, :-1]
        grown[:, :-1] |= near_door[:, 1:]
        near_door = grown
    for index, room in enumerate(rooms):
        if room.kind < 0 or not kinds:
            continue
        for _ in range(int(rng.integers(1, 3))):
            if not kinds:
                break
            kind = int(kinds[-1])
            rows, columns = OBJECT_KINDS[kind][2]
            if rng.random() < 0.5:
                rows, columns = columns, rows
            r0, c0, r1, c1 = room.bounds
            spots = []
            for r in range(r0, r1 - rows + 1):
                for c in range(c0, c1 - columns + 1):
                    against_wall = r == r0 or c == c0 or r + rows == r1 or c + columns == c1
                    if not against_wall:
                        continue
                    area = (slice(max(r - 1, 0), r + rows + 1), slice(max(c - 1, 0), c + columns + 1))
                    if taken[area].any() or near_door[area].any():
                        continue
                    spots.append((r, c))
            if not spots:
                continue
            kinds.pop()
            r, c = spots[int(rng.integers(0, len(spots)))]
            taken[r:r + rows, c:c + columns] = True
            placed.append(PlacedObject(OBJECT_KINDS[kind][0], kind, index, (r, c, r + rows, c + columns)))
    return placed
