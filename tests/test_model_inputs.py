"""8-bit frames across the worker boundary (loader v2): ``dtype="uint8"`` batches carry the
decoded frames, and ``to_model_inputs`` makes from them, on the device, exactly the
``pixel_values`` and ``images_vggt`` the float path makes on the CPU (float32 bit for bit,
bfloat16 = float32 rounded): Pillow's resample in integers, for both Qwen sources, with and
without the float resample, downscaling and upscaling."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image

from fnav_data import synthetic
from fnav_data.features import encode_features, encoders
from fnav_data.pixels import decode_rgb, process_images
from fnav_data.loader import BATCH_KEYS, FutureNavDataset, make_dataloader, to_model_inputs
from fnav_helpers import build, needs_qwen_tokenizer, qwen_tokenizer_json, streamvln_spec

TOKENIZER = qwen_tokenizer_json()


def scene(width, height, seed):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 / width, y * 255 / height, ((x + y) % 64) * 4], -1) + rng.normal(0, 20, (height, width, 3))
    buf = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, "PNG")
    return buf.getvalue()


# Mixed sizes (images_vggt padded, runs of equal shapes broken up), one kept by smart_resize, one
# taller than wide (the VGGT crop keeps middle rows).
FRAMES = [scene(64, 48, 0), scene(64, 48, 1), scene(70, 50, 2), scene(96, 64, 3), scene(64, 48, 4),
          scene(40, 100, 5)]


def bits(t: torch.Tensor) -> torch.Tensor:
    return t.view(torch.int32) if t.dtype == torch.float32 else t.view(torch.int16)


@pytest.mark.parametrize("qwen_source", ["frame", "vggt"])
@pytest.mark.parametrize("pixels", [(784, 1 << 20), (16384, 1 << 20), (784, 1024)],
                         ids=["kept-size", "scaled-up", "scaled-down"])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_device_inputs_from_decoded_frames_equal_the_float_path(qwen_source, pixels, dtype):
    min_pixels, max_pixels = pixels
    options = dict(qwen_source=qwen_source, min_pixels=min_pixels, max_pixels=max_pixels, vggt_width=84,
                   return_tensors="pt")
    floats = process_images(FRAMES, dtype=dtype, **options)
    frames = process_images(FRAMES, dtype="uint8", **options)
    decoded = torch.cat([torch.from_numpy(decode_rgb(f).copy()).reshape(-1) for f in FRAMES])
    assert torch.equal(frames["frames"], decoded)
    assert frames["images_vggt_shape"].tolist() == list(floats["images_vggt"].shape)
    sizes = frames["frame_geometry"][:, :2].tolist()
    grid_sizes = (frames["image_grid_thw"][:, 1:] * 16).tolist()
    if min_pixels > 784 or max_pixels < 1 << 20:  # the resample runs on the device
        assert sizes != grid_sizes
    made = to_model_inputs(frames, "cpu", getattr(torch, dtype), qwen_source=qwen_source)
    assert set(made) == {"pixel_values", "image_grid_thw", "images_vggt"}
    for key in ("pixel_values", "images_vggt"):
        assert made[key].dtype == floats[key].dtype and made[key].shape == floats[key].shape, key
        assert torch.equal(bits(made[key]), bits(floats[key])), key
    assert torch.equal(made["image_grid_thw"], floats["image_grid_thw"])


@pytest.mark.parametrize("size", [(640, 480), (517, 389), (200, 96), (1280, 720), (96, 200)])
def test_the_device_resample_is_pillows_bicubic_bit_for_bit(size):
    """Pillow's own ``resize(BICUBIC)`` against the device's integer passes, across scale factors
    (up, down, one axis only) on a frame with hard edges and noise. Width pass first, as the core
    and every Pillow before 13 do; Pillow 13 runs the height pass first where the height shrinks
    as much as the width or more on a tall frame (python-pillow/Pillow#9549), which these sizes
    leave out: the float path (the core) is what the device must equal, tested above."""
    from fnav_data.loader.model_inputs import _pillow_resize

    rgb = np.asarray(Image.open(io.BytesIO(scene(*size, seed=11))).convert("RGB"))
    planes = torch.from_numpy(rgb.copy()).permute(2, 0, 1).unsqueeze(0)
    w, h = size
    targets = [(644, 490), (w, h * 2 + 1), (w + 7, h)]
    if w > h:
        targets += [(w // 2, h // 2), (2 * w // 3, h), (w // 3, h // 2), (31, 17)]
    for out_w, out_h in targets:
        expected = np.asarray(Image.fromarray(rgb).resize((out_w, out_h), Image.BICUBIC))
        got = _pillow_resize(planes, out_h, out_w)[0].permute(1, 2, 0).numpy()
        assert np.array_equal(got, expected), (size, out_w, out_h)


def test_a_batch_of_floats_is_only_moved_and_bad_frames_are_refused():
    floats = process_images(FRAMES[:2], vggt_width=84, return_tensors="pt")
    moved = to_model_inputs(floats, "cpu")
    assert all(torch.equal(moved[k], floats[k]) for k in floats)
    frames = process_images(FRAMES[:2], dtype="uint8", vggt_width=84, return_tensors="pt")
    frames["frames"] = frames["frames"][:-3]
    with pytest.raises(ValueError, match="frames has"):
        to_model_inputs(frames, "cpu")


@needs_qwen_tokenizer
def test_uint8_batches_through_workers_become_the_float32_batches(tmp_path):
    fx = synthetic.write_streamvln(tmp_path / "src", n_videos=2, instructions_per_video=2, size=(64, 48), seed=7,
                                   episode_len=(4, 11))
    out, _ = build(tmp_path, streamvln_spec(fx))
    encode_features(out, encoders.RandomPatchProjection(dim=16), name="targets")
    make = lambda dtype: FutureNavDataset(out, str(TOKENIZER), features="targets", vggt_width=56, dtype=dtype)  # noqa: E731
    floats = list(make_dataloader(make("float32"), batch_size=3, num_workers=0, seed=3))
    data = make("uint8")
    frames = list(make_dataloader(data, batch_size=3, num_workers=2, seed=3, prefetch_factor=2))
    assert len(frames) == len(floats)
    for got, expected in zip(frames, floats):
        assert got["frames"].dtype == torch.uint8 and got["images_per_sample"].sum() == len(got["image_grid_thw"])
        made = data.to_model_inputs(got, "cpu")
        assert set(made) == set(BATCH_KEYS)
        for key in BATCH_KEYS:
            assert made[key].dtype == expected[key].dtype and made[key].shape == expected[key].shape, key
            assert torch.equal(made[key], expected[key]), key
        assert got["frames"].numel() * 5 <= expected["pixel_values"].nbytes + expected["images_vggt"].nbytes
