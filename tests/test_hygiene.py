"""Tests write only under pytest's temporary folder (``outputs_under_pytest_tmp`` in conftest.py): SB3's default log
folder (``tempfile.gettempdir()/SB3-<date>`` otherwise, one per ``learn()``), also in processes the tests start, and
hypothesis' storage (``.hypothesis/`` in the working directory otherwise)."""

import subprocess
import sys
import tempfile
from pathlib import Path

from hypothesis.configuration import storage_directory
from stable_baselines3 import SAC


def tiny_sac() -> SAC:
    return SAC(
        "MlpPolicy", "Pendulum-v1", buffer_size=64, learning_starts=8, batch_size=8, policy_kwargs={"net_arch": [8]},
        verbose=1, seed=0,
    )  # fmt: skip


def test_no_sb3_folder_in_the_system_temp_folder(tmp_path_factory, tmp_path, monkeypatch):
    pytest_tmp = tmp_path_factory.getbasetemp()
    model = tiny_sac()
    model.learn(16)
    # The one folder SB3's `configure` creates is the logger's. (Comparing listings of the system temp folder before
    # and after would also see other processes' folders on a shared machine.)
    assert Path(model.logger.get_dir()).is_relative_to(pytest_tmp)
    # A process that a test starts (the CLI tests' `sb3-vsimba train`) inherits the folder.
    code = "from stable_baselines3.common.logger import configure; print(configure().get_dir())"
    output = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert Path(output.stdout.splitlines()[-1]).is_relative_to(pytest_tmp)  # after configure's "Logging to ..."

    # Without the fixture's SB3_LOGDIR, the same learn() leaves a SB3-* folder in the temp folder (here a stand-in
    # for the system's): the checks above look at what SB3 would otherwise write.
    monkeypatch.delenv("SB3_LOGDIR")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model.learn(8)
    (created,) = tmp_path.glob("SB3-*")
    assert Path(model.logger.get_dir()) == created


def test_hypothesis_storage_is_under_pytest_tmp(tmp_path_factory):
    home = storage_directory(intent_to_write=False).path
    assert home.is_relative_to(tmp_path_factory.getbasetemp()) and not home.is_relative_to(Path.cwd())
