"""Hostile request bodies for the robot server (seeded): the fuzz surface that
``tests/train/test_serve.py`` asserts on and ``bench/bench_serve.py`` mixes into its soak."""

from __future__ import annotations

import io
import random

#: Session bodies a broken or hostile client sends: no or a bad instruction, a bad episode id,
#: not an object, JSON nested deeply.
BAD_SESSION_BODIES = ({"instruction": ""}, {"instruction": " "}, {"instruction": "x" * 20000}, {"instruction": 3},
                      {"instruction": None}, {"instruction": []}, {"instruction": {"a": 1}},
                      {"instruction": "go", "episode_id": []}, {"instruction": "go", "episode_id": {}},
                      {"instruction": "go", "episode_id": 1.5}, {"instruction": "go", "episode_id": "x" * 300},
                      [], "text", 7, None)


def png_of(jpeg: bytes) -> bytes:
    """The same picture as a PNG."""
    from PIL import Image

    png = io.BytesIO()
    Image.open(io.BytesIO(jpeg)).convert("RGB").save(png, "PNG")
    return png.getvalue()


def damaged_frame(rng: random.Random, base: bytes) -> bytes:
    """``base`` (a JPEG or PNG) with one byte changed, cut short, or its header's width and
    height fields (JPEG SOF0, PNG IHDR) overwritten."""
    data = bytearray(base)
    kind = rng.choice(["flip", "truncate", "size"])
    if kind == "flip":
        data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
    elif kind == "truncate":
        del data[rng.randrange(len(data)):]
    else:
        at = 16 if data.startswith(b"\x89PNG") else data.index(b"\xff\xc0") + 5
        data[at:at + 4] = rng.randbytes(4)
    return bytes(data)


def damaged_frames(seed: int, jpeg: bytes, count: int) -> list[bytes]:
    """``count`` damaged copies of ``jpeg`` and ``count`` of the same picture as a PNG."""
    rng = random.Random(seed)
    return [damaged_frame(rng, base) for base in (jpeg, png_of(jpeg)) for _ in range(count)]
