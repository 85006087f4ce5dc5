"""
Environment steps per second of the whole ``VSimbaSAC.learn()`` loop on a DMC pixel task, and where the time goes
(issue 6).

Each configuration trains ``VSimbaSAC("CnnPolicy")`` on the paper's env stack (``make_vsimba_env``: 84x84 frames,
action repeat 2, frame stack 3, reward scaling): ``--warmup`` agent steps of uniformly random actions (no updates),
then ``--learn`` agent steps with one gradient step per transition (with ``n`` envs, ``gradient_steps=-1``: ``n``
gradient steps per vectorised step, so the update-to-data ratio stays the paper's 1). The loop is timed from the
inside: the VecEnv's ``step`` (physics + rendering, in the worker processes for ``SubprocVecEnv``), ``model.train``
(sampling + updates) and the rest (action selection, replay insertion, callbacks, logging).

The projection "h / 1M env steps" is the learning phase's seconds per transition times the 500k transitions of 1M
simulator steps (action repeat 2), i.e. the paper's training budget on this machine (the 5k warm-up steps, about 1%,
are counted at the learning rate).

    MUJOCO_GL=egl python benchmarks/learn_throughput.py [--env-id vsimba/dmc-walker-run-v0] [--n-envs 1 2]
        [--warmup 200] [--learn 20] [--device cpu] [--threads 1] [--compile] [--storage-device cuda]
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_vsimba import VSimbaSAC, make_vsimba_env
from sb3_vsimba.envs.registration import ACTION_REPEAT

PAPER_ENV_STEPS = 1_000_000


def timed(function: Callable[..., Any], totals: dict[str, float], key: str, sync: th.device | None = None) -> Callable:
    """``function`` that adds its wall time to ``totals[key]`` (after a CUDA synchronisation on ``sync``)."""

    @functools.wraps(function)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        result = function(*args, **kwargs)
        if sync is not None:
            th.cuda.synchronize(sync)
        totals[key] += time.perf_counter() - start
        return result

    return wrapper


def run(args: argparse.Namespace, n_envs: int) -> dict[str, float]:
    """Seconds in env steps, updates and the rest, for the warm-up and the learning phase."""
    vec_env_cls = SubprocVecEnv if n_envs > 1 else DummyVecEnv
    venv, gamma = make_vsimba_env(args.env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls)
    warmup, learn = args.warmup * n_envs, args.learn * n_envs  # transitions
    model = VSimbaSAC(
        "CnnPolicy",
        venv,
        gamma=gamma,
        buffer_size=warmup + learn,
        learning_starts=warmup,
        batch_size=args.batch_size,
        gradient_steps=-1 if n_envs > 1 else 1,
        device=args.device,
        compile=args.compile,
        replay_buffer_kwargs={"storage_device": args.storage_device} if args.storage_device else None,
        seed=0,
    )
    device = th.device(args.device)
    sync = device if device.type == "cuda" else None
    totals: dict[str, float] = defaultdict(float)
    model.env.step = timed(model.env.step, totals, "env")  # type: ignore[method-assign]
    model.train = timed(model.train, totals, "train", sync)  # type: ignore[method-assign]

    start = time.perf_counter()
    model.learn(warmup)
    warm = dict(totals, total=time.perf_counter() - start)
    totals.clear()
    if args.compile:
        model.learn(2 * n_envs, reset_num_timesteps=False)  # compilation is not part of the throughput
        totals.clear()
    start = time.perf_counter()
    model.learn(learn, reset_num_timesteps=False)
    venv.close()
    return {
        "warm_env": warm["env"] / warmup,
        "warm_total": warm["total"] / warmup,
        "env": totals["env"] / learn,
        "train": totals["train"] / learn,
        "total": (time.perf_counter() - start) / learn,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="vsimba/dmc-walker-run-v0")
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 2], help="1: DummyVecEnv, >1: SubprocVecEnv")
    parser.add_argument("--warmup", type=int, default=200, help="random-action agent steps per env before learning")
    parser.add_argument("--learn", type=int, default=20, help="timed learning agent steps per env")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--compile", action="store_true", help="VSimbaSAC(..., compile=True)")
    parser.add_argument("--storage-device", help="FrameStackReplayBuffer storage_device, e.g. cuda")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)

    gpu = f" ({th.cuda.get_device_name(args.device)})" if th.device(args.device).type == "cuda" else ""
    print(
        f"{args.env_id}, device {args.device}{gpu}, {th.get_num_threads()} threads, batch {args.batch_size}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, load average {os.getloadavg()[0]:.1f}"
        + (", compiled" if args.compile else "")
        + (f", frames stored on {args.storage_device}" if args.storage_device else "")
    )
    print(
        "| envs | warm-up env steps/s | learning env steps/s | env step ms | update ms | other ms | env % | update % "
        "| h / 1M env steps |\n|---|---|---|---|---|---|---|---|---|"
    )
    for n_envs in args.n_envs:
        r = run(args, n_envs)
        other = r["total"] - r["env"] - r["train"]
        hours = r["total"] * PAPER_ENV_STEPS / ACTION_REPEAT / 3600
        print(
            f"| {n_envs} ({'Subproc' if n_envs > 1 else 'Dummy'}VecEnv) | {ACTION_REPEAT / r['warm_total']:.1f} "
            f"| {ACTION_REPEAT / r['total']:.1f} | {1e3 * r['env']:.1f} | {1e3 * r['train']:.1f} | {1e3 * other:.1f} "
            f"| {100 * r['env'] / r['total']:.0f} | {100 * r['train'] / r['total']:.0f} | {hours:.1f} |"
        )


if __name__ == "__main__":
    main()
