"""``sb3-vsimba sweep``: the paper's protocol (tasks x seeds x variants) as ``sb3-vsimba train`` runs on Ray
(docs/guide/sweeps.md).

- :mod:`~sb3_vsimba.sweep.grid`: the grid, the variants, each run's command and resource estimate (no Ray);
- :mod:`~sb3_vsimba.sweep.state`: the sweep's files under ``--storage`` and the status table (no Ray);
- :mod:`~sb3_vsimba.sweep.engine`: the Ray tasks, retries from checkpoints, the driver (imports Ray when run);
- :mod:`~sb3_vsimba.sweep.cli`: the command line.

Ray is the ``[sweep]`` extra: importing this package does not import it.
"""

from sb3_vsimba.sweep.engine import SweepResult, run_sweep
from sb3_vsimba.sweep.grid import VARIANTS, RunSpec, Variant, plan_runs
from sb3_vsimba.sweep.state import sweep_status

__all__ = ["VARIANTS", "RunSpec", "SweepResult", "Variant", "plan_runs", "run_sweep", "sweep_status"]
