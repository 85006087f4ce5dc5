"""Learning check for the default reward scaling on pixels: an env built outside ``make_vsimba_env``.

Three runs of ``VSimbaSAC("CnnPolicy", venv)`` on DMC cartpole-balance at the same small budget, one seed each:

- ``make_vsimba_env``: the package's pipeline (``VecReturnScaling`` outermost, so the algorithm adds no scaling);
- ``shimmy``: a pipeline an SB3 user writes: shimmy's ``dm_control/cartpole-balance-v0`` rendered by
  ``VecPixelObservation``, SB3's ``VecFrameStack`` (zero padding), no reward wrapper; the same action repeat 2
  (``sb3_vsimba.envs.wrappers.ActionRepeat``), so both see the same task. Its discounted returns reach about 100 at
  gamma 0.99, far beyond the critic's support of [-5, 5]: ``VSimbaSAC``'s default ``reward_scaling="auto"`` scales
  them;
- ``shimmy, reward_scaling=False``: the same, without it (the failure the default fixes).

Evaluation: deterministic episodes on separate raw envs of each pipeline, in the task's reward units (return of a
500-agent-step episode, at most 1000). Prints a table of the curves and writes them as CSV.

    python benchmarks/pixel_reward_scaling.py --out benchmarks/results/pixel_reward_scaling.csv
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

from sb3_vsimba import VecPixelObservation, VSimbaSAC, make_vsimba_env
from sb3_vsimba.envs.wrappers import ActionRepeat, TerminalFrame

SHIMMY_ID = "dm_control/cartpole-balance-v0"


def shimmy_env(seed: int) -> VecEnv:
    import shimmy  # noqa: F401  (registers the dm_control/... ids)

    def wrap(env):
        return TerminalFrame(ActionRepeat(env, 2))

    venv = make_vec_env(
        SHIMMY_ID,
        n_envs=1,
        seed=seed,
        wrapper_class=wrap,
        env_kwargs={"render_mode": "rgb_array", "render_kwargs": {"width": 84, "height": 84, "camera_id": 0}},
    )
    return VecFrameStack(VecPixelObservation(venv), 3, channels_order="first")


def run(
    name: str, train_env: VecEnv, eval_env: VecEnv, gamma: float, args: argparse.Namespace, **kwargs
) -> list[tuple[int, float]]:
    model = VSimbaSAC(
        "CnnPolicy",
        train_env,
        gamma=gamma,
        batch_size=args.batch_size,
        buffer_size=args.steps,
        learning_starts=args.learning_starts,
        seed=args.seed,
        **kwargs,
    )
    curve, start = [], time.time()
    for _ in range(args.steps // args.eval_every):
        model.learn(args.eval_every, reset_num_timesteps=False)
        returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
        curve.append((model.num_timesteps, float(returns)))
        clip = model.logger.name_to_value.get("train/target_clip_fraction", float("nan"))
        print(
            f"{name}: {model.num_timesteps} agent steps, eval return {returns:.1f}, "
            f"target_clip_fraction {clip:.3f} ({time.time() - start:.0f} s)",
            flush=True,
        )
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1_500, help="agent steps per run")
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None, help="CSV file for the curves")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    vsimba_id = "vsimba/dmc-cartpole-balance-v0"
    arms: dict[str, Callable[[], list[tuple[int, float]]]] = {}

    def vsimba_arm() -> list[tuple[int, float]]:
        venv, gamma = make_vsimba_env(vsimba_id, seed=args.seed)
        eval_env, _ = make_vsimba_env(vsimba_id, seed=args.seed + 1000, reward_scaling=False)
        return run("make_vsimba_env", venv, eval_env, gamma, args)

    arms["make_vsimba_env"] = vsimba_arm
    for scaling in ("auto", False):
        name = "shimmy" if scaling == "auto" else "shimmy, reward_scaling=False"
        arms[name] = lambda scaling=scaling, name=name: run(
            name, shimmy_env(args.seed), shimmy_env(args.seed + 1000), 0.99, args, reward_scaling=scaling
        )
    curves = {name: arm() for name, arm in arms.items()}

    steps = [t for t, _ in next(iter(curves.values()))]
    print("\n| pipeline | " + " | ".join(f"{t} agent steps" for t in steps) + " |")
    print("|---|" + "---|" * len(steps))
    for name, curve in curves.items():
        print(f"| {name} | " + " | ".join(f"{r:.1f}" for _, r in curve) + " |")
    if args.out:
        with open(args.out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["pipeline", "agent_steps", "env_steps", "mean_eval_return"])
            for name, curve in curves.items():
                writer.writerows([name, t, 2 * t, f"{r:.2f}"] for t, r in curve)
    print(f"final returns: {', '.join(f'{n} {np.round(c[-1][1], 1)}' for n, c in curves.items())}")


if __name__ == "__main__":
    main()
