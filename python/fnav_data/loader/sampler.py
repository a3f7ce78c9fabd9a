"""`ElasticSampler`: a deterministic, O(1)-memory, resumable distributed sampler.

The order of an epoch is a pure function of ``(seed, epoch, num_samples, block_size)``: a keyed
permutation ``G`` of ``0..num_samples`` (a Feistel cipher with cycle-walking, in Rust; nothing
proportional to the dataset is ever stored). Ranks take interleaved *global positions*: in an
iteration that starts at global offset ``C`` (0 for a fresh epoch), rank ``r`` of ``W`` yields, for
local step ``j = 0, 1, ...``::

    index = G[(C + j * W + r) mod num_samples]

so after every rank has taken ``k`` samples, exactly the global positions ``0 .. C + k*W`` are
consumed, whatever ``W`` was. That number, with the seed and epoch, is the whole state.

Equal counts per rank: with ``drop_last=False`` (the default, like ``DistributedSampler``) every
rank yields ``ceil(R / W)`` samples, where ``R = num_samples - C`` is what is left of the epoch; the
last ``< W`` positions wrap around to the epoch's first positions (padding: each sample is seen
once, plus ``ceil(R/W)*W - R`` repeats of the epoch's first samples). With ``drop_last=True`` every
rank yields ``floor(R / W)`` and the last ``R mod W`` samples of the epoch's order (different ones
each epoch) are skipped.

Resume: ``state_dict()`` is the same on every rank at the same step (save any rank's); a sampler
built with any ``num_replicas``/``rank`` that loads it continues the same epoch at global offset
``C``: the remaining positions are dealt to the new ranks, so no sample of the epoch is repeated or
skipped (beyond the padding / drop rule above, applied to the remainder). The seed, ``num_samples``,
``shuffle`` and ``block_size`` must match the saved ones (they define the order).

Locality mode: ``block_size=B > 1`` shuffles blocks of ``B`` consecutive sample numbers and keeps
the order inside a block. Consecutive samples are consecutive steps of an episode and share
frames, so a block reads nearby shard bytes; the price is that a batch holds runs of correlated
steps. Rank ``r`` of ``W`` takes every ``W``-th position, so each rank reads about ``B / W``
samples of a block: pick ``B`` as a multiple of the world size.

Works with ``torch.utils.data.DataLoader`` (the sampler runs in the main process and hands
indices to the workers) and with ``torchdata.stateful_dataloader.StatefulDataLoader`` (which calls
``state_dict`` / ``load_state_dict`` at consistent points). With a plain ``DataLoader`` and
workers, the sampler runs ahead of training by the prefetched batches: pass the number of
samples actually trained on, ``sampler.state_dict(consumed=steps * batch_size)``. For an
``IterableDataset`` whose workers each produce whole batches, use :meth:`ElasticSampler.shard`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sized
from typing import Any

import torch
from torch.utils.data import Sampler

from fnav_data import _core
from fnav_data.errors import OptionError

__all__ = ["ElasticSampler"]

_MASK64 = (1 << 64) - 1
_STATE_VERSION = 1
#: Indices are computed in chunks (the first one small, for a fast first batch).
_FIRST_CHUNK = 1024
_CHUNK = 16384


def _dist_defaults(num_replicas: int | None, rank: int | None) -> tuple[int, int]:
    dist = torch.distributed
    live = dist.is_available() and dist.is_initialized()
    if num_replicas is None:
        num_replicas = dist.get_world_size() if live else 1
    if rank is None:
        rank = dist.get_rank() if live else 0
    return int(num_replicas), int(rank)


class ElasticSampler(Sampler[int]):
    """Deterministic elastic sampler over ``num_samples`` indices (an int, or anything with
    ``len``). See the module docstring for the order, the padding / drop rule and the resume
    rule.

    ``num_replicas`` / ``rank`` default to ``torch.distributed``'s world size and rank when it is
    initialised, else 1 and 0. Call :meth:`set_epoch` before each epoch."""

    def __init__(
        self,
        num_samples: int | Sized,
        *,
        seed: int = 0,
        shuffle: bool = True,
        num_replicas: int | None = None,
        rank: int | None = None,
        drop_last: bool = False,
        block_size: int = 1,
    ):
        n = num_samples if isinstance(num_samples, int) else len(num_samples)
        if n < 0:
            raise OptionError.invalid("num_samples", f"must be >= 0, not {n}")
        world, rank = _dist_defaults(num_replicas, rank)
        if world < 1:
            raise OptionError.invalid("num_replicas", f"must be >= 1, not {world}")
        if not 0 <= rank < world:
            raise OptionError.invalid("rank", f"must be in [0, {world}), not {rank}")
        if int(block_size) < 1:
            raise OptionError.invalid("block_size", f"must be >= 1, not {block_size}")
        self.num_samples = int(n)
        self.seed = int(seed) & _MASK64
        self.shuffle = bool(shuffle)
        self.num_replicas = world
        self.rank = rank
        self.drop_last = bool(drop_last)
        self.block_size = int(block_size)
        self._epoch = 0
        self._perm = self._make_perm()
        self._start = 0  # global offset where the current / next iteration starts
        self._yielded = 0  # samples yielded by the current iteration
        self._finished = False  # the last iteration ran to its end: the next one restarts at 0

    # -- order -------------------------------------------------------------------------------

    def _make_perm(self):
        return _core.Permutation(self.num_samples, self.seed, self._epoch,
                                 block_size=self.block_size, shuffle=self.shuffle)

    @property
    def epoch(self) -> int:
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch's order. Changing the epoch drops a pending resume point (from
        :meth:`load_state_dict`); setting the same epoch keeps it."""
        epoch = int(epoch)
        if epoch < 0:
            raise OptionError.invalid("epoch", f"must be >= 0, not {epoch}")
        if epoch != self._epoch:
            self._epoch = epoch
            self._perm = self._make_perm()
            self._start = 0
            self._yielded = 0
            self._finished = False

    def _count(self, start: int, world: int | None = None) -> int:
        """Samples per rank in an iteration that starts at global offset ``start``."""
        world = self.num_replicas if world is None else world
        rest = max(0, self.num_samples - start)
        return rest // world if self.drop_last else -(-rest // world)

    def global_order(self, start: int, count: int) -> list[int]:
        """The epoch's indices at global positions ``start .. start + count`` (wrapping at
        ``num_samples``): the order every rank deals from."""
        return self._perm.progression(start, 1, count) if count else []

    def local_indices(self, start: int, count: int) -> list[int]:
        """Indices of this rank's local steps ``start .. start + count`` of the current (or
        pending) iteration."""
        return self.iteration_indices(self._start if not self._finished else 0, start, count)

    def iteration_indices(self, iteration_start: int, start: int, count: int) -> list[int]:
        """Indices of this rank's local steps ``start .. start + count`` of the iteration that
        began at global position ``iteration_start`` (``state_dict(consumed=0)["consumed"]``
        before it): what a reader that runs ahead of the sampler (a DataLoader prefetching, whose
        iteration may be over already) asks for the samples it is handed."""
        if count <= 0:
            return []
        return self._perm.progression(iteration_start + start * self.num_replicas + self.rank, self.num_replicas, count)

    # -- torch Sampler -----------------------------------------------------------------------

    def __len__(self) -> int:
        """Samples this rank yields in the current (or next) iteration: the whole per-rank
        share of the epoch, or what is left of it after :meth:`load_state_dict`."""
        return self._count(0 if self._finished else self._start)

    def __iter__(self) -> Iterator[int]:
        if self._finished:
            self._start = 0
            self._finished = False
        self._yielded = 0
        start, world, perm = self._start, self.num_replicas, self._perm
        total = self._count(start)
        j, chunk = 0, _FIRST_CHUNK
        while j < total:
            count = min(chunk, total - j)
            for index in perm.progression(start + j * world + self.rank, world, count):
                self._yielded += 1
                yield index
            j += count
            chunk = _CHUNK
        self._finished = True

    def shard(self, batch_size: int = 1, worker_id: int | None = None,
              num_workers: int | None = None) -> Iterator[int]:
        """This rank's indices for one ``IterableDataset`` worker: local batch ``b`` (samples
        ``b*batch_size .. (b+1)*batch_size``) goes to worker ``b mod num_workers``. With a
        ``DataLoader(iterable, batch_size=batch_size, num_workers=num_workers)`` (``in_order``,
        the default) the batches come out in exactly this rank's order, so
        ``state_dict(consumed=steps * batch_size)`` resumes exactly. Worker id and count default
        to ``torch.utils.data.get_worker_info()`` (0 and 1 outside a worker). Does not change the
        sampler's state."""
        if batch_size < 1:
            raise OptionError.invalid("batch_size", f"must be >= 1, not {batch_size}")
        if worker_id is None or num_workers is None:
            info = torch.utils.data.get_worker_info()
            worker_id = info.id if info is not None else 0
            num_workers = info.num_workers if info is not None else 1
        if not 0 <= worker_id < num_workers:
            raise OptionError.invalid("worker_id", f"must be in [0, {num_workers}), not {worker_id}")
        start = 0 if self._finished else self._start
        world = self.num_replicas
        total = self._count(start)
        for b in range(worker_id, -(-total // batch_size), num_workers):
            j = b * batch_size
            count = min(batch_size, total - j)
            yield from self._perm.progression(start + j * world + self.rank, world, count)

    # -- state -------------------------------------------------------------------------------

    def state_dict(self, consumed: int | None = None) -> dict[str, Any]:
        """A few integers that resume this epoch exactly, on any world size.

        ``consumed``: samples of the current iteration this rank has trained on (all ranks in
        step); default: the number the sampler has yielded, which is exact under
        ``StatefulDataLoader`` and ``num_workers=0``. ``state["consumed"]`` is the *global*
        number of positions of the epoch consumed (``start + consumed * num_replicas``)."""
        start = self._start
        if consumed is None:
            local = self._count(start) if self._finished else self._yielded
        else:
            local = int(consumed)
            if local < 0:
                raise OptionError.invalid("consumed", f"must be >= 0, not {local}")
        return {
            "version": _STATE_VERSION,
            "seed": self.seed,
            "epoch": self._epoch,
            "consumed": start + local * self.num_replicas,
            "num_samples": self.num_samples,
            "shuffle": self.shuffle,
            "block_size": self.block_size,
            "world_size": self.num_replicas,  # informational: any world size may load it
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continues the saved epoch at its global offset with this sampler's ``num_replicas``
        and ``rank``; takes effect at the next ``iter()``. Raises ``OptionError`` when the saved
        order (seed, num_samples, shuffle, block_size) differs from this sampler's."""
        if state.get("version") != _STATE_VERSION:
            raise OptionError.invalid("state", f"unsupported ElasticSampler state version {state.get('version')!r}")
        mine = {"seed": self.seed, "num_samples": self.num_samples, "shuffle": self.shuffle,
                "block_size": self.block_size}
        for key, value in mine.items():
            if state[key] != value:
                raise OptionError.invalid("state", f"the ElasticSampler state has {key}={state[key]!r}, this sampler "
                                          f"{key}={value!r}: the order would differ")
        consumed = int(state["consumed"])
        if consumed < 0:
            raise OptionError.invalid("consumed", f"must be >= 0, not {consumed}")
        epoch = int(state["epoch"])
        if epoch != self._epoch:
            self._epoch = epoch
            self._perm = self._make_perm()
        self._start = consumed
        self._yielded = 0
        self._finished = False

    def __repr__(self) -> str:
        return (f"ElasticSampler(num_samples={self.num_samples}, seed={self.seed}, "
                f"shuffle={self.shuffle}, num_replicas={self.num_replicas}, rank={self.rank}, "
                f"drop_last={self.drop_last}, block_size={self.block_size}, epoch={self._epoch})")
