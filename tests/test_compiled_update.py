"""``VSimbaSAC(compile="update")`` (sb3_vsimba.compiled_update) against the eager update it replaces.

Most tests run the captured step without the compiler (:func:`uncompiled`: the same ``torch.func`` gradients, the
same functional Adam on the optimisers' states, the same static buffers and random draws), which takes seconds; one
test traces it with ``torch.compile`` on the ``aot_eager`` backend (dynamo and AOTAutograd: one graph, no recompile),
and a slow one compiles it with inductor, as users run it, for the dispatch counts and the 50-update comparison.
The reference is always the eager ``VSimbaSAC.train`` on the same seed: both draw the same random numbers in the same
order, so they differ by float rounding only.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import importlib.util
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from helpers import DictImageEnv, RandomImageEnv, record_transitions
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack
from torch.profiler import ProfilerActivity, profile

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.augmentations import random_shift, shift_images
from sb3_vsimba.baselines import DrQv2Policy
from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.compiled_update import CapturedUpdate
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.policies import squashed_gaussian

REPO = Path(__file__).resolve().parents[1]
#: Small heads for the V-Simba policies (the encoder keeps its paper's layers).
SMALL = dict(actor_hidden_dim=16, critic_hidden_dim=32, action_embed_dim=8)
#: Small DrQ-v2 / IMPALA predictors.
SMALL_BASELINE = dict(trunk_dim=8, hidden_dim=16)
#: Frames of 16 pixels a side: the V-Simba encoder takes 15 at least.
FRAME = (3, 16, 16)
LEARNING_STARTS = 20
#: torch.compile's own switch for the backend of every graph: dynamo and AOTAutograd without inductor's code generation.
AOT_EAGER = ">=0:aot_eager"


@pytest.fixture(autouse=True)
def one_thread(one_torch_thread):
    """One intra-op thread: the same reduction order in both runs, and no contention on a busy machine."""


@contextlib.contextmanager
def uncompiled() -> Iterator[None]:
    """``compile="update"`` without the compiler: ``torch.compile`` is the identity and the captured step runs as
    Python, with ``torch.compiler.is_compiling()`` true inside it as when it is traced (the encoder takes the path the
    compiler sees, the capturable Adam skips its eager-only device check)."""
    original = CapturedUpdate._gradient_step

    def step(self: CapturedUpdate, *args: Any) -> th.Tensor:
        with pytest.MonkeyPatch.context() as inside:
            inside.setattr(th.compiler, "is_compiling", lambda: True)
            return original(self, *args)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(th, "compile", lambda model=None, **kwargs: model)
        patch.setattr(CapturedUpdate, "_gradient_step", step)
        yield


def tiny(compile: bool | str = False, policy: Any = "CnnPolicy", env: Any = None, **kwargs: Any) -> VSimbaSAC:
    """A small model on 16x16 frames whose learn() starts updating after ``LEARNING_STARTS`` steps."""
    baseline = isinstance(policy, type) and issubclass(policy, DrQv2Policy)
    policy_kwargs = dict(SMALL_BASELINE if baseline else SMALL)
    policy_kwargs.update(kwargs.pop("policy_kwargs", {}))
    settings = dict(buffer_size=200, learning_starts=LEARNING_STARTS, batch_size=8, seed=0)
    settings.update(kwargs)
    env = RandomImageEnv(shape=FRAME) if env is None else env() if callable(env) else env
    chunk_samples = settings.pop("chunk_samples", None)
    model = VSimbaSAC(policy, env, compile=compile, policy_kwargs=policy_kwargs, **settings)
    if chunk_samples is not None:  # the encoder's CPU batch chunks, as many samples each
        encoder = model.critic.features_extractor
        encoder.cpu_chunk_bytes = chunk_samples * encoder._largest_map * 4
    return model


def stacked_env(episode_length: int = 20) -> VecFrameStack:
    """Three stacked 16x16 frames: VSimbaSAC stores them in a FrameStackReplayBuffer."""
    return VecFrameStack(DummyVecEnv([lambda: RandomImageEnv(FRAME, episode_length=episode_length)]), 3, "first")


def logged(model: VSimbaSAC) -> dict[str, float]:
    """The update's logged values (the blindness check logs on its own schedule, the same in both modes)."""
    return {k: v for k, v in model.logger.name_to_value.items() if k.startswith("train/") and "blind" not in k}


def assert_mostly_close(pairs: list[tuple[th.Tensor, th.Tensor]], atol: float, bound: float, what: str) -> None:
    """Over all ``(got, want)`` pairs: all but 0.1% of the elements within ``atol`` (float rounding), and every one
    within ``bound``.

    Why two tolerances: Adam divides each gradient element by its running RMS, so an element whose gradient is
    nearly 0, and so mostly rounding error, still moves by up to about ``lr`` per step, in a direction the rounding
    decides. Two runs that differ by rounding differ there by a fraction of ``lr`` per step; everywhere else they
    agree to rounding.
    """
    diff = th.cat([(got.double() - want.double()).abs().flatten() for got, want in pairs])
    assert diff.max() <= bound, f"{what}: {diff.max():.3g} > {bound:.3g}"
    assert th.quantile(diff, 0.999) <= atol, f"{what}: {th.quantile(diff, 0.999):.3g} > {atol:.3g} (99.9%)"


def assert_same_training(
    eager: VSimbaSAC, captured: VSimbaSAC, atol: float = 2e-6, log_rel: float | None = 1e-4, moments: float = 1e-2
) -> None:
    """Parameters with the temperature (``atol``), and each optimiser's moments (``moments``, relative to each
    tensor's largest; looser: a moment of an element whose gradient is mostly rounding error is mostly rounding
    error too) agree as :func:`assert_mostly_close` says; the same state entries and step counts; the logged values
    within ``log_rel`` (``None``: not compared)."""
    assert captured._n_updates == eager._n_updates > 0
    lr = max(group["lr"] for group in eager.critic.optimizer.param_groups)
    want, got = eager.get_parameters(), captured.get_parameters()
    assert want.keys() == got.keys()
    pairs = [(got["policy"][key], want["policy"][key]) for key in want["policy"]]
    if eager.log_ent_coef is not None:
        pairs.append((captured.log_ent_coef, eager.log_ent_coef))
    assert_mostly_close(pairs, atol, max(atol, eager._n_updates * lr / 5), "parameters")
    for name in ("actor.optimizer", "critic.optimizer", "ent_coef_optimizer"):
        if name not in want:
            continue
        want_state, got_state = want[name]["state"], got[name]["state"]
        assert got_state.keys() == want_state.keys(), name
        scaled = []
        for index, state in want_state.items():
            assert got_state[index].keys() == state.keys()
            assert got_state[index]["step"].device == state["step"].device
            assert th.equal(got_state[index]["step"], state["step"])
            for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                if key in state:
                    scale = state[key].abs().max().clamp_min(1e-30)
                    scaled.append((got_state[index][key] / scale, state[key] / scale))
        assert_mostly_close(scaled, moments, 1.0, f"{name} moments")
    if log_rel is not None:
        want_logs, got_logs = logged(eager), logged(captured)
        assert got_logs.keys() == want_logs.keys()
        assert got_logs == pytest.approx(want_logs, rel=log_rel, abs=log_rel / 10)


def train_both(make: Callable[[bool | str], VSimbaSAC], steps: int) -> tuple[VSimbaSAC, VSimbaSAC]:
    eager = make(False)
    eager.learn(LEARNING_STARTS + steps)
    with uncompiled():
        captured = make("update")
        assert isinstance(captured._captured, CapturedUpdate)
        captured.learn(LEARNING_STARTS + steps)
    return eager, captured


# --- the random numbers drawn into buffers ---------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(5, 9, 16, 16), (3, 3, 15, 17)])
def test_shift_images_is_random_shift(shape):
    """The captured step's shifts (``random_`` into its long buffers, then ``- pad``) are ``random_shift``'s draw."""
    images = th.randint(0, 256, shape, dtype=th.uint8)
    th.manual_seed(3)
    want = random_shift(images, 4)
    th.manual_seed(3)
    shifts = th.empty(shape[0], 2, dtype=th.long).random_(0, 9)  # the captured step's draw
    assert th.equal(shift_images(images, shifts - 4), want)


def test_squashed_gaussian_is_the_actor_sampling():
    """The captured step's noise (``normal_`` into a buffer shaped like the actions) is the actor's draw."""
    model = tiny()
    features = 3 * th.randn(64, model.policy.encoder.features_dim)
    th.manual_seed(1)
    want_actions, want_log_prob = model.actor.action_log_prob_from_features(features)
    th.manual_seed(1)
    mean, log_std = model.actor.dist_params(features)
    noise = th.empty_like(mean).normal_()
    actions, log_prob = squashed_gaussian(mean, log_std, noise, model.actor.action_dist.epsilon)
    assert th.equal(actions, want_actions) and th.equal(log_prob, want_log_prob)


# --- the captured step computes the eager step ---------------------------------------------------------------------

#: Configurations of the algorithm (the policies are the compile column of tests/test_config_matrix.py).
CONFIGS: dict[str, dict[str, Any]] = {
    "paper": {},
    "mse critic, two heads": dict(policy_kwargs=dict(critic_type="mse", n_critics=2)),
    "actor's own encoder": dict(policy_kwargs=dict(share_features_extractor=False)),
    "fixed temperature": dict(ent_coef=0.05),
    "target_update_interval=2": dict(target_update_interval=2, train_freq=2, gradient_steps=2),
    "n_steps=1": dict(n_steps=1),
    "AMSGrad": dict(policy_kwargs=dict(optimizer_kwargs=dict(amsgrad=True, weight_decay=1e-2, fused=True))),
    "Adam with L2 weight decay": dict(
        policy_kwargs=dict(optimizer_class=th.optim.Adam, optimizer_kwargs=dict(weight_decay=1e-2))
    ),
    "no augmentation": dict(image_pad=0),
    "encoder in CPU chunks": dict(chunk_samples=6),
    "learning-rate schedule": dict(learning_rate=lambda progress: 1e-3 * progress),
    "frames as tensors": dict(env=lambda: stacked_env(), replay_buffer_kwargs=dict(storage_device="cpu")),
    "prefetched batches, frames as tensors": dict(
        env=lambda: stacked_env(), replay_buffer_kwargs=dict(storage_device="cpu"), prefetch=True, train_freq=2
    ),
}


@pytest.mark.parametrize("config", list(CONFIGS))
def test_captured_step_is_the_eager_step(config):
    eager, captured = train_both(lambda compile: tiny(compile, **CONFIGS[config]), steps=6)
    assert_same_training(eager, captured)
    # 8 samples: eager in chunks of 6, the captured step of 3
    assert captured._captured._encoder_chunks == (3 if "chunks" in config else 1)


def test_the_encoder_runs_in_chunks_only_where_the_eager_one_does():
    """Chunks of half the eager encoder's size where it chunks the batch; one chunk where it runs the whole batch at
    once: a batch within its chunk size, or chunks off (``cpu_chunk_bytes=0``, as on a GPU)."""
    with uncompiled():
        model = tiny("update", chunk_samples=4)
    observations = th.zeros((8, *FRAME), dtype=th.uint8)
    assert model._captured._chunks(observations) == 4
    encoder = model.critic.features_extractor
    for samples in (8, 0):
        encoder.cpu_chunk_bytes = samples * encoder._largest_map * 4
        assert model._captured._chunks(observations) == 1, samples


def test_vector_observations_without_n_step_discounts():
    """MlpPolicy with SB3's ReplayBuffer (``n_steps=1``): batches without discounts (``gamma`` stands in)."""
    eager, captured = train_both(lambda compile: tiny(compile, "MlpPolicy", gym.make("Pendulum-v1"), n_steps=1), 6)
    assert eager.replay_buffer.sample(2).discounts is None
    assert_same_training(eager, captured)


#: An env for each policy of the compile column of tests/test_config_matrix.py.
POLICY_ENVS: dict[str, Callable[[], gym.Env]] = {
    "CnnPolicy": lambda: RandomImageEnv(shape=FRAME),
    "MlpPolicy": lambda: gym.make("Pendulum-v1"),
    "MultiInputPolicy": DictImageEnv,
    "DrQv2Policy": lambda: RandomImageEnv(shape=FRAME),
    "ImpalaPolicy": lambda: RandomImageEnv(shape=(3, 32, 32)),
}


def captured_matches_eager(policy: type) -> None:
    """The compile column of tests/test_config_matrix.py: ``policy`` trains the same under both modes."""
    eager, captured = train_both(lambda compile: tiny(compile, policy, POLICY_ENVS[policy.__name__]()), steps=4)
    assert_same_training(eager, captured)


def test_frames_are_gathered_into_the_static_buffers():
    """With frames stored as tensors the replay buffer gathers each batch's stacks into the step's static buffers
    (no copy of the pixels), and the batches are those of a plain ``sample``."""
    venv = stacked_env(episode_length=7)
    space, actions = venv.observation_space, venv.action_space
    stored, plain = (FrameStackReplayBuffer(64, space, actions, storage_device=d) for d in ("cpu", None))
    for transition in record_transitions(venv, [np.zeros((1, 2), np.float32)] * 30):
        for buffer in (stored, plain):
            buffer.add(*transition)
    out = tuple(th.zeros(8, *space.shape, dtype=th.uint8) for _ in range(2))
    np.random.seed(5)
    with stored.gathering_into(*out):
        gathered = stored.sample(8)
    np.random.seed(5)
    want = plain.sample(8)
    assert [gathered.observations.data_ptr(), gathered.next_observations.data_ptr()] == [t.data_ptr() for t in out]
    assert th.equal(gathered.observations, want.observations)
    assert th.equal(gathered.next_observations, want.next_observations)
    np.random.seed(5)
    with stored.gathering_into(*(t[:4] for t in out)):
        other = stored.sample(8)  # tensors of another batch size: sampled as usual
    assert other.observations.data_ptr() != out[0].data_ptr() and th.equal(other.observations, want.observations)

    with uncompiled():
        model = tiny("update", env=stacked_env(), replay_buffer_kwargs=dict(storage_device="cpu"))
        model.learn(LEARNING_STARTS + 3)
    static = model._captured.static_observations()
    with model._captured._gathering(1):
        sampled = model.replay_buffer.sample(8)
    assert [sampled.observations.data_ptr(), sampled.next_observations.data_ptr()] == [t.data_ptr() for t in static]


@pytest.mark.parametrize("train_freq", [1, 2])
def test_frames_are_gathered_unless_a_thread_prefetches(train_freq, monkeypatch):
    """With ``prefetch=True`` and one gradient step per ``train()`` call (the paper's setting), ``replay_batches``
    runs no background thread, and the frames are gathered into the static buffers; with two gradient steps a
    thread samples them ahead, into batches of their own that the step copies."""
    with uncompiled():
        stored = dict(env=stacked_env(), replay_buffer_kwargs=dict(storage_device="cpu"))
        model = tiny("update", prefetch=True, train_freq=train_freq, **stored)
        model.learn(LEARNING_STARTS + 2)  # the static buffers are allocated at the first step
        sample, sampled = model.replay_buffer.sample, []

        def recorded(*args: Any, **kwargs: Any) -> Any:
            batch = sample(*args, **kwargs)
            sampled.append(batch.observations.data_ptr())
            return batch

        monkeypatch.setattr(model.replay_buffer, "sample", recorded)
        model.learn(4, reset_num_timesteps=False)
    static = model._captured.static_observations()[0].data_ptr()
    assert len(sampled) == 4 and all((pointer == static) == (train_freq == 1) for pointer in sampled)


# --- one graph, on the compiler ------------------------------------------------------------------------------------


@th._dynamo.config.patch(debug_backend_override=AOT_EAGER)
def test_traced_step_is_one_graph_without_recompiles():
    """Dynamo traces the step whole (``fullgraph=True``: a graph break would raise), once: learning rates, ``tau``
    and ``target_entropy`` are tensor values, changed without a trace; another batch size traces once more, and no
    more. The traced step (``aot_eager`` runs its graph as operators) reads the host once per ``train()`` call, as
    :func:`assert_one_host_read` counts."""
    counters = th._dynamo.utils.counters

    def make(compile: bool | str) -> VSimbaSAC:
        return tiny(compile, learning_rate=lambda progress: 1e-3 * progress)

    eager = make(False)
    eager.learn(LEARNING_STARTS + 6)
    captured = make("update")  # the compile probe is compiled here
    graphs = counters["stats"]["unique_graphs"]
    captured.learn(LEARNING_STARTS + 6)
    assert counters["stats"]["unique_graphs"] == graphs + 1
    assert not counters["graph_break"]
    lrs = [group["lr"] for opt in captured._captured._optimizers() for group in opt.param_groups]
    assert lrs == pytest.approx([lr.item() for group in captured._captured._lrs for lr in group])
    assert lrs[0] == pytest.approx(1e-3 * captured._current_progress_remaining)
    assert_same_training(eager, captured)
    for _ in range(2):
        captured.train(gradient_steps=2, batch_size=4)
        captured.tau, captured.target_entropy = 2 * captured.tau, captured.target_entropy + 1
    assert_one_host_read(lambda: captured.train(gradient_steps=8, batch_size=4))
    assert counters["stats"]["unique_graphs"] == graphs + 2


# --- no host synchronisation -----------------------------------------------------------------------------------------

#: Tensor methods that read a value to the host (on a GPU: wait for the device).
HOST_READS = ("item", "tolist", "numpy", "cpu", "__bool__", "__float__", "__int__", "__index__")
#: Operators that read a value to the host, whoever calls them (C++ included).
SYNC_OPS = ("aten::_local_scalar_dense", "aten::item", "aten::is_nonzero", "aten::nonzero", "aten::unique")


def assert_one_host_read(train: Callable[[], None]) -> None:
    """``train`` reads the host once, for its logged values (``.cpu().tolist()``). On a CPU no call waits, so what
    is counted is what would wait on a GPU: the tensor methods that read values and the operators behind them, in
    Python or C++."""
    calls: list[str] = []
    with pytest.MonkeyPatch.context() as patch:
        for name in HOST_READS:
            original = getattr(th.Tensor, name)

            def counted(self, *args, _name=name, _original=original, **kwargs):
                calls.append(_name)
                return _original(self, *args, **kwargs)

            patch.setattr(th.Tensor, name, counted)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            train()
    assert calls == ["cpu", "tolist"]
    assert [e.name for e in prof.events() if e.name in SYNC_OPS and not in_fused_adam(e)] == []


@pytest.mark.parametrize("compile", [False, True, "update"])
@th._dynamo.config.patch(debug_backend_override=AOT_EAGER)
def test_gradient_steps_do_not_synchronise(compile):
    """``train(gradient_steps=8)`` reads the host once (:func:`assert_one_host_read`) in every mode: with
    ``compile=True`` in the compiled graphs too (``aot_eager`` runs them as operators); ``compile="update"`` runs its
    step uncompiled here, the same operators in Python (traced, it is counted in
    test_traced_step_is_one_graph_without_recompiles)."""
    with uncompiled() if compile == "update" else contextlib.nullcontext():
        model = tiny(compile)
        model.learn(LEARNING_STARTS + 2)  # compiled; the blindness check (every 10k updates) has run
        assert_one_host_read(lambda: model.train(gradient_steps=8, batch_size=8))


def in_fused_adam(event: Any) -> bool:
    """Whether the event is inside a fused Adam(W) step, whose CPU kernel reads each step count (a CPU tensor) with
    ``item()``: no wait on a CPU, and its CUDA kernel reads them on the device."""
    parent = event.cpu_parent
    while parent is not None and not parent.name.startswith(("aten::_fused_adam_", "aten::_fused_adamw_")):
        parent = parent.cpu_parent
    return parent is not None


def test_non_finite_values_stop_training_from_the_one_read(monkeypatch):
    with uncompiled():
        model = tiny("update")
        model.learn(LEARNING_STARTS + 2)
        sample = model.replay_buffer.sample

        def poisoned(*args: Any, **kwargs: Any) -> Any:
            batch = sample(*args, **kwargs)
            return batch._replace(rewards=th.full_like(batch.rewards, math.nan))

        monkeypatch.setattr(model.replay_buffer, "sample", poisoned)
        with pytest.raises(FloatingPointError, match="critic_loss"):
            model.train(gradient_steps=2, batch_size=8)


# --- refusals, fallback, saving -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(use_sde=True), r"does not capture gSDE \(use_sde=True\).*Pass use_sde=False, or use compile=True"),
        (
            dict(policy_kwargs=dict(optimizer_class=th.optim.RAdam)),
            r"this model has a RAdam: pass policy_kwargs=dict\(optimizer_class=th.optim.AdamW\)",
        ),
    ],
)
def test_what_is_not_captured_is_refused(kwargs, message):
    with pytest.raises(InvalidValueError, match=message):
        tiny("update", **kwargs)


@pytest.mark.parametrize("value", ["fast", 1.0, None])
def test_compile_takes_bools_and_update(value):
    with pytest.raises(InvalidValueError, match=r"compile must be False \(eager\), True .* or 'update'"):
        tiny(value)


def test_falls_back_to_eager_with_a_warning(monkeypatch):
    def unavailable(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("no compiler toolchain")

    monkeypatch.setattr(th, "compile", unavailable)
    with pytest.warns(UserWarning, match=r"compile='update'\): torch.compile does not work .*no compiler toolchain"):
        model = tiny("update")
    assert model._captured is None
    model.learn(LEARNING_STARTS + 2)
    assert model._n_updates == 2


def test_saved_models_and_optimiser_states_are_those_of_eager_mode(tmp_path):
    """A captured run saves what an eager run saves (its optimiser states are the optimisers' own), and a model
    saved by either mode goes on in the other as it would have gone on in its own."""
    eager, captured = train_both(tiny, steps=4)
    captured.save(tmp_path / "captured")
    eager.save(tmp_path / "eager")
    env = RandomImageEnv(shape=FRAME)
    to_eager = VSimbaSAC.load(tmp_path / "captured", env=env, compile=False)
    assert to_eager._captured is None
    assert_same_training(captured, to_eager, atol=0.0, log_rel=None)  # saved and loaded as they were
    with uncompiled():
        to_captured = VSimbaSAC.load(tmp_path / "eager", env=env, compile="update")
        assert isinstance(to_captured._captured, CapturedUpdate)
        buffer = eager.replay_buffer
        batch = buffer.sample(8)
        buffer.sample = lambda *args, **kwargs: batch
        for model in (eager, to_captured, captured, to_eager):
            model.set_logger(configure(None, []))
            model.replay_buffer = buffer
            th.manual_seed(9)
            model.train(gradient_steps=2, batch_size=8)
    assert_same_training(eager, to_captured)
    assert_same_training(captured, to_eager)


def stand_in_graphs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """``CapturedUpdate._record`` replaced by a stand-in for a CUDA graph, for the graph path on a CPU; returns the
    timesteps at which it recorded.

    It keeps what a CUDA graph keeps. It replays the step on the tensors it was recorded with: a graph reads their
    addresses, so their contents are live but a tensor replaced since is not seen. And every Python value the step
    read is frozen at the recording, as the kernels' scalar arguments are in a graph: for each replay, the attributes
    of the model, of the ``CapturedUpdate``, of the policy's modules and of the action distribution are set back to
    what they were when it recorded (and restored after it)."""
    recordings: list[int] = []

    def record(self: CapturedUpdate, args: tuple[Any, ...]) -> tuple[Any, th.Tensor]:
        recordings.append(self.model.num_timesteps)
        objects = [self.model, self, self.model.actor.action_dist, *self.model.policy.modules()]
        recorded = [(obj, dict(vars(obj))) for obj in objects]
        output = th.empty(len(self.log_keys))

        def replay() -> None:
            live = [(obj, dict(vars(obj))) for obj in objects]
            try:
                for obj, attributes in recorded:
                    vars(obj).clear()
                    vars(obj).update(attributes)
                with th.no_grad():
                    output.copy_(self._step(*args))
            finally:
                for obj, attributes in live:
                    vars(obj).clear()
                    vars(obj).update(attributes)

        return SimpleNamespace(replay=replay), output

    monkeypatch.setattr(CapturedUpdate, "_record", record)
    return recordings


def settings_of(model: VSimbaSAC) -> list[list[dict[str, Any]]]:
    """Each optimiser's param groups without their parameters."""
    optimizers = [model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    return [[{k: v for k, v in group.items() if k != "params"} for group in o.param_groups] for o in optimizers]


def test_the_graph_path_leaves_the_optimiser_groups_as_built(tmp_path, monkeypatch):
    """The graph path (:func:`stand_in_graphs`) steps groups that are neither fused nor capturable (a foreach AdamW)
    with the functional Adam in its capturable form and leaves the groups as they were built, so a model saved there
    trains on in eager mode on a CPU. The control: a group made capturable, as the graph path did on CUDA before,
    is saved so, and eager Adam refuses it on a CPU at the first step."""
    stand_in_graphs(monkeypatch)
    foreach = dict(policy_kwargs=dict(optimizer_kwargs=dict(weight_decay=1e-2, fused=False)))
    with uncompiled():
        model = tiny("update", **foreach)
        model._captured.use_graph = True
        built = settings_of(model)
        model.learn(LEARNING_STARTS + 4)
    assert model._captured._graphs and settings_of(model) == built
    assert not any(group["capturable"] or group["fused"] for groups in built for group in groups)
    env = RandomImageEnv(shape=FRAME)
    for name, make_capturable in (("as built", False), ("capturable", True)):
        if make_capturable:
            for group in model.critic.optimizer.param_groups:
                group["capturable"] = True
        model.save(tmp_path / name)
        loaded = VSimbaSAC.load(tmp_path / name, env=env, compile=False)
        loaded.set_logger(configure(None, []))
        loaded.replay_buffer = model.replay_buffer
        with pytest.raises(AssertionError, match="capturable=True") if make_capturable else contextlib.nullcontext():
            loaded.train(gradient_steps=2, batch_size=8)
        assert loaded._n_updates == (4 if make_capturable else 6)


def test_recording_waits_for_the_prefetch_and_a_failed_one_falls_back(monkeypatch):
    """``CapturedUpdate._record`` itself, with ``torch.cuda``'s graph calls replaced by a capture that CUDA refuses:
    it captures in ``capture_error_mode="thread_local"`` once the prefetch thread has sampled its batch (none is
    being sampled beside it), and ``learn()`` goes on with a warning, the compiled step without graphs, as eager mode
    trains."""
    sampling, captures = threading.Event(), []

    class RefusedCapture:
        def __init__(self, graph: Any, pool: Any = None, stream: Any = None, capture_error_mode: str = "global"):
            captures.append(dict(mode=capture_error_mode, sampling=sampling.is_set()))

        def __enter__(self) -> None:
            raise RuntimeError("CUDA error: operation not permitted when stream is capturing")

        def __exit__(self, *args: Any) -> None:
            return None

    for name, stand_in in dict(
        graph=RefusedCapture, CUDAGraph=object, graph_pool_handle=lambda: None, Stream=lambda device=None: None
    ).items():
        monkeypatch.setattr(th.cuda, name, stand_in)
    monkeypatch.setattr(th.cuda, "stream", lambda stream: contextlib.nullcontext())
    runs = []
    for compile in (False, "update"):
        with uncompiled():
            model = tiny(compile, prefetch=True, train_freq=2)  # two gradient steps per call: prefetched
            sample = model.replay_buffer.sample

            def slow(*args: Any, _sample: Callable[..., Any] = sample, **kwargs: Any) -> Any:
                if threading.current_thread() is threading.main_thread():
                    return _sample(*args, **kwargs)
                sampling.set()
                time.sleep(0.2)
                try:
                    return _sample(*args, **kwargs)
                finally:
                    sampling.clear()

            monkeypatch.setattr(model.replay_buffer, "sample", slow)
            if compile:
                model._captured.use_graph = True
            refused = r"could not be recorded as a CUDA graph \(RuntimeError: CUDA error: operation not permitted"
            with pytest.warns(UserWarning, match=refused) if compile else contextlib.nullcontext():
                model.learn(LEARNING_STARTS + 8)
        runs.append(model)
    assert captures == [dict(mode="thread_local", sampling=False)]  # at the third step, then never again
    assert runs[1]._captured._graph_failed and not runs[1]._captured._graphs
    assert_same_training(*runs)


def test_the_graph_path_gathers_its_inputs_once_per_train_call(monkeypatch):
    """The optimisers' state tensors and settings, and the addresses the graphs read, are gathered once per
    ``train()`` call, not at every gradient step (within a call only the steps touch them)."""
    stand_in_graphs(monkeypatch)
    calls: list[str] = []
    for name in ("_group_states", "_configs"):
        original = getattr(CapturedUpdate, name)
        monkeypatch.setattr(CapturedUpdate, name, lambda self, _o=original, _n=name: calls.append(_n) or _o(self))
    with uncompiled():
        model = tiny("update")
        model._captured.use_graph = True
        model.learn(LEARNING_STARTS + 3)
        calls.clear()
        tensors = len(model._captured._graph_addresses)
        data_ptr, reads = th.Tensor.data_ptr, []
        monkeypatch.setattr(th.Tensor, "data_ptr", lambda self: reads.append(1) or data_ptr(self))
        model.train(gradient_steps=4, batch_size=8)
    assert calls == ["_group_states", "_configs"] and model._captured._graphs
    assert len(reads) < tensors + 4 * 20  # one address per tensor, and the batch's own checks at every step


def test_cuda_graph_path_replays_static_tensors(monkeypatch):
    """The CUDA-graph logic on a CPU, with the stand-in graphs of :func:`stand_in_graphs`: after the warm-up steps
    every step is a replay of the static buffers, new optimiser state tensors (``load_state_dict``) are recorded
    anew after new warm-up steps, and the run is the eager one."""
    recordings = stand_in_graphs(monkeypatch)
    settings = dict(target_update_interval=2, train_freq=2, gradient_steps=2)
    runs = []
    for compile in (False, "update"):  # one after the other: each run seeds torch's RNG when it is built
        with uncompiled():
            model = tiny(compile, **settings)
            if compile:
                model._captured.use_graph = True
            model.learn(LEARNING_STARTS + 8)
            if compile:  # two variants of the step, with and without the target update, at the third train()
                assert recordings == [LEARNING_STARTS + 6] * 2
            model.critic.optimizer.load_state_dict(copy.deepcopy(model.critic.optimizer.state_dict()))
            model.learn(8, reset_num_timesteps=False)
        runs.append(model)
    assert recordings == [LEARNING_STARTS + 6] * 2 + [LEARNING_STARTS + 14] * 2  # new state tensors: recorded again
    assert_same_training(*runs)


def change_tau_and_target_entropy(model: VSimbaSAC) -> None:
    model.tau, model.target_entropy = 0.5, 2.0


def replace_fixed_ent_coef(model: VSimbaSAC) -> None:
    model.ent_coef_tensor = th.tensor(0.5, device=model.device)


def change_gamma(model: VSimbaSAC) -> None:
    model.gamma = 0.5


def change_image_pad(pad: int) -> Callable[[VSimbaSAC], None]:
    return lambda model: setattr(model, "image_pad", pad)


def change_betas(model: VSimbaSAC) -> None:
    model.critic.optimizer.param_groups[0]["betas"] = (0.5, 0.9)


#: Values of the model that its gradient step reads, changed between ``train()`` calls: the settings, the change and
#: the timesteps of the recordings (the values of tensors are replayed; the constants of the trace record anew).
CHANGED_BETWEEN_CALLS: dict[str, tuple[dict[str, Any], Callable[[VSimbaSAC], None], list[int]]] = {
    "tau and target_entropy": ({}, change_tau_and_target_entropy, [LEARNING_STARTS + 3]),
    "a fixed ent_coef, replaced": (dict(ent_coef=0.05), replace_fixed_ent_coef, [LEARNING_STARTS + 3]),
    "gamma, batches without discounts": (
        dict(policy="MlpPolicy", env=lambda: gym.make("Pendulum-v1"), n_steps=1),
        change_gamma,
        [LEARNING_STARTS + 3],
    ),
    "image_pad": ({}, change_image_pad(2), [LEARNING_STARTS + 3, LEARNING_STARTS + 7]),
    "image_pad=0": ({}, change_image_pad(0), [LEARNING_STARTS + 3, LEARNING_STARTS + 7]),
    "an optimiser's betas": ({}, change_betas, [LEARNING_STARTS + 3, LEARNING_STARTS + 7]),
}


@pytest.mark.parametrize("case", list(CHANGED_BETWEEN_CALLS))
def test_values_changed_between_train_calls_reach_the_recorded_graphs(case, monkeypatch):
    """A CUDA graph recorded before a change of ``tau``, ``target_entropy``, a fixed ``ent_coef`` (a new tensor) or
    ``gamma`` (the discount of batches without n-step discounts) replays the step with the new values, as eager mode
    uses them (:func:`stand_in_graphs` would replay the values it recorded); a new ``image_pad`` or optimiser setting
    is recorded anew after its warm-up steps."""
    settings, change, recorded = CHANGED_BETWEEN_CALLS[case]
    recordings = stand_in_graphs(monkeypatch)
    runs = []
    for compile in (False, "update"):
        with uncompiled():
            model = tiny(compile, **settings)
            if compile:
                model._captured.use_graph = True
            model.learn(LEARNING_STARTS + 4)  # two warm-up steps, then recorded and replayed
            change(model)
            model.learn(4, reset_num_timesteps=False)
        runs.append(model)
    assert recordings == recorded  # the steps after the warm-up replays
    assert_same_training(*runs)


def test_an_input_normalisation_switched_in_place_is_traced_and_recorded_again(monkeypatch):
    """Moved to frames where its choice is blind (a paper env's colour frames, then the same env in gray), a model
    switches its input normalisation in place before its next update (the guards). The step traced and recorded as
    CUDA graphs before computes the old one: it is traced and recorded again (:func:`stand_in_graphs`), and the
    switched model trains as the eager one does."""
    from test_input_normalization import Grayscale, paper_env

    recordings = stand_in_graphs(monkeypatch)
    runs = []
    for compile in (False, "update"):
        with uncompiled():
            settings = dict(buffer_size=200, batch_size=8, learning_starts=LEARNING_STARTS, seed=0, compile=compile)
            model = VSimbaSAC("CnnPolicy", paper_env(), policy_kwargs=SMALL, **settings)
            assert model.policy_kwargs["input_normalization"] == "channel"
            if compile:
                model._captured.use_graph = True
            model.learn(LEARNING_STARTS + 4)
            traced = model._captured
            model.set_env(paper_env(Grayscale, keep_channels=True))
            with pytest.warns(UserWarning, match="near-gray"):
                model.learn(4, reset_num_timesteps=False)
            assert model.policy_kwargs["input_normalization"] == "frame"
        if compile:
            assert model._captured is traced and recordings[-1] > LEARNING_STARTS + 4, recordings
        runs.append(model)
    assert_same_training(*runs)


# --- gpu_check.sh ---------------------------------------------------------------------------------------------------


def load_benchmark(name: str) -> Any:
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_check_runs_on_a_cpu(tmp_path):
    """``benchmarks/gpu_check.sh --cpu``: every part of the device check, with tiny sizes, on the compiler's
    ``aot_eager`` backend (inductor's code generation takes minutes here): a row per update mode and one for
    ``learn()`` on the paper's cartpole, with consistent figures, and the table."""
    env = {**os.environ, "PYTHON": sys.executable, "TORCH_COMPILE_OVERRIDE_BACKENDS": AOT_EAGER, "OMP_NUM_THREADS": "1"}
    command = ["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--cpu", str(tmp_path)]
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "gpu_check.csv").open()))
    updates = {row["mode"]: row for row in rows if row["part"] == "updates"}
    assert list(updates) == ["eager", 'compile="update"', "compile=True"]
    for mode, row in updates.items():
        assert float(row["updates_per_s"]) == pytest.approx(1e3 / float(row["ms_per_update"]), rel=1e-3), mode
        assert row["obs_shape"] == "(9, 16, 16)" and row["batch"] == "8"
    assert float(updates['compile="update"']["regions"]) == 1 <= float(updates["compile=True"]["regions"])
    assert float(updates['compile="update"']["aten_outside"]) <= 50 < float(updates["eager"]["aten_outside"])
    (learned,) = [row for row in rows if row["part"] == "learn"]
    env_steps = float(learned["env_steps_per_s"])
    assert env_steps == pytest.approx(2 * float(learned["agent_steps_per_s"]), rel=1e-3)  # action repeat 2
    assert float(learned["hours_per_1M_env_steps"]) == pytest.approx(1e6 / env_steps / 3600, rel=1e-3)
    assert (
        learned["paper_hours"] == "4.8" and "cartpole-swingup" in learned["mode"] and "compile=False" in learned["mode"]
    )
    assert 3 <= float(learned["measured_s"]) < 10
    assert re.fullmatch(
        r"\d+ agent steps in 3 s, after \d+ s of set-up \(5 updates, compiling included\)", learned["note"]
    )
    table = (tmp_path / "gpu_check.md").read_text()
    assert table in result.stdout and table.count("\n| updates |") == 3 and "\n| learn |" in table
    assert re.search(r"gpu_check: \d+ s of the 420 s budget", result.stdout)


def gpu_check_part(part: str, csv_path: Path, end: float, *args: str, driver: str = "") -> subprocess.Popen:
    """``benchmarks/gpu_check.py PART --cpu`` in a process of its own, ``driver`` run first (to stand in for code)."""
    code = f"import sys; sys.path.insert(0, {str(REPO / 'benchmarks')!r})\n{driver}\nimport gpu_check; gpu_check.main()"
    command = [sys.executable, "-c", code, part, "--cpu", "--device", "cpu", "--threads", "1", "--csv", str(csv_path)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [*command, "--end", str(end), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def test_gpu_check_parts_stop_themselves_at_their_end(tmp_path):
    """A part still busy at its end (here a mode whose build outlasts it, as a long compile would) stops itself
    then, with a row for the mode it was in and one for each mode it did not reach."""
    slow_build = (
        "import time, update_speed\n"
        "update_speed.sb3_update = lambda *args, **kwargs: time.sleep(300)"  # a build (a compile) longer than the part
    )
    csv_path, start = tmp_path / "rows.csv", time.time()
    process = gpu_check_part("updates", csv_path, start + 12, driver=slow_build)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 3 and time.time() - start < 30, output
    notes = {row["mode"]: row["note"] for row in csv.DictReader(csv_path.open())}
    assert list(notes) == list(load_benchmark("gpu_check").MODES)
    assert re.fullmatch(
        r"stopped \(its time ended\) while building it, \d+ s into the mode: not measured", notes["eager"]
    )
    assert notes["compile=True"] == "not run: the part stopped before it (its time ended)" == notes['compile="update"']


def test_gpu_check_learn_part_writes_its_window_at_sigterm(tmp_path):
    """Stopped by SIGTERM (a timeout's) during its timed window, the learn part writes the env steps/s and hours per
    1M env steps of the window so far, and says that it was stopped, before it exits."""
    csv_path = tmp_path / "rows.csv"
    asked = ("--learn-compile", "eager", "--seconds", "600")
    process = gpu_check_part("learn", csv_path, time.time() + 120, *asked)
    for line in process.stdout:  # the part ends itself by its end, so this loop ends
        if line.startswith("learn: timing"):
            break
    time.sleep(3)
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 3, output
    (row,) = csv.DictReader(csv_path.open())
    env_steps = float(row["env_steps_per_s"])
    assert 2.5 < float(row["measured_s"]) < 30 and env_steps > 0, row
    assert float(row["hours_per_1M_env_steps"]) == pytest.approx(1e6 / env_steps / 3600, rel=1e-3)
    assert "agent steps in" in row["note"] and "(of the 600 s asked: stopped, SIGTERM)" in row["note"]


def test_gpu_check_clock_measures_its_window_until_the_end():
    """The learn part's clock starts after the warm-up updates and ends learn() at its window or at its end,
    whichever is first; the row says how long it measured, of what was asked."""
    clock_class = load_benchmark("gpu_check").Clock
    model = SimpleNamespace(_n_updates=0, num_timesteps=0)
    clock = clock_class(warm=2, seconds=600, end=time.time() + 0.3, env_repeat=2)
    assert clock.row()["note"].startswith("nothing measured: stopped (its time ended) before its random steps")
    steps = 0
    while clock.on_step(model):
        model.num_timesteps += 1
        model._n_updates = max(0, model.num_timesteps - 10)
        steps += 1
        time.sleep(0.001)
    row = clock.row()
    assert 0 < row["measured_s"] < 0.3 and row["env_steps_per_s"] == pytest.approx(2 * row["agent_steps_per_s"])
    assert row["agent_steps_per_s"] == pytest.approx(clock.steps / clock.elapsed)
    assert "(of the 600 s asked: stopped, its time ended)" in row["note"]
    short = clock_class(warm=0, seconds=0.05, end=time.time() + 60)
    while short.on_step(model):
        model.num_timesteps += 1
    assert short.elapsed >= 0.05 and "asked" not in short.row()["note"]


@pytest.mark.slow
def test_inductor_update_counts_and_agreement_with_eager():
    """The captured step as users run it (inductor): at most 8 compiled-region calls and 50 top-level aten calls
    outside them per gradient step; after 50 updates within the tolerance of docs/guide/speed.md ("Compiled
    updates") of the eager run; the same seed twice gives the same parameters."""
    counts = load_benchmark("update_speed").dispatches
    eager = tiny()
    eager.learn(LEARNING_STARTS + 50)
    runs = []
    for _ in range(2):
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)  # a fallback to eager would make this test vacuous
            model = tiny("update")
        model.learn(LEARNING_STARTS + 50)
        runs.append(model)
    assert_same_training(eager, runs[0], atol=1e-4, log_rel=1e-2, moments=0.1)
    for a, b in zip(runs[0].policy.state_dict().values(), runs[1].policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    step = counts(lambda: runs[0].train(gradient_steps=1, batch_size=8), th.device("cpu"), steps=3)
    assert step["regions"] <= 8 and step["aten_outside"] <= 50, step
