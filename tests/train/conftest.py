import ctypes
import gc
import os
import sys

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
torch.set_num_threads(2)

from fnav_train import FutureNavModel  # noqa: E402
from fnav_train.model.tiny import tiny_futurenav_config, tiny_qwen3vl_config  # noqa: E402
from tiny_batches import synthetic_batch  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def memory_back_to_the_system():
    """After each module, the memory its fixtures freed goes back to the system: glibc keeps freed
    heap pages of a real-width model (~14 GiB) in the process, and a parity test's released side,
    a separate process of ~15 GiB, does not fit beside them on a 24 GiB machine."""
    yield
    gc.collect()
    if sys.platform.startswith("linux"):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory):
    """36 samples with a 64-d ``targets`` cache: what the fault tests (signals, a lost rank, a full
    disk) train smoke-cpu.yaml on."""
    from fnav_helpers import build_with_targets

    return build_with_targets(tmp_path_factory.mktemp("smoke-data"), n_videos=3, seed=7, episode_len=(4, 11))


@pytest.fixture(scope="session")
def qwen_config():
    return tiny_qwen3vl_config()


@pytest.fixture
def make_model(qwen_config):
    def build(**overrides):
        torch.manual_seed(0)
        return FutureNavModel.from_qwen_config(qwen_config, tiny_futurenav_config(**overrides))

    return build


@pytest.fixture
def batch(qwen_config):
    return synthetic_batch(qwen_config)
