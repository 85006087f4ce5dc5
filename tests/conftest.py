import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch as th
from hypothesis.configuration import set_hypothesis_home_dir

#: The folder SB3 logs to when a logger is configured without one (``stable_baselines3.common.logger.configure``);
#: without it, each ``learn()`` leaves a ``SB3-<date>`` folder in the system temp folder.
SB3_LOGDIR = "SB3_LOGDIR"


@pytest.fixture(autouse=True, scope="session")
def outputs_under_pytest_tmp(tmp_path_factory):
    """Default output folders under pytest's temporary folder, for every test, fixture and process they start:
    SB3's log folder when none is configured, and hypothesis' storage (``.hypothesis/`` in the working directory).
    Session-scoped so that module-scoped fixtures that train are covered too."""
    sb3_logdir = tmp_path_factory.mktemp("sb3_default_logdir")
    set_hypothesis_home_dir(tmp_path_factory.mktemp("hypothesis"))
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(SB3_LOGDIR, str(sb3_logdir))
        yield
    set_hypothesis_home_dir(None)


@pytest.fixture
def one_torch_thread():
    """One intra-op thread for the test: CPU reductions in a fixed order (bitwise comparisons, as in the subprocess
    runs), and no contention between torch threads on a busy 2-core machine (a 4096 x 1024 orthogonal init takes
    10x longer there)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
