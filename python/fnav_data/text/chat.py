"""Chat text for Qwen3-VL: one per-step sample to ``input_ids``, ``labels``, ``mm_token_type_ids``.

:class:`ChatTokenizer` gives, token for token, what transformers' ``Qwen3VLProcessor`` gives
for the Qwen3-VL-Instruct chat template followed by the processor's ``<|image_pad|>``
expansion, without rendering Jinja or re-tokenising the whole prompt per sample:

>>> from fnav_data.text.chat import ChatTokenizer, collate_text
>>> chat = ChatTokenizer("tokenizer.json")                                   # doctest: +SKIP
>>> s = chat.encode("walk past the sofa", [300] * 9, "MOVE_FORWARD", instruction_key=17)  # doctest: +SKIP
>>> batch = collate_text([s, s2], chat.pad_id)                               # doctest: +SKIP

The rendered sequence (Qwen3-VL-Instruct template; images first, as the released agent sends
them; ``N_i = t*h*w // merge_size**2`` pads for image ``i``)::

    <|im_start|>system\\n{system}<|im_end|>\\n
    <|im_start|>user\\n<|vision_start|><|image_pad|>*N_0<|vision_end|>...{user text}<|im_end|>\\n
    <|im_start|>assistant\\n{answer}<|im_end|>\\n

- The Qwen3-VL-Instruct template puts the image blocks back to back (no separator, no
  ``Picture i:`` unless ``add_vision_id``), adds *no* default system turn (unlike Qwen2-VL's
  "You are a helpful assistant."), and renders the assistant turn verbatim (no ``<think>``
  block: that is the Thinking variant's template). ``system_prompt=None`` drops the system turn.
- With ``answer=None`` the sequence ends with the generation prompt
  ``<|im_start|>assistant\\n`` (inference) and every label is -100.
- ``labels`` are -100 except the answer's tokens and, with ``label_im_end=True`` (default),
  the ``<|im_end|>`` that closes the answer, so that a fine-tuned policy learns to stop
  generating; the ``\\n`` after it stays -100 unless ``label_newline=True``, which is what the
  released FutureNav trainer labels (its whole assistant turn after ``<|im_start|>assistant\\n``:
  ``tests/train/test_released_samples.py``).
- ``mm_token_type_ids`` is what ``ProcessorMixin.create_mm_token_type_ids`` gives for
  Qwen3-VL in transformers 5.x: 1 on ``<|image_pad|>`` only (``image_token_ids`` is
  ``[image_token_id]``), 0 on ``<|vision_start|>``/``<|vision_end|>`` and all text. The model's
  ``get_rope_index`` groups consecutive 1s into one image, which is why the 0-typed
  ``<|vision_end|><|vision_start|>`` between two images matters.

Why concatenation is exact
--------------------------
The tokenizer splits its input on added tokens first and then normalises (NFC),
pre-tokenises and BPE-merges each stretch of text between two added tokens on its own. Every
piece this module tokenises is one whole such stretch (e.g. the user text from
``<|vision_end|>`` to ``<|im_end|>``, or ``assistant\\n{answer}`` up to ``<|im_end|>``), so no
merge can cross a piece boundary: the concatenation equals tokenising the rendered string,
whatever the instruction holds (leading/trailing spaces, newlines, combining marks, even
special-token text). ``tests/test_text.py`` checks it against ``tokenizer.encode`` of the
whole string and against ``Qwen3VLProcessor`` itself.

Cost: fixed pieces are tokenised at construction; the user text (with the instruction) once
per ``instruction_key`` (an LRU of ``cache_size`` entries; without a key, the instruction
string is the key); each distinct answer once. A sample is then a few slice assignments.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Hashable, Sequence
from typing import Any

import numpy as np

from fnav_data import _core

__all__ = [
    "DEFAULT_SYSTEM_PROMPT",
    "IGNORE_INDEX",
    "IMAGE_PLACEHOLDER",
    "STEP_FIELD",
    "ChatTokenizer",
    "collate_text",
    "image_token_counts",
    "instruction_donors",
]

IGNORE_INDEX = -100

#: The released FutureNav evaluation agent's system prompt (its typo "your should" kept).
DEFAULT_SYSTEM_PROMPT = (
    "You are a visual language navigation model, and your should go to the locations to complete "
    "the given task. Compare the observation and instruction to infer your current progress, and "
    "then select the correct direction from the candidates to go to the target location and "
    "finish the task."
)

#: In a user template: the current frame's step in its episode (0 at the first frame), as a
#: number. Ours, not the released prompt's: once the history is spread by linspace (t > 8) the
#: frames alone no longer say how far the episode has come.
STEP_FIELD = "{step}"

#: The image placeholder of chat-source human turns (JanusVLN/FutureNav per-step JSON).
IMAGE_PLACEHOLDER = "<image>"

IM_START, IM_END = "<|im_start|>", "<|im_end|>"
VISION_START, VISION_END, IMAGE_PAD = "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"
PAD_TOKEN = "<|endoftext|>"


def instruction_donors(count: int, seed: int = 0) -> list[int]:
    """For an evaluation with instructions shuffled across episodes: ``donors[i]`` is the episode
    whose instruction episode ``i`` is given instead of its own. A random cycle through every
    episode (fixed by ``seed``), so no episode keeps its own and every instruction is used once."""
    if count < 2:
        raise ValueError(f"shuffling instructions needs at least 2 episodes, got {count}")
    order = np.random.default_rng(seed).permutation(count)
    donors = [0] * count
    for k in range(count):
        donors[int(order[(k + 1) % count])] = int(order[k])
    return donors


def image_token_counts(image_grid_thw: Any, merge_size: int = _core.MERGE_SIZE) -> list[int]:
    """``<|image_pad|>`` count per image, as ``Qwen3VLProcessor.replace_image_token``: ``t*h*w // merge**2``."""
    grid = np.asarray(image_grid_thw, dtype=np.int64).reshape(-1, 3)
    return [int(n) for n in grid.prod(axis=1) // (merge_size * merge_size)]


def _backend(tokenizer: Any) -> Any:
    if isinstance(tokenizer, (str, os.PathLike)):
        from tokenizers import Tokenizer

        return Tokenizer.from_file(os.fspath(tokenizer))
    # a transformers fast tokenizer: use its Rust tokenizer directly
    return getattr(tokenizer, "backend_tokenizer", tokenizer)


class ChatTokenizer:
    """Per-step VLN samples to Qwen3-VL token arrays, equal to the processor + chat template.

    Args:
        tokenizer: a ``tokenizers.Tokenizer``, a path to a ``tokenizer.json``, or a transformers
            fast tokenizer (its ``backend_tokenizer`` is used). Anything with
            ``encode(text, add_special_tokens=False).ids`` and ``token_to_id`` works.
        system_prompt: the system turn's text; ``None`` for no system turn. Default: the
            released evaluation prompt.
        user_template: the user text after the images; ``{instruction}`` is replaced by the
            instruction and ``{step}`` (:data:`STEP_FIELD`, optional) by the current frame's
            step in the episode. Default: the released evaluation text.
        use_human_text: build the user turn from the sample's stored human turn (``human_text``
            of :meth:`encode`), each ``<image>`` placeholder becoming that image's vision block,
            instead of images + ``user_template``. As the released builder does, a ``\n`` right
            after a placeholder goes (it replaces ``<image>\n`` by ``<image>``).
        label_im_end: also train on the ``<|im_end|>`` closing the answer (default True).
        label_newline: also train on the ``\\n`` after that ``<|im_end|>`` (default False; the
            released trainer does, which changes the mean the policy loss is taken over).
        cache_size: entries of the per-episode user-text LRU.
        dataset: a dataset directory: where it has a text cache (``fnav_data.text.cache``,
            ``fnav-data tokenize``) for this ``tokenizer.json`` file and these prompt options, the
            ids come from it and the tokenizer file is parsed only for a text the cache does not
            hold (the same ids either way). Only for a ``tokenizer`` given as a path.
    """

    def __init__(
        self,
        tokenizer: Any,
        *,
        system_prompt: str | None = DEFAULT_SYSTEM_PROMPT,
        user_template: str = _core.DEFAULT_PROMPT,
        use_human_text: bool = False,
        label_im_end: bool = True,
        label_newline: bool = False,
        cache_size: int = 4096,
        image_placeholder: str = IMAGE_PLACEHOLDER,
        dataset: str | os.PathLike | None = None,
    ) -> None:
        from fnav_data.text.cache import TextCache, find_text_cache

        is_path = isinstance(tokenizer, (str, os.PathLike))
        self._source = os.fspath(tokenizer) if is_path else None
        self._tokenizer = None if is_path else _backend(tokenizer)  # a path is parsed on first use
        self.system_prompt = system_prompt
        self.user_template = user_template
        #: Whether a prompt depends on its step as well as its instruction (no text cache then).
        self.shows_step = STEP_FIELD in user_template and not use_human_text
        self.use_human_text = use_human_text
        self.label_im_end = label_im_end
        self.label_newline = label_newline
        self.cache_size = int(cache_size)
        self.image_placeholder = image_placeholder
        if self.cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self._user_cache: OrderedDict[Hashable, tuple[str, np.ndarray]] = OrderedDict()
        self._run_cache: OrderedDict[Hashable, tuple[str, np.ndarray]] = OrderedDict()
        self._answer_cache: dict[str, tuple[np.ndarray, int]] = {}
        self.cache_hits = 0
        self.cache_misses = 0
        texts = self._piece_texts()
        self._text_cache = None
        if dataset is not None and self._source is not None and not use_human_text and not self.shows_step:
            found = find_text_cache(dataset, self._source, system_prompt, user_template)
            self._text_cache = TextCache(found) if found is not None else None
        if self._text_cache is not None:
            meta = self._text_cache.meta
            ids, pieces = meta["tokens"], meta["pieces"]
            for answer, entry in meta["answers"].items():
                self._answer_cache[answer] = (np.asarray(entry["ids"], dtype=np.int64), int(entry["labels_from"]))
        else:
            ids, pieces = self._token_ids(), {name: self._tok(text) for name, text in texts.items()}
        self.im_start_id, self.im_end_id = ids[IM_START], ids[IM_END]
        self.vision_start_id, self.vision_end_id = ids[VISION_START], ids[VISION_END]
        self.image_pad_id, self.pad_id = ids[IMAGE_PAD], ids[PAD_TOKEN]
        # Fixed pieces. Each ends at an added token (or the end of the text), see module doc.
        as_ids = lambda name: np.asarray(pieces[name], dtype=np.int64)  # noqa: E731
        self._head = as_ids("head")        # ... <|im_start|>
        self._user_nl = as_ids("user_nl")  # before the 1st image
        self._mid = as_ids("mid")          # end of user turn
        self._gen = as_ids("gen")          # generation prompt
        self._nl = as_ids("nl")            # after the answer's <|im_end|>

    @property
    def tokenizer(self) -> Any:
        """The tokenizer (a ``tokenizers.Tokenizer``); a path is parsed on first use."""
        if self._tokenizer is None:
            self._tokenizer = _backend(self._source)
        return self._tokenizer

    def _token_ids(self) -> dict[str, int]:
        def tid(tok: str) -> int:
            i = self.tokenizer.token_to_id(tok)
            if i is None:
                raise ValueError(f"tokenizer has no {tok!r} token: not a Qwen3-VL tokenizer")
            return int(i)

        return {tok: tid(tok) for tok in (IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, PAD_TOKEN)}

    def _piece_texts(self) -> dict[str, str]:
        head = "" if self.system_prompt is None else f"{IM_START}system\n{self.system_prompt}{IM_END}\n"
        return {"head": head + IM_START, "user_nl": "user\n", "mid": f"{IM_END}\n{IM_START}", "gen": "assistant\n",
                "nl": "\n"}

    def fixed_pieces(self) -> dict[str, Any]:
        """The special tokens' ids and the fixed pieces' ids (what a text cache stores)."""
        return {"tokens": self._token_ids(),
                "pieces": {name: [int(t) for t in self._tok(text)] for name, text in self._piece_texts().items()}}

    # -- tokenising pieces --------------------------------------------------------------------

    def _tok(self, text: str) -> np.ndarray:
        if not text:
            return np.empty(0, dtype=np.int64)
        return np.asarray(self.tokenizer.encode(text, add_special_tokens=False).ids, dtype=np.int64)

    def _lru(self, cache: OrderedDict, key: Hashable, text: str) -> np.ndarray:
        hit = cache.get(key)
        if hit is not None and hit[0] == text:
            cache.move_to_end(key)
            self.cache_hits += 1
            return hit[1]
        self.cache_misses += 1
        ids = self._tok(text)
        cache[key] = (text, ids)
        cache.move_to_end(key)
        if len(cache) > self.cache_size:
            cache.popitem(last=False)
        return ids

    def user_text(self, instruction: str, step: int | None = None) -> str:
        """The template's user text for ``instruction`` at ``step`` (needed when the template
        shows :data:`STEP_FIELD`; an instruction holding either field's text is kept as it is)."""
        parts = self.user_template.split(STEP_FIELD) if self.shows_step else [self.user_template]
        if len(parts) > 1 and step is None:
            raise ValueError(f"the user template shows {STEP_FIELD}: give the sample's step")
        filled = [part.replace("{instruction}", instruction) for part in parts]
        return str(int(step)).join(filled) if len(parts) > 1 else filled[0]

    def _answer(self, answer: str) -> tuple[np.ndarray, int]:
        hit = self._answer_cache.get(answer)
        if hit is None:
            ids = self._tok("assistant\n" + answer)
            n = len(self._gen)
            if not np.array_equal(ids[:n], self._gen):
                # a merge across "assistant\n" and the answer (an answer starting with a
                # newline): label from the first token that differs
                n = next(i for i in range(n) if ids[i] != self._gen[i])
            hit = (ids, n)
            if len(self._answer_cache) < 1024:
                self._answer_cache[answer] = hit
        return hit

    # -- the sample ----------------------------------------------------------------------------

    def _human_text_parts(self, human_text: str) -> list[str]:
        """A stored human turn's text between its image placeholders, the ``\n`` after each
        placeholder dropped as the released builder drops it."""
        placeholder = self.image_placeholder
        return human_text.replace(placeholder + "\n", placeholder).split(placeholder)

    def _user_runs(
        self, instruction: str, counts: Sequence[int], key: Hashable | None, human_text: str | None,
        step: int | None = None,
    ) -> list[np.ndarray]:
        """Token runs between the images: ``len(counts) + 1`` arrays (run i precedes image i)."""
        n = len(counts)
        if self.use_human_text:
            if human_text is None:
                raise ValueError("use_human_text=True needs the sample's human_text")
            texts = self._human_text_parts(human_text)
            if len(texts) - 1 != n:
                raise ValueError(
                    f"human_text has {len(texts) - 1} {self.image_placeholder!r} placeholders but "
                    f"{n} image token counts were given"
                )
            texts[0] = "user\n" + texts[0]
            runs = []
            for t in texts:
                runs.append(self._lru(self._run_cache, t, t))
            return runs
        text = self.user_text(instruction, step)
        key = instruction if key is None else key
        if self.shows_step:
            key = (key, int(step))  # type: ignore[arg-type]  # user_text refused a missing step
        if n == 0:
            return [self._lru(self._user_cache, ("u", key), "user\n" + text)]
        last = self._text_cache.user_ids(key, instruction) if self._text_cache is not None else None
        if last is None:
            last = self._lru(self._user_cache, key, text)
        empty = np.empty(0, dtype=np.int64)
        return [self._user_nl] + [empty] * (n - 1) + [last]

    def encode(
        self,
        instruction: str,
        image_token_counts: Sequence[int],
        answer: str | None,
        *,
        instruction_key: Hashable | None = None,
        human_text: str | None = None,
        step: int | None = None,
    ) -> dict[str, np.ndarray]:
        """One sample: 1-D int64 ``input_ids``, ``labels``, ``mm_token_type_ids``, ``attention_mask``.

        Args:
            instruction: the episode's instruction (unused with ``use_human_text``).
            image_token_counts: ``<|image_pad|>`` tokens per image, in order (history frames,
                then the current one); see :func:`image_token_counts`.
            answer: the assistant's answer (an action name), or ``None`` for an inference
                prompt ending with ``<|im_start|>assistant\\n``.
            instruction_key: cache key of the instruction, e.g. the episode index; the cached
                text is checked against ``instruction``, so a reused key never gives stale ids.
            human_text: the stored human turn with ``<image>`` placeholders; used only when
                the tokenizer was built with ``use_human_text=True``.
            step: the current frame's step in its episode; needed when the user template shows
                :data:`STEP_FIELD`.
        """
        counts = [int(c) for c in image_token_counts]
        if any(c < 1 for c in counts):
            raise ValueError(f"image token counts must be >= 1, got {counts}")
        runs = self._user_runs(instruction, counts, instruction_key, human_text, step)
        if answer is None:
            tail, n_skip, n_ans = self._gen, 0, 0
        else:
            ans, n_skip = self._answer(answer)
            n_ans = len(ans) - n_skip
            tail = ans
        total = (
            len(self._head) + sum(len(r) for r in runs) + sum(counts) + 2 * len(counts)
            + len(self._mid) + len(tail) + (0 if answer is None else 1 + len(self._nl))
        )
        ids = np.empty(total, dtype=np.int64)
        mm = np.zeros(total, dtype=np.int64)
        pos = 0

        def put(a: np.ndarray) -> None:
            nonlocal pos
            ids[pos:pos + len(a)] = a
            pos += len(a)

        put(self._head)
        for i, c in enumerate(counts):
            put(runs[i])
            ids[pos] = self.vision_start_id
            ids[pos + 1:pos + 1 + c] = self.image_pad_id
            mm[pos + 1:pos + 1 + c] = 1
            ids[pos + 1 + c] = self.vision_end_id
            pos += c + 2
        put(runs[-1])
        put(self._mid)
        put(tail)
        labels = np.full(total, IGNORE_INDEX, dtype=np.int64)
        if answer is not None:
            ids[pos] = self.im_end_id
            start, stop = pos - n_ans, pos + (1 if self.label_im_end else 0)
            labels[start:stop] = ids[start:stop]
            pos += 1
            put(self._nl)
            if self.label_newline:
                labels[pos - len(self._nl):pos] = ids[pos - len(self._nl):pos]
        assert pos == total
        return {
            "input_ids": ids,
            "labels": labels,
            "mm_token_type_ids": mm,
            "attention_mask": np.ones(total, dtype=np.int64),
        }

    def render(
        self,
        instruction: str,
        image_token_counts: Sequence[int] | int,
        answer: str | None,
        *,
        human_text: str | None = None,
        expand: bool = True,
        step: int | None = None,
    ) -> str:
        """The prompt as text (for inspection): the chat template's output, with the
        ``<|image_pad|>`` expansion when ``expand`` (else one pad per image, as the template
        writes it). ``image_token_counts`` may be a number of images when ``expand=False``."""
        counts = [1] * image_token_counts if isinstance(image_token_counts, int) else list(image_token_counts)
        blocks = [VISION_START + IMAGE_PAD * (c if expand else 1) + VISION_END for c in counts]
        if self.use_human_text:
            if human_text is None:
                raise ValueError("use_human_text=True needs the sample's human_text")
            texts = self._human_text_parts(human_text)
            if len(texts) - 1 != len(counts):
                raise ValueError("placeholder count does not match the image count")
            user = texts[0] + "".join(b + t for b, t in zip(blocks, texts[1:]))
        else:
            user = "".join(blocks) + self.user_text(instruction, step)
        head = "" if self.system_prompt is None else f"{IM_START}system\n{self.system_prompt}{IM_END}\n"
        s = f"{head}{IM_START}user\n{user}{IM_END}\n{IM_START}assistant\n"
        return s if answer is None else f"{s}{answer}{IM_END}\n"

    def collate(self, samples: Sequence[dict[str, Any]], *, padding_side: str = "right") -> dict[str, Any]:
        """:func:`collate_text` with this tokenizer's pad id (``<|endoftext|>``)."""
        return collate_text(samples, self.pad_id, padding_side=padding_side)

    def __getstate__(self) -> dict[str, Any]:
        # the LRUs are per process: a pickled copy (DataLoader spawn workers) starts them empty (the
        # answers' few ids travel: with a text cache, they are what spares the tokenizer's parse)
        state = self.__dict__.copy()
        state["_user_cache"], state["_run_cache"] = OrderedDict(), OrderedDict()
        return state


_PAD_VALUES = {"labels": IGNORE_INDEX, "mm_token_type_ids": 0, "attention_mask": 0}


def collate_text(
    samples: Sequence[dict[str, Any]],
    pad_id: int,
    *,
    padding_side: str = "right",
    keys: Sequence[str] = ("input_ids", "labels", "mm_token_type_ids", "attention_mask"),
) -> dict[str, Any]:
    """Pad encoded samples to the batch's longest into ``[B, L]`` int64 torch tensors.

    ``input_ids`` pad with ``pad_id``, ``labels`` with -100, ``mm_token_type_ids`` and
    ``attention_mask`` with 0. ``padding_side="right"`` for training, ``"left"`` for batched
    generation. Keys missing from the samples are skipped.
    """
    import torch

    if padding_side not in ("right", "left"):
        raise ValueError(f"padding_side must be 'right' or 'left', got {padding_side!r}")
    if not samples:
        raise ValueError("collate_text needs at least one sample")
    lengths = [len(s["input_ids"]) for s in samples]
    width = max(lengths)
    out: dict[str, Any] = {}
    for key in keys:
        if key not in samples[0]:
            continue
        fill = pad_id if key == "input_ids" else _PAD_VALUES.get(key, 0)
        arr = np.full((len(samples), width), fill, dtype=np.int64)
        for row, (s, n) in enumerate(zip(samples, lengths)):
            v = np.asarray(s[key], dtype=np.int64)
            if len(v) != n:
                raise ValueError(f"sample {row}: {key} has length {len(v)}, input_ids {n}")
            if padding_side == "right":
                arr[row, :n] = v
            else:
                arr[row, width - n:] = v
        out[key] = torch.from_numpy(arr)
    return out
