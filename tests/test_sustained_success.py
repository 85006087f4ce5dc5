"""Adroit's two success rates (docs/recipe.md): success at any step, and DrM / VRL3's sustained criterion (the
goal held on more than N env steps of the episode), from the wrappers through the evaluation files to the table."""

import csv

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba.callbacks import VSimbaEvalCallback
from sb3_vsimba.envs.adroit import SUSTAINED_SUCCESS_STEPS
from sb3_vsimba.envs.wrappers import ActionRepeat, EpisodeSuccess
from sb3_vsimba.plots import SUCCESS_CRITERIA, BenchmarkReport, read_run

THRESHOLD = 3
#: Goal achieved at each env step of an episode of 10 env steps: 4 steps (sustained), then 1 step (not).
PATTERNS = ([0, 1, 1, 0, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 1, 0, 0])


class GoalEnv(gym.Env):
    """Episodes of 10 env steps whose ``info["success"]`` follows :data:`PATTERNS`, alternating."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode, self.t = -1, 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        success = bool(PATTERNS[self.episode % 2][self.t])
        self.t += 1
        return np.zeros(2, np.float32), 0.0, False, self.t >= 10, {"success": success}


def make_env(repeat: int = 2) -> gym.Env:
    return EpisodeSuccess(ActionRepeat(GoalEnv(), repeat), sustained_steps=THRESHOLD)


@pytest.mark.parametrize("repeat", [1, 2, 3])
def test_sustained_success_counts_env_steps_through_the_action_repeat(repeat):
    env = make_env(repeat)
    for pattern in PATTERNS:
        _, info = env.reset()
        assert info["is_success"] is False and info["is_sustained_success"] is False
        done, env_steps = False, 0
        while not done:
            _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
            done = terminated or truncated
            env_steps = min(env_steps + repeat, len(pattern))
            # Brute force over the env steps done so far.
            assert info["is_success"] == any(pattern[:env_steps])
            assert info["is_sustained_success"] == (sum(pattern[:env_steps]) > THRESHOLD)
    assert SUSTAINED_SUCCESS_STEPS == {"door": 25, "hammer": 25, "pen": 20}


def test_evaluation_records_both_rates_and_the_table_names_its_criterion(tmp_path):
    callback = VSimbaEvalCallback(
        DummyVecEnv([make_env]), n_eval_episodes=4, eval_freq=2, log_path=str(tmp_path), verbose=0, warn=False
    )
    model = SAC(
        "MlpPolicy", DummyVecEnv([make_env]), learning_starts=100, buffer_size=50, policy_kwargs={"net_arch": [8]}
    )
    model.learn(2, callback=callback)
    with np.load(tmp_path / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["successes"], [[True] * 4])
        np.testing.assert_array_equal(data["sustained_successes"], [[True, False, True, False]])
    with open(tmp_path / "evaluations.csv") as file:
        (row,) = csv.DictReader(file)
    assert float(row["success_rate"]) == 1.0 and float(row["sustained_success_rate"]) == 0.5

    any_step = read_run(tmp_path / "evaluations.npz")
    sustained = read_run(tmp_path / "evaluations.npz", success="sustained")
    assert any_step.scores.tolist() == [1.0] and not any_step.sustained
    assert sustained.scores.tolist() == [0.5] and sustained.sustained and sustained.metric == "success rate"
    assert f"Success rate: {SUCCESS_CRITERIA['any']}." in BenchmarkReport([any_step], reps=10).markdown()
    assert SUCCESS_CRITERIA["sustained"] in BenchmarkReport([sustained], reps=10, progress=False).markdown()
    with pytest.raises(ValueError, match="success must be one of any, sustained"):
        read_run(tmp_path / "evaluations.npz", success="last")


def test_adroit_pen_episode_length_option():
    """Pen episodes of 100 simulator steps (the DrM / VRL3 ``pen-v0``) instead of gymnasium-robotics' 200."""
    env = gym.make("vsimba/adroit-pen-sparse-v0", image_size=16, action_repeat=10, episode_length=100)
    env.reset(seed=0)
    for step in range(1, 11):
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert not terminated and truncated is (step == 10)
        assert isinstance(info["is_sustained_success"], bool)
    env.close()
    with pytest.raises(ValueError, match="episode_length must be a positive int"):
        gym.make("vsimba/adroit-pen-sparse-v0", image_size=16, episode_length=0)
