"""Egocentric frames of a house by ray casting, vectorised with numpy.

Walls are the faces between wall and free cells, merged into axis-aligned segments; each face
takes the look of the room it faces (doorway jambs are wood). Objects are boxes of their own
height. Per image column one ray (through the pixel centre, so distances are perpendicular and
there is no fish-eye) finds the nearest wall face and the nearest object face; per pixel row the
wall, object, floor (with 0.5 m tiles, so a forward step moves the floor) or ceiling is drawn,
darkened with distance. Frames are rendered at ``supersample``× and box-filtered down.

The camera is VLN-CE's: 1.25 m above the floor, 90° horizontal field of view, forward is ``-z`` at
yaw 0 and yaw grows turning left.
"""

from __future__ import annotations

import math

import numpy as np

from .layout import (
    CELL_M,
    DOOR_FRAME_RGB,
    DOORWAY,
    OBJECT_KINDS,
    WALL,
    WALL_HEIGHT_M,
    House,
)

CAMERA_HEIGHT_M = 1.25
HFOV_DEG = 90.0
_CEILING_RGB = np.array([236, 236, 228], dtype=np.float32)
_FOG_RGB = np.array([60, 60, 64], dtype=np.float32)
_FOG_M = 12.0  # distance at which a colour is half fog
_TILE_M = 0.5


def _segments(house: House) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wall faces as rows ``(axis, coordinate, lo, hi)`` (axis 0: the face lies on ``x =
    coordinate`` and spans ``z in [lo, hi]``; axis 1: on ``z = coordinate``, spans ``x``), their RGB
    and stripe period; plus object faces in the same form with their heights."""
    room_of = house.room_of
    rows, columns = room_of.shape
    faces: list[tuple[int, float, int, int, int]] = []  # axis, coordinate (cells), run key, cell, look
    wall = room_of == WALL

    def look(free_room: int) -> int:
        return -1 if free_room == DOORWAY else free_room

    # Faces on x = c (between columns c-1 and c), seen from the free side.
    for c in range(1, columns):
        left, right = wall[:, c - 1], wall[:, c]
        for r in np.nonzero(left != right)[0]:
            free = room_of[r, c] if left[r] else room_of[r, c - 1]
            faces.append((0, c, int(left[r]), int(r), look(int(free))))
    for r in range(1, rows):
        up, down = wall[r - 1], wall[r]
        for c in np.nonzero(up != down)[0]:
            free = room_of[r, c] if up[c] else room_of[r - 1, c]
            faces.append((1, r, int(up[c]), int(c), look(int(free))))
    faces.sort()
    merged: list[list] = []
    for axis, coordinate, side, cell, room in faces:
        last = merged[-1] if merged else None
        if last is not None and last[:3] == [axis, coordinate, side] and last[4] == room and last[3][1] == cell:
            last[3][1] = cell + 1
        else:
            merged.append([axis, coordinate, side, [cell, cell + 1], room])
    geometry = np.array([(a, k * CELL_M, lo * CELL_M, hi * CELL_M) for a, k, _, (lo, hi), _ in merged],
                        dtype=np.float64).reshape(-1, 4)
    colours, periods = [], []
    for *_, room in merged:
        if room < 0:
            colours.append(DOOR_FRAME_RGB)
            periods.append(0.0)
        else:
            _, rgb, _, period = house.room_look(room)
            colours.append(rgb)
            periods.append(period)
    return geometry, np.array(colours, dtype=np.float32).reshape(-1, 3), np.array(periods, dtype=np.float64)


def _object_faces(house: House) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    geometry, colours, heights = [], [], []
    for obj in house.objects:
        r0, c0, r1, c1 = (v * CELL_M for v in obj.bounds)
        for face in ((0, c0, r0, r1), (0, c1, r0, r1), (1, r0, c0, c1), (1, r1, c0, c1)):
            geometry.append(face)
            colours.append(OBJECT_KINDS[obj.kind][1])
            heights.append(obj.height)
    return (np.array(geometry, dtype=np.float64).reshape(-1, 4), np.array(colours, dtype=np.float32).reshape(-1, 3),
            np.array(heights, dtype=np.float64))


def _hits(geometry: np.ndarray, px: float, pz: float, dx: np.ndarray, dz: np.ndarray):
    """Nearest face per ray ``p + t * d`` (t > 0): t, face index, position along the face (-1, inf
    where nothing is hit)."""
    if len(geometry) == 0:
        n = len(dx)
        return np.full(n, np.inf), np.full(n, -1), np.zeros(n)
    axis, k, lo, hi = geometry.T
    on_x = axis == 0
    with np.errstate(divide="ignore", invalid="ignore"):
        # x-faces: t = (k - px) / dx, along = pz + t dz; z-faces: t = (k - pz) / dz, along = px + t dx.
        origin = np.where(on_x, px, pz)[None, :]
        other_origin = np.where(on_x, pz, px)[None, :]
        towards = np.where(on_x[None, :], dx[:, None], dz[:, None])
        across = np.where(on_x[None, :], dz[:, None], dx[:, None])
        t = (k[None, :] - origin) / towards
        along = other_origin + t * across
    valid = (t > 1e-6) & (along >= lo[None, :]) & (along <= hi[None, :]) & np.isfinite(t)
    t = np.where(valid, t, np.inf)
    index = np.argmin(t, axis=1)
    rows = np.arange(len(dx))
    best = t[rows, index]
    return best, np.where(np.isfinite(best), index, -1), along[rows, index]


class Renderer:
    """``render(x, z, yaw) -> uint8 [height, width, 3]`` for one house."""

    def __init__(self, house: House, width: int = 64, height: int = 64, *, hfov_deg: float = HFOV_DEG,
                 supersample: int = 1):
        if width < 8 or height < 8:
            raise ValueError(f"frames must be at least 8x8 pixels, got {width}x{height}")
        self.house = house
        self.width, self.height, self.supersample = int(width), int(height), int(supersample)
        self.walls, self.wall_rgb, self.wall_period = _segments(house)
        self.objects, self.object_rgb, self.object_height = _object_faces(house)
        floor_rgb = [house.room_look(i)[2] for i in range(len(house.rooms))]
        # Doorways take the hallway's floor; walls (never seen as floor) a neutral grey.
        self.floor_rgb = np.array(floor_rgb + [floor_rgb[0], (90, 90, 90)], dtype=np.float32)
        n = len(house.rooms)
        self.floor_index = np.where(house.room_of == DOORWAY, n, np.where(house.room_of == WALL, n + 1, house.room_of))
        w, h = self.width * self.supersample, self.height * self.supersample
        self.focal = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
        self.columns = (np.arange(w) + 0.5 - w / 2) / self.focal  # ray slope to the right per column
        self.rows = np.arange(h) + 0.5 - h / 2  # pixels below the horizon (negative: above)

    def render(self, x: float, z: float, yaw: float) -> np.ndarray:
        w, h = self.width * self.supersample, self.height * self.supersample
        forward = np.array([-math.sin(yaw), -math.cos(yaw)])
        right = np.array([math.cos(yaw), -math.sin(yaw)])
        dx = forward[0] + self.columns * right[0]
        dz = forward[1] + self.columns * right[1]

        wall_t, wall_index, wall_along = _hits(self.walls, x, z, dx, dz)
        obj_t, obj_index, _ = _hits(self.objects, x, z, dx, dz)
        wall_t = np.where(np.isfinite(wall_t), wall_t, 1e3)  # a ray out of the house sees fog

        # Per column: the wall's rows and colour (fog and shading are constant along a column).
        index = np.maximum(wall_index, 0)
        period = self.wall_period[index]
        stripe = np.where(period > 0, (np.floor(wall_along / np.where(period > 0, period, 1.0)) % 2) * 0.12, 0.0)
        shade = np.where(self.walls[index, 0] == 0, 1.0, 0.82) - stripe
        wall_rgb = self._fog(self.wall_rgb[index] * shade[:, None].astype(np.float32), wall_t)
        # The world height seen at row r on a surface at depth t is 1.25 - r * t / f.
        rows = self.rows[:, None]
        wall_height = CAMERA_HEIGHT_M - rows * (wall_t / self.focal)[None, :]
        image = np.empty((h, w, 3), dtype=np.float32)
        image[:] = _CEILING_RGB
        on_wall = (wall_height >= 0) & (wall_height <= WALL_HEIGHT_M)
        image[on_wall] = np.broadcast_to(wall_rgb[None], (h, w, 3))[on_wall]
        skirting = on_wall & (wall_height < 0.12)
        image[skirting] *= 0.55

        # Floor below the wall's foot: the ray through pixel row r meets the floor at depth t(r).
        floor = wall_height < 0
        r_index, c_index = np.nonzero(floor)
        depth = CAMERA_HEIGHT_M * self.focal / self.rows[r_index]
        fx = x + depth * dx[c_index]
        fz = z + depth * dz[c_index]
        cell_r = np.clip(np.floor(fz / CELL_M).astype(np.int64), 0, self.house.shape[0] - 1)
        cell_c = np.clip(np.floor(fx / CELL_M).astype(np.int64), 0, self.house.shape[1] - 1)
        room = self.floor_index[cell_r, cell_c]
        tile = (np.floor(fx / _TILE_M) + np.floor(fz / _TILE_M)) % 2 == 0
        shade = np.where(tile, 1.0, 0.86).astype(np.float32)[:, None]
        image[r_index, c_index] = self._fog(self.floor_rgb[room] * shade, depth)

        # Objects in front of the wall.
        present = (obj_index >= 0) & (obj_t < wall_t)
        if present.any():
            columns = np.nonzero(present)[0]
            obj = obj_index[columns]
            t_obj = obj_t[columns]
            obj_height = CAMERA_HEIGHT_M - rows * (t_obj / self.focal)[None, :]
            top = self.object_height[obj][None, :]
            on_obj = (obj_height >= 0) & (obj_height <= top)
            shade = np.where(self.objects[obj, 0] == 0, 1.0, 0.78).astype(np.float32)
            base = self._fog(self.object_rgb[obj] * shade[:, None], t_obj)
            colour = np.where((obj_height > top - 0.08)[..., None], base[None] * 0.7, base[None])
            block = image[:, columns]
            block[on_obj] = colour[on_obj]
            image[:, columns] = block

        s = self.supersample
        if s > 1:
            image = image.reshape(self.height, s, self.width, s, 3).mean(axis=(1, 3))
        return np.clip(image + 0.5, 0, 255).astype(np.uint8)

    @staticmethod
    def _fog(rgb: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``rgb [N, 3]`` at depths ``t [N]``, faded towards the fog colour."""
        keep = (1.0 / (1.0 + np.asarray(t, dtype=np.float32) / _FOG_M))[:, None]
        return rgb * keep + _FOG_RGB * (1.0 - keep)
