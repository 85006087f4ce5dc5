"""Preemption (docs/guide/checkpoints.md, Preemption): SIGTERM / SIGUSR1 during learn() write a checkpoint of the
current step and end the process with status 75; the resumed run is bitwise the uninterrupted run with a
checkpoint at that step, with every transition kept and each evaluation once.

Run as a script, this file is the training process that the SIGTERM test signals:
``python tests/test_preemption.py RUN_DIR TOTAL_STEPS``.
"""

from __future__ import annotations

import argparse
import io
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_pkl
from test_checkpoints import (
    CLI_ENV,
    CLI_RUN,
    EVAL_FREQ,
    EVAL_SEED,
    TINY_POLICY,
    assert_same,
    evaluations,
    make_env,
    make_model,
    read_until,
    snapshot,
)

from sb3_vsimba import VSimbaSAC
from sb3_vsimba import checkpoints as ckpt
from sb3_vsimba.callbacks import VSimbaEvalCallback
from sb3_vsimba.checkpoints import (
    PREEMPTED_EXIT_CODE,
    ResumableCheckpointCallback,
    TrainingPreempted,
    find_checkpoints,
    latest_checkpoint,
    preemption,
    resume,
)
from sb3_vsimba.checkpoints.store import read_replay_buffer

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
    pytest.mark.filterwarnings("ignore:The run had callbacks"),
]

#: Slurm's default KillWait: the time from SIGTERM to SIGKILL.
GRACE_SECONDS = 30
#: No periodic checkpoint: the one on disk is the preemption's.
NEVER = 10**6


def callbacks(run_dir: Path, n_envs: int = 1, save_freq: int = NEVER) -> list[BaseCallback]:
    """test_checkpoints' evaluation and checkpoints, cutting the episodes in flight at once (as a preemption does)."""
    evaluation = VSimbaEvalCallback(
        make_env(n_envs, seed=EVAL_SEED),
        n_eval_episodes=2,
        eval_freq=EVAL_FREQ // n_envs,
        log_path=str(run_dir / "eval"),
        best_model_save_path=str(run_dir / "eval"),
        verbose=0,
    )
    return [evaluation, ResumableCheckpointCallback(save_freq, run_dir / "checkpoints", episode_end_wait=0)]


class SignalAt(BaseCallback):
    """Sends ``signum`` to this process in the step at which ``num_timesteps`` reaches ``step``."""

    def __init__(self, step: int, signum: int) -> None:
        super().__init__()
        self.step, self.signum, self.sent = step, signum, False

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.step and not self.sent:
            # Without the handlers the signal would end pytest itself: fail instead.
            assert signal.getsignal(self.signum) not in (signal.SIG_DFL, None), "no preemption handler installed"
            self.sent = True
            os.kill(os.getpid(), self.signum)
        return True


def reference_run(run_dir: Path, total: int, checkpoint_at: int, n_envs: int = 1) -> tuple[VSimbaSAC, list]:
    """The uninterrupted run with the preempted run's checkpoint: one periodic checkpoint at ``checkpoint_at``."""
    model = make_model(make_env(n_envs))
    run_callbacks = callbacks(run_dir, n_envs, save_freq=checkpoint_at)
    model.learn(total, callback=run_callbacks)
    assert [c.num_timesteps for c in find_checkpoints(run_dir / "checkpoints")] == [checkpoint_at]
    return model, run_callbacks


def resumed_run(run_dir: Path, total: int, checkpoint_at: int, n_envs: int = 1) -> tuple[VSimbaSAC, list]:
    run_callbacks = callbacks(run_dir, n_envs, save_freq=checkpoint_at)
    model = resume(run_dir / "checkpoints", make_env(n_envs), total, callback=run_callbacks)
    return model, run_callbacks  # type: ignore[return-value]


def assert_resumed_is_reference(run_dir: Path, ref_dir: Path, total: int, checkpoint_at: int, n_envs: int) -> None:
    resumed, resumed_callbacks = resumed_run(run_dir, total, checkpoint_at, n_envs)
    reference, reference_callbacks = reference_run(ref_dir, total, checkpoint_at, n_envs)
    assert resumed.num_timesteps == reference.num_timesteps == total
    assert resumed._n_updates == reference._n_updates
    assert_same(snapshot(resumed), snapshot(reference))  # parameters, optimizers, buffer, scaler, counters
    steps = list(range(EVAL_FREQ, total + 1, EVAL_FREQ))
    assert resumed_callbacks[0].evaluations_timesteps == steps, f"preempted at {checkpoint_at}"
    for name in ("evaluations_timesteps", "evaluations_env_steps", "evaluations_results", "evaluations_length"):
        assert getattr(resumed_callbacks[0], name) == getattr(reference_callbacks[0], name), name
    assert_same(evaluations(run_dir), evaluations(ref_dir))
    assert list(evaluations(run_dir)["timesteps"]) == steps


def test_sigusr1_in_learn_checkpoints_the_step_and_the_resumed_run_is_bitwise_the_uninterrupted_run(tmp_path):
    """In-process, two envs (episodes in flight are cut): learn() raises TrainingPreempted (status 75) after the
    checkpoint of the step the signal came in, restores the previous handler, and the run resumes bitwise."""
    total, n_envs = 160, 2
    at = 2 * random.randrange(41, 70)  # a random step, after the first evaluation and the warm-up
    recorded: list[int] = []
    previous = signal.signal(signal.SIGUSR1, lambda signum, frame: recorded.append(signum))
    try:
        model = make_model(make_env(n_envs))
        with pytest.raises(TrainingPreempted) as preempted:
            model.learn(total, callback=[*callbacks(tmp_path / "run", n_envs), SignalAt(at, signal.SIGUSR1)])
        handler = signal.getsignal(signal.SIGUSR1)
        os.kill(os.getpid(), signal.SIGUSR1)  # after learn(): the user's handler again
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert preempted.value.code == PREEMPTED_EXIT_CODE == 75 and preempted.value.signal_name == "SIGUSR1"
    assert preempted.value.num_timesteps == model.num_timesteps == at, "stopped after the step of the signal"
    assert preempted.value.checkpoint == tmp_path / "run" / "checkpoints" / f"checkpoint_{at}_steps"
    assert [c.num_timesteps for c in find_checkpoints(tmp_path / "run" / "checkpoints")] == [at]
    assert callable(handler) and handler.__name__ == "<lambda>" and recorded == [signal.SIGUSR1]
    stored = read_replay_buffer(preempted.value.checkpoint)
    assert stored.pos * n_envs == at, "every transition up to the signal is in the checkpoint"
    assert_resumed_is_reference(tmp_path / "run", tmp_path / "ref", total, at, n_envs)


def test_a_signal_before_the_first_step_stops_without_a_checkpoint(tmp_path):
    class SignalAtStart(BaseCallback):
        def _on_training_start(self) -> None:
            os.kill(os.getpid(), signal.SIGTERM)

        def _on_step(self) -> bool:
            return True

    model = make_model(make_env())
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(TrainingPreempted, match="before the first step of learn") as preempted:
        model.learn(50, callback=[*callbacks(tmp_path), SignalAtStart()])
    assert preempted.value.checkpoint is None and model.num_timesteps == 0
    assert not find_checkpoints(tmp_path / "checkpoints")
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_handler_left_by_a_learn_that_raised_gives_the_signal_its_previous_action(tmp_path):
    class Crash(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 5:
                raise RuntimeError("crash")
            return True

    recorded: list[int] = []
    previous = signal.signal(signal.SIGUSR1, lambda signum, frame: recorded.append(signum))
    try:
        with pytest.raises(RuntimeError, match="crash"):
            make_model(make_env()).learn(50, callback=[*callbacks(tmp_path), Crash()])
        owner = getattr(signal.getsignal(signal.SIGUSR1), "__self__", None)
        assert isinstance(owner, ckpt.PreemptionSignals), "SB3 skips on_training_end when learn() raises"
        os.kill(os.getpid(), signal.SIGUSR1)  # outside learn(): not swallowed
        assert recorded == [signal.SIGUSR1] and signal.getsignal(signal.SIGUSR1) is not owner._handle
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_the_preemption_message_is_safe_inside_a_write_to_stderr(monkeypatch, capfd):
    """A signal that lands while the program writes to stderr (a progress bar blocked on a full pipe) runs the
    handler inside that write: its message must not go through ``sys.stderr`` again, which raises ``RuntimeError:
    reentrant call`` there and ends the run without its checkpoint."""

    class Interrupted(io.RawIOBase):
        def writable(self) -> bool:
            return True

        def write(self, data: Any) -> int:
            preemption._say("SIGTERM received")  # the handler, between two bytecodes of this write
            return len(data)

    monkeypatch.setattr(sys, "stderr", io.TextIOWrapper(io.BufferedWriter(Interrupted()), write_through=True))
    print("progress", file=sys.stderr, flush=True)
    assert f"[pid {os.getpid()}] SIGTERM received" in capfd.readouterr().err


# -- a real SIGTERM from outside ---------------------------------------------------------------------------------


@pytest.mark.timeout(600)
def test_sigterm_at_a_random_step_exits_in_the_grace_period_and_resumes_bitwise(tmp_path):
    total = 160
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    log = run_dir / "stderr.txt"
    target = random.randrange(82, 125)  # after two evaluations; a checkpoint after it cannot be due again
    process = subprocess.Popen(
        [sys.executable, __file__, str(run_dir), str(total), "--wait-at-step", str(target)],
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    process.log = log  # type: ignore[attr-defined]
    # The child waits at the target step for the signal, however far behind this reader is.
    read_until(process, "waiting", "at", str(target))
    process.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    process.communicate(timeout=120)
    seconds = time.monotonic() - sent
    print(f"SIGTERM at step {target}: exit {seconds:.2f} s later", file=sys.stderr)
    assert process.returncode == PREEMPTED_EXIT_CODE, log.read_text()[-3000:]
    assert seconds < GRACE_SECONDS
    at = latest_checkpoint(run_dir / "checkpoints").num_timesteps
    assert at == target and len(find_checkpoints(run_dir / "checkpoints")) == 1
    assert f"preempted by SIGTERM at step {at}" in log.read_text()
    assert_resumed_is_reference(run_dir, tmp_path / "ref", total, at, n_envs=1)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_cli_train_preempted_by_sigterm_resumes_with_every_transition_and_evaluation_once(tmp_path):
    """``sb3-vsimba train`` on a DMC task, SIGTERM at a random moment after its first evaluation: exit status 75
    within the grace period, then ``--resume``: -n steps in all, each evaluation once, the transitions stored
    before the signal kept as they were (the final buffer, saved by rl-zoo's --save-replay-buffer, starts with
    them), every reward counted once by the reward scaler."""
    logs = tmp_path / "logs"
    run = logs / "vsimba_sac" / f"{CLI_RUN}_1"
    command = [sys.executable, "-m", "sb3_vsimba.cli", "train", "--env", CLI_ENV, "-n", "400", "-f", str(logs)]
    command += ["--seed", "0", "--eval-freq", "100", "--eval-episodes", "1", "--num-threads", "1"]
    command += ["--env-kwargs", "action_repeat:8", "image_size:32", "--checkpoint-freq", str(NEVER)]
    command += ["--save-replay-buffer", "--hyperparams", "buffer_size:1000", "learning_starts:300", "batch_size:8"]
    command += [f"policy_kwargs:dict(**{TINY_POLICY})"]
    environment = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1", "PYTHONWARNINGS": "ignore"}
    log = tmp_path / "stderr.txt"
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=log.open("w"), env=environment)
    deadline = time.monotonic() + 600
    while not (run / "evaluations.npz").is_file():
        assert first.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
        time.sleep(0.05)
    time.sleep(random.uniform(0, 2))
    first.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    assert first.wait(timeout=120) == PREEMPTED_EXIT_CODE, log.read_text()[-3000:]
    seconds = time.monotonic() - sent
    (checkpoint,) = find_checkpoints(run / "checkpoints")
    at = checkpoint.num_timesteps
    print(f"sb3-vsimba train: SIGTERM at step {at}, exit {seconds:.2f} s later", file=sys.stderr)
    assert seconds < GRACE_SECONDS and 100 <= at < 400
    assert f"preempted by SIGTERM at step {at}" in log.read_text()
    assert not (run / f"{CLI_RUN}.zip").exists(), "a preempted run saves no final model"

    resumed = subprocess.run([*command, "--resume", str(run)], env=environment, timeout=600, capture_output=True)
    assert resumed.returncode == 0, resumed.stderr.decode()[-3000:]
    model = VSimbaSAC.load(run / f"{CLI_RUN}.zip")
    assert model.num_timesteps == 400 and model._n_updates == 100
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [100, 200, 300, 400])
    scaling = load_from_pkl(run / CLI_RUN / "vecnormalize.pkl")
    assert scaling.ret_rms.count == pytest.approx(400 + 1e-4)
    before = read_replay_buffer(checkpoint.path)
    after = load_from_pkl(run / "replay_buffer.pkl")
    assert before.pos == at and after.pos == 400
    for name in ("actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(after, name)[:at], getattr(before, name)[:at], err_msg=name)
    rows, envs = np.arange(at), np.zeros(at, dtype=int)
    for name in ("observations", "next_observations"):
        kept, stored = (np.asarray(getattr(buffer, name)[rows, envs]) for buffer in (after, before))
        np.testing.assert_array_equal(kept, stored, err_msg=name)


class WaitForSignal(BaseCallback):
    """At step ``step``, says so and waits until ``signals`` has received a preemption signal (at most 10 min): the
    step at which a signal from outside lands, whatever the speed of the process that sends it."""

    def __init__(self, step: int, signals: ckpt.PreemptionSignals) -> None:
        super().__init__()
        self.step, self.signals = step, signals

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            print(f"waiting at {self.step}", flush=True)
            deadline = time.monotonic() + 600
            while self.signals.received is None and time.monotonic() < deadline:
                time.sleep(0.01)  # the handler runs between two sleeps; signal.pause() could miss an early signal
        return True


def main() -> None:
    parser = argparse.ArgumentParser(description="The training process of test_sigterm_at_a_random_step_...")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("total", type=int)
    parser.add_argument("--wait-at-step", type=int, required=True)
    args = parser.parse_args()
    th.set_num_threads(1)
    model = make_model(make_env())
    run_callbacks = callbacks(args.run_dir)
    model.learn(args.total, callback=[*run_callbacks, WaitForSignal(args.wait_at_step, run_callbacks[1].preemption)])


if __name__ == "__main__":
    main()
