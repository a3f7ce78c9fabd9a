"""Synthetic frames: real JPEG/PNG files of a room-like picture, and cheap unique copies.

Frames are gradient, shapes, low-frequency texture and fine noise, so that a 640×480 quality-90 JPEG
encodes to ~40–60 KB, like a real render. For large runs a pool of distinct frames is rendered
once and every file is made unique cheaply: a JPEG COM segment (or a PNG ``tEXt`` chunk) carrying
the frame's id (:func:`tag_image`), so files differ byte-wise and still decode."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
from PIL import Image, ImageChops, ImageDraw

from fnav_data.conventions import derived_rng
from fnav_data.synthetic import streams


_EXT = {"jpeg": "jpg", "png": "png"}


def _fmt(image_format: str) -> str:
    f = image_format.lower()
    if f in ("jpg", "jpeg"):
        return "jpeg"
    if f == "png":
        return "png"
    raise ValueError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")


def _render(rng: np.random.Generator, size: tuple[int, int]) -> Image.Image:
    """A smooth-ish synthetic "room": ceiling/wall/floor gradient, texture, shapes, fine noise."""
    w, h = int(size[0]), int(size[1])
    if w < 1 or h < 1:
        raise ValueError(f"size must be positive, got {size!r}")
    sw, sh = max(4, (w + 1) // 2), max(4, (h + 1) // 2)  # build at half size, upsample (soft edges)
    top = rng.uniform(120, 235, 3)
    mid = rng.uniform(60, 200, 3)
    bot = rng.uniform(30, 150, 3)
    hz = rng.uniform(0.45, 0.65)
    y = np.linspace(0.0, 1.0, sh, dtype=np.float32)[:, None]
    t1 = np.clip(y / hz, 0, 1)
    t2 = np.clip((y - hz) / (1 - hz), 0, 1)
    col = np.where(y < hz, top * (1 - t1) + mid * t1, mid * (1 - t2) + bot * t2).astype(np.float32)
    xg = np.linspace(-1.0, 1.0, sw, dtype=np.float32)[None, :, None]
    img = col[:, None, :] * (1.0 - np.float32(0.15 * rng.uniform(-1, 1)) * xg)
    lo = rng.normal(0.0, 10.0, (max(2, sh // 12), max(2, sw // 12), 3))
    lo_im = Image.fromarray(np.clip(lo + 128.0, 0, 255).astype(np.uint8)).resize((sw, sh), Image.BILINEAR)
    img = img + (np.asarray(lo_im, dtype=np.float32) - 128.0)
    im = Image.fromarray(np.clip(img, 0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(im)
    for _ in range(int(rng.integers(4, 9))):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x0, y0 = rng.uniform(-0.1, 1.0) * sw, rng.uniform(0.0, 1.0) * sh
        x1, y1 = x0 + rng.uniform(0.05, 0.4) * sw, y0 + rng.uniform(0.05, 0.5) * sh
        kind = int(rng.integers(0, 3))
        if kind == 0:
            draw.rectangle([x0, y0, x1, y1], fill=c)
        elif kind == 1:
            draw.ellipse([x0, y0, x1, y1], fill=c)
        else:
            draw.polygon([(x0, y1), ((x0 + x1) / 2, y0), (x1, y1)], fill=c)
    if (sw, sh) != (w, h):
        im = im.resize((w, h), Image.BILINEAR)
    # Fine sensor-like noise, amplitude varying per frame: sets the JPEG size (~40-60 KB at 640x480 q90).
    amp = int(rng.integers(9, 17))
    lut = ((np.arange(256, dtype=np.uint16) * amp) >> 8).astype(np.uint8)
    noise = Image.frombytes("RGB", (w, h), lut[np.frombuffer(rng.bytes(w * h * 3), np.uint8)].tobytes())
    return ImageChops.add(im, noise, 1.0, -(amp // 2))  # saturating add in C


def _encode(im: Image.Image, image_format: str, quality: int) -> bytes:
    buf = io.BytesIO()
    if image_format == "jpeg":
        im.save(buf, "JPEG", quality=int(quality))
    else:
        im.save(buf, "PNG", compress_level=1)
    return buf.getvalue()


def make_frame(rng_or_seed, size=(640, 480), image_format="jpeg", quality=90) -> bytes:
    """One encoded frame (JPEG or PNG bytes) of synthetic content.

    ``rng_or_seed`` is a ``numpy.random.Generator`` (advanced) or an int seed. ``size`` is
    ``(width, height)``. A 640x480 quality-90 JPEG is about 40-60 KB; a PNG about 0.5 MB.
    """
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else derived_rng(int(rng_or_seed), streams.FRAME)
    return _encode(_render(rng, size), _fmt(image_format), quality)


def tag_image(data: bytes, tag: str | bytes) -> bytes:
    """Return ``data`` with ``tag`` embedded as metadata; the image still decodes the same.

    JPEG: a COM segment right after SOI (after the JFIF APP0 segment when there is one).
    PNG: a ``tEXt`` chunk (keyword ``fnav``) just before ``IEND``.
    """
    t = tag.encode("utf-8") if isinstance(tag, str) else bytes(tag)
    if data[:2] == b"\xff\xd8":
        t = t[:65533]
        pos = 2
        if data[2:4] == b"\xff\xe0":  # keep JFIF APP0 first, as the spec wants
            pos = 4 + struct.unpack(">H", data[4:6])[0]
        seg = b"\xff\xfe" + struct.pack(">H", len(t) + 2) + t
        return data[:pos] + seg + data[pos:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if data[-12:-8] != b"\x00\x00\x00\x00" or data[-8:-4] != b"IEND":
            raise ValueError("PNG data does not end with an IEND chunk")
        body = b"tEXt" + b"fnav\x00" + t.replace(b"\x00", b" ")
        chunk = struct.pack(">I", len(body) - 4) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
        return data[:-12] + chunk + data[-12:]
    raise ValueError("not a JPEG or PNG image")


class FrameSource:
    """Produces the bytes of frame ``(episode index, step)``: rendered one by one, or drawn from a
    pool of distinct renders and made unique with :func:`tag_image`."""

    def __init__(self, seed, size, image_format, quality, pool_size, n_frames_total):
        self.seed = int(seed)
        self.size = (int(size[0]), int(size[1]))
        self.fmt = _fmt(image_format)
        self.ext = _EXT[self.fmt]
        self.quality = int(quality)
        if pool_size is None:  # auto: distinct renders for small fixtures, a pool for big ones
            pool_size = 0 if n_frames_total <= 1024 else 128
        self.pool_size = int(pool_size)
        self._pool: list[bytes] = []
        self.bytes_written = 0
        self.n_written = 0

    def _pool_frame(self, i: int) -> bytes:
        while len(self._pool) <= i:
            k = len(self._pool)
            rng = derived_rng(self.seed, streams.POOL, self.size[0], self.size[1], k)
            self._pool.append(_encode(_render(rng, self.size), self.fmt, self.quality))
        return self._pool[i]

    def frame(self, ep_index: int, step: int, global_index: int, tag: str) -> bytes:
        if self.pool_size > 0:
            return tag_image(self._pool_frame(global_index % self.pool_size), tag)
        rng = derived_rng(self.seed, streams.FRAME, ep_index, step)
        return _encode(_render(rng, self.size), self.fmt, self.quality)

    def write(self, path: str, ep_index: int, step: int, global_index: int, tag: str) -> None:
        data = self.frame(ep_index, step, global_index, tag)
        with open(path, "wb") as f:
            f.write(data)
        self.bytes_written += len(data)
        self.n_written += 1
