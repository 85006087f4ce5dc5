"""Small synthetic environments for fast tests (real rendered envs are tested in test_envs.py), and the recording of
replay-buffer transitions that the buffer tests share."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class RandomImageEnv(gym.Env):
    """Random uint8 frames, reward = first action component, episodes of ``episode_length`` steps ending in a
    termination. ``channels_last`` switches the layout."""

    metadata = {"render_modes": []}

    def __init__(self, shape=(9, 32, 32), action_dim=2, episode_length=20, channels_last=False):
        if channels_last:
            shape = (shape[1], shape[2], shape[0])
        self.observation_space = spaces.Box(0, 255, shape, np.uint8)
        self.action_space = spaces.Box(-1, 1, (action_dim,), np.float32)
        self.episode_length = episode_length
        self._t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8), {}

    def step(self, action):
        self._t += 1
        obs = self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)
        return obs, float(action[0]), self._t >= self.episode_length, False, {}


class DictImageEnv(RandomImageEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (9, 32, 32), np.uint8),
                "state": spaces.Box(-1, 1, (3,), np.float32),
            }
        )

    def _obs(self):
        return {
            "pixels": self.np_random.integers(0, 256, (9, 32, 32), dtype=np.uint8),
            "state": self.np_random.uniform(-1, 1, 3).astype(np.float32),
        }

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        _, r, term, trunc, info = super().step(action)
        return self._obs(), r, term, trunc, info


def record_transitions(venv: Any, actions: Iterable[np.ndarray]) -> list[tuple]:
    """Step ``venv`` from a reset with each batch of ``actions``; the transitions as SB3's
    ``OffPolicyAlgorithm._store_transition`` hands them to ``add`` (the terminal stacks as next_obs)."""
    obs = venv.reset()
    transitions = []
    for action in actions:
        new_obs, reward, done, infos = venv.step(action)
        next_obs = new_obs.copy()
        for i in np.flatnonzero(done):
            next_obs[i] = infos[i]["terminal_observation"]
        transitions.append((obs, next_obs, action, reward, done, infos))
        obs = new_obs
    return transitions
