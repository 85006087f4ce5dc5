"""A sweep from Python: tasks x seeds x variants, each run one ``sb3-vsimba train`` placed by Ray, then the plots.

``plan_runs`` checks the grid and gives each run's command line and resource estimate without starting anything
(``sb3-vsimba sweep --dry-run``); ``run_sweep`` runs it on an embedded local Ray (or a cluster: ``address="auto"``),
retrying a run whose process dies from its newest checkpoint; rerunning it skips the finished runs.
``sweep_status`` reads the state back, and ``plot_log_dir`` draws the variants side by side (``sb3-vsimba plot``).
Needs the ``[sweep]`` extra (Ray); docs/guide/sweeps.md has the options.

    python examples/sweep_from_python.py           # 2 tasks x 3 seeds x V-Simba and DrQ-v2, 100k steps each (GPUs)
    python examples/sweep_from_python.py --smoke   # seconds: one tiny run
"""

from __future__ import annotations

import argparse

from sb3_vsimba.plots import plot_log_dir
from sb3_vsimba.sweep import plan_runs, run_sweep, sweep_status

STORAGE = "sweep_example"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="shrink everything to seconds (the tests run this)")
    args = parser.parse_args()
    if args.smoke:
        grid = dict(tasks=["dmc-cartpole-balance"], seeds=["0"], variants=["vsimba"])
        options = dict(
            n_timesteps=60,
            env_kwargs=["image_size:32", "action_repeat:20", "shadows:False"],
            hyperparams=["buffer_size:200", "learning_starts:40", "batch_size:8"],
            train_options=["--eval-freq", "30", "--eval-episodes", "1"],
        )
        resources = dict(cpus_per_run=1, gpus_per_run=0)
    else:
        grid = dict(tasks=["dmc-cartpole-swingup", "dmc-cup-catch"], seeds=["0-2"], variants=["vsimba", "drqv2"])
        options = dict(n_timesteps=100_000, train_options=["--eval-freq", "10000"])
        resources = dict(cpus_per_run=2, gpus_per_run=0.25)  # four runs per GPU

    for run in plan_runs(STORAGE, **grid, **options):
        print(f"{run.key}: {run.n_timesteps} agent steps, replay {run.replay_bytes / 2**30:.2f} GiB")
    result = run_sweep(**grid, storage=STORAGE, **options, **resources, status_interval=10)
    for status in sweep_status(STORAGE):
        print(f"{status.key}: {status.state}")
    written = plot_log_dir(STORAGE, f"{STORAGE}/figures", reps=100 if args.smoke else 2000, progress=False)
    print(f"{len(result.started)} runs started; wrote {', '.join(str(path) for path in written)}")


if __name__ == "__main__":
    main()
