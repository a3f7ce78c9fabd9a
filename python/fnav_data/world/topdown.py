"""Top-down maps of a house with an episode drawn on it (Pillow only).

Floors in their room colour, walls dark, landmark objects in theirs; the reference path in blue,
the agent's path in orange, the start a green dot, the goal a red dot inside its 3 m success
circle.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image, ImageDraw

from fnav_data.conventions import GOAL_RADIUS_M

from .layout import CELL_M, DOOR_FRAME_RGB, DOORWAY, OBJECT_KINDS, WALL, House

_WALL_RGB = (40, 40, 44)
_REFERENCE_RGB = (40, 90, 230)
_AGENT_RGB = (255, 140, 0)
_START_RGB = (20, 170, 60)
_GOAL_RGB = (220, 20, 20)


def draw_map(house: House, *, reference: Sequence[Sequence[float]] | None = None,
             agent: Sequence[Sequence[float]] | None = None, start=None, goal=None,
             success_radius: float = GOAL_RADIUS_M, pixels_per_cell: int = 8, title: str | None = None) -> Image.Image:
    """The map; paths are sequences of ``[x, y, z]`` (or ``[x, z]``) points."""
    rows, columns = house.shape
    scale = pixels_per_cell / CELL_M
    banner = 14 if title else 0
    image = Image.new("RGB", (columns * pixels_per_cell, rows * pixels_per_cell + banner), (255, 255, 255))
    colours = np.zeros((rows, columns, 3), dtype=np.uint8)
    colours[:] = _WALL_RGB
    for index in range(len(house.rooms)):
        colours[house.room_of == index] = np.array(house.room_look(index)[2]) // 2 + 110
    colours[house.room_of == DOORWAY] = np.array(DOOR_FRAME_RGB) // 2 + 110
    colours[house.room_of == WALL] = _WALL_RGB
    for obj in house.objects:
        r0, c0, r1, c1 = obj.bounds
        colours[r0:r1, c0:c1] = OBJECT_KINDS[obj.kind][1]
    plan = Image.fromarray(colours).resize((columns * pixels_per_cell, rows * pixels_per_cell), Image.NEAREST)
    image.paste(plan, (0, banner))
    draw = ImageDraw.Draw(image)
    if title:
        draw.text((2, 1), title, fill=(0, 0, 0))

    def xy(point) -> tuple[float, float]:
        p = np.asarray(point, dtype=np.float64).ravel()
        x, z = (p[0], p[2]) if p.size == 3 else (p[0], p[1])
        return float(x * scale), float(z * scale + banner)

    if goal is not None:
        gx, gz = xy(goal)
        r = success_radius * scale
        draw.ellipse([gx - r, gz - r, gx + r, gz + r], outline=_GOAL_RGB, width=1)
    for path, colour, width in ((reference, _REFERENCE_RGB, 3), (agent, _AGENT_RGB, 2)):
        if path is not None and len(path) > 1:
            draw.line([xy(p) for p in path], fill=colour, width=width, joint="curve")
    for point, colour in ((start, _START_RGB), (goal, _GOAL_RGB)):
        if point is not None:
            x, z = xy(point)
            draw.ellipse([x - 4, z - 4, x + 4, z + 4], fill=colour, outline=(0, 0, 0))
    return image


def tile(images: Sequence[Image.Image], columns: int = 2) -> Image.Image:
    """Maps side by side, ``columns`` to a row."""
    if not images:
        raise ValueError("no maps to tile")
    width = max(im.width for im in images)
    height = max(im.height for im in images)
    rows = (len(images) + columns - 1) // columns
    sheet = Image.new("RGB", (columns * width, rows * height), (255, 255, 255))
    for i, im in enumerate(images):
        sheet.paste(im, ((i % columns) * width, (i // columns) * height))
    return sheet
