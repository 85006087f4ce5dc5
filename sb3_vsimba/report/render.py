"""The report's text, tables and figures, rendered as Markdown (``report.md``) and as one self-contained HTML page
(``report.html``, cells coloured by class, figures embedded as PNG ``data:`` URIs).

:class:`Report` sets a sweep's runs beside the paper's numbers: Table 1 (:mod:`~sb3_vsimba.report.scores`'s cells
beside :mod:`~sb3_vsimba.report.paper`'s), the final score per task, the aggregate learning curves per suite and
Table 1 as bars (drawn by :mod:`sb3_vsimba.plots`), and the compute table (:mod:`~sb3_vsimba.report.compute`: speed
per variant and machine, the hardware each run recorded).
"""

import base64
import html
import re
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from matplotlib.figure import Figure

from sb3_vsimba.plots import (
    Estimate,
    PaperBar,
    Run,
    algo_label,
    figure_png,
    paper_bars_figure,
    suite_curves_figure,
    task_label,
)
from sb3_vsimba.report.compute import HARDWARE_NOT_RECORDED, RunSpeed, machine_of, read_speed, speed_ratio
from sb3_vsimba.report.paper import BASELINE, NEUTRAL, REFERENCE, Column, PaperResults, effect_class
from sb3_vsimba.report.scores import (
    Aggregate,
    TaskScore,
    aggregate,
    relative_difference,
    suite_curve,
    task_score,
    variant_of,
)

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

#: The figures' files beside ``report.md`` (``report.html`` embeds them): Table 1 as bars, the suites' curves.
TABLE1_FIGURE, CURVES_FIGURE = "report_table1.png", "report_curves.png"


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
class Image:
    """A figure of the report: a PNG file beside ``report.md``, embedded in ``report.html`` as a ``data:`` URI.

    :param name: its file name
    :param alt: its text alternative
    :param png: the PNG file's contents
    """

    name: str
    alt: str
    png: bytes


@dataclass
class Section:
    """A titled section: paragraphs (``**bold**``, ``_italics_``, ```code``` marked), tables and figures, in order."""

    title: str
    blocks: list[str | Table | Image] = field(default_factory=list)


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


def _hardware_lines(machine: tuple[tuple[str, ...], ...], speeds: Sequence[RunSpeed]) -> list[str]:
    """The compute table's hardware cell: each machine's lines after its device, and the hosts of recorded runs."""
    lines: list[str] = []
    for index, (_, *rest) in enumerate(machine):
        lines += (["then:"] if index else []) + rest
    if machine[0][1:] != (HARDWARE_NOT_RECORDED,):
        hosts = sorted({host for speed in speeds for host in speed.host.split(", ")})
        lines.append(f"{'host' if len(hosts) == 1 else 'hosts'} {', '.join(hosts)}")
    return lines


def _machine_text(lines: tuple[str, ...]) -> str:
    """One machine in a sentence: ``"<device and model> (<CPU share>; RAM <size> GiB; torch <version>, ...)"``."""
    device, *rest = lines
    if rest == [HARDWARE_NOT_RECORDED]:
        return f"{device} (hardware {HARDWARE_NOT_RECORDED})"
    return f"{device} ({'; '.join(rest)})"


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
    :param paper: the paper's numbers (:func:`~sb3_vsimba.report.paper.load_paper_results`)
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
        self._aggregates: dict[tuple[str, str], Aggregate] = {}

    def label(self, variant: str) -> str:
        """The variant's name in the report: its Table 1 row, else its ``plot`` label."""
        row = self.paper.row(variant)
        return row.label if row else algo_label(variant)

    def column_scores(self, variant: str, column: Column) -> list[TaskScore]:
        """The final scores of ``variant`` on the tasks of ``column`` that it measured."""
        return [self.scores[(variant, env_id)] for env_id in column.env_ids if (variant, env_id) in self.scores]

    def column_aggregate(self, variant: str, column: Column) -> Aggregate | None:
        """The sweep's Table 1 cell of ``variant`` in ``column`` (``None``: no task of it measured), computed once:
        the table and the bars of :meth:`table1_figure` show the same numbers."""
        key = (variant, column.key)
        if key not in self._aggregates:
            scores = self.column_scores(variant, column)
            if not scores:
                return None
            self._aggregates[key] = aggregate(scores, self.reps, self.seed)
        return self._aggregates[key]

    def table1_cell(self, variant: str, column: Column) -> Cell:
        """A Table 1 cell: the sweep's value and CI, the paper's, the effect against both V-Simba rows, the label."""
        paper_row, reference = self.paper.row(variant), self.paper.row(REFERENCE)
        paper_cell = paper_row.cells[column.key] if paper_row else None
        scores = self.column_scores(variant, column)
        lines: list[str] = []
        effect = ""
        cell = self.column_aggregate(variant, column)
        if cell is not None:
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
        if cell is not None and reference is not None:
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

    def suite_curves(self) -> dict[str, dict[str, Estimate]]:
        """Each Table 1 suite's learning curve per variant (:func:`~sb3_vsimba.report.scores.suite_curve`): column
        title -> variant -> its curve, for the suites and variants with evaluations."""
        panels: dict[str, dict[str, Estimate]] = {}
        for column in self.paper.columns.values():
            if column.key == "all":
                continue
            curves = {}
            for variant in self.variants:
                runs_by_task = [score.runs for score in self.column_scores(variant, column)]
                if runs_by_task:
                    curves[variant] = suite_curve(runs_by_task, self.reps, self.seed)
            if curves:
                panels[column.title] = curves
        return panels

    def curves_figure(self) -> Figure | None:
        """The suites' learning curves (``None``: no Table 1 task has an evaluation)."""
        panels = self.suite_curves()
        if not panels:
            return None
        labelled = {
            title: {self.label(variant): curve for variant, curve in curves.items()} for title, curves in panels.items()
        }
        return suite_curves_figure(
            labelled,
            tasks={column.title: column.tasks for column in self.paper.columns.values()},
            ylabel="score (return / 1000, success rate)",
            x_is_env_steps=all(run.x_is_env_steps for run in self.runs),
            title=f"Mean over tasks and seeds, 95% stratified bootstrap CI ({self.reps} resamples, seed {self.seed})",
        )

    def table1_bars(self) -> dict[str, list[PaperBar]]:
        """Table 1 as bars: column title -> one :class:`~sb3_vsimba.plots.PaperBar` per row of the paper, this
        sweep's cell (:meth:`column_aggregate`) beside the paper's value."""
        panels: dict[str, list[PaperBar]] = {}
        for column in self.paper.columns.values():
            bars = []
            for row in self.paper.rows:
                cell, paper_cell = self.column_aggregate(row.variant, column), row.cells[column.key]
                measured = (None, None, None) if cell is None else (cell.value, cell.low, cell.high)
                bars.append(PaperBar(row.label, *measured, paper_cell.value, paper_cell.spread))
            panels[column.title] = bars
        return panels

    def table1_figure(self) -> Figure:
        """Table 1 as bars beside the paper's values."""
        return paper_bars_figure(
            self.table1_bars(),
            title="Table 1: this sweep beside the paper",
            xlabel="score (return / 1000, success rate)",
        )

    @cached_property
    def figures(self) -> dict[str, Image]:
        """The report's figures, drawn once: ``"table1"`` always, ``"curves"`` once a Table 1 task has an
        evaluation."""
        figures = {
            "table1": Image(
                TABLE1_FIGURE, "Table 1 as bars: this sweep's values with 95% CIs beside the paper's values",
                figure_png(self.table1_figure()),
            )
        }  # fmt: skip
        curves = self.curves_figure()
        if curves is not None:
            figures["curves"] = Image(
                CURVES_FIGURE, "Learning curves per suite: mean over tasks and seeds with 95% CIs", figure_png(curves)
            )
        return figures

    def compute(self) -> tuple[Table, list[str]]:
        """Speed per variant and machine (:func:`~sb3_vsimba.report.compute.machine_of`), beside the paper's hours,
        and the V-Simba / DrQ-v2 ratio per machine."""
        groups: dict[tuple[str, tuple[tuple[str, ...], ...]], list[RunSpeed]] = defaultdict(list)
        for speed in self.speeds:
            groups[(speed.variant, machine_of(speed))].append(speed)
        paper = {row.variant: row for row in self.paper.compute}
        header = ["Variant", "Device", "Hardware", "Runs", "Env steps/s", "Updates/s", "Hours per 1M env steps",
                  "Setting", "Paper"]  # fmt: skip
        rows = []
        for variant in self.variants:
            machines = sorted(machine for v, machine in groups if v == variant)
            claim = paper.get(variant)
            paper_text = f"{claim.hours:g} h on {claim.device}" if claim else "-"
            if not machines:
                rows.append([Cell([self.label(variant)]), Cell([NOT_RUN]), Cell([NOT_RUN]), Cell(["0"])]
                            + [Cell([NOT_RUN])] * 4 + [Cell([paper_text])])  # fmt: skip
                continue
            for machine in machines:
                speeds = groups[(variant, machine)]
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
                        Cell([line if index == 0 else f"then {line}" for index, (line, *_) in enumerate(machine)]),
                        Cell(_hardware_lines(machine, speeds)),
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
        for machine in sorted({machine for _, machine in groups if len(machine) == 1}):
            ratio = speed_ratio(groups.get((REFERENCE, machine), []), groups.get((BASELINE, machine), []))
            if ratio is not None:
                value, tasks = ratio
                measured.append(
                    f"This sweep on {_machine_text(machine[0])}: V-Simba / DrQ-v2 hours per 1M env steps = "
                    f"{value:.3f} (over {_plural(tasks, 'task')} both ran there)."
                )
        notes += measured
        if not measured:
            notes.append(
                f"This sweep: V-Simba / DrQ-v2 {NOT_RUN} (needs runs of both `{REFERENCE}` and `{BASELINE}` on one "
                "machine)."
            )
        if any(len(machine) > 1 for _, machine in groups):
            notes.append(
                "A row whose device reads `then ...` pools runs resumed on another machine (their `hardware.json` "
                "lists each segment); they enter no ratio."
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
        table1.blocks.append(
            "The same rows as bars, per column: this sweep's value with its 95% CI (the first table's numbers) beside "
            'the paper\'s value ± its spread; a row without runs reads "not run".'
        )
        table1.blocks.append(self.figures["table1"])
        curves = Section("Learning curves per suite")
        curves.blocks.append(
            "Each variant's mean over the suite's tasks (each task the mean over its seeds) in the paper's units, "
            "at every evaluation point that all its runs on the suite reached, with a 95% stratified bootstrap band "
            "(seeds resampled within each task, as in Table 1); the legend counts the tasks measured. A curve ends "
            "where its shortest run ends."
        )
        if "curves" in self.figures:
            curves.blocks.append(self.figures["curves"])
        else:
            curves.blocks.append(f"No Table 1 task has an evaluation yet: {NOT_RUN}.")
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
            "step). Env steps = agent steps x action repeat. The machine is the run's `hardware.json`, written by "
            "`sb3-vsimba train` at each start of training: the torch device and its model (the GPU's name and "
            "memory, or the CPU's model), the CPUs the run could use and its torch threads, the RAM, and the torch, "
            "CUDA and cuDNN versions, then the hosts; a run resumed elsewhere lists each machine (`then ...`). Runs "
            "without the file show the device SB3 logged (`Using <device> device`) and the host, and their "
            f"hardware reads **{HARDWARE_NOT_RECORDED}**. Runs are pooled per variant and machine (total env steps "
            "/ total seconds). Speed depends on the setting: the paper's hours are for "
            f"{paper.compute_setting}; a sweep with another setting is not comparable in absolute terms, only in "
            "the ratio of two variants on the same machine and setting."
        )
        table, notes = self.compute()
        compute.blocks.append(table)
        compute.blocks += notes
        return [intro, table1, curves, tasks, compute]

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
                elif isinstance(block, Image):
                    lines.append(f"![{block.alt}]({block.name})")
                else:
                    lines.append(block)
                lines.append("")
        return "\n".join(lines).rstrip() + "\n"

    def html(self) -> str:
        """The report as one self-contained HTML page (``report.html``): cells coloured by class, the figures
        embedded as PNG ``data:`` URIs."""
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
                elif isinstance(block, Image):
                    data = base64.b64encode(block.png).decode("ascii")
                    alt = html.escape(block.alt)
                    body.append(f'<figure><img alt="{alt}" src="data:image/png;base64,{data}"></figure>')
                else:
                    body.append(f"<p>{_inline(block)}</p>")
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>sb3-vsimba report</title><style>'
            "body{font-family:sans-serif;max-width:90em;margin:2em auto;line-height:1.4}"
            "table{border-collapse:collapse;margin:1em 0}th,td{border:1px solid #bbb;padding:.3em .5em;"
            "vertical-align:top;font-size:.9em}th{background:#eee}figure{margin:1em 0}img{max-width:100%}"
            f"{styles}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n"
        )

    def write(self, out_dir: str | Path) -> list[Path]:
        """Write ``report.md``, ``report.html`` and the figures that ``report.md`` links (:data:`TABLE1_FIGURE`,
        and :data:`CURVES_FIGURE` once a Table 1 task has an evaluation) into ``out_dir`` (created).

        :return: the files written: ``report.md``, ``report.html``, then the figures
        """
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        markdown, page = out_dir / "report.md", out_dir / "report.html"
        markdown.write_text(self.markdown())
        page.write_text(self.html())
        written = [markdown, page]
        for image in self.figures.values():
            written.append(out_dir / image.name)
            written[-1].write_bytes(image.png)
        return written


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
