"""Second-order statistics of a feature cache (feature-stats): covariance, eigendecomposition and
whitening equal numpy's, the same bytes at any thread count, checked rows and checked files, and
the refusals (an unfinished cache, statistics not computed yet, a bad eps)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import fnav_data
from fnav_data import _core, synthetic
from fnav_data.cli import main
from fnav_data.features import feature_stats, open_features
from fnav_helpers import SIZE, build, streamvln_spec

#: More than one tile (256) of the covariance, the second one partial.
DIM = 300
FILES = ("covariance.npy", "whitening.npy", "eigenvalues.npy", "eigenvectors.npy")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A real dataset with 4,800 frames: more than one 4,096-row block of the streamed product."""
    root = tmp_path_factory.mktemp("feature-stats")
    fx = synthetic.write_streamvln(root / "src", n_videos=12, instructions_per_video=1, size=SIZE, seed=5,
                                   episode_len=(400, 400))
    out, manifest = build(root, streamvln_spec(fx))
    assert manifest["counts"]["frames"] > 4096
    return out


def random_rows(frames: int, dim: int, seed: int) -> np.ndarray:
    """Correlated rows with eigenvalues in [0.25, 9] (well above the default eps) and a mean far
    from zero, as float32."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((dim, dim)))
    scales = np.linspace(0.5, 3.0, dim)
    z = rng.standard_normal((frames, dim))
    return (z @ (scales[:, None] * q.T) + rng.uniform(-2, 2, dim)).astype(np.float32)


def write_cache(dataset, name: str, *, dim: int = DIM, seed: int = 0, complete: bool = True) -> np.ndarray:
    """Writes `name` through the core's writer; returns the rows as stored (float16 -> float64)."""
    spec = {"encoder": "test", "layer": "", "input": {}, "pooling": "mean", "dim": dim}
    writer = _core.FeatureWriter(dataset, name, json.dumps(spec))
    frames = fnav_data.open_dataset(dataset).num_frames
    rows = random_rows(frames, dim, seed)
    blocks = writer.pending_blocks()
    for b in blocks[:-1] if not complete else blocks:
        start, end = writer.block_range(b)
        writer.write_pooled(start, np.ascontiguousarray(rows[start:end]))
        writer.commit_block(b)
    writer.finish()
    return rows.astype(np.float16).astype(np.float64)


def cache_path(dataset, name, file):
    return os.path.join(dataset, "features", name, file)


def flip_bit(path, offset, bit=0):
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ (1 << bit)]))


def numpy_zca(cov: np.ndarray, eps: float) -> np.ndarray:
    values, vectors = np.linalg.eigh(cov)
    return (vectors / np.sqrt(np.maximum(values, 0) + eps)) @ vectors.T


def test_statistics_equal_numpys(dataset):
    rows = write_cache(dataset, "main", seed=1)
    meta = feature_stats(dataset, "main")
    cov_meta = meta["covariance"]
    assert cov_meta["rows"] == len(rows) and cov_meta["ddof"] == 0
    assert cov_meta["eps"] == _core.DEFAULT_STATS_EPS
    assert cov_meta["dataset_id"] == fnav_data.open_dataset(dataset).manifest["dataset_id"]
    cache = open_features(dataset, "main")
    assert cache.covariance_meta == cov_meta

    want = np.cov(rows, rowvar=False, ddof=0)
    scale = np.abs(want).max()
    assert cache.covariance.shape == (DIM, DIM) and cache.covariance.dtype == np.float32
    np.testing.assert_allclose(cache.covariance, want, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(np.diag(cache.covariance), cache.std.astype(np.float64) ** 2, rtol=1e-5)
    np.testing.assert_allclose(cache.mean, rows.mean(axis=0), rtol=1e-5, atol=1e-6)

    values = np.linalg.eigvalsh(want)[::-1]
    assert cache.eigenvalues.dtype == np.float64 and (np.diff(cache.eigenvalues) <= 0).all()
    np.testing.assert_allclose(cache.eigenvalues, values, rtol=0, atol=1e-9 * values[0])
    vectors = cache.eigenvectors.astype(np.float64)
    np.testing.assert_allclose(vectors @ vectors.T, np.eye(DIM), atol=1e-5)
    # Each row is an eigenvector of its eigenvalue.
    np.testing.assert_allclose(vectors @ want, cache.eigenvalues[:, None] * vectors, atol=1e-5 * values[0])

    zca = numpy_zca(want, _core.DEFAULT_STATS_EPS)
    w = cache.whitening.astype(np.float64)
    np.testing.assert_allclose(w, zca, rtol=0, atol=1e-5 * np.abs(zca).max())
    assert (cache.whitening == cache.whitening.T).all()


def test_whitening_gives_identity_covariance(dataset):
    rows = write_cache(dataset, "white", seed=2)
    feature_stats(dataset, "white")
    cache = open_features(dataset, "white")
    w = cache.whitening.astype(np.float64)
    sigma = np.cov(rows, rowvar=False, ddof=0)
    np.testing.assert_allclose(w @ sigma @ w.T, np.eye(DIM), atol=1e-3)  # eps 1e-5 vs eigenvalues >= 0.25
    white = (rows - cache.mean) @ w
    np.testing.assert_allclose(np.cov(white, rowvar=False, ddof=0), np.eye(DIM), atol=1e-3)
    k = 17
    p = cache.pca(k)
    assert p.shape == (k, DIM) and p.dtype == np.float32
    np.testing.assert_allclose(np.cov((rows - cache.mean) @ p.T.astype(np.float64), rowvar=False, ddof=0),
                               np.eye(k), atol=1e-3)
    with pytest.raises(fnav_data.OptionError):
        cache.pca(DIM + 1)


def test_same_bytes_at_any_thread_count(dataset):
    write_cache(dataset, "det", seed=3)
    outputs = []
    for threads in (1, 2, 3):
        meta = feature_stats(dataset, "det", threads=threads)
        outputs.append(({f: open(cache_path(dataset, "det", f), "rb").read() for f in FILES}, meta["covariance"]))
    for files, cov in outputs[1:]:
        assert files == outputs[0][0]
        assert cov == outputs[0][1]


def test_a_flipped_bit_in_a_row_fails_naming_file_and_frame(dataset):
    write_cache(dataset, "rowbit", seed=4)
    path = cache_path(dataset, "rowbit", "targets.npy")
    header, row = 4096, DIM * 2
    first, later = 4500, 4700  # in the second block; the first bad frame is the one named
    flip_bit(path, header + later * row + 11, bit=3)
    flip_bit(path, header + first * row + 7, bit=2)
    for threads in (1, 2):
        with pytest.raises(fnav_data.CorruptDatasetError, match=f"frame {first}") as e:
            feature_stats(dataset, "rowbit", threads=threads)
        assert (e.value.problem, e.value.file, e.value.frame) == ("checksum", path, first)
    assert "covariance" not in open_features(dataset, "rowbit").meta
    for f in FILES:
        assert not os.path.exists(cache_path(dataset, "rowbit", f))


def test_a_flipped_bit_in_a_stored_matrix_is_refused_on_read(dataset):
    write_cache(dataset, "filebit", seed=5)
    feature_stats(dataset, "filebit")
    path = cache_path(dataset, "filebit", "whitening.npy")
    flip_bit(path, os.path.getsize(path) - 5, bit=6)
    cache = open_features(dataset, "filebit")
    with pytest.raises(fnav_data.CorruptDatasetError, match="checksum") as e:
        _ = cache.whitening
    assert (e.value.problem, e.value.file) == ("checksum", path)
    with pytest.raises(fnav_data.CorruptDatasetError):
        _ = open_features(dataset, "filebit").whitening  # refused by every reader, not cached
    assert cache.covariance.shape == (DIM, DIM)  # the other files still read
    problems = fnav_data.verify(dataset)["problems"]
    assert any("whitening.npy" in p and "checksum" in p for p in problems), problems


def test_an_unfinished_cache_is_refused(dataset):
    write_cache(dataset, "partial", dim=8, complete=False)
    with pytest.raises(fnav_data.UsageError, match="not complete") as e:
        feature_stats(dataset, "partial")
    assert "4096 of" in str(e.value)


def test_statistics_not_computed_yet_and_old_metadata(dataset):
    write_cache(dataset, "fresh", dim=8)
    on_disk = json.load(open(cache_path(dataset, "fresh", "meta.json")))
    assert "covariance" not in on_disk  # absent until computed: older readers see the same file
    cache = open_features(dataset, "fresh")
    with pytest.raises(fnav_data.NotFoundError, match="no covariance statistics") as e:
        _ = cache.covariance
    assert (e.value.what, e.value.name) == ("feature statistics", "fresh")
    assert cache.stats[0].shape == (8,)  # the first-order statistics are unaffected
    with pytest.raises(fnav_data.OptionError, match="eps"):
        feature_stats(dataset, "fresh", eps=-1.0)


def test_statistics_survive_a_resume_of_the_complete_cache(dataset):
    write_cache(dataset, "resumed", dim=8, seed=6)
    before = feature_stats(dataset, "resumed")["covariance"]
    spec = {"encoder": "test", "layer": "", "input": {}, "pooling": "mean", "dim": 8}
    writer = _core.FeatureWriter(dataset, "resumed", json.dumps(spec))
    assert writer.pending_blocks() == []
    assert json.loads(writer.finish())["covariance"] == before
    assert open_features(dataset, "resumed").whitening.shape == (8, 8)


def test_cli_feature_stats(dataset, capsys):
    write_cache(dataset, "cli", dim=16, seed=7)
    assert main(["feature-stats", str(dataset), "cli", "--eps", "1e-4", "--threads", "2", "-q"]) == 0
    out = capsys.readouterr().out
    n = fnav_data.open_dataset(dataset).num_frames
    assert f"covariance of {n} rows x 16 dims" in out and "above eps 0.0001" in out
    assert open_features(dataset, "cli").covariance_meta["eps"] == 1e-4

    write_cache(dataset, "cli-partial", dim=8, complete=False)
    assert main(["feature-stats", str(dataset), "cli-partial", "-q"]) == 1
    err = capsys.readouterr().err
    assert "not complete" in err and "fnav-data encode-features" in err
    assert main(["feature-stats", str(dataset), "no-such-cache", "-q"]) == 1
    assert "no feature cache `no-such-cache`" in capsys.readouterr().err
    assert main(["feature-stats", str(dataset), "cli", "--eps", "-1", "-q"]) == 1
    assert "--eps:" in capsys.readouterr().err
