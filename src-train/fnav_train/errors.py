"""The base of every error fnav_train raises on purpose (``except FnavTrainError`` catches them
all), beside fnav_data's ``FnavError``. Each error keeps the builtin kind it had (a config error
is still a ``ValueError``, a damaged checkpoint a ``RuntimeError``), and pickles, so a DataLoader
worker or another rank can send it on."""

from __future__ import annotations


class FnavTrainError(Exception):
    """Base class of fnav_train's errors; ``str(e)`` is the whole message, naming the file, run,
    checkpoint or request and the setting or field at fault."""


class HabitatObservationError(FnavTrainError, ValueError):
    """An observation dict that is not what a Habitat VLN-CE task gives an agent (``"rgb"`` uint8
    ``[H, W, 3]``, ``"instruction"`` with a ``"text"``): names the field and what it held."""


class HabitatUnavailableError(FnavTrainError, ImportError):
    """``habitat`` (habitat-lab) or ``habitat_sim`` cannot be imported where the Habitat
    evaluation needs it: names the package and where the set-up is described."""


class RemoteAgentError(FnavTrainError, RuntimeError):
    """``fnav-train serve`` refused or could not answer a Habitat agent's request: names the
    server, the request and the server's reason."""


__all__ = ["FnavTrainError", "HabitatObservationError", "HabitatUnavailableError", "RemoteAgentError"]
