"""
Environment steps per second of the whole ``VSimbaSAC.learn()`` loop on a DMC pixel task, and where the time goes,
and what overlapping the env steps with the updates and prefetching batches win (docs/guide/speed.md).

Each configuration trains ``VSimbaSAC("CnnPolicy")`` on the paper's env stack (``make_vsimba_env``: 84x84 frames,
action repeat 2, frame stack 3, reward scaling): ``--warmup`` agent steps of uniformly random actions (no updates),
then ``--learn`` agent steps with one gradient step per transition (with ``n`` envs, ``gradient_steps=-1``: ``n``
gradient steps per vectorised step, so the update-to-data ratio stays the paper's 1). The loop is timed from the
inside: the VecEnv's ``step`` (physics + rendering, in the worker processes for ``SubprocVecEnv``), ``model.train``
(sampling + updates) and the rest (action selection, replay insertion, callbacks, logging).

``--overlap`` (``VSimbaSAC(overlap_env=True)``, envs in ``SubprocVecEnv`` workers) and ``--prefetch``
(``VSimbaSAC(prefetch=True)``) add those modes beside the sequential one, each its own model on its own env stack,
warmed up alike; the timed phases of the modes alternate over ``--rounds`` rounds, so a change of the machine's load
hits them alike. Against the sequential mode's env time ``E`` and update time ``U`` (the costs of the parts), each
mode prints ``wall / (E + U)`` (sequential: about 1 plus the rest of the loop) beside the ideal of a perfect
overlap, ``max(E, U) / (E + U)``, and ``wall / max(E, U)``. The overlap shows where ``E`` and ``U`` are of the same
order: on a CPU, a small ``--batch-size`` (one per ``--env-id``, or one for all), and ``LP_NUM_THREADS=1`` so that
Mesa's software renderer (llvmpipe, which otherwise rasterises on every core) leaves the update its core.

The projection "h / 1M env steps" is the learning phase's seconds per transition times the 500k transitions of 1M
simulator steps (action repeat 2), i.e. the paper's training budget on this machine (the 5k warm-up steps, about 1%,
are counted at the learning rate).

    MUJOCO_GL=egl python benchmarks/learn_throughput.py [--env-id vsimba/dmc-walker-run-v0 ...] [--n-envs 1 2]
        [--warmup 200] [--learn 20] [--rounds 1] [--overlap] [--prefetch] [--vec-env auto|dummy|subproc]
        [--batch-size 256 ...] [--device cpu] [--threads 1] [--compile] [--storage-device cuda|auto]
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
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


def build(
    args: argparse.Namespace, env_id: str, n_envs: int, batch_size: int, settings: dict[str, bool]
) -> tuple[VSimbaSAC, dict]:
    """A model on a fresh env stack, its VecEnv's ``step_async`` / ``step_wait`` and its ``train`` timed into the
    returned totals (``env``, ``train``)."""
    vec_env_cls = SubprocVecEnv if args.vec_env == "subproc" or (args.vec_env == "auto" and n_envs > 1) else DummyVecEnv
    venv, gamma = make_vsimba_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls)
    warmup, learn = args.warmup * n_envs, args.learn * n_envs  # transitions
    model = VSimbaSAC(
        "CnnPolicy",
        venv,
        gamma=gamma,
        buffer_size=warmup + args.rounds * learn + 2 * n_envs,
        learning_starts=warmup,
        batch_size=batch_size,
        gradient_steps=-1 if n_envs > 1 else 1,
        device=args.device,
        compile=args.compile,
        replay_buffer_kwargs={"storage_device": args.storage_device} if args.storage_device else None,
        seed=0,
        **settings,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))  # else each learn() leaves an SB3-<date> temp folder
    device = th.device(args.device)
    sync = device if device.type == "cuda" else None
    totals: dict[str, float] = defaultdict(float)
    # VecEnv.step calls these two; with overlap_env the time between them is the update, not counted here.
    model.env.step_async = timed(model.env.step_async, totals, "env")  # type: ignore[method-assign]
    model.env.step_wait = timed(model.env.step_wait, totals, "env")  # type: ignore[method-assign]
    model.train = timed(model.train, totals, "train", sync)  # type: ignore[method-assign]
    return model, totals


def run(
    args: argparse.Namespace, env_id: str, n_envs: int, batch_size: int, modes: dict[str, dict[str, bool]]
) -> dict[str, dict]:
    """Median seconds per transition (env, train, wall) of each mode over ``args.rounds`` interleaved rounds, after a
    common warm-up (whose env steps per second are returned as ``warm_fps``)."""
    models = {mode: build(args, env_id, n_envs, batch_size, settings) for mode, settings in modes.items()}
    results: dict[str, dict] = {mode: defaultdict(list) for mode in modes}
    for mode, (model, _) in models.items():
        start = time.perf_counter()
        model.learn(args.warmup * n_envs)
        results[mode]["warm_fps"] = [ACTION_REPEAT * args.warmup * n_envs / (time.perf_counter() - start)]
        model.learn(2 * n_envs, reset_num_timesteps=False)  # first updates (and compilation) are not timed
    learn = args.learn * n_envs
    for _ in range(args.rounds):
        for mode, (model, totals) in models.items():
            totals.clear()
            start = time.perf_counter()
            model.learn(learn, reset_num_timesteps=False)
            results[mode]["wall"].append((time.perf_counter() - start) / learn)
            results[mode]["env"].append(totals["env"] / learn)
            results[mode]["train"].append(totals["train"] / learn)
    for model, _ in models.values():
        model.env.close()
    return {mode: {key: float(np.median(values)) for key, values in r.items()} for mode, r in results.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", nargs="+", default=["vsimba/dmc-walker-run-v0"])
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 2])
    parser.add_argument(
        "--vec-env",
        choices=["auto", "dummy", "subproc"],
        default="auto",
        help="auto: DummyVecEnv for 1 env, SubprocVecEnv for more (or always, with --overlap)",
    )
    parser.add_argument("--warmup", type=int, default=200, help="random-action agent steps per env before learning")
    parser.add_argument("--learn", type=int, default=20, help="timed learning agent steps per env and round")
    parser.add_argument("--rounds", type=int, default=1, help="rounds; the modes alternate within each")
    parser.add_argument("--overlap", action="store_true", help="also VSimbaSAC(overlap_env=True), interleaved")
    parser.add_argument("--prefetch", action="store_true", help="also VSimbaSAC(prefetch=True) (with --overlap: both)")
    parser.add_argument("--batch-size", type=int, nargs="+", default=[256], help="one, or one per --env-id")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--compile", action="store_true", help="VSimbaSAC(..., compile=True)")
    parser.add_argument("--storage-device", help="FrameStackReplayBuffer storage_device, e.g. cuda or auto")
    args = parser.parse_args()
    if len(args.batch_size) == 1:
        args.batch_size *= len(args.env_id)
    if len(args.batch_size) != len(args.env_id):
        parser.error(f"--batch-size: one size or one per --env-id ({len(args.env_id)}), not {len(args.batch_size)}")
    batch_sizes = dict(zip(args.env_id, args.batch_size, strict=True))
    if args.threads is not None:
        th.set_num_threads(args.threads)
    if args.overlap and args.vec_env == "auto":
        args.vec_env = "subproc"  # the envs must step in worker processes to overlap with the update
    # overlap_env is given in every mode: its default, "auto", would overlap the sequential modes' SubprocVecEnv too.
    modes: dict[str, dict[str, bool]] = {"sequential": {"overlap_env": False}}
    if args.prefetch:
        modes["prefetch"] = {"overlap_env": False, "prefetch": True}
    if args.overlap:
        modes["overlap"] = {"overlap_env": True}
    if args.overlap and args.prefetch:
        modes["overlap+prefetch"] = {"overlap_env": True, "prefetch": True}

    gpu = f" ({th.cuda.get_device_name(args.device)})" if th.device(args.device).type == "cuda" else ""
    print(
        f"device {args.device}{gpu}, {th.get_num_threads()} threads, batch {', '.join(map(str, args.batch_size))}, "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')}, "
        f"load average {os.getloadavg()[0]:.1f}, {args.rounds} rounds of "
        f"{args.learn} steps per env"
        + (", compiled" if args.compile else "")
        + (f", frames stored on {args.storage_device}" if args.storage_device else "")
    )
    print(
        "Per transition, medians over the rounds. env: time in step_async + step_wait (with overlap, only the wait "
        "left after the update); update: train() (sampling + gradient steps); other: the rest of learn(). "
        "E and U: env and update of the sequential mode, the parts' costs.\n"
    )
    print(
        "| task | batch | envs | mode | warm-up env steps/s | env ms | update ms | other ms | wall ms | wall / (E + U) "
        "| ideal max(E, U) / (E + U) | wall / max(E, U) | speed-up | h / 1M env steps |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    for env_id in args.env_id:
        for n_envs in args.n_envs:
            results = run(args, env_id, n_envs, batch_sizes[env_id], modes)
            env, update = results["sequential"]["env"], results["sequential"]["train"]
            vec = "Subproc" if args.vec_env == "subproc" or (args.vec_env == "auto" and n_envs > 1) else "Dummy"
            for mode, r in results.items():
                other = r["wall"] - r["env"] - r["train"]
                hours = r["wall"] * PAPER_ENV_STEPS / ACTION_REPEAT / 3600
                print(
                    f"| {env_id.removeprefix('vsimba/')} | {batch_sizes[env_id]} | {n_envs} ({vec}VecEnv) | {mode} "
                    f"| {r['warm_fps']:.1f} "
                    f"| {1e3 * r['env']:.1f} | {1e3 * r['train']:.1f} | {1e3 * other:.1f} | {1e3 * r['wall']:.1f} "
                    f"| {r['wall'] / (env + update):.2f} | {max(env, update) / (env + update):.2f} "
                    f"| {r['wall'] / max(env, update):.2f} | {results['sequential']['wall'] / r['wall']:.2f}x "
                    f"| {hours:.1f} |"
                )


if __name__ == "__main__":
    main()
