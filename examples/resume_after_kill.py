"""Resuming after a kill: a training process is SIGKILLed after its first checkpoint, and ``resume`` continues it.

``ResumableCheckpointCallback`` writes crash-safe checkpoints (model, replay buffer, reward-scaling statistics, RNG
states, counters, callback state) at episode ends; ``resume`` continues from the newest complete one on the same
x-axis, here with the evaluation callback's history restored. The script starts itself as the training process
(``--child``), kills it with SIGKILL once a checkpoint exists, and resumes the run in this process. With
``sb3-vsimba train`` the same is ``--checkpoint-freq N`` and, after the kill, the same command with
``--resume RUN_DIR`` (docs/guide/checkpoints.md).

    python examples/resume_after_kill.py           # 100k agent steps, a checkpoint every 10k (a GPU is advised)
    python examples/resume_after_kill.py --smoke   # seconds: 32x32 images, 50-step episodes, tiny run
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_vsimba import ResumableCheckpointCallback, VSimbaEvalCallback, VSimbaSAC, make_vsimba_env, resume
from sb3_vsimba.checkpoints import latest_checkpoint

TASK = "vsimba/dmc-cartpole-swingup-v0"
RUN = Path("resume_example")


def settings(smoke: bool) -> dict:
    if smoke:
        return dict(
            steps=100,
            every=50,
            env_kwargs=dict(image_size=32, action_repeat=20, shadows=False),
            model=dict(batch_size=8, buffer_size=1_000, learning_starts=50),
        )
    return dict(steps=100_000, every=10_000, env_kwargs={}, model={})


def callbacks(config: dict, eval_env: VecEnv) -> list:
    """The run's callbacks, built the same way by the killed process and by the one that resumes it."""
    evaluation = VSimbaEvalCallback(eval_env, eval_freq=config["every"], n_eval_episodes=1, log_path=str(RUN / "eval"))
    return [evaluation, ResumableCheckpointCallback(config["every"], str(RUN / "checkpoints"))]


def envs(config: dict) -> tuple[VecEnv, VecEnv, float]:
    venv, gamma = make_vsimba_env(TASK, seed=0, env_kwargs=config["env_kwargs"])
    # VSimbaEvalCallback freezes the evaluation env's reward scaler and reports raw returns
    eval_env, _ = make_vsimba_env(TASK, seed=1000, env_kwargs=config["env_kwargs"])
    return venv, eval_env, gamma


def train(config: dict) -> None:
    """The training process: runs until it is killed."""
    venv, eval_env, gamma = envs(config)
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, seed=0, **config["model"])
    model.learn(config["steps"], callback=callbacks(config, eval_env))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # the process that gets killed
    args = parser.parse_args()
    config = settings(args.smoke)
    if args.child:
        train(config)
        return

    shutil.rmtree(RUN, ignore_errors=True)  # this example's folder from an earlier run
    child = subprocess.Popen([sys.executable, __file__, "--child", *(["--smoke"] if args.smoke else [])])
    while True:
        try:
            first = latest_checkpoint(RUN / "checkpoints")
            break
        except FileNotFoundError:
            if child.poll() is not None:
                sys.exit(f"the training process ended (status {child.returncode}) before its first checkpoint")
            time.sleep(0.2)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    print(f"killed the training process after its checkpoint at {first.num_timesteps} agent steps")

    print(f"resuming from the newest complete checkpoint, {latest_checkpoint(RUN / 'checkpoints').num_timesteps} steps")
    venv, eval_env, _ = envs(config)  # built as the run built them
    model = resume(RUN / "checkpoints", venv, callback=callbacks(config, eval_env))
    with np.load(RUN / "eval" / "evaluations.npz") as evaluations:  # the killed part's evaluations are kept
        print(f"finished at {model.num_timesteps} agent steps; evaluated at {evaluations['timesteps'].tolist()}")
    venv.close()
    eval_env.close()


if __name__ == "__main__":
    main()
