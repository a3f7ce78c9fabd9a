"""The training loader end to end: shards + feature cache + tokenizer -> batches that
``FutureNavModel.forward`` takes unchanged; errors name the shard and the sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import fnav_data
from fnav_data import synthetic
from fnav_data.features import encode_features, encoders
from fnav_data.errors import MissingTargetError
from fnav_data.loader import BATCH_KEYS, OPTIONAL_BATCH_KEYS, FutureNavDataset, make_dataloader
from fnav_helpers import SIZE, build, needs_qwen_tokenizer, qwen_tokenizer_json, streamvln_spec


TOKENIZER = qwen_tokenizer_json()
pytestmark = needs_qwen_tokenizer
TARGET_DIM = 64  # the tiny VGGT's feature width


@pytest.fixture
def dataset(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=2, instructions_per_video=2, size=SIZE, seed=7,
                                   episode_len=(4, 11))
    out, _ = build(tmp_path, streamvln_spec(fx))
    encode_features(out, encoders.RandomPatchProjection(dim=TARGET_DIM), name="targets")
    return out


def make(dataset, **kw):
    return FutureNavDataset(dataset, str(TOKENIZER), features="targets", vggt_width=56, **kw)


def test_a_batch_has_every_key_with_consistent_shapes(dataset):
    data = make(dataset)
    ds = fnav_data.open_dataset(dataset)
    idx = [0, 3, len(ds) - 1]
    batch = data.__getitems__(idx)
    assert set(batch) == set(BATCH_KEYS)
    B, L = batch["input_ids"].shape
    assert B == 3 and batch["labels"].shape == batch["mm_token_type_ids"].shape == (B, L)
    samples = [ds.sample(i, frames=False) for i in idx]
    n_images = sum(len(s["frame_ids"]) for s in samples)
    assert batch["image_grid_thw"].shape == (n_images, 3)
    per_image = (batch["image_grid_thw"].prod(dim=1) // 4).tolist()
    assert int(batch["mm_token_type_ids"].sum()) == sum(per_image)
    assert batch["pixel_values"].shape == (int(batch["image_grid_thw"].prod(dim=1).sum()), 3 * 2 * 16 * 16)
    assert batch["images_vggt"].shape[:2] == (3, max(len(s["frame_ids"]) for s in samples))
    assert batch["action_labels"].tolist() == [s["action"] for s in samples]
    assert batch["prev_action_labels"].tolist() == [s["prev_action"] for s in samples]
    assert batch["next_targets"].shape == (3, TARGET_DIM) and batch["next_target_mask"].all()
    # Labels cover exactly the answer (action name tokens + <|im_end|>).
    for b in range(len(samples)):
        answer = batch["input_ids"][b][batch["labels"][b] != -100].tolist()
        assert answer[-1] == 151645 and len(answer) >= 2


def test_next_targets_are_the_cached_rows_of_frame_t_plus_1(dataset):
    data = make(dataset)
    ds = fnav_data.open_dataset(dataset)
    cache = fnav_data.features.open_features(dataset, "targets")
    batch = data.__getitems__([1, 2])
    for b, i in enumerate([1, 2]):
        nxt = ds.sample(i, frames=False)["next_frame_id"]
        np.testing.assert_array_equal(batch["next_targets"][b].numpy(), cache.targets[nxt].astype(np.float32))


def test_current_targets_are_the_cached_rows_of_the_current_frame(dataset):
    data = make(dataset, current_targets=True)
    ds = fnav_data.open_dataset(dataset)
    cache = fnav_data.features.open_features(dataset, "targets")
    idx = [0, 2, len(ds) - 1]
    batch = data.__getitems__(idx)
    assert set(batch) == set(BATCH_KEYS + OPTIONAL_BATCH_KEYS)
    assert batch["current_target_mask"].all()
    for b, i in enumerate(idx):
        current = ds.sample(i, frames=False)["frame_ids"][-1]
        np.testing.assert_array_equal(batch["current_targets"][b].numpy(), cache.targets[current].astype(np.float32))
    # The next-frame targets are the same as without the option.
    plain = make(dataset).__getitems__(idx)
    assert torch.equal(plain["next_targets"], batch["next_targets"])
    assert torch.equal(plain["next_target_mask"], batch["next_target_mask"])
    with pytest.raises(fnav_data.OptionError, match="current_targets"):
        FutureNavDataset(dataset, str(TOKENIZER), features=None, current_targets=True)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_model_takes_loader_batches_unchanged(dataset, dtype):
    fnav_train = pytest.importorskip("fnav_train")
    from fnav_train.model.spatial.config import VGGTConfig
    from fnav_train.model.tiny import tiny_qwen3vl_config

    qwen = tiny_qwen3vl_config(vision_depth=1, qwen_vocabulary=True, patch_size=16, max_positions=4096)
    assert (qwen.image_token_id, qwen.vision_start_token_id) == (151655, 151652)  # the tokenizer's
    torch.manual_seed(0)
    model = fnav_train.FutureNavModel.from_qwen_config(
        qwen, fnav_train.FutureNavConfig(merger_hidden_dim=64, spatial=VGGTConfig.tiny()))
    loader = make_dataloader(make(dataset, dtype=dtype), batch_size=2, seed=0)
    batch = next(iter(loader))
    assert batch["pixel_values"].dtype == batch["images_vggt"].dtype == getattr(torch, dtype)
    out = model(**batch)
    assert set(out.losses) == {"policy", "forward", "inverse", "gen"}
    assert all(torch.isfinite(v) for v in out.losses.values())
    out.loss.backward()


def test_forked_dataloader_workers_deliver_every_sample(dataset):
    data = make(dataset)
    loader = make_dataloader(data, batch_size=3, num_workers=2, seed=1)
    labels = torch.cat([batch["action_labels"] for batch in loader])
    # One rank, no padding: as many samples as the dataset, with its action histogram.
    expected = sorted(fnav_data.open_dataset(dataset).sample(i, frames=False)["action"] for i in range(len(data)))
    assert sorted(labels.tolist()) == expected


def test_a_changed_frame_names_the_shard_offset_sample_and_frame(dataset):
    ds = fnav_data.open_dataset(dataset)
    shard = Path(dataset) / "shards" / ds.manifest["shards"][0]["file"]
    frame_id = ds.sample(0, frames=False)["frame_ids"][-1]
    frame = ds.frame(frame_id)
    data = bytearray(shard.read_bytes())
    offset = data.find(frame)
    data[offset + 2:offset + len(frame) - 2] = b"\x00" * (len(frame) - 4)  # keep SOI/EOI, wipe the rest
    shard.write_bytes(bytes(data))
    loader = make(dataset)
    with pytest.raises(fnav_data.CorruptDatasetError, match=r"shard-00000\.mcap at byte \d+, sample 0, frame") as e:
        loader.__getitems__([0])
    err = e.value
    assert (err.problem, err.file, err.offset, err.sample, err.frame) == ("checksum", str(shard), offset, 0, frame_id)


def test_a_missing_target_names_the_shard_and_sample_unless_masked(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=1, instructions_per_video=1, size=SIZE, seed=8,
                                   episode_len=(9, 9))
    out, _ = build(tmp_path, streamvln_spec(fx))

    class Crash(encoders.RandomPatchProjection):
        calls = 0

        def __call__(self, frames):
            Crash.calls += 1
            if Crash.calls > 1:
                raise RuntimeError("stop")
            return super().__call__(frames)

    with pytest.raises(RuntimeError):  # only the first block of 4 frames gets encoded
        encode_features(out, Crash(dim=TARGET_DIM), name="targets", batch=4, block_frames=4)
    with pytest.raises(MissingTargetError, match=r"shard-00000\.mcap: sample 5: frame 6 has no target"):
        make(out).__getitems__([0, 5])
    batch = make(out, missing_targets="mask").__getitems__([0, 5])
    assert batch["next_target_mask"].tolist() == [True, False]


def test_the_loader_reads_a_samples_stored_record_only_for_prompts_made_from_it(dataset):
    """The prompt comes from the episode's instruction unless use_human_text: the sample's chat
    record (most of a large set's shard bytes) is then not read, so damage to it does not stop
    training; reading the record still finds the damage, naming the sample."""
    ds = fnav_data.open_dataset(dataset)
    expected = make(dataset).__getitems__([0, 1, 2])
    shard = Path(dataset) / "shards" / ds.manifest["shards"][0]["file"]
    record = ds._core.sample(1)["json"]
    data = bytearray(shard.read_bytes())
    offset = data.find(record)
    assert offset > 0 and data.find(record, offset + 1) == -1
    data[offset + len(record) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    _same_batches(make(dataset).__getitems__([0, 1, 2]), expected)
    with pytest.raises(fnav_data.CorruptDatasetError, match="sample 1") as e:
        fnav_data.open_dataset(dataset).sample(1)
    assert (e.value.problem, e.value.sample) == ("checksum", 1)
    with pytest.raises(fnav_data.CorruptDatasetError, match="sample 1"):
        make(dataset, use_human_text=True).__getitems__([1])


def _same_batches(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert torch.equal(a[k], b[k]), k


def _in_order(data, batch_size):
    """The batches a 0-worker loader gives (the reference the worker paths must equal)."""
    return list(make_dataloader(data, batch_size=batch_size, num_workers=0, seed=3))


@pytest.mark.parametrize("slots", [16, 1, 0], ids=["shared-slots", "slots-exhausted", "no-slots"])
def test_worker_batches_equal_in_process_batches_through_shared_slots_or_not(dataset, slots):
    data = make(dataset, shared_slots=slots)
    expected = _in_order(data, 3)
    got = list(make_dataloader(data, batch_size=3, num_workers=2, seed=3, prefetch_factor=2))
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert type(a) is dict  # a plain dict in the main process, whichever path it took
        _same_batches(a, b)


def test_a_shared_slot_is_held_while_its_tensors_live_and_then_reused(dataset):
    from fnav_data.loader import batches

    data = make(dataset, shared_slots=4)
    slots = batches._SHARED_SLOTS[data._slots_key]
    it = iter(make_dataloader(data, batch_size=2, num_workers=1, seed=0, prefetch_factor=1, persistent_workers=True))
    first = next(it)
    held = [s for s in range(slots.slots) if slots.status(s)[1] == 0xFFFFFFFF]
    assert len(held) == 1, [slots.status(s) for s in range(slots.slots)]
    view = first["images_vggt"][0, :1]  # a view keeps the slot, like the whole batch does
    del first
    assert slots.status(held[0])[1] == 0xFFFFFFFF
    del view
    assert slots.status(held[0])[1] == 0, "the slot is handed back once no tensor views it"
    for _ in range(3):
        next(it)
    # Later batches reuse the same few slots (lowest free first) instead of fresh memory: every
    # claim so far (the first batch, these three, perhaps one prefetched) went to slots 0..2.
    assert sum(slots.status(s)[0] for s in range(slots.slots)) >= 4
    assert max(s for s in range(slots.slots) if slots.status(s)[0] > 0) <= 2
    del it


def test_a_batch_whose_slot_changed_hands_is_refused_not_read(dataset):
    from fnav_data.loader import batches

    data = make(dataset, shared_slots=2)
    slots = batches._SHARED_SLOTS[data._slots_key]
    lease = slots.claim(4096)
    assert lease is not None
    dead_pid = (1 << 22) + 77  # never a live pid: a sender that died with its batch unsent
    lease.abandon()
    with pytest.raises(fnav_data.LostSlotError, match="changed hands") as e:
        batches._rebuild_slot_batch(data._slots_key, lease.slot, lease.generation, dead_pid, {}, {}, [])
    assert e.value.slot == lease.slot


def test_bfloat16_pixels_are_the_float32_pixels_rounded(dataset):
    idx = [0, 2, 5]
    f32 = make(dataset).__getitems__(idx)
    bf16 = make(dataset, dtype="bfloat16").__getitems__(idx)
    for k in ("pixel_values", "images_vggt"):
        assert bf16[k].dtype == torch.bfloat16
        assert torch.equal(bf16[k], f32[k].to(torch.bfloat16)), k
    for k in set(BATCH_KEYS) - {"pixel_values", "images_vggt"}:
        assert torch.equal(bf16[k], f32[k]), k



def test_vggt_targets_are_computed_from_exactly_the_loaders_images_vggt(tmp_path):
    """encode-features gives a "vggt" encoder each frame through the native path: bit for bit
    the images_vggt the loader gives the model (one pixel path for inputs and targets)."""
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=2, instructions_per_video=1, size=(64, 48), seed=4,
                                   episode_len=(4, 6))
    out, _ = build(tmp_path, streamvln_spec(fx))
    seen = []

    class Spy:
        name, feature_dim, pooling, preprocess, vggt_width = "spy", TARGET_DIM, "mean", "vggt", 56

        def metadata(self):
            return {}

        def __call__(self, frames):
            seen.extend(frames.copy())
            return np.zeros((len(frames), TARGET_DIM), dtype=np.float32)

    encode_features(out, Spy(), batch=3)
    ds = fnav_data.open_dataset(out)
    assert len(seen) == ds.num_frames
    data = FutureNavDataset(out, str(TOKENIZER), vggt_width=56)
    for i in range(len(ds)):
        batch = data.__getitems__([i])
        for k, frame_id in enumerate(ds.sample(i, frames=False)["frame_ids"]):
            assert torch.equal(batch["images_vggt"][0, k], torch.from_numpy(seen[frame_id])), (i, frame_id)
