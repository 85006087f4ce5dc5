"""``sb3-vsimba sweep``: the command line of :func:`~sb3_vsimba.sweep.run_sweep`.

    sb3-vsimba sweep --tasks paper --seeds 0-4 --variants vsimba sac --storage sweeps/paper --gpus-per-run 0.25
    sb3-vsimba sweep --tasks dmc-medium --seeds 0-4 --variants vsimba no-ln no-wd --storage sweeps/table1 --dry-run
    sb3-vsimba sweep --status sweeps/paper

Options the sweep does not know are ``sb3-vsimba train`` options given to every run (``--eval-freq 10000``);
they may also follow a ``--``.
"""

import argparse
from collections.abc import Sequence

from sb3_vsimba.checkpoints.preemption import PREEMPTED_EXIT_CODE
from sb3_vsimba.sweep.engine import SweepResult, run_sweep
from sb3_vsimba.sweep.grid import PAPER, VARIANTS
from sb3_vsimba.sweep.state import status_table, sweep_status


def _parser() -> argparse.ArgumentParser:
    variants = "; ".join(f"{variant.name}: {variant.description}" for variant in VARIANTS.values())
    # No abbreviations: `--env` and `--seed` (train options it refuses) would become --env-kwargs and --seeds.
    parser = argparse.ArgumentParser(
        prog="sb3-vsimba sweep",
        allow_abbrev=False,
        description="Run a grid of tasks x seeds x variants, each run an `sb3-vsimba train`, on Ray (a local Ray "
        "without --address). Finished runs are skipped and unfinished ones resume from their newest checkpoint "
        "when the same command runs again. Other options are `sb3-vsimba train` options for every run.",
    )
    parser.add_argument(
        "--tasks",
        nargs="+",
        help=f"env ids (vsimba/dmc-cheetah-run-v0 or dmc-cheetah-run), benchmarks (dmc-medium, dmc-hard, "
        f"metaworld, adroit) or {PAPER} (all 29)",
    )
    parser.add_argument("--seeds", nargs="+", default=["0-4"], help="seeds: 0 1 2 or an inclusive range 0-4")
    parser.add_argument("--variants", nargs="+", default=["vsimba"], help=f"configurations: {variants}")
    parser.add_argument(
        "--storage", default="sweep", help="folder of the runs and the sweep state (shared on a cluster)"
    )
    parser.add_argument("-n", "--n-timesteps", type=int, help="agent steps of every run (default: the YAML's)")
    parser.add_argument("--hyperparams", nargs="+", default=[], help="rl-zoo key:value of every run (over a variant's)")
    parser.add_argument("--env-kwargs", nargs="+", default=[], help="rl-zoo env key:value of every run")
    parser.add_argument("--address", help="Ray cluster to join: auto, HOST:PORT or ray://HOST:PORT (default: local)")
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="CPUs of a run = its torch threads")
    parser.add_argument("--gpus-per-run", type=float, help="GPU share of a run, e.g. 0.25 (default: 1 if GPUs, else 0)")
    parser.add_argument("--memory-per-run", help="RAM of a run, e.g. 12G (default: replay estimate + 2 GiB)")
    parser.add_argument("--max-failures", type=int, default=3, help="retries of a run, each from its checkpoint")
    parser.add_argument(
        "--max-stalled-preemptions",
        type=int,
        default=3,
        help="preemptions of a run in a row without a new checkpoint before it fails (default 3)",
    )
    parser.add_argument("--status-interval", type=float, default=30.0, help="seconds between status tables")
    parser.add_argument("--dry-run", action="store_true", help="print the runs, commands and estimates; run nothing")
    parser.add_argument("--status", metavar="SWEEP_DIR", help="print the status table of a sweep and exit")
    return parser


def sweep(argv: Sequence[str] | None = None) -> SweepResult | None:
    """``sb3-vsimba sweep``; exits with status :data:`~sb3_vsimba.checkpoints.PREEMPTED_EXIT_CODE` (75) when
    ``SIGTERM`` or ``SIGUSR1`` stopped it (its runs checkpointed: run it again, e.g. as the requeued job), and 1 when
    a run failed or Ctrl-C stopped it.

    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    :return: what the sweep did (``None`` for ``--status``)
    """
    argv = list(argv) if argv is not None else None
    after: list[str] = []
    if argv is not None and "--" in argv:
        argv, after = argv[: argv.index("--")], argv[argv.index("--") + 1 :]
    parser = _parser()
    args, train_options = parser.parse_known_args(argv)
    if args.status is not None:
        print(status_table(sweep_status(args.status)))
        return None
    if not args.tasks:
        parser.error("--tasks is required (or --status SWEEP_DIR)")
    result = run_sweep(
        tasks=args.tasks,
        seeds=args.seeds,
        variants=args.variants,
        storage=args.storage,
        n_timesteps=args.n_timesteps,
        hyperparams=args.hyperparams,
        env_kwargs=args.env_kwargs,
        train_options=[*train_options, *after],
        address=args.address,
        cpus_per_run=args.cpus_per_run,
        gpus_per_run=args.gpus_per_run,
        memory_per_run=args.memory_per_run,
        max_failures=args.max_failures,
        max_stalled_preemptions=args.max_stalled_preemptions,
        dry_run=args.dry_run,
        status_interval=args.status_interval,
        argv=argv,
    )
    if result.preempted:
        raise SystemExit(PREEMPTED_EXIT_CODE)
    if result.failed or result.interrupted:
        raise SystemExit(1)
    return result
