"""`sb3-vsimba report` on a fake sweep folder (the real layout, evaluations with known values, hardware records of
two machines): every number of report.md against a brute-force computation here, the exact bootstrap distribution
included; the figures embedded in report.html and the numbers they plot; the paper's numbers against Table 1 as
printed."""

import base64
import io
import itertools
import json
import re
from collections import Counter, OrderedDict
from pathlib import Path

import numpy as np
import pytest
import yaml
from huggingface_sb3 import EnvironmentName
from matplotlib.container import BarContainer
from matplotlib.image import imread

from sb3_vsimba.cli import main
from sb3_vsimba.envs import PAPER_TASKS
from sb3_vsimba.hardware import HARDWARE_FILE
from sb3_vsimba.plots import MEASURED_LABEL, PAPER_LABEL, load_runs
from sb3_vsimba.report import (
    CURVES_FIGURE,
    PAPER_RESULTS_FILE,
    TABLE1_FIGURE,
    Report,
    effect_class,
    load_paper_results,
    report_sweep,
)
from sb3_vsimba.sweep import VARIANTS, plan_runs
from sb3_vsimba.sweep.state import DONE_FILE, LOG_FILE, RUN_FILE, SWEEP_FILE, write_json

CHEETAH, WALKER, DOG = "vsimba/dmc-cheetah-run-v0", "vsimba/dmc-walker-run-v0", "vsimba/dmc-dog-run-v0"
DOOR = "vsimba/adroit-door-sparse-v0"
ASSEMBLY, HAMMER = "vsimba/metaworld-assembly-v0", "vsimba/metaworld-hammer-sparse-v0"
CARTPOLE = "vsimba/dmc-cartpole-balance-v0"  # a demo task: outside Table 1
SUCCESS_TASKS = (DOOR, ASSEMBLY, HAMMER)
EPISODES = 10  # evaluation episodes (success rates are multiples of 1/10)
ROUND = 5e-4 + 1e-12  # report.md prints 3 decimals

#: Table 1 of the paper as printed: row -> (DMC, Adroit, Meta-World, All) as (value, spread, colour class).
TABLE_1 = {
    "vsimba": ((0.467, 0.075, None), (0.725, 0.167, None), (0.668, 0.115, None), (0.549, 0.060, None)),
    "no-ln": ((0.442, 0.095, "damaging"), (0.694, 0.122, "mildly negative"), (0.497, 0.167, "catastrophic"),
              (0.492, 0.081, "catastrophic")),
    "no-input-norm": ((0.401, 0.098, "catastrophic"), (0.612, 0.133, "catastrophic"),
                      (0.642, 0.158, "mildly negative"), (0.502, 0.083, "damaging")),
    "ln-no-affine": ((0.453, 0.073, "mildly negative"), (0.668, 0.133, "damaging"), (0.586, 0.125, "catastrophic"),
                     (0.522, 0.063, "mildly negative")),
    "no-residual": ((0.453, 0.098, "mildly negative"), (0.623, 0.178, "catastrophic"), (0.618, 0.154, "damaging"),
                    (0.526, 0.081, "mildly negative")),
    "no-wd": ((0.452, 0.099, "mildly negative"), (0.591, 0.144, "catastrophic"), (0.513, 0.171, "catastrophic"),
              (0.492, 0.080, "catastrophic")),
    "mse-critic": ((0.441, 0.096, "damaging"), (0.591, 0.144, "catastrophic"), (0.576, 0.167, "catastrophic"),
                   (0.504, 0.079, "damaging")),
    "no-reward-scaling": ((0.439, 0.094, "damaging"), (0.683, 0.144, "damaging"), (0.599, 0.158, "catastrophic"),
                          (0.519, 0.080, "damaging")),
}  # fmt: skip
COLUMNS = ("dmc", "adroit", "metaworld", "all")

# The fake sweep: per (variant, task), each seed's final score in Table 1's units (DMC return / 1000, success rate)
# and the env steps of its evaluations. Curves rise linearly from 0 to the final score at the last evaluation.
FULL = np.arange(1, 11) * 100_000  # evaluations every 100k env steps up to 1M
EARLY = np.array([100_000, 200_000])  # a sweep still going: two evaluations
FINALS: dict[tuple[str, str], tuple[list[float], np.ndarray]] = {
    ("vsimba", CHEETAH): ([0.60, 0.65, 0.72], FULL),
    ("vsimba", WALKER): ([0.30, 0.35, 0.41], FULL),
    ("vsimba", DOG): ([0.10, 0.12, 0.17], FULL),
    ("vsimba", DOOR): ([0.6, 0.7, 0.9], FULL),
    ("vsimba", ASSEMBLY): ([0.8, 0.9, 1.0], FULL[:5]),  # still going at 500k env steps
    ("vsimba", HAMMER): ([0.5, 0.6, 0.6], FULL),
    ("vsimba", CARTPOLE): ([0.90, 0.95, 0.97], FULL),
    # (a): 2 seeds, 200k env steps, on three DMC tasks and door
    ("no-ln", CHEETAH): ([0.110, 0.125], EARLY),
    ("no-ln", WALKER): ([0.063, 0.070], EARLY),
    ("no-ln", DOG): ([0.021, 0.030], EARLY),
    ("no-ln", DOOR): ([0.1, 0.2], EARLY),
    # (f): cheetah only, above V-Simba beyond the seeds' spread; a Meta-World task where it loses
    ("mse-critic", CHEETAH): ([0.80, 0.81, 0.83], FULL),
    ("mse-critic", ASSEMBLY): ([0.8, 0.8, 0.9], FULL),
    # DrQ-v2's networks (outside Table 1; the compute ratio)
    ("drqv2", CHEETAH): ([0.40, 0.45, 0.50], FULL),
}
#: Speed of the fake runs: env steps per second and updates per env step, per variant (on "cuda", host "node1").
SPEED = {"vsimba": (60.0, 0.5), "no-ln": (80.0, 0.5), "mse-critic": (50.0, 0.5), "drqv2": (48.0, 0.5)}
ACTION_REPEAT = 2
EPISODE = 500  # agent steps per DMC episode at action repeat 2


def machine(gpu: str, host: str, num_timesteps: int = 0) -> dict:
    """A hardware segment as ``sb3_vsimba.hardware.record_hardware`` writes it, of a machine we do not have."""
    return {
        "num_timesteps": num_timesteps, "device": "cuda:0", "device_name": gpu,
        "gpu": {"name": gpu, "memory_bytes": 80 * 1024**3, "capability": "8.0", "multiprocessors": 108,
                "visible_gpus": 4},
        "cpu": {"model": "AMD EPYC 7763 64-Core Processor", "logical_cpus": 256, "usable_cpus": 16,
                "torch_threads": 16},
        "memory_bytes": 1024 * 1024**3, "cuda": "12.4", "cudnn": 90100, "hip": None,
        "versions": {"python": "3.11.9", "sb3-vsimba": "0.1.0", "torch": "2.5.1", "stable-baselines3": "2.4.0"},
        "os": "Linux-5.15", "host": host, "recorded_at": "2026-01-01T00:00:00Z",
    }  # fmt: skip


A100, H100 = "NVIDIA A100-SXM4-80GB", "NVIDIA H100 80GB HBM3"
#: The runs' hardware: V-Simba's and DrQ-v2's on one A100 machine; (a)'s too, but one run resumed on an H100;
#: (f)'s runs recorded none (the report falls back to train.log's device and the host).
MOVED = ("no-ln", CHEETAH, 0)
#: The compute table's cells of those machines, written out.
A100_DEVICE, H100_DEVICE = f"cuda:0 {A100} (80.0 GiB)", f"cuda:0 {H100} (80.0 GiB)"
MACHINE_LINES = ["AMD EPYC 7763 64-Core Processor: 16 of 256 CPUs, 16 torch threads", "RAM 1024.0 GiB",
                 "sb3-vsimba 0.1.0, torch 2.5.1, CUDA 12.4, cuDNN 9.1.0"]  # fmt: skip


def score_curve(final: float, steps: np.ndarray) -> np.ndarray:
    return final * steps / steps[-1]


def write_sb3_table(rows: dict[str, float | int]) -> str:
    """A logger table as SB3's HumanOutputFormat prints it."""
    lines = [f"|    {key:<15} | {value:<8} |" for key, value in rows.items()]
    rule = "-" * len(lines[0])
    return "\n".join([rule, "| time/              |          |", *lines, rule]) + "\n"


def write_run(run, final: list[float], steps: np.ndarray, seed_index: int) -> None:
    """One run as the sweep leaves it: sweep_run.json, done.json, train.log; rl-zoo's folder with evaluations.npz,
    args.yml and config.yml; a Monitor file."""
    env_name = str(EnvironmentName(run.env_id))
    run_dir = run.run_dir
    (run_dir / env_name).mkdir(parents=True)
    curve = score_curve(final[seed_index], steps)
    timesteps = steps // ACTION_REPEAT
    arrays = dict(timesteps=timesteps, env_steps=steps, ep_lengths=np.full((len(steps), EPISODES), 500))
    if run.env_id in SUCCESS_TASKS:
        successes = np.zeros((len(steps), EPISODES), dtype=bool)
        for index, rate in enumerate(curve):
            successes[index, : round(rate * EPISODES)] = True
        arrays.update(results=np.zeros((len(steps), EPISODES)), successes=successes)
    else:
        rng = np.random.default_rng(seed_index)
        noise = rng.normal(0, 20, (len(steps), EPISODES))
        arrays["results"] = 1000.0 * curve[:, None] + noise - noise.mean(axis=1, keepdims=True)  # exact means
    np.savez(run_dir / "evaluations.npz", **arrays)
    args = OrderedDict([("algo", run.algo), ("env", run.env_id), ("seed", run.seed), ("env_kwargs", None)])
    (run_dir / env_name / "args.yml").write_text(yaml.dump(args))
    config = OrderedDict([("batch_size", 256), ("n_timesteps", 500_000)])
    (run_dir / env_name / "config.yml").write_text(yaml.dump(config))
    # Monitor: an episode of EPISODE agent steps every EPISODE * ACTION_REPEAT / env_steps_per_s seconds.
    env_rate, updates_per_env_step = SPEED[run.variant]
    episodes = int(timesteps[-1] // EPISODE)
    ends = EPISODE * ACTION_REPEAT / env_rate * np.arange(1, episodes + 1)
    monitor = [f'#{{"t_start": 1.0, "env_id": "{run.env_id}"}}', "r,l,t"]
    monitor += [f"1.0,{EPISODE},{end:.6f}" for end in ends]
    (run_dir / "0.monitor.csv").write_text("\n".join(monitor) + "\n")
    # train.log: SB3's tables every 4 episodes, with n_updates at that step.
    log = [f"=== attempt 1 on node1: sb3-vsimba train {' '.join(run.train_args)}", "Using cuda device"]
    for episode in range(4, episodes + 1, 4):
        agent_steps = episode * EPISODE
        updates = int(agent_steps * ACTION_REPEAT * updates_per_env_step)
        log.append(write_sb3_table({"fps": 30, "total_timesteps": agent_steps, "n_updates": updates}))
    (run.folder / LOG_FILE).write_text("\n".join(log))
    write_json(run.folder / RUN_FILE, {"variant": run.variant, "env_id": run.env_id, "seed": run.seed,
                                       "state": "done", "host": "node1", "attempts": 1})  # fmt: skip
    write_json(run.folder / DONE_FILE, {"finished_at": 2.0, "attempts": 1, "host": "node1"})
    if run.variant != "mse-critic":
        segments = [machine(A100, "node1")]
        if (run.variant, run.env_id, run.seed) == MOVED:
            segments.append(machine(H100, "node2", num_timesteps=int(timesteps[-1] // 2)))
        (run_dir / HARDWARE_FILE).write_text(json.dumps({"segments": segments}))


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory) -> Path:
    """A partial sweep: the grid of sweep.json (plan_runs, as the engine records it) with some runs written, one
    running before its first evaluation, one queued without files, and a variant (no-wd) not run at all."""
    storage = tmp_path_factory.mktemp("sweep")
    tasks = [CHEETAH, WALKER, DOG, DOOR, ASSEMBLY, HAMMER, CARTPOLE]
    runs = plan_runs(storage, tasks, ["0-2"], ["vsimba", "no-ln", "mse-critic", "drqv2", "no-wd"])
    write_json(storage / SWEEP_FILE, {"argv": None, "runs": [run.to_dict() for run in runs]})
    for run in runs:
        if (run.variant, run.env_id) in FINALS:
            final, steps = FINALS[(run.variant, run.env_id)]
            if run.seed < len(final):
                write_run(run, final, steps, run.seed)
    running = next(run for run in runs if run.variant == "no-wd" and run.env_id == CHEETAH and run.seed == 0)
    running.run_dir.mkdir(parents=True)
    np.savez(
        running.run_dir / "evaluations.npz", timesteps=np.zeros(0), env_steps=np.zeros(0), results=np.zeros((0, 1))
    )
    write_json(running.folder / RUN_FILE, {"variant": "no-wd", "state": "running", "host": "elsewhere"})
    return storage


@pytest.fixture(scope="module")
def report_md(sweep_dir, tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("report")
    main(["report", str(sweep_dir), "--out", str(out), "--reps", "20000", "--seed", "3"])
    assert {path.name for path in out.iterdir()} == {"report.md", "report.html", TABLE1_FIGURE, CURVES_FIGURE}
    return (out / "report.md").read_text()


@pytest.fixture(scope="module")
def report(sweep_dir) -> Report:
    """The report of report_md, built directly."""
    return Report(load_runs(sweep_dir, progress=False), load_paper_results(), reps=20000, seed=3)


# Brute force: the report's definitions written out directly.


def seed_values(variant: str, env_id: str, step: float | None = None) -> np.ndarray:
    """Each seed's Table 1 score at ``step`` (default: its final step, at most 1M), from the written curves."""
    final, steps = FINALS[(variant, env_id)]
    at = min(steps[-1], 1_000_000) if step is None else step
    values = []
    for value in final:
        curve = score_curve(value, steps)
        if env_id in SUCCESS_TASKS:
            curve = np.round(curve * EPISODES) / EPISODES  # the episodes' success fraction
        values.append(np.interp(at, steps, curve))
    return np.array(values)


def final_step(variant: str, env_id: str) -> float:
    return float(min(FINALS[(variant, env_id)][1][-1], 1_000_000))


def column_tasks(column: str) -> list[str]:
    benchmarks = {"dmc": ["dmc-medium", "dmc-hard"], "adroit": ["adroit"], "metaworld": ["metaworld"]}
    benchmarks["all"] = [name for names in benchmarks.values() for name in names]
    return [env_id for name in benchmarks[column] for env_id in PAPER_TASKS[name]]


def measured(variant: str, column: str) -> list[str]:
    return [env_id for env_id in column_tasks(column) if (variant, env_id) in FINALS]


def exact_bootstrap_quantiles(per_task: list[np.ndarray], probabilities: list[float]) -> list[float]:
    """Quantiles of the exact bootstrap distribution of the mean over tasks of each task's seed mean: every
    resample of every task enumerated, the tasks' distributions convolved."""
    distribution = Counter({0.0: 1.0})
    for values in per_task:
        n = len(values)
        means = Counter()
        for draw in itertools.product(range(n), repeat=n):
            means[round(float(np.mean(values[list(draw)])) / len(per_task), 12)] += n**-n
        combined = Counter()
        for total, p in distribution.items():
            for mean, q in means.items():
                combined[round(total + mean, 12)] += p * q
        distribution = combined
    atoms = sorted(distribution)
    cumulative = np.cumsum([distribution[atom] for atom in atoms])
    return [atoms[int(np.searchsorted(cumulative, probability - 1e-12))] for probability in probabilities]


def klass(relative: float) -> str:
    if relative > 0.01:
        return "positive"
    if relative >= -0.01:
        return "neutral"
    if relative >= -0.05:
        return "mildly negative"
    if relative >= -0.1:
        return "damaging"
    return "catastrophic"


def relative(variant: str, column: str) -> tuple[float, int]:
    shared = [env_id for env_id in measured(variant, column) if ("vsimba", env_id) in FINALS]
    ours, base = [], []
    for env_id in shared:
        step = min(final_step(variant, env_id), final_step("vsimba", env_id))
        ours.append(seed_values(variant, env_id, step).mean())
        base.append(seed_values("vsimba", env_id, step).mean())
    return (np.mean(ours) - np.mean(base)) / np.mean(base), len(shared)


def table_lines(markdown: str, section: str) -> list[list[str]]:
    """The rows of the first table after ``section``, each a list of its cells."""
    text = markdown[markdown.index(section) :]
    rows = []
    for line in text.splitlines():
        if line.startswith("| ") and not line.startswith("|---"):
            rows.append([cell.strip() for cell in re.split(r"(?<!\\)\|", line)[1:-1]])
        elif rows and not line.startswith("|"):
            break
    return rows


def table_rows(markdown: str, section: str) -> dict[str, list[str]]:
    """The rows of the first table after ``section``: first cell -> the other cells (the last row of a name)."""
    return {cells[0]: cells[1:] for cells in table_lines(markdown, section)}


def parse_interval(cell: str) -> tuple[float, float, float]:
    match = re.search(r"(-?\d+\.\d+) \[(-?\d+\.\d+), (-?\d+\.\d+)\]", cell)
    assert match, cell
    return float(match.group(1)), float(match.group(2)), float(match.group(3))


# The paper's numbers.


def test_paper_numbers_are_table_1_as_printed():
    paper = load_paper_results()
    assert paper.path == PAPER_RESULTS_FILE and PAPER_RESULTS_FILE.is_file()
    assert [row.variant for row in paper.rows] == list(TABLE_1)
    assert {row.variant for row in paper.rows} <= set(VARIANTS)  # each row is a sweep variant
    for row in paper.rows:
        assert row.source.startswith("Table 1, row")
        for key, (value, spread, colour) in zip(COLUMNS, TABLE_1[row.variant], strict=True):
            cell = row.cells[key]
            assert (cell.value, cell.spread, cell.effect) == (value, spread, colour), (row.variant, key)
    assert paper.seeds == 3 and paper.env_steps == 1_000_000
    assert [(c.key, c.tasks) for c in paper.columns.values()] == [("dmc", 18), ("adroit", 3), ("metaworld", 8),
                                                                   ("all", 29)]  # fmt: skip
    for column in paper.columns.values():
        assert len(column.env_ids) == column.tasks
    hours = {row.variant: (row.hours, row.device) for row in paper.compute}
    assert hours == {"vsimba": (4.8, "NVIDIA RTX 3090"), "drqv2": (5.4, hours["drqv2"][1])}


def test_colour_classes_reproduce_the_papers_cells():
    """The caption's classes applied to the paper's own values give the colour of every cell of Table 1."""
    paper = load_paper_results()
    reference = TABLE_1["vsimba"]
    for variant, cells in TABLE_1.items():
        if variant == "vsimba":
            continue
        for (value, _, colour), (base, _, _) in zip(cells, reference, strict=True):
            rel = (value - base) / base
            assert effect_class(rel, paper.classes) == colour == klass(rel), (variant, value)
    # The edges: "positive" is (0.01, inf), the others [low, high); [-0.01, 0.01] is neutral.
    edges = {0.0100001: "positive", 0.01: "neutral", -0.01: "neutral", -0.0100001: "mildly negative",
             -0.05: "mildly negative", -0.0500001: "damaging", -0.1: "damaging", -0.1000001: "catastrophic",
             -1.0: "catastrophic", -1.5: "catastrophic"}  # fmt: skip
    for rel, name in edges.items():
        assert effect_class(rel, paper.classes) == name == klass(rel), rel


def test_bad_paper_results_file_is_named(tmp_path):
    bad = tmp_path / "paper.yaml"
    bad.write_text("table1: {rows: []}\n")
    with pytest.raises(ValueError, match=r"paper\.yaml is not a paper results file: KeyError"):
        load_paper_results(bad)


# report.md against the brute force.


def test_table_1_cells(report_md):
    rows = table_rows(report_md, "## Table 1")
    assert len(rows) == 1 + 8  # the header and the 8 rows of Table 1
    labels = {row.variant: row.label for row in load_paper_results().rows}
    for variant, paper_cells in TABLE_1.items():
        cells = rows[f"{labels[variant]}<br>`{variant}`"]
        for column, cell, (paper_value, spread, colour) in zip(COLUMNS, cells, paper_cells, strict=True):
            assert cell, (variant, column)  # never empty
            lines = cell.split("<br>")
            paper_line = f"paper {paper_value:.3f} ± {spread:.3f}"
            if colour:
                paper_rel = (paper_value - TABLE_1["vsimba"][COLUMNS.index(column)][0]) / TABLE_1["vsimba"][
                    COLUMNS.index(column)
                ][0]
                paper_line += f" ({paper_rel:+.3f} {colour})"
            assert lines[1] == paper_line
            tasks = measured(variant, column)
            if not tasks:
                assert lines[0] == "**not run**", (variant, column)
                continue
            per_task = [seed_values(variant, env_id) for env_id in tasks]
            mean = np.mean([values.mean() for values in per_task])
            value, low, high = parse_interval(lines[0])
            assert value == float(f"{mean:.3f}"), (variant, column)
            # The CI: quantiles of the exact bootstrap distribution (Monte Carlo error of 20000 resamples << 0.005).
            q = exact_bootstrap_quantiles(per_task, [0.02, 0.03, 0.97, 0.98])
            assert q[0] - ROUND <= low <= q[1] + ROUND and q[2] - ROUND <= high <= q[3] + ROUND, (variant, column)
            rest = lines[2:]
            if variant != "vsimba":
                rel, shared = relative(variant, column)
                on = "" if shared == len(tasks) else f" on {shared} shared task{'s' if shared > 1 else ''}"
                assert rest.pop(0) == f"vs V-Simba: {rel:+.3f} {klass(rel)}{on}", (variant, column)
            paper_vsimba = TABLE_1["vsimba"][COLUMNS.index(column)][0]
            assert rest.pop(0) == f"vs paper's V-Simba: {mean - paper_vsimba:+.3f}", (variant, column)
            # The partial-run label: tasks, seeds, env steps where the cell has fewer than the paper's.
            n_tasks = len(column_tasks(column))
            seeds = {len(FINALS[(variant, env_id)][0]) for env_id in tasks}
            steps = {final_step(variant, env_id) for env_id in tasks}
            expected = [f"{len(tasks)}/{n_tasks} tasks"]
            if min(seeds) < 3:
                expected.append(f"{min(seeds)} seeds")
            if min(steps) < 1_000_000:
                span = "-".join(dict.fromkeys("1M" if step == 1e6 else f"{step / 1000:.0f}k" for step in sorted(steps)))
                expected.append(f"{span} env steps")
            assert rest == [f"_{', '.join(expected)}_"], (variant, column)


def test_partial_labels_and_effects_read_as_expected(report_md):
    """The values the brute force checks, written out once for a reader."""
    rows = table_rows(report_md, "## Table 1")
    no_ln = rows["(a) No Normalization Layers<br>`no-ln`"]
    assert no_ln[0].endswith("<br>_3/18 tasks, 2 seeds, 200k env steps_")
    assert no_ln[3].endswith("<br>_4/29 tasks, 2 seeds, 200k env steps_")
    assert "vs V-Simba: -0.081 damaging" in no_ln[0]  # at 200k env steps: 0.0698 against V-Simba's 0.0760 there
    assert "not run" in no_ln[2]
    mse = rows["(f) No Categorical Critic<br>`mse-critic`"]
    assert "vs V-Simba: +0.239 positive" in mse[0] and "vs V-Simba: -0.556 catastrophic" in mse[2]  # at 500k env steps
    assert "_1/18 tasks_" in mse[0]
    no_wd = rows["(e) No Weight Decay<br>`no-wd`"]  # planned, one run before its first evaluation
    assert all(cell.startswith("**not run**") for cell in no_wd)
    other = table_rows(report_md, "Variants of this sweep outside Table 1")
    assert list(other) == ["Row", "DrQ-v2 networks<br>`drqv2`"]
    assert other["DrQ-v2 networks<br>`drqv2`"][0].split("<br>")[1] == "paper: not in Table 1"
    assert "Sweep status: 105 runs: 66 queued, 1 running, 38 done, 0 failed." in report_md
    # No empty cell anywhere.
    for line in report_md.splitlines():
        if line.startswith("| "):
            assert all(cell.strip() for cell in re.split(r"(?<!\\)\|", line)[1:-1]), line


def test_per_task_scores_and_flags(report_md):
    rows = table_rows(report_md, "**DMC (18)**")
    header = rows.pop("Task")
    variants = ["vsimba", "no-ln", "no-wd", "mse-critic", "drqv2"]  # V-Simba, Table 1's order, the others
    assert header == ["V-Simba", "(a) No Normalization Layers", "(e) No Weight Decay", "(f) No Categorical Critic",
                      "DrQ-v2 networks", "CI above V-Simba's"]  # fmt: skip
    assert list(rows) == ["cheetah-run", "walker-run", "dog-run"]  # the paper's order
    for task, env_id in (("cheetah-run", CHEETAH), ("walker-run", WALKER), ("dog-run", DOG)):
        intervals = {}
        for variant, cell in zip(variants, rows[task][:-1], strict=True):
            if (variant, env_id) not in FINALS:
                assert cell == "not run"
                continue
            values = seed_values(variant, env_id)
            value, low, high = parse_interval(cell)
            q = exact_bootstrap_quantiles([values], [0.02, 0.03, 0.97, 0.98])
            assert value == float(f"{values.mean():.3f}")
            assert q[0] - ROUND <= low <= q[1] + ROUND and q[2] - ROUND <= high <= q[3] + ROUND
            intervals[variant] = (low, high)
            short = [f"{len(values)} seeds"] if len(values) < 3 else []
            short += ["200k env steps"] if final_step(variant, env_id) < 1e6 else []
            assert cell.split("<br>")[1] == (", ".join(short) or "3 seeds")
        flagged = [name for variant, name in (("no-ln", "(a) No Normalization Layers"),
                                              ("mse-critic", "(f) No Categorical Critic"),
                                              ("drqv2", "DrQ-v2 networks"))
                   if variant in intervals and intervals["vsimba"][1] < intervals[variant][0]]  # fmt: skip
        assert rows[task][-1] == (", ".join(flagged) or "none")
    assert rows["cheetah-run"][-1] == "(f) No Categorical Critic"  # 0.80-0.83 against 0.60-0.72
    assert "cartpole-balance" in table_rows(report_md, "**Other tasks (not in Table 1)**")


def test_compute_from_the_runs_logs(report_md):
    lines = table_lines(report_md, "## Compute")
    assert lines.pop(0) == ["Variant", "Device", "Hardware", "Runs", "Env steps/s", "Updates/s",
                            "Hours per 1M env steps", "Setting", "Paper"]  # fmt: skip
    rows = {(cells[0], cells[1]): cells[2:] for cells in lines}
    count = Counter()
    for (variant, _), (final, _) in FINALS.items():
        count[variant] += len(final)
    count["no-ln"] -= 1  # its resumed run is a row of its own
    recorded = "<br>".join([*MACHINE_LINES, "host node1"])
    moved = "<br>".join([*MACHINE_LINES, "then:", *MACHINE_LINES, "hosts node1, node2"])
    for variant, name, device, hardware in (
        ("vsimba", "V-Simba", A100_DEVICE, recorded),
        ("no-ln", "(a) No Normalization Layers", A100_DEVICE, recorded),
        ("mse-critic", "(f) No Categorical Critic", "cuda on node1", "not recorded"),  # no hardware.json
        ("drqv2", "DrQ-v2 networks", A100_DEVICE, recorded),
    ):
        cells = rows[(name, device)]
        env_rate, updates_per_env_step = SPEED[variant]
        assert cells[:2] == [hardware, str(count[variant])], variant
        assert float(cells[2]) == pytest.approx(env_rate, rel=1e-3)
        assert float(cells[3]) == pytest.approx(env_rate * updates_per_env_step, rel=1e-3)
        assert float(cells[4]) == pytest.approx(1e6 / env_rate / 3600, rel=1e-3)
        assert cells[5] == "batch 256, 84x84, action repeat 2"
    # The run resumed on another machine: both machines, in order, and its own speed.
    cells = rows[("(a) No Normalization Layers", f"{A100_DEVICE}<br>then {H100_DEVICE}")]
    assert cells[:2] == [moved, "1"] and float(cells[2]) == pytest.approx(SPEED["no-ln"][0], rel=1e-3)
    assert len(lines) == 6  # the four groups above, the moved run, and (e) not run
    assert rows[("V-Simba", A100_DEVICE)][6] == "4.8 h on NVIDIA RTX 3090"
    assert rows[("DrQ-v2 networks", A100_DEVICE)][6].startswith("5.4 h on")
    assert rows[("(e) No Weight Decay", "not run")][:2] == ["not run", "0"]
    assert (
        f"This sweep on {A100_DEVICE} ({'; '.join(MACHINE_LINES)}): V-Simba / DrQ-v2 hours per 1M env steps = "
        f"{48.0 / 60.0:.3f} (over 1 task both ran there)."
    ) in report_md
    assert "This sweep on cuda on node1" not in report_md  # no V-Simba run without hardware.json
    assert "pools runs resumed on another machine" in report_md
    assert "4.8 h / 5.4 h = 0.889" in report_md


def test_report_is_reproducible_and_the_html_matches(sweep_dir, tmp_path, report_md):
    first = report_sweep(sweep_dir, tmp_path / "a", reps=20000, seed=3)
    assert first[0].read_text() == report_md
    other = report_sweep(sweep_dir, tmp_path / "b", reps=20000, seed=4)[0].read_text()
    assert other != report_md  # another bootstrap seed moves some bound
    strip = lambda text: re.sub(r"\[[^\]]*\]|seed \d", "", text)  # noqa: E731
    assert strip(other) == strip(report_md)  # and nothing else
    page = first[1].read_text()
    tables = sum(line.startswith("|---") for line in report_md.splitlines())
    assert page.startswith("<!DOCTYPE html>") and page.count("<table>") == tables
    assert 'class="positive"' in page and 'class="damaging"' in page and "not run" in page


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_html_embeds_the_figures_that_report_md_links(sweep_dir, tmp_path):
    written = report_sweep(sweep_dir, tmp_path, reps=200)
    markdown, page = written[0].read_text(), written[1].read_text()
    assert [path.name for path in written[2:]] == [TABLE1_FIGURE, CURVES_FIGURE]
    embedded = re.findall(r'<img alt="[^"]+" src="data:image/png;base64,([A-Za-z0-9+/=]+)">', page)
    assert len(embedded) == page.count("<img") == 2
    assert not re.search(r'(?:src|href)="(?!data:)', page)  # one self-contained file
    sections = [markdown.index(title) for title in ("## Table 1", "## Learning curves", "## Per task")]
    for data, path, (start, end) in zip(embedded, written[2:], itertools.pairwise(sections), strict=True):
        png = base64.b64decode(data, validate=True)
        assert png.startswith(PNG_SIGNATURE) and png == path.read_bytes()
        image = imread(io.BytesIO(png), format="png")
        assert image.shape[0] > 300 and image.shape[1] > 1000 and image[..., :3].std() > 0.05  # drawn, not blank
        assert start < markdown.index(f"]({path.name})") < end  # linked in its section


def test_curves_figure_plots_each_suites_mean_over_tasks(report):
    """The curves against the brute force (the mean over tasks of the seeds' mean at each evaluation point, the band
    at the last point against the exact bootstrap distribution); the figure draws exactly those arrays."""
    curves = report.suite_curves()
    assert list(curves) == ["DMC (18)", "Adroit (3)", "Meta-World (8)"]
    assert list(curves["DMC (18)"]) == ["vsimba", "no-ln", "mse-critic", "drqv2"]
    for (title, panel), column in zip(curves.items(), COLUMNS, strict=False):
        assert title.lower().replace("-", "").startswith(column)
        assert list(panel) == [v for v in ("vsimba", "no-ln", "mse-critic", "drqv2") if measured(v, column)]
        for variant, estimate in panel.items():
            tasks = measured(variant, column)
            schedules = [FINALS[(variant, env_id)][1] for env_id in tasks]
            grid = np.unique(np.concatenate(schedules))
            grid = grid[(grid >= max(s[0] for s in schedules)) & (grid <= min(s[-1] for s in schedules))]
            np.testing.assert_array_equal(estimate.steps, grid)
            brute = [np.mean([seed_values(variant, env_id, step).mean() for env_id in tasks]) for step in grid]
            np.testing.assert_allclose(estimate.value, brute, rtol=0, atol=1e-12)
            assert estimate.runs == tuple(len(FINALS[(variant, env_id)][0]) for env_id in tasks)
            q = exact_bootstrap_quantiles([seed_values(variant, env_id, grid[-1]) for env_id in tasks],
                                          [0.02, 0.03, 0.97, 0.98])  # fmt: skip
            assert q[0] - 1e-9 <= estimate.low[-1] <= q[1] + 1e-9 and q[2] - 1e-9 <= estimate.high[-1] <= q[3] + 1e-9
    dmc = load_paper_results().columns["dmc"]
    assert curves["DMC (18)"]["vsimba"].value[-1] == pytest.approx(report.column_aggregate("vsimba", dmc).value)

    figure = report.curves_figure()
    colours = {}
    for ax, (title, panel) in zip(figure.axes, curves.items(), strict=True):
        assert ax.get_title() == title and len(ax.lines) == len(ax.collections) == len(panel)
        total = int(re.search(r"\((\d+)\)", title).group(1))
        for line, band, (variant, estimate) in zip(ax.lines, ax.collections, panel.items(), strict=True):
            assert line.get_label() == f"{report.label(variant)} ({len(estimate.runs)}/{total} tasks)"
            np.testing.assert_array_equal(line.get_xdata(), estimate.steps)
            np.testing.assert_array_equal(line.get_ydata(), estimate.value)
            corners = {tuple(vertex) for vertex in band.get_paths()[0].vertices}
            assert set(zip(estimate.steps, estimate.high, strict=True)) <= corners
            assert set(zip(estimate.steps, estimate.low, strict=True)) <= corners
            assert colours.setdefault(variant, line.get_color()) == line.get_color()  # one colour per variant
    assert len(set(colours.values())) == len(colours)


def test_table1_figure_plots_the_tables_cells(report, report_md):
    """Each bar is the cell of report.md's Table 1 (value, CI) beside the paper's value and spread as printed."""
    rows = table_rows(report_md, "## Table 1")
    paper = load_paper_results()
    bars = report.table1_bars()
    figure = report.table1_figure()
    assert list(bars) == [column.title for column in paper.columns.values()]
    assert [label.get_text() for label in figure.axes[0].get_yticklabels()] == [row.label for row in paper.rows]
    assert figure.axes[0].yaxis_inverted()  # V-Simba on top, as in the table
    for ax, column, (title, panel) in zip(figure.axes, COLUMNS, bars.items(), strict=True):
        assert ax.get_title() == title
        ours, theirs = [container for container in ax.containers if isinstance(container, BarContainer)]
        assert (ours.get_label(), theirs.get_label()) == (MEASURED_LABEL, PAPER_LABEL)
        (our_errors,), (their_errors,) = ours.errorbar.lines[2], theirs.errorbar.lines[2]
        for index, (bar, row) in enumerate(zip(panel, paper.rows, strict=True)):
            cell = rows[f"{row.label}<br>`{row.variant}`"][COLUMNS.index(column)].split("<br>")[0]
            segment = our_errors.get_segments()[index][:, 0]
            if cell == "**not run**":
                assert bar.value is None and ours.patches[index].get_width() == 0 and segment[0] == segment[1]
            else:
                value, low, high = parse_interval(cell)
                assert (round(bar.value, 3), round(bar.low, 3), round(bar.high, 3)) == (value, low, high)
                assert ours.patches[index].get_width() == bar.value
                np.testing.assert_allclose(segment, [bar.low, bar.high], rtol=0, atol=1e-12)
            paper_value, spread, _ = TABLE_1[row.variant][COLUMNS.index(column)]
            assert (bar.paper_value, bar.paper_spread, theirs.patches[index].get_width()) == (paper_value, spread,
                                                                                              paper_value)  # fmt: skip
            np.testing.assert_allclose(their_errors.get_segments()[index][:, 0], [paper_value - spread,
                                       paper_value + spread], atol=1e-12)  # fmt: skip


def test_single_benchmark_and_errors(tmp_path, sweep_dir):
    # A single benchmark, a plain `train -f` folder (no sweep.json): its vsimba_sac runs are the V-Simba row.
    runs = plan_runs(tmp_path / "one", [DOOR], ["0-2"], ["vsimba"])
    for run in runs:
        write_run(run, FINALS[("vsimba", DOOR)][0], FULL, run.seed)
        (run.folder / LOG_FILE).unlink()
        (run.folder / RUN_FILE).unlink()
        (run.run_dir / HARDWARE_FILE).unlink()
    markdown = report_sweep(tmp_path / "one", tmp_path / "out", reps=200)[0]
    text = markdown.read_text()
    assert "Sweep status" not in text
    row = table_rows(text, "## Table 1")["V-Simba<br>`vsimba`"]
    assert row[0].startswith("**not run**") and row[2].startswith("**not run**")
    assert row[1].startswith(f"**{seed_values('vsimba', DOOR).mean():.3f} [") and "_1/3 tasks_" in row[1]
    assert table_rows(text, "## Compute")["V-Simba"][:3] == ["unknown on unknown", "not recorded", "3"]
    assert "This sweep: V-Simba / DrQ-v2 not run (needs runs of both `vsimba` and `drqv2` on one machine)." in text
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        report_sweep(tmp_path / "missing")
    with pytest.raises(ValueError, match="--reps must be at least 1"):
        report_sweep(sweep_dir, tmp_path / "x", reps=0)


def test_sweep_before_any_evaluation_reads_not_run(tmp_path):
    runs = plan_runs(tmp_path / "empty", [CHEETAH], ["0"], ["vsimba"])
    write_json(tmp_path / "empty" / SWEEP_FILE, {"argv": None, "runs": [run.to_dict() for run in runs]})
    written = report_sweep(tmp_path / "empty", reps=10)
    assert [path.name for path in written] == ["report.md", "report.html", TABLE1_FIGURE]  # no curves to draw
    text = written[0].read_text()
    assert "1 runs: 1 queued" in text and "No task has an evaluation yet" in text
    assert "No Table 1 task has an evaluation yet: not run." in text and CURVES_FIGURE not in text
    assert table_rows(text, "## Table 1")["V-Simba<br>`vsimba`"][0] == "**not run**<br>paper 0.467 ± 0.075"


def test_command_line_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit, match="2"):
        main(["report", str(tmp_path / "missing")])
    assert capsys.readouterr().err.startswith(f"sb3-vsimba: error: {tmp_path / 'missing'} is not a folder")


def test_speed_of_a_resumed_run_adds_its_attempts(tmp_path):
    """Attempt 1 to 500k agent steps at 60 env steps/s, then an attempt resumed at 300k (its own Monitor folder) at
    30 env steps/s: each attempt is measured from its own start (the resumed one from its first logged step)."""
    (run,) = plan_runs(tmp_path / "resumed", [CHEETAH], ["0"], ["vsimba"])
    write_run(run, [0.5], FULL, 0)
    resumed = run.run_dir / "monitor_resumed_at_300000"
    resumed.mkdir()
    episode_seconds = EPISODE * ACTION_REPEAT / 30.0
    rows = [f"1.0,{EPISODE},{episode_seconds * k:.6f}" for k in range(1, 201)]
    (resumed / "0.monitor.csv").write_text('#{"t_start": 5.0}\nr,l,t\n' + "\n".join(rows) + "\n")
    tables = [write_sb3_table({"total_timesteps": 300_000 + EPISODE * k, "n_updates": 300_000 + EPISODE * k})
              for k in range(4, 201, 4)]  # fmt: skip
    with (run.folder / LOG_FILE).open("a") as log:
        log.write("\n=== attempt 2 on node1\nUsing cuda device\n" + "\n".join(tables))
    markdown = report_sweep(tmp_path / "resumed", tmp_path / "out", reps=10)[0]
    seconds = 1000 * EPISODE * ACTION_REPEAT / 60.0 + 196 * episode_seconds
    agent_steps = 500_000 + 198 * EPISODE
    cells = table_rows(markdown.read_text(), "## Compute")["V-Simba"]
    assert float(cells[3]) == pytest.approx(agent_steps * ACTION_REPEAT / seconds, rel=1e-3)
    assert float(cells[4]) == pytest.approx(agent_steps / seconds, rel=1e-3)  # one update per agent step
