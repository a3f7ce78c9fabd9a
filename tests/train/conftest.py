import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
torch.set_num_threads(2)

from fnav_train import FutureNavModel  # noqa: E402
from fnav_train.model.tiny import synthetic_batch, tiny_futurenav_config, tiny_qwen3vl_config  # noqa: E402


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
