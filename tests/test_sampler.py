"""ElasticSampler: a pure-function order, equal counts per rank, exactly-once across ranks ×
DataLoader workers, exact mid-epoch resume (also to another world size), StatefulDataLoader,
O(1) memory."""

from __future__ import annotations

import collections
import pickle
import time

import pytest
from torch.utils.data import DataLoader, Dataset, IterableDataset

from fnav_data import _core
from fnav_data.loader import ElasticSampler

# 3 DataLoader workers on a 2-core machine: torch warns, the tests only check indices.
pytestmark = pytest.mark.filterwarnings("ignore:This DataLoader will create:UserWarning")


class Indices(Dataset):
    """A map-style dataset whose sample ``i`` is ``i``."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return i


def ranks(n, world, **kw):
    return [ElasticSampler(n, num_replicas=world, rank=r, **kw) for r in range(world)]


def loader_indices(sampler, n, *, batches=None, batch_size=4, num_workers=3):
    """Indices in the order a DataLoader with workers delivers them (optionally only the first
    ``batches`` batches)."""
    dl = DataLoader(Indices(n), batch_size=batch_size, sampler=sampler, num_workers=num_workers)
    out = []
    for b, batch in enumerate(dl):
        if batches is not None and b == batches:
            break
        out.extend(batch.tolist())
    return out


def take_steps(samplers, k):
    """Every rank takes ``k`` samples (lockstep); returns them and leaves the iterators open."""
    its = [iter(s) for s in samplers]
    return [[next(it) for _ in range(k)] for it in its]


# -- the order ---------------------------------------------------------------------------------


def test_order_is_a_pure_function_of_the_tuple():
    args = dict(seed=7, num_replicas=3, rank=1)
    a, b = ElasticSampler(1000, **args), ElasticSampler(1000, **args)
    a.set_epoch(4)
    b.set_epoch(4)
    assert list(a) == list(b) == list(a)  # re-iterating gives the same order
    for other in (dict(args, seed=8), dict(args, rank=2), dict(args, num_replicas=4)):
        s = ElasticSampler(1000, **other)
        s.set_epoch(4)
        assert list(s) != list(a)
    b.set_epoch(5)
    assert list(b) != list(a)
    # Rank r of W takes global positions r, r+W, ... of the epoch's one permutation.
    g = a.global_order(0, 1000)
    assert sorted(g) == list(range(1000))
    assert list(a) == [g[(j * 3 + 1) % 1000] for j in range(len(a))]
    assert g == _core.permute(7, 4, 1000, list(range(1000)))
    assert g[:10] == [_core.Permutation(1000, 7, 4)[p] for p in range(10)]


def test_unshuffled_is_in_order():
    assert list(ElasticSampler(10, shuffle=False, num_replicas=3, rank=1)) == [1, 4, 7, 0]


@pytest.mark.parametrize("drop_last", [False, True])
@pytest.mark.parametrize("n", [0, 1, 2, 5, 10, 11, 97, 1000])
@pytest.mark.parametrize("world", [1, 2, 3, 7])
def test_equal_counts_per_rank(n, world, drop_last):
    samplers = ranks(n, world, seed=1, drop_last=drop_last)
    per_rank = [list(s) for s in samplers]
    want = n // world if drop_last else -(-n // world)
    assert all(len(s) == want and len(idx) == want for s, idx in zip(samplers, per_rank))
    seen = collections.Counter(i for idx in per_rank for i in idx)
    assert all(0 <= i < n for i in seen)
    if drop_last:  # at most once; the tail of the epoch's order (< world samples) is dropped
        assert max(seen.values(), default=1) == 1 and n - len(seen) == n % world
    elif n:  # every sample, plus the padding: the epoch's first positions again
        g = samplers[0].global_order(0, want * world)
        assert set(seen) == set(range(n))
        assert seen == collections.Counter(g)


def test_block_mode_keeps_runs_of_consecutive_samples():
    s = ElasticSampler(1000, seed=3, block_size=16)
    order = list(s)
    assert sorted(order) == list(range(1000))
    breaks = sum(1 for a, b in zip(order, order[1:]) if b != a + 1)
    assert breaks <= 1000 // 16 + 1
    assert order != list(range(1000))
    s2 = ElasticSampler(1000, seed=3, block_size=16)
    s2.set_epoch(1)
    assert list(s2) != order


# -- exactly once across ranks × workers ---------------------------------------------------------


@pytest.mark.parametrize("n,drop_last", [(60, False), (61, False), (61, True)])
def test_two_ranks_three_workers_see_every_sample_once(n, drop_last):
    """2 ranks × DataLoader(num_workers=3): each sample once; with padding (n odd, the default)
    the one extra sample is the epoch's first; with drop_last one sample is skipped."""
    samplers = ranks(n, 2, seed=11, drop_last=drop_last)
    for s in samplers:
        s.set_epoch(2)
    seen = [loader_indices(s, n) for s in samplers]
    assert [len(x) for x in seen] == [len(samplers[0])] * 2
    for s, got in zip(samplers, seen):  # workers deliver in the sampler's order
        assert got == list(s)
    counts = collections.Counter(seen[0] + seen[1])
    first = samplers[0].global_order(0, 1)[0]
    if n % 2 == 0:
        assert counts == collections.Counter(range(n))
    elif drop_last:
        assert max(counts.values()) == 1 and len(counts) == n - 1
    else:
        assert counts == collections.Counter(list(range(n)) + [first])


def test_worker_sharded_iteration_matches_the_sampler():
    """`shard()` in an IterableDataset: batches come out in the rank's order, each sample once."""

    class Sharded(IterableDataset):
        def __init__(self, sampler, batch_size):
            self.sampler, self.batch_size = sampler, batch_size

        def __iter__(self):
            return self.sampler.shard(self.batch_size)

    n, bs = 50, 4
    samplers = ranks(n, 2, seed=5)
    got = []
    for s in samplers:
        dl = DataLoader(Sharded(s, bs), batch_size=bs, num_workers=3)
        out = [i for batch in dl for i in batch.tolist()]
        assert out == list(s)
        got += out
    assert collections.Counter(got) == collections.Counter(range(n))
    # Resume from a count of trained samples, also in shard mode.
    s = ElasticSampler(n, seed=5, num_replicas=2, rank=0)
    state = s.state_dict(consumed=8)
    r = ElasticSampler(n, seed=5, num_replicas=2, rank=0)
    r.load_state_dict(state)
    dl = DataLoader(Sharded(r, bs), batch_size=bs, num_workers=3)
    assert [i for batch in dl for i in batch.tolist()] == list(s)[8:]


# -- resume ------------------------------------------------------------------------------------


def test_resume_mid_epoch_same_world():
    full = ranks(103, 2, seed=9)
    for s in full:
        s.set_epoch(3)
    want = [list(s) for s in full]
    samplers = ranks(103, 2, seed=9)
    for s in samplers:
        s.set_epoch(3)
    before = take_steps(samplers, 20)
    states = [s.state_dict() for s in samplers]
    assert states[0] == states[1]  # the same on every rank
    assert states[0]["consumed"] == 40 and states[0]["epoch"] == 3
    resumed = ranks(103, 2, seed=9)
    for s in resumed:
        s.load_state_dict(states[0])
        s.set_epoch(3)  # the training loop's set_epoch of the same epoch keeps the resume point
    assert [len(s) for s in resumed] == [32, 32]
    after = [list(s) for s in resumed]
    assert [b + a for b, a in zip(before, after)] == want
    # Re-iterating after a finished resumed iteration restarts the epoch.
    assert list(resumed[0]) == want[0]


@pytest.mark.parametrize("old,new", [(2, 3), (3, 1), (1, 4), (4, 2)])
@pytest.mark.parametrize("n", [120, 121, 1000])
def test_resume_after_world_size_change(old, new, n):
    """Consumed before + after the resume is exactly the epoch: every sample once, plus only the
    padding the new world needs (the epoch's first positions again)."""
    k = 7
    before = take_steps(ranks(n, old, seed=2), k)
    state = ranks(n, old, seed=2)[0].state_dict(consumed=k)
    assert state["consumed"] == k * old
    resumed = ranks(n, new, seed=2)
    for s in resumed:
        s.load_state_dict(state)
    after = [list(s) for s in resumed]
    assert len({len(a) for a in after}) == 1
    counts = collections.Counter(i for part in before + after for i in part)
    rest = n - k * old
    pad = -(-rest // new) * new - rest
    g = resumed[0].global_order(0, pad)
    assert counts == collections.Counter(list(range(n)) + g)


def test_resume_chain_2_to_3_to_1_and_drop_last():
    n = 200
    got = [i for part in take_steps(ranks(n, 2, seed=4), 10) for i in part]
    state = ranks(n, 2, seed=4)[0].state_dict(consumed=10)
    mid = ranks(n, 3, seed=4)
    for s in mid:
        s.load_state_dict(state)
    got += [i for part in take_steps(mid, 15) for i in part]
    state = mid[2].state_dict()
    assert state["consumed"] == 20 + 45
    last = ElasticSampler(n, seed=4, num_replicas=1, rank=0, drop_last=True)
    last.load_state_dict(state)
    got += list(last)
    assert sorted(got) == list(range(n))


def test_resume_through_dataloader_workers_to_another_world_size():
    """2 ranks × 3 workers train 5 batches of 4, save the count trained on (the sampler itself
    runs ahead by the prefetched batches), resume on 3 ranks × 3 workers: each sample once."""
    n, bs, steps = 100, 4, 5  # 40 consumed, 60 left: 20 per new rank, no padding
    before = []
    for s in ranks(n, 2, seed=6):
        before += loader_indices(s, n, batches=steps, batch_size=bs)
        state = s.state_dict(consumed=steps * bs)
    after = []
    for s in ranks(n, 3, seed=6):
        s.load_state_dict(state)
        after += loader_indices(s, n, batch_size=bs)
    assert collections.Counter(before + after) == collections.Counter(range(n))


@pytest.mark.parametrize("num_workers", [0, 2])
def test_stateful_dataloader_round_trip(num_workers):
    from torchdata.stateful_dataloader import StatefulDataLoader

    n, bs = 90, 4

    def make():
        s = ElasticSampler(n, seed=8, num_replicas=2, rank=1)
        s.set_epoch(1)
        return StatefulDataLoader(Indices(n), batch_size=bs, sampler=s, num_workers=num_workers)

    want = [b.tolist() for b in make()]
    dl = make()
    it = iter(dl)
    head = [next(it).tolist() for _ in range(4)]
    state = pickle.loads(pickle.dumps(dl.state_dict()))
    del it, dl
    dl2 = make()
    dl2.load_state_dict(state)
    tail = [b.tolist() for b in dl2]
    assert head + tail == want
    # The next epoch starts from the beginning.
    dl2.sampler.set_epoch(2)
    assert sum(len(b) for b in dl2) == 45


def test_state_checks_and_epoch_rules():
    s = ElasticSampler(100, seed=1)
    state = s.state_dict()
    assert state["consumed"] == 0
    with pytest.raises(ValueError, match="seed"):
        ElasticSampler(100, seed=2).load_state_dict(state)
    with pytest.raises(ValueError, match="num_samples"):
        ElasticSampler(101, seed=1).load_state_dict(state)
    with pytest.raises(ValueError, match="block_size"):
        ElasticSampler(100, seed=1, block_size=4).load_state_dict(state)
    r = ElasticSampler(100, seed=1)
    r.load_state_dict(dict(state, consumed=60, epoch=5))
    assert r.epoch == 5 and len(r) == 40
    r.set_epoch(6)  # another epoch drops the pending resume point
    assert len(r) == 100
    it = iter(r)
    next(it)
    assert r.state_dict()["consumed"] == 1
    list(it)
    assert r.state_dict()["consumed"] == 100  # a finished epoch
    for bad in (dict(num_replicas=2, rank=2), dict(rank=-1), dict(block_size=0)):
        with pytest.raises(ValueError):
            ElasticSampler(10, **bad)
    assert ElasticSampler(Indices(12)).num_samples == 12
    assert (ElasticSampler(5).num_replicas, ElasticSampler(5).rank) == (1, 0)  # no process group


# -- O(1) memory -------------------------------------------------------------------------------


def test_memory_is_constant_and_first_index_is_fast():
    n = 2_430_000
    t0 = time.perf_counter()
    s = ElasticSampler(n, seed=3, num_replicas=8, rank=5, block_size=1)
    s.set_epoch(7)
    first = next(iter(s))
    elapsed = time.perf_counter() - t0
    assert 0 <= first < n
    assert elapsed < 0.05, f"first index after {elapsed * 1e3:.1f} ms"
    assert len(pickle.dumps(s)) < 1024
    assert len(pickle.dumps(s.state_dict())) < 512
    assert all(not hasattr(v, "__len__") or isinstance(v, str) or len(v) < 1000
               for v in vars(s).values() if not isinstance(v, _core.Permutation))
    p = pickle.loads(pickle.dumps(s._perm))
    assert p.progression(0, 1, 5) == s._perm.progression(0, 1, 5)


def test_iteration_indices_name_what_the_iteration_yields_even_after_it_is_over():
    """A DataLoader reads the sampler ahead; the consumer asks by the iteration's start."""
    for sampler in ranks(103, 3, seed=5):
        sampler.set_epoch(1)
        sampler.load_state_dict(ranks(103, 3, seed=5)[0].state_dict(consumed=10))  # a resumed iteration
        start = sampler.state_dict(consumed=0)["consumed"]
        yielded = list(sampler)  # the whole iteration, as a prefetching loader would have read it
        assert len(yielded) == -(-(103 - 30) // 3)  # 10 of each rank's samples consumed, the rest padded
        assert sampler.iteration_indices(start, 0, len(yielded)) == yielded
        assert sampler.iteration_indices(start, 5, 4) == yielded[5:9]
        assert sampler.iteration_indices(start, 2, 0) == []
