"""The training data of a run: the run's datasets as one index space, and the micro-batches of
this rank, epoch after epoch, with the position a checkpoint resumes from. The DataLoader is the
data package's (:func:`fnav_data.loader.make_dataloader`); the tokenizer and the pixel settings
are the resolved run's."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import nn

from fnav_train.run.resolved import ResolvedRun
from fnav_train.train.distributed import DistributedContext


class ConcatenatedDatasets(torch.utils.data.Dataset):
    """Several :class:`fnav_data.loader.FutureNavDataset` as one index space; a batch is read from
    each dataset its samples are in (one native call each) and joined (text right-padded)."""

    def __init__(self, parts: list, pad_id: int):
        self.parts = parts
        self.pad_id = pad_id
        self.offsets = np.cumsum([0] + [len(part) for part in parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def to_model_inputs(self, batch: dict, device) -> dict:
        """The model's inputs of a batch on ``device``; the parts share their image options."""
        return self.parts[0].to_model_inputs(batch, device)

    def __getitems__(self, indices):
        owner = np.searchsorted(self.offsets, np.asarray(indices), side="right") - 1
        batches = []
        for part in range(len(self.parts)):
            local = [int(i) - int(self.offsets[part]) for i, o in zip(indices, owner) if o == part]
            if local:
                batches.append(self.parts[part].__getitems__(local))
        return batches[0] if len(batches) == 1 else _join_batches(batches, self.pad_id)


def _join_batches(batches: list[dict], pad_id: int) -> dict:
    from fnav_data.text import IGNORE_INDEX

    width = max(batch["input_ids"].shape[1] for batch in batches)
    fills = {"input_ids": pad_id, "labels": IGNORE_INDEX, "mm_token_type_ids": 0, "attention_mask": 0}
    joined = {}
    for key in batches[0]:
        tensors = [batch[key] for batch in batches]
        if key in fills:
            tensors = [nn.functional.pad(t, (0, width - t.shape[1]), value=fills[key]) for t in tensors]
        elif key == "images_vggt":
            frames = max(t.shape[1] for t in tensors)
            if len({tuple(t.shape[2:]) for t in tensors}) > 1:
                raise ValueError("data.datasets: the datasets' frames give images_vggt of different sizes "
                                 f"({sorted({tuple(t.shape[2:]) for t in tensors})}); one batch needs one size")
            tensors = [nn.functional.pad(t, (0, 0, 0, 0, 0, 0, 0, frames - t.shape[1])) for t in tensors]
        joined[key] = torch.cat(tensors)
    return joined


def leave_launcher_process_group(worker_id: int) -> None:
    """A DataLoader worker in a process group of its own: torchrun signals a rank's whole group on
    shutdown, and a worker killed by that SIGTERM would fail the step the rank finishes before
    it checkpoints. The rank still stops its workers itself, and they exit when it dies."""
    os.setpgrp()


def training_dataset(run: ResolvedRun, directory: str, **overrides):
    """The :class:`fnav_data.loader.FutureNavDataset` of one of the run's datasets, made as training
    makes it: the run's tokenizer (``run.chat``, with its prompt) and pixel settings
    (``run.image_options``), its features, pixel dtype and missing-target rule; ``overrides``
    change its other options (evaluation asks for the current frame's targets, say)."""
    from fnav_data.loader import FutureNavDataset

    data = run.config.data
    options = dict(features=data.features, **run.image_options, missing_targets=data.missing_targets,
                   dtype=data.pixel_dtype, shared_slots=data.shared_slots)
    return FutureNavDataset(directory, run.chat, **{**options, **overrides})


def one_dataset(parts: list, pad_id: int):
    """Datasets made by :func:`training_dataset` as one index space (a lone one as it is)."""
    return parts[0] if len(parts) == 1 else ConcatenatedDatasets(parts, pad_id)


class DataStream:
    """Micro-batches for this rank, epoch after epoch, and the position to resume from.

    The position is the sampler's epoch and the samples this rank has trained on in the current
    sampler iteration; :meth:`state` turns it into the sampler's (world-size independent)
    ``state_dict``. Batches the DataLoader prefetched past it are simply read again on resume."""

    def __init__(self, run: ResolvedRun, context: DistributedContext):
        from fnav_data.loader import make_dataloader

        data = run.config.data
        # Joined batches are copies: shared-memory slots would only be claimed and never sent.
        slots = data.shared_slots if len(data.datasets) == 1 else 0
        self.dataset = one_dataset([training_dataset(run, directory, shared_slots=slots)
                                    for directory in data.datasets], run.chat.pad_id)
        workers = data.num_workers
        options: dict[str, Any] = {}
        if workers > 0:
            options.update(prefetch_factor=data.prefetch_factor, persistent_workers=True,
                           worker_init_fn=leave_launcher_process_group)
        # Its own generator (seeded with data.seed): making an iterator draws nothing from the
        # global RNG (exact resume).
        self.loader = make_dataloader(self.dataset, batch_size=data.batch_size, num_workers=workers, seed=data.seed,
                                      shuffle=data.shuffle, drop_last=data.drop_last, block_size=data.block_size,
                                      num_replicas=context.world_size, rank=context.rank,
                                      pin_memory=context.device.type == "cuda", **options)
        self.sampler = self.loader.sampler
        self.epoch = 0
        self.consumed = 0  # samples this rank took from the current sampler iteration
        self._iteration_start = 0  # the global position the current sampler iteration started at
        self._iterator = None

    def __len__(self) -> int:
        return len(self.dataset)

    def next_batch(self) -> tuple[dict, list[int]]:
        """The next micro-batch and its dataset indices."""
        for _ in range(3):  # an iteration resumed at its very end is empty: go on to the next epoch
            if self._iterator is None:
                self.sampler.set_epoch(self.epoch)
                self._iteration_start = self.sampler.state_dict(consumed=0)["consumed"]
                self._iterator = iter(self.loader)
            try:
                batch = next(self._iterator)
            except StopIteration:
                self._iterator = None
                self.epoch += 1
                self.consumed = 0
                continue
            size = len(batch["action_labels"])
            indices = self._indices(size)
            self.consumed += size
            return batch, indices
        raise RuntimeError(f"the sampler yields no samples for rank {self.sampler.rank} "
                           f"(dataset of {len(self.dataset)} samples)")

    def _indices(self, size: int) -> list[int]:
        """This rank's dataset indices of the next ``size`` samples (the DataLoader has read ahead:
        the sampler is asked by the iteration's start, not its own position)."""
        return self.sampler.iteration_indices(self._iteration_start, self.consumed, size)

    def to_model_inputs(self, batch: dict, device) -> dict:
        """A batch as the model takes it, on ``device``: float batches are moved; 8-bit ones
        (``data.pixel_dtype: uint8``) become the float inputs there, with the datasets' image options."""
        return self.dataset.to_model_inputs(batch, device)

    def state(self) -> dict:
        return {"epoch": self.epoch, "sampler": self.sampler.state_dict(consumed=self.consumed)}

    def load_state(self, state: dict) -> None:
        self.epoch = int(state["epoch"])
        self.sampler.set_epoch(self.epoch)
        self.sampler.load_state_dict(state["sampler"])
        self.consumed = 0
        self._iterator = None
