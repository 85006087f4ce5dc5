"""The replay-buffer choice as one table (docs/guide/replay.md, "Which buffer"): observation kind x
``optimize_memory_usage`` x ``handle_timeout_termination`` x ``n_steps``.

Every cell builds ``VSimbaSAC`` on a small env whose episodes end by time limits and by terminations, collects the same
transitions into the buffer VSimbaSAC chose and into SB3's own ``ReplayBuffer`` / ``NStepReplayBuffer`` /
``DictReplayBuffer`` (full storage, the cell's time-limit handling), and compares the two batches for every stored
row: observations, actions, n-step returns, discounts and ``dones``. A truncated transition bootstraps (its ``dones``
is 0) exactly where the table says. A refused cell checks that the error names the fix.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba import VecPaddedFrameStack, VSimbaSAC
from sb3_vsimba.buffers import FrameStackReplayBuffer, MemoryEfficientNStepReplayBuffer
from sb3_vsimba.errors import InvalidValueError

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
    pytest.mark.filterwarnings("ignore:SB3 has no n-step replay buffer for Dict"),
]

TINY_POLICY = dict(critic_hidden_dim=16, critic_num_blocks=1, actor_hidden_dim=8, action_embed_dim=8)
STEPS = 40
#: Episode lengths in turn; odd ones end at the time limit (truncated), even ones in a termination.
LENGTHS = (5, 4, 7, 6)
GAMMA = 0.9


class TimeLimitedEnv(gym.Env):
    """Observations that tell every step apart (a vector, a 16x16 RGB frame, or both in a ``Dict``); episodes of
    :data:`LENGTHS` steps, the odd ones truncated by the time limit (as every DMC episode), the even ones terminated;
    rewards ``1 + t / 10``."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        vector = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        image = spaces.Box(0, 255, (3, 16, 16), np.uint8)
        self.observation_space = {"vector": vector, "dict": spaces.Dict(image=image, vector=vector)}.get(kind, image)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.episode, self.t = -1, 0

    def _obs(self):
        vector = np.array([self.episode, self.t, self.np_random.normal()], np.float32)
        image = self.np_random.integers(0, 256, (3, 16, 16), dtype=np.uint8)
        return {"vector": vector, "dict": {"image": image, "vector": vector}}.get(self.kind, image)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        length = LENGTHS[self.episode % len(LENGTHS)]
        end = self.t >= length
        return self._obs(), 1.0 + self.t / 10, end and length % 2 == 0, end and length % 2 == 1, {}


KINDS = ("vector", "image", "frame stack", "Dict")
POLICIES = {"vector": "MlpPolicy", "image": "CnnPolicy", "frame stack": "CnnPolicy", "Dict": "MultiInputPolicy"}


def make_env(kind: str):
    venv = DummyVecEnv([lambda: TimeLimitedEnv({"frame stack": "image", "Dict": "dict"}.get(kind, kind))])
    venv.seed(0)
    return VecPaddedFrameStack(venv, 2) if kind == "frame stack" else venv


@dataclass(frozen=True)
class Cell:
    kind: str
    optimize_memory_usage: bool
    handle_timeout_termination: bool
    n_steps: int

    @property
    def refusal(self) -> str | None:
        """What the error says, for a refused cell."""
        if not self.optimize_memory_usage or self.kind == "frame stack":
            return None
        if self.kind == "Dict":
            return "DictReplayBuffer.* does not support it. Pass optimize_memory_usage=False"
        if self.handle_timeout_termination:
            return r"pass replay_buffer_kwargs=dict\(handle_timeout_termination=False\)"
        return None

    @property
    def buffer_class(self) -> type:
        if self.kind == "frame stack":
            return FrameStackReplayBuffer
        if self.kind == "Dict":
            return DictReplayBuffer
        if self.optimize_memory_usage:
            return MemoryEfficientNStepReplayBuffer if self.n_steps > 1 else ReplayBuffer
        return NStepReplayBuffer if self.n_steps > 1 else ReplayBuffer

    @property
    def bootstraps(self) -> bool:
        """Whether a time-limit truncation bootstraps: the frame stacks' buffer handles time limits even under the
        documented ``optimize_memory_usage`` recipe, the others follow ``handle_timeout_termination`` as in SB3."""
        return self.handle_timeout_termination or (self.kind == "frame stack" and self.optimize_memory_usage)

    @property
    def effective_n_steps(self) -> int:
        return 1 if self.kind == "Dict" else self.n_steps  # SB3 has no n-step Dict buffer


CELLS = [Cell(*values) for values in itertools.product(KINDS, (False, True), (True, False), (1, 3))]


def build(cell: Cell) -> VSimbaSAC:
    return VSimbaSAC(
        POLICIES[cell.kind],
        make_env(cell.kind),
        buffer_size=STEPS + 8,
        learning_starts=10 * STEPS,  # collection only
        batch_size=8,
        gamma=GAMMA,
        n_steps=cell.n_steps,
        optimize_memory_usage=cell.optimize_memory_usage,
        replay_buffer_kwargs=dict(handle_timeout_termination=cell.handle_timeout_termination),
        reward_scaling=False,
        image_pad=0,
        policy_kwargs=TINY_POLICY,
        seed=0,
        device="cpu",
    )


def reference_buffer(model: VSimbaSAC, cell: Cell) -> ReplayBuffer:
    """SB3's own buffer for the cell: full storage of both observations, the cell's time-limit handling."""
    args = (model.buffer_size, model.observation_space, model.action_space)
    kwargs = dict(device="cpu", n_envs=1, handle_timeout_termination=cell.bootstraps)
    if cell.kind == "Dict":
        return DictReplayBuffer(*args, **kwargs)
    if cell.effective_n_steps > 1:
        return NStepReplayBuffer(*args, **kwargs, n_steps=cell.n_steps, gamma=GAMMA)
    return ReplayBuffer(*args, **kwargs)


def collect(model: VSimbaSAC, reference: ReplayBuffer) -> list[bool]:
    """``learn()`` with every transition also added to ``reference``; the truncation flag of each stored row."""
    truncated: list[bool] = []
    add = model.replay_buffer.add

    def add_both(obs, next_obs, action, reward, done, infos):
        add(obs, next_obs, action, reward, done, infos)
        reference.add(obs, next_obs, action, reward, done, infos)
        truncated.append(bool(infos[0].get("TimeLimit.truncated", False)))

    model.replay_buffer.add = add_both  # type: ignore[method-assign]
    model.learn(STEPS)
    return truncated


def flat(tensors) -> list[th.Tensor]:
    return list(tensors.values()) if isinstance(tensors, dict) else [tensors]


def run_cell(cell: Cell) -> str:
    """Check one cell; ``"accepts"`` or ``"refuses"``."""
    if cell.refusal is not None:
        with pytest.raises(InvalidValueError, match=cell.refusal):
            build(cell)
        return "refuses"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = build(cell)
    messages = [str(w.message) for w in caught]
    dropped = cell.kind == "frame stack" and cell.optimize_memory_usage and not cell.handle_timeout_termination
    assert any("handle_timeout_termination=False" in m and "is dropped" in m for m in messages) is dropped
    buffer = model.replay_buffer
    assert type(buffer) is cell.buffer_class
    assert buffer.handle_timeout_termination is cell.bootstraps
    assert getattr(buffer, "n_steps", 1) == cell.effective_n_steps
    reference = reference_buffer(model, cell)
    truncated = collect(model, reference)
    assert sum(truncated) >= 3 and len(truncated) == STEPS  # both kinds of episode end were stored
    rows = np.arange(STEPS)
    ours, theirs = buffer._get_samples(rows, env=None), reference._get_samples(rows, env=None)
    # The memory-saving variants read a row's next observation from the following row: at an episode end that is the
    # next episode's first observation, which the target ignores (dones = 1, SB3's own behaviour). Elsewhere the next
    # observations are those stored.
    used = (theirs.dones[:, 0] == 0) if cell.optimize_memory_usage else th.ones(STEPS, dtype=th.bool)
    for name in ("observations", "next_observations", "actions", "rewards", "dones"):
        for a, b in zip(flat(getattr(ours, name)), flat(getattr(theirs, name)), strict=True):
            if name == "next_observations":
                a, b = a[used], b[used]
            assert th.allclose(a.float(), b.float()), (cell, name)
    if cell.effective_n_steps > 1:
        assert th.allclose(ours.discounts, theirs.discounts)
    dones = ours.dones[:, 0].numpy()
    # The bootstrapping itself: a time-limit truncation's dones is 0 exactly when the cell bootstraps.
    assert (dones[np.array(truncated)] == (0.0 if cell.bootstraps else 1.0)).all(), cell
    return "accepts"


def test_buffer_matrix(capsys):
    """Every cell of the table; the counts are printed for docs/guide/replay.md."""
    outcomes = {cell: run_cell(cell) for cell in CELLS}
    accepted = sum(outcome == "accepts" for outcome in outcomes.values())
    refused = len(outcomes) - accepted
    with capsys.disabled():
        print(f"\nbuffer matrix: {len(outcomes)} cells, {accepted} accept, {refused} refuse")
    assert (len(outcomes), accepted, refused) == (32, 24, 8)


def test_the_documented_memory_recipe_bootstraps_at_time_limits_on_frame_stacks():
    """The reproduction: a frame-stacked env whose every episode ends at its time limit (as DMC's), with
    ``optimize_memory_usage=True`` and ``handle_timeout_termination=False`` as the SB3 recipe says: every truncated
    transition still bootstraps, the n-step windows stop at the episode ends."""

    class AlwaysTimeLimited(TimeLimitedEnv):
        def step(self, action):
            obs, reward, _, _, info = super().step(action)
            return obs, reward, False, self.t >= 5, info

    venv = VecPaddedFrameStack(DummyVecEnv([lambda: AlwaysTimeLimited("image")]), 3)
    with pytest.warns(UserWarning, match="handle_timeout_termination=False .* is dropped"):
        model = VSimbaSAC(
            "CnnPolicy",
            venv,
            buffer_size=64,
            learning_starts=1_000,
            optimize_memory_usage=True,
            replay_buffer_kwargs=dict(handle_timeout_termination=False),
            policy_kwargs=TINY_POLICY,
            reward_scaling=False,
            gamma=GAMMA,
            device="cpu",
        )
    model.learn(30)
    batch = model.replay_buffer._get_samples(np.arange(30), env=None)
    assert (batch.dones == 0).all()
    # Rows 2 and 3 of each 5-step episode: their 3-step windows are cut at the truncation (gamma^3, gamma^2).
    np.testing.assert_allclose(batch.discounts[:5, 0].numpy(), [GAMMA**3] * 3 + [GAMMA**2, GAMMA], rtol=1e-6)
