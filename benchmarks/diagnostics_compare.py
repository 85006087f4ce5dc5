"""
V-Simba's and DrQ-v2's networks under the same VSimbaSAC on one DMC task, with the paper's stability diagnostics
logged by DiagnosticsCallback, drawn as Figure 2(b): one row per architecture, one column per metric
(paper, appendix A).

Only the policy differs between the runs: same env pipeline (pixels, frame stack 3, action repeat 2, reward
scaling), same seed, same SAC update, batch and schedule. Each architecture keeps its own optimiser settings
(V-Simba: AdamW with weight decay 1e-2; DrQ-v2: Adam). Writes ``<out>/diagnostics_compare.csv`` (one row per
measurement) and ``<out>/diagnostics_compare.png``. ``--replot`` redraws the PNG from the CSV; ``--time-calls``
instead measures what one DiagnosticsCallback call costs next to one training update, per architecture.

    python benchmarks/diagnostics_compare.py [--env vsimba/dmc-cartpole-swingup-v0] [--steps 500]
        [--learning-starts 100] [--batch-size 32] [--every 50] [--diag-batch-size 32] [--archs vsimba drqv2]
    python benchmarks/diagnostics_compare.py --time-calls [--diag-batch-size 256]
"""

import argparse
import csv
import math
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
from stable_baselines3.common.logger import configure

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.baselines import DrQv2Policy, ImpalaPolicy
from sb3_vsimba.callbacks import detect_action_repeat
from sb3_vsimba.diagnostics_callback import DiagnosticsCallback
from sb3_vsimba.env_util import make_vsimba_env

ARCHITECTURES = {
    "vsimba": ("V-Simba", "CnnPolicy"),
    "drqv2": ("DrQ-v2", DrQv2Policy),
    "impala": ("IMPALA", ImpalaPolicy),
}

#: The panel's columns (the paper's Figure 2(b)): title, CSV keys drawn, log scale.
COLUMNS = [
    ("Sharpness", ["sharpness"], True),
    ("Dormant ratio", ["dormant_ratio/encoder", "dormant_ratio/actor", "dormant_ratio/critic"], False),
    ("Feature diversity", ["feature_diversity"], False),
    ("Feature norm", ["feature_norm"], False),
    ("Parameter norm", ["param_norm"], False),
    ("Gradient norm", ["grad_norm"], True),
]


def make_model(arch: str, args: argparse.Namespace, learning_starts: int, log_dir: str) -> VSimbaSAC:
    venv, gamma = make_vsimba_env(args.env, seed=args.seed)
    model = VSimbaSAC(
        ARCHITECTURES[arch][1],
        venv,
        gamma=gamma,
        buffer_size=max(args.steps, 1_000),
        learning_starts=learning_starts,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    model.set_logger(configure(log_dir, ["csv"]))
    return model


def run(arch: str, args: argparse.Namespace) -> list[dict[str, float | str]]:
    """Train one architecture for ``args.steps`` agent steps; its measurements as CSV rows."""
    with tempfile.TemporaryDirectory() as log_dir:
        model = make_model(arch, args, args.learning_starts, log_dir)
        callback = DiagnosticsCallback(every_n_steps=args.every, batch_size=args.diag_batch_size)
        start = time.perf_counter()
        model.learn(args.steps, callback=callback)
        elapsed = time.perf_counter() - start
        with open(Path(log_dir) / "progress.csv") as f:
            logged = [row for row in csv.DictReader(f) if row.get("diagnostics/sharpness")]
    repeat = detect_action_repeat(model.get_env())
    returns = model.get_env().env_method("get_episode_rewards")[0]
    print(f"{arch}: {elapsed:.0f} s, {model._n_updates} updates, episode returns {np.round(returns, 1).tolist()}")
    rows = []
    for row in logged:
        steps = int(row["time/total_timesteps"])
        values = {k.removeprefix("diagnostics/"): float(v) for k, v in row.items() if k.startswith("diagnostics/")}
        rows.append({"arch": arch, "timesteps": steps, "env_steps": steps * repeat, **values})
    return rows


def time_calls(args: argparse.Namespace) -> None:
    """Median seconds of one training update at ``--diag-batch-size`` and of one diagnostics call on the same batch
    size (after one warm-up call each), per architecture, on a buffer of random-action transitions."""
    for arch in args.archs:
        with tempfile.TemporaryDirectory() as log_dir:
            model = make_model(arch, args, learning_starts=10**9, log_dir=log_dir)
            model.learn(300)  # random actions only: fills the buffer
            callback = DiagnosticsCallback(batch_size=args.diag_batch_size)
            callback.init_callback(model)
            updates, calls, hvp_bound = [], [], []
            for _ in range(args.rounds + 1):
                start = time.perf_counter()
                model.train(1, args.diag_batch_size)
                updates.append(time.perf_counter() - start)
                results = callback.measure()
                calls.append(results["seconds"])
                hvp_bound.append(results["sharpness_converged"])
        update, call = statistics.median(updates[1:]), statistics.median(calls[1:])
        print(
            f"{arch}: batch {args.diag_batch_size}: update {update:.2f} s, diagnostics call {call:.1f} s "
            f"= {call / update:.0f} updates (sharpness converged in {sum(hvp_bound[1:]):.0f}/{args.rounds} calls)"
        )


def write_csv(rows: list[dict[str, float | str]], path: Path) -> None:
    metrics = sorted({k for row in rows for k in row} - {"arch", "timesteps", "env_steps"})
    keys = ["arch", "timesteps", "env_steps", *metrics]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def read_csv(path: Path) -> list[dict[str, float | str]]:
    with open(path) as f:
        return [{k: v if k == "arch" else float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


def plot(rows: list[dict[str, float | str]], path: Path, title: str, learning_starts: int) -> None:
    """Figure 2(b)'s layout; a dashed line marks where learning starts (the points before it measure the networks
    at initialisation, on random-action data)."""
    archs = list(dict.fromkeys(str(row["arch"]) for row in rows))
    fig = Figure(figsize=(2.6 * len(COLUMNS), 2.3 * len(archs)))
    axes = fig.subplots(len(archs), len(COLUMNS), sharex=True, sharey="col", squeeze=False)
    for i, arch in enumerate(archs):
        arch_rows = [row for row in rows if row["arch"] == arch]
        x = [row["env_steps"] for row in arch_rows]
        repeat = float(arch_rows[0]["env_steps"]) / float(arch_rows[0]["timesteps"])
        for j, (column, keys, log_scale) in enumerate(COLUMNS):
            ax = axes[i, j]
            for key in keys:
                y = [row.get(key, math.nan) for row in arch_rows]
                label = key.split("/")[-1] if len(keys) > 1 else None
                ax.plot(x, y, marker="o", markersize=2.5, linewidth=1.2, label=label)
            if log_scale and all(row.get(k, 1.0) > 0 for row in rows for k in keys):
                ax.set_yscale("log")
                # labels at 1, 2 and 5 times powers of ten: a panel rarely spans several decades
                ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0), numticks=30))
                ax.yaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
                ax.yaxis.set_minor_formatter(NullFormatter())
            if i == 0:
                ax.set_title(column, fontsize=10)
            if j == 0:
                ax.set_ylabel(ARCHITECTURES[arch][0], fontsize=10)
            if i == len(archs) - 1:
                ax.set_xlabel("env steps", fontsize=9)
            if len(keys) > 1 and i == 0:
                ax.legend(fontsize=7, frameon=False)
            ax.axvline(learning_starts * repeat, color="gray", linestyle="--", linewidth=0.8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="vsimba/dmc-cartpole-swingup-v0")
    parser.add_argument("--steps", type=int, default=500, help="agent steps per architecture")
    parser.add_argument("--learning-starts", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=32, help="training batch")
    parser.add_argument("--every", type=int, default=50, help="agent steps between measurements")
    parser.add_argument("--diag-batch-size", type=int, default=32, help="replay batch of each measurement")
    parser.add_argument("--archs", nargs="+", choices=list(ARCHITECTURES), default=["vsimba", "drqv2"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--replot", action="store_true", help="redraw the PNG from the CSV")
    parser.add_argument("--time-calls", action="store_true", help="time one diagnostics call vs one update")
    parser.add_argument("--rounds", type=int, default=2, help="timed rounds of --time-calls")
    args = parser.parse_args()

    if args.time_calls:
        time_calls(args)
        return
    csv_path, png_path = args.out / "diagnostics_compare.csv", args.out / "diagnostics_compare.png"
    if args.replot:
        rows = read_csv(csv_path)
    else:
        rows = [row for arch in args.archs for row in run(arch, args)]
        args.out.mkdir(parents=True, exist_ok=True)
        write_csv(rows, csv_path)
        print(f"wrote {csv_path}")
    title = (
        f"{args.env}, VSimbaSAC, seed {args.seed}: {args.steps} agent steps, batch {args.batch_size}; "
        f"diagnostics every {args.every} steps on {args.diag_batch_size} replay samples; learning starts at the dashes"
    )
    plot(rows, png_path, title, args.learning_starts)
    print(f"wrote {png_path}")


if __name__ == "__main__":
    main()
