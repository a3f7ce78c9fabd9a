"""The tokenizer of a run: written into the run directory for ``data.tokenizer: tiny`` (the word
vocabulary of its datasets' instructions and its prompt), opened as the run's
:class:`fnav_data.text.ChatTokenizer`, and checked against the instructions it must read.

>>> from fnav_train.run.tokenizer import build_tokenizer
>>> chat = build_tokenizer(read_run_config("runs/r1"), "runs/r1")      # doctest: +SKIP

Which file it is (:func:`tokenizer_path`) is decided here alone. Training writes it, opens it and
refuses one that cannot read the instructions (:func:`start_run_tokenizer`); a finished run
opens it with :func:`build_tokenizer`. Either way it is opened once per process, into the run's
:class:`fnav_train.run.resolved.ResolvedRun`, which hands it to the data stream, the model, the
agent and evaluation.
"""

from __future__ import annotations

from pathlib import Path

from fnav_train.run.schema import TINY_TOKENIZER, ConfigError, RunConfig

__all__ = ["RUN_TOKENIZER", "build_tokenizer", "check_instructions_readable", "open_tokenizer",
           "start_run_tokenizer", "tokenizer_path"]

#: Where a run keeps its own tokenizer (``data.tokenizer: tiny``).
RUN_TOKENIZER = "tokenizer.json"


def tokenizer_path(config: RunConfig, run_dir: str | Path | None = None) -> str:
    """The tokenizer file the run uses; for ``tiny``, ``RUN/tokenizer.json`` (or ``tiny`` when no
    run directory is given)."""
    if config.data.tokenizer == TINY_TOKENIZER:
        return TINY_TOKENIZER if run_dir is None else str(Path(run_dir) / RUN_TOKENIZER)
    if config.data.tokenizer is not None:
        return config.data.tokenizer
    return str(Path(config.model.path or ".") / "tokenizer.json")


def build_tokenizer(config: RunConfig, run_dir: str | Path):
    """The :class:`fnav_data.text.ChatTokenizer` of the run in ``run_dir``, with the configured
    prompt (``data.tokenizer: tiny``: the run's own ``RUN/tokenizer.json``)."""
    path = tokenizer_path(config, run_dir)
    if config.data.tokenizer == TINY_TOKENIZER and not Path(path).is_file():
        raise ConfigError(f"{run_dir}: the run's tokenizer {path} is missing (data.tokenizer: {TINY_TOKENIZER}: "
                          "a run writes it when it starts)")
    return open_tokenizer(config, path)


def open_tokenizer(config: RunConfig, path: str):
    """The tokenizer file ``path`` as a :class:`fnav_data.text.ChatTokenizer` with the run's prompt."""
    from fnav_data.text import ChatTokenizer

    data = config.data
    # The first dataset's text cache (fnav-data tokenize), where it has one, spares the parse.
    return ChatTokenizer(path, system_prompt=data.system_prompt, user_template=data.user_template,
                         use_human_text=data.use_human_text, label_newline=data.label_newline,
                         dataset=data.datasets[0] if data.datasets else None)


def start_run_tokenizer(config: RunConfig, run_dir: Path, context):
    """The run's tokenizer as training starts: for ``data.tokenizer: tiny`` rank 0 first writes the
    word vocabulary of every dataset's instructions and the run's prompt to ``RUN/tokenizer.json``
    (unless a resumed run has it already); then it is opened (:func:`open_tokenizer`) and
    refused if it cannot read the instructions (:func:`check_instructions_readable`). Returns
    ``(its file, the ChatTokenizer)``. Collective: ``context`` (a
    :class:`fnav_train.train.distributed.DistributedContext`) waits for every rank."""
    path = tokenizer_path(config, run_dir)
    data = config.data
    if context.is_main and data.tokenizer == TINY_TOKENIZER and not Path(path).exists():
        from fnav_train.atomic import write_text
        from fnav_train.model.word_tokenizer import build_word_tokenizer, dataset_instructions

        texts = [text for directory in data.datasets for text in dataset_instructions(directory)]
        tokenizer = build_word_tokenizer(texts, system_prompt=data.system_prompt, user_template=data.user_template)
        write_text(path, tokenizer.to_str(pretty=True))
    context.barrier()
    chat = open_tokenizer(config, path)
    check_instructions_readable(config, chat, context)
    return path, chat


def check_instructions_readable(config: RunConfig, chat, context) -> None:
    """Reports the share of unknown tokens of the run's tokenizer ``chat`` in every dataset's
    instructions (a sample of ``RATE_SAMPLE_EPISODES`` each); above ``data.max_unknown_rate`` the
    run is refused (rank 0 reports; every rank refuses)."""
    data = config.data
    if data.use_human_text:
        return  # the prompts are the stored human turns, not instructions in a template
    from fnav_train.model.word_tokenizer import RATE_SAMPLE_EPISODES, dataset_instructions, unknown_token_rate

    problems = []
    for directory in data.datasets:
        rate = unknown_token_rate(chat.tokenizer, dataset_instructions(directory, RATE_SAMPLE_EPISODES))
        context.print(f"instructions of {directory}: {rate.describe()}")
        if rate.rate > data.max_unknown_rate:
            problems.append(f"{directory}: {rate.describe()}")
    if problems:
        raise ConfigError(
            f"data.tokenizer: {tokenizer_path(config)} cannot read the instructions (more than data.max_unknown_rate "
            f"= {100 * data.max_unknown_rate:g}% unknown tokens): " + "; ".join(problems) + ". A model "
            "that cannot read its instruction learns the action prior and nothing else: use the model's own "
            f"tokenizer, data.tokenizer: {TINY_TOKENIZER} for a tiny model, or raise data.max_unknown_rate")
