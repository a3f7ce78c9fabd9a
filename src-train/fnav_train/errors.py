"""The base of every error fnav_train raises on purpose (``except FnavTrainError`` catches them
all), beside fnav_data's ``FnavError``. Each error keeps the builtin kind it had (a config error
is still a ``ValueError``, a damaged checkpoint a ``RuntimeError``), and pickles, so a DataLoader
worker or another rank can send it on."""

from __future__ import annotations


class FnavTrainError(Exception):
    """Base class of fnav_train's errors; ``str(e)`` is the whole message, naming the file, run,
    checkpoint or request and the setting or field at fault."""


__all__ = ["FnavTrainError"]
