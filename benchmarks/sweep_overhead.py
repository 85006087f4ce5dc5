"""
Overhead and concurrency of `sb3-vsimba sweep` (docs/guide/sweeps.md): a sweep of N short runs against the same
runs made one after another with `sb3-vsimba train`.

1. The N runs one after another, each `sb3-vsimba train` with the sweep's own command line (`--num-threads` = all
   cores), in a fresh process: the reference time.
2. The same grid as a sweep with `--cpus-per-run` = all cores, so one run at a time: per-run overhead =
   (sweep wall time - reference) / N, which includes starting the local Ray and its workers.
3. The grid again with `--cpus-per-run 1`: runs at once (the most whose start-to-end intervals overlap, from the
   runs' state files) against the expected cores / cpus-per-run, and the speed-up over the reference.

Runs are tiny DMC cartpole-balance runs (action repeat 8, 32x32 frames, batch 8), mostly process start-up.

    python benchmarks/sweep_overhead.py [--runs 4] [--steps 160]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sb3_vsimba.sweep import plan_runs
from sb3_vsimba.sweep.state import DONE_FILE, RUN_FILE

TINY_ENV = ["action_repeat:8", "image_size:32", "shadows:False"]
TINY_HYPERPARAMS = ["buffer_size:200", "learning_starts:100", "batch_size:8"]
TRAIN_OPTIONS = ["--eval-freq", "-1"]


def sweep_command(storage: Path, runs: int, steps: int, cpus: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sb3_vsimba.cli",
        "sweep",
        "--tasks",
        "dmc-cartpole-balance",
        "--seeds",
        f"0-{runs - 1}",
        "--storage",
        str(storage),
        "-n",
        str(steps),
        "--env-kwargs",
        *TINY_ENV,
        "--hyperparams",
        *TINY_HYPERPARAMS,
        "--cpus-per-run",
        str(cpus),
        "--status-interval",
        "600",
        *TRAIN_OPTIONS,
    ]


def timed(command: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def most_at_once(storage: Path) -> int:
    """The most runs whose (start, end) intervals overlap, from their state files and completion markers."""
    events = []
    for folder in storage.glob("runs/*/*/seed_*"):
        events.append((json.loads((folder / RUN_FILE).read_text())["started_at"], 1))
        events.append((json.loads((folder / DONE_FILE).read_text())["finished_at"], -1))
    running = most = 0
    for _, change in sorted(events):
        running += change
        most = max(most, running)
    return most


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=4, help="runs of the grid (seeds of one task)")
    parser.add_argument("--steps", type=int, default=160, help="agent steps per run")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        runs = plan_runs(
            root / "reference",
            ["dmc-cartpole-balance"],
            [f"0-{args.runs - 1}"],
            ["vsimba"],
            args.steps,
            TINY_HYPERPARAMS,
            TINY_ENV,
            TRAIN_OPTIONS,
        )
        threads = {name: str(cores) for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        reference = sum(
            timed([sys.executable, "-m", "sb3_vsimba.cli", *run.command(cores)[1:]], {**env, **threads}) for run in runs
        )
        serial = timed(sweep_command(root / "serial", args.runs, args.steps, cores), env)
        parallel = timed(sweep_command(root / "parallel", args.runs, args.steps, 1), env)
        at_once = most_at_once(root / "parallel")
    print(f"{args.runs} runs of {args.steps} agent steps on {cores} cores")
    print(f"one after another with `sb3-vsimba train` ({cores} threads): {reference:.1f} s")
    print(
        f"sweep, --cpus-per-run {cores} (one at a time): {serial:.1f} s -> overhead per run "
        f"{(serial - reference) / args.runs:.1f} s"
    )
    print(
        f"sweep, --cpus-per-run 1: {parallel:.1f} s ({reference / parallel:.2f}x the reference), "
        f"{at_once} runs at once (expected {min(cores, args.runs)})"
    )


if __name__ == "__main__":
    main()
