"""The on-disk layout of a checkpoint folder, its size estimate and the atomic file operations that write it.

See :mod:`sb3_vsimba.checkpoints` for the layout and the order of writing.
"""

from __future__ import annotations

import json
import math
import os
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
from stable_baselines3.common.save_util import recursive_getattr

#: Version of the checkpoint layout, written to every manifest (1: sizes only, the buffer's full pickle; 2: SHA-256
#: checksums, the buffer as chunks of :mod:`sb3_vsimba.checkpoints.store` or as the full pickle). Both resume.
FORMAT_VERSION = 2
CHECKPOINT_PATTERN = re.compile(r"^checkpoint_(\d+)_steps$")
TMP_PREFIX = ".tmp-"
MANIFEST = "manifest.json"
MODEL_FILE = "model.zip"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
VEC_NORMALIZE_FILE = "vecnormalize.pkl"  # rl-zoo's name for the same pickle
STATE_FILE = "state.pkl"
RETURNS_FILE = "vecnormalize_returns.npy"  # the per-env running returns, which VecNormalize does not pickle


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
        """Bytes of its files and of the replay chunks it names (shared with other checkpoints)."""
        chunks = self.manifest.get("chunks", {}).values()
        return sum(self.manifest["files"].values()) + sum(size for size, _ in chunks)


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
    :return: the estimate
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


def check_disk_space(
    save_path: str | os.PathLike, model: BaseAlgorithm, n_checkpoints: int, rotation_frees: bool = True
) -> CheckpointSize:
    """Raise :class:`InsufficientDiskSpaceError` unless ``n_checkpoints`` checkpoints of ``model`` fit.

    :param save_path: the checkpoint folder (created if needed)
    :param model: the model, whose replay buffer is counted at full capacity
    :param n_checkpoints: checkpoints that must fit at once (``keep_last`` plus the one being written)
    :param rotation_frees: count the complete checkpoints already in ``save_path`` (their files and chunks) as
        space that the rotation gives back; ``False`` for the next incremental checkpoint, which writes at most one
        checkpoint's size while the chunks it shares stay
    :return: the estimate of one checkpoint's size
    """
    os.makedirs(save_path, exist_ok=True)
    size = checkpoint_size(model)
    checkpoints = find_checkpoints(save_path) if rotation_frees else []
    chunks = {name: nbytes for c in checkpoints for name, (nbytes, _) in c.manifest.get("chunks", {}).items()}
    existing = sum(sum(c.manifest["files"].values()) for c in checkpoints) + sum(chunks.values())  # each chunk once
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


def _check_manifest(path: Path) -> tuple[dict[str, Any] | None, str]:
    """The manifest of a checkpoint folder if it is complete (every listed file and replay chunk present with its
    size; checksums are verified when the files are read), else ``None`` and what is wrong."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as error:
        return None, f"{MANIFEST} cannot be read ({error})"
    try:
        files = {name: (path / name, size) for name, size in manifest["files"].items()}
        files.update({name: (path.parent / name, size) for name, (size, _) in manifest.get("chunks", {}).items()})
    except (KeyError, TypeError, ValueError, AttributeError):
        return None, f"{MANIFEST} is malformed"
    for name, (file, size) in files.items():
        try:
            actual = file.stat().st_size
        except OSError:
            return None, f"{name} is missing"
        if actual != size:
            return None, f"{name} has {actual} bytes, {MANIFEST} says {size}"
    return manifest, ""


def _read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest of a checkpoint folder if it is complete (see :func:`_check_manifest`)."""
    return _check_manifest(path)[0]


def find_checkpoints(save_path: str | os.PathLike) -> list[Checkpoint]:
    """The complete checkpoints in ``save_path``, oldest first; incomplete ones are skipped with a warning.

    :param save_path: the folder given to :class:`ResumableCheckpointCallback`
    :return: the checkpoints
    """
    root = Path(save_path)
    if not root.is_dir():
        return []
    checkpoints = []
    for path in root.iterdir():
        match = CHECKPOINT_PATTERN.match(path.name)
        if match is None or not path.is_dir():
            continue
        manifest, problem = _check_manifest(path)
        if manifest is None:
            warnings.warn(f"Skipping the incomplete or damaged checkpoint {path}: {problem}", stacklevel=2)
            continue
        checkpoints.append(Checkpoint(path, int(match.group(1)), manifest))
    return sorted(checkpoints, key=lambda checkpoint: checkpoint.num_timesteps)


def latest_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """The newest complete checkpoint in ``path``, or ``path`` itself if it is a checkpoint folder.

    :param path: a checkpoint folder or the folder holding them
    :return: the checkpoint
    """
    path = Path(path)
    if CHECKPOINT_PATTERN.match(path.name):
        manifest, problem = _check_manifest(path)
        if manifest is None:
            raise FileNotFoundError(f"{path} is not a complete checkpoint: {problem}")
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
