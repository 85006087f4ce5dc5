"""Loading a checkpoint into a new model and continuing its run."""

from __future__ import annotations

import importlib
import io
import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vsimba.checkpoints.callback_state import _restore_callbacks, callback_tree, resume_callbacks
from sb3_vsimba.checkpoints.layout import (
    CHECKPOINT_PATTERN,
    MODEL_FILE,
    REPLAY_BUFFER_FILE,
    REPLAY_FILES,
    REPLAY_STATE_FILE,
    RETURNS_FILE,
    STATE_FILE,
    VEC_NORMALIZE_FILE,
    Checkpoint,
    find_checkpoints,
    latest_checkpoint,
)
from sb3_vsimba.checkpoints.rng import episode_seeds, restart_episodes, set_rng_states
from sb3_vsimba.checkpoints.store import (
    CHUNK_DIR,
    CorruptCheckpointError,
    read_replay_buffer,
    read_verified,
    register_origin,
    sha256_file,
)


def _import_algorithm(path: str) -> type[BaseAlgorithm]:
    module, _, qualname = path.partition(":")
    value: Any = importlib.import_module(module)
    for part in qualname.split("."):
        value = getattr(value, part)
    return value


def _restore_vec_normalize(model: BaseAlgorithm, checkpoint: Checkpoint, files: dict[str, bytes]) -> None:
    """Copy the checkpoint's ``VecNormalize`` statistics (in ``files``, verified) into the env's wrapper of the
    same class."""
    target = model.get_vec_normalize_env()
    if VEC_NORMALIZE_FILE not in files:
        if target is not None:
            raise ValueError(
                f"The env has a {type(target).__name__} but the run had none ({checkpoint.path}): build the env "
                "as the run did (make_vsimba_env(..., reward_scaling=False))."
            )
        return
    saved: VecNormalize = pickle.loads(files[VEC_NORMALIZE_FILE])
    if target is None or type(target) is not type(saved):
        raise ValueError(
            f"The run normalised rewards with {type(saved).__name__} ({checkpoint.path}); the env given has "
            f"{type(target).__name__ if target else 'none'}: build it as the run did (make_vsimba_env(...) has "
            "VecReturnScaling outermost)."
        )
    returns = np.load(io.BytesIO(files[RETURNS_FILE]))
    if returns.shape != target.returns.shape:
        raise ValueError(
            f"The run had {len(returns)} envs, the env given has {target.num_envs}: build it as the run did"
        )
    # Only the statistics the wrapper keeps (VecNormalize has no obs_rms with norm_obs=False).
    for name in ("obs_rms", "ret_rms"):
        if name in vars(saved):
            setattr(target, name, vars(saved)[name])
    target.returns = returns


def load_checkpoint(
    path: str | os.PathLike,
    env: GymEnv,
    callback: MaybeCallback = None,
    device: th.device | str = "auto",
    algorithm: type[BaseAlgorithm] | None = None,
    custom_objects: dict[str, Any] | None = None,
    without_replay: bool = False,
) -> tuple[BaseAlgorithm, dict[str, Any]]:
    """Restore a run from a checkpoint without training: the model with its replay buffer, reward-scaling
    statistics, restarted episodes and RNG states, and the states of ``callback``. Call ``learn()`` next with
    ``reset_num_timesteps=False`` and the same ``callback`` (:func:`resume` does), without drawing random numbers
    in between, or the continuation is not exact.

    Every file and replay chunk is checked against its size and SHA-256 checksum in the manifest as it is read; a
    damaged chunk is rebuilt from its parity group. A checkpoint that fails (two damaged files of a parity group, a
    damaged model or state file) is skipped with a warning naming it and the file, and the one written before it is
    loaded; with none left, ``FileNotFoundError`` names the folder.

    ``without_replay=True`` is the way on when the replay of every checkpoint is damaged beyond repair: the newest
    checkpoint whose other files are intact is loaded without reading its replay, and the model starts with an
    empty buffer. Its ``learning_starts`` moves on by ``num_timesteps``, so the buffer is refilled with
    ``learning_starts`` uniformly random steps before the updates go on; a warning says how many transitions were
    lost. Everything else is restored (networks, optimisers, reward scaler, counters, evaluations).

    :param path: a checkpoint folder (then the older ones beside it are the fall-backs), or the folder of a
        :class:`ResumableCheckpointCallback` (its newest one)
    :param env: the training env, built as the run built it (same wrappers, number of envs)
    :param callback: the run's callbacks, new instances built as the run built them
    :param device: torch device of the model
    :param algorithm: the model class; ``None``: the one recorded in the checkpoint
    :param custom_objects: passed to ``load`` (objects to replace when unpickling)
    :param without_replay: leave the replay buffer out (above)
    :return: the model and the checkpoint's saved state (``num_timesteps``, ``total_timesteps``, ...)
    """
    skipped, replay_damaged = [], True
    for checkpoint in _candidates(Path(path), replay=not without_replay):
        try:
            return _load(checkpoint, env, callback, device, algorithm, custom_objects, without_replay)
        except CorruptCheckpointError as error:
            warnings.warn(
                f"Skipping the damaged checkpoint {checkpoint.path}: {error.file} {error.reason}; trying the "
                "previous complete one.",
                stacklevel=2,
            )
            skipped.append(f"{checkpoint.path.name}: {error.file} {error.reason}")
            replay_damaged &= error.file in REPLAY_FILES or error.file.startswith(f"{CHUNK_DIR}/")
    folder = Path(path) if not CHECKPOINT_PATTERN.match(Path(path).name) else Path(path).parent
    way_on = ""
    if replay_damaged and not without_replay:
        way_on = ", resume without the replay buffer (`--resume RUN_DIR --without-replay`)"
    raise FileNotFoundError(
        f"No intact checkpoint in {folder}: every complete one is damaged ({'; '.join(skipped)}). Restore the "
        f"folder from a copy{way_on}, or start the run again without --resume."
    )


def _candidates(path: Path, replay: bool = True) -> list[Checkpoint]:
    """The checkpoints to try, newest first: ``path`` (a checkpoint folder) and those written before it beside it,
    or every complete one in the folder ``path`` in the reverse order of writing; raises ``FileNotFoundError`` when
    there is none. ``replay=False``: complete but for their replay chunks."""
    first = latest_checkpoint(path, replay)
    folder = path.parent if CHECKPOINT_PATTERN.match(path.name) else path
    written = find_checkpoints(folder, warn=False, replay=replay)
    paths = [checkpoint.path for checkpoint in written]
    older = written[: paths.index(first.path)] if first.path in paths else []
    return [first, *reversed(older)]


def _load(
    checkpoint: Checkpoint,
    env: GymEnv,
    callback: MaybeCallback,
    device: th.device | str,
    algorithm: type[BaseAlgorithm] | None,
    custom_objects: dict[str, Any] | None,
    without_replay: bool = False,
) -> tuple[BaseAlgorithm, dict[str, Any]]:
    """:func:`load_checkpoint` of one checkpoint; raises :class:`CorruptCheckpointError` before it changes the
    callbacks or the RNGs if a file or chunk differs from its size or checksum."""
    manifest = checkpoint.manifest
    # The replay files are verified as they are read.
    files = {
        name: read_verified(checkpoint.path, manifest, name) for name in manifest["files"] if name not in REPLAY_FILES
    }
    state = pickle.loads(files[STATE_FILE])
    algorithm = algorithm or _import_algorithm(manifest["algorithm"])
    model = algorithm.load(io.BytesIO(files[MODEL_FILE]), env=env, device=device, custom_objects=custom_objects)
    if model.num_timesteps != state["num_timesteps"]:
        raise ValueError(
            f"{checkpoint.path}: the model has {model.num_timesteps} steps, the state file {state['num_timesteps']}: "
            "the checkpoint is inconsistent"
        )
    if without_replay:
        _refill_replay(model, checkpoint)
    elif "replay_buffer" in manifest:
        buffer = read_replay_buffer(checkpoint.path, manifest)
        if not isinstance(buffer, ReplayBuffer):
            raise TypeError(f"{checkpoint.path}: the replay buffer is a {type(buffer).__name__}, not a ReplayBuffer")
        buffer.device = model.device  # as load_replay_buffer does
        model.replay_buffer = buffer  # type: ignore[attr-defined]
        register_origin(buffer, checkpoint.path.parent, manifest)
    elif (checkpoint.path / REPLAY_BUFFER_FILE).exists():  # the full pickle
        expected = manifest.get("sha256", {}).get(REPLAY_BUFFER_FILE)
        if expected is not None and sha256_file(checkpoint.path / REPLAY_BUFFER_FILE) != expected:
            raise CorruptCheckpointError(
                checkpoint.path, REPLAY_BUFFER_FILE, "does not match its SHA-256 checksum in the manifest"
            )
        model.load_replay_buffer(checkpoint.path / REPLAY_BUFFER_FILE)  # type: ignore[attr-defined]
    if not without_replay and ("replay_buffer" in manifest or (checkpoint.path / REPLAY_BUFFER_FILE).exists()):
        n_envs = model.replay_buffer.n_envs  # type: ignore[attr-defined]
        if n_envs != model.n_envs:
            raise ValueError(
                f"The run had {n_envs} env(s), the env given has {model.n_envs}: build it as the run did "
                f"({checkpoint.path})"
            )
    callbacks = callback_tree(callback)
    _restore_callbacks(callbacks, state["callbacks"], checkpoint.path)
    _restore_vec_normalize(model, checkpoint, files)
    n_eval = sum(isinstance(c, EvalCallback) for c in callbacks)
    restart_episodes(model, episode_seeds(state["seed"], state["num_timesteps"], n_eval), callbacks)
    set_rng_states(model, state["rng"])
    return model, state


def _refill_replay(model: BaseAlgorithm, checkpoint: Checkpoint) -> None:
    """Leave the model's new, empty replay buffer, and have it refilled with ``learning_starts`` random steps from
    now on; warn how many transitions the checkpoint's buffer held."""
    held = "all its stored transitions are"
    try:
        _, state = pickle.loads(read_verified(checkpoint.path, checkpoint.manifest, REPLAY_STATE_FILE))
        rows = state["buffer_size"] if state["full"] else state["pos"]
        held = f"the {rows * state['n_envs']} transitions it held are"
    except Exception:  # a full pickle (not read), or a small state that is damaged too: the count is not known
        pass
    starts = int(getattr(model, "learning_starts", 0))
    if hasattr(model, "learning_starts"):
        model.learning_starts = model.num_timesteps + starts
    warnings.warn(
        f"Resuming {checkpoint.path} without its replay buffer: {held} lost. The networks, optimisers, reward "
        f"scaler, counters and evaluations are restored; the empty buffer is refilled with {starts} uniformly "
        f"random steps (learning_starts, now {model.num_timesteps + starts}) before the updates go on.",
        stacklevel=4,
    )


def resume(
    path: str | os.PathLike,
    env: GymEnv,
    total_timesteps: int | None = None,
    callback: MaybeCallback = None,
    log_interval: int | None = None,
    tb_log_name: str | None = None,
    progress_bar: bool = False,
    device: th.device | str = "auto",
    algorithm: type[BaseAlgorithm] | None = None,
    custom_objects: dict[str, Any] | None = None,
    without_replay: bool = False,
) -> BaseAlgorithm:
    """Continue a run from its newest complete checkpoint until ``total_timesteps`` (the run's x-axis).

    With a fixed seed on CPU, the resumed run computes what the uninterrupted run computed after that checkpoint
    (bitwise: tested). The callbacks are new instances; their evaluations and counters are restored.

    :param path: the ``save_path`` of the run's :class:`ResumableCheckpointCallback`, or one checkpoint folder
    :param env: the training env, built as the run built it
    :param total_timesteps: the run's total agent steps; ``None``: the interrupted ``learn()`` call's
    :param callback: the run's callbacks (a :class:`ResumableCheckpointCallback` among them keeps checkpointing)
    :param log_interval: ``learn()``'s; ``None``: the interrupted call's
    :param tb_log_name: ``learn()``'s; ``None``: the interrupted call's (so tensorboard continues its run folder)
    :param progress_bar: show a progress bar
    :param device: torch device of the model
    :param algorithm: the model class; ``None``: the one recorded in the checkpoint
    :param custom_objects: passed to ``load``
    :param without_replay: start from an empty replay buffer, refilled with random steps: the way on when every
        checkpoint's replay is damaged beyond repair (:func:`load_checkpoint`)
    :return: the trained model
    """
    model, state = load_checkpoint(path, env, callback, device, algorithm, custom_objects, without_replay)
    total = state["total_timesteps"] if total_timesteps is None else total_timesteps
    remaining = total - model.num_timesteps
    if remaining <= 0:
        return model
    learn_arguments = {**state["learn_arguments"]}
    if log_interval is not None:
        learn_arguments["log_interval"] = log_interval
    # A new tb_log_name asks for a new folder; otherwise the run continues its own.
    same_name = tb_log_name is None or tb_log_name == learn_arguments.get("tb_log_name")
    if tb_log_name is not None:
        learn_arguments["tb_log_name"] = tb_log_name
    log_dirs = state.get("tensorboard_dirs") if same_name else None
    return model.learn(
        remaining,
        callback=resume_callbacks(callback, model.num_timesteps, log_dirs),
        reset_num_timesteps=False,
        progress_bar=progress_bar,
        **learn_arguments,
    )
