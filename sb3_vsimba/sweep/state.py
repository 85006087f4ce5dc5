"""A sweep's state on disk, and the status table (``sb3-vsimba sweep --status SWEEP_DIR``).

Everything lives under ``--storage`` (a shared filesystem on a cluster), so the driver, the Ray tasks on any node
and a later ``--status`` read the same files::

    <storage>/sweep.json                               the grid: every run's key and train arguments
    <storage>/runs/<variant>/<env>/seed_<s>/           the run's ``-f`` folder
        sweep_run.json                                 its state: queued, running, preempted, failed, stopped
                                                       (attempts, preemptions, pid, host, Ray node)
        done.json                                      the completion marker: written once the run has finished
        train.log                                      the ``train`` output of every attempt
        <algo>/<env>_1/                                rl-zoo's run folder (evaluations, checkpoints, models)
        tb/                                            its tensorboard logs
"""

import os
import platform
import re
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_vsimba.plots import SWEEP_RUN_FILE
from sb3_vsimba.sweep.keeper import (  # noqa: F401 (write_json re-exported)
    alive,
    newest_checkpoint_steps,
    read_json,
    update_json,
    write_json,
)

#: The grid of a sweep, in its storage folder.
SWEEP_FILE = "sweep.json"
#: A run's state, in its ``-f`` folder (``sb3-vsimba plot`` reads its variant from it).
RUN_FILE = SWEEP_RUN_FILE
#: A run's completion marker, in its ``-f`` folder.
DONE_FILE = "done.json"
#: A run's ``train`` output, in its ``-f`` folder.
LOG_FILE = "train.log"

#: The states of a run, in the order of the summary. ``preempted``: its ``train`` stopped on a preemption signal
#: (or was killed by one) and the run waits to be started again; not a failure.
STATES: tuple[str, ...] = ("queued", "running", "done", "failed", "stopped", "preempted")

_RESUMED_MONITOR = re.compile(r"^monitor_resumed_at_(\d+)$")


def update_state(folder: Path, **fields: Any) -> dict[str, Any]:
    """Merge ``fields`` into the run's state file and return the new state."""
    return update_json(folder / RUN_FILE, **fields)


def is_done(folder: Path) -> bool:
    """Whether the run in ``folder`` has finished (its completion marker exists)."""
    return (folder / DONE_FILE).is_file()


def log_tail(folder: Path, lines: int = 15) -> list[str]:
    """The last ``lines`` lines of the run's ``train`` output."""
    try:
        with (folder / LOG_FILE).open("rb") as file:
            file.seek(0, os.SEEK_END)
            file.seek(max(0, file.tell() - 200 * lines))
            text = file.read().decode(errors="replace")
    except FileNotFoundError:
        return []
    return text.splitlines()[-lines:]


def _monitor_steps(folder: Path) -> int:
    lengths = 0
    for path in folder.glob("*.monitor.csv"):
        try:
            with warnings.catch_warnings():  # a monitor file before its first episode is empty
                warnings.simplefilter("ignore")
                rows = np.genfromtxt(path, delimiter=",", skip_header=2, usecols=1, ndmin=1)
        except (ValueError, OSError):
            continue
        lengths += int(np.nansum(rows)) if rows.size else 0
    return lengths


@dataclass(frozen=True)
class Progress:
    """How far a run is.

    :param steps: agent steps done (at the last finished episode, evaluation or checkpoint)
    :param eval_env_steps: env steps of the last evaluation (``None``: none yet)
    :param eval_score: its mean success rate (suites with success) or mean return
    :param eval_metric: ``"success"`` or ``"return"``
    """

    steps: int
    eval_env_steps: int | None = None
    eval_score: float | None = None
    eval_metric: str = "return"


def read_progress(run_dir: Path) -> Progress:
    """The progress of the rl-zoo run folder ``run_dir`` from its monitor files, evaluations and checkpoints."""
    steps = newest_checkpoint_steps(run_dir) or 0
    resumed = [
        (int(match.group(1)), path)
        for path in run_dir.glob("monitor_resumed_at_*")
        if (match := _RESUMED_MONITOR.match(path.name))
    ]
    if resumed:
        offset, folder = max(resumed)
        steps = max(steps, offset + _monitor_steps(folder))
    else:
        steps = max(steps, _monitor_steps(run_dir))
    try:
        with np.load(run_dir / "evaluations.npz") as data:
            if len(data["timesteps"]) == 0:
                return Progress(steps)
            steps = max(steps, int(data["timesteps"][-1]))
            env_steps = int(data["env_steps"][-1]) if "env_steps" in data else int(data["timesteps"][-1])
            if "successes" in data and len(data["successes"]) == len(data["timesteps"]):
                return Progress(steps, env_steps, float(np.mean(data["successes"][-1])), "success")
            return Progress(steps, env_steps, float(np.mean(data["results"][-1])), "return")
    except (FileNotFoundError, OSError, ValueError, KeyError, EOFError):
        return Progress(steps)


@dataclass(frozen=True)
class RunStatus:
    """One row of the status table.

    :param key: the run's name ``<variant>/<env>/seed_<s>``
    :param folder: its ``-f`` folder
    :param state: one of :data:`STATES`
    :param attempts: attempts started in the latest sweep invocation
    :param preemptions: how many of them were preempted (not failures)
    :param n_timesteps: agent steps of the whole run
    :param action_repeat: simulator steps per agent step
    :param progress: how far it is
    :param eta: seconds until it ends at its current speed (``None``: unknown)
    :param rate: agent steps per second of its current attempt (``None``: not running)
    :param error: why it failed
    """

    key: str
    folder: Path
    state: str
    attempts: int
    preemptions: int
    n_timesteps: int
    action_repeat: int
    progress: Progress
    eta: float | None
    rate: float | None
    error: str | None


def run_status(run: dict[str, Any], now: float | None = None) -> RunStatus:
    """The status of a run of ``sweep.json`` (a :meth:`RunSpec.to_dict`) from its files."""
    folder = Path(run["folder"])
    state = read_json(folder / RUN_FILE)
    done = is_done(folder)
    run_dir = Path(run["run_dir"])
    progress = read_progress(run_dir)
    if done:
        progress = Progress(run["n_timesteps"], progress.eval_env_steps, progress.eval_score, progress.eval_metric)
    name = "done" if done else state.get("state", "queued")
    if name == "running" and state.get("host") == platform.node() and not alive(state.get("pid")):
        name = "stopped"  # its sweep was killed with it (no driver recorded the end)
    rate = eta = None
    if name == "running" and state.get("started_at"):
        elapsed = (now or time.time()) - state["started_at"]
        advanced = progress.steps - state.get("start_steps", 0)
        if elapsed > 0 and advanced > 0:
            rate = advanced / elapsed
            eta = max(run["n_timesteps"] - progress.steps, 0) / rate
    return RunStatus(
        key=run["key"],
        folder=folder,
        state=name,
        attempts=int(state.get("attempts", 0)),
        preemptions=int(state.get("preemptions", 0)),
        n_timesteps=int(run["n_timesteps"]),
        action_repeat=int(run["action_repeat"]),
        progress=progress,
        eta=eta,
        rate=rate,
        error=None if done else state.get("error"),
    )


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(seconds)
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s"


def sweep_eta(statuses: Sequence[RunStatus]) -> float | None:
    """Seconds until the sweep ends: steps left over all unfinished runs / the running runs' summed speed."""
    rates = [status.rate for status in statuses if status.rate]
    left = sum(
        max(status.n_timesteps - status.progress.steps, 0)
        for status in statuses
        if status.state in ("queued", "running", "preempted")
    )
    if not rates:
        return None
    return left / sum(rates)


def summary(statuses: Sequence[RunStatus]) -> str:
    """``"8 runs: 2 queued, 2 running, 4 done, 0 failed; ETA 3m10s"``."""
    counts = {name: sum(status.state == name for status in statuses) for name in STATES}
    text = f"{len(statuses)} runs: " + ", ".join(f"{counts[name]} {name}" for name in STATES[:4])
    for name in STATES[4:]:
        if counts[name]:
            text += f", {counts[name]} {name}"
    return f"{text}; ETA {_duration(sweep_eta(statuses))}"


def status_table(statuses: Sequence[RunStatus], log_lines: int = 10, states: Sequence[str] = STATES) -> str:
    """The table of the runs in ``states`` (state, attempts, agent and env steps, last evaluation, ETA), the
    :func:`summary` of all, and each failed run's error and last ``log_lines`` log lines."""
    header = ("run", "state", "tries", "agent steps", "env steps", "last eval", "ETA")
    rows = [header]
    for status in statuses:
        if status.state not in states:
            continue
        progress = status.progress
        evaluation = "-"
        if progress.eval_score is not None:
            evaluation = f"{progress.eval_metric} {progress.eval_score:.3g} @ {progress.eval_env_steps}"
        rows.append(
            (
                status.key,
                status.state,
                f"{status.attempts} ({status.preemptions} preempted)" if status.preemptions else str(status.attempts),
                f"{progress.steps}/{status.n_timesteps}",
                str(progress.steps * status.action_repeat),
                evaluation,
                _duration(status.eta),
            )
        )
    widths = [max(len(row[column]) for row in rows) for column in range(len(header))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.append(summary(statuses))
    for status in statuses:
        if status.state == "failed" and log_lines > 0:
            lines += ["", f"FAILED {status.key} ({status.folder}): {status.error or 'no error recorded'}"]
            lines += [f"    {line}" for line in log_tail(status.folder, log_lines)]
    return "\n".join(lines)


def read_sweep(storage: str | Path) -> dict[str, Any]:
    """The grid of the sweep in ``storage``.

    :raises FileNotFoundError: when ``storage`` holds no sweep
    """
    data = read_json(Path(storage) / SWEEP_FILE)
    if not data:
        raise FileNotFoundError(
            f"{Path(storage) / SWEEP_FILE} does not exist: pass the --storage folder of an `sb3-vsimba sweep`"
        )
    return data


def sweep_status(storage: str | Path) -> list[RunStatus]:
    """The status of every run of the sweep in ``storage``."""
    now = time.time()
    return [run_status(run, now) for run in read_sweep(storage)["runs"]]
