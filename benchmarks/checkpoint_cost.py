"""What a checkpoint costs a pixel run: the full pickle of the replay buffer beside the incremental chunks, in one run.

For each buffer size, a :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer` of ``(9, 84, 84)`` uint8 stacks (one
``3x84x84`` frame stored per transition, as in the paper's runs) is filled to capacity, then checkpoints are
written every ``--interval`` of the buffer's transitions (the paper's 50k agent steps of a 500k buffer: 0.1) by
:class:`~sb3_vsimba.checkpoints.ResumableCheckpointCallback` of a ``VSimbaSAC`` with the paper's networks:

- ``full``: ``incremental=False``, the full pickle of ``save_replay_buffer`` (the layout of the checkpoints before
  the chunk store, now with checksums), written while training waits;
- ``incremental``: the chunk store, written by the background thread while the loop goes on adding transitions.

The loop between checkpoints is SB3's order without the updates: ``callback.on_step()``, then ``replay_buffer.add``
(an add takes about 0.1 ms here, far less than a real training step, so the background writer is raced harder than
in training). Reported per size: bytes written per checkpoint, the wall time the loop is stopped per checkpoint
(``save_checkpoint`` plus any add the wrap guard held back), the first incremental checkpoint (every row once)
apart, and the disk that ``keep_last=2`` checkpoints take against one full pickle.

Run: ``OMP_NUM_THREADS=1 python benchmarks/checkpoint_cost.py --sizes 25000 100000 250000``
"""

from __future__ import annotations

import argparse
import gc
import shutil
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba import VecPaddedFrameStack, VecReturnScaling, VSimbaSAC
from sb3_vsimba.checkpoints import ResumableCheckpointCallback, find_checkpoints
from sb3_vsimba.checkpoints.store import CHUNK_DIR


class Frames(gym.Env):
    """84x84 RGB frames; episodes of 500 steps."""

    observation_space = spaces.Box(0, 255, (3, 84, 84), np.uint8)
    action_space = spaces.Box(-1, 1, (6,), np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return self.observation_space.sample(), 0.0, False, self.t >= 500, {}


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


class Loop:
    """A model whose buffer is filled by hand, and a checkpoint callback driven as ``learn()`` drives it."""

    def __init__(self, size: int, root: Path, incremental: bool) -> None:
        env = VecReturnScaling(VecPaddedFrameStack(DummyVecEnv([Frames]), 3))
        self.model = VSimbaSAC("CnnPolicy", env, buffer_size=size, learning_starts=0, seed=0)
        self.model.set_logger(configure(None, [""]))
        self.model._total_timesteps = 10 * size
        self.model._last_obs = env.reset()
        self.callback = ResumableCheckpointCallback(
            size, root, keep_last=2, check_disk=False, episode_end_wait=0, incremental=incremental
        )
        self.callback.init_callback(self.model)
        self.callback.save_path.mkdir(parents=True)
        rng = np.random.default_rng(0)
        self.pool = rng.integers(0, 256, (257, 3, 84, 84), dtype=np.uint8)  # distinct frames, reused cyclically
        self.t = 0
        self.blocked = 0.0

    def add(self, n: int, guarded: bool) -> None:
        buffer, stacks = self.model.replay_buffer, self.pool
        done = np.zeros(1, dtype=bool)
        for _ in range(n):
            # Episodes of 250 transitions: the first stack zero-padded (as VecFrameStack pads), then each
            # observation shifted by one new frame.
            if self.t % 250 == 0:
                obs = np.zeros((1, 9, 84, 84), np.uint8)
                obs[0, 6:] = stacks[self.t % len(stacks)]
            else:
                obs = buffer._last_next_obs
            next_obs = np.concatenate([obs[:, 3:], stacks[(self.t + 3) % len(stacks)][None]], axis=1)
            self.model.num_timesteps += 1
            if guarded:
                self.callback.update_locals({"dones": done})
                start = time.perf_counter()
                self.callback.on_step()
                self.blocked += time.perf_counter() - start
            buffer.add(obs, next_obs, np.zeros((1, 6), np.float32), np.zeros(1), done, [{}])
            self.t += 1

    def checkpoint(self) -> tuple[int, int, float]:
        """Write one checkpoint; return the replay bytes and the other bytes it wrote, and the seconds the loop was
        stopped."""
        chunks = self.callback.save_path / CHUNK_DIR
        before = set(chunks.iterdir()) if chunks.is_dir() else set()
        start = time.perf_counter()
        path = self.callback.save_checkpoint(block=not self.callback.incremental)
        stopped = time.perf_counter() - start
        self.callback.wait()  # only to count the bytes: training goes on
        files = {p.name: p.stat().st_size for p in path.iterdir()}
        replay = files.pop("replay_buffer.pkl", 0) + files.pop("replay_state.pkl", 0)
        replay += sum(p.stat().st_size for p in set(chunks.iterdir()) - before) if chunks.is_dir() else 0
        return replay, sum(files.values()), stopped


def measure(size: int, interval: float, rounds: int, root: Path) -> dict[str, float]:
    step = int(size * interval)
    results: dict[str, float] = {}
    # Full pickle: one checkpoint of the full buffer (every later one is the same size).
    loop = Loop(size, root / "full", incremental=False)
    loop.add(size, guarded=False)
    replay, other, stopped = loop.checkpoint()
    results.update(full_bytes=replay, other_bytes=other, full_stopped=stopped)
    del loop
    gc.collect()
    shutil.rmtree(root / "full")
    # Incremental: the first checkpoint writes every row; then `rounds` checkpoints of `step` transitions each.
    loop = Loop(size, root / "inc", incremental=True)
    loop.add(size, guarded=False)
    replay, _, stopped = loop.checkpoint()
    loop.blocked = 0.0
    loop.add(step, guarded=True)
    results.update(first_bytes=replay, first_stopped=stopped + loop.blocked)
    written, stops = [], []
    for _ in range(rounds):
        loop.blocked = 0.0
        replay, _, stopped = loop.checkpoint()
        loop.add(step, guarded=True)
        written.append(replay)
        stops.append(stopped + loop.blocked)
    kept = find_checkpoints(root / "inc")
    models = sum(sum(c.manifest["files"].values()) - c.manifest["files"]["replay_state.pkl"] for c in kept)
    results.update(
        inc_bytes=float(np.mean(written)),
        inc_stopped=float(np.max(stops)),
        kept=len(kept),
        disk=folder_bytes(root / "inc"),
        chunks=folder_bytes(root / "inc" / CHUNK_DIR),
        models=models,
        step=step,
    )
    del loop
    gc.collect()
    shutil.rmtree(root / "inc")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[25_000, 100_000, 250_000])
    parser.add_argument("--interval", type=float, default=0.1, help="fraction of the buffer between checkpoints")
    parser.add_argument("--rounds", type=int, default=3, help="incremental checkpoints measured after the first")
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary folder)")
    args = parser.parse_args()
    th.set_num_threads(1)
    root = Path(tempfile.mkdtemp(dir=args.dir, prefix="checkpoint_cost-"))
    header = (
        "| transitions | added per checkpoint | replay MB written: full | incremental | ratio | "
        "s stopped: full | incremental (max) | ratio | first incremental: MB, s stopped | model + state MB | "
        "K=2 disk / (buffer + models) |"
    )
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    try:
        for size in args.sizes:
            r = measure(size, args.interval, args.rounds, root)
            kept_ratio = r["disk"] / (r["full_bytes"] + r["models"])
            print(
                f"| {size:,} | {r['step']:,} | {r['full_bytes'] / 1e6:,.0f} | {r['inc_bytes'] / 1e6:,.1f} | "
                f"{r['inc_bytes'] / r['full_bytes']:.3f} | {r['full_stopped']:.2f} | {r['inc_stopped']:.2f} | "
                f"{r['inc_stopped'] / r['full_stopped']:.3f} | {r['first_bytes'] / 1e6:,.0f}, {r['first_stopped']:.2f} "
                f"| {r['other_bytes'] / 1e6:.1f} | {kept_ratio:.3f} ({r['kept']:.0f} kept) |",
                flush=True,
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
