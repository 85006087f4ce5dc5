"""``Dict`` observations with hindsight experience replay: FetchReach with SB3's HerReplayBuffer.

``"MultiInputPolicy"`` reads a ``Dict`` observation: a V-Simba encoder per image key, and the vector keys
(here ``observation``, ``achieved_goal``, ``desired_goal``) normalised as ``MlpPolicy`` does. SB3 has no n-step
buffer for ``Dict`` observations, so the returns are 1-step (``n_steps=1``). FetchReach (gymnasium-robotics, the
``[adroit]`` extra) gives a reward of -1 until the gripper reaches the goal, which HER relabels with goals that
were reached. Its rewards lie in [-1, 0], so no reward scaling is needed (``reward_scaling=False``).

    python examples/her_goal_env.py           # 20k agent steps: reaches the goal in most episodes
    python examples/her_goal_env.py --smoke   # seconds: two episodes of training
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import gymnasium_robotics
import numpy as np
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv

from sb3_vsimba import VSimbaSAC, heuristic_discount

gym.register_envs(gymnasium_robotics)


def success_rate(model: VSimbaSAC, env: VecEnv, n_episodes: int) -> float:
    """The share of deterministic episodes that end at the goal (``info["is_success"]`` of the last step)."""
    successes: list[float] = []
    obs = env.reset()
    while len(successes) < n_episodes:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, dones, infos = env.step(action)
        successes += [float(info["is_success"]) for done, info in zip(dones, infos, strict=True) if done]
    return float(np.mean(successes))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    steps = 120 if args.smoke else 20_000
    small = dict(batch_size=16, learning_starts=100) if args.smoke else dict(learning_starts=1_000)

    env = make_vec_env("FetchReach-v4", seed=0)
    model = VSimbaSAC(
        "MultiInputPolicy",
        env,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        n_steps=1,
        gamma=heuristic_discount(50),  # 50-step episodes: 0.95
        reward_scaling=False,
        buffer_size=100_000,
        seed=0,
        **small,
    )
    model.learn(steps)
    eval_env = make_vec_env("FetchReach-v4", seed=1000)
    rate = success_rate(model, eval_env, n_episodes=2 if args.smoke else 20)
    print(f"FetchReach-v4 after {steps} steps: success rate {rate:.2f}")
    env.close()
    eval_env.close()


if __name__ == "__main__":
    main()
