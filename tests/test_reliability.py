"""Whatever goes wrong reaches the user as a specific error within seconds, naming the file and
the sample: errors cross DataLoader workers (they pickle), every read is checked against its
checksum, the native output memory cannot be misused, and a dead worker is an error, not a hang."""

from __future__ import annotations

import importlib
import json
import os
import pickle
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import fnav_data
from fnav_data import _core, errors, synthetic
from fnav_data.features import encode_features, open_features
from fnav_data.features.encoders import RandomPatchProjection
from fnav_data.loader import FutureNavDataset, make_dataloader
from fnav_helpers import SIZE, build, needs_qwen_tokenizer, qwen_tokenizer_json, streamvln_spec

TOKENIZER = qwen_tokenizer_json()
#: A worker's error must reach the main process well within this (the issue's bound).
WITHIN_S = 30


# ------------------------------------------------------------------------------ the exceptions

FIELD_VALUES = {
    "problem": "checksum", "file": "/data/ds/shards/shard-00003.mcap", "record": "episode 7", "field": "frames",
    "image": 5, "reason": "no manifest.json", "offset": 123456, "sample": 42, "frame": 99, "option": "max_history",
    "detail": "must be at most 255", "what": "feature cache", "name": "vggt", "errno": 12, "slot": 3,
    "index": 10, "len": 4,
}


@pytest.mark.parametrize("name", errors.__all__)
def test_every_exception_pickles_with_its_fields_and_has_an_importable_name(name):
    cls = getattr(errors, name)
    assert cls.__module__ == "fnav_data.errors" and cls.__name__ == name
    assert getattr(importlib.import_module(cls.__module__), cls.__qualname__) is cls
    assert getattr(fnav_data, name) is cls, "exported from fnav_data"
    if cls is errors.Interrupted:
        # A Ctrl-C that stopped a call: `except Exception` must not swallow it.
        assert issubclass(cls, KeyboardInterrupt) and not issubclass(cls, Exception)
    else:
        assert issubclass(cls, fnav_data.FnavError)
    fields = {f: FIELD_VALUES[f] for f in getattr(cls, "fields", ())}
    err = cls(f"something went wrong ({name})", **fields)
    back = pickle.loads(pickle.dumps(err))
    assert type(back) is cls and str(back) == str(err)
    for f, v in fields.items():
        assert getattr(back, f) == v, f


def test_an_unknown_field_is_refused():
    with pytest.raises(TypeError, match="no field"):
        errors.CorruptDatasetError("x", shard=1)


def test_errors_raised_by_the_core_pickle_with_their_fields(tmp_path):
    with pytest.raises(fnav_data.NotADatasetError) as e:
        fnav_data.open_dataset(tmp_path)
    back = pickle.loads(pickle.dumps(e.value))
    assert (back.file, back.reason) == (str(tmp_path), e.value.reason) and "interrupted" in back.reason
    with pytest.raises(fnav_data.OptionError) as e:
        fnav_data.build_shards([], tmp_path / "out")
    back = pickle.loads(pickle.dumps(e.value))
    assert (back.option, back.detail) == ("sources", "no source given")
    assert isinstance(back, ValueError)


def test_io_errors_are_the_builtin_kind_naming_the_path(tmp_path):
    missing = tmp_path / "nope.jsonl"
    with pytest.raises(FileNotFoundError) as e:
        fnav_data.build_shards([f"chat:{missing}"], tmp_path / "out")
    assert e.value.filename == str(missing) and e.value.errno == 2
    assert pickle.loads(pickle.dumps(e.value)).filename == str(missing)


# ------------------------------------------------------------------------------ checked reads

@pytest.fixture
def built(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=2, instructions_per_video=1, size=SIZE, seed=3,
                                   episode_len=(6, 9))
    out, _ = build(tmp_path, streamvln_spec(fx), shard_bytes=1)  # one shard per trajectory
    return out


def flip_bit(path: Path, at: int, bit: int = 0x04) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= bit
    path.write_bytes(bytes(data))


def frame_location(ds, frame_id: int) -> tuple[Path, int]:
    """(shard path, byte offset) of a frame, found by its bytes (the test does not read the index)."""
    data = ds.frame(frame_id)
    for shard in sorted((Path(ds.path) / "shards").glob("*.mcap")):
        at = shard.read_bytes().find(data)
        if at >= 0:
            return shard, at
    raise AssertionError(f"frame {frame_id} not found in any shard")


def problems(out) -> list[str]:
    return fnav_data.verify(out)["problems"]


def test_a_flipped_bit_in_a_frame_is_refused_by_the_read_naming_shard_offset_sample_and_frame(built):
    ds = fnav_data.open_dataset(built)
    i = 3
    frame_id = ds.sample(i, frames=False)["frame_ids"][-1]
    shard, at = frame_location(ds, frame_id)
    flip_bit(shard, at + 40)
    ds = fnav_data.open_dataset(built)
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        ds[i]
    err = e.value
    assert (err.problem, err.file, err.offset, err.sample, err.frame) == ("checksum", str(shard), at, i, frame_id)
    assert str(shard) in str(err) and f"sample {i}" in str(err) and f"frame {frame_id}" in str(err)
    with pytest.raises(fnav_data.CorruptDatasetError):
        ds.frame(frame_id)
    assert ds.sample(i, frames=False)["frame_ids"][-1] == frame_id, "the index itself is sound"
    found = problems(built)
    assert any(shard.name in p and f"frame {frame_id}" in p for p in found), found


def test_a_flipped_bit_in_a_sample_record_is_refused_naming_the_sample(built):
    ds = fnav_data.open_dataset(built)
    i = 2
    text = ds._core.sample(i)["json"]
    shard = Path(built) / "shards" / ds.manifest["shards"][ds.sample(i, frames=False)["shard"]]["file"]
    at = shard.read_bytes().find(text)
    flip_bit(shard, at + len(text) // 2)
    ds = fnav_data.open_dataset(built)
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        ds.sample(i, frames=False)
    assert (e.value.problem, e.value.file, e.value.offset, e.value.sample) == ("checksum", str(shard), at, i)
    ds.sample(i + 1, frames=False)  # its neighbours still read
    assert any(shard.name in p and f"sample {i}" in p for p in problems(built))


@pytest.mark.parametrize("index_file", ["samples.bin", "history.bin", "frames.bin", "episodes.bin"])
def test_a_flipped_bit_in_an_index_file_is_refused_naming_the_file(built, index_file):
    path = Path(built) / "index" / index_file
    flip_bit(path, 16 + 1)  # the first record (sample 0's first history entry), past the 16-byte header
    ds = fnav_data.open_dataset(built)
    read = {
        "samples.bin": lambda: ds.sample(0, frames=False),
        "history.bin": lambda: ds.sample(0, frames=False),  # covered by the sample's checksum
        "frames.bin": lambda: ds.frame(0),
        "episodes.bin": lambda: ds.episode(0),
    }[index_file]
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        read()
    checked = "samples.bin" if index_file == "history.bin" else index_file
    assert e.value.file == str(Path(built) / "index" / checked) and e.value.problem == "checksum"
    assert e.value.offset == 16
    assert any(index_file in p for p in problems(built))


def test_a_flipped_bit_in_a_feature_row_is_refused_by_gather_naming_the_file_and_frame(built):
    encode_features(built, RandomPatchProjection(dim=32), name="t")
    cache = open_features(built, "t")
    path = Path(built) / "features" / "t" / "targets.npy"
    header = path.stat().st_size - cache.meta["frames"] * 32 * 2
    frame = 5
    flip_bit(path, header + frame * 64 + 7)
    cache = open_features(built, "t")
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        cache.gather([4, frame, 6])
    assert (e.value.problem, e.value.file, e.value.frame, e.value.offset) == (
        "checksum", str(path), frame, header + frame * 64)
    assert cache.gather([4, 6])[1].all()
    assert any("targets.npy" in p and f"frame {frame}" in p for p in problems(built))


@pytest.mark.parametrize(("version", "why"), [(1, "no checksums"), (2, "cannot be merged")])
def test_a_dataset_of_an_older_format_is_refused_with_a_message_to_rebuild(built, version, why):
    manifest = Path(built) / "manifest.json"
    doc = json.loads(manifest.read_text())
    doc["version"] = version
    manifest.write_text(json.dumps(doc))
    with pytest.raises(fnav_data.NotADatasetError, match=f"{why}.*rebuild"):
        fnav_data.open_dataset(built)


# ------------------------------------------------------------------------------ errors through workers

def write_undecodable_frame(fx, video_index: int = 0, frame_index: int = 2) -> str:
    """Wipes a stored JPEG after its frame header (SOI, SOF and the end marker stay, so the
    build's header check passes; the decoder finds no scan)."""
    path = fx.frames[fx.videos[video_index]][frame_index]
    data = bytearray(Path(path).read_bytes())
    sof = data.find(b"\xff\xc0")
    start = sof + 2 + int.from_bytes(data[sof + 2:sof + 4], "big")
    data[start:-2] = bytes(len(data) - 2 - start)
    Path(path).write_bytes(bytes(data))
    return path


@pytest.fixture
def undecodable(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=3, instructions_per_video=1, size=SIZE, seed=5,
                                   episode_len=(5, 7))
    write_undecodable_frame(fx)
    out, _ = build(tmp_path, streamvln_spec(fx))
    return out


def loader_kinds():
    return ["DataLoader", "StatefulDataLoader"]


@needs_qwen_tokenizer
@pytest.mark.parametrize("kind", loader_kinds())
def test_an_undecodable_frame_read_in_workers_raises_in_the_main_process_naming_shard_and_sample(undecodable, kind):
    data = FutureNavDataset(undecodable, str(TOKENIZER), vggt_width=56)
    loader = make_dataloader(data, batch_size=2, num_workers=2, seed=0, stateful=kind == "StatefulDataLoader")
    start = time.monotonic()
    with pytest.raises(fnav_data.CorruptDatasetError) as e:
        for _ in loader:
            pass
    assert time.monotonic() - start < WITHIN_S
    message = str(e.value)
    assert "shard-00000.mcap" in message and "sample " in message and "frame " in message, message
    assert "does not decode" in message


class DiesAt(FutureNavDataset):
    """A dataset whose worker is killed (SIGKILL) when it is asked for one sample."""

    def __init__(self, *args, poison: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.poison = poison

    def __getitems__(self, indices):
        if self.poison in indices and torch.utils.data.get_worker_info() is not None:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().__getitems__(indices)


@needs_qwen_tokenizer
@pytest.mark.parametrize("kind", loader_kinds())
def test_a_worker_killed_mid_epoch_is_a_clear_error_not_a_hang(built, kind):
    n = len(fnav_data.open_dataset(built))
    data = DiesAt(built, str(TOKENIZER), vggt_width=56, poison=n // 2)
    loader = make_dataloader(data, batch_size=2, num_workers=2, seed=0, shuffle=False,
                             stateful=kind == "StatefulDataLoader")
    start = time.monotonic()
    seen = 0
    batches = iter(loader)
    try:
        with pytest.raises(RuntimeError, match=r"(?i)worker.*(killed|exited unexpectedly)"):
            for batch in batches:
                seen += len(batch["action_labels"])
    finally:
        # Now, not whenever the traceback's cycle is collected: until the iterator shuts down, torch's
        # SIGCHLD check still holds the dead worker and raises in whatever runs next (pytest itself).
        batches._shutdown_workers()
    assert time.monotonic() - start < WITHIN_S
    assert seen < n


# ------------------------------------------------------------------------------ native memory misuse

def frames_of(out, n: int = 3) -> list[bytes]:
    ds = fnav_data.open_dataset(out)
    return [ds.frame(i) for i in range(n)]


def test_fill_writes_only_fnav_output_memory(built):
    images = frames_of(built)
    plan = _core.ImagePlan(images)
    with pytest.raises(fnav_data.UsageError, match="fnav output memory"):
        plan.fill(images, bytearray(plan.nbytes))
    with pytest.raises(fnav_data.UsageError, match="needs"):
        plan.fill(images, _core.output_buffer(plan.nbytes - 1))


def test_fill_refuses_memory_that_an_array_still_views(built):
    images = frames_of(built)
    plan = _core.ImagePlan(images)
    memory = _core.output_buffer(plan.nbytes)
    plan.fill(images, memory)
    array = np.frombuffer(memory, dtype=np.uint8)  # e.g. the previous batch's tensors
    with pytest.raises(fnav_data.UsageError, match="viewed by 1"):
        plan.fill(images, memory)
    del array
    plan.fill(images, memory)


def test_the_two_outputs_never_overlap(built):
    plan = _core.ImagePlan(frames_of(built))
    assert plan.pixel_values_nbytes <= plan.images_vggt_at
    assert plan.images_vggt_at % 4096 == 0
    assert plan.nbytes == plan.images_vggt_at + plan.images_vggt_nbytes


def test_a_slot_can_be_written_only_through_its_live_lease_in_the_claiming_process(built):
    images = frames_of(built)
    plan = _core.ImagePlan(images)
    slots = _core.SharedSlots(2, plan.nbytes)
    assert not hasattr(slots, "view"), "no way to view a slot this process has not claimed"
    lease = slots.claim(plan.nbytes)
    plan.fill(images, lease)
    lease.abandon()
    with pytest.raises(fnav_data.UsageError, match="abandoned"):
        plan.fill(images, lease)
    with pytest.raises(fnav_data.UsageError, match="abandoned"):
        memoryview(lease)
    lease = slots.claim(plan.nbytes)
    pid = os.fork()
    if pid == 0:  # a child that inherited the lease object may not use it
        try:
            plan.fill(images, lease)
            os._exit(1)
        except fnav_data.UsageError:
            os._exit(0)
        except BaseException:
            os._exit(2)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0, "the child was refused"


def test_receiving_a_slot_that_was_not_sent_is_a_lost_slot_error():
    slots = _core.SharedSlots(1, 4096)
    with pytest.raises(fnav_data.LostSlotError) as e:
        slots.receive(0, 1, os.getpid())
    assert e.value.slot == 0
    lease = slots.claim(10)
    with pytest.raises(fnav_data.LostSlotError):
        slots.receive(lease.slot, lease.generation + 1, os.getpid())  # another generation
