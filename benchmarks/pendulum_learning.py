"""Learning check: ``VSimbaSAC("MlpPolicy", "Pendulum-v1")`` with no other argument, for 20k steps over several seeds.

Target (of reward scaling by default, ``reward_scaling="auto"``): a mean evaluation return of at least -200 at 20k
steps over 3 seeds (SB3's tuned SAC reaches about -157). Everything is the default: the paper's hyperparameters,
gamma 0.99 and the algorithm's own reward scaling (``reward_scaling="auto"``: the env is raw, so ``VSimbaSAC``
scales the rewards itself). ``--reward-scaling false`` runs the same agent without it, the failure this default
fixes. Evaluation: 10 deterministic episodes on a separate raw env; the returns are the Monitor's, in raw reward
units. Prints the curve per seed and writes it as CSV.

    python benchmarks/pendulum_learning.py --seeds 0 1 2 --out benchmarks/results/pendulum_learning.csv
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_vsimba import VSimbaSAC


def run(seed: int, timesteps: int, eval_freq: int, reward_scaling: bool | str) -> list[tuple[int, float]]:
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=seed + 1000)
    # EvalCallback keeps its evaluations (evaluations_results) only when it has a log_path.
    log_path = tempfile.mkdtemp(prefix="pendulum_eval_")
    callback = EvalCallback(
        eval_env, n_eval_episodes=10, eval_freq=eval_freq, deterministic=True, log_path=log_path, verbose=1
    )
    model = VSimbaSAC("MlpPolicy", "Pendulum-v1", seed=seed, reward_scaling=reward_scaling)
    start = time.time()
    model.learn(timesteps, callback=callback)
    curve = list(zip(callback.evaluations_timesteps, np.mean(callback.evaluations_results, axis=1), strict=True))
    clip = model.logger.name_to_value.get("train/target_clip_fraction", float("nan"))
    print(
        f"seed {seed}: {time.time() - start:.0f} s, last train/target_clip_fraction {clip:.3f}; "
        + ", ".join(f"{t}: {r:.0f}" for t, r in curve),
        flush=True,
    )
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--eval-freq", type=int, default=2_000)
    parser.add_argument("--reward-scaling", choices=["auto", "true", "false"], default="auto")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="CSV file for the curves")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    scaling = {"auto": "auto", "true": True, "false": False}[args.reward_scaling]
    curves = {seed: run(seed, args.timesteps, args.eval_freq, scaling) for seed in args.seeds}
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
