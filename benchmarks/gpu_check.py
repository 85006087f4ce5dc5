"""
The parts of ``benchmarks/gpu_check.sh`` (docs/guide/speed.md, "Compiled updates"), each run in its own process under
its own time limit; every measured row is appended to ``--csv`` at once, so a part stopped by its limit keeps what it
measured.

- ``updates``: one gradient step of ``VSimbaSAC("CnnPolicy")`` at batch 256 on ``(9, 84, 84)`` frame stacks
  (``benchmarks/update_speed.py``'s synthetic env, frames stored on the device), in each mode: eager,
  ``compile="update"`` (on CUDA replayed as CUDA graphs) and ``compile=True``, each built, warmed up (compiled) and
  timed in turn for ``--measure`` seconds: updates/s, what one step dispatches (``update_speed.dispatches``:
  compiled-region calls, top-level aten calls outside them, on CUDA the launches the host issues and the kernels the
  device runs), the peak memory of a step (allocated during it, the replay frames excluded);
- ``learn``: ``learn()`` on ``vsimba/dmc-cartpole-swingup-v0`` (``make_vsimba_env``: the paper's pixels, action repeat
  2, frame stack 3, reward scaling) with one env in a ``SubprocVecEnv`` worker, so that each env step overlaps an
  update (``overlap_env="auto"``), the paper's one update per agent step, in ``--learn-compile`` mode: timed for
  ``--seconds`` after the warm-up (random steps, then updates until compiled): agent and env steps/s and the hours
  per 1M env steps beside the paper's 4.8 h (an RTX 3090);
- ``table``: the CSV as a Markdown table.

``--cpu`` shrinks every size (16x16 frames, batch 8, seconds of timing) so that the default test suite runs the
whole script on a CPU.

    python benchmarks/gpu_check.py updates|learn|table --csv OUT.csv [--device cuda] [--cpu] [--seconds S]
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import time
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import SubprocVecEnv
from update_speed import FRAME, dispatches, sb3_update, timed

from sb3_vsimba import VSimbaSAC, make_vsimba_env
from sb3_vsimba.envs.registration import ACTION_REPEAT

#: The paper's wall-clock claim: hours per 1M env steps on DMC (an RTX 3090).
PAPER_HOURS = 4.8
#: The update modes, in the order they are built (the slowest to compile last).
MODES = {"eager": False, 'compile="update"': "update", "compile=True": True}
COLUMNS = (
    "part",
    "mode",
    "device",
    "obs_shape",
    "batch",
    "compile_s",
    "updates_per_s",
    "ms_per_update",
    "regions",
    "aten_outside",
    "launches",
    "kernels",
    "peak_step_mem_gb",
    "agent_steps_per_s",
    "env_steps_per_s",
    "hours_per_1M_env_steps",
    "paper_hours",
    "note",
)


def append_row(path: Path, **row: Any) -> None:
    """Append one row to the CSV (the header first in a new file) and say it."""
    new = not path.exists()
    with path.open("a", newline="") as file:
        writer = csv.DictWriter(file, COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow({key: _format(row.get(key, "")) for key in COLUMNS})
    print("row:", {key: value for key, value in row.items() if value != ""}, flush=True)


def _format(value: Any) -> Any:
    return f"{value:.4g}" if isinstance(value, float) else value


def device_name(device: th.device) -> str:
    return th.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({os.cpu_count()} cores)"


def step_memory(update: Any, device: th.device) -> float | str:
    """GB allocated during a gradient step beyond what was allocated before it (CUDA only)."""
    if device.type != "cuda":
        return ""
    th.cuda.synchronize(device)
    before = th.cuda.memory_allocated(device)
    th.cuda.reset_peak_memory_stats(device)
    timed(update, device)
    return (th.cuda.max_memory_allocated(device) - before) / 2**30


def updates(args: argparse.Namespace) -> None:
    device, csv_path = th.device(args.device), Path(args.csv)
    frame, batch = ((3, 16, 16), 8) if args.cpu else (FRAME, 256)
    storage = {"replay_buffer_kwargs": {"storage_device": args.device}} if device.type == "cuda" else {}
    paper = {"policy_kwargs": {"input_normalization": "channel"}}  # as on the paper's envs
    common = dict(part="updates", device=device_name(device), obs_shape=f"(9, {frame[1]}, {frame[2]})", batch=batch)
    for name, compile in MODES.items():
        start = time.perf_counter()
        try:
            model, update = sb3_update(
                VSimbaSAC, "CnnPolicy", args.fill, device, 0, batch, frame, compile=compile, **storage, **paper
            )
            for _ in range(args.warmup):
                timed(update, device)
            compile_s = time.perf_counter() - start
            times = []
            end = time.perf_counter() + args.measure
            while time.perf_counter() < end or len(times) < 3:
                times.append(timed(update, device)[0])
            counts = dispatches(update, device, steps=2)
            memory = step_memory(update, device)
        except Exception as error:  # a mode that fails is reported, the others still run
            append_row(csv_path, **common, mode=name, note=f"failed: {type(error).__name__}: {error}"[:200])
            continue
        median = statistics.median(times)
        captured = getattr(model, "_captured", None)
        graphs = captured is not None and captured.use_graph and not captured._graph_failed
        note = f"{len(times)} timed steps" + (", CUDA graphs" if graphs else "")
        append_row(
            csv_path,
            **common,
            mode=name,
            compile_s=compile_s,
            updates_per_s=1.0 / median,
            ms_per_update=1e3 * median,
            regions=counts["regions"],
            aten_outside=counts["aten_outside"],
            launches=counts.get("launches", ""),
            kernels=counts.get("kernels", ""),
            peak_step_mem_gb=memory,
            note=note,
        )
        del model, update
        if device.type == "cuda":
            th.cuda.empty_cache()


class StopAfter(BaseCallback):
    """Starts a clock once ``warm`` updates have run, stops ``learn()`` ``seconds`` later; counts the agent steps."""

    def __init__(self, warm: int, seconds: float):
        super().__init__()
        self.warm, self.seconds = warm, seconds
        self.start: tuple[float, int] | None = None
        self.elapsed, self.steps = 0.0, 0

    def _on_step(self) -> bool:
        model = self.model
        if self.start is None:
            if model._n_updates >= self.warm:
                self.start = (time.perf_counter(), model.num_timesteps)
            return True
        self.elapsed = time.perf_counter() - self.start[0]
        self.steps = model.num_timesteps - self.start[1]
        return self.elapsed < self.seconds


def learn(args: argparse.Namespace) -> None:
    device, csv_path = th.device(args.device), Path(args.csv)
    batch, learning_starts = (8, 100) if args.cpu else (256, 1000)
    venv, gamma = make_vsimba_env(args.env_id, n_envs=1, seed=0, vec_env_cls=SubprocVecEnv)
    compile = {"eager": False, "update": "update", "true": True}[args.learn_compile]
    model = VSimbaSAC(
        "CnnPolicy",
        venv,
        gamma=gamma,
        learning_starts=learning_starts,
        batch_size=batch,
        buffer_size=learning_starts + 100_000,
        compile=compile,
        device=device,
        seed=0,
    )
    clock = StopAfter(warm=5, seconds=args.seconds)
    try:
        model.learn(10**9, callback=clock)
    finally:
        venv.close()
    agent_steps = clock.steps / max(clock.elapsed, 1e-9)
    env_steps = agent_steps * ACTION_REPEAT
    append_row(
        csv_path,
        part="learn",
        mode=f"{args.env_id}, 1 SubprocVecEnv worker, overlapped, compile={compile!r}",
        device=device_name(device),
        obs_shape="(9, 84, 84)",
        batch=batch,
        agent_steps_per_s=agent_steps,
        env_steps_per_s=env_steps,
        hours_per_1M_env_steps=1e6 / env_steps / 3600 if env_steps else "",
        paper_hours=PAPER_HOURS,
        note=f"{clock.steps} agent steps in {clock.elapsed:.0f} s after {learning_starts} random steps and 5 updates",
    )


def table(args: argparse.Namespace) -> None:
    path = Path(args.csv)
    rows = list(csv.DictReader(path.open())) if path.exists() else []
    eager = next((r for r in rows if r["part"] == "updates" and r["mode"] == "eager" and r["updates_per_s"]), None)
    print("| part | mode | updates/s | x eager | regions | aten outside | launches | kernels | peak step GB "
          "| env steps/s | h per 1M env steps (paper 4.8) | note |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = ""
        if eager and r["part"] == "updates" and r["updates_per_s"]:
            ratio = f"{float(r['updates_per_s']) / float(eager['updates_per_s']):.2f}"
        print(
            f"| {r['part']} | {r['mode']} | {r['updates_per_s']} | {ratio} | {r['regions']} | {r['aten_outside']} "
            f"| {r['launches']} | {r['kernels']} | {r['peak_step_mem_gb']} | {r['env_steps_per_s']} "
            f"| {r['hours_per_1M_env_steps']} | {r['note']} |"
        )
    if not rows:
        print("| (nothing measured) | | | | | | | | | | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=("updates", "learn", "table"))
    parser.add_argument("--csv", required=True, help="rows are appended here")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--cpu", action="store_true", help="tiny sizes, for the test suite")
    parser.add_argument("--seconds", type=float, default=180.0, help="learn: timed seconds after the warm-up")
    parser.add_argument("--measure", type=float, default=10.0, help="updates: timed seconds per mode")
    parser.add_argument("--warmup", type=int, default=4, help="updates: untimed steps per mode (compiling)")
    parser.add_argument("--fill", type=int, default=2000, help="updates: transitions in each replay buffer")
    parser.add_argument("--env-id", default="vsimba/dmc-cartpole-swingup-v0")
    parser.add_argument("--learn-compile", choices=("update", "true", "eager"), default="update")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    {"updates": updates, "learn": learn, "table": table}[args.part](args)


if __name__ == "__main__":
    main()
