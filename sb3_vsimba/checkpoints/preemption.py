"""Preemption: ``SIGTERM`` or ``SIGUSR1`` during ``learn()`` ends the run with a checkpoint of its current step.

Cluster schedulers preempt a job with ``SIGTERM`` and send ``SIGKILL`` after a grace period (Slurm's ``KillWait``,
30 s by default; Kubernetes' ``terminationGracePeriodSeconds``); Slurm's ``--signal=[B:]USR1@SECONDS`` sends
``SIGUSR1`` ahead of the time limit. While a :class:`~sb3_vsimba.checkpoints.ResumableCheckpointCallback` trains,
:class:`PreemptionSignals` replaces the default action of these signals (ending the process at once) by recording
them. The callback acts at the next rollout start, the point of SB3's loop at which the step in progress has been
stored and its update done (for ``train_freq=1``, V-Simba's, that is the end of the current step): it writes a
checkpoint there, unless it has just written one, restores the previous signal handlers and raises
:class:`TrainingPreempted`. That exception is a ``SystemExit`` with status :data:`PREEMPTED_EXIT_CODE`, so an
uncaught one ends the process with that status and no traceback, and ``except Exception`` does not swallow it;
``sb3-vsimba sweep`` requeues a run that exits with it without counting a failure.

The resumed run continues from the checkpoint's step with every stored transition, update and evaluation once. As
every checkpoint does (:mod:`sb3_vsimba.checkpoints`), the preemption checkpoint restarts the episodes in flight:
a VecEnv cannot export its envs' state, so they are cut (their last transitions stored as truncated) and the next
episodes start from ``(seed, step)``-derived seeds. A resumed run is therefore bitwise the uninterrupted run with a
checkpoint at that step, not the run that never got the signal; no env's mid-episode state is saved.

The signals are not turned into exceptions, because an exception raised in the middle of a step (inside an env
step, an update or a pickle) would leave the run with no consistent point to save. Python runs a signal handler
between two bytecodes of the main thread, so the handler here only sets a flag. Python's signal API works in the
main thread only: ``learn()`` in another thread trains without the handlers, and a warning says so.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm

#: The signals that preempt a run: the scheduler's ``SIGTERM`` and Slurm's early-warning ``SIGUSR1``.
PREEMPTION_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGUSR1)

#: Exit status of a preempted run: ``EX_TEMPFAIL`` of ``sysexits.h`` ("a temporary failure; retry later"). Not
#: ``128 + signal``, which a shell reports for a process the signal killed before it could write a checkpoint.
PREEMPTED_EXIT_CODE = 75

_Handler = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None


class TrainingPreempted(SystemExit):
    """``learn()`` stopped by a preemption signal, after its checkpoint was written.

    :param signal_name: the signal, e.g. ``"SIGTERM"``
    :param num_timesteps: the step the run stopped at (that of the checkpoint)
    :param checkpoint: the checkpoint that holds that step (``None``: the signal came before the first step of
        ``learn()``, whose start the newest checkpoint, if any, already holds)
    :param seconds: time from the signal to the end of the checkpoint
    """

    def __init__(self, signal_name: str, num_timesteps: int, checkpoint: Path | None, seconds: float) -> None:
        super().__init__(PREEMPTED_EXIT_CODE)
        self.signal_name = signal_name
        self.num_timesteps = num_timesteps
        self.checkpoint = checkpoint
        self.seconds = seconds

    def __str__(self) -> str:
        where = f"checkpoint {self.checkpoint}"
        if self.checkpoint is None:
            where = "before the first step of learn(): nothing new to save"
        return (
            f"preempted by {self.signal_name} at step {self.num_timesteps} ({where}, {self.seconds:.1f} s after the "
            f"signal); exit status {PREEMPTED_EXIT_CODE}. Continue with `sb3-vsimba train ... --resume RUN_DIR` "
            "(or resume() in Python)."
        )


def _learn_running(frame: FrameType | None) -> bool:
    """Whether a ``learn()`` of an SB3 algorithm is on the interrupted main thread's stack."""
    while frame is not None:
        if frame.f_code.co_name == "learn" and isinstance(frame.f_locals.get("self"), BaseAlgorithm):
            return True
        frame = frame.f_back
    return False


class PreemptionSignals:
    """Records :data:`PREEMPTION_SIGNALS` instead of letting them end the process, between :meth:`install` and
    :meth:`restore`.

    A handler left installed by a ``learn()`` that raised (SB3 calls ``on_training_end`` only when ``learn()``
    returns) gives a signal that arrives outside any ``learn()`` its previous action, so the process still ends.
    """

    def __init__(self) -> None:
        #: The first preemption signal received (``None``: none yet).
        self.received: signal.Signals | None = None
        #: ``time.monotonic()`` when it arrived.
        self.received_at: float | None = None
        self._previous: dict[signal.Signals, _Handler] = {}

    @property
    def installed(self) -> bool:
        """Whether the handlers are installed."""
        return bool(self._previous)

    def install(self) -> bool:
        """Install the handlers, keeping the current ones to restore; return whether they were installed (not in
        a thread other than the main one, where Python cannot set signal handlers)."""
        if self.installed:
            return True
        if threading.current_thread() is not threading.main_thread():
            warnings.warn(
                "learn() runs outside the main thread: SIGTERM / SIGUSR1 keep their default action (the run ends "
                "without a checkpoint of its last step), since Python sets signal handlers in the main thread only.",
                stacklevel=3,
            )
            return False
        self.received = self.received_at = None
        for signum in PREEMPTION_SIGNALS:
            previous = signal.getsignal(signum)
            owner = getattr(previous, "__self__", None)
            if isinstance(owner, PreemptionSignals):  # left by a learn() that raised: keep what it replaced
                previous = owner._previous.get(signum, signal.SIG_DFL)
            self._previous[signum] = previous
            signal.signal(signum, self._handle)
        return True

    def restore(self) -> None:
        """Put back the handlers that :meth:`install` replaced."""
        for signum, previous in self._previous.items():
            signal.signal(signum, signal.SIG_DFL if previous is None else previous)
        self._previous = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if not _learn_running(frame):
            self.restore()
            signal.raise_signal(signum)  # what the signal would have done without these handlers
            return
        if self.received is None:
            self.received, self.received_at = signal.Signals(signum), time.monotonic()
            _say(f"{name} received: a checkpoint is written after the current step, then training stops")
        else:
            _say(f"{name} received again: the checkpoint after the current step is on its way")


def _say(message: str) -> None:
    """Write a line to stderr with one ``os.write``, safe inside a signal handler: ``print`` there raises
    ``RuntimeError: reentrant call`` when the signal interrupts a write to ``sys.stderr`` that blocks (a progress
    bar writing to a full pipe), and the run would end without its checkpoint."""
    with contextlib.suppress(OSError):  # stderr closed or full (non-blocking): the message is not worth the run
        os.write(2, f"[pid {os.getpid()}] {message}\n".encode())


def stop_if_preempted(callback: Any) -> None:
    """At a rollout start: after a preemption signal, write the checkpoint of the current step (unless the newest
    one is that step, or no step was taken yet in this ``learn()``), restore the signal handlers and raise
    :class:`TrainingPreempted`.

    :param callback: the :class:`~sb3_vsimba.checkpoints.ResumableCheckpointCallback` (its ``preemption``, ``model``,
        ``last_checkpoint_step``, ``last_checkpoint``, ``save_checkpoint(block=True)``, which returns once the
        checkpoint is complete, and ``wait()``, for one written in the background)
    :raises TrainingPreempted: when a preemption signal has arrived
    """
    signals: PreemptionSignals = callback.preemption
    if signals.received is None:
        return
    steps = callback.model.num_timesteps
    checkpoint: Path | None = None
    try:
        if callback._last_dones is not None:  # a step was taken in this learn()
            if steps != callback.last_checkpoint_step:
                checkpoint = Path(callback.save_checkpoint(block=True))
            else:  # written at this step already, maybe still in the background
                checkpoint = callback.wait() or callback.last_checkpoint
    finally:  # a checkpoint that fails (a full disk, a NaN) ends the run with its own error
        signals.restore()
    assert signals.received_at is not None
    preempted = TrainingPreempted(signals.received.name, steps, checkpoint, time.monotonic() - signals.received_at)
    _say(str(preempted))
    raise preempted
