"""The callback that writes the checkpoints, and the finiteness check that guards each one."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vsimba.checkpoints.callback_state import (
    _callback_keys,
    _callback_state,
    _eval_files,
    _top_level,
    callback_tree,
    tensorboard_dirs,
)
from sb3_vsimba.checkpoints.layout import (
    FORMAT_VERSION,
    MANIFEST,
    MODEL_FILE,
    REPLAY_BUFFER_FILE,
    RETURNS_FILE,
    STATE_FILE,
    TMP_PREFIX,
    VEC_NORMALIZE_FILE,
    _fsync,
    _remove_dir,
    _tensors,
    _torch_variables,
    check_disk_space,
    find_checkpoints,
)
from sb3_vsimba.checkpoints.rng import _truncate_open_episodes, episode_seeds, restart_episodes, rng_states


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
