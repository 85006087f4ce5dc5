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

from sb3_vsimba.errors import UsageError

#: Version of the checkpoint layout, written to every manifest (1: sizes only, the buffer's full pickle; 2: SHA-256
#: checksums, the buffer as chunks of :mod:`sb3_vsimba.checkpoints.store` or as the full pickle; 3: the order of
#: writing, ``sequence``, and parity files that rebuild any one damaged chunk). All resume.
FORMAT_VERSION = 3
CHECKPOINT_PATTERN = re.compile(r"^checkpoint_(\d+)_steps$")
TMP_PREFIX = ".tmp-"
MANIFEST = "manifest.json"
MODEL_FILE = "model.zip"
REPLAY_BUFFER_FILE = "replay_buffer.pkl"
REPLAY_STATE_FILE = "replay_state.pkl"  # the chunked buffer's state (sb3_vsimba.checkpoints.store)
#: The files of a checkpoint's replay buffer, beside its chunks.
REPLAY_FILES = (REPLAY_BUFFER_FILE, REPLAY_STATE_FILE)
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
    def sequence(self) -> int:
        """Its place in the order of writing in its folder (-1 for checkpoints of layouts before version 3)."""
        return int(self.manifest.get("sequence", -1))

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


class CheckpointFolderInUseError(UsageError, FileExistsError):
    """A new run was given a checkpoint folder that holds another run's checkpoints of more steps: its checkpoints
    would mix with them, and a later resume could continue the other run."""


def check_disk_space(
    save_path: str | os.PathLike,
    model: BaseAlgorithm,
    n_checkpoints: int,
    rotation_frees: bool = True,
    replay_factor: float = 1.0,
) -> CheckpointSize:
    """Raise :class:`InsufficientDiskSpaceError` unless ``n_checkpoints`` checkpoints of ``model`` fit.

    :param save_path: the checkpoint folder (created if needed)
    :param model: the model, whose replay buffer is counted at full capacity
    :param n_checkpoints: checkpoints that must fit at once (``keep_last`` plus the one being written)
    :param rotation_frees: count the complete checkpoints already in ``save_path`` (their files and chunks) as
        space that the rotation gives back; ``False`` for the next incremental checkpoint, which writes at most one
        checkpoint's size while the chunks it shares stay
    :param replay_factor: bytes written per byte of the replay buffer (more than 1 with the chunks' parity files)
    :return: the estimate of one checkpoint's size
    """
    os.makedirs(save_path, exist_ok=True)
    size = checkpoint_size(model)
    size = size._replace(replay_buffer=int(size.replay_buffer * replay_factor))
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


def _file_problem(file: Path, size: int) -> str:
    """What is wrong with a file that should have ``size`` bytes (``""``: nothing)."""
    try:
        actual = file.stat().st_size
    except OSError:
        return "is missing"
    return "" if actual == size else f"has {actual} bytes, {MANIFEST} says {size}"


def _check_manifest(path: Path, replay: bool = True) -> tuple[dict[str, Any] | None, str]:
    """The manifest of a checkpoint folder if it is complete, else ``None`` and what is wrong.

    Complete: every listed file present with its size, and every replay chunk too, except at most one file of each
    parity group (:mod:`sb3_vsimba.checkpoints.store`), which the others rebuild when it is read; with
    ``replay=False`` neither the chunks nor :data:`REPLAY_FILES` are looked at. Checksums are verified when the files
    are read.
    """
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError) as error:
        return None, f"{MANIFEST} cannot be read ({error})"
    try:
        files = {name: (path / name, size) for name, size in manifest["files"].items()}
        chunks = {name: (path.parent / name, size) for name, (size, _) in manifest.get("chunks", {}).items()}
        groups = {parity: [*members, parity] for parity, members in manifest.get("parity", {}).items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        return None, f"{MANIFEST} is malformed"
    for name, (file, size) in files.items():
        if not replay and name in REPLAY_FILES:
            continue
        problem = _file_problem(file, size)
        if problem:
            return None, f"{name} {problem}"
    if not replay:
        return manifest, ""
    bad = {name: problem for name, (file, size) in chunks.items() if (problem := _file_problem(file, size))}
    if bad:
        group_of = {name: group for group in groups.values() for name in group}
        for name, problem in bad.items():
            group = group_of.get(name)
            if group is None or len(bad.keys() & set(group)) > 1:
                return None, f"{name} {problem}"
    return manifest, ""


def missing_chunks(checkpoint: Checkpoint) -> list[str]:
    """The replay chunks and parity files of a complete checkpoint that are missing or have the wrong size (each
    rebuilt by its parity group when it is read)."""
    root = checkpoint.path.parent
    return [
        name for name, (size, _) in checkpoint.manifest.get("chunks", {}).items() if _file_problem(root / name, size)
    ]


def readable_manifests(save_path: str | os.PathLike) -> list[dict[str, Any]] | None:
    """The manifests of every checkpoint folder in ``save_path``, complete or not, or ``None`` if one cannot be
    read: what the clean-up of unnamed chunks must spare."""
    manifests = []
    for path, _ in _checkpoint_folders(Path(save_path)):
        try:
            manifests.append(json.loads((path / MANIFEST).read_text()))
        except (OSError, ValueError):
            return None
    return manifests


def _checkpoint_folders(root: Path) -> Iterator[tuple[Path, int]]:
    """The ``checkpoint_<steps>_steps`` folders in ``root`` and their steps."""
    if not root.is_dir():
        return
    for path in root.iterdir():
        match = CHECKPOINT_PATTERN.match(path.name)
        if match is not None and path.is_dir():
            yield path, int(match.group(1))


def find_checkpoints(save_path: str | os.PathLike, warn: bool = True, replay: bool = True) -> list[Checkpoint]:
    """The complete checkpoints in ``save_path`` in the order they were written, the newest last (checkpoints of
    layouts before version 3, which do not record it, first, by steps); incomplete ones are skipped, with a warning
    when ``warn``.

    The order of writing, not the steps, says which checkpoint is the newest: a run resumed from an older checkpoint
    writes checkpoints of fewer steps than those it left behind.

    :param save_path: the folder given to :class:`ResumableCheckpointCallback`
    :param warn: warn about each incomplete one
    :param replay: count a checkpoint whose replay chunks are missing as incomplete (``False``: for a resume
        without the replay)
    :return: the checkpoints
    """
    checkpoints = []
    for path, steps in _checkpoint_folders(Path(save_path)):
        manifest, problem = _check_manifest(path, replay)
        if manifest is None:
            if warn:
                warnings.warn(f"Skipping the incomplete or damaged checkpoint {path}: {problem}", stacklevel=2)
            continue
        checkpoints.append(Checkpoint(path, steps, manifest))
    return sorted(checkpoints, key=lambda checkpoint: (checkpoint.sequence, checkpoint.num_timesteps))


def next_sequence(save_path: str | os.PathLike) -> int:
    """The ``sequence`` of the next checkpoint written into ``save_path``: one more than any there, complete or
    not."""
    highest = -1
    for path, _ in _checkpoint_folders(Path(save_path)):
        try:
            highest = max(highest, int(json.loads((path / MANIFEST).read_text()).get("sequence", -1)))
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return highest + 1


def latest_checkpoint(path: str | os.PathLike, replay: bool = True) -> Checkpoint:
    """The newest complete checkpoint in ``path``, or ``path`` itself if it is a checkpoint folder.

    :param path: a checkpoint folder or the folder holding them
    :param replay: see :func:`find_checkpoints`
    :return: the checkpoint
    """
    path = Path(path)
    if CHECKPOINT_PATTERN.match(path.name):
        manifest, problem = _check_manifest(path, replay)
        if manifest is None:
            raise FileNotFoundError(f"{path} is not a complete checkpoint: {problem}")
        return Checkpoint(path, int(CHECKPOINT_PATTERN.match(path.name).group(1)), manifest)  # type: ignore[union-attr]
    checkpoints = find_checkpoints(path, replay=replay)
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


def _rename_out(path: Path) -> Path:
    """Rename a checkpoint folder out of the checkpoint namespace (a ``.tmp-`` name, removed at the next start if
    the process dies), so that its deletion never leaves a half folder under a checkpoint's name."""
    doomed = path.with_name(f"{TMP_PREFIX}delete-{path.name}-{os.getpid()}")
    os.rename(path, doomed)
    return doomed


def rotate(save_path: Path, keep_last: int, newest: Checkpoint) -> list[Checkpoint]:
    """Delete all but the ``keep_last`` complete checkpoints written last, and the incomplete or damaged ones
    written before the oldest of those; return the kept ones. ``newest``, the checkpoint just written, is always
    kept, even if the listing misses it (a read of its folder that failed for a moment); a folder whose manifest
    cannot be read (an ``OSError``, perhaps for a moment) is left for a later rotation.

    The deleted folders are first renamed out and the folder fsync'ed, then removed: after a power cut an old name
    never comes back without its files (or, once the caller deletes the unused chunks, without its chunks).

    :param save_path: the checkpoint folder
    :param keep_last: complete checkpoints to keep (at least 1)
    :param newest: the checkpoint just written
    :return: the kept checkpoints, oldest first
    """
    complete = [c for c in find_checkpoints(save_path, warn=False) if c.path != newest.path] + [newest]
    kept = complete[-keep_last:]
    doomed = [checkpoint.path for checkpoint in complete[:-keep_last]]
    if kept:
        oldest_kept = kept[0].sequence
        complete_paths = {checkpoint.path for checkpoint in complete}
        for path, _ in _checkpoint_folders(save_path):
            if path in complete_paths:
                continue
            try:
                sequence = int(json.loads((path / MANIFEST).read_text()).get("sequence", -1))
            except OSError:
                continue  # maybe a moment's failure (EIO, NFS): a later rotation decides
            except (ValueError, TypeError, AttributeError):
                sequence = -1
            if sequence < oldest_kept:
                doomed.append(path)
    moved = [_rename_out(path) for path in doomed]
    if moved:
        _fsync(save_path)
    for path in moved:
        shutil.rmtree(path)
    return kept


def _copy_atomically(source: Path, target: Path) -> None:
    tmp = target.with_name(f"{TMP_PREFIX}{target.name}-{os.getpid()}")
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)
