import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "disable")
# The CI machine has 2 cores; one intra-op thread avoids oversubscription when pytest and torch compete.
torch.set_num_threads(1)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)
