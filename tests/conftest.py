"""Shared fixtures for the fnav-data tests; helpers are in fnav_helpers.py.

Inputs are generated with :mod:`fnav_data.synthetic` in the real layouts, with tiny frames (32x24
JPEGs) so the whole suite runs in seconds. The session-scoped ``sample`` fixture holds one
dataset built from all three source kinds, for tests that only read it.
"""

from __future__ import annotations

import pytest

import fnav_data
from fnav_data import synthetic
from fnav_helpers import SIZE, Sample, build, make_inputs
from strict_skips import pytest_make_collect_report, pytest_runtest_makereport  # noqa: F401 (hooks)
from browser import browser  # noqa: F401 (the fixture of the page tests)


@pytest.fixture(scope="session")
def sample(tmp_path_factory) -> Sample:
    root = tmp_path_factory.mktemp("sample")
    # Episodes long enough that some steps exceed the 8-frame history.
    v, s, c, specs = make_inputs(root / "inputs", episode_len=(6, 16))
    out, manifest = build(root, *specs, workers=2)
    return Sample(root, out, manifest, v, s, c, specs)


@pytest.fixture(scope="session")
def sample_ds(sample):
    return fnav_data.open_dataset(sample.out)


@pytest.fixture
def tiny_vlnce(tmp_path):
    """A fresh 3-episode R2R-CE split with steps-layout frames."""
    return synthetic.write_vlnce(tmp_path / "r2r", n_episodes=3, size=SIZE, seed=3, episode_len=(4, 8))


@pytest.fixture
def tiny_streamvln(tmp_path):
    return synthetic.write_streamvln(tmp_path / "svln", n_videos=2, instructions_per_video=2, size=SIZE, seed=4,
                                     episode_len=(4, 8))


@pytest.fixture
def tiny_chat(tmp_path):
    return synthetic.write_chat(tmp_path / "chat", n_episodes=2, size=SIZE, seed=5, episode_len=(4, 8))


