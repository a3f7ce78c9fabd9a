"""Writes a dataset's text cache (the format and its reader: :mod:`fnav_data.text.cache`): the
prompts' fixed pieces, the four answers and every episode's user text, tokenised once.

    fnav-data tokenize DATASET --tokenizer Qwen3-VL-4B/tokenizer.json
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from fnav_data._core import ACTION_NAMES
from fnav_data.text.chat import STEP_FIELD, ChatTokenizer
from fnav_data.text.cache import (
    FORMAT,
    TEXT_DIR,
    cache_key,
    digest64,
    instruction_digest,
    meta_checksum,
    tokenizer_digest,
)


def write_text_cache(dataset: str | os.PathLike, tokenizer: str | os.PathLike, *, progress: bool = False,
                     **prompt_options: Any) -> Path:
    """Tokenises the dataset's prompts for ``tokenizer`` (a ``tokenizer.json`` path) and the
    prompt options (``system_prompt``, ``user_template``, as :class:`~fnav_data.text.chat.ChatTokenizer`
    takes them) into ``DATASET/text/<key>/``, written whole or not at all; returns the directory."""
    from fnav_data.shards import open_dataset

    chat = ChatTokenizer(os.fspath(tokenizer), **prompt_options)
    if chat.use_human_text:
        raise ValueError("a text cache holds prompts made from instructions; use_human_text prompts are per sample")
    if chat.shows_step:
        raise ValueError(f"a text cache holds one prompt per episode; a user template showing {STEP_FIELD} "
                         "gives one per step")
    digest = tokenizer_digest(tokenizer)
    ds = open_dataset(dataset)
    n = ds.num_episodes
    instructions = []
    episodes = range(n)
    if progress:
        from tqdm import tqdm

        episodes = tqdm(episodes, desc="instructions", unit=" episodes")
    for e in episodes:
        instructions.append(json.loads(ds._core.episode(e)["json"])["instruction"])
    texts = [chat.user_text(i) for i in instructions]
    encoded = chat.tokenizer.encode_batch(texts, add_special_tokens=False) if texts else []
    lengths = np.array([len(x.ids) for x in encoded], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    ids = np.fromiter((t for x in encoded for t in x.ids), dtype=np.int32, count=int(offsets[-1]))
    digests = np.array([instruction_digest(i) for i in instructions], dtype=np.uint64)
    ids_digests = np.array([digest64(ids[offsets[e]:offsets[e + 1]].tobytes()) for e in range(n)], dtype=np.uint64)
    meta = {
        "format": FORMAT, "tokenizer": digest, "system_prompt": chat.system_prompt,
        "user_template": chat.user_template, "episodes": n, **chat.fixed_pieces(),
        "answers": {a: {"ids": [int(t) for t in chat._answer(a)[0]], "labels_from": chat._answer(a)[1]}
                    for a in ACTION_NAMES},
    }
    meta["checksum"] = meta_checksum(meta)
    root = Path(dataset) / TEXT_DIR / cache_key(digest, chat.system_prompt, chat.user_template)
    tmp = root.with_name(root.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    np.save(tmp / "user_ids.npy", ids)
    np.save(tmp / "user_offsets.npy", offsets)
    np.save(tmp / "instruction_digest.npy", digests)
    np.save(tmp / "ids_digest.npy", ids_digests)
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    shutil.rmtree(root, ignore_errors=True)
    os.replace(tmp, root)
    return root
