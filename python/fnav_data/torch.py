"""PyTorch loading: a map-style dataset whose batches are exactly what ``FutureNavModel.forward``
takes, built one batch at a time (one native image call per batch, GIL released).

>>> from fnav_data.torch import FutureNavDataset, make_dataloader
>>> data = FutureNavDataset("datasets/mix", "Qwen3-VL-4B/tokenizer.json", features="vggt")  # doctest: +SKIP
>>> loader = make_dataloader(data, batch_size=8, num_workers=4, seed=0)                     # doctest: +SKIP
>>> batch = next(iter(loader)); loss = model(**batch)                                       # doctest: +SKIP

Batch keys (``BATCH_KEYS``): ``input_ids``, ``attention_mask``, ``labels`` (-100 except the
answer), ``mm_token_type_ids`` ``[B, L]``; ``pixel_values`` ``[sum patches, 3*2*16*16]`` and
``image_grid_thw`` ``[n_images, 3]`` (Qwen3-VL); ``images_vggt`` ``[B, S, 3, H, W]`` in [0, 1]
(sample b's k-th image at ``[b, k]``, zeros after its last image; left out with ``vggt=False``);
``action_labels``, ``prev_action_labels`` ``[B]`` (-1 at an episode's start); ``next_targets``
``[B, dim]`` float32 and ``next_target_mask`` ``[B]`` (False where there is no next frame or no
valid cached target; all False without a feature cache).

Errors name the shard and the sample; a sample is never replaced by another.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from typing import Any, Sequence

import numpy as np
import torch

from fnav_data import _core
from fnav_data.dataset import open_dataset
from fnav_data.features import open_features
from fnav_data.pixels import QWEN3_VL_MAX_PIXELS, QWEN3_VL_MIN_PIXELS, process_images
from fnav_data.sampler import ElasticSampler
from fnav_data.text import ChatTokenizer, image_token_counts

BATCH_KEYS = (
    "input_ids", "attention_mask", "labels", "mm_token_type_ids", "pixel_values", "image_grid_thw",
    "images_vggt", "action_labels", "prev_action_labels", "next_targets", "next_target_mask",
)


class MissingTargetError(_core.FnavError):
    """A sample's next-frame target is not in the feature cache (an unfinished encode-features)."""


class FutureNavDataset(torch.utils.data.Dataset):
    """Per-step FutureNav training samples over a dataset directory.

    Args:
        path: a dataset made by ``fnav-data build-shards``.
        tokenizer: a :class:`fnav_data.text.ChatTokenizer`, or what it takes (a ``tokenizer.json``
            path, a ``tokenizers.Tokenizer``, a transformers fast tokenizer); prompt options
            (``system_prompt``, ``user_template``, ``use_human_text``) go to it.
        features: the feature cache (``features/<name>``) holding next-frame targets, or None.
        vggt: also build ``images_vggt`` (the released 644-wide geometry) for spatial fusion.
        qwen_source: ``"frame"`` (the processor on each frame) or ``"vggt"`` (as the released code:
            from the VGGT tensor); min_pixels/max_pixels: Qwen3-VL's pixel limits.
        threads: native threads per batch (1 inside DataLoader workers).
        missing_targets: ``"error"`` (default): a sample whose next frame has no valid cached
            target raises :class:`MissingTargetError` naming the shard and sample; ``"mask"``:
            its ``next_target_mask`` is False.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        tokenizer: Any,
        *,
        features: str | None = None,
        vggt: bool = True,
        qwen_source: str = "frame",
        min_pixels: int = QWEN3_VL_MIN_PIXELS,
        max_pixels: int = QWEN3_VL_MAX_PIXELS,
        vggt_width: int = 644,
        threads: int = 1,
        episode_cache: int = 4096,
        missing_targets: str = "error",
        **prompt_options: Any,
    ) -> None:
        if missing_targets not in ("error", "mask"):
            raise ValueError(f"missing_targets must be 'error' or 'mask', not {missing_targets!r}")
        self.missing_targets = missing_targets
        self.path = os.fspath(path)
        self.data = open_dataset(self.path)
        self.chat = tokenizer if isinstance(tokenizer, ChatTokenizer) else ChatTokenizer(tokenizer, **prompt_options)
        self.features = open_features(self.path, features) if features else None
        self.vggt = vggt
        self.image_options = dict(
            qwen_source=qwen_source, min_pixels=min_pixels, max_pixels=max_pixels, vggt_width=vggt_width,
            threads=threads,
        )
        self.target_dim = self.features.dim if self.features else 2048
        self._episodes: OrderedDict[int, str] = OrderedDict()
        self._episode_cache = episode_cache

    def __len__(self) -> int:
        return len(self.data)

    def _instruction(self, episode: int) -> str:
        text = self._episodes.get(episode)
        if text is None:
            text = json.loads(self.data._core.episode(episode)["json"])["instruction"]
            self._episodes[episode] = text
            if len(self._episodes) > self._episode_cache:
                self._episodes.popitem(last=False)
        else:
            self._episodes.move_to_end(episode)
        return text

    def _where(self, i: int, shard: int | None = None) -> str:
        if shard is None:
            return f"{self.path}: sample {i}"
        return f"{self.path}/shards/{self.data.manifest['shards'][shard]['file']}: sample {i}"

    def __getitem__(self, i: int) -> dict[str, Any]:
        """A batch of one sample (use a DataLoader with ``collate_fn=identity`` for real batches)."""
        return self.__getitems__([i])

    def __getitems__(self, indices: Sequence[int]) -> dict[str, Any]:
        """One whole batch: read the samples, decode every frame in one native call, tokenise."""
        samples = []
        for i in indices:
            try:
                samples.append(self.data.sample(int(i)))
            except _core.FnavError as e:
                raise _core.CorruptDatasetError(f"{self._where(int(i))}: {e}") from e
        images = [frame for s in samples for frame in s["frames"]]
        try:
            pixels = process_images(images, qwen=True, vggt=self.vggt, **self.image_options)
        except _core.FnavError as e:
            raise _core.CorruptDatasetError(f"{self._image_owner(samples, e)}: {e}") from e
        counts = image_token_counts(pixels["image_grid_thw"])
        encoded, start = [], 0
        for s in samples:
            n = len(s["frames"])
            encoded.append(self.chat.encode(
                self._instruction(s["episode"]), counts[start:start + n], s["label"],
                instruction_key=s["episode"], human_text=s["conversations"][0]["value"],
            ))
            start += n
        batch = self.chat.collate(encoded)
        batch["pixel_values"] = torch.from_numpy(pixels["pixel_values"])
        batch["image_grid_thw"] = torch.from_numpy(pixels["image_grid_thw"])
        if self.vggt:
            batch["images_vggt"] = self._per_sample_frames(pixels["images_vggt"], [len(s["frames"]) for s in samples])
        batch["action_labels"] = torch.tensor([s["action"] for s in samples], dtype=torch.long)
        batch["prev_action_labels"] = torch.tensor([s["prev_action"] for s in samples], dtype=torch.long)
        batch["next_targets"], batch["next_target_mask"] = self._targets(samples)
        return batch

    def _image_owner(self, samples: list[dict], error: Exception) -> str:
        """Names the sample (and shard) whose frame a per-image error is about."""
        record = getattr(error, "record", None) or ""
        if record.startswith("image "):
            k = int(record.split()[1])
            for s in samples:
                if k < len(s["frames"]):
                    return self._where(s["index"], s["shard"]) + f", frame {s['frame_ids'][k]}"
                k -= len(s["frames"])
        return ", ".join(self._where(s["index"], s["shard"]) for s in samples)

    @staticmethod
    def _per_sample_frames(frames: np.ndarray, per_sample: list[int]) -> torch.Tensor:
        if len(set(per_sample)) == 1:  # the common case (9 frames each): a view, no copy
            return torch.from_numpy(frames.reshape(len(per_sample), per_sample[0], *frames.shape[1:]))
        out = np.zeros((len(per_sample), max(per_sample), *frames.shape[1:]), dtype=frames.dtype)
        start = 0
        for b, n in enumerate(per_sample):
            out[b, :n] = frames[start:start + n]
            start += n
        return torch.from_numpy(out)

    def _targets(self, samples: list[dict]) -> tuple[torch.Tensor, torch.Tensor]:
        has_next = np.array([s["next_frame_id"] is not None for s in samples])
        if self.features is None:
            return torch.zeros(len(samples), self.target_dim), torch.zeros(len(samples), dtype=torch.bool)
        ids = [s["next_frame_id"] if s["next_frame_id"] is not None else 0 for s in samples]
        rows, valid = self.features.gather(ids)
        if self.missing_targets == "error":
            for s, ok, needed in zip(samples, valid, has_next):
                if needed and not ok:
                    raise MissingTargetError(
                        f"{self._where(s['index'], s['shard'])}: frame {s['next_frame_id']} has no target in feature "
                        f"cache {self.features.name!r} (incomplete; rerun fnav-data encode-features, or pass "
                        "missing_targets='mask')"
                    )
        return torch.from_numpy(rows.astype(np.float32)), torch.from_numpy(valid & has_next)


def identity(batch: Any) -> Any:
    """The collate function for :class:`FutureNavDataset`: its ``__getitems__`` already collates."""
    return batch


def make_dataloader(
    dataset: FutureNavDataset,
    *,
    batch_size: int,
    num_workers: int = 0,
    seed: int = 0,
    shuffle: bool = True,
    drop_last: bool = False,
    block_size: int = 1,
    stateful: bool = False,
    **loader_options: Any,
):
    """A DataLoader (``stateful=True``: torchdata's ``StatefulDataLoader``) with the elastic,
    rank-aware :class:`fnav_data.sampler.ElasticSampler`; exact mid-epoch resume through the
    sampler's ``state_dict``."""
    sampler = ElasticSampler(len(dataset), seed=seed, shuffle=shuffle, drop_last=drop_last, block_size=block_size)
    if stateful:
        from torchdata.stateful_dataloader import StatefulDataLoader as Loader
    else:
        Loader = torch.utils.data.DataLoader
    return Loader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers, collate_fn=identity,
                  **loader_options)
