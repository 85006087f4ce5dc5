"""A sweep's scores in Table 1's units: each task's final score over its seeds, a column's aggregate over tasks, the
relative difference to the sweep's own V-Simba row, and a suite's learning curve.

- scores in the paper's normalisation: DMC return / 1000, success rate on Adroit and Meta-World
  (:func:`normalised_scores`);
- a task's final score: each seed's score at the last evaluation that all its seeds reached, at most the paper's
  1M env steps, averaged over seeds with a 95% bootstrap interval over seeds (:func:`task_score`);
- a Table 1 cell: the mean over the column's tasks with a stratified bootstrap over seeds (rliable's protocol,
  :func:`sb3_vsimba.plots.stratified_bootstrap`, :func:`aggregate`), and the relative difference to the sweep's own
  V-Simba row on the tasks both measured, each task at the step both reached (:func:`relative_difference`);
- a suite's learning curve: the same mean over tasks at every evaluation point that all its runs reached, with its
  stratified bootstrap band (:func:`suite_curve`).
"""

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sb3_vsimba.envs import ENV_IDS, suite_info
from sb3_vsimba.plots import Estimate, Run, aggregate_mean, benchmark_estimate, stratified_bootstrap
from sb3_vsimba.report.paper import REFERENCE, REFERENCE_ALGO

#: A DMC episode's largest return (1000 simulator steps of reward at most 1): Table 1's "Return (1k)".
DMC_MAX_RETURN = 1000.0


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


def suite_curve(runs_by_task: Sequence[Sequence[Run]], reps: int = 2000, seed: int = 0) -> Estimate:
    """A suite's learning curve in Table 1's units: the mean over its tasks of each task's mean over seeds, at every
    evaluation point inside all runs' ranges, with a 95% stratified bootstrap band (seeds resampled per task).

    :func:`sb3_vsimba.plots.benchmark_estimate` on :func:`normalised_scores`: the statistic of a Table 1 cell, along
    the x-axis.

    :param runs_by_task: the runs of one variant, grouped by task
    :param reps: bootstrap resamples
    :param seed: seed of the bootstrap
    :return: the curve and its band
    """
    normalised = [[dataclasses.replace(run, scores=normalised_scores(run)) for run in runs] for runs in runs_by_task]
    return benchmark_estimate(normalised, "Mean", reps=reps, seed=seed)
