"""A run resolved once: its config, loaded and checked, with every fact derived from it, which the
data stream, the model build, the training step, the agent, evaluation and export take from here
instead of deriving again.

>>> from fnav_train.run.resolved import resolve_run
>>> run = resolve_run(read_run_config("runs/r1"), "runs/r1")       # doctest: +SKIP
>>> run.chat, run.image_options, run.history, run.futurenav.spatial  # doctest: +SKIP

Training makes it with :func:`start_run` (the run directory started, the tiny tokenizer written,
the instructions checked against the tokenizer); a finished run's model is rebuilt with it
(:func:`fnav_train.run.model.load_run_model`). Each fact has one function
(:mod:`.facts`, :func:`fnav_train.run.tokenizer.tokenizer_path`,
:func:`fnav_train.run.tokenizer.build_tokenizer`); this module only asks them, once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fnav_train.run.directory import start_run_directory
from fnav_train.run.facts import futurenav_config, image_options, low_precision_weights_warning, training_history
from fnav_train.run.loading import run_config_to_dict
from fnav_train.run.schema import RunConfig
from fnav_train.run.tokenizer import build_tokenizer, open_tokenizer, start_run_tokenizer, tokenizer_path

__all__ = ["ResolvedRun", "resolve_run", "start_run"]


@dataclass(frozen=True)
class ResolvedRun:
    """Everything a run's config decides, resolved once.

    ``settings``: the config as plain values (``config.yaml``, and the copy each checkpoint
    keeps); ``tokenizer_file`` and ``chat``: the run's tokenizer file and that file opened with
    the run's prompt (:class:`fnav_data.text.ChatTokenizer`); ``futurenav``: the model's config
    (its spatial encoder and objectives with it); ``image_options``: the pixel settings of its
    images, the loader's and so the agent's; ``history`` / ``history_from``: the history length
    of its prompts and where it came from; ``resume``: whether it continues from its checkpoints
    (asked for, or a torchrun restart of the job that started it)."""

    config: RunConfig
    directory: Path | None
    settings: dict
    tokenizer_file: str
    chat: Any
    futurenav: Any
    image_options: dict
    history: int | None
    history_from: str
    resume: bool = False

    @property
    def spatial(self):
        """The spatial encoder's config (``model.kind``'s)."""
        return self.futurenav.spatial

    @property
    def objectives(self):
        return self.futurenav.objectives


def resolve_run(config: RunConfig, directory: str | Path | None, *, tokenizer_file: str | None = None,
                chat=None, resume: bool = False) -> ResolvedRun:
    """The :class:`ResolvedRun` of ``config`` for the run in ``directory``. Its tokenizer is
    ``chat`` when given (opened from ``tokenizer_file``), else ``tokenizer_file`` opened, else the
    run's own (:func:`fnav_train.run.tokenizer.build_tokenizer`)."""
    directory = None if directory is None else Path(directory)
    settings = run_config_to_dict(config)
    if tokenizer_file is None:
        tokenizer_file, chat = tokenizer_path(config, directory), build_tokenizer(config, directory)
    elif chat is None:
        chat = open_tokenizer(config, tokenizer_file)
    history, history_from = training_history(config)
    return ResolvedRun(config=config, directory=directory, settings=settings, tokenizer_file=tokenizer_file,
                       chat=chat, image_options=image_options(config.data), history=history,
                       history_from=history_from, resume=resume,
                       futurenav=futurenav_config(config, answer_end_token_ids=(chat.im_end_id,)))


def start_run(config: RunConfig, run_dir: Path, context, *, resume: bool) -> ResolvedRun:
    """Starts (or resumes) the run in ``run_dir`` (:func:`start_run_directory`) and its tokenizer
    (:func:`fnav_train.run.tokenizer.start_run_tokenizer`: the tiny one written, every one checked
    against the instructions), resolves it and says what its weights' dtype loses, if anything.
    Collective: every rank of ``context`` calls it."""
    resume = start_run_directory(config, run_dir, context, resume=resume)
    tokenizer_file, chat = start_run_tokenizer(config, run_dir, context)
    warning = low_precision_weights_warning(config)
    if warning is not None:
        context.print(warning)
    return resolve_run(config, run_dir, tokenizer_file=tokenizer_file, chat=chat, resume=resume)
