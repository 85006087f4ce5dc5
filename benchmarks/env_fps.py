"""
Environment steps per second of the pixel tasks, per suite (docs/recipe.md, Environments).

Each configuration is the training stack of ``make_vsimba_env`` (84x84 frames, action repeat 2, frame stack 3,
reward scaling), stepped with uniform random actions after a warm-up: one env in this process (``DummyVecEnv``)
and two ``SubprocVecEnv`` workers, with shadows on (the default images) and off. Throughput counts every env:
agent steps/s, and simulator steps/s = action repeat x agent steps/s. The machine's load average is printed,
since on a shared CPU it moves the figures more than anything measured here.

    python benchmarks/env_fps.py [--env-ids vsimba/dmc-cartpole-swingup-v0 ...] [--steps 100] [--csv out.csv]
"""

import argparse
import csv
import os
import time

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_vsimba.env_util import make_vsimba_env

DEFAULT_ENV_IDS = (
    "vsimba/dmc-cartpole-swingup-v0",
    "vsimba/dmc-quadruped-run-v0",
    "vsimba/dmc-humanoid-run-v0",
    "vsimba/dmc-dog-run-v0",
    "vsimba/metaworld-hammer-sparse-v0",
    "vsimba/adroit-door-sparse-v0",
)
VEC_ENVS = (("DummyVecEnv", DummyVecEnv, 1), ("SubprocVecEnv", SubprocVecEnv, 2))
ACTION_REPEAT = 2


def agent_steps_per_second(
    env_id: str, vec_env_cls: type, n_envs: int, shadows: bool, steps: int, warmup: int
) -> float:
    """Agent steps per second summed over the envs, after ``warmup`` untimed steps."""
    venv, _ = make_vsimba_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls, env_kwargs={"shadows": shadows})
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(warmup + steps, n_envs, *venv.action_space.shape)).astype(np.float32)
    venv.reset()
    for action in actions[:warmup]:
        venv.step(action)
    start = time.perf_counter()
    for action in actions[warmup:]:
        venv.step(action)
    elapsed = time.perf_counter() - start
    venv.close()
    return steps * n_envs / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-ids", nargs="+", default=list(DEFAULT_ENV_IDS))
    parser.add_argument("--steps", type=int, default=100, help="timed agent steps per configuration")
    parser.add_argument("--warmup", type=int, default=10, help="untimed agent steps first")
    parser.add_argument("--csv", default=None, help="also write the rows to this CSV file")
    args = parser.parse_args()

    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, {os.cpu_count()} CPUs, load average {os.getloadavg()}")
    print("| task | VecEnv | envs | shadows | agent steps/s | sim steps/s | ms per agent step per env |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for env_id in args.env_ids:
        for name, vec_env_cls, n_envs in VEC_ENVS:
            for shadows in (True, False):
                rate = agent_steps_per_second(env_id, vec_env_cls, n_envs, shadows, args.steps, args.warmup)
                row = {
                    "task": env_id,
                    "vec_env": name,
                    "n_envs": n_envs,
                    "shadows": shadows,
                    "agent_steps_per_s": round(rate, 1),
                    "sim_steps_per_s": round(ACTION_REPEAT * rate, 1),
                    "ms_per_agent_step_per_env": round(1000 * n_envs / rate, 1),
                }
                rows.append(row)
                print("| " + " | ".join(str(value) for value in row.values()) + " |", flush=True)
    print(f"load average after: {os.getloadavg()}")
    if args.csv:
        with open(args.csv, "w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)


if __name__ == "__main__":
    main()
