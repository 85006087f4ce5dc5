"""Ray as the sweep's engine: one Ray task per run, each running one ``sb3-vsimba train`` process.

Ray places the tasks by their resources (CPUs, a GPU fraction, memory), so a node never holds more runs than
its cores, GPUs and RAM do; it retries a task whose process, worker or node died (``max_retries``, with
``retry_exceptions`` for a ``train`` that exits with an error), on any node that has the resources. Each attempt
continues from the run's newest checkpoint through ``train --resume``. A preempted ``train`` (one that exits with
:data:`~sb3_vsimba.checkpoints.preemption.PREEMPTED_EXIT_CODE` after its checkpoint, or that ``SIGTERM`` /
``SIGUSR1`` killed before it could write one) is not a failure: its task returns, and the driver submits the run
again with the retries it has left (Ray's and Slurm's convention: preemption does not count against
``--max-failures``), unless it was preempted ``--max-stalled-preemptions`` times in a row without writing a new
checkpoint. A run is done only when its final model has reached the run's agent steps: rl-zoo saves the model of
an interrupted ``train`` (``SIGINT``) and exits with status 0.

Each ``train`` runs under a :mod:`~sb3_vsimba.sweep.keeper`, outside Ray's processes and in a session of its own:
the death of its worker (or a cancelled task) makes it write a checkpoint and stop, a signal to the whole job
reaches it and its env workers ignore it (:class:`~sb3_vsimba.env_util.SignalSafeSubprocVecEnv`), and the
terminal's Ctrl-C reaches only the driver.

The driver itself stops on ``SIGTERM`` / ``SIGUSR1`` as on Ctrl-C: it submits nothing more, stops the running
tasks (their ``train`` processes write a checkpoint of their current step and exit), waits for them to record
that, and exits with status :data:`PREEMPTED_EXIT_CODE` (Ctrl-C: status 1) after the status table. Run again, the
same command resumes every run from its newest checkpoint.
"""

import contextlib
import json
import math
import os
import platform
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from sb3_vsimba.buffers import GPU_SHARE_ENV
from sb3_vsimba.checkpoints.preemption import PREEMPTED_EXIT_CODE, PREEMPTION_SIGNALS
from sb3_vsimba.sweep import keeper
from sb3_vsimba.sweep.grid import PROCESS_MARGIN, RunSpec, describe, format_bytes, parse_bytes, plan_runs
from sb3_vsimba.sweep.state import (
    DONE_FILE,
    LOG_FILE,
    RUN_FILE,
    SWEEP_FILE,
    RunStatus,
    is_done,
    log_tail,
    read_json,
    run_status,
    status_table,
    update_state,
    write_json,
)

#: Environment variables that set the thread pools of torch, OpenMP and the BLAS libraries.
THREAD_VARIABLES: tuple[str, ...] = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)

#: Object store of the embedded local Ray: the tasks pass only small dicts, the runs write to disk.
LOCAL_OBJECT_STORE_BYTES = 128 * 2**20

#: The keeper script, run by path so that it starts without the package (see :mod:`sb3_vsimba.sweep.keeper`).
KEEPER = keeper.__file__
#: Seconds the driver waits for the runs it stops to write their checkpoints and record them.
STOP_TIMEOUT = 300.0


class RunFailed(RuntimeError):
    """A ``train`` process that exited with an error or was killed."""


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError("The sweep runs on Ray: pip install 'sb3-vsimba[sweep]' (a pinned ray).") from None
    return ray


def train_environment(threads: int, gpus: float) -> dict[str, str]:
    """The environment variables of a run's ``train`` process.

    :param threads: torch / OpenMP / BLAS threads (its CPU share)
    :param gpus: its GPU share: 0 hides the CUDA devices; a fraction sets :data:`~sb3_vsimba.buffers.GPU_SHARE_ENV`,
        so that ``storage_device="auto"`` plans for that share of the GPU's memory, not for what is free when the
        runs that share the GPU start together
    """
    env = {**os.environ, **dict.fromkeys(THREAD_VARIABLES, str(threads))}
    env.setdefault("MUJOCO_GL", "egl")
    env.pop(GPU_SHARE_ENV, None)
    if gpus <= 0:
        env["CUDA_VISIBLE_DEVICES"] = ""
    elif gpus < 1:
        env[GPU_SHARE_ENV] = repr(float(gpus))
    return env


def _node_id() -> str | None:
    """The Ray node this runs on (``None`` outside Ray: a direct call of :func:`train_task`)."""
    try:
        import ray
    except ImportError:
        return None
    return ray.get_runtime_context().get_node_id() if ray.is_initialized() else None


def train_task(run: dict[str, Any], threads: int, gpus: float) -> dict[str, Any]:
    """One attempt at a run (the body of its Ray task): ``train``, or ``train --resume`` from its newest checkpoint,
    run by a :mod:`~sb3_vsimba.sweep.keeper` that outlives this task, so that a signal to the whole job, or the
    death of this worker, ends the ``train`` with a checkpoint instead of killing it.

    :param run: the run (:meth:`RunSpec.to_dict`)
    :param threads: torch / OpenMP / BLAS threads (its CPU share)
    :param gpus: its GPU share (0: CUDA devices are hidden from it), see :func:`train_environment`
    :return: the attempt's number, the steps it resumed from, whether it was preempted (then the run is
        ``preempted`` and not done: the driver submits it again) and its preemptions in a row without a new
        checkpoint (``stalled``)
    :raises RunFailed: when ``train`` exits with an error, is killed, or ends before the run's agent steps, with its
        last log lines
    """
    folder = Path(run["folder"])
    folder.mkdir(parents=True, exist_ok=True)
    spec = {
        "train_args": [*run["train_args"], "--num-threads", str(threads)],
        "folder": str(folder),
        "run_dir": run["run_dir"],
        "n_timesteps": run["n_timesteps"],
        "state_file": str(folder / RUN_FILE),
        "log_file": str(folder / LOG_FILE),
        "done_file": str(folder / DONE_FILE),
        "state": {"worker_pid": os.getpid(), "node_id": _node_id()},
    }
    ours, theirs = socket.socketpair()
    with ours:
        with theirs, (folder / LOG_FILE).open("ab") as log:
            keeper = subprocess.Popen(
                [sys.executable, KEEPER, json.dumps(spec), str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=log,
                env=train_environment(threads, gpus),
                start_new_session=True,
            )
        keeper.wait()  # it forks at once and goes on alone
        # The outcome, or nothing if the keeper died. A cancellation (KeyboardInterrupt) or the worker's SIGTERM
        # (SystemExit) closes the socket on the way out: the keeper then stops the train with a checkpoint.
        reply = b"".join(iter(lambda: ours.recv(65536), b""))
    try:
        result = json.loads(reply)
    except ValueError:
        result = {"state": "queued", "error": "its keeper died before the train ended (killed with SIGKILL?)"}
    if result["state"] == "queued":
        update_state(folder, state="queued", error=result["error"])
        raise RunFailed(result["error"] + "; its last lines:\n" + "\n".join(log_tail(folder)))
    return {
        "attempt": result["attempt"],
        "resumed_from": result["resumed_from"],
        "preempted": result["state"] == "preempted",
        "stalled": result.get("stalled", 0),
    }


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Fail fast (Ray would wait for minutes) when a ``HOST:PORT`` or ``ray://HOST:PORT`` address does not answer."""
    if address == "auto":
        return
    parsed = urlparse(address if "://" in address else f"ray://{address}")
    if parsed.hostname is None or parsed.port is None:
        raise ValueError(f"Bad --address {address!r}: write auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((parsed.hostname, parsed.port), timeout=timeout).close()
    except OSError as error:
        raise ConnectionError(
            f"No Ray cluster answers at --address {address} ({error}). Start one with `ray start --head` on that "
            "machine (it prints the address), check the host and port, or leave --address out for a local Ray."
        ) from None


def connect(address: str | None) -> None:
    """Start an embedded local Ray (``address=None``) or join the cluster at ``address``.

    :raises ConnectionError: when no cluster answers at ``address``
    """
    ray = _ray()
    if address is None:
        ray.init(
            address="local",
            include_dashboard=False,
            object_store_memory=LOCAL_OBJECT_STORE_BYTES,
            log_to_driver=False,
        )
        return
    _check_reachable(address)
    try:
        ray.init(address=address, log_to_driver=False)
    except ConnectionError as error:
        raise ConnectionError(
            f"Cannot join a Ray cluster at --address {address}: {error}. Start one with `ray start --head`, or "
            "leave --address out for a local Ray."
        ) from None


def check_resources(cpus: float, gpus: float, memory: int) -> None:
    """Raise before any run starts when one run needs more than the largest node of the cluster has.

    :raises ValueError: naming the resource, the largest node's amount and the option to change
    """
    nodes = [node["Resources"] for node in _ray().nodes() if node.get("Alive")]
    needs = (
        ("CPU", cpus, "--cpus-per-run", str),
        ("GPU", gpus, "--gpus-per-run", str),
        ("memory", memory, "--memory-per-run (or a smaller replay: --hyperparams buffer_size:N)", format_bytes),
    )
    for resource, need, option, show in needs:
        most = max((node.get(resource, 0) for node in nodes), default=0)
        if need > most:
            raise ValueError(
                f"A run needs {show(need)} {resource}, more than any node of the Ray cluster has (the largest: "
                f"{show(most)}): lower {option}, or add a larger node."
            )


@dataclass
class SweepResult:
    """What a sweep did.

    :param storage: its folder
    :param runs: every run of the grid
    :param started: keys of the runs this invocation submitted (finished runs are skipped)
    :param statuses: the final status of every run
    :param interrupted: whether Ctrl-C stopped it
    :param preempted: the preemption signal that stopped it (``None``: none did)
    """

    storage: Path
    runs: list[RunSpec]
    started: list[str] = field(default_factory=list)
    statuses: list[RunStatus] = field(default_factory=list)
    interrupted: bool = False
    preempted: str | None = None

    @property
    def failed(self) -> list[str]:
        """Keys of the failed runs."""
        return [status.key for status in self.statuses if status.state == "failed"]


def _record_grid(storage: Path, runs: Sequence[RunSpec], argv: Sequence[str] | None) -> None:
    """Write ``sweep.json``; refuse a run whose folder holds another command's run (its results would mix)."""
    for run in runs:
        recorded = read_json(run.folder / RUN_FILE).get("train_args")
        if recorded is not None and list(recorded) != list(run.train_args):
            raise ValueError(
                f"{run.folder} holds run {run.key} made with other train arguments:\n  {shlex.join(recorded)}\n"
                f"not\n  {shlex.join(run.train_args)}\nUse another --storage for the new configuration, or delete "
                "that folder to run it again."
            )
    grid = read_json(storage / SWEEP_FILE)
    known = {run["key"]: run for run in grid.get("runs", [])}
    known.update({run.key: run.to_dict() for run in runs})
    write_json(storage / SWEEP_FILE, {"argv": list(argv) if argv is not None else None, "runs": list(known.values())})


def _short_error(error: BaseException) -> str:
    cause = getattr(error, "cause", None)
    text = str(cause if isinstance(cause, BaseException) else error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def run_sweep(
    tasks: Sequence[str],
    seeds: Sequence[str | int],
    variants: Sequence[str] = ("vsimba",),
    storage: str | Path = "sweep",
    n_timesteps: int | None = None,
    hyperparams: Sequence[str] = (),
    env_kwargs: Sequence[str] = (),
    train_options: Sequence[str] = (),
    address: str | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float | None = None,
    memory_per_run: int | str | None = None,
    max_failures: int = 3,
    max_stalled_preemptions: int = 3,
    dry_run: bool = False,
    status_interval: float = 30.0,
    argv: Sequence[str] | None = None,
) -> SweepResult:
    """Run every (task, seed, variant) of the grid as one ``sb3-vsimba train`` on Ray (``sb3-vsimba sweep``).

    Finished runs are skipped, unfinished ones continue from their newest checkpoint; ``sb3-vsimba plot STORAGE``
    draws the variants side by side. The paper's protocol: 29 tasks x 5 seeds (paper, section 4).

    :param tasks: env ids, benchmark names of ``PAPER_TASKS`` or ``paper``
    :param seeds: seeds or inclusive ranges (``["0-4"]``)
    :param variants: names of :data:`~sb3_vsimba.sweep.grid.VARIANTS`
    :param storage: folder of the runs and the sweep's state (a shared filesystem on a cluster)
    :param n_timesteps: ``-n`` of every run (``None``: the YAML's)
    :param hyperparams: ``--hyperparams key:value`` of every run
    :param env_kwargs: ``--env-kwargs key:value`` of every run
    :param train_options: other ``sb3-vsimba train`` options of every run
    :param address: ``None`` for an embedded local Ray, ``"auto"``, ``HOST:PORT`` or ``ray://HOST:PORT``
    :param cpus_per_run: CPUs per run, also its torch / OpenMP threads
    :param gpus_per_run: GPU share per run (0.25: four runs per GPU); ``None``: 1 when the cluster has GPUs, else 0
    :param memory_per_run: RAM per run (bytes or ``"12G"``); ``None``: the replay estimate plus a margin
    :param max_failures: retries of a run whose process or worker died, each from its newest checkpoint
    :param max_stalled_preemptions: preemptions of a run in a row without a new checkpoint (a signal during its
        set-up each time) after which it is failed instead of submitted again
    :param dry_run: print the grid, the commands and the estimates, and start nothing
    :param status_interval: seconds between two status tables while it runs
    :param argv: the command line, recorded in ``sweep.json``
    :return: the runs, those started and their final status
    """
    if cpus_per_run <= 0 or (gpus_per_run is not None and gpus_per_run < 0) or max_failures < 0:
        raise ValueError(
            f"Need --cpus-per-run > 0, --gpus-per-run >= 0 and --max-failures >= 0, got {cpus_per_run}, "
            f"{gpus_per_run}, {max_failures}"
        )
    if max_stalled_preemptions < 1:
        raise ValueError(f"Need --max-stalled-preemptions >= 1, got {max_stalled_preemptions}")
    if gpus_per_run is not None and gpus_per_run > 1 and gpus_per_run != int(gpus_per_run):
        raise ValueError(f"--gpus-per-run above 1 must be a whole number (Ray's rule), got {gpus_per_run}")
    storage = Path(storage).resolve()
    runs = plan_runs(storage, tasks, seeds, variants, n_timesteps, hyperparams, env_kwargs, train_options)
    memory = None if memory_per_run is None else parse_bytes(memory_per_run)
    threads = max(1, math.floor(cpus_per_run))
    if dry_run:
        gpus = gpus_per_run if gpus_per_run is not None else float(_local_gpus() > 0)
        print(describe(runs, cpus_per_run, gpus, memory))
        return SweepResult(storage, runs)
    if address is not None:
        _check_reachable(address)  # before anything is written
    todo = [run for run in runs if not is_done(run.folder)]
    result = SweepResult(storage, runs)
    storage.mkdir(parents=True, exist_ok=True)
    _record_grid(storage, runs, argv)
    # A run's "stalled" count is kept across invocations: a job requeued after each preemption must not start a
    # stalled run for ever.
    finished = len(runs) - len(todo)
    if finished:
        print(f"{finished} of {len(runs)} runs have finished already ({DONE_FILE} in their folders): skipped")
    for run in list(todo):
        stalled = int(read_json(run.folder / RUN_FILE).get("stalled", 0))
        if stalled >= max_stalled_preemptions:
            update_state(run.folder, state="failed", error=_stalled_error(stalled, max_stalled_preemptions))
            todo.remove(run)
            print(f"{run.key}: failed, preempted {stalled} times in a row without a new checkpoint: not started")
    if not todo:
        result.statuses = [run_status(run.to_dict()) for run in runs]
        print(status_table(result.statuses))
        return result
    ray = _ray()
    pending: dict[Any, _Task] = {}
    stop = _StopSignals()  # before Ray starts: a signal while it starts stops the sweep too
    try:
        connect(address)
        stop.install()  # again: ray.init sets a SIGTERM handler of its own, which exits at once
        gpus = gpus_per_run if gpus_per_run is not None else float(ray.cluster_resources().get("GPU", 0) > 0)
        memories = {run.key: memory or run.replay_bytes + PROCESS_MARGIN for run in todo}
        check_resources(cpus_per_run, gpus, max(memories.values()))
        remote = ray.remote(train_task)

        def submit(run: RunSpec, retries: int) -> None:
            options = dict(num_cpus=cpus_per_run, num_gpus=gpus, memory=memories[run.key], name=run.key)
            ref = remote.options(**options, max_retries=retries, retry_exceptions=True).remote(
                run.to_dict(), threads, gpus
            )
            pending[ref] = _Task(run, retries, int(read_json(run.folder / RUN_FILE).get("attempts", 0)))

        for run in todo:
            update_state(
                run.folder,
                variant=run.variant,
                env_id=run.env_id,
                seed=run.seed,
                train_args=list(run.train_args),
                state="queued",
                attempts=0,
                preemptions=0,
                error=None,
            )
            submit(run, max_failures)
            result.started.append(run.key)
        print(
            f"Started {len(result.started)} runs on Ray ({cpus_per_run:g} CPU, {gpus:g} GPU per run); status every "
            f"{status_interval:g} s, `sb3-vsimba sweep --status {storage}` from another shell"
        )
        _drive(ray, pending, runs, status_interval, submit, stop, max_stalled_preemptions)
    except KeyboardInterrupt:
        result.interrupted = True
        print("\nStopping: the running runs write a checkpoint of their step (Ctrl-C again: stop waiting)")
        _stop_runs(ray, pending, "stopped")
        print("Stopped: the runs keep their newest checkpoint; rerun the same command to continue them.")
    except _Preempted:
        result.preempted = stop.received
        print(f"\n{result.preempted}: the running runs write a checkpoint of their step and stop", flush=True)
        _stop_runs(ray, pending, "preempted")
        print(
            f"Preempted: the runs keep their newest checkpoint; exit status {PREEMPTED_EXIT_CODE}. Rerun the same "
            "command (a requeued job) to continue them."
        )
    finally:
        try:
            ray.shutdown()
            result.statuses = [run_status(run.to_dict()) for run in runs]
            print(status_table(result.statuses))
        finally:
            stop.restore()  # last: a late SIGTERM must not end the driver with Ray's status instead of its own
    return result


@dataclass(frozen=True)
class _Task:
    """A submitted Ray task: its run, the retries Ray may spend on it, and the run's attempts before it."""

    run: RunSpec
    retries: int
    attempts_before: int


def _stalled_error(stalled: int, limit: int) -> str:
    return (
        f"preempted {stalled} times in a row without writing a new checkpoint (the signal came before training each "
        f"time; see its train.log): it is not started again; raise --max-stalled-preemptions ({limit}) to try again"
    )


class _Preempted(Exception):
    """A preemption signal reached the driver."""


class _StopSignals:
    """Records ``SIGTERM`` / ``SIGUSR1`` to the driver (Ray's handler would exit at once) until :meth:`restore`."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, Any] = {}
        self.install()

    def install(self) -> None:
        """Take over the signals (again), keeping the handlers they had first, to restore."""
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in PREEMPTION_SIGNALS:
            previous = signal.signal(signum, self._handle)
            self._previous.setdefault(signum, previous)

    def _handle(self, signum: int, frame: Any) -> None:
        self.received = self.received or signal.Signals(signum).name

    def restore(self) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}


def _alive_here(state: dict[str, Any]) -> bool:
    """Whether the keeper a run's state names still runs (``True`` when it runs on another host: not known). A
    keeper that ended as this process's child (the driver as a container's PID 1 adopts them) is reaped."""
    pid = state.get("keeper_pid")
    if pid is None:
        return False
    if state.get("host") != platform.node():
        return True
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)
    return keeper.alive(pid)


def _stop_runs(ray: Any, pending: dict[Any, _Task], state: str, timeout: float = STOP_TIMEOUT) -> None:
    """Cancel the tasks of ``pending`` (their keepers then stop the ``train`` processes with a checkpoint), wait up
    to ``timeout`` s for the keepers to record the outcome (a Ctrl-C ends the wait), and mark the unfinished runs
    ``state``."""
    for ref in pending:
        with contextlib.suppress(Exception):  # Ray may be stopping too (a signal to the whole job)
            ray.cancel(ref, force=True)
    folders = [task.run.folder for task in pending.values()]
    deadline = time.monotonic() + timeout
    try:
        while any(_alive_here(read_json(folder / RUN_FILE)) for folder in folders) and time.monotonic() < deadline:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    for folder in folders:
        if not is_done(folder) and read_json(folder / RUN_FILE).get("state") in ("running", "preempted"):
            update_state(folder, state=state)


def _drive(
    ray: Any,
    pending: dict[Any, _Task],
    runs: Sequence[RunSpec],
    interval: float,
    submit: Callable[[RunSpec, int], None],
    stop: _StopSignals,
    max_stalled: int,
) -> None:
    """Wait for the tasks, record failures, submit preempted runs again with the retries they have left (failing
    those preempted ``max_stalled`` times in a row without a new checkpoint), and print the status of the unfinished
    runs every ``interval`` s; raise :class:`_Preempted` when ``stop`` receives a signal."""
    last = time.monotonic()
    while pending:
        if stop.received:
            raise _Preempted
        try:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=min(interval, 1.0))
        except Exception:
            if stop.received:  # Ray stopped by the same signal
                raise _Preempted from None
            raise
        for ref in ready:
            if stop.received:
                raise _Preempted
            task = pending.pop(ref)
            try:
                outcome = ray.get(ref)
            except Exception as error:  # any Ray error ends the run (its retries are spent)
                update_state(task.run.folder, state="failed", error=_short_error(error))
                continue
            if outcome["preempted"] and outcome["stalled"] >= max_stalled:
                update_state(task.run.folder, state="failed", error=_stalled_error(outcome["stalled"], max_stalled))
            elif outcome["preempted"]:
                # The attempts of the task before its preempted one failed, each spending one of its retries.
                failures = outcome["attempt"] - task.attempts_before - 1
                submit(task.run, max(task.retries - failures, 0))
        if time.monotonic() - last >= interval and pending:
            last = time.monotonic()
            statuses = [run_status(run.to_dict()) for run in runs]
            print(status_table(statuses, log_lines=0, states=("running", "preempted", "failed")), flush=True)


def _local_gpus() -> int:
    import torch as th

    return th.cuda.device_count()
