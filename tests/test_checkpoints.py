"""ResumableCheckpointCallback and resume() (docs/guide/checkpoints.md): real SIGKILLs of a training process
(also between writing a checkpoint and renaming it), a resumed run bitwise equal to an uninterrupted one, the disk
pre-flight.

Run as a script, this file is the training process that the SIGKILL test kills:
``python tests/test_checkpoints.py RUN_DIR TOTAL_STEPS [--resume] [--pause-at-commit K] [--pause-at-step N]``.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import os
import pickle
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback, StopTrainingOnNoModelImprovement
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from sb3_vsimba import VecPaddedFrameStack, VecReturnScaling, VSimbaSAC
from sb3_vsimba import checkpoints as ckpt
from sb3_vsimba.callbacks import VSimbaEvalCallback
from sb3_vsimba.checkpoints import (
    InsufficientDiskSpaceError,
    ResumableCheckpointCallback,
    checkpoint_size,
    find_checkpoints,
    latest_checkpoint,
    load_checkpoint,
    resume,
    store,
    tensorboard_dirs,
)

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
    pytest.mark.filterwarnings("ignore:The run had callbacks"),  # the crash-simulating callback is not resumed
]

TINY_POLICY = dict(critic_hidden_dim=32, critic_num_blocks=1, actor_hidden_dim=16, action_embed_dim=16)
SAVE_FREQ = 50
EVAL_FREQ = 40
EVAL_SEED = 1000


class NoisyFrames(gym.Env):
    """Random 16x16 RGB frames and noisy rewards; episodes of 8 to 20 steps drawn at reset from the env's RNG, ending
    in a termination (even lengths) or a truncation (odd lengths)."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(0, 255, (3, 16, 16), np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.length, self.t = 0, 0

    def _frame(self) -> np.ndarray:
        return self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.length, self.t = int(self.np_random.integers(8, 21)), 0
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        reward = float(2.0 * self.np_random.normal() + action[0])
        end = self.t >= self.length
        return self._frame(), reward, end and self.length % 2 == 0, end and self.length % 2 == 1, {}


def make_env(n_envs: int = 1, seed: int | None = None) -> VecEnv:
    """The V-Simba pipeline on :class:`NoisyFrames`: frames -> Monitor -> frame stack -> reward scaling."""
    venv = DummyVecEnv([lambda: Monitor(NoisyFrames()) for _ in range(n_envs)])
    if seed is not None:
        venv.seed(seed)
    return VecReturnScaling(VecPaddedFrameStack(venv, 3), gamma=0.9)


def make_model(env: VecEnv, **kwargs: Any) -> VSimbaSAC:
    options = dict(buffer_size=400, learning_starts=30, batch_size=8, seed=0, policy_kwargs=TINY_POLICY)
    return VSimbaSAC("CnnPolicy", env, gamma=0.9, **{**options, **kwargs})  # gamma: make_env's scaling discount


def say(line: str) -> None:
    """One line to stdout in one ``write`` (atomic on a pipe): the writer thread's lines and the loop's cannot
    interleave within a line, as two threads' ``print`` calls can (text, then newline)."""
    os.write(sys.stdout.fileno(), f"{line}\n".encode())


class PausingCheckpoints(ResumableCheckpointCallback):
    """Prints each commit; the ``pause_at_commit``-th one sleeps between writing the files and renaming them."""

    def __init__(self, *args: Any, pause_at_commit: int | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.pause_at_commit = pause_at_commit
        self.commits = 0

    def _commit(self, tmp: Path, final: Path) -> None:
        self.commits += 1
        say(f"committing {final.name}")
        if self.commits == self.pause_at_commit:
            time.sleep(600)
        super()._commit(tmp, final)
        say(f"committed {final.name}")  # the writer thread renamed it: complete


class PrintSteps(BaseCallback):
    """Prints each step; step ``pause_at`` sleeps after printing, so that a kill lands there whatever the speed."""

    def __init__(self, pause_at: int | None = None) -> None:
        super().__init__()
        self.pause_at = pause_at

    def _on_step(self) -> bool:
        say(f"step {self.num_timesteps}")
        if self.num_timesteps == self.pause_at:
            time.sleep(600)
        return True


class StopAt(BaseCallback):
    """Stops training in the middle of a rollout at step ``step``: the in-process stand-in for a crash."""

    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        return self.num_timesteps < self.step


def make_callbacks(run_dir: Path, n_envs: int = 1, keep_last: int = 10, **kwargs: Any) -> list[BaseCallback]:
    evaluation = VSimbaEvalCallback(
        make_env(n_envs, seed=EVAL_SEED),
        callback_after_eval=StopTrainingOnNoModelImprovement(max_no_improvement_evals=100),
        n_eval_episodes=2,
        eval_freq=EVAL_FREQ // n_envs,
        log_path=str(run_dir / "eval"),
        best_model_save_path=str(run_dir / "eval"),
        verbose=0,
    )
    return [evaluation, PausingCheckpoints(SAVE_FREQ, run_dir / "checkpoints", keep_last=keep_last, **kwargs)]


def buffer_data(buffer: Any) -> dict[str, Any]:
    """A replay buffer's attributes without its spaces, whose RNGs are never used (and never seeded)."""
    return {k: v for k, v in vars(buffer).items() if not k.endswith("_space")}


def snapshot(model: VSimbaSAC) -> dict[str, Any]:
    """Everything a continuation depends on, copied."""
    scaling = model.get_vec_normalize_env()
    assert isinstance(scaling, VecReturnScaling)
    buffer = model.replay_buffer
    return {
        "state_dicts": copy.deepcopy(model.get_parameters()),
        "log_ent_coef": model.log_ent_coef.detach().clone(),
        "buffer": copy.deepcopy(buffer_data(buffer)),
        "scaler": copy.deepcopy({k: v for k, v in vars(scaling).items() if k in ("ret_rms", "returns")}),
        "counters": (model.num_timesteps, model._n_updates, model._episode_num),
        "episodes": [(info["r"], info["l"]) for info in model.ep_info_buffer],  # not Monitor's wall-clock times
    }


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Recursive bitwise equality of arrays, tensors, containers and plain objects."""
    assert type(a) is type(b), f"{path}: {type(a)} != {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), f"{path} differs"
    elif isinstance(a, th.Tensor):
        assert th.equal(a, b), f"{path} differs"
    elif isinstance(a, np.random.Generator):
        assert a.bit_generator.state == b.bit_generator.state, f"{path} differs"
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: keys {a.keys()} != {b.keys()}"
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple, deque)):
        assert len(a) == len(b), f"{path}: length {len(a)} != {len(b)}"
        for index, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{index}]")
    elif hasattr(a, "__dict__") and not isinstance(a, type):
        assert_same(vars(a), vars(b), path)
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def train_run(
    run_dir: Path,
    total: int,
    resumed: bool = False,
    n_envs: int = 1,
    stop_at: int | None = None,
    print_steps: bool = False,
    pause_at_step: int | None = None,
    **kwargs: Any,
) -> tuple[VSimbaSAC, list[BaseCallback]]:
    """A fresh run to ``total`` steps, or the run in ``run_dir`` resumed; ``stop_at`` crashes it there."""
    callbacks = make_callbacks(run_dir, n_envs, **kwargs)
    extra = [PrintSteps(pause_at_step)] if print_steps else []
    if resumed:
        model = resume(run_dir / "checkpoints", make_env(n_envs), total, callback=callbacks + extra)
    else:
        model = make_model(make_env(n_envs))
        model.learn(total, callback=callbacks + extra + ([StopAt(stop_at)] if stop_at is not None else []))
    return model, callbacks  # type: ignore[return-value]


def evaluations(run_dir: Path) -> dict[str, np.ndarray]:
    with np.load(run_dir / "eval" / "evaluations.npz") as data:
        return dict(data)


@pytest.mark.parametrize("n_envs, episode_end_wait", [(1, 1000), (2, 0)], ids=["episode-ends", "cut-episodes"])
def test_resumed_run_is_bitwise_the_uninterrupted_run(tmp_path, n_envs, episode_end_wait):
    total, crash = 170, 122
    reference, reference_callbacks = train_run(
        tmp_path / "ref", total, n_envs=n_envs, episode_end_wait=episode_end_wait
    )
    crashed, _ = train_run(tmp_path / "run", total, n_envs=n_envs, stop_at=crash, episode_end_wait=episode_end_wait)
    assert crashed.num_timesteps == crash
    last = latest_checkpoint(tmp_path / "run" / "checkpoints").num_timesteps
    assert SAVE_FREQ <= last < crash and crashed._n_updates > 0

    resumed, resumed_callbacks = train_run(
        tmp_path / "run", total, resumed=True, n_envs=n_envs, episode_end_wait=episode_end_wait
    )
    assert resumed.num_timesteps == reference.num_timesteps == total
    assert resumed._n_updates == reference._n_updates == total - 30  # one update per agent step
    assert_same(snapshot(resumed), snapshot(reference))
    # Evaluations: the same ones, none lost or repeated, in the callback and in the files.
    assert resumed_callbacks[0].evaluations_timesteps == list(range(EVAL_FREQ, total + 1, EVAL_FREQ))
    for name in ("evaluations_timesteps", "evaluations_env_steps", "evaluations_results", "evaluations_length"):
        assert getattr(resumed_callbacks[0], name) == getattr(reference_callbacks[0], name), name
    assert_same(evaluations(tmp_path / "run"), evaluations(tmp_path / "ref"))
    stopper = resumed_callbacks[0].callback
    assert stopper.no_improvement_evals == reference_callbacks[0].callback.no_improvement_evals
    # Checkpoints at the same steps hold the same data.
    reference_steps = {c.num_timesteps: c for c in find_checkpoints(tmp_path / "ref" / "checkpoints")}
    for checkpoint in find_checkpoints(tmp_path / "run" / "checkpoints"):
        other = reference_steps[checkpoint.num_timesteps]
        buffers = (ckpt.read_replay_buffer(path) for path in (checkpoint.path, other.path))
        assert_same(*map(buffer_data, buffers))
        scalers = (load_from_pkl(path / ckpt.VEC_NORMALIZE_FILE) for path in (checkpoint.path, other.path))
        assert_same(*(vars(scaler.ret_rms) for scaler in scalers))


def test_cut_episodes_are_stored_as_truncated_and_full_episodes_are_kept(tmp_path):
    # Two envs with episodes of independent lengths, checkpoint at once (step 50): episodes in flight are cut.
    train_run(tmp_path, 60, n_envs=2, episode_end_wait=0)
    (checkpoint,) = find_checkpoints(tmp_path / "checkpoints")
    buffer = ckpt.read_replay_buffer(checkpoint.path)
    # The same run without checkpoints, up to there: what the envs themselves said at step 50.
    uncut = make_model(make_env(2)).learn(SAVE_FREQ).replay_buffer
    last = SAVE_FREQ // 2 - 1
    assert checkpoint.num_timesteps == SAVE_FREQ and buffer.pos == last + 1
    stored = (np.arange(last + 1)[:, None], np.array([[0, 1]]))  # (slot, env) pairs, as FrameStackView indexes
    for name in ("observations", "next_observations", "actions", "rewards"):
        assert_same(getattr(buffer, name)[stored], getattr(uncut, name)[stored], name)
    in_flight = uncut.dones[last] == 0
    assert in_flight.any(), "the schedule must leave an episode in flight at the checkpoint"
    np.testing.assert_array_equal(buffer.dones[last], 1.0)
    np.testing.assert_array_equal(buffer.timeouts[last], np.where(in_flight, 1.0, uncut.timeouts[last]))
    np.testing.assert_array_equal(buffer.dones[:last], uncut.dones[:last])

    # One env: the checkpoint waits for the episode end, so no transition is marked differently from the env's.
    single, _ = train_run(tmp_path / "single", 80)
    checkpoint = find_checkpoints(tmp_path / "single" / "checkpoints")[0]
    buffer = ckpt.read_replay_buffer(checkpoint.path)
    assert checkpoint.num_timesteps >= SAVE_FREQ and buffer.dones[buffer.pos - 1, 0] == 1.0
    episode_ends = np.cumsum([info["l"] for info in single.ep_info_buffer])
    assert checkpoint.num_timesteps in episode_ends


class Snapshotting(ResumableCheckpointCallback):
    """Keeps a copy of the live run right after each checkpoint."""

    def save_checkpoint(self, block: bool = True) -> Path:
        path = super().save_checkpoint(block)
        self.after = snapshot(self.model)  # type: ignore[arg-type]
        self.rngs = (random.getstate(), np.random.get_state(), th.get_rng_state(), self.model.action_space.sample())
        return path


def test_a_checkpoint_restores_model_optimizers_temperature_buffer_scaler_rngs_and_counters(tmp_path):
    model = make_model(make_env())
    model.learn(70, callback=(callback := Snapshotting(60, tmp_path, episode_end_wait=0)))
    checkpoint = latest_checkpoint(tmp_path)
    assert checkpoint.num_timesteps == 60 and model._n_updates == 40
    assert set(checkpoint.manifest["files"]) == {
        ckpt.MODEL_FILE,
        store.REPLAY_STATE_FILE,  # the replay buffer's small state; its arrays are chunks beside the checkpoints
        ckpt.VEC_NORMALIZE_FILE,
        ckpt.RETURNS_FILE,
        ckpt.STATE_FILE,
    }
    assert checkpoint.manifest["algorithm"] == "sb3_vsimba.vsimba_sac:VSimbaSAC"
    # Something to restore: the optimizers have state, the scaler has seen returns, the temperature has moved.
    assert callback.after["state_dicts"]["critic.optimizer"]["state"]
    assert callback.after["scaler"]["ret_rms"].abs_max > 0 and callback.after["log_ent_coef"] != np.log(0.01)

    random.seed(1), np.random.seed(1), th.manual_seed(1)
    loaded, state = load_checkpoint(tmp_path, make_env())
    assert isinstance(loaded, VSimbaSAC) and state["num_timesteps"] == 60
    assert_same(snapshot(loaded), callback.after)
    python_rng, numpy_rng, torch_rng, action = callback.rngs
    assert random.getstate() == python_rng and th.equal(th.get_rng_state(), torch_rng)
    assert_same(np.random.get_state(), numpy_rng)
    np.testing.assert_array_equal(loaded.action_space.sample(), action)


def scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of a tensorboard run folder as TensorBoard's own reader shows it (it applies purge events),
    without the wall-clock ones."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run))
    events.Reload()
    tags = [tag for tag in events.Tags()["scalars"] if not tag.startswith("time/fps") and tag != "time/time_elapsed"]
    return {tag: [(event.step, event.value) for event in events.Scalars(tag)] for tag in tags}


def tensorboard_run(
    tmp_path: Path, folder: str, total: int, stop_at: int | None = None, seed: int = 0, tb_log_name: str = "run"
) -> Path:
    """A run with its checkpoints and evaluations in ``tmp_path / folder``, tensorboard in ``tmp_path / "tb"``."""
    model = make_model(make_env())
    model.set_random_seed(seed)
    model.tensorboard_log = str(tmp_path / "tb")
    stop = [StopAt(stop_at)] if stop_at is not None else []
    model.learn(total, callback=make_callbacks(tmp_path / folder) + stop, log_interval=1, tb_log_name=tb_log_name)
    return Path(tensorboard_dirs(model)[0])


def test_a_resumed_run_continues_its_own_tensorboard_folder_and_shows_each_point_once(tmp_path):
    total, crash = 170, 122
    reference = scalars(tensorboard_run(tmp_path, "ref", total, tb_log_name="ref"))
    killed = tensorboard_run(tmp_path, "run", total, stop_at=crash)
    checkpoint = latest_checkpoint(tmp_path / "run" / "checkpoints").num_timesteps
    # Points after the checkpoint, which the resumed run logs again, and one at the checkpoint step itself.
    logged = {step for points in scalars(killed).values() for step, _ in points}
    assert checkpoint in logged and max(logged) > checkpoint
    # A run started since then is the newest "run_<N>" folder, which SB3 alone would append to.
    other = tensorboard_run(tmp_path, "other", 60, seed=7)
    assert other != killed
    other_before = scalars(other)
    resume(tmp_path / "run" / "checkpoints", make_env(), total, callback=make_callbacks(tmp_path / "run"))
    assert scalars(killed) == reference
    assert scalars(other) == other_before


def test_resume_accepts_a_plain_function_callback_as_learn_does(tmp_path):
    calls = []

    def count(locals_: dict, globals_: dict) -> bool:
        calls.append(locals_["self"].num_timesteps)
        return True

    model = make_model(make_env())
    model.learn(120, callback=[ResumableCheckpointCallback(SAVE_FREQ, tmp_path), StopAt(100)])
    resumed = resume(tmp_path, make_env(), 120, callback=count)
    assert resumed.num_timesteps == 120 and calls[-1] == 120


def test_sb3_sac_with_observation_normalisation_resumes_bitwise(tmp_path):
    """Any off-policy SB3 model, and a VecNormalize that normalises observations (its reset updates obs_rms)."""

    def env() -> VecNormalize:
        return VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1", max_episode_steps=25)]), gamma=0.9)

    def run(folder: Path, stop_at: int | None = None) -> SAC:
        model = SAC("MlpPolicy", env(), learning_starts=20, batch_size=8, policy_kwargs=dict(net_arch=[8]), seed=3)
        callbacks = [ResumableCheckpointCallback(30, folder)] + ([StopAt(stop_at)] if stop_at else [])
        return model.learn(100, callback=callbacks)

    reference = run(tmp_path / "ref")
    run(tmp_path / "run", stop_at=70)
    resumed = resume(tmp_path / "run", env(), callback=[ResumableCheckpointCallback(30, tmp_path / "run")])
    assert resumed.num_timesteps == 100 and isinstance(resumed, SAC)
    assert_same(copy.deepcopy(resumed.get_parameters()), copy.deepcopy(reference.get_parameters()))
    assert_same(vars(resumed.get_vec_normalize_env().obs_rms), vars(reference.get_vec_normalize_env().obs_rms))
    assert_same(buffer_data(resumed.replay_buffer), buffer_data(reference.replay_buffer))


# -- crash safety -----------------------------------------------------------------------------------------------


def start(run_dir: Path, total: int, *args: str) -> subprocess.Popen:
    """This file as a training process; its stderr goes to ``run_dir/stderr-<n>.txt``."""
    run_dir.mkdir(exist_ok=True)
    log = run_dir / f"stderr-{len(list(run_dir.glob('stderr-*')))}.txt"
    process = subprocess.Popen(
        [sys.executable, __file__, str(run_dir), str(total), *args],
        stdout=subprocess.PIPE,
        stderr=log.open("w"),
        text=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    process.log = log  # type: ignore[attr-defined]
    return process


def read_until(process: subprocess.Popen, *words: str) -> str:
    """Read the process's output until a line that starts with ``words``; return that line."""
    return read_until_each(process, words)[0]


def read_until_each(process: subprocess.Popen, *prefixes: tuple[str, ...]) -> list[str]:
    """Read the process's output until a line that starts with each of ``prefixes``, in any order (the writer
    thread's lines interleave with the loop's); return the first such line of each."""
    assert process.stdout is not None
    found: dict[tuple[str, ...], str] = {}
    for line in process.stdout:
        for words in prefixes:
            if words not in found and tuple(line.split()[: len(words)]) == words:
                found[words] = line.strip()
        if len(found) == len(prefixes):
            return [found[words] for words in prefixes]
    raise AssertionError(f"exit code {process.wait()} before {prefixes}: {process.log.read_text()[-3000:]}")


def kill(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGKILL)
    assert process.wait(timeout=60) == -signal.SIGKILL


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.timeout(600)
def test_sigkilled_training_resumes_to_the_uninterrupted_result(tmp_path):
    total = 200
    reference = start(tmp_path / "ref", total)
    # Kill 1: in the middle of the second checkpoint, its files written but not yet renamed.
    first = start(tmp_path / "run", total, "--keep-last", "2", "--pause-at-commit", "2")
    read_until(first, "committing")
    pending = read_until(first, "committing").split()[1]
    pending_steps = int(pending.split("_")[1])
    kill(first)
    folder = tmp_path / "run" / "checkpoints"
    (tmp_dir,) = folder.glob(f"{ckpt.TMP_PREFIX}{pending}-*")
    assert {ckpt.MODEL_FILE, store.REPLAY_STATE_FILE, ckpt.STATE_FILE, ckpt.MANIFEST} <= set(os.listdir(tmp_dir))
    (complete,) = find_checkpoints(folder)
    assert complete.path.name != pending and latest_checkpoint(folder) == complete
    kept = digest(complete.path)

    # Kill 2: resumed, then killed in the middle of a rollout, a few steps after its first checkpoint (paused
    # there: a run left going while the test reads its output could write more checkpoints and drop the kept one).
    second = start(tmp_path / "run", total, "--keep-last", "2", "--resume", "--pause-at-step", str(pending_steps + 7))
    committed, paused = read_until_each(second, ("committed",), ("step", str(pending_steps + 7)))
    written, killed_at = int(committed.split()[1].split("_")[1]), int(paused.split()[1])
    kill(second)
    assert not list(folder.glob(f"{ckpt.TMP_PREFIX}*")), "the killed writer's folder is removed at restart"
    assert digest(complete.path) == kept, "an existing checkpoint is never rewritten"
    assert written == pending_steps < killed_at and latest_checkpoint(folder).num_timesteps == written

    third = start(tmp_path / "run", total, "--keep-last", "2", "--resume")
    assert third.wait(timeout=600) == 0, third.log.read_text()[-3000:]
    assert reference.wait(timeout=600) == 0, reference.log.read_text()[-3000:]
    final, expected = (load_from_pkl(tmp_path / name / "final.pkl") for name in ("run", "ref"))
    assert final["counters"][0] == total and final["counters"][1] == total - 30
    assert_same(final, expected)
    assert_same(evaluations(tmp_path / "run"), evaluations(tmp_path / "ref"))
    assert list(evaluations(tmp_path / "run")["timesteps"]) == list(range(EVAL_FREQ, total + 1, EVAL_FREQ))
    kept_steps = [c.num_timesteps for c in find_checkpoints(folder)]
    reference_steps = {c.num_timesteps: c for c in find_checkpoints(tmp_path / "ref" / "checkpoints")}
    assert len(kept_steps) == 2 and set(kept_steps) <= set(reference_steps)
    for checkpoint in find_checkpoints(folder):
        other = reference_steps[checkpoint.num_timesteps].path
        buffers = (ckpt.read_replay_buffer(path) for path in (checkpoint.path, other))
        assert_same(*map(buffer_data, buffers))
        scaler, reference_scaler = (load_from_pkl(p / ckpt.VEC_NORMALIZE_FILE) for p in (checkpoint.path, other))
        assert_same(vars(scaler.ret_rms), vars(reference_scaler.ret_rms))


def test_incomplete_and_damaged_checkpoints_are_never_resumed_from(tmp_path):
    model = make_model(make_env())
    model.learn(81, callback=ResumableCheckpointCallback(20, tmp_path, keep_last=3, episode_end_wait=0))
    assert [c.num_timesteps for c in find_checkpoints(tmp_path)] == [40, 60, 80]
    newest = find_checkpoints(tmp_path)[-1].path
    with open(newest / ckpt.MODEL_FILE, "r+b") as file:  # a torn write
        file.truncate(100)
    with pytest.warns(UserWarning, match="incomplete or damaged checkpoint"):
        assert latest_checkpoint(tmp_path).num_timesteps == 60
    (newest / ckpt.MANIFEST).unlink()
    with pytest.raises(FileNotFoundError, match="not a complete checkpoint"):
        latest_checkpoint(newest)
    with pytest.raises(FileNotFoundError, match=r"No complete checkpoint in .*empty"):
        resume(tmp_path / "empty", make_env())


CLI_ENV, CLI_RUN = "vsimba/dmc-cartpole-balance-v0", "vsimba-dmc-cartpole-balance-v0"


@pytest.mark.timeout(600)
def test_cli_resume_continues_a_killed_run(tmp_path):
    """``sb3-vsimba train --checkpoint-freq --checkpoint-folder`` killed after its checkpoint, then ``--resume``: one
    run of -n steps, its checkpoints in the folder given. Then ``--resume --without-replay`` from that checkpoint on
    to more steps: the model goes on from it with an empty buffer."""
    logs, folder = tmp_path / "logs", tmp_path / "elsewhere"
    command = [sys.executable, "-m", "sb3_vsimba.cli", "train", "--env", CLI_ENV, "-f", str(logs)]
    command += ["--seed", "0", "--eval-freq", "100", "--eval-episodes", "1", "--num-threads", "1"]
    command += ["--env-kwargs", "action_repeat:8", "image_size:32", "--checkpoint-freq", "150", "--hyperparams"]
    command += ["buffer_size:1000", "learning_starts:300", "batch_size:8", f"policy_kwargs:dict(**{TINY_POLICY})"]
    command += ["--checkpoint-folder", str(folder)]
    environment = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1", "PYTHONWARNINGS": "ignore"}
    log = tmp_path / "stderr.txt"
    first = subprocess.Popen(
        [*command, "-n", "400"], stdout=subprocess.PIPE, stderr=log.open("w"), text=True, env=environment
    )
    first.log = log  # type: ignore[attr-defined]
    # Episodes are 125 agent steps: due at 150, the checkpoint waits for the episode end at 250.
    assert read_until(first, "Checkpoint", "at", "250", "steps:")
    kill(first)
    run = logs / "vsimba_sac" / f"{CLI_RUN}_1"
    assert [c.num_timesteps for c in find_checkpoints(folder)] == [250] and not (run / "checkpoints").exists()

    resume = [*command, "--resume", str(run)]
    subprocess.run([*resume, "-n", "400"], check=True, env=environment, timeout=600, capture_output=True)
    assert not (logs / "vsimba_sac" / f"{CLI_RUN}_2").exists()
    model = VSimbaSAC.load(run / f"{CLI_RUN}.zip")
    assert model.num_timesteps == 400 and model._n_updates == 100
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [100, 200, 300, 400])
    scaling = load_from_pkl(run / CLI_RUN / "vecnormalize.pkl")
    assert scaling.ret_rms.count == pytest.approx(400 + 1e-4)  # every transition counted once
    first_monitor = np.genfromtxt(run / "0.monitor.csv", delimiter=",", skip_header=2, ndmin=2)
    resumed_monitor = np.genfromtxt(run / "monitor_resumed_at_250" / "0.monitor.csv", delimiter=",", skip_header=2)
    assert len(first_monitor) == 2 and resumed_monitor[1] == 125  # episodes 1-2, then 3 after the resume

    warning = {**environment, "PYTHONWARNINGS": "default"}
    again = subprocess.run(
        [*resume, "-n", "500", "--without-replay"], env=warning, timeout=600, capture_output=True, text=True
    )
    assert again.returncode == 0, again.stderr[-3000:]
    assert "without its replay buffer: the 250 transitions it held are lost" in again.stderr
    model = VSimbaSAC.load(run / f"{CLI_RUN}.zip")
    assert model.num_timesteps == 500 and model.learning_starts == 250 + 300 and model._n_updates == 0
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [100, 200, 300, 400, 500])


# -- disk pre-flight ----------------------------------------------------------------------------------------------


def test_size_estimate_bounds_the_real_checkpoint(tmp_path):
    model = make_model(make_env())
    model.learn(51, callback=ResumableCheckpointCallback(50, tmp_path, episode_end_wait=0, incremental=False))
    checkpoint = latest_checkpoint(tmp_path)
    size = checkpoint_size(model)
    real_buffer = checkpoint.manifest["files"][ckpt.REPLAY_BUFFER_FILE]
    assert real_buffer <= size.replay_buffer <= 1.05 * real_buffer + 2**17
    assert checkpoint.nbytes <= size.total <= 1.5 * checkpoint.nbytes + 2**21


def test_disk_preflight_refuses_before_the_first_checkpoint_with_the_numbers(tmp_path, monkeypatch):
    model = make_model(make_env())
    estimate = checkpoint_size(model)
    # The chunks' parity files: 1 / PARITY_GROUP of the rows, and about as much again (checkpoints.store).
    size = estimate.model + int(estimate.replay_buffer * (1 + 2 / ckpt.store.PARITY_GROUP))
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage._replace(free=2 * size))
    with pytest.raises(InsufficientDiskSpaceError) as error:
        model.learn(10, callback=ResumableCheckpointCallback(5, tmp_path, keep_last=2))
    message = str(error.value)
    assert f"need {3 * size} bytes" in message and f"only {2 * size} bytes" in message
    assert "3 checkpoint(s)" in message and "keep_last" in message and "buffer_size" in message
    assert model.num_timesteps == 0 and not find_checkpoints(tmp_path)
    # The real disk, which cannot hold ten million checkpoints.
    with pytest.raises(InsufficientDiskSpaceError, match=r"10000001 checkpoint\(s\)"):
        model.learn(10, callback=ResumableCheckpointCallback(5, tmp_path / "real", keep_last=10_000_000))


def test_bad_arguments_and_mismatched_envs_get_clear_errors(tmp_path):
    for kwargs, message in [
        ({"save_freq": 0}, "save_freq"),
        ({"keep_last": 0}, "keep_last"),
        ({"episode_end_wait": -1}, "episode_end_wait"),
        ({"save_freq": 2.5}, "save_freq"),
    ]:
        with pytest.raises(ValueError, match=message):
            ResumableCheckpointCallback(**{"save_freq": 10, "save_path": tmp_path, **kwargs})
    nested = EvalCallback(make_env(seed=0), callback_after_eval=ResumableCheckpointCallback(10, tmp_path), verbose=0)
    with pytest.raises(ValueError, match="not as the child of another callback"):
        make_model(make_env()).learn(5, callback=nested)
    make_model(make_env()).learn(40, callback=ResumableCheckpointCallback(20, tmp_path, episode_end_wait=0))
    raw = DummyVecEnv([lambda: NoisyFrames()])
    with pytest.raises(ValueError, match="VecReturnScaling"):
        resume(tmp_path, VecPaddedFrameStack(raw, 3))
    with pytest.raises(ValueError, match=re.escape("The run had 1 env(s), the env given has 2")):
        resume(tmp_path, make_env(2))


def main() -> None:
    parser = argparse.ArgumentParser(description="The training process of test_sigkilled_training_resumes_...")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("total", type=int)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--keep-last", type=int, default=10)
    parser.add_argument("--pause-at-commit", type=int)
    parser.add_argument("--pause-at-step", type=int)
    args = parser.parse_args()
    th.set_num_threads(1)
    model, _ = train_run(
        args.run_dir,
        args.total,
        resumed=args.resume,
        print_steps=True,
        keep_last=args.keep_last,
        pause_at_commit=args.pause_at_commit,
        pause_at_step=args.pause_at_step,
    )
    with open(args.run_dir / "final.pkl", "wb") as file:
        pickle.dump(snapshot(model), file)


if __name__ == "__main__":
    main()
