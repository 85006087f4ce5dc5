"""The keeper of one attempt at a sweep run: the process between the run's Ray task and its ``train``.

A scheduler preempts a job by signalling every process of it: Slurm's preemption and ``scancel`` send ``SIGTERM``
to all the processes of the job and ``SIGKILL`` after ``KillWait`` (30 s by default). Ray's processes end on that
signal, the worker that runs the task among them, and a ``train`` that is the worker's child dies with it (the
parent-death signal, the task's own clean-up, Ray's clean-up of a dead worker's children) before it has written
its checkpoint. So the task does not start ``train`` itself; it starts a keeper, which:

- leaves the task at once (it forks and its first process exits, in a session of its own), so that no process
  of Ray's owns it or its ``train``;
- ignores ``SIGINT`` and ``SIGHUP`` and passes ``SIGTERM`` / ``SIGUSR1`` on to the ``train``, which writes a
  checkpoint of its current step and exits with status 75 (:mod:`sb3_vsimba.checkpoints.preemption`);
- starts ``train`` as its child, which gets ``SIGTERM`` (a preemption), not ``SIGKILL``, if the keeper dies;
- keeps one end of a socket whose other end the task holds: when the task goes (its worker died or was killed,
  the task was cancelled, the node's Ray stopped), the keeper sends the ``train`` ``SIGTERM``, so a run never
  trains on without a task and never dies with it before its checkpoint;
- holds a lock on the run's folder (``flock``, shared with its ``train``) while its ``train`` runs, so that a retry
  waits for the previous ``train`` (on a filesystem without locks it goes on without one, and says so in the log);
- when the ``train`` exits, records the attempt's outcome in the run's state file (``preempted``, ``done`` with the
  completion marker, or ``queued`` with the error), whether or not the task is still there to read it, and sends
  it to the task if it is.

It runs as a script (``python keeper.py``), without importing the package, so that it starts in milliseconds and
holds no torch; it uses the standard library only. The state-file functions of :mod:`sb3_vsimba.sweep.state` live
here for that reason.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import os
import platform
import re
import select
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

#: Exit status of a preempted ``train`` (:data:`sb3_vsimba.checkpoints.preemption.PREEMPTED_EXIT_CODE`).
PREEMPTED = 75
#: The signals that preempt a ``train`` (:data:`sb3_vsimba.checkpoints.preemption.PREEMPTION_SIGNALS`).
PREEMPTION_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)
#: The lock file of a run's folder, held by the keeper of the attempt whose ``train`` runs.
LOCK_FILE = ".train.lock"
#: Seconds a keeper waits for the previous attempt's ``train`` to exit before it gives up.
LOCK_TIMEOUT = 600.0

_CHECKPOINT = re.compile(r"^checkpoint_(\d+)_steps$")


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` atomically (a reader never sees half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(data, indent=1))
    os.replace(temporary, path)


def read_json(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``, ``{}`` when there is none."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def update_json(path: Path, **fields: Any) -> dict[str, Any]:
    """Merge ``fields`` into the JSON object in ``path`` and return the new object."""
    state = {**read_json(path), **fields}
    write_json(path, state)
    return state


def alive(pid: int | None) -> bool:
    """Whether process ``pid`` runs (a zombie, ended but not yet reaped by its parent, does not)."""
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):  # no /proc (not Linux): kill(pid, 0) is all there is
        return True


def newest_checkpoint_steps(run_dir: Path) -> int | None:
    """Agent steps of the newest complete checkpoint in ``run_dir/checkpoints``, the newest by the order of writing
    (``None``: there is none).

    A checkpoint folder gets its name by a rename after all its files are written and fsync'ed
    (:mod:`sb3_vsimba.checkpoints`), so a named folder with its manifest is complete.
    """
    newest: tuple[int, int] | None = None
    for path in (run_dir / "checkpoints").glob("checkpoint_*_steps"):
        match = _CHECKPOINT.match(path.name)
        manifest = read_json(path / "manifest.json") if match else {}
        if match and manifest:
            key = (int(manifest.get("sequence", -1)), int(match.group(1)))
            newest = key if newest is None else max(newest, key)
    return None if newest is None else newest[1]


def saved_steps(model_path: Path) -> int | None:
    """``num_timesteps`` of the SB3 model saved in ``model_path`` (``None``: no readable model there).

    Read from the ``data`` entry of the zip, the JSON that SB3's ``save`` writes the counters into, so that nothing
    of the model is unpickled or loaded.
    """
    try:
        with zipfile.ZipFile(model_path) as archive:
            return int(json.loads(archive.read("data"))["num_timesteps"])
    except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile):
        return None


def outcome(code: int, run: dict[str, Any], start_steps: int | None) -> dict[str, Any]:
    """What an attempt's ``train`` exit means for the run.

    :param code: its exit status (negative: killed by that signal)
    :param run: the run: ``run_dir``, ``n_timesteps``, ``attempt``
    :param start_steps: the checkpoint steps it resumed from (``None``: it started the run)
    :return: ``state`` (``done``, ``preempted`` or ``queued``), ``error`` (for ``queued``), ``checkpoint_steps`` (the
        newest checkpoint's steps after it) and ``progress`` (whether that is beyond ``start_steps``)
    """
    run_dir = Path(run["run_dir"])
    newest = newest_checkpoint_steps(run_dir)
    result: dict[str, Any] = {
        "checkpoint_steps": newest,
        "progress": newest is not None and (start_steps is None or newest > start_steps),
        "error": None,
    }
    if code == PREEMPTED or -code in PREEMPTION_SIGNALS:
        return {**result, "state": "preempted"}
    final_model = run_dir / f"{run_dir.name.rsplit('_', 1)[0]}.zip"
    steps = saved_steps(final_model) if code == 0 else None
    if code == 0 and steps is not None and steps >= run["n_timesteps"]:
        return {**result, "state": "done"}
    reason = f"exited with code {code}" if code >= 0 else f"was killed by {signal.Signals(-code).name}"
    if code == 0 and steps is None:
        reason = f"ended without writing {final_model.name}"
    elif code == 0:
        reason = (
            f"exited with code 0 at {steps} of {run['n_timesteps']} agent steps (an interrupted train saves its model "
            "and exits 0)"
        )
    return {**result, "state": "queued", "error": f"attempt {run['attempt']}: train {reason}"}


def _say(log: Any, message: str) -> None:
    log.write(f"[keeper {os.getpid()}] {message}\n".encode())
    log.flush()


#: ``flock`` errors of a filesystem that has no locks (a Lustre mount without ``flock`` or ``localflock``; NFS with
#: ``nolock`` raises none: its locks hold on one node only).
_NO_LOCKS = (errno.ENOSYS, errno.ENOLCK, errno.EOPNOTSUPP)


def _lock(path: Path, log: Any, timeout: float) -> int:
    """Take the run folder's lock, waiting (at most ``timeout`` s) for the previous attempt's ``train`` to exit. On
    a filesystem without locks, go on without, and say so in the log: a retry on another node may then start
    before the previous attempt's ``train`` has written its checkpoint."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + timeout
    waiting = False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except OSError as error:
            if error.errno in _NO_LOCKS:
                _say(log, f"the run folder's filesystem has no file locks ({os.strerror(error.errno)}): no lock held")
                return fd
            if error.errno not in (errno.EAGAIN, errno.EACCES) or time.monotonic() > deadline:
                os.close(fd)
                raise
        if not waiting:
            _say(log, "waiting for the previous attempt's train to exit (it writes its checkpoint)")
            waiting = True
        time.sleep(0.2)


def _gone(task: socket.socket) -> bool:
    """Whether the task closed its end of the socket (without waiting)."""
    readable, _, _ = select.select([task], [], [], 0)
    if not readable:
        return False
    try:
        return task.recv(4096, socket.MSG_PEEK) == b""
    except OSError:
        return True


def _child_setup(keeper: int) -> None:
    """In the ``train`` child before ``exec``: ``SIGTERM`` when the keeper dies (Linux), the signals' default
    actions (the keeper ignores some), and an exit if the keeper died already."""
    with contextlib.suppress(AttributeError, OSError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    for signum in (signal.SIGINT, signal.SIGHUP, *PREEMPTION_SIGNALS):
        signal.signal(signum, signal.SIG_DFL)
    if os.getppid() != keeper:
        os._exit(128 + signal.SIGTERM)


def _command(spec: dict[str, Any], log: Any) -> tuple[list[str], int, int | None]:
    """The attempt's ``train`` command, its number and the checkpoint steps it resumes from, once the previous
    attempt's ``train`` has exited (the lock is held): ``--resume`` from the newest checkpoint, or, killed before its
    first one, the run started again in an empty folder (rl-zoo would put a new run beside the partial one)."""
    folder, run_dir = Path(spec["folder"]), Path(spec["run_dir"])
    attempt = int(read_json(Path(spec["state_file"])).get("attempts", 0)) + 1
    resumed_from = newest_checkpoint_steps(run_dir)
    args = list(spec["train_args"])
    if resumed_from is not None:
        args += ["--resume", str(run_dir)]
    else:
        for path in (run_dir, folder / "tb"):
            shutil.rmtree(path, ignore_errors=True)
    shown = " ".join(shlex.quote(arg) for arg in args)
    log.write(f"\n=== attempt {attempt} on {platform.node()}, {time.ctime()}: sb3-vsimba train {shown}\n".encode())
    log.flush()
    return [sys.executable, "-m", "sb3_vsimba.cli", "train", *args], attempt, resumed_from


def keep(spec: dict[str, Any], task: socket.socket) -> dict[str, Any]:
    """Run one attempt's ``train`` to its end (see the module docstring) and return its outcome.

    :param spec: ``train_args`` (its command line), ``folder`` (the run's folder), ``state_file``, ``log_file``,
        ``done_file``, ``run_dir``, ``n_timesteps`` and ``state`` (fields to record once it runs)
    :param task: the keeper's end of the socket to the task
    :return: the outcome (:func:`outcome`) with ``attempt`` and ``resumed_from``, also recorded in the state file
    """
    folder, state_file = Path(spec["folder"]), Path(spec["state_file"])
    train: subprocess.Popen | None = None
    forwarded: list[int] = []

    def forward(signum: int, frame: Any) -> None:
        forwarded.append(signum)
        if train is not None and train.poll() is None:
            train.send_signal(signum)

    for signum in (signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    for signum in PREEMPTION_SIGNALS:
        signal.signal(signum, forward)
    with open(spec["log_file"], "ab") as log:
        folder.mkdir(parents=True, exist_ok=True)
        lock = _lock(folder / LOCK_FILE, log, spec.get("lock_timeout", LOCK_TIMEOUT))
        try:
            # Cancelled or signalled while this keeper waited for the lock: a train started now would only be
            # stopped again, at the cost of its start and a checkpoint.
            if forwarded or _gone(task):
                why = f"{signal.Signals(forwarded[0]).name} arrived" if forwarded else "its Ray task is gone"
                _say(log, f"{why} before the train started: nothing to do")
                return {"state": "queued", "error": f"{why} before its train started"}
            command, attempt, resumed_from = _command(spec, log)
            keeper = os.getpid()
            train = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=(lock,),  # the train holds the lock too: a keeper that dies first does not release it
                preexec_fn=lambda: _child_setup(keeper),
            )
            update_json(
                state_file,
                **spec["state"],
                state="running",
                attempts=attempt,
                pid=train.pid,
                keeper_pid=keeper,
                host=platform.node(),
                started_at=time.time(),
                start_steps=resumed_from or 0,
                error=None,
            )
            if forwarded:  # a signal between the check above and the train's start
                train.send_signal(forwarded[-1])
            task_gone = False
            while train.poll() is None:
                readable, _, _ = select.select([] if task_gone else [task], [], [], 0.5)
                if readable:
                    try:
                        data = task.recv(4096)
                    except OSError:
                        data = b""
                    if not data:
                        task_gone = True
                        _say(log, "its Ray task is gone: SIGTERM to the train, which writes a checkpoint and stops")
                        train.send_signal(signal.SIGTERM)
            result = outcome(train.returncode, {**spec, "attempt": attempt}, resumed_from)
            state = read_json(state_file)
            stalled = 0 if result["progress"] or result["state"] != "preempted" else state.get("stalled", 0) + 1
            fields: dict[str, Any] = {"state": result["state"], "error": result["error"], "keeper_pid": None}
            if result["state"] == "preempted":
                fields.update(preemptions=int(state.get("preemptions", 0)) + 1, stalled=stalled)
            if result["state"] == "done":
                done = {"finished_at": time.time(), "attempts": attempt, "host": platform.node()}
                write_json(Path(spec["done_file"]), done)
            update_json(state_file, **fields)
            result.update(stalled=stalled, attempt=attempt, resumed_from=resumed_from)
            _say(log, f"train exited with status {train.returncode}: the run is {result['state']}")
            return result
        finally:
            if train is not None and train.poll() is None:  # the keeper itself failed: the train must not run on
                train.send_signal(signal.SIGTERM)
                train.wait()
            os.close(lock)


def main(argv: list[str]) -> None:
    """``python keeper.py SPEC_JSON SOCKET_FD``: detach from the task, then :func:`keep`."""
    spec, task = json.loads(argv[0]), socket.socket(fileno=int(argv[1]))
    if os.fork() > 0:
        os._exit(0)  # the task's Popen returns; the keeper goes on, adopted by init (or a subreaper)
    try:
        result = keep(spec, task)
    except BaseException as error:
        with contextlib.suppress(OSError):
            task.sendall(json.dumps({"state": "queued", "error": f"the keeper failed: {error!r}"}).encode())
        raise
    with contextlib.suppress(OSError):  # the task may be gone
        task.sendall(json.dumps(result).encode())
    task.close()


if __name__ == "__main__":
    main(sys.argv[1:])
