"""Speed from the runs' own logs, and the hardware each run recorded.

- env steps and updates per second: SB3's ``Monitor`` files (wall time at each episode end) and the logger tables
  in ``train.log`` (``train/n_updates``, ``time/total_timesteps``), one span per attempt of a resumed run
  (:func:`read_speed`);
- the machine: the run's ``hardware.json`` (:mod:`sb3_vsimba.hardware`, written by ``sb3-vsimba train`` at each
  start of training: device and its model, CPU share, RAM, CUDA and library versions); for a run without it, the
  device SB3 reports in ``train.log`` (``Using cuda device``) and the host of ``sweep_run.json``
  (:func:`machine_of`);
- the V-Simba / DrQ-v2 ratio of hours per 1M env steps on the tasks both ran (:func:`speed_ratio`).
"""

import contextlib
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_vsimba.envs import ENV_IDS
from sb3_vsimba.hardware import describe_hardware, read_hardware
from sb3_vsimba.plots import SWEEP_RUN_FILE, Run, read_run_args
from sb3_vsimba.report.scores import variant_of

#: The hardware cell of runs without a ``hardware.json`` (written before runs recorded it, or outside ``train``).
HARDWARE_NOT_RECORDED = "not recorded"

_N_UPDATES = re.compile(r"^\|\s+n_updates\s+\|\s+(\d+)\s+\|", re.MULTILINE)
_TOTAL_TIMESTEPS = re.compile(r"^\|\s+total_timesteps\s+\|\s+(\d+)\s+\|", re.MULTILINE)
_DEVICE = re.compile(r"^Using (\S+) device$", re.MULTILINE)
_RESUMED_MONITOR = re.compile(r"^monitor_resumed_at_(\d+)$")


@dataclass(frozen=True)
class RunSpeed:
    """How fast one run trained, from its own logs.

    :param variant: its variant
    :param env_id: its task
    :param seed: its seed
    :param device: the torch device of the last segment of ``hardware.json`` (``cuda:0``); without the file, the
        one SB3 reported in ``train.log`` (``Using cuda device``), ``"unknown"`` without either
    :param host: the machines' names (``hardware.json``, else ``sweep_run.json``), ``"unknown"`` without either
    :param env_steps: env steps measured (agent steps x action repeat)
    :param seconds: wall-clock seconds they took (from the ``Monitor`` files: env creation to the last episode end)
    :param updates: gradient updates in the same span (``None``: ``train.log`` has no ``n_updates`` at that step)
    :param setting: batch size, frame size and action repeat of the run
    :param hardware: the run's hardware segments (:func:`sb3_vsimba.hardware.read_hardware`), one per start of
        training; empty when the run recorded none
    """

    variant: str
    env_id: str
    seed: int | None
    device: str
    host: str
    env_steps: float
    seconds: float
    updates: float | None
    setting: str
    hardware: tuple[dict[str, Any], ...] = ()

    @property
    def machines(self) -> tuple[tuple[str, ...], ...]:
        """The distinct machines the run trained on, in order (:func:`sb3_vsimba.hardware.describe_hardware`)."""
        return tuple(dict.fromkeys(tuple(describe_hardware(segment)) for segment in self.hardware))


def _monitor_episodes(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative agent steps and wall time (seconds since the env was made) at each episode end in ``folder``.

    Several monitor files (one per env of a VecEnv) run side by side: their steps add up, the time is the longest.
    """
    steps: list[np.ndarray] = []
    times: list[np.ndarray] = []
    for path in sorted(folder.glob("*.monitor.csv")):
        try:
            rows = np.loadtxt(path, delimiter=",", skiprows=2, usecols=(1, 2), ndmin=2)
        except (ValueError, OSError):
            continue
        if rows.size:
            steps.append(np.cumsum(rows[:, 0]))
            times.append(rows[:, 1])
    if not steps:
        return np.zeros(0), np.zeros(0)
    if len(steps) == 1:
        return steps[0], times[0]
    # Merge the envs' episode ends in time order: the steps done by then are the sum over envs.
    ends = np.unique(np.concatenate(times))
    done = sum(
        np.concatenate([[0.0], s])[np.searchsorted(t, ends, side="right")] for s, t in zip(steps, times, strict=True)
    )
    return np.asarray(done, dtype=np.float64), ends


def _setting(run_dir: Path, env_id: str) -> str:
    """``"batch 256, 84x84, action repeat 2"`` from the run's saved ``config.yml`` and ``args.yml``."""
    config: dict[str, Any] = {}
    args: dict[str, Any] = {}
    for name, target in (("config.yml", config), ("args.yml", args)):
        files = sorted(run_dir.glob(f"*/{name}"))
        if files:
            with contextlib.suppress(yaml.YAMLError, OSError):
                target.update(read_run_args(files[0]) or {})
    env_kwargs = {**(config.get("env_kwargs") or {}), **(args.get("env_kwargs") or {})}
    parts = []
    if "batch_size" in config:
        parts.append(f"batch {config['batch_size']}")
    if env_id in ENV_IDS:
        size = env_kwargs.get("image_size", 84)
        parts += [f"{size}x{size}", f"action repeat {env_kwargs.get('action_repeat', 2)}"]
    return ", ".join(parts) or "unknown"


def read_speed(run: Run) -> RunSpeed | None:
    """A run's speed from its logs: SB3's ``Monitor`` files give wall time at each episode end, ``train.log`` (the
    output of a sweep's run) gives ``train/n_updates`` at logged steps, ``hardware.json`` the machine.

    Each attempt of a resumed run has its own monitor folder (``monitor_resumed_at_<steps>``); its span starts at
    its first episode end with a logged update count, a first attempt at its start (0 steps, 0 updates, 0 s).

    :param run: a run
    :return: its speed, ``None`` before its first finished episode
    """
    folder = run.path.parent.parent
    log = folder / "train.log"
    text = log.read_text(errors="replace") if log.is_file() else ""
    updates_at: dict[int, int] = {}
    for table in text.split("\n---")[1:]:
        steps, updates = _TOTAL_TIMESTEPS.search(table), _N_UPDATES.search(table)
        if steps and updates:
            updates_at[int(steps.group(1))] = int(updates.group(1))
    hardware = tuple(read_hardware(run.path))
    devices = [str(segment.get("device", "unknown")) for segment in hardware] or _DEVICE.findall(text)
    hosts = [str(segment["host"]) for segment in hardware if segment.get("host")]
    if not hosts:
        try:
            hosts = [str(json.loads((folder / SWEEP_RUN_FILE).read_text()).get("host", "unknown"))]
        except (OSError, ValueError):
            hosts = ["unknown"]
    try:
        with np.load(run.path / "evaluations.npz") as data:
            repeat = float(data["env_steps"][-1]) / float(data["timesteps"][-1]) if "env_steps" in data else 1.0
    except (OSError, KeyError, ValueError, ZeroDivisionError):
        repeat = 1.0
    attempts = [(0, run.path)]
    for path in run.path.glob("monitor_resumed_at_*"):
        if match := _RESUMED_MONITOR.match(path.name):
            attempts.append((int(match.group(1)), path))
    agent_steps = seconds = 0.0
    updates_total = 0.0
    updates_known = True
    for offset, path in sorted(attempts):
        steps, times = _monitor_episodes(path)
        if not len(steps):
            continue
        absolute = offset + steps
        known = [index for index, step in enumerate(absolute) if int(step) in updates_at]
        if offset == 0:
            start = (0.0, 0.0, 0.0)
            end_index = known[-1] if known else len(steps) - 1
        else:
            if len(known) < 2:
                continue  # a resumed attempt too short to measure
            first = known[0]
            start = (absolute[first], times[first], float(updates_at[int(absolute[first])]))
            end_index = known[-1]
        if not known:
            updates_known = False
        agent_steps += absolute[end_index] - start[0]
        seconds += times[end_index] - start[1]
        if known:
            updates_total += updates_at[int(absolute[end_index])] - start[2]
    if seconds <= 0:
        return None
    return RunSpeed(
        variant=variant_of(run),
        env_id=run.env_id,
        seed=run.seed,
        device=devices[-1] if devices else "unknown",
        host=", ".join(dict.fromkeys(hosts)),
        env_steps=agent_steps * repeat,
        seconds=seconds,
        updates=updates_total if updates_known else None,
        setting=_setting(run.path, run.env_id),
        hardware=hardware,
    )


def machine_of(speed: RunSpeed) -> tuple[tuple[str, ...], ...]:
    """What the compute table pools runs by: the run's machines (each the lines of
    :func:`~sb3_vsimba.hardware.describe_hardware`: device and model, CPU share, RAM, versions; several for a run
    resumed elsewhere), or for a run without ``hardware.json`` its device and host, then :data:`HARDWARE_NOT_RECORDED`.

    :param speed: a run's speed
    :return: one tuple of lines per machine
    """
    return speed.machines or ((f"{speed.device} on {speed.host}", HARDWARE_NOT_RECORDED),)


def speed_ratio(reference: Sequence[RunSpeed], baseline: Sequence[RunSpeed]) -> tuple[float, int] | None:
    """V-Simba's hours per 1M env steps over DrQ-v2's, pooled over the tasks both ran (``None``: none shared).

    :param reference: V-Simba's runs on one machine
    :param baseline: DrQ-v2's runs on the same machine
    :return: the ratio and the number of shared tasks
    """
    tasks = {s.env_id for s in reference} & {s.env_id for s in baseline}
    if not tasks:
        return None

    def hours(speeds: Sequence[RunSpeed]) -> float:
        chosen = [s for s in speeds if s.env_id in tasks]
        return sum(s.seconds for s in chosen) / sum(s.env_steps for s in chosen)

    return hours(reference) / hours(baseline), len(tasks)
