"""Word-level tokenizers for models trained from scratch (``model.kind: tiny``), and the check
that a run's tokenizer can read its instructions.

A tiny model has no pretrained vocabulary. Its tokenizer is a ``tokenizers`` word-level model
whose words are the prompt's (system prompt, user template, chat roles), the action names and
every word of the instructions it is built from; other words map to one unknown token, ``[UNK]``.
The chat template's special tokens (``<|im_start|>``, ``<|image_pad|>``, ...) are kept, so
:class:`fnav_data.text.ChatTokenizer` and the loader drive it as they drive Qwen's. Words are
split as ``\\w+|[^\\w\\s]+`` (``tokenizers``' ``Whitespace``), case kept, so every action name
is one token.

>>> from fnav_train.model.word_tokenizer import build_word_tokenizer, dataset_instructions
>>> tokenizer = build_word_tokenizer(dataset_instructions("datasets/world-train"))   # doctest: +SKIP
>>> tokenizer.save("tokenizer.json")                                                # doctest: +SKIP

Ids: 0 is the pad token ``<|endoftext|>``, 1 ``[UNK]``; the words follow from 20 in sorted order,
then the special tokens: from 500 while the words fit below it (the ids of
:func:`fnav_train.model.tiny.tiny_qwen3vl_config`'s defaults), else right after the last word. The tiny
model takes its vocabulary size and special-token ids from the tokenizer.

:func:`unknown_token_rate` measures what a tokenizer cannot read: the share of an instruction
sample's tokens that are the unknown token (a byte-level BPE such as Qwen's has none, so ~0%).
A word vocabulary made from the prompt alone leaves every content word of an instruction unknown.
"""

from __future__ import annotations

import json
import os
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from fnav_data._core import ACTION_NAMES, DEFAULT_PROMPT
from fnav_data.text import DEFAULT_SYSTEM_PROMPT, STEP_FIELD

PAD, UNK = "<|endoftext|>", "[UNK]"
#: The chat template's added tokens, in id order after the pad token.
SPECIAL_TOKENS = ("<|image_pad|>", "<|video_pad|>", "<|vision_start|>", "<|vision_end|>", "<|im_end|>",
                  "<|im_start|>")
FIRST_WORD_ID = 20  # ids 2..19 stay free
FIRST_SPECIAL_ID = 500
#: What a word is: the ``Whitespace`` pre-tokenizer's pattern.
WORD_PATTERN = re.compile(r"\w+|[^\w\s]+")
#: Instructions read per dataset for the unknown-token rate (spread evenly over its episodes).
RATE_SAMPLE_EPISODES = 2000
#: Steps a prompt showing ``{step}`` can name with a word of its own: every step of a VLN-CE
#: episode (its step limit is 500); a later one is unknown.
STEP_WORDS = 512


def words_of(text: str) -> list[str]:
    return WORD_PATTERN.findall(text)


def prompt_words(system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
                 user_template: str = DEFAULT_PROMPT) -> set[str]:
    """The words of the prompt around the instruction, the chat roles and the action names (and
    the step numbers, where the template shows the step)."""
    template = user_template.replace("{instruction}", " ").replace(STEP_FIELD, " ")
    text = " ".join([system_prompt or "", template, "system user assistant", *ACTION_NAMES])
    steps = {str(step) for step in range(STEP_WORDS)} if STEP_FIELD in user_template else set()
    return set(words_of(text)) | steps


def build_word_tokenizer(instructions: Iterable[str] = (), *, system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
                         user_template: str = DEFAULT_PROMPT):
    """A word-level ``tokenizers.Tokenizer`` over the prompt's words and every word of
    ``instructions`` (deterministic: the same words give the same file). Without instructions,
    the prompt's words alone (every instruction word unknown): what tests of random models that
    read no instruction use."""
    from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers

    words = set(prompt_words(system_prompt, user_template))
    for text in instructions:
        words.update(words_of(text))
    words -= {PAD, UNK, *SPECIAL_TOKENS}
    ordered = sorted(words)
    first_special = max(FIRST_SPECIAL_ID, FIRST_WORD_ID + len(ordered))
    vocab = {PAD: 0, UNK: 1, **{word: FIRST_WORD_ID + i for i, word in enumerate(ordered)},
             **{token: first_special + i for i, token in enumerate(SPECIAL_TOKENS)}}
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token=UNK))
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    specials = [AddedToken(token, special=True, normalized=False) for token in (PAD, *SPECIAL_TOKENS)]
    tokenizer.add_special_tokens(specials)
    return tokenizer


def dataset_instructions(path: str | os.PathLike, limit: int | None = None) -> list[str]:
    """The instructions of a dataset's episodes (every one, or ``limit`` spread evenly over
    them, always the same ones)."""
    import fnav_data

    dataset = fnav_data.open_dataset(path)
    count = dataset.num_episodes
    if limit is None or count <= limit:
        chosen: Sequence[int] = range(count)
    else:
        chosen = sorted({i * count // limit for i in range(limit)})
    return [str(dataset.episode(i)["instruction"]) for i in chosen]


def unknown_token_id(tokenizer) -> int | None:
    """The id of the tokenizer model's unknown token, or None when it has none (byte-level BPE)."""
    model = json.loads(tokenizer.to_str()).get("model", {})
    unk = model.get("unk_token")
    return None if unk is None else tokenizer.token_to_id(unk)


@dataclass
class UnknownRate:
    """What share of a text sample's tokens the tokenizer maps to its unknown token."""

    texts: int = 0
    tokens: int = 0
    unknown: int = 0
    unknown_words: Counter = field(default_factory=Counter)

    @property
    def rate(self) -> float:
        return self.unknown / self.tokens if self.tokens else 0.0

    def describe(self, top: int = 8) -> str:
        text = f"{100 * self.rate:.1f}% unknown tokens ({self.unknown} of {self.tokens} in {self.texts} instructions)"
        if self.unknown_words:
            common = ", ".join(f"{word!r} {count}x" for word, count in self.unknown_words.most_common(top))
            text += f"; most frequent unknown words: {common}"
        return text


def unknown_token_rate(tokenizer, texts: Iterable[str]) -> UnknownRate:
    """Counts the unknown tokens of ``texts`` (``tokenizer``: a ``tokenizers.Tokenizer``)."""
    result = UnknownRate()
    unk = unknown_token_id(tokenizer)
    for text in texts:
        encoding = tokenizer.encode(text, add_special_tokens=False)
        result.texts += 1
        result.tokens += len(encoding.ids)
        if unk is None:
            continue
        for token_id, (start, end) in zip(encoding.ids, encoding.offsets):
            if token_id == unk:
                result.unknown += 1
                result.unknown_words[text[start:end]] += 1
    return result


__all__ = ["SPECIAL_TOKENS", "UnknownRate", "build_word_tokenizer", "dataset_instructions", "prompt_words",
           "unknown_token_id", "unknown_token_rate", "words_of"]
