"""A small end-to-end demo: train VSimbaSAC on a rendered DMC task for a few minutes on a CPU, evaluate and save it.

    python -m sb3_vsimba.demo                      # cartpole-balance, 2,000 env steps, batch 64
    python -m sb3_vsimba.demo --steps 100000 --batch-size 256 --learning-starts 5000   # a real run (GPU advised)

The defaults are shrunk (batch, buffer, warm-up) so that the demo finishes in minutes on a laptop CPU; everything
else is the paper's recipe (encoder, categorical critic, reward scaling, frame stack 3, action repeat 2).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vsimba.env_util import make_vsimba_env
from sb3_vsimba.vsimba_sac import VSimbaSAC


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="vsimba/dmc-cartpole-balance-v0", help="a vsimba/... task id")
    parser.add_argument("--steps", type=int, default=1_000, help="agent steps (env steps = 2x, action repeat)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--buffer-size", type=int, default=10_000)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="logs/demo", help="folder for the model and tensorboard logs")
    args = parser.parse_args(argv)

    venv, gamma = make_vsimba_env(args.env, seed=args.seed)
    print(f"{args.env}: observations {venv.observation_space.shape} {venv.observation_space.dtype}, gamma {gamma}")
    model = VSimbaSAC(
        "CnnPolicy",
        venv,
        gamma=gamma,
        batch_size=args.batch_size,
        buffer_size=args.buffer_size,
        learning_starts=args.learning_starts,
        seed=args.seed,
        tensorboard_log=str(Path(args.out) / "tb"),
        verbose=1,
    )
    eval_env, _ = make_vsimba_env(args.env, seed=args.seed + 1000, reward_scaling=False)

    def evaluate(when: str) -> None:
        eval_env.seed(args.seed + 1000)  # the same initial states before and after training
        returns, lengths = evaluate_policy(
            model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True, return_episode_rewards=True
        )
        print(
            f"evaluation {when} over {args.eval_episodes} episodes of {np.mean(lengths):.0f} agent steps: "
            f"return {np.mean(returns):.1f} +/- {np.std(returns):.1f}"
        )

    evaluate("before training")
    start = time.time()
    model.learn(args.steps, progress_bar=True)
    elapsed = time.time() - start
    print(f"trained {args.steps} agent steps in {elapsed:.0f} s ({args.steps / elapsed:.1f} steps/s)")
    evaluate("after training")
    path = Path(args.out) / "vsimba_sac"
    model.save(path)
    print(f"saved {path}.zip; reload with VSimbaSAC.load({str(path)!r})")


if __name__ == "__main__":
    main()
