"""What a run config points to on disk, checked before any work: the datasets (complete, with the
feature cache and the history length asked for), the tokenizer, the model weights, the world and
the checkpoint a run starts from. Each problem names its key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fnav_data.world.generate import TUNING_SPLIT

from fnav_train.run.facts import spatial_encoder_config
from fnav_train.run.schema import TINY_TOKENIZER, ConfigError, RunConfig, problems_message
from fnav_train.run.tokenizer import tokenizer_path

__all__ = ["check_model_paths", "check_run_paths", "path_problems"]


def check_run_paths(config: RunConfig, source: str = "config") -> None:
    """Checks everything the config points to on disk before any work: the datasets (complete, with
    the feature cache and the history length asked for), the tokenizer and the model weights.
    Raises one :class:`ConfigError` listing every problem with its key, led by ``source``."""
    problems = path_problems(config)
    if problems:
        raise ConfigError(problems_message(problems, lambda key: source))


def check_model_paths(config: RunConfig, source: str) -> None:
    """What building the model reads from disk: the base weights, the tokenizer and, for a
    ``target_norm`` other than none, the first dataset's feature cache (its statistics). The
    other datasets need not exist any more."""
    needed = config.data.datasets[:1] if config.model.target_norm != "none" else []
    check_run_paths(dataclasses.replace(config, data=dataclasses.replace(config.data, datasets=needed)), source)


def path_problems(config: RunConfig) -> list[tuple[str, str]]:
    """What :func:`check_run_paths` finds, as ``(key, message)``; empty when every path is usable."""
    import fnav_data
    from fnav_data.features import open_features

    problems: list[tuple[str, str]] = []
    model = config.model
    world, split = config.eval.world, config.eval.split
    if world is not None and not (Path(world) / "world.json").is_file():
        problems.append(("eval.world", f"{world}: not a world (no world.json; fnav-data synth-world)"))
    elif world is not None and not (Path(world) / "vlnce" / split / f"{split}.json.gz").is_file():
        have = sorted(p.name for p in (Path(world) / "vlnce").glob("*") if p.is_dir())
        older = ("; a world written before the tuning split existed has none: write it again, or set eval.split"
                 if split == TUNING_SPLIT else "")
        problems.append(("eval.split", f"{world} has no {split} episodes (its splits: {', '.join(have) or 'none'})"
                         f"{older}"))
    if model.init_checkpoint is not None and not (Path(model.init_checkpoint) / ".metadata").is_file():
        problems.append(("model.init_checkpoint", f"{model.init_checkpoint}: not a checkpoint directory (no .metadata; "
                         "a run's RUN/checkpoints/step-NNNNNNN)"))
    if model.kind == "qwen3vl":
        if model.path is not None and not (Path(model.path) / "config.json").is_file():
            problems.append(("model.path", f"{model.path}: not a Qwen3-VL checkpoint directory (no config.json)"))
        if model.spatial_weights is not None and not Path(model.spatial_weights).is_file():
            problems.append(("model.spatial_weights", f"{model.spatial_weights}: no such file"))
    tokenizer = tokenizer_path(config)
    if tokenizer != TINY_TOKENIZER and not Path(tokenizer).is_file():
        default = "" if config.data.tokenizer is not None else " (the default, <model.path>/tokenizer.json)"
        problems.append(("data.tokenizer", f"{tokenizer}: no such tokenizer file{default}"))
    feature_dim = spatial_encoder_config(model).feature_dim  # what build_model uses
    for i, directory in enumerate(config.data.datasets):
        key = f"data.datasets[{i}]"
        try:
            dataset = fnav_data.open_dataset(directory)
        except fnav_data.FnavError as e:
            problems.append((key, str(e)))
            continue
        if len(dataset) == 0:
            problems.append((key, f"{directory}: the dataset has no samples"))
        built_with = dataset.built_max_history
        wanted = config.data.max_history
        if wanted is not None and built_with is not None and built_with != wanted:
            problems.append(("data.max_history", f"{wanted}, but {directory} was built with max_history {built_with} "
                             "(a build option: rebuild with fnav-data build-shards --max-history)"))
        if config.data.features is not None:
            try:
                cache = open_features(directory, config.data.features)
            except fnav_data.FnavError as e:
                problems.append(("data.features", f"{directory}: {e}"))
                continue
            if cache.dim != feature_dim:
                problems.append(("data.features", f"{directory}: cache {config.data.features!r} holds {cache.dim}-d "
                                 f"features; the {model.kind} model's spatial encoder gives {feature_dim}-d"))
    return problems
