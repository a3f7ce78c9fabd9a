"""Templated route instructions from an expert trajectory, in the style of R2R.

The route is cut into events in the order they happen: a turn (a run of turn actions of 30° or
more: "turn left", "turn slightly right", "turn around"), entering another room ("walk into the
kitchen", "exit the bedroom into the hallway"), passing a landmark ("walk past the red sofa")
and the stop ("stop next to the blue cabinet" when a landmark is within 1.5 m of the goal, else
"stop in the office"). Events become clauses, two to a sentence. The wording is drawn from a few
synonyms per event with the episode's random stream, so the same route always reads the same.
"""

from __future__ import annotations

import numpy as np

from fnav_data._core import MOVE_FORWARD, TURN_ANGLE_DEG, TURN_LEFT, TURN_RIGHT

from .layout import CELL_M, DOORWAY, WALL, House
from .navigation import Pose

PASS_RADIUS_M = 1.0
STOP_NEAR_M = 1.5

_WALK = ("walk", "go", "head", "move")
_TURN = {"around": ("turn around", "turn all the way around"),
         "sharp": ("take a sharp {side}", "turn sharply {side}"),
         "turn": ("turn {side}", "make a {side}", "take a {side}"),
         "slight": ("turn slightly {side}", "veer {side}", "bear {side}")}
_ENTER = ("{walk} into the {room}", "enter the {room}", "{walk} through the doorway into the {room}")
_EXIT = ("exit the {room} into the hallway", "leave the {room} and {walk} into the hallway",
         "{walk} out of the {room} into the hallway")
_PASS = ("{walk} past the {object}", "pass the {object}")
_STRAIGHT = ("{walk} straight ahead", "continue forward", "keep going straight")
_STOP_AT = ("stop next to the {object}", "wait by the {object}", "stop in front of the {object}")
_STOP_IN = ("stop in the {room}", "wait in the {room}", "stop once you are in the {room}")

#: Every word an instruction can use (for the R2R ``instruction_vocab``).
TEMPLATES = (_WALK, *_TURN.values(), _ENTER, _EXIT, _PASS, _STRAIGHT, _STOP_AT, _STOP_IN)


def _turn_phrase(rng: np.random.Generator, degrees: float) -> str | None:
    size = abs(degrees)
    side = "left" if degrees > 0 else "right"
    if size >= 150:
        kind = "around"
    elif size >= 110:
        kind = "sharp"
    elif size >= 60:
        kind = "turn"
    elif size >= 30:
        kind = "slight"
    else:
        return None
    return _choice(rng, _TURN[kind]).format(side=side)


def _choice(rng: np.random.Generator, options: tuple[str, ...]) -> str:
    return options[int(rng.integers(0, len(options)))]


def describe_route(rng: np.random.Generator, house: House, poses: list[Pose], actions: list[int],
                   goal: np.ndarray) -> str:
    """The instruction for the route ``poses`` (one before each action, plus the last)."""
    clauses: list[str] = []
    room = house.room_at(poses[0].x, poses[0].z)
    passed: set[int] = set()
    goal_object = _near_object(house, goal, STOP_NEAR_M)
    turn_steps, straight = 0, 0

    def flush_turn() -> None:
        nonlocal turn_steps
        phrase = _turn_phrase(rng, turn_steps * TURN_ANGLE_DEG)
        if phrase:
            clauses.append(phrase)
        turn_steps = 0

    for pose, action in zip(poses[1:], actions):
        if action in (TURN_LEFT, TURN_RIGHT):
            turn_steps += 1 if action == TURN_LEFT else -1
            continue
        if action != MOVE_FORWARD:
            continue
        flush_turn()
        straight += 1
        here = house.room_at(pose.x, pose.z)
        if here not in (WALL, DOORWAY) and here != room:
            walk = _choice(rng, _WALK)
            if house.rooms[here].kind < 0 and house.rooms[room].kind >= 0:
                clauses.append(_choice(rng, _EXIT).format(room=house.rooms[room].name, walk=walk))
            else:
                clauses.append(_choice(rng, _ENTER).format(room=house.rooms[here].name, walk=walk))
            room, straight = here, 0
        obj = _near_object(house, np.array([pose.x, pose.z]), PASS_RADIUS_M)
        if obj is not None and obj not in passed and obj != goal_object:
            passed.add(obj)
            clauses.append(_choice(rng, _PASS).format(object=house.objects[obj].name, walk=_choice(rng, _WALK)))
            straight = 0
        if straight == 12:  # 3 m with nothing else to say
            clauses.append(_choice(rng, _STRAIGHT).format(walk=_choice(rng, _WALK)))
    flush_turn()
    if goal_object is not None:
        clauses.append(_choice(rng, _STOP_AT).format(object=house.objects[goal_object].name))
    else:
        goal_room = house.room_at(float(goal[0]), float(goal[1]))
        name = house.rooms[goal_room].name if goal_room >= 0 else "doorway"
        clauses.append(_choice(rng, _STOP_IN).format(room=name))
    sentences = []
    for i in range(0, len(clauses), 2):
        pair = clauses[i:i + 2]
        text = " and ".join(pair) if len(pair) == 2 and rng.random() < 0.5 else ", then ".join(pair)
        sentences.append(text[0].upper() + text[1:] + ".")
    return " ".join(sentences)


def _near_object(house: House, point: np.ndarray, radius: float) -> int | None:
    """The index of the nearest object whose footprint is within ``radius`` of ``point``."""
    best, best_distance = None, radius
    for i, obj in enumerate(house.objects):
        r0, c0, r1, c1 = obj.bounds
        nx = min(max(point[0], c0 * CELL_M), c1 * CELL_M)
        nz = min(max(point[1], r0 * CELL_M), r1 * CELL_M)
        distance = float(np.hypot(point[0] - nx, point[1] - nz))
        if distance <= best_distance:
            best, best_distance = i, distance
    return best
