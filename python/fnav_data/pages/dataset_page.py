"""``fnav-data view``: a built dataset as a page to look at in a browser (:mod:`fnav_data.pages.writer`).

Per episode: its frames with the action each is labelled with, the instruction, the prompt of
every step exactly as the model gets it (the tokens of the training loader,
:class:`fnav_data.loader.FutureNavDataset`, decoded one by one, and the history frames it shows)
and its feature target's statistics; above them the manifest's sources and counts
(:func:`fnav_data.inspect`) and the feature caches. Everything is read through the loader's own
index and verified reads: an episode whose bytes fail their checksum is shown as the error,
naming file, sample and frame, and the command exits 1.

>>> from fnav_data.pages.dataset_page import view_dataset
>>> result = view_dataset("datasets/mix", "views/mix", "Qwen3-VL-4B/tokenizer.json")  # doctest: +SKIP
>>> result.page, result.problems                                                   # doctest: +SKIP
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fnav_data import _core
from fnav_data.shards import inspect, open_dataset
from fnav_data.errors import FnavError, NotFoundError
from fnav_data.pages.writer import Page, card, controls, esc, facts, problem, table
from fnav_data.text import DEFAULT_SYSTEM_PROMPT, IGNORE_INDEX

#: Episodes shown when none are named.
DEFAULT_EPISODES = 12
#: The element holding the episode cards (what the controls filter and sort).
CARDS_ID = "episode-cards"
#: How the page writes a run of ``<|image_pad|>`` tokens: once, with its count.
PAD_RUN = "{token}\u00d7{count}"


@dataclass
class View:
    """What :func:`view_dataset` wrote: the page, the episodes on it, and each error met
    (a damaged episode's, naming file, sample and frame)."""

    page: Path
    episodes: int
    problems: list[FnavError] = field(default_factory=list)


def view_dataset(path: str | os.PathLike, out: str | os.PathLike, tokenizer: Any, *,
                 episodes: Sequence[str] | None = None, first: int = DEFAULT_EPISODES,
                 features: str | None = None, **loader_options: Any) -> View:
    """Writes the page of ``path`` to ``out`` (``out/index.html``). ``episodes``: episode ids to
    show (default: the first ``first``); ``features``: the feature cache whose targets are shown
    (default: the first the dataset has); ``tokenizer`` and ``loader_options`` (prompt options,
    pixel limits, ``qwen_source``) go to :class:`fnav_data.loader.FutureNavDataset`, so the
    prompts are the ones that loader gives."""
    from fnav_data.loader import FutureNavDataset

    info = inspect(path)  # a path that is no dataset fails here, before any page is written
    caches = [cache for cache in info["features"] if not cache["problem"]]
    if features is None and caches:
        features = caches[0]["name"]
    if features is not None and features not in {cache["name"] for cache in info["features"]}:
        raise NotFoundError(f"{path}: no feature cache {features!r} (it has {[c['name'] for c in info['features']]})",
                            what="feature cache", name=features)
    ds = open_dataset(path)
    loader = FutureNavDataset(path, tokenizer, features=features, dtype="uint8", missing_targets="mask",
                              shared_slots=0, **loader_options)
    problems: list[FnavError] = []
    chosen = _chosen_episodes(ds, episodes, first, problems)
    page = Page(out, f"dataset {info['path']}", f"id {info['dataset_id']}; {len(chosen)} of "
                f"{info['counts']['episodes']} episodes shown; fnav-data {_core.__version__}")
    cards = []
    for order, index in enumerate(chosen):
        try:
            cards.append(_episode_card(page, ds, loader, index, order))
        except FnavError as e:  # a damaged record: the card says so and the command fails
            problems.append(e)
            cards.append(card({"source": "", "steps": "", "order": order, "state": "damaged"},
                              f"<h3>episode #{index}</h3>" + problem(str(e))))
    if problems:
        page.section("Problems", "".join(problem(str(e)) for e in problems), anchor="problems")
    page.section("Manifest", _manifest(info), anchor="manifest")
    page.section("Prompts", _prompt_facts(loader, tokenizer, features, info), anchor="prompts")
    sources = [s["name"] for s in info["sources"]]
    page.section("Episodes", controls(CARDS_ID, [("source", "source", [(s, s) for s in sources]),
                                                   ("state", "state", [("ok", "read"), ("damaged", "damaged")])],
                                      [("order", "dataset order"), ("steps", "length (short first)"),
                                       ("-steps", "length (long first)")])
                 + f'<div class="cards" id="{CARDS_ID}">' + "".join(cards) + "</div>", anchor="episodes")
    return View(page.write(), len(chosen), problems)


def _chosen_episodes(ds, wanted: Sequence[str] | None, first: int, problems: list[FnavError]) -> list[int]:
    """Episode indices: those whose id is in ``wanted`` (in that order), else the first ``first``."""
    if not wanted:
        return list(range(min(first, ds.num_episodes)))
    found: dict[str, int] = {}
    for i in range(ds.num_episodes):
        try:
            episode_id = str(ds.episode(i)["episode_id"])
        except FnavError as e:  # a damaged episode record cannot be matched; say so, go on
            problems.append(e)
            continue
        found.setdefault(episode_id, i)
    missing = [name for name in wanted if name not in found]
    if missing:
        raise NotFoundError(f"{ds.path}: no episode {missing[0]!r} (ids like {next(iter(found), None)!r})",
                            what="episode", name=missing[0])
    return [found[name] for name in dict.fromkeys(wanted)]


def _manifest(info: dict) -> str:
    counts = info["counts"]
    body = facts([("episodes", counts["episodes"]), ("samples", counts["samples"]), ("frames", counts["frames"]),
                  ("trajectories", counts["trajectories"]), ("shards", counts["shards"]),
                  ("history", f"up to {info['max_history']} past frames + the current one"),
                  ("episode length", "min {min}, median {median:g}, mean {mean:.1f}, max {max} steps".format(
                      **info["episode_length"]))])
    body += "<h3>Sources</h3>" + table(
        ["name", "kind", "episodes", "skipped", "filtered", "path"],
        [[s["name"], s["kind"], s["episodes"], s["skipped"], s["filtered"], s["path"]] for s in info["sources"]])
    total = max(1, sum(info["actions"].values()))
    body += "<h3>Actions</h3>" + table(["action", "samples", "share (%)"],
                                       [[name, n, f"{100 * n / total:.1f}"] for name, n in info["actions"].items()])
    if info["features"]:
        body += "<h3>Feature caches</h3>" + table(
            ["name", "encoder", "dim", "pooling", "valid frames", "state"],
            [[f["name"], f["encoder"], f["dim"], f["pooling"], f"{f['valid_frames']} of {f['frames']}",
              f["problem"] or ("complete" if f["complete"] else "incomplete")] for f in info["features"]])
    return body


def _prompt_facts(loader, tokenizer: Any, features: str | None, info: dict) -> str:
    chat = loader.chat
    options = loader.image_options
    items = [("tokenizer", tokenizer if isinstance(tokenizer, str | os.PathLike) else type(tokenizer).__name__),
             ("system turn", "none" if chat.system_prompt is None else
              "the released evaluation prompt" if chat.system_prompt == DEFAULT_SYSTEM_PROMPT else chat.system_prompt),
             ("user text", "the released evaluation text" if chat.user_template == _core.DEFAULT_PROMPT
              else chat.user_template),
             ("pixels", f"{options['min_pixels']} to {options['max_pixels']} per frame, from the "
                        f"{options['qwen_source']}"),
             ("feature targets", features or "none (the dataset has no feature cache)")]
    if features is not None and any(c["name"] == features and c["complete"] for c in info["features"]):
        mean, std = loader.features.stats
        items.append((f"{features} over the dataset", f"mean of the per-dimension means {float(mean.mean()):.4g}, "
                                                      f"mean per-dimension std {float(std.mean()):.4g}"))
    return facts(items)


def _decoded(image: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(image)) as picture:
        return np.asarray(picture.convert("RGB"))


def _episode_card(page: Page, ds, loader, index: int, order: int) -> str:
    episode = ds.episode(index)
    first, count = episode["first_frame"], episode["num_frames"]
    frames = [_decoded(ds.frame(first + k)) for k in range(count)]
    labels = [""] * count  # each frame's label: the action of the sample it is the current frame of
    steps, prompts = [], []
    for j in range(episode["first_sample"], episode["first_sample"] + episode["num_samples"]):
        sample = ds.sample(j, frames=False, record=False)
        batch = loader[j]
        shown = [fid - first for fid in sample["frame_ids"]]
        labels[shown[-1]] = sample["label"]
        steps.append([sample["step"], sample["label"], " ".join(map(str, shown)),
                      "-" if sample["next_frame_id"] is None else sample["next_frame_id"] - first,
                      *_target_figures(batch)])
        length = int(batch["attention_mask"][0].sum())
        prompts.append(f"<details><summary>step {sample['step']}: frames {esc(' '.join(map(str, shown)))} shown, "
                       f"answer {esc(sample['label'])}, {length} tokens</summary>"
                       + _tokens(loader.chat, batch["input_ids"][0][:length].tolist(),
                                 batch["labels"][0][:length].tolist()) + "</details>")
    header = f"<h3>episode {esc(episode['episode_id'])} \u00b7 {esc(episode['source'])} \u00b7 {count} frames</h3>"
    body = header + f'<p class="instruction">{esc(episode["instruction"])}</p>' + facts(
        [(name, episode[name]) for name in ("scene_id", "trajectory_id") if episode.get(name)]
        + [("samples", episode["num_samples"]), ("frames", f"{first} to {first + count - 1} of the dataset")])
    body += page.strip(frames, labels, f"episode-{index}")
    body += '<h3>Steps</h3><div class="scroll">' + table(
        ["step", "action", "frames shown", "next frame", "target", "norm", "mean", "std", "min", "max"], steps,
        text_columns=5) + "</div>"
    body += "<h3>Prompts (the loader's tokens)</h3>" + "".join(prompts)
    return card({"source": episode["source"], "steps": episode["num_samples"], "order": order, "state": "ok",
                 "episode": episode["episode_id"]}, body)


def _target_figures(batch) -> list[str]:
    """The next-frame target's row as the loader gives it: whether there is one, and its norm,
    mean, std, min and max."""
    if not bool(batch["next_target_mask"][0]):
        return ["none"] + ["-"] * 5
    row = batch["next_targets"][0].numpy().astype(np.float64)
    return ["cached", *(f"{v:.4g}" for v in (np.linalg.norm(row), row.mean(), row.std(), row.min(), row.max()))]


def _tokens(chat, ids: list[int], labels: list[int]) -> str:
    """The token ids as the text each decodes to, one span each: special tokens marked, a run of
    image pads as one span with its count, the trained-on answer tokens marked."""
    special = {chat.im_start_id, chat.im_end_id, chat.vision_start_id, chat.vision_end_id, chat.pad_id}
    spans, k = [], 0
    while k < len(ids):
        token = ids[k]
        if token == chat.image_pad_id:
            run = k
            while k < len(ids) and ids[k] == token:
                k += 1
            text = PAD_RUN.format(token=chat.tokenizer.decode([token], skip_special_tokens=False), count=k - run)
            spans.append(f'<span class="image" data-count="{k - run}">{esc(text)}</span>')
            continue
        css = "label" if labels[k] != IGNORE_INDEX else "special" if token in special else "text"
        text = chat.tokenizer.decode([token], skip_special_tokens=False)
        spans.append(f'<span class="{css}" data-id="{token}">{esc(text)}</span>')
        k += 1
    return '<div class="tokens">' + "".join(spans) + "</div>"
