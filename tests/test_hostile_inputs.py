"""Hostile inputs, property-based: the frame stack, the reward scaler and the replay buffer under random
episode lengths, terminations and truncations, extreme rewards, empty buffers, batches larger than the data, and
wrong dtypes and shapes. Each case either matches a plain reference or raises a clear error, and an input the
buffer refuses leaves its stored data exactly as it was.

Bounded for CI: every property runs a fixed number of examples (``max_examples``) on tiny envs, without deadline.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from helpers import record_transitions
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.vec_env import VecPaddedFrameStack, VecReturnScaling

pytestmark = pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short")

FRAME = (3, 10, 11)  # channel axis the smallest, as SB3's channel-order detection expects
BOUNDED = settings(
    max_examples=150, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)


def frame(env: int, episode: int, t: int) -> np.ndarray:
    """Frame ``t`` of episode ``episode`` of env ``env``: random, and a function of those three numbers only."""
    return np.random.default_rng([env, episode, t]).integers(0, 256, FRAME, dtype=np.uint8)


class ScheduledFrames(gym.Env):
    """Episode ``e`` lasts ``schedule[e % len][0]`` steps and ends in a truncation if ``schedule[e % len][1]``,
    else in a termination; the ``k``-th reward is ``rewards[k % len]``; frames are :func:`frame`."""

    def __init__(self, index: int, schedule: list[tuple[int, bool]], rewards: list[float]) -> None:
        self.observation_space = spaces.Box(0, 255, FRAME, np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.index, self.schedule, self.rewards = index, schedule, rewards
        self.episode, self.t, self.steps = -1, 0, 0

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return frame(self.index, self.episode, 0), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        reward = self.rewards[self.steps % len(self.rewards)]
        self.steps += 1
        length, truncate = self.schedule[self.episode % len(self.schedule)]
        end = self.t >= length
        return frame(self.index, self.episode, self.t), reward, end and not truncate, end and truncate, {}


def scheduled_venv(schedules: list[list[tuple[int, bool]]], rewards: list[list[float]] | None = None) -> DummyVecEnv:
    rewards = rewards or [[1.0]] * len(schedules)
    return DummyVecEnv([lambda i=i: ScheduledFrames(i, schedules[i], rewards[i]) for i in range(len(schedules))])


schedule = st.lists(st.tuples(st.integers(1, 9), st.booleans()), min_size=1, max_size=4)
schedules = st.integers(1, 3).flatmap(lambda n: st.lists(schedule, min_size=n, max_size=n))
# SB3's VecEnvs hold rewards in float32: beyond 3.4e38 a reward is infinite before any wrapper sees it.
extreme = st.one_of(
    st.floats(-10, 10),
    st.floats(-1e37, 1e37),
    st.sampled_from([0.0, -0.0, 1e-45, -1e-300, 1e37, -1e37, 3e38]),
)


# -- frame stack ---------------------------------------------------------------------------------------------------


class ReferenceStack:
    """One env's frame stack written out: a list of the episode's frames, padded in front at reset."""

    def __init__(self, n_stack: int, padding: str) -> None:
        self.n_stack, self.padding = n_stack, padding
        self.frames: list[np.ndarray] = []

    def reset(self, first: np.ndarray) -> np.ndarray:
        pad = first if self.padding == "reset" else np.zeros_like(first)
        self.frames = [pad] * (self.n_stack - 1) + [first]
        return self.stack()

    def step(self, new: np.ndarray) -> np.ndarray:
        self.frames.append(new)
        return self.stack()

    def stack(self) -> np.ndarray:
        return np.concatenate(self.frames[-self.n_stack :], axis=0)


@BOUNDED
@given(
    schedules=schedules,
    n_stack=st.integers(1, 4),
    padding=st.sampled_from(["reset", "zeros"]),
    steps=st.integers(1, 40),
)
def test_frame_stack_matches_the_reference_through_resets(schedules, n_stack, padding, steps):
    venv = VecPaddedFrameStack(scheduled_venv(schedules), n_stack, padding=padding)
    references = [ReferenceStack(n_stack, padding) for _ in schedules]
    episodes = [0] * len(schedules)
    obs = venv.reset()
    for i, reference in enumerate(references):
        np.testing.assert_array_equal(obs[i], reference.reset(frame(i, 0, 0)))
    t = [0] * len(schedules)
    for _ in range(steps):
        obs, _, dones, infos = venv.step(np.zeros((len(schedules), 2), np.float32))
        for i, reference in enumerate(references):
            t[i] += 1
            expected = reference.step(frame(i, episodes[i], t[i]))
            if dones[i]:
                np.testing.assert_array_equal(infos[i]["terminal_observation"], expected)
                length, truncate = schedules[i][episodes[i] % len(schedules[i])]
                assert t[i] == length and infos[i]["TimeLimit.truncated"] == truncate
                episodes[i], t[i] = episodes[i] + 1, 0
                expected = reference.reset(frame(i, episodes[i], 0))
            np.testing.assert_array_equal(obs[i], expected)


def test_frame_stack_refuses_what_it_would_stack_wrongly():
    with pytest.raises(ValueError, match="n_stack must be a positive int"):
        VecPaddedFrameStack(scheduled_venv([[(3, False)]]), 0)
    channel_last_space = spaces.Box(0, 255, (*FRAME[1:], FRAME[0]), np.uint8)

    def channel_last_env() -> gym.Env:
        env = ScheduledFrames(0, [(3, False)], [1.0])
        return gym.wrappers.TransformObservation(env, lambda o: o.transpose(1, 2, 0), channel_last_space)

    channel_last = DummyVecEnv([channel_last_env])
    with pytest.raises(ValueError, match="channel-last: wrap the VecEnv in SB3's VecTransposeImage"):
        VecPaddedFrameStack(channel_last, 3)


# -- reward scaling ------------------------------------------------------------------------------------------------


def pooled_scale(returns: list[float], epsilon: float = 1e-8, bound: float = 5.0) -> float:
    """The divisor of docs/recipe.md, Reward scaling, from the closed-form pooled moments of a prior (count 1e-4,
    mean 0, var 1) and every return so far: ``max(sqrt(var_G + eps), max|G| / bound)``."""
    g = np.asarray(returns, dtype=np.float64)
    count = 1e-4 + len(g)
    mean = g.sum() / count
    var = (1e-4 * (1.0 + mean**2) + np.sum((g - mean) ** 2)) / count
    return max(float(np.sqrt(var + epsilon)), float(np.max(np.abs(g))) / bound)


@pytest.mark.filterwarnings("error::RuntimeWarning")  # an overflow on the way is a wrong result
@BOUNDED
@given(
    schedules=schedules,
    rewards=st.lists(st.lists(extreme, min_size=1, max_size=6), min_size=3, max_size=3),
    gamma=st.sampled_from([0.0, 0.5, 0.95, 0.99, 1.0]),
    steps=st.integers(1, 30),
)
def test_return_scaling_matches_the_closed_form_statistics(schedules, rewards, gamma, steps):
    venv = VecReturnScaling(scheduled_venv(schedules, rewards), gamma=gamma)
    venv.reset()
    returns, seen = np.zeros(len(schedules)), []
    for _ in range(steps):
        _, scaled, dones, _ = venv.step(np.zeros((len(schedules), 2), np.float32))
        raw = venv.get_original_reward()
        returns = gamma * returns + raw
        seen.extend(returns)
        scale = pooled_scale(seen)
        assert venv.reward_scale == pytest.approx(scale, rel=1e-6)
        np.testing.assert_allclose(scaled, (raw.astype(np.float64) / scale).astype(np.float32), rtol=1e-5)
        returns[dones] = 0.0


class Float64Rewards(VecEnvWrapper):
    """Hands on float64 rewards from a list (cycled), as ``SubprocVecEnv`` (``np.stack`` of the workers') does;
    ``DummyVecEnv`` holds them in float32, where anything beyond 3.4e38 is already infinite."""

    def __init__(self, venv: VecEnv, rewards: list[float]) -> None:
        super().__init__(venv)
        self.rewards, self.steps = rewards, 0

    def reset(self) -> np.ndarray:
        return self.venv.reset()

    def step_wait(self) -> tuple:
        obs, _, dones, infos = self.venv.step_wait()
        reward = self.rewards[self.steps % len(self.rewards)]
        self.steps += 1
        return obs, np.full(self.num_envs, reward, dtype=np.float64), dones, infos


@pytest.mark.filterwarnings("ignore:overflow encountered in cast")
@BOUNDED
@given(
    good=st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=5),
    bad=st.sampled_from([np.nan, np.inf, -np.inf, 1e39, -1e300, 2e154]),
    float32_env=st.booleans(),
)
def test_return_scaling_refuses_non_finite_and_overflowing_rewards_without_touching_its_statistics(
    good, bad, float32_env
):
    assume(float32_env or bad != 1e39)  # representable in float64, and its square too
    if float32_env:
        venv = VecReturnScaling(scheduled_venv([[(50, False)]], [[*good, bad]]), gamma=0.99)
    else:
        venv = VecReturnScaling(Float64Rewards(scheduled_venv([[(50, False)]]), [*good, bad]), gamma=0.99)
    venv.reset()
    for _ in good:
        venv.step(np.zeros((1, 2), np.float32))
    before = copy.deepcopy((vars(venv.ret_rms), venv.returns))
    finite = np.isfinite(np.float32(bad) if float32_env else bad)
    with pytest.raises(ValueError, match="overflow the return statistics" if finite else "rewards must be finite"):
        venv.step(np.zeros((1, 2), np.float32))
    assert_same_statistics(before, (vars(venv.ret_rms), venv.returns))


def assert_same_statistics(before: tuple[dict, np.ndarray], after: tuple[dict, np.ndarray]) -> None:
    assert before[0].keys() == after[0].keys()
    for key in before[0]:
        np.testing.assert_array_equal(before[0][key], after[0][key], err_msg=key)
    np.testing.assert_array_equal(before[1], after[1])


# -- replay buffer -------------------------------------------------------------------------------------------------


def record(venv: Any, steps: int) -> list[tuple]:
    """``steps`` transitions of uniform random actions (:func:`record_transitions`)."""
    rng = np.random.default_rng(0)
    actions = (rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32) for _ in range(steps))
    return record_transitions(venv, actions)


def corruptions(transition: tuple, rng: np.random.Generator) -> list[tuple[str, tuple]]:
    """Each element of a transition made wrong in one way: (what, the bad transition)."""
    obs, next_obs, action, reward, done, infos = transition
    n_envs = len(reward)
    return [
        ("obs shape", (obs[:, :-1], next_obs, action, reward, done, infos)),
        ("obs dtype", (obs + rng.random(obs.shape) * 0.5, next_obs, action, reward, done, infos)),
        ("next_obs dtype", (obs, next_obs.astype(np.int64) + 300, action, reward, done, infos)),
        ("not shifted", (obs, np.roll(next_obs, 1, axis=0) if n_envs > 1 else 255 - next_obs, *transition[2:])),
        ("action shape", (obs, next_obs, action[:, :1], reward, done, infos)),
        ("reward shape", (obs, next_obs, action, reward[:, None], done, infos)),
        ("reward overflows float32", (obs, next_obs, action, np.full(n_envs, 1e39), done, infos)),
        ("done shape", (obs, next_obs, action, reward, np.append(done, True), infos)),
        ("infos length", (obs, next_obs, action, reward, done, [*infos, {}])),
        ("infos not dicts", (obs, next_obs, action, reward, done, [None] * n_envs)),
        ("action strings", (obs, next_obs, np.full(action.shape, "a"), reward, done, infos)),
        ("done strings", (obs, next_obs, action, reward, np.full(done.shape, "yes"), infos)),
    ]


@BOUNDED
@given(
    schedules=schedules,
    n_stack=st.integers(1, 3),
    padding=st.sampled_from(["reset", "zeros"]),
    n_steps=st.integers(1, 4),
    capacity=st.integers(1, 12),
    steps=st.integers(0, 30),
    hostile=st.lists(st.integers(0, 11), max_size=6),
    seed=st.integers(0, 2**16),
)
def test_buffer_matches_the_nstep_reference_and_refused_inputs_change_nothing(
    schedules, n_stack, padding, n_steps, capacity, steps, hostile, seed
):
    venv = VecPaddedFrameStack(scheduled_venv(schedules), n_stack, padding=padding)
    n_envs = venv.num_envs
    args = (capacity * n_envs, venv.observation_space, venv.action_space)
    kwargs = dict(n_envs=n_envs, n_steps=n_steps, gamma=0.9, handle_timeout_termination=True)
    ours = FrameStackReplayBuffer(*args, n_stack=n_stack, channels_order="first", **kwargs)
    reference = NStepReplayBuffer(*args, **kwargs)
    rng = np.random.default_rng(seed)
    transitions = record(venv, steps)
    for step, transition in enumerate(transitions):
        for index in hostile if step % 4 == 0 else []:
            what, bad = corruptions(transition, rng)[index]
            if what == "not shifted" and n_stack == 1:
                continue  # single frames: any next_obs continues any obs
            before = copy.deepcopy(vars(ours))
            with pytest.raises((ValueError, TypeError)) as error:
                ours.add(*bad)
            assert len(str(error.value)) > 40, f"{what}: unclear error {error.value!r}"
            assert_unchanged(before, vars(ours), what)
        ours.add(*transition)
        reference.add(*transition)

    if not transitions:
        with pytest.raises(ValueError, match="empty"):
            ours.sample(4)
        return
    # Batches larger than the data, at the same random indices: the same samples.
    for batch_size in (1, 3 * reference.size() + 1):
        np.random.seed(seed)
        mine = ours.sample(batch_size)
        np.random.seed(seed)
        theirs = reference.sample(batch_size)
        assert mine.observations.shape[0] == batch_size
        for name in mine._fields:
            np.testing.assert_array_equal(getattr(mine, name).numpy(), getattr(theirs, name).numpy(), err_msg=name)


def assert_unchanged(before: dict[str, Any], after: dict[str, Any], what: str) -> None:
    assert before.keys() == after.keys(), what
    for key, value in before.items():
        other = after[key]
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, other, err_msg=f"{what} changed {key}")
        elif hasattr(value, "__dict__") and not isinstance(value, (type, spaces.Space)):
            assert_unchanged(vars(value), vars(other), f"{what}: {key}")
        elif not isinstance(value, spaces.Space):
            assert value == other, f"{what} changed {key}"


def test_sampling_an_empty_buffer_or_a_bad_batch_size_is_a_clear_error():
    space = spaces.Box(0, 255, (9, 10, 11), np.uint8)
    buffer = FrameStackReplayBuffer(10, space, spaces.Box(-1, 1, (2,)), n_stack=3)
    with pytest.raises(ValueError, match="empty FrameStackReplayBuffer"):
        buffer.sample(4)
    transition = record(VecPaddedFrameStack(scheduled_venv([[(5, False)]]), 3), 1)[0]
    buffer.add(*transition)
    for batch_size in (0, -1, 2.5):
        with pytest.raises(ValueError, match="batch_size must be a positive int"):
            buffer.sample(batch_size)
