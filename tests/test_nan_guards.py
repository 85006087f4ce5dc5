"""NaN / inf guards (docs/guide/checkpoints.md): a non-finite reward, action or parameter stops training with a
message naming it and the step, and the last good checkpoint stays exactly as it was written (and resumes)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecEnv
from test_checkpoints import NoisyFrames, make_env, make_model

from sb3_vsimba import VecPaddedFrameStack, VecReturnScaling, make_vsimba_env
from sb3_vsimba.checkpoints import TMP_PREFIX, ResumableCheckpointCallback, check_finite, find_checkpoints, resume

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
]


class RewardAt(gym.Wrapper):
    """Replaces the reward of the ``step``-th step (counted over episodes) by ``value``."""

    def __init__(self, env: gym.Env, step: int, value: float = np.nan) -> None:
        super().__init__(env)
        self.at, self.value, self.steps = step, value, 0

    def step(self, action: np.ndarray) -> tuple:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return obs, self.value if self.steps == self.at else reward, terminated, truncated, info


def nan_reward_env(step: int, reward_scaling: bool = True) -> VecEnv:
    venv = VecPaddedFrameStack(DummyVecEnv([lambda: Monitor(RewardAt(NoisyFrames(), step))]), 3)
    return VecReturnScaling(venv, gamma=0.9) if reward_scaling else venv


class RecordingCheckpoints(ResumableCheckpointCallback):
    """Records the bytes of every checkpoint as it is written."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.written: dict[str, dict[str, str]] = {}

    def save_checkpoint(self, block: bool = True) -> Path:
        path = super().save_checkpoint(block=True)  # complete, to digest
        self.written[path.name] = digest(path)
        return path


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


class SetNaN(BaseCallback):
    """Sets one critic weight to NaN at step ``step``."""

    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            with th.no_grad():
                next(self.model.critic.q_networks.parameters())[0, 0] = float("nan")
        return True


def assert_kept(callback: RecordingCheckpoints, folder: Path, newest: int) -> None:
    """The checkpoints on disk are complete, byte for byte as written, the newest at step ``newest``."""
    on_disk = find_checkpoints(folder)
    assert on_disk and on_disk[-1].num_timesteps == newest
    assert not list(folder.glob(f"{TMP_PREFIX}*"))
    for checkpoint in on_disk:
        assert digest(checkpoint.path) == callback.written[checkpoint.path.name]


def test_check_nan_names_a_nan_reward_or_action_before_the_scaler_sees_it():
    venv, _ = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", check_nan=True, env_kwargs={"image_size": 32})
    checker = venv.venv.venv  # VecReturnScaling -> VecPaddedFrameStack -> VecCheckNan -> DummyVecEnv
    assert isinstance(venv, VecReturnScaling) and isinstance(checker, VecCheckNan)
    assert not isinstance(make_vsimba_env("vsimba/dmc-cartpole-swingup-v0").venv.venv.venv, VecCheckNan)
    checker.venv.envs[0] = RewardAt(checker.venv.envs[0], step=3)
    venv.reset()
    for _ in range(2):
        venv.step(np.zeros((1, 1), np.float32))
    statistics = vars(venv.ret_rms).copy()
    with pytest.raises(ValueError, match="found nan in rewards"):
        venv.step(np.zeros((1, 1), np.float32))
    assert vars(venv.ret_rms) == statistics  # refused below the scaler
    with pytest.raises(ValueError, match="found nan in actions"):
        venv.step(np.full((1, 1), np.nan, np.float32))


def test_a_nan_reward_stops_the_run_at_the_scaler_and_the_checkpoints_are_kept(tmp_path):
    model = make_model(nan_reward_env(step=75))
    callback = RecordingCheckpoints(20, tmp_path, episode_end_wait=0)
    with pytest.raises(ValueError, match="got the reward nan from env 0: rewards must be finite"):
        model.learn(100, callback=callback)
    assert model.num_timesteps == 74  # the 75th env.step() raised, before SB3 counts it
    assert_kept(callback, tmp_path, newest=60)
    resumed = resume(tmp_path, make_env(), callback=RecordingCheckpoints(20, tmp_path, episode_end_wait=0))
    assert resumed.num_timesteps == 100
    check_finite(resumed)


def test_a_nan_reward_on_a_raw_env_stops_the_run_at_the_algorithms_scaler(tmp_path):
    # reward_scaling="auto" on an env without a scaler: VSimbaSAC's own scaler refuses it before it is stored.
    model = make_model(nan_reward_env(step=45, reward_scaling=False))
    callback = RecordingCheckpoints(20, tmp_path, episode_end_wait=0)
    with pytest.raises(ValueError, match="VSimbaSAC's reward scaling got the reward nan from env 0"):
        model.learn(100, callback=callback)
    assert model.num_timesteps == 45 and model.replay_buffer.pos == 44
    assert_kept(callback, tmp_path, newest=40)


def test_a_nan_reward_without_scaling_is_named_by_the_update(tmp_path):
    # Stored raw, the NaN reaches the critic's target as soon as a sample's n-step window holds it.
    model = make_model(nan_reward_env(step=45, reward_scaling=False), reward_scaling=False)
    callback = RecordingCheckpoints(20, tmp_path, episode_end_wait=0)
    with pytest.raises(
        FloatingPointError, match=r"Non-finite training values at update \d+ \(env step \d+\): .*critic_loss"
    ):
        model.learn(100, callback=callback)
    assert 45 <= model.num_timesteps < 60
    assert_kept(callback, tmp_path, newest=40)


def test_a_nan_reward_during_warm_up_is_refused_by_the_checkpoint(tmp_path):
    # No update yet (learning starts at 30): the checkpoint's own check names the stored reward.
    model = make_model(nan_reward_env(step=5, reward_scaling=False), reward_scaling=False)
    with pytest.raises(FloatingPointError, match=r"env step 20 .*replay_buffer.rewards \(slots \[4\]\)"):
        model.learn(30, callback=ResumableCheckpointCallback(20, tmp_path, episode_end_wait=0))
    assert not find_checkpoints(tmp_path) and not list(tmp_path.glob(f"{TMP_PREFIX}*"))


def test_a_nan_parameter_is_named_by_the_update_and_the_checkpoints_are_kept(tmp_path):
    model = make_model(make_env())
    callback = RecordingCheckpoints(20, tmp_path, episode_end_wait=0)
    with pytest.raises(FloatingPointError, match=r"\(env step 65\): .*non-finite parameters in: .*critic"):
        model.learn(100, callback=[callback, SetNaN(65)])
    assert_kept(callback, tmp_path, newest=60)


def test_a_nan_parameter_during_warm_up_is_named_by_the_checkpoint(tmp_path):
    model = make_model(make_env())
    name = next(name for name, _ in model.critic.q_networks.named_parameters())
    with pytest.raises(FloatingPointError, match=rf"env step 20 .*policy\.critic\.q_networks\.{name}"):
        model.learn(30, callback=[SetNaN(10), ResumableCheckpointCallback(20, tmp_path, episode_end_wait=0)])
    assert not find_checkpoints(tmp_path)
