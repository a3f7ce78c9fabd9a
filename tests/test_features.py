"""The spatial-feature target cache: encode-features, the mapped store, resumability, and the
refusals (bad encoder output, another dataset's cache, a disk that fills up)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from PIL import Image

import fnav_data
from fnav_data import synthetic
from fnav_data.features import encode_features, encoders, open_features
from fnav_data.cli import main
from fnav_data.errors import EncoderOutputError
from fnav_helpers import SIZE, build, streamvln_spec

DIM = 64


@pytest.fixture
def dataset(tmp_path):
    """A small dataset: 3 StreamVLN videos, 5-9 frames each."""
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=3, instructions_per_video=1, size=SIZE, seed=11,
                                   episode_len=(5, 9))
    out, _ = build(tmp_path, streamvln_spec(fx))
    return out


def projection(**kw):
    return encoders.RandomPatchProjection(dim=DIM, **kw)


def cache_dir(dataset, name="random-projection"):
    return os.path.join(dataset, "features", name)


class Counting:
    """Wraps an encoder, counting the frames it is asked to encode; optionally fails after N calls."""

    def __init__(self, inner, fail_after=None):
        self.inner, self.fail_after, self.calls, self.frames = inner, fail_after, 0, 0
        self.name, self.feature_dim, self.input_size = inner.name, inner.feature_dim, inner.input_size
        self.pooling, self.metadata = inner.pooling, inner.metadata

    def __call__(self, frames):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise RuntimeError("encoder crashed")
        self.calls += 1
        self.frames += len(frames)
        return self.inner(frames)


def test_encode_features_writes_a_cache_that_np_load_opens(dataset):
    meta = encode_features(dataset, projection())
    ds = fnav_data.open_dataset(dataset)
    assert meta["complete"] and meta["frames"] == ds.num_frames and meta["dim"] == DIM
    assert meta["dataset_id"] == ds.manifest["dataset_id"]
    targets = np.load(os.path.join(cache_dir(dataset), "targets.npy"), mmap_mode="r")
    assert targets.shape == (ds.num_frames, DIM) and targets.dtype == np.float16
    valid = np.load(os.path.join(cache_dir(dataset), "valid.npy"))
    assert valid.dtype == np.uint8 and valid.all()
    on_disk = json.load(open(os.path.join(cache_dir(dataset), "meta.json")))
    assert on_disk["encoder"] == "random-projection" and on_disk["stats_checksum"]


def test_targets_are_the_mean_pooled_encoder_patches(dataset):
    encode_features(dataset, projection())
    ds = fnav_data.open_dataset(dataset)
    enc = projection()
    frames = np.stack([
        np.asarray(Image.open(io.BytesIO(ds.frame(i))).convert("RGB").resize(enc.input_size, Image.BILINEAR))
        for i in range(ds.num_frames)
    ])
    expected = enc(frames).mean(axis=1)
    cache = open_features(dataset, "random-projection")
    np.testing.assert_allclose(cache.targets.astype(np.float32), expected, rtol=2e-3, atol=2e-3)


def test_rms_pooling_gives_unit_rms_rows(dataset):
    enc = projection()
    enc.pooling = "mean+rms"
    encode_features(dataset, enc, name="rms")
    rows = open_features(dataset, "rms").targets.astype(np.float32)
    np.testing.assert_allclose(np.sqrt((rows**2).mean(axis=1)), 1.0, rtol=5e-3)


def test_targets_view_is_zero_copy_and_read_only(dataset):
    encode_features(dataset, projection())
    cache = open_features(dataset, "random-projection")
    view = cache.targets
    assert not view.flags.writeable and not view.flags.owndata
    with pytest.raises(ValueError):
        view[0, 0] = 1.0
    again = np.asarray(cache._store)
    assert np.shares_memory(view, again)


def test_gather_returns_rows_and_mask_in_one_call(dataset):
    encode_features(dataset, projection())
    cache = open_features(dataset, "random-projection")
    ids = [3, 0, 3, cache.targets.shape[0] - 1]
    rows, mask = cache.gather(ids)
    assert rows.shape == (4, DIM) and rows.dtype == np.float16 and rows.flags.writeable
    assert mask.tolist() == [True] * 4
    np.testing.assert_array_equal(rows, cache.targets[ids])
    with pytest.raises(IndexError):
        cache.gather([cache.targets.shape[0]])


def test_statistics_are_stored_with_the_cache(dataset):
    encode_features(dataset, projection())
    cache = open_features(dataset, "random-projection")
    mean, std = cache.stats
    rows = cache.targets.astype(np.float64)
    np.testing.assert_allclose(mean, rows.mean(axis=0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(std, rows.std(axis=0), rtol=1e-3, atol=1e-5)


def test_a_rerun_resumes_after_a_crash_and_matches_a_clean_run(dataset, tmp_path):
    crashing = Counting(projection(), fail_after=2)
    with pytest.raises(RuntimeError):
        encode_features(dataset, crashing, batch=4, block_frames=4)
    partial = open_features(dataset, "random-projection")
    assert not partial.meta["complete"]
    assert partial.valid.sum() == 8  # two blocks of 4 frames committed before the crash
    resumed = Counting(projection())
    meta = encode_features(dataset, resumed, batch=4, block_frames=4)
    n = fnav_data.open_dataset(dataset).num_frames
    assert meta["complete"] and resumed.frames == n - 8
    again = Counting(projection())
    encode_features(dataset, again, batch=4, block_frames=4)
    assert again.frames == 0  # nothing left to do
    clean = tmp_path / "clean"
    os.rename(cache_dir(dataset), clean)
    encode_features(dataset, projection(), batch=4, block_frames=4)
    assert (clean / "targets.npy").read_bytes() == open(os.path.join(cache_dir(dataset), "targets.npy"), "rb").read()


KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from fnav_data.features import encode_features, encoders
    inner = encoders.RandomPatchProjection(dim={dim})
    calls = [0]
    class Killer:
        name, feature_dim, input_size, pooling = inner.name, inner.feature_dim, inner.input_size, inner.pooling
        metadata = inner.metadata
        def __call__(self, frames):
            calls[0] += 1
            if calls[0] == {kill_at}:
                os.kill(os.getpid(), signal.SIGKILL)  # mid-block: rows of this block are half written
            return inner(frames)
    {prelude}
    encode_features(sys.argv[1], Killer(), batch=2, block_frames=4)
""")


def run_script(dataset, kill_at, prelude="pass"):
    script = KILL_SCRIPT.format(dim=DIM, kill_at=kill_at, prelude=prelude)
    return subprocess.run([sys.executable, "-c", script, str(dataset)], capture_output=True, text=True)


def assert_valid_rows_match(dataset, reference):
    cache = open_features(dataset, "random-projection")
    valid = cache.valid
    assert 0 < valid.sum() < len(valid)
    np.testing.assert_array_equal(cache.targets[valid], reference[valid])


def reference_targets(tmp_path, dataset):
    encode_features(dataset, projection(), name="reference")
    return np.array(open_features(dataset, "reference").targets)


def test_a_killed_run_never_marks_an_unwritten_block_valid(dataset, tmp_path):
    reference = reference_targets(tmp_path, dataset)
    result = run_script(dataset, kill_at=4)
    assert result.returncode == -9, result.stderr
    assert_valid_rows_match(dataset, reference)
    meta = encode_features(dataset, projection(), batch=2, block_frames=4)
    assert meta["complete"]
    np.testing.assert_array_equal(open_features(dataset, "random-projection").targets, reference)


def test_a_full_disk_leaves_nothing_corrupt_marked_valid(dataset, tmp_path):
    reference = reference_targets(tmp_path, dataset)
    with pytest.raises(RuntimeError):  # create the cache, then fail before any block is done
        encode_features(dataset, Counting(projection(), fail_after=1), batch=2, block_frames=4)
    # RLIMIT_FSIZE makes writes past ~2.5 blocks of targets fail as a full disk would.
    header, row = 4096, DIM * 2  # targets start on a page boundary
    prelude = (
        "import resource; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({header + 10 * row}, resource.RLIM_INFINITY))"
    )
    result = run_script(dataset, kill_at=10**9, prelude=prelude)
    assert result.returncode != 0
    assert "File too large" in result.stderr or "No space" in result.stderr, result.stderr
    assert_valid_rows_match(dataset, reference)
    assert open_features(dataset, "random-projection").valid.sum() == 8


class Scripted:
    """An encoder whose output is whatever ``make(frames, first_frame)`` returns."""

    def __init__(self, make):
        inner = projection()
        self.name, self.feature_dim, self.input_size = inner.name, DIM, inner.input_size
        self.pooling, self.metadata, self.inner, self.make, self.seen = "mean", inner.metadata, inner, make, 0

    def __call__(self, frames):
        out = self.make(self.inner(frames), self.seen)
        self.seen += len(frames)
        return out


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda out, first: np.zeros((len(out), 3, DIM + 1), np.float32), "returned shape"),
        (lambda out, first: out[1:], "returned shape"),
        (lambda out, first: out.astype(np.int32), "returned dtype int32"),
    ],
)
def test_encoder_output_of_the_wrong_shape_or_dtype_names_the_frames(dataset, make, message):
    with pytest.raises(EncoderOutputError, match=message) as err:
        encode_features(dataset, Scripted(make), batch=4)
    assert "frames 0..3" in str(err.value)


def test_non_finite_encoder_output_names_the_frame(dataset):
    def nan_at_frame_6(out, first):
        if first <= 6 < first + len(out):
            out[6 - first, 2, 5] = np.nan
        return out

    with pytest.raises(fnav_data.EncoderOutputError, match="frame 6"):
        encode_features(dataset, Scripted(nan_at_frame_6), batch=4, block_frames=4)
    valid = open_features(dataset, "random-projection").valid
    assert valid[:4].all() and not valid[4:].any()


def test_a_cache_made_for_another_dataset_is_refused(tmp_path, dataset):
    encode_features(dataset, projection())
    spec = fnav_data.open_dataset(dataset).manifest["sources"][0]
    build(tmp_path, f"streamvln:{spec['path']}", out=dataset, overwrite=True, max_history=3)
    with pytest.raises(fnav_data.CorruptDatasetError, match="made for dataset"):
        open_features(dataset, "random-projection")
    with pytest.raises(fnav_data.CorruptDatasetError, match="made for dataset"):
        encode_features(dataset, projection())
    info = fnav_data.inspect(dataset)
    assert info["features"][0]["problem"]
    assert any("made for dataset" in p for p in fnav_data.verify(dataset)["problems"])
    assert encode_features(dataset, projection(), overwrite=True)["complete"]


def test_a_cache_with_other_settings_is_not_resumed(dataset):
    encode_features(dataset, projection(), block_frames=4)
    with pytest.raises(fnav_data.OptionError, match="other settings"):
        encode_features(dataset, encoders.RandomPatchProjection(dim=DIM * 2), block_frames=4)


def test_a_changed_target_row_is_refused_by_gather_and_listed_by_verify(dataset):
    encode_features(dataset, projection())
    path = os.path.join(cache_dir(dataset), "targets.npy")
    data = bytearray(open(path, "rb").read())
    data[-1] ^= 0x01  # the last frame's last byte
    open(path, "wb").write(data)
    cache = open_features(dataset, "random-projection")
    last = cache.meta["frames"] - 1
    rows, _ = cache.gather([0, 1])  # other rows still read
    with pytest.raises(fnav_data.CorruptDatasetError, match=f"frame {last}") as e:
        cache.gather([0, last])
    assert (e.value.problem, e.value.file, e.value.frame) == ("checksum", path, last)
    assert e.value.offset == len(data) - DIM * 2
    with pytest.raises(fnav_data.CorruptDatasetError):
        _ = cache.targets  # the zero-copy view checks every row first
    problems = fnav_data.verify(dataset)["problems"]
    assert any("targets.npy" in p and f"frame {last}" in p and "checksum" in p for p in problems), problems


def test_cli_encode_features_and_inspect_coverage(dataset, capsys):
    assert main(["encode-features", str(dataset), "--encoder", "random-projection", "--option", f"dim={DIM}",
                 "--name", "demo", "-q"]) == 0
    assert "demo (random-projection, 64-d, mean)" in capsys.readouterr().out
    assert main(["inspect", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "feature caches (1)" in out and "100.0%" in out
    assert main(["encode-features", str(dataset), "--encoder", "no-such-encoder", "-q"]) == 1
    err = capsys.readouterr().err
    assert "unknown encoder 'no-such-encoder'" in err and "random-projection" in err


def test_the_trainer_vggt_encoder_plugs_in_by_name(tmp_path):
    pytest.importorskip("fnav_train")
    from fnav_train.model.spatial.config import VGGTConfig

    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=1, instructions_per_video=1, size=SIZE, seed=2,
                                   episode_len=(3, 3))
    out, _ = build(tmp_path, streamvln_spec(fx))
    encoder = encoders.resolve("vggt", config=VGGTConfig.tiny())
    meta = encode_features(out, encoder, batch=3)
    assert meta["encoder"] == "vggt" and meta["complete"] and meta["frames"] == 3
    assert np.isfinite(open_features(out, "vggt").targets.astype(np.float32)).all()
