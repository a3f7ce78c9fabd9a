"""A dataset's prompts tokenised once, so that a loader starts without parsing ``tokenizer.json``.

Loading Qwen3's 11 MB ``tokenizer.json`` takes 0.5-0.8 s, most of the time to a loader's first
batch. A loader needs the tokenizer for only a few things: the special tokens' ids, the prompt's
fixed pieces, the four answers and each episode's user text (the template with the
instruction). :func:`fnav_data.text.cache_writer.write_text_cache` tokenises those once into
``DATASET/text/<key>/`` (``key`` names the tokenizer file's bytes and the prompt options), and
:class:`fnav_data.text.chat.ChatTokenizer` given that directory takes them from there (this module
is the format and its reader), loading the tokenizer only for a text the cache does not hold (a
changed instruction, a new answer): the ids are the tokenizer's either way.

    fnav-data tokenize DATASET --tokenizer Qwen3-VL-4B/tokenizer.json

``fnav_data.loader.FutureNavDataset(path, "tokenizer.json")`` finds the cache by itself
(``ChatTokenizer(path, dataset=DIR)``); a dataset without one loads as before.

Files: ``meta.json`` (format, tokenizer digest, prompt options, special ids, fixed pieces,
answers, episode count), ``user_ids.npy`` (int32, every episode's user text's ids one after
another), ``user_offsets.npy`` (int64 ``[episodes + 1]``) and ``instruction_digest.npy``
(uint64, a 64-bit BLAKE2b digest of each episode's instruction, checked before an entry is used:
a cache consulted for another dataset's episode, or an instruction changed since, is a miss) and
``ids_digest.npy`` (uint64, the digest of each entry's ids, checked on every read: a mismatch is a
:class:`fnav_data.CorruptDatasetError`, never ids used unchecked). ``meta.json`` carries the
digest of its own content (``checksum``), checked at open.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fnav_data.errors import CorruptDatasetError

FORMAT = 1
TEXT_DIR = "text"


def tokenizer_digest(path: str | os.PathLike) -> str:
    """A digest of the tokenizer file's bytes (what a cache's ids are valid for)."""
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_key(digest: str, system_prompt: str | None, user_template: str) -> str:
    """The directory name of a cache for this tokenizer and these prompt options."""
    h = hashlib.blake2b(json.dumps([FORMAT, digest, system_prompt, user_template]).encode(), digest_size=12)
    return h.hexdigest()


def digest64(data: bytes) -> int:
    """The 64-bit BLAKE2b digest the cache keeps of each instruction and each entry's ids."""
    return int.from_bytes(hashlib.blake2b(data, digest_size=8).digest(), "little")


def instruction_digest(instruction: str) -> int:
    return digest64(instruction.encode("utf-8"))


def meta_checksum(meta: dict[str, Any]) -> str:
    """The digest ``meta.json`` carries of the rest of its content."""
    body = {k: v for k, v in meta.items() if k != "checksum"}
    return hashlib.blake2b(json.dumps(body, sort_keys=True).encode(), digest_size=16).hexdigest()


def _damaged(root: Path, file: str, detail: str, problem: str = "format") -> CorruptDatasetError:
    return CorruptDatasetError(f"{root / file}: the text cache is damaged ({detail}); rerun fnav-data tokenize",
                               problem=problem, file=str(root / file))


class TextCache:
    """An opened cache: its ``meta`` and, per episode, the user text's ids (memory-mapped)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        file = "meta.json"
        try:
            self.meta: dict[str, Any] = json.loads((self.root / file).read_text())
            if self.meta.get("format") != FORMAT:
                raise ValueError(f"format {self.meta.get('format')!r}, this fnav reads {FORMAT}")
            if self.meta.get("checksum") != meta_checksum(self.meta):
                raise _damaged(self.root, file, "its content does not match its checksum", "checksum")
            arrays = {}
            for name in ("user_ids", "user_offsets", "instruction_digest", "ids_digest"):
                file = f"{name}.npy"
                arrays[name] = np.load(self.root / file, mmap_mode="r")
            file = "meta.json"
            self.ids, self.offsets = arrays["user_ids"], arrays["user_offsets"]
            self.digest, self.ids_digest = arrays["instruction_digest"], arrays["ids_digest"]
            n = self.meta["episodes"]
            if (len(self.offsets), len(self.digest), len(self.ids_digest)) != (n + 1, n, n):
                raise ValueError("its arrays disagree with its meta.json")
            if self.offsets[-1] != len(self.ids):
                raise ValueError("its offsets do not end at its ids' length")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise _damaged(self.root, file, str(e)) from e

    def __getstate__(self) -> dict[str, Any]:
        return {"root": self.root}  # reopened (mapped again) where it is unpickled

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["root"])

    def user_ids(self, episode: Any, instruction: str) -> np.ndarray | None:
        """Episode ``episode``'s user-text ids, or None where the cache does not hold this
        instruction for it."""
        if not isinstance(episode, (int, np.integer)) or not 0 <= episode < len(self.digest):
            return None
        if int(self.digest[episode]) != instruction_digest(instruction):
            return None
        ids = np.asarray(self.ids[self.offsets[episode]:self.offsets[episode + 1]])
        if digest64(ids.tobytes()) != int(self.ids_digest[episode]):
            raise _damaged(self.root, "user_ids.npy", f"episode {episode}'s ids do not match their digest", "checksum")
        return ids.astype(np.int64)


def find_text_cache(dataset: str | os.PathLike, tokenizer: str | os.PathLike, system_prompt: str | None,
                    user_template: str) -> Path | None:
    """The dataset's cache for this tokenizer file and prompt options, if one was written."""
    root = Path(dataset) / TEXT_DIR / cache_key(tokenizer_digest(tokenizer), system_prompt, user_template)
    return root if (root / "meta.json").is_file() else None
