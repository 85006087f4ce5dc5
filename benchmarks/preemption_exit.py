"""Time from a job-wide preemption signal to the exit of a training process and its env worker, for pixel replay
buffers of several sizes, with the incremental checkpoints (with and without their parity files) beside the full
pickle, in one run; and the disk that the kept checkpoints take.

For each size N, a training process (this file, ``--child``) runs ``VSimbaSAC.learn`` on ``84x84`` RGB frames
stacked by 3 (one frame stored per transition, as in the paper's runs), stepped in one
:class:`~sb3_vsimba.env_util.SignalSafeSubprocVecEnv` worker, with a
:class:`~sb3_vsimba.checkpoints.ResumableCheckpointCallback` (``keep_last=2``) that writes a periodic checkpoint at
``N / 2`` agent steps. Its learning starts after the run (no updates), so the buffer fills at the speed of the loop.
At step ``N`` (the buffer full) the parent sends ``SIGTERM`` to the process group of the child, which holds it and
its env worker (a scheduler signals every process of the job), and measures the wall time until every process of
the group has exited: the rest of the step, the preemption checkpoint (the incremental one writes the ``N / 2`` rows
added since the periodic checkpoint, and with parity 1/8 more; the full pickle all ``N``), the env's close and the
interpreter's exit. The exit status must be 75. Then the bytes of the two kept checkpoints on disk: the redundancy's
cost is the parity's share of them.

Run: ``OMP_NUM_THREADS=1 python benchmarks/preemption_exit.py --sizes 25000 100000``
"""

from __future__ import annotations

import argparse
import os
import shutil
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


#: The checkpoint layouts measured: (name, ResumableCheckpointCallback's incremental, the store's PARITY_GROUP).
MODES = (("full pickle", False, 0), ("chunks", True, 0), ("chunks + parity", True, 8))


def child(size: int, folder: Path, mode: int) -> None:
    """The training process: prints ``full`` at step ``size`` and trains on until the signal ends it."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import configure

    from sb3_vsimba import VecPaddedFrameStack, VecReturnScaling, VSimbaSAC
    from sb3_vsimba.checkpoints import ResumableCheckpointCallback, store
    from sb3_vsimba.env_util import SignalSafeSubprocVecEnv

    class Announce(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == size:
                print("full", flush=True)
            return True

    _, incremental, store.PARITY_GROUP = MODES[mode]
    env = VecReturnScaling(VecPaddedFrameStack(SignalSafeSubprocVecEnv([Frames]), 3))
    model = VSimbaSAC("CnnPolicy", env, buffer_size=size, learning_starts=10 * size, seed=0)
    model.set_logger(configure(None, [""]))
    checkpoints = ResumableCheckpointCallback(
        size // 2, folder, keep_last=2, check_disk=False, episode_end_wait=0, incremental=incremental
    )
    model.learn(10 * size, callback=[checkpoints, Announce()])


def _group_alive(group: int) -> bool:
    try:
        os.killpg(group, 0)
    except ProcessLookupError:
        return False
    return True


def measure(size: int, mode: int, root: Path) -> tuple[float, int, int, int]:
    """Seconds from SIGTERM to the group of the training process at step ``size`` to the exit of all its processes,
    the bytes the preemption checkpoint wrote, and the bytes of the kept checkpoints' replay (chunks, parity)."""
    folder = root / f"{size}-{mode}"
    command = [sys.executable, __file__, "--child", str(size), str(folder), str(mode)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert process.stdout is not None
    for line in process.stdout:
        if line.strip() == "full":
            break
    before = _bytes(folder)
    os.killpg(process.pid, signal.SIGTERM)
    sent = time.monotonic()
    code = process.wait()
    while _group_alive(process.pid):
        time.sleep(0.01)
    seconds = time.monotonic() - sent
    if code != PREEMPTED:
        raise RuntimeError(f"the training process exited with {code}, not {PREEMPTED}")
    chunks = [path for path in (folder / "replay_chunks").glob("*") if path.is_file()]
    parity = sum(path.stat().st_size for path in chunks if path.name.startswith("parity-"))
    replay = sum(path.stat().st_size for path in chunks) - parity
    if not chunks:  # the full pickles
        replay = sum(path.stat().st_size for path in folder.glob("checkpoint_*/replay_buffer.pkl"))
    written = _bytes(folder) - before
    shutil.rmtree(folder)
    return seconds, written, replay, parity


def _bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*") if path.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[25_000, 100_000])
    parser.add_argument("--dir", help="folder of the checkpoints (default: a temporary one)")
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(int(args.child[0]), Path(args.child[1]), int(args.child[2]))
        return
    with tempfile.TemporaryDirectory(dir=args.dir) as root:
        print("| transitions | checkpoints | signal to exit | written at the signal | kept replay (K=2) | parity |")
        print("|---|---|---|---|---|---|")
        for size in args.sizes:
            for mode, (name, _, _) in enumerate(MODES):
                seconds, written, replay, parity = measure(size, mode, Path(root))
                share = f"{parity / 1e9:.2f} GB ({parity / replay:.3f} of the chunks)" if parity else "-"
                print(
                    f"| {size} | {name} | {seconds:.2f} s | {written / 1e9:.2f} GB | {(replay + parity) / 1e9:.2f} GB "
                    f"| {share} |",
                    flush=True,
                )


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
