"""Crash-safe checkpoints that resume an off-policy run exactly (issue 7).

SB3's ``CheckpointCallback`` saves the model, and optionally the replay buffer and ``VecNormalize`` statistics, as
loose files that a kill can leave half-written, and nothing restores the rest of a run: the RNG states, the
environments, the callbacks' counters and evaluations. :class:`ResumableCheckpointCallback` writes all of it into
one folder per checkpoint, atomically, and :func:`resume` continues the run from the newest complete one:

- the model (``model.save``: networks, target networks, the optimizers' states, the temperature and its optimizer,
  ``num_timesteps``, ``_n_updates``, ``_episode_num``, the episode-info buffers), the replay buffer
  (``model.save_replay_buffer``) and the ``VecNormalize`` / :class:`~sb3_vsimba.vec_env.VecReturnScaling`
  statistics (``VecNormalize.save``: running mean/variance of the return, ``G_abs_max``; plus the per-env running
  returns, which SB3 leaves out of its pickle);
- the RNG states of Python's ``random``, NumPy's global generator, torch (CPU and CUDA) and the model's action
  space (it draws the warm-up actions);
- the state of the callbacks passed to ``learn``: every callback's ``n_calls`` (the evaluation schedule), an
  ``EvalCallback``'s evaluations so far (every ``evaluations_*`` list, best and last mean reward) and its files
  (``evaluations.npz``, ``evaluations.csv`` of :class:`~sb3_vsimba.callbacks.VSimbaEvalCallback`,
  ``best_model.zip``), ``StopTrainingOnNoModelImprovement`` / ``StopTrainingOnMaxEpisodes`` counters; any other
  callback can take part by defining ``get_checkpoint_state() -> dict`` and ``set_checkpoint_state(state)``.

Environments. A VecEnv cannot export its envs' states (a MuJoCo episode in flight, a worker process's RNG), so a
checkpoint *restarts the episodes*: it waits (up to ``episode_end_wait`` agent steps) for a step at which every env
has just finished an episode, then reseeds the training envs and every ``EvalCallback``'s envs with seeds derived
from ``(seed, num_timesteps)`` and resets them. The uninterrupted run does exactly what a resumed run does, so a
run continues the same way whether or not it is resumed from that checkpoint. At the episode boundary no
transition is lost (the new episodes had not started); if the wait runs out, the episodes in flight are cut, and
their last stored transitions marked as truncated (bootstrapped, never crossed by n-step windows).

What a resumed run appends to rather than restarts: ``num_timesteps`` (the x-axis), the learning-rate schedule's
progress, the tensorboard run (its own folder, recorded in the checkpoint: SB3's ``reset_num_timesteps=False``
alone would continue the newest ``<tb_log_name>_<N>`` folder, another run's if runs share one) and the
evaluations. Points logged between the checkpoint and the kill are logged again by the resumed run, and their
first copies are purged (:class:`TensorboardPurge`, SummaryWriter's ``purge_step``). ``Monitor`` CSV files are
the env builder's business (SB3's ``Monitor`` rewrites them unless built with ``override_existing=False``).

Writing: into ``save_path/.tmp-checkpoint_<steps>_steps-<pid>``, every file and the folder fsync'ed, a
``manifest.json`` listing the files and their sizes written last, then renamed to
``save_path/checkpoint_<steps>_steps`` (an atomic rename) and the last ``keep_last`` kept. Before the first
checkpoint the free disk space is checked against ``keep_last + 1`` checkpoints of the replay buffer's
full-capacity size (a pickled buffer always has that size); before each one, against one more. A checkpoint is
refused with ``FloatingPointError`` if a parameter, an optimizer state, the reward-scaling statistics or the
stored rewards / actions are non-finite, so the last good checkpoint is the newest one on disk.
"""

from __future__ import annotations

import copy
import importlib
import json
import math
import os
import pickle
import random
import re
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import BaseBuffer
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    EvalCallback,
    EventCallback,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
)
from stable_baselines3.common.logger import TensorBoardOutputFormat
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecNormalize

#: Version of the checkpoint layout, written to every manifest.
FORMAT_VERSION = 1
CHECKPOINT_PATTERN = re.compile(r"^checkpoint_(\d+)_steps$")
TMP_PREFIX = ".tmp-"
MANIFEST = "manifest.json"
MODEL_FILE = "model.zip"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
VEC_NORMALIZE_FILE = "vecnormalize.pkl"  # rl-zoo's name for the same pickle
STATE_FILE = "state.pkl"
RETURNS_FILE = "vecnormalize_returns.npy"  # the per-env running returns, which VecNormalize does not pickle

#: Attributes saved for callbacks of these classes (besides ``n_calls``; ``EvalCallback``: every ``evaluations_*``).
CALLBACK_ATTRIBUTES: dict[type[BaseCallback], tuple[str, ...]] = {
    EvalCallback: ("best_mean_reward", "last_mean_reward"),
    StopTrainingOnNoModelImprovement: ("last_best_mean_reward", "no_improvement_evals"),
    StopTrainingOnMaxEpisodes: ("n_episodes",),
}


class CheckpointSize(NamedTuple):
    """Upper estimate of one checkpoint's bytes on disk.

    :param replay_buffer: the pickled replay buffer at full capacity (every array at its allocated size)
    :param model: the model zip (parameters, optimizer states at their size after the first update, pickled data)
    """

    replay_buffer: int
    model: int

    @property
    def total(self) -> int:
        return self.replay_buffer + self.model


@dataclass(frozen=True)
class Checkpoint:
    """A complete checkpoint folder.

    :param path: the ``checkpoint_<steps>_steps`` folder
    :param num_timesteps: the model's ``num_timesteps`` when it was written
    :param manifest: its ``manifest.json``
    """

    path: Path
    num_timesteps: int
    manifest: dict[str, Any]

    @property
    def nbytes(self) -> int:
        return sum(self.manifest["files"].values())


def _gb(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:.2f} GB"


def _nbytes(obj: Any, depth: int = 2) -> int:
    """Bytes of the arrays and tensors that ``obj`` holds (in attributes, dicts, lists), ``depth`` levels down."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, th.Tensor):
        return obj.numel() * obj.element_size()
    if depth == 0:
        return 0
    if isinstance(obj, dict):
        return sum(_nbytes(value, depth - 1) for value in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(value, depth - 1) for value in obj)
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return sum(_nbytes(value, depth - 1) for value in vars(obj).values())
    return 0


def _tensors(obj: Any, prefix: str) -> Iterator[tuple[str, th.Tensor]]:
    """The tensors of nested dicts / lists (state dicts, optimizer states), with dotted names."""
    if isinstance(obj, th.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for key, value in obj.items():
            yield from _tensors(value, f"{prefix}.{key}")
    elif isinstance(obj, (list, tuple)):
        for index, value in enumerate(obj):
            yield from _tensors(value, f"{prefix}.{index}")


def _torch_variables(model: BaseAlgorithm) -> dict[str, th.Tensor]:
    """The loose tensors that ``model.save`` stores besides its state dicts (SAC: ``log_ent_coef``)."""
    variables = {}
    for name in model._get_torch_save_params()[1]:
        value = recursive_getattr(model, name)
        if isinstance(value, th.Tensor):
            variables[name] = value
    return variables


def _space_bytes(space: spaces.Space) -> int:
    """Bytes of one observation of ``space``."""
    if isinstance(space, spaces.Dict):
        return sum(_space_bytes(subspace) for subspace in space.spaces.values())
    return math.prod(space.shape or ()) * np.dtype(space.dtype).itemsize


def checkpoint_size(model: BaseAlgorithm) -> CheckpointSize:
    """Upper estimate of the size of one checkpoint of ``model`` (see :class:`CheckpointSize`).

    :param model: the model (with its replay buffer)
    """
    replay_buffer = getattr(model, "replay_buffer", None)
    model_bytes = 0
    for name, state_dict in model.get_parameters().items():
        saved = sum(_nbytes(tensor) for _, tensor in _tensors(state_dict, name))
        optimizer = recursive_getattr(model, name)
        if isinstance(optimizer, th.optim.Optimizer):
            # Adam-style optimizers hold two tensors per parameter, created at the first step.
            params = sum(_nbytes(p) for group in optimizer.param_groups for p in group["params"])
            saved = max(saved, 2 * params)
        model_bytes += saved
    model_bytes += sum(_nbytes(tensor) for tensor in _torch_variables(model).values())
    # Pickled attributes: the last observations (twice with VecNormalize), episode-info deques, spaces, schedules.
    model_bytes += 3 * _space_bytes(model.observation_space) * model.n_envs + 2**20
    buffer_bytes = 0 if replay_buffer is None else int(_nbytes(replay_buffer) * 1.01) + 2**16
    return CheckpointSize(replay_buffer=buffer_bytes, model=model_bytes)


class InsufficientDiskSpaceError(OSError):
    """Not enough free disk space for the checkpoints of a run."""


def check_disk_space(save_path: str | os.PathLike, model: BaseAlgorithm, n_checkpoints: int) -> CheckpointSize:
    """Raise :class:`InsufficientDiskSpaceError` unless ``n_checkpoints`` checkpoints of ``model`` fit.

    Complete checkpoints already in ``save_path`` count as space that the rotation gives back.

    :param save_path: the checkpoint folder (created if needed)
    :param model: the model, whose replay buffer is counted at full capacity
    :param n_checkpoints: checkpoints that must fit at once (``keep_last`` plus the one being written)
    :return: the estimate of one checkpoint's size
    """
    os.makedirs(save_path, exist_ok=True)
    size = checkpoint_size(model)
    existing = sum(checkpoint.nbytes for checkpoint in find_checkpoints(save_path))
    needed = n_checkpoints * size.total - existing
    free = shutil.disk_usage(save_path).free
    if needed > free:
        raise InsufficientDiskSpaceError(
            f"Checkpoints in {save_path} need {needed} bytes ({_gb(needed)}) of free disk space: {n_checkpoints} "
            f"checkpoint(s) of about {size.total} bytes ({_gb(size.total)}: replay buffer at full capacity "
            f"{_gb(size.replay_buffer)}, model and optimizers {_gb(size.model)}), less {existing} bytes of existing "
            f"checkpoints, but only {free} bytes ({_gb(free)}) are free. Free disk space, checkpoint to another "
            "disk (save_path), keep fewer checkpoints (keep_last) or use a smaller buffer_size."
        )
    return size


def _read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest of a checkpoint folder if it is complete (every listed file present with its size)."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
        files = manifest["files"]
        if all((path / name).stat().st_size == size for name, size in files.items()):
            return manifest
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def find_checkpoints(save_path: str | os.PathLike) -> list[Checkpoint]:
    """The complete checkpoints in ``save_path``, oldest first; incomplete ones are skipped with a warning.

    :param save_path: the folder given to :class:`ResumableCheckpointCallback`
    """
    root = Path(save_path)
    if not root.is_dir():
        return []
    checkpoints = []
    for path in root.iterdir():
        match = CHECKPOINT_PATTERN.match(path.name)
        if match is None or not path.is_dir():
            continue
        manifest = _read_manifest(path)
        if manifest is None:
            warnings.warn(f"Skipping the incomplete or damaged checkpoint {path} (its files do not match manifest)")
            continue
        checkpoints.append(Checkpoint(path, int(match.group(1)), manifest))
    return sorted(checkpoints, key=lambda checkpoint: checkpoint.num_timesteps)


def latest_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """The newest complete checkpoint in ``path``, or ``path`` itself if it is a checkpoint folder.

    :param path: a checkpoint folder or the folder holding them
    """
    path = Path(path)
    if CHECKPOINT_PATTERN.match(path.name):
        manifest = _read_manifest(path)
        if manifest is None:
            raise FileNotFoundError(f"{path} is not a complete checkpoint (its files do not match {MANIFEST})")
        return Checkpoint(path, int(CHECKPOINT_PATTERN.match(path.name).group(1)), manifest)  # type: ignore[union-attr]
    checkpoints = find_checkpoints(path)
    if not checkpoints:
        contents = sorted(p.name for p in path.iterdir()) if path.is_dir() else "it does not exist"
        raise FileNotFoundError(
            f"No complete checkpoint in {path} ({contents}): pass the save_path of the run's "
            "ResumableCheckpointCallback (checkpoint_<steps>_steps folders are in it)."
        )
    return checkpoints[-1]


def _fsync(path: Path) -> None:
    """Flush a file or a folder to disk (a folder's entries make renames and new files durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove_dir(path: Path) -> None:
    """Delete a folder, renaming it out of the checkpoint namespace first so that a kill leaves no half folder."""
    doomed = path.with_name(f"{TMP_PREFIX}delete-{path.name}-{os.getpid()}")
    os.rename(path, doomed)
    shutil.rmtree(doomed)


def _copy_atomically(source: Path, target: Path) -> None:
    tmp = target.with_name(f"{TMP_PREFIX}{target.name}-{os.getpid()}")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)


# -- callbacks ----------------------------------------------------------------------------------------------------


class TensorboardPurge(BaseCallback):
    """Continues a resumed run's tensorboard folder without the points its killed process logged after the
    checkpoint (SummaryWriter's ``purge_step``): the resumed run logs them again. :func:`resume` and
    ``sb3-vsimba train --resume`` add it; it has no state to checkpoint.

    SB3's ``reset_num_timesteps=False`` appends to the *newest* ``<tb_log_name>_<N>`` folder, which is another
    run's when runs share ``tensorboard_log`` (rl-zoo's seeds of one env do); given the folders the checkpoint
    recorded, the writers go back to those.

    :param checkpoint_step: the ``num_timesteps`` of the checkpoint (its points stay: they were logged before it)
    :param log_dirs: the tensorboard folders of the checkpointed run, one per tensorboard output (``None``: keep
        the folders SB3 chose)
    """

    def __init__(self, checkpoint_step: int, log_dirs: list[str] | None = None) -> None:
        super().__init__()
        self.checkpoint_step = checkpoint_step
        self.log_dirs = log_dirs

    def _on_training_start(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        outputs = [output for output in self.model.logger.output_formats if isinstance(output, TensorBoardOutputFormat)]
        log_dirs = self.log_dirs if self.log_dirs is not None and len(self.log_dirs) == len(outputs) else None
        for index, output in enumerate(outputs):
            log_dir = output.writer.get_logdir() if log_dirs is None else log_dirs[index]
            output.writer.close()
            output.writer = SummaryWriter(log_dir=log_dir, purge_step=self.checkpoint_step + 1)

    def _on_step(self) -> bool:
        return True


def tensorboard_dirs(model: BaseAlgorithm) -> list[str]:
    """The folders the model's logger writes tensorboard events to."""
    return [o.writer.get_logdir() for o in model.logger.output_formats if isinstance(o, TensorBoardOutputFormat)]


def resume_callbacks(callback: MaybeCallback, checkpoint_step: int, log_dirs: list[str] | None) -> list[BaseCallback]:
    """``learn()``'s callbacks for a resumed run: :class:`TensorboardPurge` first, then ``callback`` (plain
    functions wrapped as ``learn()`` wraps them)."""
    callbacks = callback if isinstance(callback, list) else [callback]
    wrapped = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in callbacks if c is not None]
    return [TensorboardPurge(checkpoint_step, log_dirs), *wrapped]


def callback_tree(callback: MaybeCallback) -> list[BaseCallback]:
    """The callbacks of a ``learn(callback=...)`` argument, depth first, without the containers
    (lists, ``CallbackList``) and without what ``learn()`` and :func:`resume` add themselves
    (``ProgressBarCallback``, the ``ConvertCallback`` of a plain function, :class:`TensorboardPurge`).

    :param callback: a callback, a list of callbacks, or ``None``
    """
    if callback is None:
        return []
    if isinstance(callback, list):
        return [node for child in callback for node in callback_tree(child)]
    if isinstance(callback, CallbackList):
        return callback_tree(callback.callbacks)
    if not isinstance(callback, BaseCallback) or isinstance(
        callback, (ProgressBarCallback, ConvertCallback, TensorboardPurge)
    ):
        return []  # learn() wraps plain functions into ConvertCallbacks: nothing to restore
    nodes = [callback]
    if isinstance(callback, EventCallback):
        nodes += callback_tree(callback.callback)
    if isinstance(callback, EvalCallback):
        nodes += callback_tree(callback.callback_on_new_best)
    return nodes


def _top_level(callback: MaybeCallback) -> list[BaseCallback]:
    """The callbacks that SB3 calls at rollout start: those in lists and ``CallbackList`` s, not event children."""
    if isinstance(callback, list):
        return [node for child in callback for node in _top_level(child)]
    if isinstance(callback, CallbackList):
        return _top_level(callback.callbacks)
    return [callback] if isinstance(callback, BaseCallback) else []


def _callback_keys(callbacks: list[BaseCallback]) -> list[str]:
    """``ClassName#k`` for the k-th callback of each class, so that the callbacks of a resumed run match by role."""
    seen: dict[str, int] = {}
    keys = []
    for callback in callbacks:
        name = type(callback).__qualname__
        keys.append(f"{name}#{seen.get(name, 0)}")
        seen[name] = seen.get(name, 0) + 1
    return keys


def _eval_files(callback: EvalCallback) -> dict[str, str]:
    """The files an ``EvalCallback`` keeps rewriting, by role."""
    files = {}
    if callback.log_path is not None:
        files["npz"] = f"{callback.log_path}.npz"
    csv_path = getattr(callback, "csv_path", None)
    if csv_path is not None:
        files["csv"] = csv_path
    if callback.best_model_save_path is not None:
        files["best_model"] = os.path.join(callback.best_model_save_path, "best_model.zip")
    return files


def _callback_state(callback: BaseCallback) -> dict[str, Any]:
    state: dict[str, Any] = {"n_calls": callback.n_calls, "num_timesteps": callback.num_timesteps}
    for cls, names in CALLBACK_ATTRIBUTES.items():
        if isinstance(callback, cls):
            state.update({name: copy.deepcopy(getattr(callback, name)) for name in names})
    if isinstance(callback, EvalCallback):
        state.update({k: copy.deepcopy(v) for k, v in vars(callback).items() if k.startswith("evaluations_")})
    if hasattr(callback, "get_checkpoint_state"):
        state["custom"] = callback.get_checkpoint_state()
    return state


def _set_callback_state(callback: BaseCallback, state: dict[str, Any]) -> None:
    for name, value in state.items():
        if name == "custom":
            callback.set_checkpoint_state(value)  # type: ignore[attr-defined]
        elif name != "eval_files":
            setattr(callback, name, copy.deepcopy(value))


def _restore_callbacks(callbacks: list[BaseCallback], states: dict[str, dict[str, Any]], checkpoint: Path) -> None:
    """Put the saved states on the callbacks of the resumed run, matched by :func:`_callback_keys`."""
    keys = _callback_keys(callbacks)
    missing = sorted(set(states) - set(keys))
    if missing:
        warnings.warn(
            f"The run had callbacks {missing} that resume() was not given: their state (evaluations, counters) "
            f"is not restored. Pass the same callbacks as the interrupted run (saved: {sorted(states)})."
        )
    for key, callback in zip(keys, callbacks, strict=True):
        if key not in states:
            continue
        state = states[key]
        _set_callback_state(callback, state)
        if isinstance(callback, EvalCallback):
            # Evaluation files as they were at the checkpoint: later evaluations of the killed run are redone.
            for role, target in _eval_files(callback).items():
                saved = state.get("eval_files", {}).get(role)
                if saved is not None:
                    os.makedirs(os.path.dirname(target) or ".", exist_ok=True)
                    _copy_atomically(checkpoint / saved, Path(target))
                elif os.path.exists(target):
                    os.remove(target)


# -- environments, RNGs -------------------------------------------------------------------------------------------


def episode_seeds(base_seed: int, num_timesteps: int, n_eval_envs: int) -> list[int]:
    """Seeds of the training envs and of each ``EvalCallback``'s envs at a checkpoint: ``(seed, steps)``-derived.

    :param base_seed: the run's seed (the model's, or one drawn when it has none)
    :param num_timesteps: the checkpoint's step
    :param n_eval_envs: number of ``EvalCallback`` s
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


# -- the callback ---------------------------------------------------------------------------------------------------


class ResumableCheckpointCallback(BaseCallback):
    """Write crash-safe checkpoints that :func:`resume` continues exactly (see the module docstring).

    A checkpoint falls due every ``save_freq`` agent steps (``model.num_timesteps``, all envs together: the run's
    x-axis) and is written at the start of the next rollout at which every env has just finished an episode, or
    ``episode_end_wait`` steps after it fell due, whichever comes first. For the paper's fixed-length episodes
    with one env (or several started together) that is the next episode end, at most 500 agent steps later.

    Pass it to ``learn()`` directly or in a list / ``CallbackList`` (not as an ``EvalCallback`` child: SB3 only
    signals rollout starts to those), with the run's other callbacks; give :func:`resume` the same ones.

    :param save_freq: agent steps between checkpoints (``num_timesteps``, summed over envs)
    :param save_path: the folder of the ``checkpoint_<steps>_steps`` folders
    :param keep_last: complete checkpoints kept (older ones are deleted after a new one is written)
    :param episode_end_wait: agent steps to wait for all envs to be at an episode end before the episodes in flight
        are cut (0: checkpoint at once)
    :param check_disk: check free disk space before the first checkpoint (``keep_last + 1`` of them) and each
        later one (one more), raising :class:`InsufficientDiskSpaceError` with the numbers
    :param save_on_training_end: also write one when ``learn()`` returns (off by default: rl-zoo calls
        ``on_training_end`` after a ``KeyboardInterrupt`` too, which may land in the middle of an update)
    :param seed: seed of the episode restarts; ``None``: the model's seed, or one drawn at the first checkpoint
    :param verbose: 1 prints each checkpoint
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str | os.PathLike,
        keep_last: int = 2,
        episode_end_wait: int = 1000,
        check_disk: bool = True,
        save_on_training_end: bool = False,
        seed: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        for name, value, low in (
            ("save_freq", save_freq, 1),
            ("keep_last", keep_last, 1),
            ("episode_end_wait", episode_end_wait, 0),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        self.save_freq = int(save_freq)
        self.save_path = Path(save_path)
        self.keep_last = int(keep_last)
        self.episode_end_wait = int(episode_end_wait)
        self.check_disk = check_disk
        self.save_on_training_end = save_on_training_end
        self.seed = seed
        #: ``num_timesteps`` of the last checkpoint written or resumed from (``None`` before training starts).
        self.last_checkpoint_step: int | None = None
        self.last_checkpoint: Path | None = None
        self._due_since: int | None = None
        self._last_dones: np.ndarray | None = None
        self._callbacks: list[BaseCallback] = []
        self._learn_arguments: dict[str, Any] = {}

    def get_checkpoint_state(self) -> dict[str, Any]:
        return {"last_checkpoint_step": self.last_checkpoint_step, "seed": self.seed}

    def set_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.last_checkpoint_step = state["last_checkpoint_step"]
        self.seed = state["seed"]

    def _on_training_start(self) -> None:
        if not isinstance(self.model, OffPolicyAlgorithm):
            raise TypeError(f"ResumableCheckpointCallback resumes off-policy runs, not {type(self.model).__name__}")
        root = self.locals.get("callback")
        if self not in _top_level(root):
            raise ValueError(
                "ResumableCheckpointCallback acts at rollout starts, which SB3 signals to the callbacks given to "
                "learn() only: pass it in learn(callback=[...]), not as the child of another callback."
            )
        self._callbacks = callback_tree(root)
        self._learn_arguments = {k: self.locals[k] for k in ("log_interval", "tb_log_name") if k in self.locals}
        if self.last_checkpoint_step is None:
            self.last_checkpoint_step = self.model.num_timesteps
        self._due_since, self._last_dones = None, None
        self.save_path.mkdir(parents=True, exist_ok=True)
        for stale in self.save_path.glob(f"{TMP_PREFIX}*"):
            # Left by a writer killed before its rename: never a complete checkpoint.
            if self.verbose:
                print(f"Removing the incomplete checkpoint {stale}")
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        if self.check_disk:
            check_disk_space(self.save_path, self.model, self.keep_last + 1)

    def _on_step(self) -> bool:
        self._last_dones = np.asarray(self.locals["dones"], dtype=bool)
        return True

    def _on_rollout_start(self) -> None:
        if self._last_dones is None:
            return  # no step yet in this learn() call
        steps = self.model.num_timesteps
        assert self.last_checkpoint_step is not None
        if steps - self.last_checkpoint_step < self.save_freq:
            return
        if self._due_since is None:
            self._due_since = steps
        if self._last_dones.all() or steps - self._due_since >= self.episode_end_wait:
            self.save_checkpoint()

    def _on_training_end(self) -> None:
        if self.save_on_training_end and self.model.num_timesteps != self.last_checkpoint_step:
            self.save_checkpoint()

    def save_checkpoint(self) -> Path:
        """Write a checkpoint of the run now, restarting the episodes; return its folder."""
        model = self.model
        steps = model.num_timesteps
        check_finite(model)
        if self.check_disk:
            check_disk_space(self.save_path, model, 1 + min(self.keep_last, len(find_checkpoints(self.save_path))))
        if self._last_dones is not None:
            _truncate_open_episodes(getattr(model, "replay_buffer", None), ~self._last_dones)
        if self.seed is None:
            self.seed = model.seed if model.seed is not None else int(np.random.SeedSequence().generate_state(1)[0])
        self.last_checkpoint_step, self._due_since = steps, None
        final = self.save_path / f"checkpoint_{steps}_steps"
        tmp = self.save_path / f"{TMP_PREFIX}{final.name}-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        try:
            self._write_run(tmp)
            n_eval = sum(isinstance(callback, EvalCallback) for callback in self._callbacks)
            restart_episodes(model, episode_seeds(self.seed, steps, n_eval), self._callbacks)
            self._write_state(tmp, steps)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._commit(tmp, final)
        self.last_checkpoint = final
        for old in find_checkpoints(self.save_path)[: -self.keep_last]:
            _remove_dir(old.path)
        _fsync(self.save_path)
        if self.verbose:
            print(f"Checkpoint at {steps} steps: {final}")
        return final

    def _write_run(self, folder: Path) -> None:
        """The model, replay buffer and ``VecNormalize`` statistics, before the episode restart: a ``VecNormalize``
        with ``norm_obs=True`` updates its statistics at reset, which the resumed run does after restoring them."""
        model = self.model
        model.save(folder / MODEL_FILE)
        if getattr(model, "replay_buffer", None) is not None:
            model.save_replay_buffer(folder / REPLAY_BUFFER_FILE)  # type: ignore[attr-defined]
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(folder / VEC_NORMALIZE_FILE))
            with open(folder / RETURNS_FILE, "wb") as file:
                np.save(file, vec_normalize.returns)

    def _write_state(self, folder: Path, steps: int) -> None:
        """The callbacks' states and files and the RNG states (after the episode restart), then the manifest;
        every file fsync'ed."""
        model = self.model
        callbacks = {}
        for key, callback in zip(_callback_keys(self._callbacks), self._callbacks, strict=True):
            callbacks[key] = _callback_state(callback)
            if isinstance(callback, EvalCallback):
                saved = {}
                for role, source in _eval_files(callback).items():
                    if os.path.exists(source):
                        saved[role] = f"eval-{key.replace('#', '-')}-{os.path.basename(source)}"
                        shutil.copyfile(source, folder / saved[role])
                callbacks[key]["eval_files"] = saved
        state = {
            "num_timesteps": steps,
            "seed": self.seed,
            "total_timesteps": model._total_timesteps,
            "learn_arguments": self._learn_arguments,
            "tensorboard_dirs": tensorboard_dirs(model),
            "callbacks": callbacks,
            "rng": rng_states(model),
        }
        with open(folder / STATE_FILE, "wb") as file:
            pickle.dump(state, file, protocol=pickle.HIGHEST_PROTOCOL)
        files = {path.name: path.stat().st_size for path in sorted(folder.iterdir())}
        for name in files:
            _fsync(folder / name)
        algorithm = type(model)
        manifest = {
            "format_version": FORMAT_VERSION,
            "num_timesteps": steps,
            "algorithm": f"{algorithm.__module__}:{algorithm.__qualname__}",
            "files": files,
        }
        (folder / MANIFEST).write_text(json.dumps(manifest, indent=1))
        _fsync(folder / MANIFEST)
        _fsync(folder)

    def _commit(self, tmp: Path, final: Path) -> None:
        """Make the written checkpoint ``tmp`` the complete checkpoint ``final`` (one atomic rename)."""
        if final.exists():  # the same step written again, e.g. by a run resumed from an older checkpoint
            _remove_dir(final)
        os.rename(tmp, final)
        _fsync(self.save_path)


def _running_statistics(vec_normalize: VecNormalize) -> dict[str, Any]:
    """A ``VecNormalize`` 's ``RunningMeanStd`` objects by name (``obs_rms`` is a dict for ``Dict`` spaces)."""
    statistics = {}
    for name in ("obs_rms", "ret_rms"):
        value = vars(vec_normalize).get(name)  # getattr would ask the wrapped VecEnv
        for key, rms in value.items() if isinstance(value, dict) else [("", value)]:
            if rms is not None:
                statistics[f"{name}.{key}" if key else name] = rms
    return statistics


def check_finite(model: BaseAlgorithm) -> None:
    """Raise ``FloatingPointError`` naming every non-finite parameter, optimizer state, torch variable,
    reward-scaling statistic and stored reward / action of ``model``.

    :param model: the model
    """
    bad = [
        name
        for group, state_dict in model.get_parameters().items()
        for name, tensor in _tensors(state_dict, group)
        if tensor.is_floating_point() and not th.isfinite(tensor).all()
    ]
    bad += [name for name, tensor in _torch_variables(model).items() if not th.isfinite(tensor).all()]
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        for name, rms in _running_statistics(vec_normalize).items():
            values = (rms.mean, rms.var, rms.count, getattr(rms, "abs_max", 0.0))
            if not all(np.isfinite(np.asarray(value, dtype=np.float64)).all() for value in values):
                bad.append(f"{type(vec_normalize).__name__}.{name}")
    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        filled = buffer.buffer_size if buffer.full else buffer.pos
        for name in ("rewards", "actions"):
            values = getattr(buffer, name, None)
            if isinstance(values, np.ndarray) and not np.isfinite(values[:filled]).all():
                rows = np.flatnonzero(~np.isfinite(values[:filled]).reshape(filled, -1).all(axis=1))
                bad.append(f"replay_buffer.{name} (slots {rows[:5].tolist()})")
    if bad:
        shown = ", ".join(bad[:8]) + (f" and {len(bad) - 8} more" if len(bad) > 8 else "")
        raise FloatingPointError(
            f"Non-finite values at env step {model.num_timesteps} (update {getattr(model, '_n_updates', 0)}): "
            f"{shown}. No checkpoint is written: the newest one on disk is the last good one. Check the rewards "
            "and observations (make_vsimba_env(check_nan=True) names the first non-finite one) and the learning rate."
        )


# -- resuming -------------------------------------------------------------------------------------------------------


def _import_algorithm(path: str) -> type[BaseAlgorithm]:
    module, _, qualname = path.partition(":")
    value: Any = importlib.import_module(module)
    for part in qualname.split("."):
        value = getattr(value, part)
    return value


def _restore_vec_normalize(model: BaseAlgorithm, checkpoint: Checkpoint) -> None:
    """Copy the checkpoint's ``VecNormalize`` statistics into the env's wrapper of the same class."""
    target = model.get_vec_normalize_env()
    path = checkpoint.path / VEC_NORMALIZE_FILE
    if not path.exists():
        if target is not None:
            raise ValueError(
                f"The env has a {type(target).__name__} but the run had none ({checkpoint.path}): build the env "
                "as the run did (make_vsimba_env(..., reward_scaling=False))."
            )
        return
    with open(path, "rb") as file:
        saved: VecNormalize = pickle.load(file)
    if target is None or type(target) is not type(saved):
        raise ValueError(
            f"The run normalised rewards with {type(saved).__name__} ({checkpoint.path}); the env given has "
            f"{type(target).__name__ if target else 'none'}: build it as the run did (make_vsimba_env(...) has "
            "VecReturnScaling outermost)."
        )
    returns = np.load(checkpoint.path / RETURNS_FILE)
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
) -> tuple[BaseAlgorithm, dict[str, Any]]:
    """Restore a run from a checkpoint without training: the model with its replay buffer, reward-scaling
    statistics, restarted episodes and RNG states, and the states of ``callback``. Call ``learn()`` next with
    ``reset_num_timesteps=False`` and the same ``callback`` (:func:`resume` does), without drawing random numbers
    in between, or the continuation is not exact.

    :param path: a checkpoint folder, or the folder of a :class:`ResumableCheckpointCallback` (its newest one)
    :param env: the training env, built as the run built it (same wrappers, number of envs)
    :param callback: the run's callbacks, new instances built as the run built them
    :param device: torch device of the model
    :param algorithm: the model class; ``None``: the one recorded in the checkpoint
    :param custom_objects: passed to ``load`` (objects to replace when unpickling)
    :return: the model and the checkpoint's saved state (``num_timesteps``, ``total_timesteps``, ...)
    """
    checkpoint = latest_checkpoint(path)
    with open(checkpoint.path / STATE_FILE, "rb") as file:
        state = pickle.load(file)
    algorithm = algorithm or _import_algorithm(checkpoint.manifest["algorithm"])
    model = algorithm.load(checkpoint.path / MODEL_FILE, env=env, device=device, custom_objects=custom_objects)
    if model.num_timesteps != state["num_timesteps"]:
        raise ValueError(
            f"{checkpoint.path}: the model has {model.num_timesteps} steps, the state file {state['num_timesteps']}: "
            "the checkpoint is inconsistent"
        )
    if (checkpoint.path / REPLAY_BUFFER_FILE).exists():
        model.load_replay_buffer(checkpoint.path / REPLAY_BUFFER_FILE)  # type: ignore[attr-defined]
        n_envs = model.replay_buffer.n_envs  # type: ignore[attr-defined]
        if n_envs != model.n_envs:
            raise ValueError(
                f"The run had {n_envs} env(s), the env given has {model.n_envs}: build it as the run did "
                f"({checkpoint.path})"
            )
    callbacks = callback_tree(callback)
    _restore_callbacks(callbacks, state["callbacks"], checkpoint.path)
    _restore_vec_normalize(model, checkpoint)
    n_eval = sum(isinstance(c, EvalCallback) for c in callbacks)
    restart_episodes(model, episode_seeds(state["seed"], state["num_timesteps"], n_eval), callbacks)
    set_rng_states(model, state["rng"])
    return model, state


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
    :return: the trained model
    """
    model, state = load_checkpoint(path, env, callback, device, algorithm, custom_objects)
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
