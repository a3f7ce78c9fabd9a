"""PyTorch loading: a map-style dataset whose batches are exactly what ``FutureNavModel.forward``
takes, built one batch at a time (one native image call per batch, GIL released).

>>> from fnav_data.loader.batches import FutureNavDataset, make_dataloader
>>> data = FutureNavDataset("datasets/mix", "Qwen3-VL-4B/tokenizer.json", features="vggt")  # doctest: +SKIP
>>> loader = make_dataloader(data, batch_size=8, num_workers=4, seed=0)                     # doctest: +SKIP
>>> batch = next(iter(loader)); loss = model(**batch)                                       # doctest: +SKIP

Batch keys (``BATCH_KEYS``): ``input_ids``, ``attention_mask``, ``labels`` (-100 except the
answer), ``mm_token_type_ids`` ``[B, L]``; ``pixel_values`` ``[sum patches, 3*2*16*16]`` and
``image_grid_thw`` ``[n_images, 3]`` (Qwen3-VL); ``images_vggt`` ``[B, S, 3, H, W]`` in [0, 1]
(sample b's k-th image at ``[b, k]``, zeros after its last image; left out with ``vggt=False``);
``pixel_values`` and ``images_vggt`` are float32, or bfloat16 with ``dtype="bfloat16"``; with
``dtype="uint8"`` the batch has the decoded 8-bit frames instead (``frames``, ``frame_geometry``,
``images_vggt_shape``, ``images_per_sample``; see ``fnav_data.pixels``), a twelfth of the bytes to
cross from the workers, and :func:`to_model_inputs` makes the float tensors from them on the
device;
``action_labels``, ``prev_action_labels`` ``[B]`` (-1 at an episode's start); ``next_targets``
``[B, dim]`` float32 and ``next_target_mask`` ``[B]`` (False where there is no next frame or no
valid cached target; all False without a feature cache).

Errors name the shard and the sample (:class:`fnav_data.CorruptDatasetError` with ``file``,
``offset``, ``sample`` and ``frame``); a sample is never replaced by another. Every exception
pickles with its fields, so one raised in a DataLoader worker reaches the main process intact.

Inside DataLoader workers the two large tensors (``pixel_values``, ``images_vggt``: ~100 MB per
9-frame sample in float32) are written straight into a slot of shared memory that the dataset
mapped before the workers forked (:class:`fnav_data._core.SharedSlots`), and only the slot's
number travels; the main process wraps the slot as tensors and the slot is reused once the last
of them is gone. Fresh shared memory per batch, what a DataLoader does otherwise, costs a page
fault per 4 KiB plus a copy. When every slot is busy (the main process holds many batches) or a
batch is larger than a slot, that batch takes the ordinary path instead: slower, never wrong.
Touched slots stay mapped while the dataset lives (``shared_slots=0`` turns this off).
"""

from __future__ import annotations

import itertools
import json
import os
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from fnav_data import _core
from fnav_data.shards import open_dataset
from fnav_data.errors import CorruptDatasetError, ImageError, LostSlotError, MissingTargetError, OptionError
from fnav_data.features import open_features
from fnav_data.loader.model_inputs import per_sample_images, to_model_inputs
from fnav_data.pixels import QWEN3_VL_MAX_PIXELS, QWEN3_VL_MIN_PIXELS, process_images
from fnav_data.loader.sampler import ElasticSampler
from fnav_data.text import ChatTokenizer, image_token_counts, instruction_donors

BATCH_KEYS = (
    "input_ids", "attention_mask", "labels", "mm_token_type_ids", "pixel_values", "image_grid_thw",
    "images_vggt", "action_labels", "prev_action_labels", "next_targets", "next_target_mask",
)
#: Keys a batch has only when asked for (``current_targets=True``).
OPTIONAL_BATCH_KEYS = ("current_targets", "current_target_mask", "previous_frame_gap")


# Slots made in this process, by key; forked workers inherit the table and the mappings.
_SHARED_SLOTS: dict[str, _core.SharedSlots] = {}
_SLOT_KEYS = itertools.count()
SHARED_KEYS = ("pixel_values", "images_vggt", "frames")
#: Shared-memory slots per dataset, and the address space each reserves (memory is taken only
#: as slots are used).
DEFAULT_SHARED_SLOTS = 16
DEFAULT_SLOT_BYTES = 4 << 30
#: The spatial-feature width when no cache says otherwise (VGGT's 2 x 1024).
DEFAULT_TARGET_DIM = 2048


class FutureNavDataset(torch.utils.data.Dataset):
    """Per-step FutureNav training samples over a dataset directory.

    Args:
        path: a dataset made by ``fnav-data build-shards``.
        tokenizer: a :class:`fnav_data.text.ChatTokenizer`, or what it takes (a ``tokenizer.json``
            path, a ``tokenizers.Tokenizer``, a transformers fast tokenizer); prompt options
            (``system_prompt``, ``user_template``, ``use_human_text``) go to it. With a path, the
            dataset's text cache (``fnav-data tokenize``) for that file and those options, where
            there is one, gives the ids without parsing the file (0.5-0.8 s of the first batch).
        features: the feature cache (``features/<name>``) holding next-frame targets, or None.
        vggt: also build ``images_vggt`` (the released 644-wide geometry) for spatial fusion.
        qwen_source: ``"frame"`` (the processor on each frame) or ``"vggt"`` (as the released code:
            from the VGGT tensor); min_pixels/max_pixels: Qwen3-VL's pixel limits.
        threads: native threads per batch (1 inside DataLoader workers).
        missing_targets: ``"error"`` (default): a sample whose next frame has no valid cached
            target raises :class:`MissingTargetError` naming the shard and sample; ``"mask"``:
            its ``next_target_mask`` is False.
        shuffle_instructions: an evaluation control: every episode's prompt holds another
            episode's instruction (:func:`fnav_data.text.instruction_donors`), so a policy that
            reads its instruction loses what it read (its labels stay its own).
        current_targets: also give each sample's *current* frame's cached feature,
            ``current_targets [B, dim]`` and ``current_target_mask [B]`` (False where the row is
            not encoded): the copy-the-current-frame baseline of open-loop evaluation. Read in
            the same gather as the next-frame targets. Also ``previous_frame_gap [B]``: steps
            from the previous shown frame to the current one (1 = frame t-1; more once the
            history is spread; 0 without history), what inverse-dynamics accuracy is split by.
        dtype: ``"float32"`` (transformers' processor output) or ``"bfloat16"`` (the same values
            as a bfloat16 model sees them after its first cast; half the bytes) for
            ``pixel_values`` and ``images_vggt``; ``"uint8"``: the 8-bit frames instead, for
            :meth:`to_model_inputs` to make those on the training device.
        shared_slots / slot_bytes: shared-memory slots for batches made in DataLoader workers
            (see the module doc); address space is reserved, memory is taken only as slots are
            used. At least ``num_workers * prefetch_factor + 2`` slots keep every batch on the
            fast path.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        tokenizer: Any,
        *,
        features: str | None = None,
        vggt: bool = True,
        qwen_source: str = _core.DEFAULT_QWEN_SOURCE,
        min_pixels: int = QWEN3_VL_MIN_PIXELS,
        max_pixels: int = QWEN3_VL_MAX_PIXELS,
        vggt_width: int = _core.VGGT_WIDTH,
        threads: int = 1,
        episode_cache: int = 4096,
        missing_targets: str = "error",
        current_targets: bool = False,
        dtype: str = "float32",
        shuffle_instructions: bool = False,
        shared_slots: int = DEFAULT_SHARED_SLOTS,
        slot_bytes: int = DEFAULT_SLOT_BYTES,
        **prompt_options: Any,
    ) -> None:
        if missing_targets not in ("error", "mask"):
            raise OptionError.invalid("missing_targets", f"'error' or 'mask', not {missing_targets!r}")
        self.missing_targets = missing_targets
        self.path = os.fspath(path)
        if current_targets and not features:
            raise OptionError.invalid("current_targets", "needs a feature cache (features=NAME)")
        self.current_targets = bool(current_targets)
        self.data = open_dataset(self.path)
        # A tokenizer.json path: the dataset's text cache, where there is one, spares parsing it.
        self.chat = (tokenizer if isinstance(tokenizer, ChatTokenizer)
                     else ChatTokenizer(tokenizer, dataset=self.path, **prompt_options))
        self.features = open_features(self.path, features) if features else None
        self.vggt = vggt
        self.image_options = dict(
            qwen_source=qwen_source, min_pixels=min_pixels, max_pixels=max_pixels, vggt_width=vggt_width,
            threads=threads, dtype=dtype, return_tensors="pt",
        )
        self._slots_key: str | None = None
        if shared_slots:
            self._slots_key = f"{os.getpid()}:{next(_SLOT_KEYS)}"
            _SHARED_SLOTS[self._slots_key] = _core.SharedSlots(shared_slots, slot_bytes)
            # Batches still out keep the mapping alive on their own; the table entry goes with us.
            weakref.finalize(self, _SHARED_SLOTS.pop, self._slots_key, None)
        self.target_dim = self.features.dim if self.features else DEFAULT_TARGET_DIM
        self._episodes: OrderedDict[int, str] = OrderedDict()
        self._episode_cache = episode_cache
        self._donors = instruction_donors(self.data.num_episodes) if shuffle_instructions else None

    def __len__(self) -> int:
        return len(self.data)

    def to_model_inputs(self, batch: dict[str, Any], device: torch.device | str,
                        dtype: torch.dtype = torch.float32) -> dict[str, Any]:
        """:func:`fnav_data.loader.batches.to_model_inputs` with this dataset's image options."""
        return to_model_inputs(batch, device, dtype, qwen_source=self.image_options["qwen_source"])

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

    def _shard_path(self, shard: int) -> str:
        return os.path.join(self.path, "shards", self.data.manifest["shards"][shard]["file"])

    def __getitem__(self, i: int) -> dict[str, Any]:
        """A batch of one sample (use a DataLoader with ``collate_fn=identity`` for real batches)."""
        return self.__getitems__([i])

    def __getitems__(self, indices: Sequence[int]) -> dict[str, Any]:
        """One whole batch: read the samples (every byte checked), decode every frame in one native
        call, tokenise."""
        # Errors name file, sample, frame. The stored chat record is read only for prompts made
        # from it (use_human_text): on a large set the records are most of the shard bytes.
        record = self.chat.use_human_text
        samples = [self.data.sample(int(i), record=record) for i in indices]
        images = [frame for s in samples for frame in s["frames"]]
        slot = _WorkerSlot.open(self._slots_key)
        try:
            try:
                pixels = process_images(images, qwen=True, vggt=self.vggt, into=slot.claim if slot else None,
                                        **self.image_options)
            except ImageError as e:
                raise self._undecodable(samples, e) from e
            batch = self._assemble(samples, pixels)
        except BaseException:
            if slot:
                slot.abandon()
            raise
        if slot and slot.claimed:
            return slot.batch(batch)
        return batch

    def _assemble(self, samples: list[dict], pixels: dict[str, Any]) -> dict[str, Any]:
        counts = image_token_counts(pixels["image_grid_thw"].numpy())
        encoded, start = [], 0
        for s in samples:
            n = len(s["frames"])
            human_text = s["conversations"][0]["value"] if "conversations" in s else None
            source = s["episode"] if self._donors is None else self._donors[s["episode"]]
            encoded.append(self.chat.encode(
                self._instruction(source), counts[start:start + n], s["label"],
                instruction_key=source, human_text=human_text, step=s["step"],
            ))
            start += n
        batch = self.chat.collate(encoded)
        for key in ("pixel_values", "frames", "frame_geometry", "image_grid_thw", "images_vggt_shape"):
            if key in pixels:
                batch[key] = pixels[key]
        per_sample = [len(s["frames"]) for s in samples]
        if "images_vggt" in pixels:
            batch["images_vggt"] = per_sample_images(pixels["images_vggt"], per_sample)
        if "images_vggt_shape" in pixels:  # 8-bit frames: images_vggt is made on the device
            batch["images_per_sample"] = torch.tensor(per_sample, dtype=torch.long)
        batch["action_labels"] = torch.tensor([s["action"] for s in samples], dtype=torch.long)
        batch["prev_action_labels"] = torch.tensor([s["prev_action"] for s in samples], dtype=torch.long)
        batch.update(self._targets(samples))
        if self.current_targets:
            # Steps between the current frame and the one shown before it: 1 while the history
            # shows every frame, more once it is spread by linspace (0: no history frame).
            batch["previous_frame_gap"] = torch.tensor(
                [s["frame_ids"][-1] - s["frame_ids"][-2] if len(s["frame_ids"]) > 1 else 0 for s in samples],
                dtype=torch.long)
        return batch

    def __getstate__(self) -> dict[str, Any]:
        # Shared slots reach workers by fork only; a spawned worker takes the ordinary path.
        return {**self.__dict__, "_slots_key": None}

    def _undecodable(self, samples: list[dict], error: ImageError) -> CorruptDatasetError:
        """The sample, frame and shard a batch image that does not decode belongs to (its bytes
        passed their checksum: they were stored that way)."""
        k = error.image
        for s in samples:
            if k < len(s["frames"]):
                file, frame = self._shard_path(s["shard"]), s["frame_ids"][k]
                return CorruptDatasetError(
                    f"{file}: sample {s['index']}, frame {frame}: the stored image does not decode: {error}",
                    problem="undecodable", file=file, sample=s["index"], frame=frame,
                )
            k -= len(s["frames"])
        raise AssertionError(f"image {error.image} is not in this batch of {len(samples)} samples") from error

    def _targets(self, samples: list[dict]) -> dict[str, torch.Tensor]:
        """``next_targets``/``next_target_mask`` (and the current frame's, when asked for)."""
        n = len(samples)
        has_next = np.array([s["next_frame_id"] is not None for s in samples])
        if self.features is None:
            return {"next_targets": torch.zeros(n, self.target_dim),
                    "next_target_mask": torch.zeros(n, dtype=torch.bool)}
        ids = [s["next_frame_id"] if s["next_frame_id"] is not None else 0 for s in samples]
        if self.current_targets:
            ids += [s["frame_ids"][-1] for s in samples]  # the current frame is the last one shown
        rows, valid = self.features.gather(ids)
        if self.missing_targets == "error":
            for s, ok, needed in zip(samples, valid, has_next):
                if needed and not ok:
                    file = self._shard_path(s["shard"])
                    raise MissingTargetError(
                        f"{file}: sample {s['index']}: frame {s['next_frame_id']} has no target in feature "
                        f"cache {self.features.name!r} (incomplete; finish encode-features, or pass "
                        "missing_targets='mask')",
                        file=file, sample=s["index"], frame=s["next_frame_id"],
                    )
        rows = torch.from_numpy(rows.astype(np.float32))
        out = {"next_targets": rows[:n], "next_target_mask": torch.from_numpy(valid[:n] & has_next)}
        if self.current_targets:
            out["current_targets"], out["current_target_mask"] = rows[n:], torch.from_numpy(valid[n:].copy())
        return out


class _WorkerSlot:
    """A batch's claim on a shared slot, inside a DataLoader worker (see the module doc)."""

    def __init__(self, key: str, slots: _core.SharedSlots) -> None:
        self.key, self.slots = key, slots
        self.lease: _core.SlotLease | None = None

    @classmethod
    def open(cls, key: str | None) -> _WorkerSlot | None:
        if key is None or key not in _SHARED_SLOTS or torch.utils.data.get_worker_info() is None:
            return None
        return cls(key, _SHARED_SLOTS[key])

    def claim(self, nbytes: int) -> _core.SlotLease | None:
        """The memory the batch's images are written into: a claimed slot's lease, or None (every
        slot busy, or the batch too big: the ordinary path)."""
        self.lease = self.slots.claim(nbytes)
        return self.lease

    @property
    def claimed(self) -> bool:
        return self.lease is not None

    def abandon(self) -> None:
        if self.lease is not None:
            self.lease.abandon()
            self.lease = None

    def batch(self, batch: dict[str, Any]) -> _SlotBatch:
        assert self.lease is not None
        base, end = self.lease.address, self.lease.address + len(self.lease)
        # Only tensors that are the slot's own bytes travel as offsets (a padded images_vggt, for
        # samples of different lengths, is a copy and takes the ordinary path).
        shared = {k: (batch[k].data_ptr() - base, str(batch[k].dtype).removeprefix("torch."), tuple(batch[k].shape))
                  for k in SHARED_KEYS
                  if k in batch and batch[k].is_contiguous() and base <= batch[k].data_ptr() < end}
        return _SlotBatch(batch, (self.key, self.lease.slot, self.lease.generation, os.getpid(), shared))


class _SlotBatch(dict):
    """A batch whose large tensors live in a shared slot: pickles as the slot's number and the
    small tensors, and unpickles (in the main process) as a plain dict over the slot."""

    def __init__(self, batch: dict[str, Any], ticket: tuple) -> None:
        super().__init__(batch)
        self.ticket = ticket

    def __reduce__(self):
        small = {k: v for k, v in self.items() if k not in self.ticket[4]}
        return _rebuild_slot_batch, (*self.ticket, small, list(self.keys()))


def _rebuild_slot_batch(key: str, slot: int, generation: int, pid: int, shared: dict, small: dict, order: list) -> dict:
    from fnav_data.pixels import _tensor

    slots = _SHARED_SLOTS.get(key)
    if slots is None:
        raise LostSlotError(f"a batch arrived in shared slot {slot} of {key!r}, which this process does not have "
                            "(the dataset must be made before the DataLoader forks its workers)", slot=slot)
    memory = slots.receive(slot, generation, pid)  # hands the slot back when the last tensor is gone
    view = memoryview(memory)
    tensors = {k: _tensor(view[at:], getattr(torch, dtype), shape) for k, (at, dtype, shape) in shared.items()}
    return {k: tensors[k] if k in tensors else small[k] for k in order}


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
    num_replicas: int | None = None,
    rank: int | None = None,
    stateful: bool = False,
    **loader_options: Any,
):
    """A DataLoader (``stateful=True``: torchdata's ``StatefulDataLoader``) with the elastic,
    rank-aware :class:`fnav_data.loader.sampler.ElasticSampler` (``num_replicas`` / ``rank``: its
    defaults, ``torch.distributed``'s, unless given); exact mid-epoch resume through the sampler's
    ``state_dict``. The loader has its own random generator, seeded with ``seed`` (unless
    ``generator`` is given): making an iterator draws nothing from torch's global random state, so
    a resumed training run draws what an uninterrupted one does. ``dataset``: a
    :class:`FutureNavDataset`, or any map-style dataset whose ``__getitems__`` makes whole batches."""
    sampler = ElasticSampler(len(dataset), seed=seed, shuffle=shuffle, num_replicas=num_replicas, rank=rank,
                             drop_last=drop_last, block_size=block_size)
    loader_options.setdefault("generator", torch.Generator().manual_seed(seed))
    if stateful:
        from torchdata.stateful_dataloader import StatefulDataLoader as Loader
    else:
        Loader = torch.utils.data.DataLoader
    return Loader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers, collate_fn=identity,
                  **loader_options)
