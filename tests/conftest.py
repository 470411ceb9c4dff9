import os

import numpy as np
import pytest
import torch

torch.set_num_threads(1)
# the suite runs its files in parallel (pytest-xdist): a run spawns worker processes only where a test asks for them
os.environ["TORCHCLF_WORKERS"] = "1"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
