"""Reward scaling on short episodes ended by a time limit: ``train/target_clip_fraction`` (the TD targets' mass on the
support's edge atoms) with the return restarted at every episode end (the paper's, ``VecReturnScaling``'s default)
beside the return carried through time limits (the algorithm's scaler on an env that is not one of the paper's).

- ``pendulum``: ``Pendulum-v1`` cut to 40-step episodes, ``VSimbaSAC("MlpPolicy")`` with batch 64 and 500 random
  steps, gamma 0.99;
- ``steady``: the env of ``tests/test_reward_scaling.py`` (rewards about 1 per step, 40-step episodes), small heads,
  lr 1e-3, batch 32, 200 random steps.

Prints the clip fraction averaged per 500 updates, and the final reward scale.

    OMP_NUM_THREADS=1 python benchmarks/short_episode_scaling.py --env pendulum --steps 3000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba import VecReturnScaling, VSimbaSAC

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def run(env_name: str, restart: bool, steps: int) -> tuple[list[float], float]:
    if env_name == "pendulum":
        venv = make_vec_env("Pendulum-v1", n_envs=1, seed=0, env_kwargs=dict(max_episode_steps=40))
        kwargs = dict(batch_size=64, learning_starts=500)
    else:
        from test_reward_scaling import ShortTimeLimitedEpisodes

        venv = DummyVecEnv([lambda: Monitor(ShortTimeLimitedEpisodes())])
        venv.seed(0)
        kwargs = dict(
            batch_size=32,
            learning_starts=200,
            learning_rate=1e-3,
            policy_kwargs=dict(critic_hidden_dim=64, critic_num_blocks=1, actor_hidden_dim=32, action_embed_dim=16),
        )
    if restart:
        venv = VecReturnScaling(venv, gamma=0.99)
    model = VSimbaSAC("MlpPolicy", venv, gamma=0.99, buffer_size=10_000, seed=0, **kwargs)
    fractions: list[float] = []
    watch = model.guards.clipping.observe
    model.guards.clipping.observe = lambda fraction, n: (fractions.append(fraction), watch(fraction, n))
    model.learn(steps)
    scaler = model.reward_scaler if model.reward_scaler is not None else model.get_vec_normalize_env()
    return fractions, scaler.reward_scale


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=("pendulum", "steady"), default="pendulum")
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    th.set_num_threads(1)
    for restart in (True, False):
        fractions, scale = run(args.env, restart, args.steps)
        per_500 = [f"{100 * np.mean(fractions[i : i + 500]):.1f}%" for i in range(0, len(fractions), 500)]
        name = "restart at every episode end" if restart else "carried through time limits"
        print(f"{args.env}, {name}: clip fraction per 500 updates {', '.join(per_500)}; scale {scale:.4g}")


if __name__ == "__main__":
    main()
