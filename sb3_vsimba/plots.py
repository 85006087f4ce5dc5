"""Learning curves, benchmark aggregates and a table of final scores from rl-zoo log folders (``sb3-vsimba plot``).

A log folder holds one run per ``<algo>/<env>_<n>/`` sub-folder with SB3's ``evaluations.npz`` (written by
:class:`~sb3_vsimba.callbacks.VSimbaEvalCallback`, which adds the ``env_steps`` x-axis) and rl-zoo's
``<env>/args.yml`` (algorithm, env id, seed). Each evaluation scores a run by its mean over the evaluation
episodes: the return on DMC, the success rate on Adroit and Meta-World (the paper's metrics).

Figures follow the paper's: per-task curves of the mean over seeds with a 95% bootstrap confidence band,
algorithms side by side; per benchmark (DMC Medium, DMC Hard, Meta-World, Adroit) the mean and the IQM over
tasks and seeds with stratified bootstrap bands (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice"). The aggregates are rliable's (``rliable.metrics.aggregate_mean`` / ``aggregate_iqm``); the bootstrap
is written here with NumPy, vectorised over evaluation points, because ``rliable.library`` depends on ``arch``,
whose 7.x releases fail to import under pandas 3 and whose 8.x releases dropped the ``random_state`` argument
rliable passes.
"""

import csv
import io
import json
import math
import warnings
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import yaml
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter
from scipy.stats import trim_mean
from tqdm.auto import tqdm

from sb3_vsimba.envs import PAPER_TASKS
from sb3_vsimba.errors import InputNotFoundError, InvalidValueError

#: Benchmarks of the paper, in the order of its figures.
BENCHMARK_TITLES: dict[str, str] = {
    "dmc-medium": "DMC Medium",
    "dmc-hard": "DMC Hard",
    "adroit": "Adroit (sparse)",
    "metaworld": "Meta-World",
}
#: The group of tasks outside the paper's benchmarks (e.g. the demo tasks): per-task curves only.
OTHER = "other"
#: Display names of rl-zoo algorithm names.
ALGO_LABELS: dict[str, str] = {
    "vsimba_sac": "V-Simba",
    "sac": "SAC (SB3 CnnPolicy)",
    # `sb3-vsimba sweep` variants (sb3_vsimba.sweep.grid.VARIANTS); Table 1 rows by letter.
    "vsimba": "V-Simba",
    "drqv2": "DrQ-v2 networks",
    "impala": "IMPALA encoder",
    "no-ln": "(a) no LayerNorm",
    "no-input-norm": "(b) no input norm",
    "ln-no-affine": "(c) LayerNorm w/o affine",
    "no-residual": "(d) no residual",
    "no-wd": "(e) no weight decay",
    "mse-critic": "(f) MSE critic",
    "no-reward-scaling": "(g) no reward scaling",
}
#: Success criteria of ``sb3-vsimba plot --success``: the paper's (success at any step of the episode), and the
#: sustained one of the DrM / VRL3 Adroit evaluation code (``VSimbaEvalCallback`` records both on Adroit).
SUCCESS_CRITERIA: dict[str, str] = {
    "any": "an episode succeeds if the goal was reached at any step",
    "sustained": "an episode succeeds if the goal held on more than 25 env steps (20 for pen), DrM's and VRL3's "
    "criterion",
}
#: The state file a sweep writes into each run's ``-f`` folder (``sb3_vsimba.sweep.state.RUN_FILE``).
SWEEP_RUN_FILE = "sweep_run.json"

_BENCHMARK_OF = {env_id: benchmark for benchmark, env_ids in PAPER_TASKS.items() for env_id in env_ids}


@dataclass(frozen=True)
class Run:
    """The evaluations of one training run.

    :param algo: rl-zoo algorithm name
    :param env_id: gymnasium id of the task
    :param seed: training seed (``None`` when unknown)
    :param path: the run folder
    :param steps: x-axis of the evaluations, environment steps (agent steps for logs without ``env_steps``)
    :param scores: score of each evaluation: mean success rate when the run reports success, else mean return
    :param metric: ``"success rate"`` or ``"return"``
    :param x_is_env_steps: whether ``steps`` are environment steps (``env_steps`` was logged)
    :param sustained: whether ``scores`` are the sustained success rate (:data:`SUCCESS_CRITERIA`)
    """

    algo: str
    env_id: str
    seed: int | None
    path: Path
    steps: np.ndarray
    scores: np.ndarray
    metric: str
    x_is_env_steps: bool
    sustained: bool = False


@dataclass(frozen=True)
class Estimate:
    """A statistic along the x-axis with its bootstrap confidence interval.

    :param steps: x-axis points
    :param value: the statistic at each point
    :param low: lower confidence bound
    :param high: upper confidence bound
    :param runs: runs per task that entered it
    """

    steps: np.ndarray
    value: np.ndarray
    low: np.ndarray
    high: np.ndarray
    runs: tuple[int, ...]


class _RunArgsLoader(yaml.SafeLoader):
    """Reads rl-zoo's ``args.yml``, which it dumps as a tagged ``OrderedDict``, without executing tags."""


_RunArgsLoader.add_constructor(
    "tag:yaml.org,2002:python/object/apply:collections.OrderedDict",
    lambda loader, node: dict(loader.construct_sequence(node.value[0], deep=True)),
)


def read_run_args(path: str | Path) -> dict[str, Any]:
    """The command-line arguments of an rl-zoo run (its ``<run>/<env>/args.yml``) as a dict.

    :param path: the ``args.yml`` file
    :return: the arguments
    """
    with Path(path).open() as file:
        return yaml.load(file, Loader=_RunArgsLoader)


def task_label(env_id: str) -> str:
    """``"vsimba/dmc-cheetah-run-v0"`` -> ``"cheetah-run"``: the id without namespace, suite and version.

    :param env_id: a gymnasium id
    :return: the short label
    """
    name = env_id.split("/")[-1]
    for suite in ("dmc-", "metaworld-", "adroit-"):
        name = name.removeprefix(suite)
    return name.removesuffix("-v0")


def algo_label(algo: str) -> str:
    """Display name of an algorithm.

    :param algo: the rl-zoo algorithm name, e.g. ``"vsimba_sac"``
    :return: the name shown in figures and tables
    """
    return ALGO_LABELS.get(algo, algo)


def benchmark_of(env_id: str) -> str:
    """The paper benchmark of a task (a key of ``PAPER_TASKS``), or :data:`OTHER`.

    :param env_id: a gymnasium id
    :return: the benchmark's key
    """
    return _BENCHMARK_OF.get(env_id, OTHER)


def read_run(npz_path: Path, success: str = "any") -> Run | None:
    """Read one run from its ``evaluations.npz`` and rl-zoo's ``args.yml`` beside it.

    :param npz_path: path of an ``evaluations.npz``
    :param success: ``"any"`` or ``"sustained"`` (:data:`SUCCESS_CRITERIA`; runs without the sustained record
        keep success at any step)
    :return: the run, ``None`` when it has no evaluation yet
    """
    if success not in SUCCESS_CRITERIA:
        raise ValueError(f"success must be one of {', '.join(SUCCESS_CRITERIA)}, got {success!r}")
    sustained = False
    run_dir = npz_path.parent
    with np.load(npz_path) as data:
        if len(data["timesteps"]) == 0:
            return None
        x_is_env_steps = "env_steps" in data
        if x_is_env_steps:
            steps = np.asarray(data["env_steps"], dtype=np.float64)
        else:
            warnings.warn(f"{npz_path} has no env_steps (not written by VSimbaEvalCallback): plotting agent steps")
            steps = np.asarray(data["timesteps"], dtype=np.float64)
        if success == "sustained" and "sustained_successes" in data and len(data["sustained_successes"]) == len(steps):
            scores, metric = np.asarray(data["sustained_successes"], dtype=np.float64).mean(axis=1), "success rate"
            sustained = True
        elif "successes" in data and len(data["successes"]) == len(steps):
            scores, metric = np.asarray(data["successes"], dtype=np.float64).mean(axis=1), "success rate"
        else:
            scores, metric = np.asarray(data["results"], dtype=np.float64).mean(axis=1), "return"
    args_files = sorted(run_dir.glob("*/args.yml"))
    if args_files:
        args = read_run_args(args_files[0])
        algo, env_id, seed = args["algo"], args["env"], args.get("seed")
    else:
        # Not an rl-zoo run folder: <algo>/<env>_<n>/ names are the best information left.
        algo, env_id, seed = run_dir.parent.name, run_dir.name.rsplit("_", 1)[0], None
    # A run of `sb3-vsimba sweep` is named by its variant (several variants share an rl-zoo algorithm).
    sweep_run = run_dir.parent.parent / SWEEP_RUN_FILE
    if sweep_run.is_file():
        algo = json.loads(sweep_run.read_text()).get("variant", algo)
    return Run(algo, str(env_id), seed, run_dir, steps, scores, metric, x_is_env_steps, sustained)


def load_runs(log_dir: str | Path, progress: bool = True, success: str = "any") -> list[Run]:
    """Every run under ``log_dir`` (searched recursively for ``evaluations.npz``).

    :param log_dir: an rl-zoo log folder (``-f`` of ``sb3-vsimba train``)
    :param progress: show a progress bar
    :param success: success criterion, a key of :data:`SUCCESS_CRITERIA`
    :return: the runs
    :raises InputNotFoundError: (a ``FileNotFoundError``) when the folder holds no evaluation
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise InputNotFoundError(f"{log_dir} is not a folder: pass the log folder given to `sb3-vsimba train -f`")
    files = sorted(log_dir.rglob("evaluations.npz"))
    # No bar without files: an empty folder's error is then the only output.
    bar = tqdm(files, desc="reading runs", disable=not progress or not files)
    runs = [run for path in bar if (run := read_run(path, success))]
    if not runs:
        raise InputNotFoundError(
            f"No evaluations.npz with evaluations under {log_dir}: train with evaluation on "
            "(`sb3-vsimba train --eval-freq N`, N > 0) and let it reach the first evaluation."
        )
    return runs


def common_grid(runs: Iterable[Run]) -> np.ndarray:
    """The evaluation points of ``runs`` between the latest first and the earliest last evaluation.

    Inside that range every run is interpolated between two of its own evaluations, never extrapolated.

    :param runs: the runs of one task
    :return: the common x-axis points
    """
    runs = list(runs)
    start, end = max(run.steps[0] for run in runs), min(run.steps[-1] for run in runs)
    points = np.unique(np.concatenate([run.steps for run in runs]))
    return points[(points >= start) & (points <= end)]


def interpolate(runs: Sequence[Run], grid: np.ndarray) -> np.ndarray:
    """Scores of ``runs`` on ``grid``, linear between evaluations.

    :param runs: the runs of one task
    :param grid: x-axis points inside every run's range (:func:`common_grid`)
    :return: ``(len(runs), len(grid))`` scores
    """
    return np.stack([np.interp(grid, run.steps, run.scores) for run in runs])


def aggregate_mean(per_task: Sequence[np.ndarray]) -> np.ndarray:
    """Mean over runs of each task, then over tasks: rliable's ``aggregate_mean`` for every leading index and point.

    :param per_task: one array per task, ``(..., runs, points)``
    :return: ``(..., points)``
    """
    return np.mean([scores.mean(axis=-2) for scores in per_task], axis=0)


def aggregate_iqm(per_task: Sequence[np.ndarray]) -> np.ndarray:
    """Interquartile mean of all runs of all tasks: rliable's ``aggregate_iqm`` for every leading index and point.

    :param per_task: one array per task, ``(..., runs, points)``
    :return: ``(..., points)``
    """
    return trim_mean(np.concatenate(per_task, axis=-2), 0.25, axis=-2)


STATISTICS: dict[str, Callable[[Sequence[np.ndarray]], np.ndarray]] = {"Mean": aggregate_mean, "IQM": aggregate_iqm}


def stratified_bootstrap(
    per_task: Sequence[np.ndarray],
    statistic: Callable[[Sequence[np.ndarray]], np.ndarray],
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    block: int = 250,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile confidence interval of ``statistic`` by resampling runs with replacement within each task.

    With one task this is the ordinary bootstrap over seeds.

    :param per_task: one ``(runs, points)`` array per task (run counts may differ)
    :param statistic: maps arrays ``(reps, runs, points)`` per task to ``(reps, points)``
    :param reps: bootstrap resamples
    :param confidence: coverage of the interval
    :param seed: seed of the resampling (results are reproducible)
    :param block: resamples drawn at once (bounds memory)
    :return: the statistic on the data, the lower and the upper bound, each ``(points,)``
    """
    if reps < 1 or not 0.0 < confidence < 1.0:
        raise InvalidValueError(f"Need reps >= 1 and 0 < confidence < 1, got reps={reps}, confidence={confidence}")
    rng = np.random.default_rng(seed)
    point = statistic([scores[None] for scores in per_task])[0]
    resampled = []
    for start in range(0, reps, block):
        size = min(block, reps - start)
        draws = [scores[rng.integers(0, len(scores), size=(size, len(scores)))] for scores in per_task]
        resampled.append(statistic(draws))
    tail = 50.0 * (1.0 - confidence)
    low, high = np.percentile(np.concatenate(resampled), [tail, 100.0 - tail], axis=0)
    return point, low, high


def _by(runs: Iterable[Run], *keys: str) -> dict[tuple, list[Run]]:
    groups: dict[tuple, list[Run]] = defaultdict(list)
    for run in runs:
        groups[tuple(getattr(run, key) for key in keys)].append(run)
    return {
        key: sorted(group, key=lambda run: (run.seed is None, run.seed or 0, str(run.path)))
        for key, group in groups.items()
    }


def task_estimate(runs: Sequence[Run], reps: int = 2000, seed: int = 0) -> Estimate:
    """Mean over the seeds of one algorithm on one task, with its 95% bootstrap interval, along the x-axis.

    :param runs: the runs (seeds) of one algorithm on one task
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: the estimate
    """
    grid = common_grid(runs)
    value, low, high = stratified_bootstrap([interpolate(runs, grid)], aggregate_mean, reps=reps, seed=seed)
    return Estimate(grid, value, low, high, (len(runs),))


def benchmark_estimate(
    runs_by_task: Sequence[Sequence[Run]], statistic: str, reps: int = 2000, seed: int = 0
) -> Estimate:
    """Mean or IQM over the tasks and seeds of one algorithm, with a stratified bootstrap interval.

    :param runs_by_task: the runs of each task
    :param statistic: ``"Mean"`` or ``"IQM"``
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: the estimate
    """
    grid = common_grid(run for runs in runs_by_task for run in runs)
    per_task = [interpolate(runs, grid) for runs in runs_by_task]
    value, low, high = stratified_bootstrap(per_task, STATISTICS[statistic], reps=reps, seed=seed)
    return Estimate(grid, value, low, high, tuple(len(runs) for runs in runs_by_task))


def _colors(algos: Sequence[str]) -> dict[str, str]:
    palette = matplotlib.colormaps["tab10"].colors
    return {algo: matplotlib.colors.to_hex(palette[index % len(palette)]) for index, algo in enumerate(algos)}


def _draw(ax: Axes, estimate: Estimate, color: str, label: str) -> None:
    ax.plot(estimate.steps, estimate.value, color=color, label=label, linewidth=1.8)
    ax.fill_between(estimate.steps, estimate.low, estimate.high, color=color, alpha=0.2, linewidth=0)


def _plural(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def _style(ax: Axes, title: str, ylabel: str, x_is_env_steps: bool) -> None:
    if ylabel == "success rate":
        ax.set_ylim(-0.03, 1.03)
    ax.set_title(title)
    ax.set_ylabel(ylabel)
    ax.set_xlabel("environment steps" if x_is_env_steps else "steps")
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.grid(alpha=0.3)
    ax.spines[["top", "right"]].set_visible(False)


def _format(value: float, metric: str) -> str:
    return f"{value:.2f}" if metric == "success rate" else f"{value:.1f}"


def _cell(estimate: Estimate, metric: str) -> str:
    return (
        f"{_format(estimate.value[-1], metric)} "
        f"[{_format(estimate.low[-1], metric)}, {_format(estimate.high[-1], metric)}]"
    )


def suite_curves_figure(
    panels: Mapping[str, Mapping[str, Estimate]],
    tasks: Mapping[str, int] | None = None,
    ylabel: str = "score",
    x_is_env_steps: bool = True,
    title: str = "Mean over tasks and seeds, 95% stratified bootstrap CI",
) -> Figure:
    """Aggregate learning curves, one panel per suite: each curve's value and its confidence band.

    ``sb3-vsimba report`` draws its suites' curves with it (Table 1's units, one curve per variant).

    :param panels: panel title -> curve name -> its estimate (e.g. :func:`benchmark_estimate`); drawn in order, a
        name in the same colour in every panel
    :param tasks: panel title -> the suite's task count: the legend then reads ``"name (2/18 tasks)"``, the tasks
        that entered each curve
    :param ylabel: the y-axis label
    :param x_is_env_steps: whether the x-axis counts env steps
    :param title: the figure's title
    :return: the figure (Agg canvas): one line and one band per curve, in the order given
    """
    names = list(dict.fromkeys(name for curves in panels.values() for name in curves))
    colors = _colors(names)
    figure = Figure(figsize=(max(4.6 * len(panels), 7.5), 3.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, max(len(panels), 1), squeeze=False)
    for ax, (panel, curves) in zip(axes.flat, panels.items(), strict=False):
        for name, estimate in curves.items():
            label = name if tasks is None else f"{name} ({len(estimate.runs)}/{tasks[panel]} tasks)"
            _draw(ax, estimate, colors[name], label)
        _style(ax, panel, ylabel, x_is_env_steps)
        ax.legend(fontsize="small", frameon=False)
    figure.suptitle(title)
    return figure


@dataclass(frozen=True)
class PaperBar:
    """One row of :func:`paper_bars_figure`: a value with its interval beside the paper's value and spread.

    :param label: the row's name
    :param value: the measured value (``None``: not measured)
    :param low: lower bound of its interval
    :param high: upper bound
    :param paper_value: the paper's value (``None``: the paper has none)
    :param paper_spread: the paper's ± (drawn as an error bar)
    """

    label: str
    value: float | None
    low: float | None
    high: float | None
    paper_value: float | None
    paper_spread: float | None


#: The legend labels of :func:`paper_bars_figure`'s two bar series.
MEASURED_LABEL, PAPER_LABEL = "this sweep [95% CI]", "paper ± its spread"


def paper_bars_figure(panels: Mapping[str, Sequence[PaperBar]], title: str, xlabel: str = "score") -> Figure:
    """Horizontal bars, one panel per column: each row's measured value and CI beside the paper's value.

    ``sb3-vsimba report`` draws Table 1 with it. A row not measured has no measured bar and reads "not run".

    :param panels: panel title -> its rows, top to bottom (every panel the same rows)
    :param title: the figure's title
    :param xlabel: the x-axis label
    :return: the figure (Agg canvas); each panel's two ``BarContainer`` are labelled :data:`MEASURED_LABEL` and
        :data:`PAPER_LABEL`, one bar per row (length 0 where the value is missing), the first row on top
    """
    rows = max((len(bars) for bars in panels.values()), default=0)
    figure = Figure(figsize=(3.4 * max(len(panels), 1) + 2.4, 0.5 * rows + 1.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, max(len(panels), 1), squeeze=False, sharey=True)
    measured_color, paper_color = _colors(["measured", "paper"]).values()
    height = 0.38
    for index, (ax, (panel, bars)) in enumerate(zip(axes.flat, panels.items(), strict=False)):
        y = np.arange(len(bars), dtype=np.float64)
        values = np.array([np.nan if bar.value is None else bar.value for bar in bars])
        lows = np.array([np.nan if bar.low is None else bar.low for bar in bars])
        highs = np.array([np.nan if bar.high is None else bar.high for bar in bars])
        errors = np.nan_to_num(np.stack([values - lows, highs - values]))
        values = np.nan_to_num(values)
        ax.barh(y - height / 2, values, height, xerr=errors, color=measured_color, label=MEASURED_LABEL,
                error_kw={"elinewidth": 1, "capsize": 2})  # fmt: skip
        ax.barh(y + height / 2, [bar.paper_value or 0.0 for bar in bars], height,
                xerr=[bar.paper_spread or 0.0 for bar in bars], color=paper_color, alpha=0.55, label=PAPER_LABEL,
                error_kw={"elinewidth": 1, "capsize": 2})  # fmt: skip
        for position, bar in zip(y, bars, strict=True):
            if bar.value is None:
                ax.text(0.01, position - height / 2, "not run", va="center", fontsize="x-small", color="0.35")
        ax.set_title(panel)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
        ax.spines[["top", "right"]].set_visible(False)
        if index == 0:
            ax.set_yticks(y, [bar.label for bar in bars])
            ax.invert_yaxis()  # the axes share y: once for all
            figure.legend(loc="outside lower center", ncols=2, fontsize="small", frameon=False)
    figure.suptitle(title)
    return figure


def figure_png(figure: Figure, dpi: int = 100) -> bytes:
    """A figure as PNG bytes (Agg), e.g. to embed in a page as a ``data:`` URI.

    :param figure: the figure
    :param dpi: its resolution
    :return: the PNG file's contents
    """
    buffer = io.BytesIO()
    FigureCanvasAgg(figure).print_figure(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


class BenchmarkReport:
    """Estimates of every task and benchmark in a set of runs, and the figures and table made of them.

    :param runs: the runs (several algorithms side by side)
    :param reps: bootstrap resamples per interval
    :param seed: seed of the resampling
    :param progress: show a progress bar
    """

    def __init__(self, runs: Sequence[Run], reps: int = 2000, seed: int = 0, progress: bool = True) -> None:
        self.runs = list(runs)
        self.algos = sorted({run.algo for run in self.runs})
        self.colors = _colors(self.algos)
        self.x_is_env_steps = all(run.x_is_env_steps for run in self.runs)
        groups = _by(self.runs, "env_id", "algo")
        metrics = {env_id: {run.metric for run in runs} for (env_id, _), runs in groups.items()}
        self.metric = {
            env_id: "success rate" if "success rate" in found else "return" for env_id, found in metrics.items()
        }
        self.tasks: dict[str, list[str]] = defaultdict(list)
        for env_id in sorted({run.env_id for run in self.runs}):
            self.tasks[benchmark_of(env_id)].append(env_id)
        self.task_estimates: dict[tuple[str, str], Estimate] = {}
        for key, group in tqdm(groups.items(), desc="bootstrapping tasks", disable=not progress):
            self.task_estimates[key] = task_estimate(group, reps=reps, seed=seed)
        self.benchmark_estimates: dict[tuple[str, str, str], Estimate] = {}
        for benchmark, env_ids in self.tasks.items():
            if benchmark == OTHER:
                continue
            for algo in self.algos:
                runs_by_task = [groups[(env_id, algo)] for env_id in env_ids if (env_id, algo) in groups]
                for statistic in STATISTICS:
                    if runs_by_task:
                        estimate = benchmark_estimate(runs_by_task, statistic, reps=reps, seed=seed)
                        self.benchmark_estimates[(benchmark, algo, statistic)] = estimate

    def _benchmarks(self) -> list[str]:
        return [b for b in (*BENCHMARK_TITLES, OTHER) if b in self.tasks]

    def _title(self, benchmark: str) -> str:
        return BENCHMARK_TITLES.get(benchmark, "Other tasks")

    def _ylabel(self, env_ids: Sequence[str]) -> str:
        metrics = {self.metric[env_id] for env_id in env_ids}
        return "success rate" if metrics == {"success rate"} else "return" if metrics == {"return"} else "score"

    def plot_tasks(self, benchmark: str, path: Path) -> None:
        """One panel per task of ``benchmark``: each algorithm's mean over seeds and its 95% bootstrap band.

        :param benchmark: a key of ``PAPER_TASKS`` or :data:`OTHER`
        :param path: the figure file to write
        """
        env_ids = self.tasks[benchmark]
        columns = min(4, len(env_ids))
        rows = math.ceil(len(env_ids) / columns)
        figure = Figure(figsize=(max(4.2 * columns, 6.0), 3.4 * rows), layout="constrained")
        axes = figure.subplots(rows, columns, squeeze=False)
        for ax, env_id in zip(axes.flat, env_ids, strict=False):
            for algo in self.algos:
                if (env_id, algo) in self.task_estimates:
                    estimate = self.task_estimates[(env_id, algo)]
                    _draw(ax, estimate, self.colors[algo], f"{algo_label(algo)} ({_plural(estimate.runs[0], 'seed')})")
            _style(ax, task_label(env_id), self.metric[env_id], self.x_is_env_steps)
            ax.legend(fontsize="small", frameon=False)
        for ax in axes.flat[len(env_ids) :]:
            ax.set_visible(False)
        figure.suptitle(f"{self._title(benchmark)}: mean over seeds, 95% bootstrap CI")
        figure.savefig(path, dpi=110)

    def plot_aggregate(self, benchmark: str, path: Path) -> None:
        """Mean and IQM over the tasks and seeds of ``benchmark``, with stratified bootstrap bands.

        :param benchmark: a key of ``PAPER_TASKS``
        :param path: the figure file to write
        """
        figure = Figure(figsize=(5.0 * len(STATISTICS), 3.7), layout="constrained")
        axes = figure.subplots(1, len(STATISTICS), squeeze=False)
        total = len(PAPER_TASKS[benchmark])
        for ax, statistic in zip(axes.flat, STATISTICS, strict=True):
            for algo in self.algos:
                if (benchmark, algo, statistic) in self.benchmark_estimates:
                    estimate = self.benchmark_estimates[(benchmark, algo, statistic)]
                    _draw(ax, estimate, self.colors[algo], f"{algo_label(algo)} ({len(estimate.runs)}/{total} tasks)")
            _style(ax, statistic, self._ylabel(self.tasks[benchmark]), self.x_is_env_steps)
            ax.legend(fontsize="small", frameon=False)
        figure.suptitle(f"{self._title(benchmark)}: over tasks and seeds, 95% stratified bootstrap CI")
        figure.savefig(path, dpi=110)

    def markdown(self) -> str:
        """A table of final scores per benchmark: tasks, then the mean and IQM over them, algorithms side by side."""
        lines = [
            "# Final scores",
            "",
            "A run's final score is its score at the last evaluation that all seeds of the task reached (return on",
            "DMC, success rate on Adroit and Meta-World; each evaluation averages its episodes). Task cells: mean over",
            "seeds [95% bootstrap CI] (seeds). Mean and IQM: over tasks and seeds, 95% stratified bootstrap CI, at the",
            "last evaluation all tasks reached.",
            "",
            f"Success rate: {SUCCESS_CRITERIA['any']}.",
        ]
        if any(run.sustained for run in self.runs):
            lines[-1] = (
                f"Success rate: {SUCCESS_CRITERIA['sustained']} where recorded (Adroit), elsewhere "
                f"{SUCCESS_CRITERIA['any']}."
            )
        header = "| Task | " + " | ".join(algo_label(algo) for algo in self.algos) + " |"
        rule = "|---|" + "---|" * len(self.algos)
        for benchmark in self._benchmarks():
            env_ids = self.tasks[benchmark]
            lines += ["", f"## {self._title(benchmark)}", "", header, rule]
            for env_id in env_ids:
                cells = []
                for algo in self.algos:
                    estimate = self.task_estimates.get((env_id, algo))
                    cells.append(
                        "-" if estimate is None else f"{_cell(estimate, self.metric[env_id])} ({estimate.runs[0]})"
                    )
                lines.append(f"| {task_label(env_id)} | " + " | ".join(cells) + " |")
            if benchmark == OTHER:
                continue
            metric = "success rate" if self._ylabel(env_ids) == "success rate" else "return"
            for statistic in STATISTICS:
                cells = []
                for algo in self.algos:
                    estimate = self.benchmark_estimates.get((benchmark, algo, statistic))
                    tasks = f"{len(estimate.runs)}/{len(PAPER_TASKS[benchmark])} tasks" if estimate else ""
                    cells.append("-" if estimate is None else f"{_cell(estimate, metric)} ({tasks})")
                lines.append(f"| **{statistic}** | " + " | ".join(cells) + " |")
            steps = ", ".join(
                f"{algo_label(algo)} {self.benchmark_estimates[(benchmark, algo, 'Mean')].steps[-1]:,.0f}"
                for algo in self.algos
                if (benchmark, algo, "Mean") in self.benchmark_estimates
            )
            lines += ["", f"Aggregates at {steps} {'environment ' if self.x_is_env_steps else ''}steps."]
        return "\n".join(lines) + "\n"

    def write_curves(self, path: Path) -> None:
        """Every estimate as CSV rows (benchmark, algo, task, statistic, steps, value, ci_low, ci_high, runs).

        :param path: the CSV file to write
        """
        with path.open("w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(["benchmark", "algo", "task", "statistic", "steps", "value", "ci_low", "ci_high", "runs"])
            rows: list[tuple[str, str, str, str, Estimate]] = [
                (benchmark_of(env_id), algo, env_id, "Mean", estimate)
                for (env_id, algo), estimate in sorted(self.task_estimates.items())
            ]
            rows += [
                (benchmark, algo, "", statistic, estimate)
                for (benchmark, algo, statistic), estimate in sorted(self.benchmark_estimates.items())
            ]
            for benchmark, algo, task, statistic, estimate in rows:
                for step, value, low, high in zip(
                    estimate.steps, estimate.value, estimate.low, estimate.high, strict=True
                ):
                    runs = "/".join(map(str, estimate.runs))
                    writer.writerow(
                        [
                            benchmark,
                            algo,
                            task,
                            statistic,
                            f"{step:.0f}",
                            f"{value:.6g}",
                            f"{low:.6g}",
                            f"{high:.6g}",
                            runs,
                        ]
                    )

    def write(self, out_dir: str | Path) -> list[Path]:
        """Write ``tasks_<benchmark>.png``, ``aggregate_<benchmark>.png``, ``scores.md`` and ``curves.csv``.

        :param out_dir: output folder (created)
        :return: the files written
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for benchmark in self._benchmarks():
            written.append(out_dir / f"tasks_{benchmark}.png")
            self.plot_tasks(benchmark, written[-1])
            if benchmark != OTHER:
                written.append(out_dir / f"aggregate_{benchmark}.png")
                self.plot_aggregate(benchmark, written[-1])
        written.append(out_dir / "scores.md")
        written[-1].write_text(self.markdown())
        written.append(out_dir / "curves.csv")
        self.write_curves(written[-1])
        return written


def plot_log_dir(
    log_dir: str | Path,
    out_dir: str | Path,
    reps: int = 2000,
    seed: int = 0,
    progress: bool = True,
    success: str = "any",
) -> list[Path]:
    """Read every run under ``log_dir`` and write the figures, the table and the curves to ``out_dir``.

    :param log_dir: rl-zoo log folder (several algorithms may share it)
    :param out_dir: output folder
    :param reps: bootstrap resamples per interval
    :param seed: seed of the resampling
    :param progress: show progress bars
    :param success: success criterion, a key of :data:`SUCCESS_CRITERIA`
    :return: the files written
    """
    runs = load_runs(log_dir, progress=progress, success=success)
    report = BenchmarkReport(runs, reps=reps, seed=seed, progress=progress)
    return report.write(out_dir)
