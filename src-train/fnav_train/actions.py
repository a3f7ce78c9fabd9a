"""The four VLN-CE actions (the data core's names and ids) and how the released agent parses the
policy's text."""

from __future__ import annotations

# The names and ids are the data core's (the one home of every fact the core knows).
from fnav_data._core import ACTION_NAMES, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

ACTION_IDS: dict[str, int] = {name: index for index, name in enumerate(ACTION_NAMES)}
NUM_ACTIONS = len(ACTION_NAMES)
# What the released agent does when the text names no action.
FALLBACK_ACTION = MOVE_FORWARD


def parse_action_text(text: str) -> int:
    """Released-agent parsing: exact name after strip, else the first name (in the order
    STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) found inside the text, else MOVE_FORWARD."""
    text = text.strip()
    if text in ACTION_IDS:
        return ACTION_IDS[text]
    for name in ACTION_NAMES:
        if name in text:
            return ACTION_IDS[name]
    return FALLBACK_ACTION


__all__ = ["ACTION_IDS", "ACTION_NAMES", "FALLBACK_ACTION", "MOVE_FORWARD", "NUM_ACTIONS", "STOP", "TURN_LEFT",
           "TURN_RIGHT", "parse_action_text"]
