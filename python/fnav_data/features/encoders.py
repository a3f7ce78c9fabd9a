"""Feature encoders for ``fnav-data encode-features``, and how a name finds one.

An encoder is a callable with a few declared attributes::

    name: str                      # recorded in meta.json
    feature_dim: int               # D
    pooling: str                   # "mean" or "mean+rms": how the core pools [N, P, D] outputs
    preprocess: str                # what __call__ is given (default "uint8"):
                                   #   "uint8": uint8 [N, H, W, 3], decoded by Pillow
                                   #   "vggt": float32 [N, 3, H, W] in [0, 1] from the native image
                                   #     path (the training loader's images_vggt, bit for bit)
    input_size: (W, H) | None      # "uint8" only: frames are resized to this first (None: as decoded)
    vggt_width: int                # "vggt" only: the VGGT input width (default 644)
    def metadata(self) -> dict     # layer, input geometry, preprocessing, ... (JSON-able)
    def __call__(self, frames) -> array   # frames as `preprocess` says ->
                                          #   float [N, P, D] patch features (pooled by the core)
                                          #   or float [N, D] already pooled

Frames of different sizes are never padded into one call: each run of same-sized frames is its
own call.

``--encoder`` takes a built-in name, a name registered by an installed package under the
``fnav.feature_encoders`` entry-point group (the trainer registers ``vggt``), or
``MODULE:FACTORY``. The factory is called with the ``--option key=value`` pairs (and ``device``
when it accepts one) and returns the encoder.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from fnav_data.errors import OptionError

ENTRY_POINT_GROUP = "fnav.feature_encoders"
#: Where encoders run unless told otherwise (``--device``).
DEFAULT_DEVICE = "cpu"


class RandomPatchProjection:
    """For demos and tests, not a spatial model: the built-in ``random-projection`` encoder of
    ``fnav-data encode-features`` (``scripts/demo-formats.sh`` runs it; the tests' feature caches
    use it), so it stays in the product. Frames resized to 112×112, cut into 14×14 patches, each
    projected by a fixed random matrix (seeded) to ``dim`` values. Deterministic, fast on CPU, and
    shaped like a real patch encoder, so the whole cache path can be exercised."""

    name = "random-projection"
    pooling = "mean"

    def __init__(self, dim: int = 2048, seed: int = 0, patch: int = 14, side: int = 112, device: str = "cpu"):
        if side % patch:
            raise ValueError(f"side {side} is not a multiple of the patch size {patch}")
        self.feature_dim = int(dim)
        self.patch = int(patch)
        self.side = int(side)
        self.seed = int(seed)
        self.input_size = (self.side, self.side)
        rng = np.random.default_rng(self.seed)
        fan_in = 3 * self.patch * self.patch
        self.weight = (rng.standard_normal((fan_in, self.feature_dim)) / np.sqrt(fan_in)).astype(np.float32)

    def metadata(self) -> dict:
        return {
            "layer": "random patch projection (demo)",
            "input": {"width": self.side, "height": self.side, "resize": "bilinear", "scale": "x/255"},
            "patch": self.patch,
            "seed": self.seed,
        }

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        n, h, w, c = frames.shape
        p = self.patch
        x = frames.astype(np.float32) / 255.0
        x = x.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 5, 2, 4).reshape(n, (h // p) * (w // p), c * p * p)
        return x @ self.weight


BUILTIN: dict[str, Callable[..., Any]] = {RandomPatchProjection.name: RandomPatchProjection}


def _parse_value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def parse_options(pairs: list[str] | None) -> dict:
    options = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise OptionError.invalid("option", f"encoder option {pair!r} is not key=value")
        options[key] = _parse_value(value)
    return options


def available() -> list[str]:
    names = set(BUILTIN)
    names.update(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))
    return sorted(names)


def resolve(spec: str, *, device: str = DEFAULT_DEVICE, **options) -> Any:
    """The encoder named by ``spec`` (built-in, entry point, or ``MODULE:FACTORY``)."""
    if spec in BUILTIN:
        factory = BUILTIN[spec]
    else:
        found = [ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name == spec]
        if found:
            factory = found[0].load()
        elif ":" in spec:
            module, _, attr = spec.partition(":")
            try:
                factory = getattr(importlib.import_module(module), attr)
            except (ImportError, AttributeError) as e:
                raise OptionError.invalid("encoder", f"cannot load encoder factory {spec!r}: {e}") from e
        else:
            raise OptionError.invalid(
                "encoder", f"unknown encoder {spec!r}; known: {', '.join(available())}, or MODULE:FACTORY"
            )
    try:
        accepts_device = "device" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        accepts_device = False
    if accepts_device:
        options.setdefault("device", device)
    encoder = factory(**options)
    for attr in ("name", "feature_dim"):
        if not hasattr(encoder, attr):
            raise TypeError(f"encoder from {spec!r} has no `{attr}` attribute (see fnav_data.features.encoders)")
    return encoder
