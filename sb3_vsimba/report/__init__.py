"""The paper's Table 1 and compute claim beside a sweep's own numbers (``sb3-vsimba report SWEEP_DIR``).

The paper's numbers live in one data file, ``sb3_vsimba/data/paper_results.yaml`` (shipped in the wheel), each with
the table and row it is printed in. The sweep's numbers come from its runs' files, read by
:func:`sb3_vsimba.plots.load_runs` (a run's variant from its ``sweep_run.json``). The package's parts:

- :mod:`~sb3_vsimba.report.paper`: the paper's numbers (:func:`load_paper_results`) and the caption's colour
  classes (:func:`effect_class`);
- :mod:`~sb3_vsimba.report.scores`: the sweep's scores in the paper's units, each task's final score over seeds,
  a Table 1 cell's mean over tasks with its stratified bootstrap interval (rliable's protocol), the relative
  difference to the sweep's own V-Simba row, a suite's learning curve;
- :mod:`~sb3_vsimba.report.compute`: env steps and updates per second from the runs' ``Monitor`` files and
  ``train.log``, and the machine from each run's ``hardware.json`` (:mod:`sb3_vsimba.hardware`);
- :mod:`~sb3_vsimba.report.render`: :class:`Report`, its tables and figures, rendered as ``report.md`` (the figures
  as PNG files beside it) and as one self-contained ``report.html``;
- :mod:`~sb3_vsimba.report.cli`: :func:`report_sweep` and the command line.

Written here, not taken from rliable or SB3: neither reads a run's logs back, nor knows the paper's numbers.
"""

from sb3_vsimba.report.cli import report, report_sweep
from sb3_vsimba.report.compute import HARDWARE_NOT_RECORDED, RunSpeed, machine_of, read_speed, speed_ratio
from sb3_vsimba.report.paper import (
    BASELINE,
    NEUTRAL,
    PAPER_RESULTS_FILE,
    REFERENCE,
    Column,
    EffectClass,
    PaperCell,
    PaperCompute,
    PaperResults,
    PaperRow,
    effect_class,
    load_paper_results,
)
from sb3_vsimba.report.render import (
    CLASS_COLOURS,
    CURVES_FIGURE,
    NOT_RUN,
    TABLE1_FIGURE,
    Cell,
    Report,
    Section,
    Table,
    partial_label,
)
from sb3_vsimba.report.scores import (
    DMC_MAX_RETURN,
    Aggregate,
    TaskScore,
    aggregate,
    normalised_scores,
    relative_difference,
    suite_curve,
    task_score,
    variant_of,
)

__all__ = [
    "BASELINE",
    "CLASS_COLOURS",
    "CURVES_FIGURE",
    "DMC_MAX_RETURN",
    "HARDWARE_NOT_RECORDED",
    "NEUTRAL",
    "NOT_RUN",
    "PAPER_RESULTS_FILE",
    "REFERENCE",
    "TABLE1_FIGURE",
    "Aggregate",
    "Cell",
    "Column",
    "EffectClass",
    "PaperCell",
    "PaperCompute",
    "PaperResults",
    "PaperRow",
    "Report",
    "RunSpeed",
    "Section",
    "Table",
    "TaskScore",
    "aggregate",
    "effect_class",
    "load_paper_results",
    "machine_of",
    "normalised_scores",
    "partial_label",
    "read_speed",
    "relative_difference",
    "report",
    "report_sweep",
    "speed_ratio",
    "suite_curve",
    "task_score",
    "variant_of",
]
