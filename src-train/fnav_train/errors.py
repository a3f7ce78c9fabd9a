"""The base of every error fnav_train raises on purpose (``except FnavTrainError`` catches them
all), beside fnav_data's ``FnavError``. Each error keeps the builtin kind it had (a config error
is still a ``ValueError``, a damaged checkpoint a ``RuntimeError``), and pickles, so a DataLoader
worker or another rank can send it on."""

from __future__ import annotations

from collections.abc import Iterator


class FnavTrainError(Exception):
    """Base class of fnav_train's errors; ``str(e)`` is the whole message, naming the file, run,
    checkpoint or request and the setting or field at fault."""


class DiskFullError(FnavTrainError, OSError):
    """A file that could not be written for want of space (ENOSPC, or a full quota): names the
    file, what it needed and what is free, and says that nothing half-written was left."""


class HabitatObservationError(FnavTrainError, ValueError):
    """An observation dict that is not what a Habitat VLN-CE task gives an agent (``"rgb"`` uint8
    ``[H, W, 3]``, ``"instruction"`` with a ``"text"``): names the field and what it held."""


class HabitatUnavailableError(FnavTrainError, ImportError):
    """``habitat`` (habitat-lab) or ``habitat_sim`` cannot be imported where the Habitat
    evaluation needs it: names the package and where the set-up is described."""


class RemoteAgentError(FnavTrainError, RuntimeError):
    """``fnav-train serve`` refused or could not answer a Habitat agent's request: names the
    server, the request and the server's reason."""


def causes(error: BaseException) -> Iterator[BaseException]:
    """``error`` and what led to it: its ``__cause__`` and ``__context__`` chains, and each rank's own
    error of an error that gathers them (``torch.distributed.checkpoint``'s ``CheckpointException``
    keeps them in ``failures``: rank -> (error, traceback))."""
    seen: set[int] = set()
    waiting: list[BaseException | None] = [error]
    while waiting:
        current = waiting.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        yield current
        waiting += [current.__cause__, current.__context__]
        failures = getattr(current, "failures", None)
        if isinstance(failures, dict):
            waiting += [failure[0] if isinstance(failure, tuple) else failure for failure in failures.values()]


__all__ = ["DiskFullError", "FnavTrainError", "HabitatObservationError", "HabitatUnavailableError", "RemoteAgentError",
           "causes"]
