"""Every error class of fnav_train derives from ``FnavTrainError`` (so one ``except`` catches them
all), keeps its builtin kind, and survives pickle with its type and message (DataLoader workers
and other ranks send errors through it)."""

from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil

import fnav_train
from fnav_train.errors import FnavTrainError


def _error_classes() -> dict[str, type]:
    found = {}
    for module_info in pkgutil.walk_packages(fnav_train.__path__, "fnav_train."):
        module = importlib.import_module(module_info.name)
        for name, value in vars(module).items():
            if inspect.isclass(value) and issubclass(value, BaseException) and value.__module__ == module.__name__:
                found[f"{module.__name__}.{name}"] = value
    return found


def test_every_error_derives_from_the_package_base_and_pickles():
    classes = _error_classes()
    # The walk reaches every wing: a missed import would leave errors unchecked.
    assert {"fnav_train.run.schema.ConfigError", "fnav_train.serve.server.BadRequest",
            "fnav_train.evaluate.metrics.MetricsInputError", "fnav_train.train.dagger.DaggerError"} <= set(classes)
    outside = sorted(name for name, cls in classes.items() if not issubclass(cls, FnavTrainError))
    assert not outside, f"errors not derived from FnavTrainError: {outside}"
    for name, cls in classes.items():
        if cls is FnavTrainError:
            continue
        error = cls(None, "field", "why") if name.endswith("MetricsInputError") else cls(f"{name}: what went wrong")
        restored = pickle.loads(pickle.dumps(error))
        assert type(restored) is cls and str(restored) == str(error), name


def test_errors_keep_their_builtin_kind():
    from fnav_train.run.checkpoints import CheckpointError
    from fnav_train.run.schema import ConfigError

    assert issubclass(ConfigError, ValueError) and issubclass(CheckpointError, RuntimeError)
    assert fnav_train.FnavTrainError is FnavTrainError
