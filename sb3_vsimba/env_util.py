"""Build the paper's training VecEnv for a V-Simba id, and the discount heuristic (docs/recipe.md, Environment
pipeline and Discount heuristic)."""

import atexit
import contextlib
import signal
import weakref
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecCheckNan, VecEnv

from sb3_vsimba.envs.registration import ACTION_REPEAT, suite_info
from sb3_vsimba.vec_env import VecPaddedFrameStack, VecReturnScaling

#: The signals that env worker processes ignore: the scheduler's preemption signals and the terminal's Ctrl-C.
WORKER_IGNORED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)
#: Seconds :meth:`SignalSafeSubprocVecEnv.close` waits for each worker to end before it kills it.
CLOSE_TIMEOUT = 10.0


class _IgnoringSignals:
    """An env factory that first makes the process it runs in (a worker) ignore :data:`WORKER_IGNORED_SIGNALS`.

    :param env_fn: the factory of the env
    """

    def __init__(self, env_fn: Callable[[], gym.Env]) -> None:
        self.env_fn = env_fn

    def __call__(self) -> gym.Env:
        for signum in WORKER_IGNORED_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)
        return self.env_fn()


class SignalSafeSubprocVecEnv(SubprocVecEnv):
    """SB3's ``SubprocVecEnv`` whose worker processes ignore ``SIGTERM``, ``SIGUSR1`` and ``SIGINT``.

    A cluster scheduler preempts a job by signalling every process of it (Slurm's preemption and ``scancel``, a
    Kubernetes pod's end): workers that die on the signal end the run at its next step, before the training
    process, which handles it, has written its checkpoint (:mod:`sb3_vsimba.checkpoints.preemption`). These workers
    leave the decision to the training process and end when it closes them, or when it dies (their pipe closes).
    The signals are ignored from the first line a worker runs: one that arrives in the milliseconds before (as
    the worker starts) still ends it. They are not held back while the workers start: a ``forkserver`` started then
    would hold them back from every later worker, SB3's ``SubprocVecEnv``'s too. An env still open when the
    interpreter exits is closed then (multiprocessing would end its workers with ``SIGTERM``, which they ignore).
    ``make_vsimba_env`` and ``sb3-vsimba train --vec-env subproc`` use it for ``SubprocVecEnv``.

    :param env_fns: the env factories, one per worker
    :param start_method: ``multiprocessing`` start method, as for ``SubprocVecEnv``
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]], start_method: str | None = None) -> None:
        super().__init__([_IgnoringSignals(env_fn) for env_fn in env_fns], start_method)
        if not _OPEN.registered:
            # Registered after multiprocessing's own exit handler, so it runs first: that handler ends the daemonic
            # workers with SIGTERM, which these ignore, and would then wait for them for ever.
            atexit.register(_close_at_exit)
            _OPEN.registered = True
        _OPEN.add(self)

    def close(self) -> None:
        """SB3's ``close`` without its two ways to hang, which matter here: these workers ignore ``SIGTERM``, so
        nothing else would end them. SB3 first reads every worker's pending step reply (for ever, where a ``step``
        interrupted by a signal or an error had read some already) and stops at the first dead worker (an env's
        error) with the others still open. Here each worker is sent ``close`` (an unread reply does not matter),
        waited for at most :data:`CLOSE_TIMEOUT` s, then killed."""
        if self.closed:
            return
        for remote in self.remotes:
            with contextlib.suppress(OSError):  # a worker that died already
                remote.send(("close", None))
        for process in self.processes:
            process.join(CLOSE_TIMEOUT)
            if process.is_alive():
                process.kill()
                process.join()
        for remote in self.remotes:
            remote.close()
        self.waiting = False
        self.closed = True


class _OpenEnvs(weakref.WeakSet):
    """The :class:`SignalSafeSubprocVecEnv` objects alive, closed at the interpreter's exit if still open."""

    registered = False


_OPEN = _OpenEnvs()


def _close_at_exit() -> None:
    for venv in list(_OPEN):
        if not venv.closed:
            venv.close()


def heuristic_discount(episode_length: int) -> float:
    """TD-MPC2's discount heuristic: ``clip(1 - 5 / L, 0.95, 0.995)``.

    DMC (L = 500 agent steps) gives 0.99, Meta-World (250) 0.98, Adroit (100) 0.95.

    :param episode_length: episode length ``L`` in agent steps (after action repeat)
    :return: the discount ``gamma``
    """
    if isinstance(episode_length, bool) or not isinstance(episode_length, (int, np.integer)) or episode_length < 1:
        raise ValueError(f"episode_length must be a positive number of agent steps, got {episode_length!r}")
    return float(np.clip(1.0 - 5.0 / episode_length, 0.95, 0.995))


class VSimbaEnv(NamedTuple):
    """What :func:`make_vsimba_env` returns; unpack it as ``venv, gamma = make_vsimba_env(...)``.

    :param venv: the wrapped VecEnv
    :param gamma: the discount to train with: the one given, else :func:`heuristic_discount` of
        the suite's episode length (also the discount of the reward scaling's return)
    """

    venv: VecEnv
    gamma: float


def _make_registered_env(env_id: str, **env_kwargs: Any) -> gym.Env:
    # Imported here so that a SubprocVecEnv worker (a fresh process) registers the ids first.
    import sb3_vsimba.envs  # noqa: F401

    return gym.make(env_id, **env_kwargs)


def make_vsimba_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | None = 0,
    vec_env_cls: type[DummyVecEnv | SubprocVecEnv] | None = None,
    frame_stack: int = 3,
    reward_scaling: bool = True,
    gamma: float | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    vec_env_kwargs: Mapping[str, Any] | None = None,
    monitor_dir: str | None = None,
    check_nan: bool = False,
) -> VSimbaEnv:
    """The paper's pixel pipeline for a ``vsimba/...`` id, built with SB3's ``make_vec_env``.

    Per env: pixels, action repeat and the suite's time limit (the registered env), then SB3's
    ``Monitor``, which so records episode returns in the task's reward units summed over the
    action repeat, episode lengths in agent steps, and ``is_success`` for success-rated suites.
    Then the VecEnv (``SubprocVecEnv`` renders in parallel worker processes), optionally ``VecCheckNan``,
    :class:`~sb3_vsimba.vec_env.VecPaddedFrameStack` with the suite's reset padding, and
    :class:`~sb3_vsimba.vec_env.VecReturnScaling` outermost.

    :param env_id: a V-Simba id, e.g. ``"vsimba/dmc-cartpole-swingup-v0"`` (see ``sb3_vsimba.envs.PAPER_TASKS``)
    :param n_envs: number of envs
    :param seed: env ``i`` is reset with ``seed + i`` first (and its action space seeded); ``None``: unseeded.
        Build an evaluation env with another seed (``sb3-vsimba train`` uses ``seed + 1000``), or it replays the
        training envs' initial states
    :param vec_env_cls: ``DummyVecEnv`` (default) or ``SubprocVecEnv`` (then :class:`SignalSafeSubprocVecEnv`, whose
        workers leave a preemption signal to the training process)
    :param frame_stack: frames per observation (3 in the paper, Appendix E); 1 leaves single frames
    :param reward_scaling: add :class:`~sb3_vsimba.vec_env.VecReturnScaling` (on for training, docs/recipe.md,
        Reward scaling; turn it off for evaluation envs). Without it, ``VSimbaSAC``'s default
        ``reward_scaling="auto"`` scales the rewards itself: for the Table 1 (g) ablation pass
        ``reward_scaling=False`` to both
    :param gamma: discount of the reward scaling's return; ``None``: the suite's heuristic discount
    :param env_kwargs: passed to the env: ``image_size``, ``camera``, ``action_repeat``, ``shadows``
    :param vec_env_kwargs: passed to the VecEnv class, e.g. ``{"start_method": "spawn"}``
    :param monitor_dir: where ``Monitor`` writes its CSV files (none by default)
    :param check_nan: add SB3's ``VecCheckNan`` right above the envs, which raises ``ValueError`` naming the first
        NaN or infinite observation, reward or action, before it reaches the frame stack, the reward scaling's
        statistics or the replay buffer (costs an ``isnan`` pass over each observation)
    :return: the VecEnv and the discount
    """
    suite = suite_info(env_id)
    if vec_env_cls is SubprocVecEnv:
        vec_env_cls = SignalSafeSubprocVecEnv
    if isinstance(frame_stack, bool) or not isinstance(frame_stack, int) or frame_stack < 1:
        raise ValueError(f"frame_stack must be a positive int (the paper uses 3), got {frame_stack!r}")
    env_kwargs = dict(env_kwargs or {})
    if gamma is None:
        gamma = heuristic_discount(suite.episode_length(env_kwargs.get("action_repeat", ACTION_REPEAT)))
    venv: VecEnv = make_vec_env(
        partial(_make_registered_env, env_id),
        n_envs=n_envs,
        seed=seed,
        monitor_dir=monitor_dir,
        env_kwargs=env_kwargs,
        vec_env_cls=vec_env_cls,
        vec_env_kwargs=dict(vec_env_kwargs or {}),
        monitor_kwargs={"info_keywords": ("is_success",)} if suite.success_metric else None,
    )
    if check_nan:
        venv = VecCheckNan(venv, raise_exception=True)
    if frame_stack > 1:
        venv = VecPaddedFrameStack(venv, frame_stack, padding=suite.frame_padding)
    if reward_scaling:
        venv = VecReturnScaling(venv, gamma=gamma)
    return VSimbaEnv(venv, gamma)
