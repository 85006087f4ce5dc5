"""Time from a preemption signal to the process's exit, for pixel replay buffers of several sizes, with the
incremental checkpoints beside the full pickle, in one run.

For each size N, a training process (this file, ``--child``) runs ``VSimbaSAC.learn`` on ``84x84`` RGB frames
stacked by 3 (one frame stored per transition, as in the paper's runs), with a
:class:`~sb3_vsimba.checkpoints.ResumableCheckpointCallback` that writes a periodic checkpoint at ``N / 2`` agent
steps. Its learning starts after the run (no updates), so the buffer fills at the speed of the loop. At step ``N``
(the buffer full) the parent sends ``SIGTERM`` and measures the wall time until the process has exited: the rest
of the step, the preemption checkpoint (the incremental one writes the ``N / 2`` rows added since the periodic
checkpoint, the full pickle all ``N``), the envs' close and the interpreter's exit. The exit status must be 75.

Run: ``OMP_NUM_THREADS=1 python benchmarks/preemption_exit.py --sizes 25000 100000``
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

PREEMPTED = 75


class Frames(gym.Env):
    """84x84 RGB frames from a pool of distinct ones; episodes of 500 steps."""

    observation_space = spaces.Box(0, 255, (3, 84, 84), np.uint8)
    action_space = spaces.Box(-1, 1, (6,), np.float32)

    def __init__(self) -> None:
        self.pool = np.random.default_rng(0).integers(0, 256, (257, 3, 84, 84), dtype=np.uint8)
        self.t = 0

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self.pool[self.t % 257], {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        return self.pool[self.t % 257], float(action[0]), False, self.t >= 500, {}


def child(size: int, folder: Path, incremental: bool) -> None:
    """The training process: prints ``full`` at step ``size`` and trains on until the signal ends it."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_vsimba import VecPaddedFrameStack, VecReturnScaling, VSimbaSAC
    from sb3_vsimba.checkpoints import ResumableCheckpointCallback

    class Announce(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == size:
                print("full", flush=True)
            return True

    env = VecReturnScaling(VecPaddedFrameStack(DummyVecEnv([Frames]), 3))
    model = VSimbaSAC("CnnPolicy", env, buffer_size=size, learning_starts=10 * size, seed=0)
    model.set_logger(configure(None, [""]))
    checkpoints = ResumableCheckpointCallback(
        size // 2, folder, keep_last=2, check_disk=False, episode_end_wait=0, incremental=incremental
    )
    model.learn(10 * size, callback=[checkpoints, Announce()])


def measure(size: int, incremental: bool, root: Path) -> tuple[float, int]:
    """Seconds from SIGTERM at step ``size`` to the exit, and the bytes the preemption checkpoint wrote."""
    folder = root / f"{size}-{'incremental' if incremental else 'full'}"
    command = [sys.executable, __file__, "--child", str(size), str(folder), str(int(incremental))]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None
    for line in process.stdout:
        if line.strip() == "full":
            break
    before = _bytes(folder)
    process.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    code = process.wait()
    seconds = time.monotonic() - sent
    if code != PREEMPTED:
        raise RuntimeError(f"the training process exited with {code}, not {PREEMPTED}")
    return seconds, _bytes(folder) - before


def _bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[25_000, 100_000])
    parser.add_argument("--dir", help="folder of the checkpoints (default: a temporary one)")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(int(args.child[0]), Path(args.child[1]), bool(int(args.child[2])))
        return
    with tempfile.TemporaryDirectory(dir=args.dir) as root:
        print("| transitions | full pickle: signal to exit | written | incremental: signal to exit | written | ratio |")
        print("|---|---|---|---|---|---|")
        for size in args.sizes:
            full, full_bytes = measure(size, False, Path(root))
            incremental, incremental_bytes = measure(size, True, Path(root))
            print(
                f"| {size} | {full:.2f} s | {full_bytes / 1e9:.2f} GB | {incremental:.2f} s | "
                f"{incremental_bytes / 1e9:.2f} GB | {full / incremental:.1f}x |",
                flush=True,
            )


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
