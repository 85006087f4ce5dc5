"""Learning check: VSimbaSAC("MlpPolicy") on Pendulum-v1 for 20k steps over several seeds.

Target (issue "VSimbaSAC"): a mean evaluation return of at least -200 within 20k steps (SB3's tuned SAC reaches
about -157). Paper defaults throughout, reward scaling included; the discount is the TD-MPC2 heuristic for
200-step episodes (0.975). Prints the learning curve per seed and writes it as CSV.

    python benchmarks/pendulum_learning.py --seeds 0 1 2 --out benchmarks/results/pendulum_learning.csv
"""

from __future__ import annotations

import argparse
import csv
import time

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_vsimba import VSimbaSAC, heuristic_discount
from sb3_vsimba.vec_env import VecReturnScaling


def run(seed: int, timesteps: int, eval_freq: int, log_dir: str | None) -> list[tuple[int, float]]:
    gamma = heuristic_discount(200)
    env = VecReturnScaling(make_vec_env("Pendulum-v1", n_envs=1, seed=seed), gamma=gamma)
    # EvalCallback syncs the scaler's statistics into the eval env, so it carries a frozen one; the returns it
    # reports come from the Monitor below it, in raw reward units.
    eval_env = VecReturnScaling(make_vec_env("Pendulum-v1", n_envs=1, seed=seed + 1000), training=False, gamma=gamma)
    log_path = None if log_dir is None else f"{log_dir}/seed{seed}"
    callback = EvalCallback(
        eval_env, n_eval_episodes=10, eval_freq=eval_freq, deterministic=True, log_path=log_path, verbose=1
    )
    model = VSimbaSAC("MlpPolicy", env, gamma=gamma, seed=seed, verbose=0)
    start = time.time()
    model.learn(timesteps, callback=callback)
    curve = list(zip(callback.evaluations_timesteps, np.mean(callback.evaluations_results, axis=1), strict=True))
    print(f"seed {seed}: {time.time() - start:.0f} s; " + ", ".join(f"{t}: {r:.0f}" for t, r in curve), flush=True)
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--eval-freq", type=int, default=2_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="CSV file for the curves")
    parser.add_argument("--log-dir", default=None, help="EvalCallback log folder (evaluations.npz per seed)")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    curves = {seed: run(seed, args.timesteps, args.eval_freq, args.log_dir) for seed in args.seeds}
    steps = [t for t, _ in curves[args.seeds[0]]]
    mean_curve = np.mean([[r for _, r in c] for c in curves.values()], axis=0)
    print("mean over seeds: " + ", ".join(f"{t}: {r:.0f}" for t, r in zip(steps, mean_curve, strict=True)))
    print(f"final mean return {mean_curve[-1]:.1f} (target >= -200); best {mean_curve.max():.1f}")
    if args.out:
        with open(args.out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["seed", "timesteps", "mean_eval_return"])
            for seed, curve in curves.items():
                writer.writerows([seed, t, f"{r:.2f}"] for t, r in curve)


if __name__ == "__main__":
    main()
