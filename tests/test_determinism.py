"""Determinism: the same inputs and options give byte-identical shards, index and manifest,
whatever the worker count and however often the build runs."""

from __future__ import annotations

import pytest

from fnav_helpers import build, dataset_files, make_inputs


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("det")
    return root, make_inputs(root / "inputs", episode_len=(4, 12))[3]


def assert_identical(a, b):
    fa, fb = dataset_files(a), dataset_files(b)
    assert sorted(fa) == sorted(fb)
    differing = [name for name in fa if fa[name] != fb[name]]
    assert differing == [], f"files differ: {differing}"


@pytest.mark.parametrize("shard_bytes", [1 << 30, 20_000], ids=["one-shard", "several-shards"])
def test_output_is_byte_identical_at_1_2_and_4_workers(inputs, shard_bytes):
    root, specs = inputs
    outs = []
    for workers in (1, 2, 4):
        out, manifest = build(root, *specs, out=root / f"w{workers}-{shard_bytes}", workers=workers,
                              shard_bytes=shard_bytes)
        outs.append(out)
    if shard_bytes < 1 << 30:
        assert manifest["counts"]["shards"] >= 3
    for other in outs[1:]:
        assert_identical(outs[0], other)


def test_two_builds_of_the_same_inputs_are_byte_identical(inputs):
    root, specs = inputs
    a, ma = build(root, *specs, out=root / "again-a", workers=2, shard_bytes=20_000)
    b, mb = build(root, *specs, out=root / "again-b", workers=2, shard_bytes=20_000)
    assert ma == mb
    assert_identical(a, b)


def test_overwrite_rebuild_is_byte_identical(inputs):
    root, specs = inputs
    out, first = build(root, *specs, out=root / "over", workers=1)
    before = dataset_files(out)
    _, again = build(root, *specs, out=out, workers=4, overwrite=True)
    assert dataset_files(out) == before
    assert again["dataset_id"] == first["dataset_id"]


def test_different_options_give_a_different_dataset_id(inputs):
    root, specs = inputs
    _, a = build(root, *specs, out=root / "h8")
    _, b = build(root, *specs, out=root / "h4", max_history=4)
    assert a["dataset_id"] != b["dataset_id"]
