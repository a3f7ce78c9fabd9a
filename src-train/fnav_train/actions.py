"""The four VLN-CE actions and how the released agent parses the policy's text."""

from __future__ import annotations

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTION_NAMES: tuple[str, ...] = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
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
