"""make_vsimba_env's wrapper stack on real envs, and the discount heuristic against its formula."""

import os
import signal
import subprocess
import sys
import threading
import time

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from sb3_vsimba.env_util import SignalSafeSubprocVecEnv, VSimbaEnv, heuristic_discount, make_vsimba_env
from sb3_vsimba.envs import SUITES
from sb3_vsimba.vec_env import VecPaddedFrameStack, VecReturnScaling


def test_heuristic_discount_is_the_clipped_formula():
    for length in range(1, 3000):
        assert heuristic_discount(length) == min(max(1.0 - 5.0 / length, 0.95), 0.995)
    assert heuristic_discount(np.int64(500)) == pytest.approx(0.99)


@pytest.mark.parametrize(("suite", "gamma"), [("dmc", 0.99), ("metaworld", 0.98), ("adroit", 0.95)])
def test_the_suites_discounts_are_the_recipes(suite, gamma):
    assert heuristic_discount(SUITES[suite].episode_length(action_repeat=2)) == pytest.approx(gamma)


@pytest.mark.parametrize("length", [0, -3, 2.5, True])
def test_heuristic_discount_rejects_a_non_positive_length(length):
    with pytest.raises(ValueError, match="positive number of agent steps"):
        heuristic_discount(length)


def test_dmc_stack_order_padding_and_seeding():
    result = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", n_envs=2, seed=3)
    assert isinstance(result, VSimbaEnv)
    venv, gamma = result
    assert gamma == pytest.approx(0.99) and venv.gamma == gamma
    assert isinstance(venv, VecReturnScaling)
    assert isinstance(venv.venv, VecPaddedFrameStack) and venv.venv.padding == "reset"
    assert isinstance(venv.venv.venv, DummyVecEnv) and all(isinstance(env, Monitor) for env in venv.venv.venv.envs)
    assert venv.observation_space == gym.spaces.Box(0, 255, (9, 84, 84), np.uint8)
    observations = venv.reset()
    for env_index in range(2):
        single = gym.make("vsimba/dmc-cartpole-swingup-v0")
        reset_frame, _ = single.reset(seed=3 + env_index)
        np.testing.assert_array_equal(observations[env_index], np.concatenate([reset_frame] * 3))
        single.close()
    again = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", n_envs=2, seed=3).venv
    np.testing.assert_array_equal(again.reset(), observations)
    other = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", n_envs=2, seed=4).venv
    assert not np.array_equal(other.reset(), observations)
    for env in (venv, again, other):
        env.close()


def test_monitor_records_raw_returns_summed_over_the_repeat_and_agent_step_lengths():
    from dm_control import suite

    venv, gamma = make_vsimba_env(
        "vsimba/dmc-cartpole-balance-v0", seed=0, env_kwargs={"action_repeat": 9, "image_size": 16}
    )
    assert gamma == heuristic_discount(112)  # ceil(1000 / 9) agent steps
    twin = suite.load("cartpole", "balance", task_kwargs={"random": 0})
    twin.reset()
    venv.reset()
    rng = np.random.default_rng(0)
    raw_total, twin_total, scaled_total, done, steps = 0.0, 0.0, 0.0, False, 0
    while not done:
        action = rng.uniform(-1, 1, size=(1, 1)).astype(np.float32)
        _, scaled, dones, infos = venv.step(action)
        raw_total += float(venv.get_original_reward()[0])
        scaled_total += float(scaled[0])
        for _ in range(9):
            timestep = twin.step(action[0])
            twin_total += timestep.reward
            if timestep.last():
                break
        done, steps = bool(dones[0]), steps + 1
    episode = infos[0]["episode"]
    assert episode["l"] == steps == 112 and timestep.last()
    assert episode["r"] == pytest.approx(raw_total, abs=1e-5) and raw_total == pytest.approx(twin_total, rel=1e-5)
    assert scaled_total != pytest.approx(raw_total)  # the policy's rewards are scaled, Monitor's are not
    venv.close()


def test_metaworld_zero_padding_success_logging_and_discount():
    venv, gamma = make_vsimba_env("vsimba/metaworld-reach-sparse-v0", seed=0, env_kwargs={"image_size": 32})
    assert gamma == pytest.approx(0.98)
    assert venv.venv.padding == "zeros"
    monitor = venv.venv.venv.envs[0]
    assert isinstance(monitor, Monitor) and monitor.info_keywords == ("is_success",)
    observations = venv.reset()
    assert not observations[0, :6].any() and observations[0, 6:].any()
    venv.close()


def test_options_gamma_reward_scaling_and_frame_stack():
    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", gamma=0.9, env_kwargs={"image_size": 32})
    assert gamma == 0.9 and venv.gamma == 0.9
    venv.close()
    venv, _ = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", frame_stack=1, reward_scaling=False)
    assert isinstance(venv, DummyVecEnv) and venv.observation_space.shape == (3, 84, 84)
    venv.close()


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="Did you mean: vsimba/dmc-cartpole-swingup-v0"):
        make_vsimba_env("vsimba/dmc-cartpol-swingup-v0")
    with pytest.raises(ValueError, match="frame_stack must be a positive int"):
        make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", frame_stack=0)
    with pytest.raises(ValueError, match="action_repeat must be a positive int"):
        make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", env_kwargs={"action_repeat": 0})


def test_subprocess_envs_render_the_same_pixels_in_parallel():
    kwargs = {"n_envs": 2, "seed": 0, "env_kwargs": {"image_size": 32}}
    parallel, _ = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", vec_env_cls=SubprocVecEnv, **kwargs)
    local, _ = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", **kwargs)
    np.testing.assert_array_equal(parallel.reset(), local.reset())
    for action in np.random.default_rng(0).uniform(-1, 1, size=(3, 2, 1)).astype(np.float32):
        parallel_step, local_step = parallel.step(action), local.step(action)
        np.testing.assert_array_equal(parallel_step[0], local_step[0])
        # DummyVecEnv buffers rewards as float32, SubprocVecEnv as float64: equal up to float32 rounding
        np.testing.assert_allclose(parallel_step[1], local_step[1], rtol=1e-6)
    assert isinstance(parallel.unwrapped, SignalSafeSubprocVecEnv)  # what SubprocVecEnv becomes here
    parallel.close()
    local.close()


def _pendulums(cls: type[SubprocVecEnv]) -> SubprocVecEnv:
    return cls([lambda: gym.make("Pendulum-v1") for _ in range(2)])


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGUSR1, signal.SIGINT], ids=lambda s: s.name)
def test_signal_safe_workers_survive_the_job_wide_signals_that_kill_sb3_s_workers(signum):
    """A scheduler signals every process of a job: SB3's SubprocVecEnv workers die of it (the trainer then fails at
    its next step), SignalSafeSubprocVecEnv's ignore it and step on until the trainer closes them. A shell without
    job control starts a background job with SIGINT ignored, and SB3's workers inherit that: there they survive
    SIGINT too."""
    inherited_ignore = signum == signal.SIGINT and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    for cls, survives in ((SubprocVecEnv, inherited_ignore), (SignalSafeSubprocVecEnv, True)):
        venv = _pendulums(cls)
        venv.seed(0)
        venv.reset()
        for process in venv.processes:
            os.kill(process.pid, signum)
        deadline = time.monotonic() + (1 if survives else 30)
        while time.monotonic() < deadline and all(process.is_alive() for process in venv.processes):
            time.sleep(0.05)
        assert all(process.is_alive() for process in venv.processes) == survives, cls.__name__
        if survives:
            observations, *_ = venv.step(np.zeros((2, 1), dtype=np.float32))
            assert observations.shape == (2, 3)
            venv.close()
            assert not any(process.is_alive() for process in venv.processes)
        else:
            for process in venv.processes:
                process.join()


@pytest.mark.parametrize("failure", ["a step half read", "a dead worker"])
def test_close_ends_every_worker_after_a_failed_step(failure):
    """SB3's close hangs for ever where a step was interrupted after some replies were read (it reads every reply
    first), and stops at a dead worker with the others open; these workers ignore SIGTERM, so nothing else would
    end them."""
    venv = _pendulums(SignalSafeSubprocVecEnv)
    venv.reset()
    if failure == "a step half read":
        venv.step_async(np.zeros((2, 1), dtype=np.float32))
        venv.remotes[0].recv()  # then the signal, or an error, interrupted step_wait
    else:
        venv.processes[0].kill()
        venv.processes[0].join()
    closing = threading.Thread(target=venv.close, daemon=True)
    closing.start()
    closing.join(60)
    alive = [process for process in venv.processes if process.is_alive()]
    for process in alive:
        process.kill()
    assert not closing.is_alive() and not alive and venv.closed


def test_an_open_signal_safe_env_does_not_hang_the_interpreter_s_exit():
    """At exit multiprocessing ends the daemonic workers with SIGTERM and waits for them, which these ignore: the
    env is closed before that."""
    script = (
        "import gymnasium as gym\n"
        "from sb3_vsimba.env_util import SignalSafeSubprocVecEnv\n"
        "venv = SignalSafeSubprocVecEnv([lambda: gym.make('Pendulum-v1')])\n"
        "venv.reset()\n"
        "print('open', flush=True)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout == "open\n", done.stderr
