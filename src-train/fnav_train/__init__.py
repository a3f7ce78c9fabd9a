"""fnav_train: the FutureNav world-action model and its objectives on transformers' Qwen3-VL.

The names below are imported on first use, so that ``fnav-train --help``, config errors and the
feature-encoder entry point do not wait for transformers and the model to import."""

from __future__ import annotations

import importlib
from typing import Any

#: Where each public name lives: the package's one list of its exports.
_EXPORTS = {
    "ACTION_IDS": "actions",
    "ACTION_NAMES": "actions",
    "parse_action_text": "actions",
    "FutureNavAgent": "serve.agent",
    "INPUT_KEYS": "model.batch",
    "BatchContractError": "model.batch",
    "CheckpointMismatchError": "model.weights",
    "LoadReport": "model.weights",
    "FutureNavConfig": "model.config",
    "ObjectiveConfig": "model.config",
    "ClosedLoopError": "evaluate.closed_loop",
    "NavigationEpisode": "evaluate.closed_loop",
    "evaluate_closed_loop": "evaluate.closed_loop",
    "ExportError": "model.export",
    "FnavTrainError": "errors",
    "export_released": "model.export",
    "load_exported": "model.export",
    "EpisodeMetrics": "evaluate.metrics",
    "EpisodeTrajectory": "evaluate.metrics",
    "MetricsInputError": "evaluate.metrics",
    "aggregate_metrics": "evaluate.metrics",
    "compute_episode_metrics": "evaluate.metrics",
    "format_metrics_table": "evaluate.metrics",
    "FutureNavModel": "model.futurenav",
    "FutureNavOutput": "model.futurenav",
    "evaluate_open_loop": "evaluate.open_loop",
    "format_open_loop": "evaluate.open_loop",
    "TargetNormaliser": "model.targets",
    "TargetStatisticsError": "model.targets",
    "VGGTConfig": "model.spatial",
    "VGGTSpatialEncoder": "model.spatial",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
