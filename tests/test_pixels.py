"""The native image batch path against the references it replaces.

References, built here on the same encoded bytes:
- transformers' Qwen3-VL image processor (``Qwen2VLImageProcessorPil``, constructed with
  Qwen3-VL's preprocessor_config values: patch 16, temporal 2, merge 2, mean = std = 0.5,
  min_pixels 65536, max_pixels 16777216, BICUBIC, rescale 1/255);
- the released VGGT ``load_and_preprocess_images(mode="crop")`` with FutureNav's width 644,
  re-stated line for line below (torchvision's ToTensor is ``permute + float().div(255)``).

Tolerances: PNG input is lossless, so both outputs must be identical (max |diff| = 0). JPEG
input differs only by the decoder (zune-jpeg vs Pillow's libjpeg-turbo: a different IDCT and
chroma upsampling), bounded here in 8-bit levels of the decoded image.
"""

from __future__ import annotations

import io
import multiprocessing

import numpy as np
import pytest
import torch
from PIL import Image

import fnav_data
from fnav_data.pixels import decode_rgb, process_images, smart_resize, vggt_geometry
from released_reference import released_vggt_image

transformers = pytest.importorskip("transformers")
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (  # noqa: E402
    Qwen2VLImageProcessorPil,
    smart_resize as hf_smart_resize,
)

QWEN3_VL = dict(
    patch_size=16,
    temporal_patch_size=2,
    merge_size=2,
    image_mean=[0.5, 0.5, 0.5],
    image_std=[0.5, 0.5, 0.5],
    min_pixels=65_536,
    max_pixels=16_777_216,
)
LEVEL_QWEN = 2 / 255  # one 8-bit level after rescale and (x - 0.5) / 0.5
LEVEL_VGGT = 1 / 255


@pytest.fixture(scope="module")
def processor():
    return Qwen2VLImageProcessorPil(**QWEN3_VL)


def scene(width, height, seed=0):
    """A render-like picture: gradients, stripes and noise (JPEG has real work to do)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([x * 255 / width, y * 255 / height, ((x + y) % 64) * 4], -1)
    img = img + rng.normal(0, 20, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def encode(array, fmt, **kwargs):
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, fmt, **kwargs)
    return buf.getvalue()


ODD_SIZES = [(640, 480), (480, 640), (333, 251), (97, 61), (1000, 700), (300, 1000), (2100, 1500), (257, 257)]


@pytest.mark.parametrize("size", ODD_SIZES)
def test_png_pixel_values_equal_transformers_qwen3_vl_processor(processor, size):
    data = encode(scene(*size, seed=size[0]), "PNG")
    ours = process_images([data], vggt=False)
    ref = processor(Image.open(io.BytesIO(data)), return_tensors="np")
    np.testing.assert_array_equal(ours["image_grid_thw"], ref["image_grid_thw"])
    assert ours["pixel_values"].shape == ref["pixel_values"].shape == (ref["image_grid_thw"][0, 1:].prod(), 1536)
    assert np.abs(ours["pixel_values"] - ref["pixel_values"]).max() == 0.0


@pytest.mark.parametrize("size", ODD_SIZES)
def test_png_images_vggt_equal_released_preprocessing(size):
    data = encode(scene(*size, seed=size[1]), "PNG")
    ours = process_images([data], qwen=False)["images_vggt"]
    ref = released_vggt_image(data).numpy()
    assert ours.shape == (1, *ref.shape)
    assert np.abs(ours[0] - ref).max() == 0.0


def test_640x480_render_geometry():
    data = encode(scene(640, 480), "JPEG", quality=90)
    out = process_images([data] * 3)
    # docs/design.md, "Model": Qwen3-VL keeps 480x640 (300 merged tokens), VGGT gets 490x644.
    assert out["image_grid_thw"].tolist() == [[1, 30, 40]] * 3
    assert out["pixel_values"].shape == (3 * 1200, 3 * 2 * 16 * 16)
    assert out["images_vggt"].shape == (3, 3, 490, 644)
    assert out["pixel_values"].dtype == out["images_vggt"].dtype == np.float32
    assert out["image_grid_thw"].dtype == np.int64


@pytest.mark.parametrize("subsampling", [0, 2])
def test_jpeg_q90_640x480_within_decoder_tolerance(processor, subsampling):
    data = encode(scene(640, 480, seed=3), "JPEG", quality=90, subsampling=subsampling)
    ours = process_images([data])
    ref = processor(Image.open(io.BytesIO(data)), return_tensors="np")
    np.testing.assert_array_equal(ours["image_grid_thw"], ref["image_grid_thw"])
    dq = np.abs(ours["pixel_values"] - ref["pixel_values"])
    dv = np.abs(ours["images_vggt"][0] - released_vggt_image(data).numpy())
    # Measured: max 3 (4:4:4) / 4 (4:2:0) levels, mean 0.02 / 0.38 levels.
    assert dq.max() <= 5 * LEVEL_QWEN + 1e-6
    assert dq.mean() <= 0.5 * LEVEL_QWEN
    assert dv.max() <= 5 * LEVEL_VGGT + 1e-6
    assert dv.mean() <= 0.5 * LEVEL_VGGT


@pytest.mark.parametrize("size", [(333, 251), (1000, 700), (97, 61)])
def test_jpeg_odd_sizes_stay_close(processor, size):
    data = encode(scene(*size, seed=5), "JPEG", quality=90)
    ours = process_images([data])
    ref = processor(Image.open(io.BytesIO(data)), return_tensors="np")
    np.testing.assert_array_equal(ours["image_grid_thw"], ref["image_grid_thw"])
    d = np.abs(ours["pixel_values"] - ref["pixel_values"]) / LEVEL_QWEN
    # zune-jpeg's chroma upsampling differs from libjpeg-turbo in the last column of widths
    # that are not a multiple of the MCU (measured up to 38 levels there, 4 elsewhere).
    assert np.quantile(d, 0.999) <= 4.0
    assert d.mean() <= 0.5


def test_decode_of_lossless_input_is_exact():
    a = scene(101, 37)
    np.testing.assert_array_equal(decode_rgb(encode(a, "PNG")), a)


def test_alpha_is_composited_on_white_as_transformers_does(processor):
    v, a = np.meshgrid(np.arange(256, dtype=np.uint8), np.arange(256, dtype=np.uint8))
    rgba = np.stack([v, 255 - v, v // 2, a], -1)
    data = encode(rgba, "PNG")
    white = Image.new("RGBA", (256, 256), (255,) * 4)
    expected = np.array(Image.alpha_composite(white, Image.fromarray(rgba)).convert("RGB"))
    np.testing.assert_array_equal(decode_rgb(data), expected)
    ours = process_images([data])
    ref = processor(Image.open(io.BytesIO(data)), return_tensors="np")
    assert np.abs(ours["pixel_values"] - ref["pixel_values"]).max() == 0.0
    assert np.abs(ours["images_vggt"][0] - released_vggt_image(data).numpy()).max() == 0.0


@pytest.mark.parametrize("mode", ["L", "LA", "P", "RGBA"])
def test_grey_palette_and_alpha_pngs_become_rgb(processor, mode):
    img = Image.fromarray(scene(83, 59)).convert(mode)
    if mode == "P":
        img.info["transparency"] = 0
    buf = io.BytesIO()
    img.save(buf, "PNG")
    data = buf.getvalue()
    ours = process_images([data])
    ref = processor(Image.open(io.BytesIO(data)), return_tensors="np")
    np.testing.assert_array_equal(ours["image_grid_thw"], ref["image_grid_thw"])
    assert np.abs(ours["pixel_values"] - ref["pixel_values"]).max() == 0.0


@pytest.mark.parametrize("size", [(640, 480), (480, 640), (333, 251), (1000, 700)])
def test_vggt_geometry_is_the_released_crop(size):
    width, height = size
    resized_h, resized_w, top, cropped_h = vggt_geometry(height, width)
    reference = released_vggt_image(encode(scene(width, height), "PNG"))
    assert (cropped_h, resized_w) == tuple(reference.shape[1:])
    assert top == (resized_h - cropped_h) // 2 and resized_w == 644


def test_vggt_geometry_refuses_an_empty_frame():
    with pytest.raises(fnav_data.OptionError, match="vggt_width"):
        vggt_geometry(0, 640)


def test_smart_resize_equals_transformers():
    for h, w in [(480, 640), (61, 97), (1500, 2100), (7, 1000), (4000, 4000), (490, 644)]:
        for lo, hi in [(65_536, 16_777_216), (784, 1_605_632), (12_544, 451_584)]:
            assert smart_resize(h, w, 32, lo, hi) == hf_smart_resize(h, w, 32, lo, hi)


def test_qwen_source_vggt_reproduces_released_futurenav_path():
    """Released training/eval: processor(vggt_image[:, :H32, :W32], do_rescale=False)."""
    data = encode(scene(640, 480, seed=7), "PNG")
    ours = process_images([data], qwen_source="vggt", min_pixels=784, max_pixels=1_605_632)
    v = released_vggt_image(data)
    _, h, w = v.shape
    h -= (h // 16) % 2 * 16
    w -= (w // 16) % 2 * 16
    v = v[:, :h, :w]
    rh, rw = hf_smart_resize(h, w, 32, 784, 1_605_632)
    assert (h, w, rh, rw) == (490, 644, 480, 640)
    # The fast (torchvision) processor resizes the float tensor with antialiased bicubic.
    x = torch.nn.functional.interpolate(v[None], size=(rh, rw), mode="bicubic", antialias=True, align_corners=False)[0]
    ref, gh, gw = Qwen2VLImageProcessorPil(**QWEN3_VL).patchify(((x - 0.5) / 0.5).numpy(), 16, 2, 2)
    assert ours["image_grid_thw"].tolist() == [[1, gh, gw]]
    assert np.abs(ours["pixel_values"] - ref).max() < 2e-4


def test_mixed_shapes_pad_vggt_with_white_and_concatenate_patches(processor):
    a, b = encode(scene(640, 480), "PNG"), encode(scene(300, 1000), "PNG")
    out = process_images([a, b])
    assert out["images_vggt"].shape == (2, 3, 644, 644)
    top = (644 - 490) // 2
    np.testing.assert_array_equal(out["images_vggt"][0, :, top : top + 490], released_vggt_image(a).numpy())
    assert (out["images_vggt"][0, :, :top] == 1.0).all()
    ref = processor([Image.open(io.BytesIO(a)), Image.open(io.BytesIO(b))], return_tensors="np")
    np.testing.assert_array_equal(out["image_grid_thw"], ref["image_grid_thw"])
    assert np.abs(out["pixel_values"] - ref["pixel_values"]).max() == 0.0


def test_unreadable_bytes_name_the_image_index():
    good = encode(scene(64, 48), "JPEG", quality=90)
    with pytest.raises(fnav_data.InputError) as err:
        process_images([good, good, b"\x89PNG\r\n\x1a\n garbage"])
    assert err.value.record == "image 2"
    assert err.value.problem == "unreadable_image"
    with pytest.raises(fnav_data.InputError, match="image 1"):
        process_images([good, good[: len(good) // 2]], threads=2)
    with pytest.raises(TypeError, match="image 0"):
        process_images(["not bytes"])  # type: ignore[list-item]


def test_threads_give_identical_output_and_torch_tensors_wrap_without_copy():
    frames = [encode(scene(640, 480, seed=s), "JPEG", quality=90) for s in range(4)]
    one = process_images(frames, threads=1)
    two = process_images(frames, threads=2, return_tensors="pt")
    for k in one:
        np.testing.assert_array_equal(one[k], two[k].numpy())
    assert two["pixel_values"].dtype == torch.float32


def _child(frames, queue):
    out = process_images(frames, threads=2)
    queue.put(float(out["pixel_values"].sum()))


def test_safe_in_forked_workers_after_the_parent_used_threads():
    frames = [encode(scene(160, 120, seed=s), "JPEG", quality=90) for s in range(3)]
    expected = float(process_images(frames, threads=2)["pixel_values"].sum())
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(frames, queue)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert results == [expected, expected]


def test_jpeg_equals_transformers_processor_on_our_decoded_frame(processor):
    """Same decoder on both sides: what is left (resize, rescale, normalise, patchify) is exact."""
    for size in [(640, 480), (333, 251)]:
        data = encode(scene(*size, seed=11), "JPEG", quality=90)
        decoded = Image.fromarray(decode_rgb(data))
        ours = process_images([data, data])
        ref = processor([decoded, decoded], return_tensors="np")
        assert np.abs(ours["pixel_values"] - ref["pixel_values"]).max() == 0.0
        w, h = size
        new_h = round(h * (644 / w) / 14) * 14
        resized = np.array(decoded.resize((644, new_h), Image.Resampling.BICUBIC))
        vggt = torch.from_numpy(resized).permute(2, 0, 1).float().div(255)
        assert np.abs(ours["images_vggt"][1] - vggt.numpy()).max() == 0.0


def test_reused_output_memory_never_changes_arrays_still_alive():
    a = [encode(scene(640, 480, seed=s), "JPEG", quality=90) for s in range(3)]
    b = [encode(scene(640, 480, seed=s + 10), "JPEG", quality=90) for s in range(3)]
    first = process_images(a)
    kept = {k: v.copy() for k, v in first.items()}
    for _ in range(3):
        del first
        first = process_images(b)  # reuses the memory of the batch just dropped
        other = process_images(a)  # while `first` is alive: other memory
        for k in kept:
            np.testing.assert_array_equal(other[k], kept[k])
        del other
    view = process_images(a, return_tensors="pt")["pixel_values"]  # the dict is gone, the tensor is not
    for _ in range(3):
        process_images(b)
    np.testing.assert_array_equal(view.numpy(), kept["pixel_values"])
    assert first["pixel_values"].flags.writeable and first["images_vggt"].flags.writeable


def test_check_image_reads_the_header_as_the_build_checks_frames():
    from fnav_data import ImageError
    from fnav_data.pixels import check_image

    jpeg = io.BytesIO()
    Image.fromarray(np.full((48, 64, 3), 90, np.uint8)).save(jpeg, "JPEG")
    data = jpeg.getvalue()
    assert check_image(data) == ("jpeg", 64, 48)
    with pytest.raises(ImageError, match="end-of-image"):
        check_image(data[:-40])
    bomb = bytearray(data)
    sof = bomb.index(b"\xff\xc0")
    bomb[sof + 5:sof + 9] = (4096).to_bytes(2, "big") * 2  # decoders would pad it with grey
    with pytest.raises(ImageError, match="needs at least 32768 bytes"):
        check_image(bytes(bomb))
    with pytest.raises(ImageError, match="needs at least 32768 bytes"):
        decode_rgb(bytes(bomb))
