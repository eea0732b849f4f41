import os

import pytest
import torch

# Two cores shared by the whole suite: one intra-op thread per test process keeps
# timings stable and avoids oversubscription when a test starts worker processes.
torch.set_num_threads(int(os.environ.get("MOENERF_TEST_THREADS", "1")))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
