"""Where a resumed run's randomness comes from: episodes restarted with ``(seed, num_timesteps)``-derived seeds and
the global and action-space RNG states.

See :mod:`sb3_vsimba.checkpoints` for why a checkpoint restarts the episodes.
"""

from __future__ import annotations

import pickle
import random
import warnings
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback


def episode_seeds(base_seed: int, num_timesteps: int, n_eval_envs: int) -> list[int]:
    """Seeds of the training envs and of each ``EvalCallback``'s envs at a checkpoint: ``(seed, steps)``-derived.

    :param base_seed: the run's seed (the model's, or one drawn when it has none)
    :param num_timesteps: the checkpoint's step
    :param n_eval_envs: number of ``EvalCallback`` s
    :return: one seed for the training envs, then one per ``EvalCallback``
    """
    state = np.random.SeedSequence([base_seed, num_timesteps]).generate_state(1 + n_eval_envs)
    return [int(seed) for seed in state]


def _truncate_open_episodes(buffer: BaseBuffer | None, open_envs: np.ndarray) -> None:
    """Mark the last stored transition of the envs in ``open_envs`` as the end of a truncated episode."""
    if buffer is None or not open_envs.any() or (buffer.pos == 0 and not buffer.full):
        return
    last = (buffer.pos - 1) % buffer.buffer_size
    dones = getattr(buffer, "dones", None)
    if dones is not None:
        dones[last, open_envs] = 1.0
        if getattr(buffer, "handle_timeout_termination", False):
            buffer.timeouts[last, open_envs] = 1.0  # type: ignore[attr-defined]


def restart_episodes(model: BaseAlgorithm, seeds: list[int], callbacks: list[BaseCallback]) -> None:
    """Reseed and reset the training envs (``seeds[0]``) and each ``EvalCallback``'s envs (``seeds[1:]``, applied
    at their next reset) and start the model's next step from the new observations, as ``learn()`` does.

    :param model: the model, with its training env
    :param seeds: from :func:`episode_seeds`
    :param callbacks: the run's callbacks (:func:`callback_tree`)
    """
    env = model.get_env()
    if env is None:
        raise ValueError("The model has no environment: pass the training env to resume() / set_env()")
    env.seed(seeds[0])
    model._last_obs = env.reset()  # type: ignore[assignment]
    model._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        model._last_original_obs = vec_normalize.get_original_obs()
    if model.action_noise is not None:
        model.action_noise.reset()
    eval_callbacks = [callback for callback in callbacks if isinstance(callback, EvalCallback)]
    for callback, seed in zip(eval_callbacks, seeds[1:], strict=True):
        callback.eval_env.seed(seed)


def rng_states(model: BaseAlgorithm) -> dict[str, Any]:
    """The global RNG states (Python, NumPy, torch CPU and CUDA) and the model's action space (with its RNG).

    :param model: the model
    :return: the states, by name
    """
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state(),
        "torch_cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() else None,
        "action_space": pickle.dumps(model.action_space),
    }


def set_rng_states(model: BaseAlgorithm, states: dict[str, Any]) -> None:
    """Restore what :func:`rng_states` returned.

    :param model: the model
    :param states: the saved states
    """
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    th.set_rng_state(states["torch"])
    cuda = states["torch_cuda"]
    if cuda is not None and th.cuda.is_available():
        if len(cuda) != th.cuda.device_count():
            warnings.warn(
                f"The run had {len(cuda)} CUDA devices, this process has {th.cuda.device_count()}: CUDA "
                "RNG states are restored for the first ones only, so the continuation is not exact."
            )
        for index, state in enumerate(cuda[: th.cuda.device_count()]):
            th.cuda.set_rng_state(state, index)
    model.action_space = pickle.loads(states["action_space"])
