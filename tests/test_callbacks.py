"""VSimbaEvalCallback against scripted episodes whose returns and successes are known in advance."""

import csv

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba.callbacks import VSimbaEvalCallback
from sb3_vsimba.envs.wrappers import ActionRepeat
from sb3_vsimba.vec_env import VecReturnScaling

EPISODE_LENGTH = 6
REWARD = 2.0


class ScriptedEnv(gym.Env):
    """Episodes of 6 steps with reward 2. Every ``success_every``-th episode (the first included) reports
    ``info["success"]`` at step 2 only; the last step never succeeds, so only "success at any step" sees it."""

    def __init__(self, success_every: int = 2) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.success_every = success_every
        self.episode = -1
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        success = self.episode % self.success_every == 0 and self.t == 2
        return np.zeros(2, np.float32), REWARD, False, self.t >= EPISODE_LENGTH, {"success": success}


def make_env(action_repeat: int = 1, success_every: int = 2):
    def factory():
        env = ScriptedEnv(success_every)
        return ActionRepeat(env, action_repeat) if action_repeat > 1 else env

    return make_vec_env(factory, n_envs=1, seed=0)


def tiny_sac(env) -> SAC:
    # No gradient step during these tests: only evaluation is exercised.
    return SAC("MlpPolicy", env, learning_starts=10_000, buffer_size=100, policy_kwargs=dict(net_arch=[8]), seed=0)


def test_success_at_any_step_env_steps_and_logs(tmp_path):
    callback = VSimbaEvalCallback(make_env(action_repeat=3), eval_freq=2, log_path=str(tmp_path), verbose=0)
    assert callback.n_eval_episodes == 10 and callback.deterministic and callback.action_repeat == 3
    tiny_sac(make_env(action_repeat=3)).learn(4, callback=callback)

    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [2, 4])
        np.testing.assert_array_equal(data["env_steps"], [6, 12])  # agent steps x action repeat
        # Every episode lasts 6 env steps = 2 agent steps of 3, rewards summed over the repeat.
        np.testing.assert_array_equal(data["results"], np.full((2, 10), EPISODE_LENGTH * REWARD))
        np.testing.assert_array_equal(data["ep_lengths"], np.full((2, 10), 2))
        # Even-numbered episodes of the eval env succeed at their second step. Each evaluation resets the env
        # (episode 0, then 11: the reset after the 10th episode started episode 10).
        np.testing.assert_array_equal(data["successes"], [[True, False] * 5, [False, True] * 5])

    with open(tmp_path / "evaluations.csv") as file:
        rows = list(csv.DictReader(file))
    assert [row["env_steps"] for row in rows] == ["6", "12"]
    assert [float(row["mean_return"]) for row in rows] == [12.0, 12.0]
    assert [float(row["success_rate"]) for row in rows] == [0.5, 0.5]
    assert rows[0]["episodes"] == "10" and float(rows[0]["std_return"]) == 0.0


def test_sb3_eval_callback_misses_these_successes(tmp_path):
    # The reference: SB3's EvalCallback reads is_success at the last step, which these envs never set.
    callback = EvalCallback(make_env(), eval_freq=2, log_path=str(tmp_path), n_eval_episodes=4, verbose=0)
    tiny_sac(make_env()).learn(2, callback=callback)
    assert callback._is_success_buffer == [] and callback.last_mean_reward == EPISODE_LENGTH * REWARD


def test_last_step_is_success_is_kept(tmp_path):
    # An env that reports SB3's is_success (as the V-Simba suites do) is counted as SB3 counts it.
    class LastStepSuccess(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, _ = self.env.step(action)
            return obs, reward, terminated, truncated, {"is_success": truncated and self.env.unwrapped.episode == 1}

    eval_env = make_vec_env(lambda: LastStepSuccess(ScriptedEnv(success_every=10**9)), n_envs=1, seed=0)
    callback = VSimbaEvalCallback(eval_env, n_eval_episodes=3, eval_freq=1, log_path=str(tmp_path), verbose=0)
    tiny_sac(make_env()).learn(1, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["successes"], [[False, True, False]])


def test_no_success_metric_no_success_column(tmp_path):
    class NoSuccess(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, _ = self.env.step(action)
            return obs, reward, terminated, truncated, {}

    eval_env = make_vec_env(lambda: NoSuccess(ScriptedEnv()), n_envs=1, seed=0)
    callback = VSimbaEvalCallback(eval_env, n_eval_episodes=2, eval_freq=1, log_path=str(tmp_path), verbose=0)
    assert callback.action_repeat == 1
    tiny_sac(make_env()).learn(1, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        assert "successes" not in data
    with open(tmp_path / "evaluations.csv") as file:
        assert next(csv.DictReader(file))["success_rate"] == ""


def test_eval_env_must_mirror_reward_scaling():
    train_env = VecReturnScaling(make_env(), gamma=0.9)
    callback = VSimbaEvalCallback(make_env(), n_eval_episodes=1, eval_freq=1, verbose=0)
    with pytest.raises(ValueError, match="make_vsimba_env"):
        tiny_sac(train_env).learn(1, callback=callback)


def test_eval_env_scaling_is_frozen_synced_and_returns_raw(tmp_path):
    train_env = VecReturnScaling(make_env(), gamma=0.9)
    eval_env = VecReturnScaling(make_env(), gamma=0.9)  # left training=True on purpose
    callback = VSimbaEvalCallback(eval_env, n_eval_episodes=4, eval_freq=5, log_path=str(tmp_path), verbose=0)
    tiny_sac(train_env).learn(5, callback=callback)
    assert not eval_env.training and not eval_env.norm_reward
    # The statistics come from the training env (5 rewards), and the evaluation episodes did not add to them.
    assert eval_env.ret_rms.count == train_env.ret_rms.count == pytest.approx(5 + 1e-4)
    assert eval_env.ret_rms.var == train_env.ret_rms.var and eval_env.ret_rms.abs_max == train_env.ret_rms.abs_max
    assert train_env.reward_scale != 1.0  # so scaled rewards would not sum to the raw return
    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["results"], np.full((1, 4), EPISODE_LENGTH * REWARD))


@pytest.mark.parametrize("kwargs", [dict(n_eval_episodes=0), dict(action_repeat=0), dict(action_repeat=2.0)])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError, match="must be a positive int"):
        VSimbaEvalCallback(DummyVecEnv([ScriptedEnv]), **kwargs)
