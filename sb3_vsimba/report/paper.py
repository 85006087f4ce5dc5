"""The paper's published numbers: Table 1 and the compute claim, read from ``sb3_vsimba/data/paper_results.yaml``.

The data file is shipped in the wheel; each number carries the table and row it is printed in, and
``tests/test_report.py`` checks them against Table 1 as printed. :func:`effect_class` applies the caption's colour
classes to a relative difference.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from sb3_vsimba.envs import PAPER_TASKS
from sb3_vsimba.errors import InvalidValueError

#: The packaged data file of the paper's numbers.
PAPER_RESULTS_FILE = Path(__file__).resolve().parent.parent / "data" / "paper_results.yaml"

#: The name this report gives a relative difference in [-0.01, 0.01], which the caption leaves uncoloured.
NEUTRAL = "neutral"

#: The variant of the reference row, and the rl-zoo algorithm that a plain ``train`` log folder's V-Simba runs have.
REFERENCE, REFERENCE_ALGO = "vsimba", "vsimba_sac"

#: The variant of the compute claim's baseline (DrQ-v2's networks in the same SAC, the paper's Figure 1).
BASELINE = "drqv2"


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
