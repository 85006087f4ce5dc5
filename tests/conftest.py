import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch as th


@pytest.fixture
def one_torch_thread():
    """One intra-op thread for the test: CPU reductions in a fixed order (bitwise comparisons, as in the subprocess
    runs), and no contention between torch threads on a busy 2-core machine (a 4096 x 1024 orthogonal init takes
    10x longer there)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
