"""Overlapped env stepping, prefetched batches and replay loading (sb3_vsimba.pipeline, docs/guide/speed.md),
against SB3's sequential loop and the plain sampler."""

from __future__ import annotations

import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import RandomImageEnv
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecFrameStack

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.env_util import SignalSafeSubprocVecEnv
from sb3_vsimba.errors import InvalidValueError

TINY_POLICY = dict(critic_hidden_dim=32, critic_num_blocks=1, actor_hidden_dim=16, action_embed_dim=16)
TINY_MLP = dict(critic_hidden_dim=16, critic_num_blocks=1, actor_hidden_dim=16)
pytestmark = [
    pytest.mark.filterwarnings("ignore:overlap_env=True with a DummyVecEnv"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
    pytest.mark.filterwarnings("ignore:Evaluation environment is not wrapped with a ``Monitor``"),
]


def stacked(n_envs: int = 1, subproc: bool = False) -> VecEnv:
    thunks = [lambda: RandomImageEnv(shape=(3, 24, 24), episode_length=7) for _ in range(n_envs)]
    venv = SubprocVecEnv(thunks, start_method="fork") if subproc else DummyVecEnv(thunks)
    return VecFrameStack(venv, 3, "first")


def tiny_model(env: VecEnv, **kwargs: Any) -> VSimbaSAC:
    kwargs = {"buffer_size": 300, "learning_starts": 15, "batch_size": 8, "seed": 0, **kwargs}
    return VSimbaSAC("CnnPolicy", env, policy_kwargs=TINY_POLICY, **kwargs)


def parameters(model: VSimbaSAC) -> dict[str, th.Tensor]:
    state = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    state["log_ent_coef"] = model.log_ent_coef.detach()
    return state


def assert_same_parameters(a: VSimbaSAC, b: VSimbaSAC) -> None:
    ours, theirs = parameters(a), parameters(b)
    assert ours.keys() == theirs.keys()
    for name in ours:
        assert th.equal(ours[name], theirs[name]), name


def assert_same_batch(a: Any, b: Any) -> None:
    for name, x, y in zip(a._fields, a, b, strict=True):
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and th.equal(x, y), name


# ----------------------------------------------------------------------------------------------------- prefetch


def test_prefetched_batches_are_the_plain_samplers(one_torch_thread: None) -> None:
    """Several train()-sized calls: bitwise the batches of replay_buffer.sample after the same seed, and the same
    NumPy RNG state after them (nothing drawn ahead across calls)."""
    model = tiny_model(stacked(n_envs=2), learning_starts=40, prefetch=True)
    model.learn(40)  # warm-up only: fills the buffer
    env = model._sampling_env()
    for seed, n_batches in [(0, 1), (1, 2), (2, 5)]:
        np.random.seed(seed)
        plain = [model.replay_buffer.sample(8, env=env) for _ in range(n_batches)]
        plain_state = np.random.get_state()[1].copy()
        np.random.seed(seed)
        prefetched = list(model.replay_batches(n_batches, 8, env=env))
        assert len(prefetched) == n_batches
        for a, b in zip(prefetched, plain, strict=True):
            assert_same_batch(a, b)
        np.testing.assert_array_equal(np.random.get_state()[1], plain_state)


def test_prefetch_learns_the_same_parameters(one_torch_thread: None) -> None:
    """A short learn() with 2 gradient steps per train() call (2 envs, gradient_steps=-1): equal parameters."""
    models = [tiny_model(stacked(n_envs=2), prefetch=prefetch).learn(50) for prefetch in (False, True)]
    assert models[0]._n_updates == models[1]._n_updates > 10
    assert_same_parameters(*models)


# ---------------------------------------------------------------------------------------------------- overlap


class Recorder(BaseCallback):
    """Per on_step: num_timesteps, the model's update count, and the step's rewards and dones."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[tuple[int, int]] = []
        self.rewards: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.steps.append((self.model.num_timesteps, self.model._n_updates))
        self.rewards.append(np.array(self.locals["rewards"]))
        return True


class EvalRecorder(BaseCallback):
    """Called by an EvalCallback after each evaluation: its step and mean reward."""

    def __init__(self) -> None:
        super().__init__()
        self.evaluations: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        assert isinstance(self.parent, EvalCallback)
        self.evaluations.append((self.model.num_timesteps, self.parent.last_mean_reward))
        return True


class DumpRecorder(KVWriter):
    """A logger output that keeps, per dump, its step and the logged update count and keys."""

    def __init__(self) -> None:
        self.dumps: list[tuple[int, Any, list[str]]] = []

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.dumps.append((step, key_values.get("train/n_updates"), sorted(key_values)))


def recorded_run(overlap: bool, learning_rate: float, total: int = 45) -> dict[str, Any]:
    """A run with a recording callback, an EvalCallback, and records of each action choice and train() call."""
    model = tiny_model(stacked(), overlap_env=overlap, learning_rate=learning_rate)
    record: dict[str, list] = {"acts": [], "trains": []}
    sample_action, train = model._sample_action, model.train

    def recording_sample_action(*args: Any, **kwargs: Any) -> Any:
        record["acts"].append(model._n_updates)  # updates done when the action is chosen
        return sample_action(*args, **kwargs)

    def recording_train(*args: Any, **kwargs: Any) -> Any:
        record["trains"].append((model.num_timesteps, model.replay_buffer.size(), model._current_progress_remaining))
        return train(*args, **kwargs)

    model._sample_action, model.train = recording_sample_action, recording_train  # type: ignore[method-assign]
    dumps = DumpRecorder()
    model.set_logger(Logger(None, [dumps]))
    recorder = Recorder()
    evaluations = EvalRecorder()
    eval_env = stacked()
    eval_env.seed(1)
    evaluation = EvalCallback(
        eval_env, eval_freq=10, n_eval_episodes=1, deterministic=True, verbose=0, callback_after_eval=evaluations
    )
    model.learn(total, callback=[recorder, evaluation])
    buffer = model.replay_buffer
    slots, envs = np.arange(buffer.size()), np.zeros(buffer.size(), dtype=int)
    return {
        "model": model,
        **record,
        "steps": recorder.steps,
        "rewards": np.concatenate(recorder.rewards),
        "obs": buffer.observations[slots, envs],
        "next_obs": buffer.next_observations[slots, envs],
        "stored": (buffer.actions.copy(), buffer.rewards.copy(), buffer.dones.copy(), buffer.timeouts.copy()),
        "evaluations": evaluations.evaluations,
        "dumps": dumps.dumps,
    }


def test_overlap_differs_from_the_sequential_loop_only_as_documented(one_torch_thread: None) -> None:
    """Step by step against SB3's sequential loop. With learning rate 0 the parameters stay fixed (AdamW with lr 0
    and a Polyak step between equal networks change nothing), while every update still runs and draws from torch's
    RNG: then the actions, stored transitions, callback calls and evaluations must be identical, and what differs
    is the documented part: each update runs one transition earlier in the buffer, and the callbacks of that step
    see its update done."""
    sequential, overlapped = recorded_run(False, 0.0), recorded_run(True, 0.0)
    for key in ("obs", "next_obs", "rewards"):
        np.testing.assert_array_equal(overlapped[key], sequential[key], err_msg=key)
    for ours, theirs in zip(overlapped["stored"], sequential["stored"], strict=True):
        np.testing.assert_array_equal(ours, theirs)
    assert overlapped["evaluations"] == sequential["evaluations"]
    # Log dumps (episode ends every 4 episodes, evaluations) at the same steps, with the same keys and update counts.
    assert overlapped["dumps"] == sequential["dumps"] and len(sequential["dumps"]) >= 5
    assert sum(n_updates is not None for _, n_updates, _ in sequential["dumps"]) >= 2
    assert [steps for steps, _ in sequential["evaluations"]] == [10, 20, 30, 40]
    # The same action choices after the same number of updates: the action at t + 1 follows update t.
    assert overlapped["acts"] == sequential["acts"] and sequential["acts"][-1] == 45 - 15 - 1
    # The same updates, at the same num_timesteps and learning-rate progress, one transition less in the buffer.
    assert len(overlapped["trains"]) == len(sequential["trains"]) == 45 - 15
    for (steps, size, progress), (steps_seq, size_seq, progress_seq) in zip(
        overlapped["trains"], sequential["trains"], strict=True
    ):
        assert (steps, progress) == (steps_seq, progress_seq) and size == size_seq - 1
    # Callbacks at the same steps; during learning they see the step's update already done.
    assert [s for s, _ in overlapped["steps"]] == [s for s, _ in sequential["steps"]] == list(range(1, 46))
    for (steps, updates), (_, updates_seq) in zip(overlapped["steps"], sequential["steps"], strict=True):
        assert updates == updates_seq + (steps > 15)
    assert_same_parameters(overlapped["model"], sequential["model"])


def test_overlap_is_deterministic_with_worker_processes(one_torch_thread: None) -> None:
    """Two overlapped runs on SubprocVecEnv workers (the env really steps during the update) give equal parameters,
    equal to the overlapped run on a DummyVecEnv (where nothing overlaps)."""
    models = [tiny_model(stacked(2, subproc), overlap_env=True).learn(50) for subproc in (True, True, False)]
    for model in models:
        model.env.close()
    assert models[0]._n_updates == 2 * (25 - 7) and models[0].num_timesteps == 50  # 25 steps of 2 envs, 7 warm-up
    assert_same_parameters(models[0], models[1])
    assert_same_parameters(models[0], models[2])


def test_overlap_with_learning_from_the_first_step(one_torch_thread: None) -> None:
    """learning_starts=0: the first update has no stored transition to sample yet and runs after the store; the
    update count is SB3's."""
    model = tiny_model(stacked(), overlap_env=True, learning_starts=0, gradient_steps=3)
    model.learn(10)
    assert model._n_updates == 10 * 3


def test_overlap_refuses_episode_rollouts_and_warns_without_workers() -> None:
    model = tiny_model(stacked(), overlap_env=True, train_freq=(1, "episode"))
    with pytest.raises(ValueError, match="train_freq counted in steps"):
        model.learn(5)
    model = tiny_model(stacked(), overlap_env=True)
    with pytest.warns(UserWarning, match="DummyVecEnv: its envs step inside step_wait"):
        model.learn(2)
    with warnings.catch_warnings(record=True) as caught:  # once per model and env, not at every learn()
        warnings.simplefilter("always")
        model.learn(2, reset_num_timesteps=False)
    assert not [w for w in caught if "DummyVecEnv: its envs step" in str(w.message)]
    model.set_env(stacked())
    with pytest.warns(UserWarning, match="DummyVecEnv: its envs step inside step_wait"):
        model.learn(2)


@pytest.mark.parametrize(
    ("subproc", "train_freq", "expected", "reason"),
    [
        (True, (1, "step"), True, "(SubprocVecEnv workers;"),
        (False, (1, "step"), False, "(no SubprocVecEnv workers)"),
        (True, (1, "episode"), False, "(train_freq counts episodes)"),
    ],
    ids=["subproc-workers", "dummy-vec-env", "episode-rollouts"],
)
def test_auto_overlaps_where_the_envs_step_in_workers(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture,
    subproc: bool,
    train_freq: tuple,
    expected: bool,
    reason: str,
) -> None:
    """The default, overlap_env="auto", takes the overlapped loop exactly when the envs step in SubprocVecEnv workers
    and the rollouts count steps; otherwise SB3's own loop (no warning, no error), and says which once."""
    overlapped_rollouts = []
    original = VSimbaSAC.collect_rollouts_overlapped

    def counted(self: VSimbaSAC, *args: Any, **kwargs: Any) -> Any:
        overlapped_rollouts.append(self.num_timesteps)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(VSimbaSAC, "collect_rollouts_overlapped", counted)
    env = stacked(1, subproc)
    model = tiny_model(env, train_freq=train_freq, verbose=1)
    assert model.overlap_env == "auto"
    assert model.overlaps_env_steps() is expected
    model.learn(20)
    model.learn(5, reset_num_timesteps=False)
    env.close()
    assert bool(overlapped_rollouts) is expected
    said = capsys.readouterr().out
    phrase = "env steps overlapped with the updates" if expected else "env steps and updates in sequence"
    assert said.count(phrase) == 1 and reason in said


class PairingEnv(gym.Env):
    """Reward = the action received, so that each stored transition shows whether its reward is its action's."""

    observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.full(2, action[0], np.float32), float(action[0]), False, False, {}


class FailingUpdate(Exception):
    pass


def test_an_exception_in_the_overlapped_update_leaves_env_and_model_in_step(one_torch_thread: None) -> None:
    """The update raises while a step is in flight (an error, a NaN guard, Ctrl-C): the step is received and
    stored, the VecEnv is not left waiting, and a later learn() pairs each action with its own result."""
    env = SubprocVecEnv([PairingEnv], start_method="fork")
    model = VSimbaSAC("MlpPolicy", env, policy_kwargs=TINY_MLP, learning_starts=5, batch_size=4, seed=0)
    assert model.overlaps_env_steps()
    train, calls = model.train, []

    def failing_train(*args: Any, **kwargs: Any) -> None:
        calls.append(model.num_timesteps)
        if len(calls) == 3:
            raise FailingUpdate
        train(*args, **kwargs)

    model.train = failing_train  # type: ignore[method-assign]
    with pytest.raises(FailingUpdate):
        model.learn(20)
    assert not env.waiting and model.num_timesteps == 8 and model.replay_buffer.size() == 8
    model.train = train  # type: ignore[method-assign]
    model.learn(10, reset_num_timesteps=False)
    buffer = model.replay_buffer
    n = buffer.size()
    assert n == 18
    np.testing.assert_array_equal(buffer.rewards[:n, 0], buffer.actions[:n, 0, 0])
    np.testing.assert_array_equal(buffer.next_observations[:n, 0, 0], buffer.actions[:n, 0, 0])
    env.close()


class SlowPairingEnv(PairingEnv):
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        time.sleep(0.05)
        return super().step(action)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("cls", [SubprocVecEnv, SignalSafeSubprocVecEnv])
def test_workers_killed_with_an_interrupt_in_the_overlapped_update_leave_a_closable_env(cls) -> None:
    """Ctrl-C reaches the worker processes too: the step in flight has no result; the VecEnv is closed, and a later
    close() (rl-zoo's, before it saves the interrupted model) does not fail on the dead workers' pipes. A worker
    left alive is ended, a signal-safe one (which ignores SIGTERM) too."""
    env = cls([SlowPairingEnv, SlowPairingEnv], start_method="fork")
    model = VSimbaSAC("MlpPolicy", env, policy_kwargs=TINY_MLP, learning_starts=5, batch_size=4, seed=0)
    train = model.train

    def interrupted_train(*args: Any, **kwargs: Any) -> None:
        if model.num_timesteps >= 8:
            env.processes[0].kill()  # in the middle of its 50 ms step
            env.processes[0].join()
            raise KeyboardInterrupt
        train(*args, **kwargs)

    model.train = interrupted_train  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        model.learn(20)
    assert env.closed and not env.waiting
    env.close()


def test_auto_and_her_sample_through_the_envs_without_overlap() -> None:
    """HerReplayBuffer calls the envs (compute_reward) while sampling: "auto" runs SB3's loop, True is refused."""

    def bits() -> gym.Env:
        return BitFlippingEnv(n_bits=4, continuous=True, max_steps=4)

    env = SubprocVecEnv([bits, bits], start_method="fork")
    kwargs = dict(replay_buffer_class=HerReplayBuffer, learning_starts=20, batch_size=8, buffer_size=200, seed=0)
    model = VSimbaSAC("MultiInputPolicy", env, policy_kwargs=TINY_MLP, **kwargs)
    assert not model.overlaps_env_steps()
    model.learn(40)
    model = VSimbaSAC("MultiInputPolicy", env, policy_kwargs=TINY_MLP, overlap_env=True, **kwargs)
    with pytest.raises(InvalidValueError, match="HerReplayBuffer"):
        model.learn(40)
    env.close()


def test_auto_is_saved_and_decided_again_for_each_env(tmp_path: Any) -> None:
    """ "auto" is what is saved, not the decision: set_env and load(env=...) decide again from the new env, and a
    value given to load() is checked as the constructor checks it."""
    workers = stacked(1, subproc=True)
    model = tiny_model(stacked())
    assert not model.overlaps_env_steps()
    model.set_env(workers)
    assert model.overlaps_env_steps()
    model.save(tmp_path / "model")
    assert VSimbaSAC.load(tmp_path / "model", env=workers).overlaps_env_steps()
    loaded = VSimbaSAC.load(tmp_path / "model", env=stacked())
    assert loaded.overlap_env == "auto" and not loaded.overlaps_env_steps()
    with pytest.raises(InvalidValueError, match="overlap_env must be 'auto'"):
        VSimbaSAC.load(tmp_path / "model", env=workers, overlap_env="yes").overlaps_env_steps()
    workers.close()


def test_auto_on_a_dummy_vec_env_is_sb3s_loop_bitwise(one_torch_thread: None, capsys: pytest.CaptureFixture) -> None:
    auto, sequential = (tiny_model(stacked(), **kwargs).learn(30) for kwargs in ({}, {"overlap_env": False}))
    assert_same_parameters(auto, sequential)
    assert "in sequence" not in capsys.readouterr().out  # verbose=0 says nothing


@pytest.mark.parametrize("value", [1, "yes", None])
def test_overlap_env_accepts_only_auto_or_a_bool(value: Any) -> None:
    with pytest.raises(InvalidValueError, match="overlap_env must be 'auto'"):
        tiny_model(stacked(), overlap_env=value)


def test_overlap_and_prefetch_are_saved(tmp_path: Any) -> None:
    model = tiny_model(stacked(2), overlap_env=True, prefetch=True)
    model.learn(20)  # creates the prefetch thread pool, which is not saved
    model.save(tmp_path / "model")
    loaded = VSimbaSAC.load(tmp_path / "model", env=stacked(2))
    assert loaded.overlap_env and loaded.prefetch
    loaded.learn(4, reset_num_timesteps=False)


# --------------------------------------------------------------------------------------------- replay loading


def test_load_replay_buffer_releases_the_old_buffer_first(tmp_path: Any) -> None:
    """The current buffer is dropped before the pickle is read (never two frame stores), but only once the file
    opened: a wrong path keeps it."""
    model = tiny_model(stacked())
    model.learn(20)
    model.save_replay_buffer(tmp_path / "buffer")
    old = model.replay_buffer
    with pytest.raises(FileNotFoundError):
        model.load_replay_buffer(tmp_path / "missing")
    assert model.replay_buffer is old

    import sb3_vsimba.pipeline as pipeline

    held_while_reading = []
    original = pipeline.OffPolicyAlgorithm.load_replay_buffer

    def spying_load(self: VSimbaSAC, *args: Any, **kwargs: Any) -> None:
        held_while_reading.append(self.replay_buffer)
        original(self, *args, **kwargs)

    pipeline.OffPolicyAlgorithm.load_replay_buffer = spying_load  # type: ignore[method-assign]
    try:
        model.load_replay_buffer(tmp_path / "buffer")
    finally:
        pipeline.OffPolicyAlgorithm.load_replay_buffer = original  # type: ignore[method-assign]
    assert held_while_reading == [None]
    np.testing.assert_array_equal(model.replay_buffer.frames, old.frames)


@pytest.mark.parametrize("n_envs, episode_end_wait", [(1, 1000), (2, 0)], ids=["episode-ends", "cut-episodes"])
def test_kill_and_resume_stays_exact_with_overlap(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch, n_envs: int, episode_end_wait: int
) -> None:
    """test_checkpoints' resume test (crash mid-rollout, resume from the last checkpoint, compare everything with
    the uninterrupted run bitwise) with overlap_env=True; the resumed model gets it back from its checkpoint."""
    import test_checkpoints as checkpoint_tests

    make_model = checkpoint_tests.make_model

    def overlapped_model(env: VecEnv) -> VSimbaSAC:
        model = make_model(env)
        model.overlap_env = True
        return model

    monkeypatch.setattr(checkpoint_tests, "make_model", overlapped_model)
    learn = VSimbaSAC.learn
    overlapped_learns = []

    def checked_learn(self: VSimbaSAC, *args: Any, **kwargs: Any) -> VSimbaSAC:
        overlapped_learns.append(self.overlap_env)
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(VSimbaSAC, "learn", checked_learn)
    checkpoint_tests.test_resumed_run_is_bitwise_the_uninterrupted_run(tmp_path, n_envs, episode_end_wait)
    assert overlapped_learns == [True, True, True]


@pytest.mark.parametrize(("flag", "expected"), [("--overlap-env", True), ("--no-overlap-env", False), (None, "auto")])
def test_train_cli_flags_force_overlap_on_or_off(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any, one_torch_thread: None, flag: str | None, expected: Any
) -> None:
    import test_cli

    argv = ["--env", test_cli.ENV_ID, "-f", str(tmp_path), "--eval-freq", "-1", "-n", "10"]
    _, model = test_cli.build(monkeypatch, [*argv, *([flag] if flag else []), "--hyperparams", "buffer_size:100"])
    assert model.overlap_env == expected and type(model.overlap_env) is type(expected) and not model.prefetch
    model.env.close()
