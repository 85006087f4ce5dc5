"""The paper's Table 1 and compute claim beside a sweep's own numbers (``sb3-vsimba report SWEEP_DIR``).

The paper's numbers live in one data file, ``sb3_vsimba/data/paper_results.yaml`` (shipped in the wheel), each with
the table and row it is printed in; :func:`load_paper_results` reads it. The sweep's numbers come from its runs'
files, read by :func:`sb3_vsimba.plots.load_runs` (a run's variant from its ``sweep_run.json``):

- scores in the paper's normalisation: DMC return / 1000, success rate on Adroit and Meta-World
  (:func:`normalised_scores`);
- a task's final score: each seed's score at the last evaluation that all its seeds reached, at most the paper's
  1M env steps, averaged over seeds with a 95% bootstrap interval over seeds (:func:`task_score`);
- a Table 1 cell: the mean over the column's tasks with a stratified bootstrap over seeds (rliable's protocol,
  :func:`sb3_vsimba.plots.stratified_bootstrap`), and the relative difference to the sweep's own V-Simba row on the
  tasks both measured, each task at the step both reached (:func:`relative_difference`), in the caption's colour
  classes (:func:`effect_class`);
- speed: env steps and updates per second from the runs' own logs, SB3's ``Monitor`` files (wall time at each
  episode end) and the logger tables in ``train.log`` (``train/n_updates``, ``time/total_timesteps``), with the
  device SB3 reports there (:func:`read_speed`).

Written here, not taken from rliable or SB3: neither reads a run's logs back, nor knows the paper's numbers.
"""

import argparse
import contextlib
import html
import json
import re
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_vsimba.envs import ENV_IDS, PAPER_TASKS, suite_info
from sb3_vsimba.errors import InputNotFoundError, InvalidValueError
from sb3_vsimba.plots import (
    SWEEP_RUN_FILE,
    Run,
    aggregate_mean,
    algo_label,
    load_runs,
    read_run_args,
    stratified_bootstrap,
    task_label,
)

#: The packaged data file of the paper's numbers.
PAPER_RESULTS_FILE = Path(__file__).resolve().parent / "data" / "paper_results.yaml"

#: A DMC episode's largest return (1000 simulator steps of reward at most 1): Table 1's "Return (1k)".
DMC_MAX_RETURN = 1000.0

#: The name this report gives a relative difference in [-0.01, 0.01], which the caption leaves uncoloured.
NEUTRAL = "neutral"

#: The variant of the reference row, and the rl-zoo algorithm that a plain ``train`` log folder's V-Simba runs have.
REFERENCE, REFERENCE_ALGO = "vsimba", "vsimba_sac"

#: The variant of the compute claim's baseline (DrQ-v2's networks in the same SAC, the paper's Figure 1).
BASELINE = "drqv2"

#: Background colours of the classes in the HTML page.
CLASS_COLOURS: dict[str, str] = {
    "positive": "#cfe8cf",
    NEUTRAL: "#ffffff",
    "mildly negative": "#fdf1c7",
    "damaging": "#f9d4a9",
    "catastrophic": "#f2b1ae",
}

#: Text of a cell that no run measured.
NOT_RUN = "not run"

_N_UPDATES = re.compile(r"^\|\s+n_updates\s+\|\s+(\d+)\s+\|", re.MULTILINE)
_TOTAL_TIMESTEPS = re.compile(r"^\|\s+total_timesteps\s+\|\s+(\d+)\s+\|", re.MULTILINE)
_DEVICE = re.compile(r"^Using (\S+) device$", re.MULTILINE)
_RESUMED_MONITOR = re.compile(r"^monitor_resumed_at_(\d+)$")


# The paper's numbers.


@dataclass(frozen=True)
class PaperCell:
    """One cell of Table 1: ``value ± spread``, and the colour class the paper gives it (``None``: V-Simba's row)."""

    value: float
    spread: float
    effect: str | None


@dataclass(frozen=True)
class PaperRow:
    """A row of Table 1.

    :param variant: the sweep variant that runs it (``sb3_vsimba.sweep.grid.VARIANTS``)
    :param label: its label in the paper
    :param source: where it is printed
    :param cells: a :class:`PaperCell` per column key
    """

    variant: str
    label: str
    source: str
    cells: dict[str, PaperCell]


@dataclass(frozen=True)
class Column:
    """A column of Table 1: its title, the ``PAPER_TASKS`` benchmarks it averages, its task count and metric."""

    key: str
    title: str
    benchmarks: tuple[str, ...]
    tasks: int
    metric: str

    @property
    def env_ids(self) -> tuple[str, ...]:
        """The column's tasks."""
        return tuple(env_id for benchmark in self.benchmarks for env_id in PAPER_TASKS[benchmark])


@dataclass(frozen=True)
class EffectClass:
    """A colour class of the caption: relative differences in ``[low, high)``; above ``low`` when ``high`` is None."""

    name: str
    low: float
    high: float | None


@dataclass(frozen=True)
class PaperCompute:
    """The paper's wall-clock hours per 1M DMC env steps of one variant, on ``device``."""

    variant: str
    label: str
    hours: float
    device: str
    source: str


@dataclass(frozen=True)
class PaperResults:
    """Everything the paper publishes that the report compares with (the contents of the data file)."""

    source: str
    seeds: int
    env_steps: int
    env_steps_source: str
    spread: str
    columns: dict[str, Column]
    classes: tuple[EffectClass, ...]
    rows: tuple[PaperRow, ...]
    compute: tuple[PaperCompute, ...]
    compute_env_steps: int
    compute_setting: str
    path: Path

    def row(self, variant: str) -> PaperRow | None:
        """The Table 1 row of ``variant`` (``None``: not a Table 1 row)."""
        return next((row for row in self.rows if row.variant == variant), None)


def load_paper_results(path: str | Path = PAPER_RESULTS_FILE) -> PaperResults:
    """Read the paper's numbers from the data file.

    :param path: the YAML file (default: the packaged ``sb3_vsimba/data/paper_results.yaml``)
    :return: its contents
    :raises InvalidValueError: for a file without a field the report needs, naming the field
    """
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
        table, compute = data["table1"], data["compute"]
        columns = {
            key: Column(key, str(col["title"]), tuple(col["benchmarks"]), int(col["tasks"]), str(col["metric"]))
            for key, col in table["columns"].items()
        }
        classes = tuple(
            EffectClass(str(c["name"]), float(c["low"]), None if c["high"] is None else float(c["high"]))
            for c in table["classes"]
        )
        rows = tuple(
            PaperRow(
                str(row["variant"]),
                str(row["row"]),
                str(row["source"]),
                {key: PaperCell(float(cell[0]), float(cell[1]), cell[2]) for key, cell in row["cells"].items()},
            )
            for row in table["rows"]
        )
        paper_compute = tuple(
            PaperCompute(str(row["variant"]), str(row["row"]), float(row["hours"]), str(row["device"]), row["source"])
            for row in compute["rows"]
        )
        results = PaperResults(
            source=str(table["source"]),
            seeds=int(table["seeds"]),
            env_steps=int(table["env_steps"]),
            env_steps_source=str(table["env_steps_source"]),
            spread=str(table["spread"]),
            columns=columns,
            classes=classes,
            rows=rows,
            compute=paper_compute,
            compute_env_steps=int(compute["env_steps"]),
            compute_setting=" ".join(str(compute["setting"]).split()),
            path=path,
        )
    except (KeyError, TypeError, IndexError, ValueError, AttributeError) as error:
        raise InvalidValueError(
            f"{path} is not a paper results file: {type(error).__name__}: {error}. Restore the packaged "
            "sb3_vsimba/data/paper_results.yaml."
        ) from None
    for row in results.rows:
        if set(row.cells) != set(columns):
            raise InvalidValueError(f"{path}: row {row.label!r} has columns {sorted(row.cells)}, not {sorted(columns)}")
    return results


def effect_class(relative: float, classes: Sequence[EffectClass]) -> str:
    """The caption's class of a relative difference, :data:`NEUTRAL` in the range the caption leaves uncoloured.

    :param relative: (ablation - V-Simba) / V-Simba
    :param classes: the caption's classes (:attr:`PaperResults.classes`)
    :return: the class's name
    """
    for effect in classes:
        if effect.high is None and relative > effect.low:
            return effect.name
        if effect.high is not None and effect.low <= relative < effect.high:
            return effect.name
    bottom = min(classes, key=lambda effect: effect.low)
    # Below -1 needs a negative score; it is at least as bad as the worst class.
    return bottom.name if relative < bottom.low else NEUTRAL


# The sweep's scores.


def normalised_scores(run: Run) -> np.ndarray:
    """A run's evaluation scores in Table 1's units: DMC return / 1000; success rates (and other returns) as they are.

    :param run: a run read by :func:`sb3_vsimba.plots.read_run`
    :return: one score per evaluation
    """
    if run.metric == "return" and run.env_id in ENV_IDS and suite_info(run.env_id).name == "dmc":
        return run.scores / DMC_MAX_RETURN
    return run.scores


def variant_of(run: Run) -> str:
    """The run's variant; the V-Simba runs of a plain ``sb3-vsimba train`` folder count as :data:`REFERENCE`."""
    return REFERENCE if run.algo == REFERENCE_ALGO else run.algo


@dataclass(frozen=True)
class TaskScore:
    """The final score of one variant on one task.

    :param variant: the variant
    :param env_id: the task
    :param runs: its runs (one per seed)
    :param step: the x-axis point of the final score (env steps when ``x_is_env_steps``)
    :param values: each seed's normalised score at ``step``
    :param value: their mean
    :param low: lower bound of the 95% bootstrap interval over seeds
    :param high: upper bound
    :param x_is_env_steps: whether ``step`` counts env steps
    """

    variant: str
    env_id: str
    runs: tuple[Run, ...]
    step: float
    values: np.ndarray
    value: float
    low: float
    high: float
    x_is_env_steps: bool

    @property
    def seeds(self) -> int:
        """Seeds that entered it."""
        return len(self.runs)

    def at(self, step: float) -> np.ndarray:
        """Each seed's normalised score at ``step`` (linear between evaluations)."""
        return np.array([np.interp(step, run.steps, normalised_scores(run)) for run in self.runs])


def task_score(variant: str, runs: Sequence[Run], cap: float, reps: int = 2000, seed: int = 0) -> TaskScore:
    """Final score of ``variant`` on a task: each seed at the last evaluation every seed reached, at most ``cap``.

    :param variant: the variant
    :param runs: its runs on one task
    :param cap: the paper's final step (1M env steps): a longer run is read there
    :param reps: bootstrap resamples
    :param seed: seed of the bootstrap
    :return: the score
    """
    runs = tuple(runs)
    step = min(min(run.steps[-1] for run in runs), cap)
    values = np.array([np.interp(step, run.steps, normalised_scores(run)) for run in runs])
    value, low, high = stratified_bootstrap([values[:, None]], aggregate_mean, reps=reps, seed=seed)
    x_is_env_steps = all(run.x_is_env_steps for run in runs)
    return TaskScore(
        variant, runs[0].env_id, runs, step, values, float(value[0]), float(low[0]), float(high[0]), x_is_env_steps
    )


@dataclass(frozen=True)
class Aggregate:
    """A Table 1 cell of the sweep: mean over tasks (each the mean over its seeds) with a stratified bootstrap CI.

    :param value: the mean
    :param low: lower bound of the 95% interval
    :param high: upper bound
    :param scores: the tasks that entered it
    """

    value: float
    low: float
    high: float
    scores: tuple[TaskScore, ...]


def aggregate(scores: Sequence[TaskScore], reps: int = 2000, seed: int = 0) -> Aggregate:
    """The mean over tasks of the final scores, with a 95% stratified bootstrap interval (seeds resampled per task).

    :param scores: final scores of one variant, one per task
    :param reps: bootstrap resamples
    :param seed: seed of the bootstrap
    :return: the cell
    """
    value, low, high = stratified_bootstrap(
        [score.values[:, None] for score in scores], aggregate_mean, reps=reps, seed=seed
    )
    return Aggregate(float(value[0]), float(low[0]), float(high[0]), tuple(scores))


def relative_difference(scores: Sequence[TaskScore], reference: Sequence[TaskScore]) -> tuple[float | None, int]:
    """(variant - V-Simba) / V-Simba on the tasks both measured, each task read at the step both reached.

    :param scores: final scores of the variant
    :param reference: final scores of V-Simba
    :return: the relative difference (``None`` when V-Simba's mean is 0 there, or no task is shared) and the number
        of shared tasks
    """
    theirs = {score.env_id: score for score in reference}
    common = [score for score in scores if score.env_id in theirs]
    if not common:
        return None, 0
    ours, base = [], []
    for score in common:
        step = min(score.step, theirs[score.env_id].step)
        ours.append(score.at(step).mean())
        base.append(theirs[score.env_id].at(step).mean())
    reference_mean = float(np.mean(base))
    if reference_mean == 0.0:
        return None, len(common)
    return (float(np.mean(ours)) - reference_mean) / reference_mean, len(common)


# Speed from the runs' logs.


@dataclass(frozen=True)
class RunSpeed:
    """How fast one run trained, from its own logs.

    :param variant: its variant
    :param env_id: its task
    :param seed: its seed
    :param device: the torch device SB3 reported (``Using cuda device``), ``"unknown"`` without a ``train.log``
    :param host: the machine (``sweep_run.json``), ``"unknown"`` outside a sweep
    :param env_steps: env steps measured (agent steps x action repeat)
    :param seconds: wall-clock seconds they took (from the ``Monitor`` files: env creation to the last episode end)
    :param updates: gradient updates in the same span (``None``: ``train.log`` has no ``n_updates`` at that step)
    :param setting: batch size, frame size and action repeat of the run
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

    @property
    def env_steps_per_second(self) -> float:
        """Env steps per wall-clock second."""
        return self.env_steps / self.seconds

    @property
    def updates_per_second(self) -> float | None:
        """Gradient updates per wall-clock second."""
        return None if self.updates is None else self.updates / self.seconds

    @property
    def hours_per_million(self) -> float:
        """Wall-clock hours per 1M env steps at this speed."""
        return 1e6 / self.env_steps_per_second / 3600.0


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
    output of a sweep's run) gives ``train/n_updates`` at logged steps and the device.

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
    devices = _DEVICE.findall(text)
    try:
        host = str(json.loads((folder / SWEEP_RUN_FILE).read_text()).get("host", "unknown"))
    except (OSError, ValueError):
        host = "unknown"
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
        host=host,
        env_steps=agent_steps * repeat,
        seconds=seconds,
        updates=updates_total if updates_known else None,
        setting=_setting(run.path, run.env_id),
    )


# The report.


@dataclass
class Cell:
    """A table cell: lines of text and the class that colours it (``""``: none)."""

    lines: list[str]
    effect: str = ""


@dataclass
class Table:
    """A table of the report, rendered as markdown and as HTML."""

    header: list[str]
    rows: list[list[Cell]]


@dataclass
class Section:
    """A titled section: paragraphs (``**bold**``, ``_italics_`` and ```code``` marked) and tables, in order."""

    title: str
    blocks: list[str | Table] = field(default_factory=list)


def _steps(value: float) -> str:
    """``1280`` -> ``"1.28k"``, ``200000`` -> ``"200k"``, ``1e6`` -> ``"1M"``."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if value >= scale:
            return f"{value / scale:.2f}".rstrip("0").rstrip(".") + suffix
    return f"{value:.0f}"


def _signed(value: float) -> str:
    return f"{value:+.3f}"


def _interval(value: float, low: float, high: float) -> str:
    return f"{value:.3f} [{low:.3f}, {high:.3f}]"


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def partial_label(scores: Sequence[TaskScore], column: Column | None, paper: PaperResults) -> str:
    """What a cell lacks against the paper's: ``"12/18 tasks, 2 seeds, 200k env steps"`` (``""``: nothing).

    :param scores: the cell's tasks
    :param column: its Table 1 column (``None``: a single task)
    :param paper: the paper's numbers (3 seeds, 1M env steps)
    """
    parts = []
    if column is not None and len(scores) < column.tasks:
        parts.append(f"{len(scores)}/{column.tasks} tasks")
    seeds = sorted({score.seeds for score in scores})
    if seeds[0] < paper.seeds:
        parts.append(f"{seeds[0]}-{seeds[-1]} seeds" if len(seeds) > 1 else _plural(seeds[0], "seed"))
    steps = sorted({score.step for score in scores})
    if not all(score.x_is_env_steps for score in scores):
        parts.append(f"{_steps(steps[0])} agent steps (no env steps logged)")
    elif steps[0] < paper.env_steps:
        span = _steps(steps[0]) if len(steps) == 1 else f"{_steps(steps[0])}-{_steps(steps[-1])}"
        parts.append(f"{span} env steps")
    return ", ".join(parts)


def _variant_order(variants: Sequence[str], paper: PaperResults) -> list[str]:
    """V-Simba, the Table 1 rows in the paper's order, then the other variants by name."""
    table = [row.variant for row in paper.rows]
    return sorted(variants, key=lambda v: (table.index(v) if v in table else len(table), v))


class Report:
    """A sweep's scores and speed beside the paper's Table 1 and compute claim.

    :param runs: the sweep's runs (:func:`sb3_vsimba.plots.load_runs`)
    :param paper: the paper's numbers (:func:`load_paper_results`)
    :param reps: bootstrap resamples per interval
    :param seed: seed of the bootstrap (the report is reproducible)
    :param source: the folder read, for the text
    :param status: the sweep's status line (``sb3_vsimba.sweep.state.summary``), if it is a sweep
    :param planned: the variants of the sweep's grid, shown (as not run) before any of their runs has an evaluation
    """

    def __init__(
        self,
        runs: Sequence[Run],
        paper: PaperResults,
        reps: int = 2000,
        seed: int = 0,
        source: str = "",
        status: str | None = None,
        planned: Sequence[str] = (),
    ) -> None:
        self.runs = list(runs)
        self.paper = paper
        self.reps, self.seed = reps, seed
        self.source, self.status = source, status
        groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
        for run in self.runs:
            groups[(variant_of(run), run.env_id)].append(run)
        self.scores: dict[tuple[str, str], TaskScore] = {
            key: task_score(key[0], sorted(group, key=lambda r: (r.seed is None, r.seed or 0, str(r.path))),
                            paper.env_steps, reps, seed)
            for key, group in groups.items()
        }  # fmt: skip
        present = {variant for variant, _ in self.scores}
        self.variants = _variant_order(present | set(planned) | {REFERENCE}, paper)
        self.speeds = [speed for run in self.runs if (speed := read_speed(run)) is not None]

    def label(self, variant: str) -> str:
        """The variant's name in the report: its Table 1 row, else its ``plot`` label."""
        row = self.paper.row(variant)
        return row.label if row else algo_label(variant)

    def column_scores(self, variant: str, column: Column) -> list[TaskScore]:
        """The final scores of ``variant`` on the tasks of ``column`` that it measured."""
        return [self.scores[(variant, env_id)] for env_id in column.env_ids if (variant, env_id) in self.scores]

    def table1_cell(self, variant: str, column: Column) -> Cell:
        """A Table 1 cell: the sweep's value and CI, the paper's, the effect against both V-Simba rows, the label."""
        paper_row, reference = self.paper.row(variant), self.paper.row(REFERENCE)
        paper_cell = paper_row.cells[column.key] if paper_row else None
        scores = self.column_scores(variant, column)
        lines: list[str] = []
        effect = ""
        if scores:
            cell = aggregate(scores, self.reps, self.seed)
            lines.append(f"**{_interval(cell.value, cell.low, cell.high)}**")
        else:
            lines.append(f"**{NOT_RUN}**")
        if paper_cell is not None:
            paper_effect = ""
            if paper_cell.effect is not None and reference is not None:
                rel = (paper_cell.value - reference.cells[column.key].value) / reference.cells[column.key].value
                paper_effect = f" ({_signed(rel)} {paper_cell.effect})"
            lines.append(f"paper {paper_cell.value:.3f} ± {paper_cell.spread:.3f}{paper_effect}")
        else:
            lines.append("paper: not in Table 1")
        if variant != REFERENCE:
            relative, shared = relative_difference(scores, self.column_scores(REFERENCE, column))
            if not scores:
                lines.append(f"vs V-Simba: {NOT_RUN}")
            elif shared == 0:
                lines.append(f"vs V-Simba: V-Simba {NOT_RUN} on these tasks")
            elif relative is None:
                lines.append("vs V-Simba: undefined (V-Simba scores 0)")
            else:
                effect = effect_class(relative, self.paper.classes)
                on = "" if shared == len(scores) else f" on {_plural(shared, 'shared task')}"
                lines.append(f"vs V-Simba: {_signed(relative)} {effect}{on}")
        if scores and reference is not None:
            difference = cell.value - reference.cells[column.key].value
            lines.append(f"vs paper's V-Simba: {_signed(difference)}")
        if scores and (label := partial_label(scores, column, self.paper)):
            lines.append(f"_{label}_")
        return Cell(lines, effect)

    def table1(self, variants: Sequence[str]) -> Table:
        """Table 1's layout for ``variants``."""
        header = ["Row", *(column.title for column in self.paper.columns.values())]
        rows = []
        for variant in variants:
            label = self.label(variant)
            rows.append(
                [Cell([label, f"`{variant}`"])]
                + [self.table1_cell(variant, column) for column in self.paper.columns.values()]
            )
        return Table(header, rows)

    def _task_groups(self) -> list[tuple[str, list[str]]]:
        env_ids = sorted({env_id for _, env_id in self.scores})
        groups = [
            (column.title, [env_id for env_id in column.env_ids if env_id in env_ids])
            for column in self.paper.columns.values()
            if column.key != "all"
        ]
        in_table = {env_id for _, ids in groups for env_id in ids}
        groups.append(("Other tasks (not in Table 1)", [env_id for env_id in env_ids if env_id not in in_table]))
        return [(title, ids) for title, ids in groups if ids]

    def per_task(self, env_ids: Sequence[str]) -> Table:
        """Final score per task and variant; a variant whose CI lies above V-Simba's is flagged."""
        header = ["Task", *(self.label(variant) for variant in self.variants), "CI above V-Simba's"]
        rows = []
        for env_id in env_ids:
            reference = self.scores.get((REFERENCE, env_id))
            cells = [Cell([task_label(env_id)])]
            flagged = []
            for variant in self.variants:
                score = self.scores.get((variant, env_id))
                if score is None:
                    cells.append(Cell([NOT_RUN]))
                    continue
                lines = [_interval(score.value, score.low, score.high)]
                lines.append(partial_label([score], None, self.paper) or _plural(score.seeds, "seed"))
                effect = ""
                if variant != REFERENCE and reference is not None and reference.high < score.low:
                    flagged.append(self.label(variant))
                    lines.append("**CI above V-Simba's**")
                    effect = "positive"
                cells.append(Cell(lines, effect))
            cells.append(Cell([", ".join(flagged) if flagged else "none"]))
            rows.append(cells)
        return Table(header, rows)

    def compute(self) -> tuple[Table, list[str]]:
        """Speed per variant and device, beside the paper's hours, and the V-Simba / DrQ-v2 ratio per device."""
        groups: dict[tuple[str, str], list[RunSpeed]] = defaultdict(list)
        for speed in self.speeds:
            groups[(speed.variant, f"{speed.device} on {speed.host}")].append(speed)
        paper = {row.variant: row for row in self.paper.compute}
        header = ["Variant", "Device", "Runs", "Env steps/s", "Updates/s", "Hours per 1M env steps", "Setting", "Paper"]
        rows = []
        for variant in self.variants:
            devices = sorted(device for v, device in groups if v == variant)
            claim = paper.get(variant)
            paper_text = f"{claim.hours:g} h on {claim.device}" if claim else "-"
            if not devices:
                rows.append([Cell([self.label(variant)]), Cell([NOT_RUN]), Cell(["0"])] + [Cell([NOT_RUN])] * 4
                            + [Cell([paper_text])])  # fmt: skip
                continue
            for device in devices:
                speeds = groups[(variant, device)]
                steps, seconds = sum(s.env_steps for s in speeds), sum(s.seconds for s in speeds)
                known = [s for s in speeds if s.updates is not None]
                updates = (
                    f"{sum(s.updates for s in known) / sum(s.seconds for s in known):.3g}"  # type: ignore[misc]
                    + ("" if len(known) == len(speeds) else f" ({len(known)} of {len(speeds)} runs)")
                    if known
                    else "not logged"
                )
                rows.append(
                    [
                        Cell([self.label(variant)]),
                        Cell([device]),
                        Cell([str(len(speeds))]),
                        Cell([f"{steps / seconds:.3g}"]),
                        Cell([updates]),
                        Cell([f"{1e6 / (steps / seconds) / 3600:.3g}"]),
                        Cell(sorted({s.setting for s in speeds})),
                        Cell([paper_text]),
                    ]
                )
        notes = []
        if REFERENCE in paper and BASELINE in paper:
            claimed = paper[REFERENCE].hours / paper[BASELINE].hours
            notes.append(
                f"The paper: {paper[REFERENCE].hours:g} h / {paper[BASELINE].hours:g} h = {claimed:.3f} "
                f"(V-Simba / DrQ-v2; V-Simba's hours on {paper[REFERENCE].device})."
            )
        measured = []
        for device in sorted({device for _, device in groups}):
            ratio = speed_ratio(groups.get((REFERENCE, device), []), groups.get((BASELINE, device), []))
            if ratio is not None:
                value, tasks = ratio
                measured.append(
                    f"This sweep on {device}: V-Simba / DrQ-v2 hours per 1M env steps = {value:.3f} "
                    f"(over {_plural(tasks, 'task')} both ran there)."
                )
        notes += measured
        if not measured:
            notes.append(
                f"This sweep: V-Simba / DrQ-v2 {NOT_RUN} (needs runs of both `{REFERENCE}` and `{BASELINE}` on one "
                "device)."
            )
        return Table(header, rows), notes

    def sections(self) -> list[Section]:
        """The report's content."""
        paper = self.paper
        intro = Section("Reproducing the paper: this sweep beside its published numbers")
        read = f"Read from `{self.source}`: " if self.source else ""
        intro.blocks.append(
            f"{read}{_plural(len(self.runs), 'run')} with evaluations, "
            f"{_plural(len({k[1] for k in self.scores}), 'task')}, variants "
            + (", ".join(f"`{v}`" for v in self.variants if any(k[0] == v for k in self.scores)) or NOT_RUN)
            + "."
            + (f" Sweep status: {self.status}." if self.status else "")
        )
        intro.blocks.append(
            "Scores are in the paper's units: DMC return / 1000, success rate on Adroit and Meta-World. A task's final "
            "score is each seed's score at the last evaluation all its seeds reached (at most "
            f"{_steps(paper.env_steps)} env steps, the paper's budget), averaged over seeds. Intervals are 95% "
            f"percentile bootstrap intervals over seeds ({self.reps} resamples, seed {self.seed}; stratified by task "
            "in Table 1), so the report is "
            "reproducible."
        )
        table1 = Section("Table 1: ablations")
        table1.blocks.append(
            f"The paper's {paper.source}, row by row, beside this sweep. Each cell: **this sweep's mean over the "
            "column's tasks [95% CI]**; the paper's value ± spread (with its "
            "relative difference to the paper's V-Simba row and the paper's colour class); `vs V-Simba`: the "
            "relative difference (row - V-Simba) / V-Simba to this sweep's own V-Simba row, on the tasks both ran, "
            "each task at the step both reached, and its class; `vs paper's V-Simba`: this sweep's value minus the "
            "paper's V-Simba value; in italics, what the cell has less of than the paper's "
            f"({paper.seeds} seeds, {_steps(paper.env_steps)} env steps, every task of the column). A cell without "
            f"runs reads **{NOT_RUN}**."
        )
        table1.blocks.append(
            "Classes of the relative difference (the paper's caption): positive (> 0.01), mildly negative "
            "[-0.05, -0.01), damaging [-0.1, -0.05), catastrophic [-1.0, -0.1); the caption leaves [-0.01, 0.01] "
            f"uncoloured, called **{NEUTRAL}** here. The paper's ±: {paper.spread}."
        )
        rows = [REFERENCE, *(row.variant for row in paper.rows if row.variant != REFERENCE)]
        table1.blocks.append(self.table1(rows))
        table1.blocks.append(
            "All (29) is the mean over every task measured (the paper's V-Simba row equals its three columns weighted "
            "by their task counts, 0.549; its ablation rows' All values lie 0.009-0.013 above that weighted mean, "
            "which the paper does not explain)."
        )
        others = [v for v in self.variants if paper.row(v) is None and any(k[0] == v for k in self.scores)]
        if others:
            table1.blocks.append("Variants of this sweep outside Table 1, in the same layout:")
            table1.blocks.append(self.table1(others))
        tasks = Section("Per task: final score per variant")
        tasks.blocks.append(
            "Mean over seeds [95% bootstrap CI over seeds], then the seeds (and the step when it is before "
            f"{_steps(paper.env_steps)} env steps). A variant whose interval lies entirely above V-Simba's is "
            "flagged: there the ablation beat V-Simba beyond the seeds' spread."
        )
        groups = self._task_groups()
        if not groups:
            tasks.blocks.append(f"No task has an evaluation yet: {NOT_RUN}.")
        for title, env_ids in groups:
            tasks.blocks.append(f"**{title}**")
            tasks.blocks.append(self.per_task(env_ids))
        compute = Section("Compute: wall-clock per 1M env steps")
        compute.blocks.append(
            "From each run's own logs: SB3's `Monitor` files (wall time at each episode end, counted from the env's "
            "creation, evaluations included) and the logger tables in `train.log` (`train/n_updates` at the same "
            "step; `Using <device> device`). Env steps = agent steps x action repeat. Runs are pooled per variant "
            "and device (total env steps / total seconds). Speed depends on the setting: the paper's hours are for "
            f"{paper.compute_setting}; a sweep with another setting is not comparable in absolute terms, only in "
            "the ratio of two variants on the same device and setting."
        )
        table, notes = self.compute()
        compute.blocks.append(table)
        compute.blocks += notes
        return [intro, table1, tasks, compute]

    def markdown(self) -> str:
        """The report as markdown (``report.md``)."""
        lines: list[str] = []
        for index, section in enumerate(self.sections()):
            lines += ["#" * (1 if index == 0 else 2) + " " + section.title, ""]
            for block in section.blocks:
                if isinstance(block, Table):
                    lines.append("| " + " | ".join(block.header) + " |")
                    lines.append("|" + "---|" * len(block.header))
                    for row in block.rows:
                        lines.append("| " + " | ".join(_md_cell(cell) for cell in row) + " |")
                else:
                    lines.append(block)
                lines.append("")
        return "\n".join(lines).rstrip() + "\n"

    def html(self) -> str:
        """The report as a standalone HTML page (``report.html``), cells coloured by class."""
        styles = "".join(
            f"td.{_css(name)}{{background:{colour}}}" for name, colour in CLASS_COLOURS.items() if name != NEUTRAL
        )
        body = []
        for index, section in enumerate(self.sections()):
            tag = "h1" if index == 0 else "h2"
            body.append(f"<{tag}>{_inline(section.title)}</{tag}>")
            for block in section.blocks:
                if isinstance(block, Table):
                    head = "".join(f"<th>{_inline(text)}</th>" for text in block.header)
                    rows = "".join(
                        "<tr>"
                        + "".join(
                            f'<td class="{_css(cell.effect)}">' + "<br>".join(map(_inline, cell.lines)) + "</td>"
                            if cell.effect
                            else "<td>" + "<br>".join(map(_inline, cell.lines)) + "</td>"
                            for cell in row
                        )
                        + "</tr>"
                        for row in block.rows
                    )
                    body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
                else:
                    body.append(f"<p>{_inline(block)}</p>")
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>sb3-vsimba report</title><style>'
            "body{font-family:sans-serif;max-width:90em;margin:2em auto;line-height:1.4}"
            "table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;padding:.3em .5em;"
            "vertical-align:top;font-size:.9em}th{background:#eee}"
            f"{styles}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
        )

    def write(self, out_dir: str | Path) -> list[Path]:
        """Write ``report.md`` and ``report.html`` into ``out_dir`` (created).

        :return: the files written
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        markdown, page = out_dir / "report.md", out_dir / "report.html"
        markdown.write_text(self.markdown())
        page.write_text(self.html())
        return [markdown, page]


def speed_ratio(reference: Sequence[RunSpeed], baseline: Sequence[RunSpeed]) -> tuple[float, int] | None:
    """V-Simba's hours per 1M env steps over DrQ-v2's, pooled over the tasks both ran (``None``: none shared).

    :param reference: V-Simba's runs on one device
    :param baseline: DrQ-v2's runs on the same device
    :return: the ratio and the number of shared tasks
    """
    tasks = {s.env_id for s in reference} & {s.env_id for s in baseline}
    if not tasks:
        return None

    def hours(speeds: Sequence[RunSpeed]) -> float:
        chosen = [s for s in speeds if s.env_id in tasks]
        return sum(s.seconds for s in chosen) / sum(s.env_steps for s in chosen)

    return hours(reference) / hours(baseline), len(tasks)


def _md_cell(cell: Cell) -> str:
    return "<br>".join(line.replace("|", "\\|") for line in cell.lines)


def _css(name: str) -> str:
    return name.replace(" ", "-")


def _inline(text: str) -> str:
    """Markdown's ``**bold**``, ``_italics_`` and ```code``` as HTML, the rest escaped."""
    text = html.escape(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)
    text = re.sub(r"`(.+?)`", r"<code>\1</code>", text)
    return re.sub(r"(?<![\w/])_(.+?)_(?![\w/])", r"<i>\1</i>", text)


def report_sweep(
    sweep_dir: str | Path,
    out_dir: str | Path | None = None,
    reps: int = 2000,
    seed: int = 0,
    paper_results: str | Path = PAPER_RESULTS_FILE,
) -> list[Path]:
    """Read a sweep (or any ``sb3-vsimba train -f`` folder) and write ``report.md`` and ``report.html``.

    Works on a partial sweep: runs without an evaluation yet are left out, a missing variant or task reads
    :data:`NOT_RUN`.

    :param sweep_dir: the sweep's ``--storage`` folder
    :param out_dir: output folder (default: ``sweep_dir``)
    :param reps: bootstrap resamples per interval
    :param seed: seed of the bootstrap
    :param paper_results: the paper's numbers (default: the packaged data file)
    :return: the files written
    :raises InputNotFoundError: when ``sweep_dir`` is neither a sweep nor a folder with evaluations
    """
    from sb3_vsimba.sweep.state import SWEEP_FILE, read_sweep, summary, sweep_status

    sweep_dir = Path(sweep_dir)
    if reps < 1:
        raise InvalidValueError(f"--reps must be at least 1, got {reps}")
    paper = load_paper_results(paper_results)
    is_sweep = (sweep_dir / SWEEP_FILE).is_file()
    try:
        runs = load_runs(sweep_dir, progress=False)
    except InputNotFoundError:
        if not is_sweep:
            raise
        runs = []  # a sweep before its first evaluation: every cell reads "not run"
    status, planned = None, []
    if is_sweep:
        status = summary(sweep_status(sweep_dir)).split(";")[0]
        planned = sorted({str(run["variant"]) for run in read_sweep(sweep_dir)["runs"] if "variant" in run})
    report = Report(runs, paper, reps=reps, seed=seed, source=str(sweep_dir), status=status, planned=planned)
    return report.write(sweep_dir if out_dir is None else out_dir)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sb3-vsimba report",
        description="Set a sweep's results beside the paper's: Table 1 (ablations) with bootstrap CIs, relative "
        "differences and the paper's colour classes, final scores per task, and wall-clock per 1M env steps "
        "against the paper's compute claim. Writes report.md and report.html; works on a partial sweep.",
    )
    parser.add_argument("sweep_dir", help="the --storage folder of `sb3-vsimba sweep` (or a `train -f` folder)")
    parser.add_argument("--out", help="output folder of report.md and report.html (default: SWEEP_DIR)")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples per confidence interval")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    return parser


def report(argv: Sequence[str] | None = None) -> list[Path]:
    """``sb3-vsimba report SWEEP_DIR [--out DIR]``.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    :return: the files written
    """
    args = _parser().parse_args(argv)
    written = report_sweep(args.sweep_dir, args.out, reps=args.reps, seed=args.seed)
    for path in written:
        print(path)
    return written


__all__ = [
    "BASELINE",
    "NEUTRAL",
    "NOT_RUN",
    "PAPER_RESULTS_FILE",
    "REFERENCE",
    "Aggregate",
    "Column",
    "EffectClass",
    "PaperCell",
    "PaperCompute",
    "PaperResults",
    "PaperRow",
    "Report",
    "RunSpeed",
    "TaskScore",
    "aggregate",
    "effect_class",
    "load_paper_results",
    "normalised_scores",
    "partial_label",
    "read_speed",
    "relative_difference",
    "report",
    "report_sweep",
    "speed_ratio",
    "task_score",
    "variant_of",
]
