"""
The parts of ``benchmarks/gpu_check.sh`` (docs/guide/speed.md, "Compiled updates"), each in its own process, each
stopping itself at ``--end`` (seconds since the epoch: what the script's 8 minutes leave it). Every row is appended to
``--csv`` as soon as it is known; a part stopped before it is done, at its end or by SIGTERM, writes what it measured
and a row for what it could not, then exits.

- ``updates``: one gradient step of ``VSimbaSAC("CnnPolicy")`` at batch 256 on ``(9, 84, 84)`` frame stacks
  (``benchmarks/update_speed.py``'s synthetic env, frames stored on the device, actions of the ``learn`` part's size,
  so that its compiled step is the same graph and ``learn`` finds it in the inductor cache they share), in each mode:
  eager, ``compile="update"`` (on CUDA replayed as CUDA graphs) and ``compile=True``, each built, warmed up (compiled
  and recorded) and timed in turn for ``--measure`` seconds or what the part's time leaves: updates/s, what one step
  dispatches (``update_speed.dispatches``: compiled-region calls, top-level aten calls outside them, on CUDA the
  launches the host issues and the kernels the device runs), and the peak GPU memory allocated and reserved over the
  whole mode (build, warm-up, compiling, recording and steps; the CUDA graphs' pool included), reset between modes;
- ``learn``: ``learn()`` on ``vsimba/dmc-cartpole-swingup-v0`` (``make_vsimba_env``: the paper's pixels, action repeat
  2, frame stack 3, reward scaling) with one env in a ``SubprocVecEnv`` worker, so that each env step overlaps an
  update (``overlap_env="auto"``), the paper's one update per agent step, in ``--learn-compile`` mode: timed from the
  warm-up's end (random steps, then updates until compiled and recorded) for ``--seconds`` or until ``--end``, which
  the row says: agent and env steps/s and the hours per 1M env steps beside the paper's 4.8 h (an RTX 3090);
- ``table``: the CSV as a Markdown table.

``--cpu`` shrinks every size (16x16 frames, batch 8, seconds of timing) so that the default test suite runs the
whole script on a CPU.

    python benchmarks/gpu_check.py updates|learn|table --csv OUT.csv [--end EPOCH_S] [--device cuda] [--cpu]
"""

from __future__ import annotations

import argparse
import csv
import gc
import os
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: The paper's wall-clock claim: hours per 1M env steps on DMC (an RTX 3090).
PAPER_HOURS = 4.8
#: The update modes, in the order they are built (the slowest to compile last).
MODES = {"eager": False, 'compile="update"': "update", "compile=True": True}
#: The action size of the ``learn`` part's env (cartpole), which the ``updates`` part uses too.
LEARN_ACTION_DIM = 1
#: Updates before the ``learn`` part's clock starts: compiled, recorded as CUDA graphs (after two warm-up steps) and
#: replayed.
LEARN_WARM_UPDATES = 5
COLUMNS = (
    "part",
    "mode",
    "device",
    "obs_shape",
    "batch",
    "compile_s",
    "measured_s",
    "updates_per_s",
    "ms_per_update",
    "regions",
    "aten_outside",
    "launches",
    "kernels",
    "peak_allocated_gb",
    "peak_reserved_gb",
    "agent_steps_per_s",
    "env_steps_per_s",
    "hours_per_1M_env_steps",
    "paper_hours",
    "note",
)


class Rows:
    """The CSV, a row appended (and flushed to the disk) as soon as it is known."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()

    def append(self, **row: Any) -> None:
        with self._lock:
            new = not self.path.exists()
            with self.path.open("a", newline="") as file:
                writer = csv.DictWriter(file, COLUMNS)
                if new:
                    writer.writeheader()
                writer.writerow({key: _format(row.get(key, "")) for key in COLUMNS})
                file.flush()
                os.fsync(file.fileno())
            print("row:", {key: value for key, value in row.items() if value != ""}, flush=True)


def _format(value: Any) -> Any:
    return f"{value:.4g}" if isinstance(value, float) else value


class Stop:
    """Ends the part at ``end`` or at SIGTERM, whichever comes first: a watchdog thread calls ``last_words(reason)``
    (which writes the rows of what the part has) and exits the process, whatever the main thread is doing (compiling,
    say). Once the part is done, :meth:`done` disarms it.

    :param end: seconds since the epoch
    :param last_words: writes the part's rows, given why it stops
    """

    def __init__(self, end: float, last_words: Callable[[str], None]):
        self.end, self.last_words = end, last_words
        self._reason = "its time ended"
        self._wake, self._lock = threading.Event(), threading.Lock()
        signal.signal(signal.SIGTERM, self._on_sigterm)
        threading.Thread(target=self._watch, name="gpu-check-stop", daemon=True).start()

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self._reason = "SIGTERM"
        self._wake.set()  # the watchdog writes: this handler may have interrupted a write of the main thread

    def _watch(self) -> None:
        self._wake.wait(max(0.0, self.end - time.time()))
        if not self._lock.acquire(blocking=False):
            return  # the part is done
        try:
            self.last_words(self._reason)
        finally:
            sys.stdout.flush()
            os._exit(3)

    def done(self) -> None:
        """The part has finished its work: the watchdog will not stop it (it waits for a stop under way)."""
        self._lock.acquire()

    def left(self) -> float:
        return self.end - time.time()


def device_name(device: Any) -> str:
    import torch as th

    return th.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({os.cpu_count()} cores)"


def updates(args: argparse.Namespace) -> None:
    import torch as th
    from update_speed import FRAME, dispatches, sb3_update, timed

    from sb3_vsimba import VSimbaSAC

    device, rows = th.device(args.device), Rows(args.csv)
    cuda = device.type == "cuda"
    frame, batch = ((3, 16, 16), 8) if args.cpu else (FRAME, 256)
    storage = {"replay_buffer_kwargs": {"storage_device": args.device}} if cuda else {}
    paper = {"policy_kwargs": {"input_normalization": "channel"}}  # as on the paper's envs
    common = dict(part="updates", device=device_name(device), obs_shape=f"(9, {frame[1]}, {frame[2]})", batch=batch)
    finished: list[str] = []
    current: dict[str, Any] = {}

    def last_words(reason: str) -> None:
        for name in MODES:
            if name in finished:
                continue
            if name != current.get("mode"):
                rows.append(**common, mode=name, note=f"not run: the part stopped before it ({reason})")
                continue
            spent = time.perf_counter() - current["start"]
            times = list(current.get("times", []))
            note = f"stopped ({reason}) {current['phase']}, {spent:.0f} s into the mode"
            if len(times) < 3:
                rows.append(**common, mode=name, note=f"{note}: not measured")
                continue
            median = statistics.median(times)
            rows.append(
                **common,
                mode=name,
                compile_s=current["compile_s"],
                measured_s=sum(times),
                updates_per_s=1.0 / median,
                ms_per_update=1e3 * median,
                note=f"{len(times)} timed steps; {note}: no dispatch or memory figures",
            )

    stop = Stop(args.end, last_words)
    for name, compile in MODES.items():
        start = time.perf_counter()
        current.clear()
        current.update(mode=name, start=start, phase="while building it")
        if cuda:
            gc.collect()  # the previous mode's model and CUDA graphs (a reference cycle) and their memory
            th.cuda.empty_cache()
            th.cuda.reset_peak_memory_stats(device)
        try:
            model, update = sb3_update(
                VSimbaSAC,
                "CnnPolicy",
                args.fill,
                device,
                0,
                batch,
                frame,
                action_dim=LEARN_ACTION_DIM,
                compile=compile,
                **storage,
                **paper,
            )
            current["phase"] = "while warming up (compiling and recording)"
            for _ in range(args.warmup):
                timed(update, device)
            current["compile_s"] = compile_s = time.perf_counter() - start
            times: list[float] = []
            current.update(phase="while timing", times=times)
            seconds = max(0.0, min(args.measure, stop.left() - args.tail))
            end = time.perf_counter() + seconds
            while time.perf_counter() < end or len(times) < 3:
                times.append(timed(update, device)[0])
            current["phase"] = "while counting dispatches"
            counts = dispatches(update, device, steps=2)
            memory = {}
            if cuda:
                memory = dict(
                    peak_allocated_gb=th.cuda.max_memory_allocated(device) / 2**30,
                    peak_reserved_gb=th.cuda.max_memory_reserved(device) / 2**30,
                )
        except Exception as error:  # a mode that fails is reported, the others still run
            finished.append(name)
            rows.append(**common, mode=name, note=f"failed: {type(error).__name__}: {error}"[:200])
            continue
        median = statistics.median(times)
        captured = getattr(model, "_captured", None)
        graphs = captured is not None and captured.use_graph and not captured._graph_failed
        note = f"{len(times)} timed steps" + (", CUDA graphs" if graphs else "")
        if seconds < args.measure:
            note += f" in {sum(times):.1f} s (of the {args.measure:.0f} s asked: the part's time ran short)"
        finished.append(name)
        rows.append(
            **common,
            mode=name,
            compile_s=compile_s,
            measured_s=sum(times),
            updates_per_s=1.0 / median,
            ms_per_update=1e3 * median,
            regions=counts["regions"],
            aten_outside=counts["aten_outside"],
            launches=counts.get("launches", ""),
            kernels=counts.get("kernels", ""),
            **memory,
            note=note,
        )
        del model, update, captured
    stop.done()


class Clock:
    """The ``learn`` part's clock, called at every agent step (:meth:`on_step`, from a callback): it starts once
    ``warm`` updates have run and stops ``learn()`` ``seconds`` later or at ``end``, whichever comes first; it counts
    the agent steps between.

    :param warm: updates before the clock starts
    :param seconds: the window asked for
    :param end: when the window must end at the latest (seconds since the epoch)
    :param env_repeat: env steps per agent step (the action repeat)
    """

    def __init__(self, warm: int, seconds: float, end: float, env_repeat: int = 1):
        self.warm, self.seconds, self.end, self.env_repeat = warm, seconds, end, env_repeat
        self.set_up = time.perf_counter()
        self.start: tuple[float, int] | None = None
        self.elapsed, self.steps, self.updates = 0.0, 0, 0

    def on_step(self, model: Any) -> bool:
        """Whether ``learn()`` goes on."""
        now = time.perf_counter()
        self.updates = model._n_updates
        if self.start is None:
            if model._n_updates >= self.warm:
                self.start = (now, model.num_timesteps)
                self.set_up = now - self.set_up
                print(f"learn: timing for {min(self.seconds, self.end - time.time()):.0f} s from here", flush=True)
            return time.time() < self.end
        self.elapsed, self.steps = now - self.start[0], model.num_timesteps - self.start[1]
        return self.elapsed < self.seconds and time.time() < self.end

    def row(self, reason: str | None = None) -> dict[str, Any]:
        """The measured window (or why there is none), ``reason`` saying why it ended early."""
        if self.start is None or self.steps == 0:
            phase = "before its random steps ended" if self.updates == 0 else f"after {self.updates} updates"
            return dict(note=f"nothing measured: stopped ({reason or 'its time ended'}) {phase} (the warm-up)")
        agent = self.steps / self.elapsed
        env = agent * self.env_repeat
        note = f"{self.steps} agent steps in {self.elapsed:.0f} s"
        if reason is not None or self.elapsed < self.seconds - 1:
            note += f" (of the {self.seconds:.0f} s asked: stopped, {reason or 'its time ended'})"
        return dict(
            measured_s=self.elapsed,
            agent_steps_per_s=agent,
            env_steps_per_s=env,
            hours_per_1M_env_steps=1e6 / env / 3600,
            note=f"{note}, after {self.set_up:.0f} s of set-up ({self.warm} updates, compiling included)",
        )


def learn(args: argparse.Namespace) -> None:
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from sb3_vsimba import VSimbaSAC, make_vsimba_env
    from sb3_vsimba.envs.registration import ACTION_REPEAT

    device, rows = th.device(args.device), Rows(args.csv)
    batch, learning_starts = (8, 100) if args.cpu else (256, 1000)
    compile = {"eager": False, "update": "update", "true": True}[args.learn_compile]
    clock = Clock(LEARN_WARM_UPDATES, args.seconds, args.end - args.tail, ACTION_REPEAT)

    class Timed(BaseCallback):
        def _on_step(self) -> bool:
            return clock.on_step(self.model)

    common = dict(
        part="learn",
        mode=f"{args.env_id}, 1 SubprocVecEnv worker, overlapped, compile={compile!r}",
        device=device_name(device),
        obs_shape="(9, 84, 84)",
        batch=batch,
        paper_hours=PAPER_HOURS,
    )
    stop = Stop(args.end, lambda reason: rows.append(**common, **clock.row(reason)))
    venv, gamma = make_vsimba_env(args.env_id, n_envs=1, seed=0, vec_env_cls=SubprocVecEnv)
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
    print(f"learn: {learning_starts} random steps, then {LEARN_WARM_UPDATES} updates before the clock", flush=True)
    try:
        model.learn(10**9, callback=Timed())
    finally:
        venv.close()
    stop.done()
    rows.append(**common, **clock.row())


def table(args: argparse.Namespace) -> None:
    path = Path(args.csv)
    rows = list(csv.DictReader(path.open())) if path.exists() else []
    eager = next((r for r in rows if r["part"] == "updates" and r["mode"] == "eager" and r["updates_per_s"]), None)
    print("| part | mode | updates/s | x eager | regions | aten outside | launches | kernels | peak GB allocated "
          "| peak GB reserved | env steps/s | h per 1M env steps (paper 4.8) | measured s | note |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = ""
        if eager and r["part"] == "updates" and r["updates_per_s"]:
            ratio = f"{float(r['updates_per_s']) / float(eager['updates_per_s']):.2f}"
        print(
            f"| {r['part']} | {r['mode']} | {r['updates_per_s']} | {ratio} | {r['regions']} | {r['aten_outside']} "
            f"| {r['launches']} | {r['kernels']} | {r['peak_allocated_gb']} | {r['peak_reserved_gb']} "
            f"| {r['env_steps_per_s']} | {r['hours_per_1M_env_steps']} | {r['measured_s']} | {r['note']} |"
        )
    if not rows:
        print("| (nothing measured) | | | | | | | | | | | | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=("updates", "learn", "table"))
    parser.add_argument("--csv", required=True, help="rows are appended here")
    parser.add_argument(
        "--end", type=float, default=None, help="seconds since the epoch: stop by then (default: 8 min)"
    )
    parser.add_argument("--tail", type=float, default=5.0, help="seconds kept before --end for what follows a window")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--cpu", action="store_true", help="tiny sizes, for the test suite")
    parser.add_argument("--seconds", type=float, default=180.0, help="learn: timed seconds after the warm-up")
    parser.add_argument("--measure", type=float, default=10.0, help="updates: timed seconds per mode")
    parser.add_argument("--warmup", type=int, default=4, help="updates: untimed steps per mode (compiling, recording)")
    parser.add_argument("--fill", type=int, default=2000, help="updates: transitions in each replay buffer")
    parser.add_argument("--env-id", default="vsimba/dmc-cartpole-swingup-v0")
    parser.add_argument("--learn-compile", choices=("update", "true", "eager"), default="update")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    args = parser.parse_args()
    if args.end is None:
        args.end = time.time() + 480
    if args.part != "table":
        import torch as th

        import sb3_vsimba

        gpu = th.cuda.is_available() and th.cuda.get_device_name()
        left = args.end - time.time()
        print(
            f"{args.part}: torch {th.__version__}, sb3_vsimba {sb3_vsimba.__version__}, CUDA {gpu}, {left:.0f} s left"
        )
        if args.threads is not None:
            th.set_num_threads(args.threads)
    {"updates": updates, "learn": learn, "table": table}[args.part](args)


if __name__ == "__main__":
    main()
