"""Your own pixel env: a gymnasium env that returns images, trained with VSimbaSAC("CnnPolicy").

The env below draws a point and a target on an RGB image; the agent moves the point and is rewarded for closeness.
It only needs a ``Box(0, 255, (C, H, W), uint8)`` observation space (channel-last works too). The V-Simba pipeline
on top: frame stack 3 with reset-frame padding, the discount of the episode length, and the algorithm's own
return-variance reward scaling (``reward_scaling="auto"``, on because this env returns raw rewards).

    python examples/custom_pixel_env.py           # 20k agent steps, the paper's batch of 256 (a GPU is advised)
    python examples/custom_pixel_env.py --smoke   # seconds: tiny batch and run, to check that it works
"""

from __future__ import annotations

import argparse
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vsimba import VecPaddedFrameStack, VSimbaSAC, heuristic_discount


class ReachTarget(gym.Env):
    """Move a red point to a green target in the unit square; observations are ``(3, size, size)`` images."""

    def __init__(self, size: int = 84, max_steps: int = 100) -> None:
        self.size, self.max_steps = size, max_steps
        self.observation_space = spaces.Box(0, 255, (3, size, size), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.point, self.target = self.np_random.uniform(0.1, 0.9, (2, 2))
        self.steps = 0
        return self._image(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.point = np.clip(self.point + 0.05 * np.clip(action, -1, 1), 0.0, 1.0)
        self.steps += 1
        distance = float(np.linalg.norm(self.point - self.target))
        return self._image(), -distance, False, self.steps >= self.max_steps, {}

    def _image(self) -> np.ndarray:
        image = np.zeros((3, self.size, self.size), np.uint8)
        for channel, (x, y) in ((0, self.point), (1, self.target)):
            row, col = int(y * (self.size - 4)), int(x * (self.size - 4))
            image[channel, row : row + 4, col : col + 4] = 255
        return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    steps, size = (60, 32) if args.smoke else (20_000, 84)
    small = dict(batch_size=8, buffer_size=1_000, learning_starts=30) if args.smoke else {}

    venv = VecPaddedFrameStack(make_vec_env(ReachTarget, seed=0, env_kwargs={"size": size}), n_stack=3)
    gamma = heuristic_discount(100)  # clip(1 - 5 / episode length, 0.95, 0.995)
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, seed=0, verbose=1, **small)
    eval_env = VecPaddedFrameStack(make_vec_env(ReachTarget, seed=1000, env_kwargs={"size": size}), n_stack=3)
    episodes = 1 if args.smoke else 10
    before, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes)
    model.learn(steps)
    after, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes)
    print(f"replay buffer: {type(model.replay_buffer).__name__}; mean return {before:.1f} before, {after:.1f} after")
    model.save("reach_target_vsimba")


if __name__ == "__main__":
    main()
