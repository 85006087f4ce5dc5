"""sb3-vsimba plot on synthetic rl-zoo log folders with known scores, the bootstrap against a direct loop."""

import csv
import io
from collections import OrderedDict

import numpy as np
import pytest
import yaml
from huggingface_sb3 import EnvironmentName
from matplotlib.container import BarContainer
from matplotlib.image import imread
from rliable import metrics

from sb3_vsimba.cli import main
from sb3_vsimba.plots import (
    MEASURED_LABEL,
    PAPER_LABEL,
    Estimate,
    PaperBar,
    aggregate_iqm,
    aggregate_mean,
    benchmark_estimate,
    figure_png,
    load_runs,
    paper_bars_figure,
    plot_log_dir,
    stratified_bootstrap,
    suite_curves_figure,
    task_estimate,
)

CHEETAH, WALKER = "vsimba/dmc-cheetah-run-v0", "vsimba/dmc-walker-run-v0"
DOOR, DEMO = "vsimba/adroit-door-sparse-v0", "vsimba/dmc-cartpole-balance-v0"
STEPS = np.array([10_000, 20_000, 30_000, 40_000])


def write_run(root, algo, env_id, seed, steps, results, successes=None):
    """One run in rl-zoo's layout: <algo>/<env>_<n>/evaluations.npz and <env>/args.yml (dumped as rl-zoo does)."""
    env_name = EnvironmentName(env_id)
    run = root / algo / f"{env_name}_{seed + 1}"
    (run / env_name).mkdir(parents=True)
    arrays = dict(timesteps=np.asarray(steps) // 2, env_steps=steps, results=results, ep_lengths=np.ones_like(results))
    if successes is not None:
        arrays["successes"] = successes
    np.savez(run / "evaluations.npz", **arrays)
    args = OrderedDict([("algo", algo), ("env", env_id), ("seed", seed), ("eval_episodes", results.shape[1])])
    (run / env_name / "args.yml").write_text(yaml.dump(args))


def final_returns(algo: str, env_id: str, seeds: int) -> np.ndarray:
    base = {"vsimba_sac": 600.0, "sac": 200.0}[algo] + (100.0 if env_id == WALKER else 0.0)
    return base + 10.0 * np.arange(seeds)


@pytest.fixture
def log_dir(tmp_path):
    """Two algorithms; two DMC Medium tasks, one Adroit task and one demo task; 3 seeds (4 for V-Simba on
    cheetah-run, one of which was evaluated on another schedule)."""
    rng = np.random.default_rng(0)
    for algo in ("vsimba_sac", "sac"):
        for env_id in (CHEETAH, WALKER, DEMO):
            seeds = 4 if (algo, env_id) == ("vsimba_sac", CHEETAH) else 3
            for seed, final in enumerate(final_returns(algo, env_id, seeds)):
                steps = STEPS if seed < 3 else np.array([15_000, 40_000, 50_000])
                curve = final * steps / steps[-1] if seed < 3 else np.array([0.25, 1.0, 1.2]) * final
                results = curve[:, None] + rng.normal(0, 5, (len(steps), 10))
                results -= results.mean(axis=1, keepdims=True) - curve[:, None]  # episode means = curve exactly
                write_run(tmp_path, algo, env_id, seed, steps, results)
        for seed in range(3):
            rate = {"vsimba_sac": 0.8, "sac": 0.2}[algo]
            successes = np.zeros((len(STEPS), 10), dtype=bool)
            successes[-1, : int(rate * 10) - seed] = True
            write_run(tmp_path, algo, DOOR, seed, STEPS, -np.ones((len(STEPS), 10)), successes)
    return tmp_path


def test_load_runs_reads_metadata_and_metric(log_dir):
    runs = load_runs(log_dir, progress=False)
    assert len(runs) == 2 * (3 * 3 + 3) + 1
    door = [run for run in runs if run.env_id == DOOR and run.algo == "sac"]
    assert sorted(run.seed for run in door) == [0, 1, 2]
    assert all(run.metric == "success rate" for run in door)
    np.testing.assert_allclose(sorted(run.scores[-1] for run in door), [0.0, 0.1, 0.2])
    cheetah = [run for run in runs if run.env_id == CHEETAH and run.algo == "sac"]
    assert all(run.metric == "return" and run.x_is_env_steps for run in cheetah)
    np.testing.assert_allclose(sorted(run.scores[-1] for run in cheetah), final_returns("sac", CHEETAH, 3))


def test_task_estimate_aligns_seeds_and_bounds_the_mean(log_dir):
    runs = [run for run in load_runs(log_dir, progress=False) if run.env_id == CHEETAH and run.algo == "vsimba_sac"]
    estimate = task_estimate(runs, reps=500)
    # The grid holds every evaluation point between the first and the last point that all seeds reached.
    np.testing.assert_array_equal(estimate.steps, [15_000, 20_000, 30_000, 40_000])
    finals = np.array([600.0, 610.0, 620.0, 630.0])  # the 4th seed reaches its final return at 40k too
    assert estimate.value[-1] == pytest.approx(finals.mean())
    assert finals.min() <= estimate.low[-1] <= estimate.value[-1] <= estimate.high[-1] <= finals.max()
    # At 15k the first three seeds are interpolated between their 10k and 20k evaluations.
    interpolated = np.array([600.0, 610.0, 620.0]) * 15_000 / 40_000
    assert estimate.value[0] == pytest.approx(np.mean([*interpolated, 0.25 * 630.0]))
    assert estimate.runs == (4,)


def loop_bootstrap(per_task, statistic, reps, rng):
    """The stratified bootstrap written as a plain loop: resample each task's runs, apply the statistic."""
    values = []
    for _ in range(reps):
        resampled = [scores[rng.integers(0, len(scores), len(scores))] for scores in per_task]
        values.append(statistic([sample[None] for sample in resampled])[0])
    return np.percentile(values, [2.5, 97.5], axis=0)


@pytest.mark.parametrize("statistic", [aggregate_mean, aggregate_iqm])
def test_stratified_bootstrap_matches_a_direct_loop(statistic):
    rng = np.random.default_rng(1)
    per_task = [rng.normal(task, 1.0, (runs, 3)) for task, runs in ((0.0, 8), (2.0, 6), (5.0, 10))]
    point, low, high = stratified_bootstrap(per_task, statistic, reps=4000, seed=2)
    reference_low, reference_high = loop_bootstrap(per_task, statistic, 4000, np.random.default_rng(3))
    # Two bootstraps with different random streams agree up to Monte Carlo error.
    np.testing.assert_allclose(low, reference_low, atol=0.06)
    np.testing.assert_allclose(high, reference_high, atol=0.06)
    assert (low < point).all() and (point < high).all()
    again = stratified_bootstrap(per_task, statistic, reps=4000, seed=2)
    np.testing.assert_array_equal(again[1], low)  # reproducible


def test_aggregates_are_rliables_on_equal_runs():
    rng = np.random.default_rng(4)
    scores = rng.uniform(0, 1000, (5, 4, 3))  # runs x tasks x points
    per_task = [scores[:, task] for task in range(4)]
    for point in range(3):
        assert aggregate_mean(per_task)[point] == pytest.approx(metrics.aggregate_mean(scores[..., point]))
        assert aggregate_iqm(per_task)[point] == pytest.approx(metrics.aggregate_iqm(scores[..., point]))


def test_benchmark_estimate_over_tasks(log_dir):
    runs = load_runs(log_dir, progress=False)
    by_task = [[run for run in runs if run.env_id == env_id and run.algo == "sac"] for env_id in (CHEETAH, WALKER)]
    mean = benchmark_estimate(by_task, "Mean", reps=500)
    finals = np.concatenate([final_returns("sac", CHEETAH, 3), final_returns("sac", WALKER, 3)])
    assert mean.value[-1] == pytest.approx(finals.mean()) and mean.runs == (3, 3)
    iqm = benchmark_estimate(by_task, "IQM", reps=500)
    assert iqm.value[-1] == pytest.approx(metrics.aggregate_iqm(finals.reshape(2, 3).T))


def test_plot_writes_figures_table_and_curves(log_dir, tmp_path):
    out = tmp_path / "figures"
    main(["plot", str(log_dir), "--out", str(out), "--reps", "300", "--no-progress"])
    names = {"tasks_dmc-medium", "aggregate_dmc-medium", "tasks_adroit", "aggregate_adroit", "tasks_other"}
    assert {path.name for path in out.iterdir()} == {f"{name}.png" for name in names} | {"scores.md", "curves.csv"}
    for name in names:
        image = imread(out / f"{name}.png")
        assert image.ndim == 3 and image.shape[0] > 200 and image[..., :3].std() > 0.05

    table = (out / "scores.md").read_text()
    assert table.index("## DMC Medium") < table.index("## Adroit") < table.index("## Other tasks")
    row = next(line for line in table.splitlines() if line.startswith("| walker-run |"))
    # Algorithms sorted by name: SAC first; final mean over seeds, then the seed count.
    assert row.startswith("| walker-run | 310.0 [") and row.endswith("(3) |")
    mean_rows = [line for line in table.splitlines() if line.startswith("| **Mean** |")]
    assert len(mean_rows) == 2 and "(2/11 tasks)" in mean_rows[0] and "(1/3 tasks)" in mean_rows[1]
    door = next(line for line in table.splitlines() if line.startswith("| door-sparse |"))
    assert door.startswith("| door-sparse | 0.10 [") and "| 0.70 [" in door

    with open(out / "curves.csv") as file:
        rows = list(csv.DictReader(file))
    iqm = [r for r in rows if r["benchmark"] == "dmc-medium" and r["statistic"] == "IQM" and r["algo"] == "vsimba_sac"]
    assert [r["steps"] for r in iqm] == ["15000", "20000", "30000", "40000"]
    assert iqm[-1]["runs"] == "4/3"


def test_plot_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        plot_log_dir(tmp_path / "missing", tmp_path / "out")
    with pytest.raises(FileNotFoundError, match=r"No evaluations\.npz"):
        plot_log_dir(tmp_path, tmp_path / "out", progress=False)


def estimate(offset: float, points: int = 4) -> Estimate:
    steps = np.arange(1, points + 1) * 250_000.0
    value = offset + 0.1 * np.arange(points)
    return Estimate(steps, value, value - 0.05, value + 0.02, (3, 2))


def test_suite_curves_figure_draws_each_estimate():
    panels = {
        "DMC (18)": {"V-Simba": estimate(0.3), "DrQ-v2": estimate(0.1)},
        "Adroit (3)": {"V-Simba": estimate(0.5, 3)},
    }
    figure = suite_curves_figure(panels, tasks={"DMC (18)": 18, "Adroit (3)": 3}, ylabel="score")
    colours = {}
    for ax, (title, curves) in zip(figure.axes, panels.items(), strict=True):
        assert ax.get_title() == title and len(ax.lines) == len(ax.collections) == len(curves)
        for line, band, (name, curve) in zip(ax.lines, ax.collections, curves.items(), strict=True):
            assert line.get_label() == f"{name} (2/{18 if title.startswith('DMC') else 3} tasks)"
            np.testing.assert_array_equal(line.get_xydata(), np.column_stack([curve.steps, curve.value]))
            corners = {tuple(vertex) for vertex in band.get_paths()[0].vertices}
            assert (
                set(zip(curve.steps, curve.low, strict=True)) | set(zip(curve.steps, curve.high, strict=True))
                <= corners
            )
            assert colours.setdefault(name, line.get_color()) == line.get_color()  # one colour per name
    assert colours["V-Simba"] != colours["DrQ-v2"]
    legend = [text.get_text() for text in figure.axes[0].get_legend().get_texts()]
    assert legend == ["V-Simba (2/18 tasks)", "DrQ-v2 (2/18 tasks)"]
    plain = suite_curves_figure({"DMC": {"V-Simba": estimate(0.3)}})
    assert plain.axes[0].lines[0].get_label() == "V-Simba"


def test_paper_bars_figure_draws_values_intervals_and_the_papers():
    bars = [PaperBar("V-Simba", 0.5, 0.4, 0.55, 0.467, 0.075), PaperBar("(a) no LN", None, None, None, 0.442, 0.095),
            PaperBar("DrQ-v2", 0.3, 0.25, 0.4, None, None)]  # fmt: skip
    figure = paper_bars_figure({"DMC (18)": bars, "All (29)": bars}, title="Table 1")
    assert figure.axes[0].yaxis_inverted() and len(figure.axes) == 2
    assert [label.get_text() for label in figure.axes[0].get_yticklabels()] == ["V-Simba", "(a) no LN", "DrQ-v2"]
    for ax in figure.axes:
        ours, theirs = [container for container in ax.containers if isinstance(container, BarContainer)]
        assert (ours.get_label(), theirs.get_label()) == (MEASURED_LABEL, PAPER_LABEL)
        np.testing.assert_array_equal([patch.get_width() for patch in ours.patches], [0.5, 0.0, 0.3])
        np.testing.assert_array_equal([patch.get_width() for patch in theirs.patches], [0.467, 0.442, 0.0])
        (intervals,), (spreads,) = ours.errorbar.lines[2], theirs.errorbar.lines[2]
        np.testing.assert_allclose([segment[:, 0] for segment in intervals.get_segments()],
                                   [[0.4, 0.55], [0.0, 0.0], [0.25, 0.4]], atol=1e-12)  # fmt: skip
        np.testing.assert_allclose([segment[:, 0] for segment in spreads.get_segments()],
                                   [[0.392, 0.542], [0.347, 0.537], [0.0, 0.0]], atol=1e-12)  # fmt: skip
        # Each pair of bars shares its row: the measured bar above the paper's.
        rows = [patch.get_y() + patch.get_height() for patch in ours.patches]
        np.testing.assert_allclose(rows, [patch.get_y() for patch in theirs.patches], atol=1e-12)
        assert [text.get_text() for text in ax.texts] == ["not run"]


def test_figure_png_is_a_png_of_the_figure():
    png = figure_png(suite_curves_figure({"DMC": {"V-Simba": estimate(0.3)}}), dpi=50)
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    image = imread(io.BytesIO(png), format="png")
    assert image.shape[:2] == (round(3.6 * 50), round(7.5 * 50)) and image[..., :3].std() > 0.05
