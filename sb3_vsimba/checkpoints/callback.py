"""The callback that writes the checkpoints, and the finiteness check that guards each one."""

from __future__ import annotations

import errno
import io
import json
import os
import pickle
import shutil
import threading
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vsimba.checkpoints import store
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
    Checkpoint,
    CheckpointFolderInUseError,
    InsufficientDiskSpaceError,
    _fsync,
    _rename_out,
    _tensors,
    _torch_variables,
    check_disk_space,
    find_checkpoints,
    missing_chunks,
    next_sequence,
    readable_manifests,
    rotate,
)
from sb3_vsimba.checkpoints.preemption import PreemptionSignals, stop_if_preempted
from sb3_vsimba.checkpoints.rng import _truncate_open_episodes, episode_seeds, restart_episodes, rng_states
from sb3_vsimba.checkpoints.store import REPLAY_STATE_FILE, HashingWriter, ReplaySnapshot, ReplayStore


@dataclass
class _Write:
    """A checkpoint snapshotted on the training thread, written by its own thread."""

    steps: int
    sequence: int
    tmp: Path
    final: Path
    files: dict[str, bytes | tuple[int, str]]  # the bytes to write, or (size, sha256) of a file written already
    replay: ReplaySnapshot | None
    thread: threading.Thread | None = None
    adds: int = 0  # adds since the snapshot
    error: BaseException | None = None
    committed: bool = False
    done: threading.Event = field(default_factory=threading.Event)


class ResumableCheckpointCallback(BaseCallback):
    """Write crash-safe checkpoints that :func:`resume` continues exactly (see the module docstring).

    A checkpoint falls due every ``save_freq`` agent steps (``model.num_timesteps``, all envs together: the run's
    x-axis) and is written at the start of the next rollout at which every env has just finished an episode, or
    ``episode_end_wait`` steps after it fell due, whichever comes first. For the paper's fixed-length episodes
    with one env (or several started together) that is the next episode end, at most 500 agent steps later.

    Pass it to ``learn()`` directly or in a list / ``CallbackList`` (not as an ``EvalCallback`` child: SB3 only
    signals rollout starts to those), with the run's other callbacks; give :func:`resume` the same ones.

    The periodic checkpoints are written in the background: the training thread takes a consistent snapshot (the
    model, optimizers, scaler, RNG and callback states as bytes; the replay buffer's small state and its index
    range, :mod:`sb3_vsimba.checkpoints.store`) and a writer thread writes it while training goes on. A checkpoint
    is complete once its manifest is fsync'ed and its folder renamed; the next one first waits for it.
    :meth:`save_checkpoint` (block by default) returns once its checkpoint is complete, :meth:`wait` waits for the
    one being written: call either before the process exits (the writer thread is not a daemon, so a normal
    interpreter exit waits for it too). A failed write stops training at the next step with its error; a full
    disk (``ENOSPC``) as a one-line :class:`InsufficientDiskSpaceError`, the partial checkpoint removed and the
    previous ones intact.

    The folder belongs to one run. A new run (not resumed, and this callback not used by an earlier ``learn()`` of
    the same model) refuses, with :class:`~sb3_vsimba.checkpoints.CheckpointFolderInUseError`, a folder that holds
    checkpoints of more steps than the model has: resume that run (:func:`resume`), or give this one another
    folder. Checkpoints are rotated in the order they were written, so the newest is never deleted, even when a
    run resumed from an older checkpoint writes fewer steps than the checkpoints it leaves behind.

    :param save_freq: agent steps between checkpoints (``num_timesteps``, summed over envs)
    :param save_path: the folder of the ``checkpoint_<steps>_steps`` folders
    :param keep_last: complete checkpoints kept, the newest written (older ones are deleted after a new one is
        written); at least 2 for a damaged model or state file to cost at most one checkpoint interval
    :param episode_end_wait: agent steps to wait for all envs to be at an episode end before the episodes in flight
        are cut (0: checkpoint at once)
    :param check_disk: check free disk space before the first checkpoint (``keep_last + 1`` of them) and each
        later one (one more), raising :class:`InsufficientDiskSpaceError` with the numbers
    :param save_on_training_end: also write one when ``learn()`` returns (off by default: rl-zoo calls
        ``on_training_end`` after a ``KeyboardInterrupt`` too, which may land in the middle of an update)
    :param seed: seed of the episode restarts; ``None``: the model's seed, or one drawn at the first checkpoint
    :param incremental: write the replay buffer as chunks of the rows added since the previous checkpoint
        (:mod:`sb3_vsimba.checkpoints.store`); ``False``: the full pickle of ``save_replay_buffer`` in every
        checkpoint, written on the training thread (as buffers the store does not know always are)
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
        incremental: bool = True,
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
        self.incremental = incremental
        self._store = ReplayStore(self.save_path)
        self._pending: _Write | None = None
        self._sequence = 0
        #: SIGTERM / SIGUSR1 during learn(): a checkpoint at the next rollout start, then TrainingPreempted.
        self.preemption = PreemptionSignals()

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
        self.wait()  # a checkpoint still written since an earlier learn() call ended with an error
        self._callbacks = callback_tree(root)
        self._learn_arguments = {k: self.locals[k] for k in ("log_interval", "tb_log_name") if k in self.locals}
        steps = self.model.num_timesteps
        if self.last_checkpoint_step is None:
            self._refuse_another_runs_folder(steps)
        if self.last_checkpoint_step is None or steps < self.last_checkpoint_step:
            # A new run, or this callback's run again with reset_num_timesteps=True: the schedule starts here.
            self.last_checkpoint_step = steps
        self._due_since, self._last_dones = None, None
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is not None:
            store.count_adds(buffer, continuing=False)  # adds since the last learn() may have gone unseen
        self.save_path.mkdir(parents=True, exist_ok=True)
        for stale in self.save_path.glob(f"{TMP_PREFIX}*"):
            # Left by a writer killed before its rename: never a complete checkpoint.
            if self.verbose:
                print(f"Removing the incomplete checkpoint {stale}")
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
        # Chunks of a killed writer, which no manifest names; none deleted while a manifest cannot be read.
        manifests = readable_manifests(self.save_path)
        if manifests is not None:
            self._store.collect_garbage(manifests)
        for checkpoint in find_checkpoints(self.save_path):
            for name in missing_chunks(checkpoint):  # rebuilt from their groups now, while the others are intact
                try:
                    store.read_chunk(checkpoint.path, checkpoint.manifest, name)
                except store.CorruptCheckpointError as error:  # a resume skips that checkpoint
                    warnings.warn(f"{error}; a resume from {checkpoint.path.name} will skip it.", stacklevel=2)
        if self.check_disk:
            check_disk_space(self.save_path, self.model, self.keep_last + 1, replay_factor=self._replay_factor())
        self._sequence = next_sequence(self.save_path)
        self.preemption.install()

    def _replay_factor(self) -> float:
        """Bytes on disk per byte of the replay buffer: with chunks, their parity (1 / PARITY_GROUP of the rows, and
        about as much for the small arrays and the groups kept whole while one of their chunks is named)."""
        buffer = getattr(self.model, "replay_buffer", None)
        if self.incremental and buffer is not None and store.buffer_rings(buffer) is not None:
            return 1.0 + 2.0 / store.PARITY_GROUP
        return 1.0

    def _refuse_another_runs_folder(self, steps: int) -> None:
        """Raise :class:`CheckpointFolderInUseError` when a new run at ``steps`` starts on a folder holding
        checkpoints of more steps (another run's, or this run's before a restart from scratch)."""
        ahead = [c for c in find_checkpoints(self.save_path, warn=False) if c.num_timesteps > steps]
        if ahead:
            newest = max(ahead, key=lambda checkpoint: checkpoint.num_timesteps)
            raise CheckpointFolderInUseError(
                f"The checkpoint folder {self.save_path} holds checkpoints of another run, up to {newest.path.name}, "
                f"beyond this run's step {steps}: its checkpoints would mix with them, and a resume could continue "
                "the other run. Continue that run instead (`sb3-vsimba train ... --resume RUN_DIR`, resume() in "
                "Python), or give this one a folder of its own (`--checkpoint-folder DIR`, another save_path)."
            )

    def _on_step(self) -> bool:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is not None:
            store.count_adds(buffer)  # before this step's add
        self._last_dones = np.asarray(self.locals["dones"], dtype=bool)
        job = self._pending
        if job is not None:  # SB3 calls on_step before it stores the step's transition
            if job.done.is_set():
                self.wait()  # raises the writer's error, if any
            elif job.replay is not None:
                job.adds += 1
                job.replay.wait_for_adds(job.adds)
        return True

    def _on_rollout_end(self) -> None:
        buffer = getattr(self.model, "replay_buffer", None)
        if buffer is not None:
            store.count_adds(buffer)  # the rollout's last add, after its last step: before learn() may return

    def _on_rollout_start(self) -> None:
        stop_if_preempted(self)  # the step before this rollout is stored and its update done
        if self._last_dones is None:
            return  # no step yet in this learn() call
        steps = self.model.num_timesteps
        assert self.last_checkpoint_step is not None
        if steps - self.last_checkpoint_step < self.save_freq:
            return
        if self._due_since is None:
            self._due_since = steps
        if self._last_dones.all() or steps - self._due_since >= self.episode_end_wait:
            self.save_checkpoint(block=False)

    def _on_training_end(self) -> None:
        self.preemption.restore()
        self.wait()
        if self.save_on_training_end and self.model.num_timesteps != self.last_checkpoint_step:
            self.save_checkpoint()

    def save_checkpoint(self, block: bool = True) -> Path:
        """Write a checkpoint of the run now, restarting the episodes; return its folder.

        The snapshot is taken at once (after the checkpoint being written, if any, is complete); the files are
        written by a writer thread while training goes on.

        :param block: wait until the checkpoint is complete (its manifest fsync'ed, its folder renamed) before
            returning; ``False`` returns after the snapshot (the periodic checkpoints do): :meth:`wait` then waits
        :return: the folder the checkpoint has (complete on return only with ``block=True``)
        """
        self.wait()
        model = self.model
        steps = model.num_timesteps
        check_finite(model)
        buffer = getattr(model, "replay_buffer", None)
        if self.check_disk and self.incremental and buffer is not None and store.buffer_rings(buffer) is not None:
            # At most every row once more, with its parity.
            check_disk_space(self.save_path, model, 1, rotation_frees=False, replay_factor=self._replay_factor())
        elif self.check_disk:
            check_disk_space(self.save_path, model, 1 + min(self.keep_last, len(find_checkpoints(self.save_path))))
        if self._last_dones is not None:
            _truncate_open_episodes(buffer, ~self._last_dones)
        if self.seed is None:
            self.seed = model.seed if model.seed is not None else int(np.random.SeedSequence().generate_state(1)[0])
        self.last_checkpoint_step, self._due_since = steps, None
        final = self.save_path / f"checkpoint_{steps}_steps"
        tmp = self.save_path / f"{TMP_PREFIX}{final.name}-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        try:
            replay = None
            if buffer is not None and self.incremental:
                replay = self._store.snapshot(buffer)
            files = self._snapshot_run(tmp, pickle_buffer=buffer is not None and replay is None)
            n_eval = sum(isinstance(callback, EvalCallback) for callback in self._callbacks)
            restart_episodes(model, episode_seeds(self.seed, steps, n_eval), self._callbacks)
            files.update(self._snapshot_state(steps))
        except BaseException as error:
            shutil.rmtree(tmp, ignore_errors=True)
            if _disk_full(error):  # the buffer's full pickle is written now
                raise self._write_error(error, final) from error
            raise
        job = _Write(steps, self._sequence, tmp, final, files, replay)
        self._sequence += 1
        job.thread = threading.Thread(target=self._write, args=(job,), name=f"checkpoint-{steps}", daemon=False)
        self._pending = job
        job.thread.start()
        if block:
            self.wait()
        return final

    def wait(self) -> Path | None:
        """Wait until the checkpoint being written in the background is complete.

        :return: its folder, or ``None`` if none was being written
        :raises InsufficientDiskSpaceError: the disk filled while it was written (the partial checkpoint is
            removed; the previous ones are intact); any other error of the writer is raised as it was
        """
        job = self._pending
        if job is None:
            return None
        assert job.thread is not None
        job.thread.join()
        self._pending = None
        if job.error is not None:
            if _disk_full(job.error):
                raise self._write_error(job.error, job.final) from job.error
            raise job.error
        return job.final

    def _write_error(self, error: BaseException, final: Path) -> InsufficientDiskSpaceError:
        """The one-line error of a checkpoint that the disk could not hold."""
        where = getattr(error, "filename", None) or final
        newest = find_checkpoints(self.save_path)
        kept = f"the newest complete checkpoint, {newest[-1].path.name}, is intact" if newest else "none is complete"
        return InsufficientDiskSpaceError(
            f"The disk of {self.save_path} is full ({os.strerror(errno.ENOSPC)} writing {where}): training stopped at "
            f"step {self.model.num_timesteps}, {final.name} was not written and its partial files were removed; "
            f"{kept}. Free disk space, checkpoint to another disk (save_path) or keep fewer checkpoints (keep_last)."
        )

    def _snapshot_run(self, folder: Path, pickle_buffer: bool) -> dict[str, bytes | tuple[int, str]]:
        """The model, the buffer's full pickle (when it is not written incrementally: to ``folder`` now) and the
        ``VecNormalize`` statistics, before the episode restart: a ``VecNormalize`` with ``norm_obs=True`` updates
        its statistics at reset, which the resumed run does after restoring them."""
        model = self.model
        files: dict[str, bytes | tuple[int, str]] = {}
        zipped = io.BytesIO()
        model.save(zipped)
        files[MODEL_FILE] = zipped.getvalue()
        if pickle_buffer:
            with open(folder / REPLAY_BUFFER_FILE, "wb") as file:
                writer = HashingWriter(file)
                model.save_replay_buffer(writer.buffered())  # type: ignore[attr-defined]
                file.flush()
                os.fsync(file.fileno())
            files[REPLAY_BUFFER_FILE] = (writer.size, writer.digest.hexdigest())
        vec_normalize = model.get_vec_normalize_env()
        if vec_normalize is not None:
            files[VEC_NORMALIZE_FILE] = pickle.dumps(vec_normalize)  # what VecNormalize.save writes
            returns = io.BytesIO()
            np.save(returns, vec_normalize.returns)
            files[RETURNS_FILE] = returns.getvalue()
        return files

    def _snapshot_state(self, steps: int) -> dict[str, bytes | tuple[int, str]]:
        """The callbacks' states and files and the RNG states, after the episode restart."""
        model = self.model
        files: dict[str, bytes | tuple[int, str]] = {}
        callbacks = {}
        for key, callback in zip(_callback_keys(self._callbacks), self._callbacks, strict=True):
            callbacks[key] = _callback_state(callback)
            if isinstance(callback, EvalCallback):
                saved = {}
                for role, source in _eval_files(callback).items():
                    if os.path.exists(source):
                        saved[role] = f"eval-{key.replace('#', '-')}-{os.path.basename(source)}"
                        files[saved[role]] = Path(source).read_bytes()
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
        files[STATE_FILE] = pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL)
        return files

    def _write(self, job: _Write) -> None:
        """The writer thread: the replay chunks and every file (fsync'ed, checksummed from the bytes written), the
        manifest last, then the rename (:meth:`_commit`), the rotation and the deletion of unused chunks."""
        try:
            sizes: dict[str, int] = {}
            checksums: dict[str, str] = {}
            extra: dict[str, Any] = {}
            if job.replay is not None:
                written = self._store.write(job.replay, job.tmp, f"{job.steps}-{uuid.uuid4().hex[:8]}")
                sizes[REPLAY_STATE_FILE], checksums[REPLAY_STATE_FILE] = written["state_file"]
                extra = {k: written[k] for k in ("replay_buffer", "chunks", "parity")}
            for name, data in job.files.items():
                sizes[name], checksums[name] = (
                    data if isinstance(data, tuple) else store.write_file(job.tmp / name, data)
                )
            algorithm = type(self.model)
            manifest = {
                "format_version": FORMAT_VERSION,
                "num_timesteps": job.steps,
                "sequence": job.sequence,
                "algorithm": f"{algorithm.__module__}:{algorithm.__qualname__}",
                "files": dict(sorted(sizes.items())),
                "sha256": dict(sorted(checksums.items())),
                **extra,
            }
            store.write_file(job.tmp / MANIFEST, json.dumps(manifest, indent=1).encode())
            _fsync(job.tmp)
            self._commit(job.tmp, job.final)
            job.committed = True
            if job.replay is not None:
                self._store.committed(job.replay)
            self.last_checkpoint = job.final
            rotate(self.save_path, self.keep_last, Checkpoint(job.final, job.steps, manifest))
            # Against every folder left, not only the kept ones: a checkpoint the listing missed keeps its chunks.
            manifests = readable_manifests(self.save_path)
            if manifests is not None:
                self._store.collect_garbage([*manifests, manifest])
            if self.verbose:
                print(f"Checkpoint at {job.steps} steps: {job.final}")
        except BaseException as error:  # raised on the training thread by wait()
            job.error = error
            if not job.committed:
                shutil.rmtree(job.tmp, ignore_errors=True)
                if job.replay is not None:
                    self._store.discard(job.replay)
        finally:
            if job.replay is not None:
                job.replay._finish()
            job.done.set()

    def _commit(self, tmp: Path, final: Path) -> None:
        """Make the written checkpoint ``tmp`` the complete checkpoint ``final`` (one atomic rename, fsync'ed before
        an older checkpoint of the same name, moved out of the way, is deleted)."""
        # The same step written again, e.g. by a run resumed from an older checkpoint.
        replaced = _rename_out(final) if final.exists() else None
        os.rename(tmp, final)
        _fsync(self.save_path)
        if replaced is not None:
            shutil.rmtree(replaced)


def _disk_full(error: BaseException) -> bool:
    return isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)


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
