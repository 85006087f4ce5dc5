"""``sb3-vsimba report SWEEP_DIR``: read a sweep's runs and write the report (:func:`report_sweep`)."""

import argparse
from collections.abc import Sequence
from pathlib import Path

from sb3_vsimba.errors import InputNotFoundError, InvalidValueError
from sb3_vsimba.plots import load_runs
from sb3_vsimba.report.paper import PAPER_RESULTS_FILE, load_paper_results
from sb3_vsimba.report.render import Report


def report_sweep(
    sweep_dir: str | Path,
    out_dir: str | Path | None = None,
    reps: int = 2000,
    seed: int = 0,
    paper_results: str | Path = PAPER_RESULTS_FILE,
) -> list[Path]:
    """Read a sweep (or any ``sb3-vsimba train -f`` folder) and write ``report.md``, ``report.html`` and the
    figures ``report.md`` links.

    Works on a partial sweep: runs without an evaluation yet are left out, a missing variant or task reads
    :data:`~sb3_vsimba.report.render.NOT_RUN`.

    :param sweep_dir: the sweep's ``--storage`` folder
    :param out_dir: output folder (default: ``sweep_dir``)
    :param reps: bootstrap resamples per interval
    :param seed: seed of the bootstrap
    :param paper_results: the paper's numbers (default: the packaged data file)
    :return: the files written (:meth:`Report.write`): ``report.md``, ``report.html``, then the figures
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
        "against the paper's compute claim with each run's hardware, learning curves per suite and Table 1 as bars. "
        "Writes report.md (with the figures as PNG files beside it) and report.html (one self-contained page); works "
        "on a partial sweep.",
    )
    parser.add_argument("sweep_dir", help="the --storage folder of `sb3-vsimba sweep` (or a `train -f` folder)")
    parser.add_argument("--out", help="output folder of report.md, report.html and the figures (default: SWEEP_DIR)")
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
