"""A feature encoder for tests that signal `fnav-data encode-features` mid-work
(``--encoder paced_encoder:make`` with this folder on PYTHONPATH): the built-in random projection,
paced by a pause per call so that the run lasts long enough to be observed, and logging the
frames of each call to ``log`` (one count a line) so that a rerun can be shown to encode only what
was left. Its name and metadata are the projection's, so its cache equals the built-in's."""

from __future__ import annotations

import time

from fnav_data.features.encoders import RandomPatchProjection


class Paced:
    def __init__(self, inner: RandomPatchProjection, pause: float, log: str | None):
        self.inner, self.pause, self.log = inner, pause, log
        self.name, self.feature_dim, self.input_size = inner.name, inner.feature_dim, inner.input_size
        self.pooling, self.metadata = inner.pooling, inner.metadata

    def __call__(self, frames):
        time.sleep(self.pause)
        if self.log:
            with open(self.log, "a") as f:
                f.write(f"{len(frames)}\n")
        return self.inner(frames)


def make(dim: int = 64, pause: float = 0.01, log: str | None = None) -> Paced:
    return Paced(RandomPatchProjection(dim=dim), pause, log)
