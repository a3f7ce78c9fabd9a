"""A tiny model reads its instructions: the run's word tokenizer covers its datasets' words, the
trainer reports every dataset's unknown-token rate at the start and refuses a tokenizer that
cannot read them, and the tokenizer travels with the run (eval, export)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fnav_helpers import needs_qwen_tokenizer, qwen_tokenizer_json
from fnav_train import cli
from fnav_train.model.tiny import tiny_vocabulary
from fnav_train.model.word_tokenizer import (
    SPECIAL_TOKENS,
    build_word_tokenizer,
    dataset_instructions,
    unknown_token_id,
    unknown_token_rate,
)

SMOKE = Path(__file__).resolve().parents[2] / "src-train" / "configs" / "smoke-cpu.yaml"


def test_every_instruction_word_is_its_own_token_and_the_prompt_stays_readable():
    texts = ["Turn left and walk into the kitchen.", "Stop next to the red sofa, then wait."]
    tokenizer = build_word_tokenizer(texts)
    for text in texts:
        encoding = tokenizer.encode(text, add_special_tokens=False)
        assert unknown_token_id(tokenizer) not in encoding.ids
        assert tokenizer.decode(encoding.ids) .replace(" ,", ",").replace(" .", ".") == text
    for name in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"):
        assert len(tokenizer.encode(name, add_special_tokens=False).ids) == 1
    size, ids = tiny_vocabulary(tokenizer)
    assert ids["image_token_id"] == tokenizer.token_to_id("<|image_pad|>") == 500 and size == 506
    assert build_word_tokenizer(texts).to_str() == tokenizer.to_str()  # deterministic


def test_a_vocabulary_larger_than_the_tiny_default_moves_the_special_tokens_after_it():
    words = [f"w{i}" for i in range(900)]
    tokenizer = build_word_tokenizer([" ".join(words)])
    size, ids = tiny_vocabulary(tokenizer)
    first_special = min(tokenizer.token_to_id(token) for token in SPECIAL_TOKENS)
    assert first_special > max(tokenizer.token_to_id(word) for word in words)
    assert size == first_special + len(SPECIAL_TOKENS) and ids["vision_end_token_id"] < size


def test_a_template_showing_the_step_gives_every_step_of_a_vlnce_episode_a_word():
    template = "Step {step}. Your task is to {instruction}"
    tokenizer = build_word_tokenizer(["walk on"], user_template=template)
    assert unknown_token_id(tokenizer) not in tokenizer.encode("Step 0. Step 499. Step 511.",
                                                                add_special_tokens=False).ids
    assert unknown_token_id(tokenizer) in tokenizer.encode("512", add_special_tokens=False).ids
    assert tokenizer.token_to_id("step") is None  # the placeholder's name is no word of the prompt
    assert build_word_tokenizer(["walk on"]).token_to_id("7") is None  # the released prompt shows no step


def test_the_unknown_rate_names_the_words_the_prompt_only_vocabulary_misses():
    rate = unknown_token_rate(build_word_tokenizer(), ["Turn left into the kitchen", "turn right"])
    assert rate.texts == 2 and rate.tokens == 7
    assert rate.unknown == 6 and rate.unknown_words["Turn"] == 1 and rate.unknown_words["kitchen"] == 1
    assert "85.7% unknown tokens (6 of 7 in 2 instructions)" in rate.describe()


@needs_qwen_tokenizer
def test_a_byte_level_bpe_reads_every_word():
    from tokenizers import Tokenizer

    qwen = qwen_tokenizer_json()
    assert unknown_token_rate(Tokenizer.from_file(str(qwen)), ["Turn left into the kitchen"]).rate == 0.0


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    from fnav_helpers import build_with_targets

    return build_with_targets(tmp_path_factory.mktemp("words"), n_videos=3, seed=4, episode_len=(3, 5))


def _train(shards, out, *extra):
    settings = [f"data.datasets=[{shards}]", "schedule.total_steps=1", "schedule.warmup_steps=0", "checkpoint.every=1",
                "data.num_workers=0", "logging.tensorboard=false", "logging.progress_bar=false", *extra]
    return cli.main(["train", "--config", str(SMOKE), "--out", str(out),
                     *[part for setting in settings for part in ("--set", setting)]])


def test_a_tiny_run_makes_its_tokenizer_from_its_data_and_keeps_it(shards, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train(shards, run) == 0
    assert "0.0% unknown tokens" in capsys.readouterr().err
    saved = json.loads((run / "tokenizer.json").read_text())
    words = set(saved["model"]["vocab"])
    for text in dataset_instructions(shards):
        assert set(text.replace(",", " ").replace(".", " ").split()) <= words
    # eval reads the run's own file, and reports the rate of what it evaluates
    assert cli.main(["eval", str(run), "--max-batches", "1"]) == 0
    assert "its instructions: 0.0% unknown tokens" in capsys.readouterr().out
    # export carries it, so the agent and the robot server read the same words
    assert cli.main(["export", str(run), str(tmp_path / "model")]) == 0
    assert (tmp_path / "model" / "tokenizer.json").read_text() == (run / "tokenizer.json").read_text()


def test_a_tokenizer_that_cannot_read_the_instructions_is_refused(shards, tmp_path, capsys):
    prompt_only = tmp_path / "prompt-only.json"
    build_word_tokenizer().save(str(prompt_only))
    assert _train(shards, tmp_path / "refused", f"data.tokenizer={prompt_only}") == 2
    err = capsys.readouterr().err
    assert "cannot read the instructions" in err and "unknown tokens" in err and str(shards) in err
    assert not (tmp_path / "refused" / "checkpoints").exists()
    # ... unless the threshold says otherwise
    assert _train(shards, tmp_path / "allowed", f"data.tokenizer={prompt_only}", "data.max_unknown_rate=1.0") == 0


def test_the_tokenizer_command_covers_every_dataset_given(shards, tmp_path, capsys):
    out = tmp_path / "tokenizer.json"
    assert cli.main(["tokenizer", str(shards), "--out", str(out)]) == 0
    assert f"{shards}: 0.0% unknown tokens" in capsys.readouterr().out
    assert cli.main(["tokenizer", str(shards), "--out", str(out)]) == 1
    assert "exists" in capsys.readouterr().err
    assert _train(shards, tmp_path / "run", f"data.tokenizer={out}") == 0
