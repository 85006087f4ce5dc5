"""Incremental replay-buffer checkpoints: one append-only copy of the buffer's arrays in checksummed chunk files.

A checkpoint's replay buffer is its small state (``replay_state.pkl``: every attribute but the large arrays,
pickled) plus, for each large array, a *row map*: which chunk file holds which rows. A checkpoint writes only the
rows written since the previous one (the buffer's rings are append-only: an add writes the row at the head and at
most one row beside it), as new chunk files in ``<save_path>/replay_chunks/``; its manifest names every chunk it
needs with its size and SHA-256. Chunk files are written once, under a unique name, and never rewritten: when the
buffer wraps, the overwritten rows go into new chunks, and a chunk is deleted once no kept checkpoint names it.

Redundancy: chunk files are shared by the checkpoints that name them, so one damaged chunk would fail every kept
checkpoint at once, and the replay is most of a run's data (hours of environment steps). Each checkpoint therefore
also writes, for every :data:`PARITY_GROUP` consecutive new chunks of one array, a parity file: their XOR (each
zero-padded to the longest). Any one missing or damaged file of a group (a chunk or the parity) is rebuilt from the
others as it is read, checked against its checksum and written back; the manifest names each group. That costs
``1 / PARITY_GROUP`` of the replay's bytes on disk and in writing, where two copies (mirrored chunks, or checkpoints
with chunks of their own) would double both, and it needs nothing at resume but the files of the damaged group.
With one damaged file anywhere, a run therefore loses at most one checkpoint interval: a damaged model, state or
manifest file fails its checkpoint alone, and the previous one is used (``keep_last >= 2``).

Counting adds: an incremental checkpoint writes the rows of the adds since the previous one, so it must know how
many there were. :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer` counts them itself; SB3's buffers count none
(``num_timesteps`` restarts with ``learn(reset_num_timesteps=True)`` while the buffer goes on), so
:func:`count_adds`, called at every step by the checkpoint callback, counts the moves of their ``pos`` and keeps the
count in the buffer (:data:`ADDS_SEEN`, pickled with it). Adds it cannot have seen (between two ``learn()`` calls
without the callback) start a new count, and the next checkpoint then writes every row.

The rows written since the previous checkpoint stay as they are until the buffer wraps round to them, so a
background thread writes them from the live arrays while training goes on (:class:`ReplaySnapshot`); the few rows
next to the head, which the next add may change, are copied on the training thread, and
:meth:`ReplaySnapshot.wait_for_adds` holds an add back that would overwrite a row not yet written. Python's file
writes and ``hashlib`` release the GIL, so the writing thread runs beside training. Checksums are computed from the
bytes as they are written and verified as the chunks are read back (:func:`read_replay_buffer`).

SB3 has no incremental buffer format (``save_replay_buffer`` pickles everything), hence this module. It knows the
rings of :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer` and of SB3's ``ReplayBuffer`` (and its subclasses
that keep its arrays: ``NStepReplayBuffer``, :class:`~sb3_vsimba.buffers.MemoryEfficientNStepReplayBuffer`);
other buffers (``DictReplayBuffer``, ``HerReplayBuffer``) are written as the full pickle, ``replay_buffer.pkl``.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import pickle
import threading
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from sb3_vsimba.buffers import FrameStackReplayBuffer, PickledFrames
from sb3_vsimba.checkpoints.layout import REPLAY_STATE_FILE, _fsync

CHUNK_DIR = "replay_chunks"
#: New chunks of one array per parity file (0: no parity files, as checkpoints of layout 2 had none).
PARITY_GROUP = 8
#: Smallest chunk file, but for an array's last one: fewer rows than this go into one chunk, with a parity as large.
MIN_CHUNK_BYTES = 2**16
#: The attribute of SB3's buffers that :func:`count_adds` keeps: ``[epoch, adds, pos, full, last action row]``, the
#: epoch one more for each new count.
ADDS_SEEN = "_checkpoint_adds_seen"
#: Largest chunk file; a range of rows is split into chunks of at most this size.
CHUNK_BYTES = 16 * 2**20
#: An array whose rows to write take at most this many bytes is copied on the training thread (no wrap can race).
COPY_BYTES = 16 * 2**20

Storage = np.ndarray | th.Tensor


class CorruptCheckpointError(OSError):
    """A file or chunk of a checkpoint is missing or differs from its size or checksum in the manifest.

    :param checkpoint: the checkpoint folder
    :param file: the file or chunk, relative to the checkpoint's parent for chunks
    :param reason: what is wrong
    """

    def __init__(self, checkpoint: Path, file: str, reason: str) -> None:
        super().__init__(f"{checkpoint}: {file} {reason}")
        self.checkpoint, self.file, self.reason = checkpoint, file, reason


def sha256_file(path: Path) -> str:
    """SHA-256 of a file, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while block := file.read(CHUNK_BYTES):
            digest.update(block)
    return digest.hexdigest()


class HashingWriter(io.RawIOBase):
    """A raw binary stream that hashes what goes through it to ``file``; :meth:`buffered` gives the
    ``io.BufferedWriter`` that SB3's ``save_to_pkl`` accepts, so ``save_replay_buffer`` writes through it.

    :param file: the open file the bytes go to (left open when the stream is closed)
    """

    def __init__(self, file: io.BufferedWriter) -> None:
        super().__init__()
        self.file = file
        self.digest = hashlib.sha256()
        self.size = 0

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:  # type: ignore[override]
        view = memoryview(data).cast("B")
        self.digest.update(view)
        self.file.write(view)
        self.size += view.nbytes
        return view.nbytes

    def buffered(self) -> io.BufferedWriter:
        return io.BufferedWriter(self, buffer_size=2**20)


def write_file(path: Path, data: bytes | memoryview) -> tuple[int, str]:
    """Write ``data`` to a new file, fsync'ed; return its size and SHA-256 (computed from the bytes written)."""
    try:
        with open(path, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
    except OSError as error:
        error.filename = error.filename or str(path)  # a failed write() does not say which file
        raise
    return memoryview(data).nbytes, hashlib.sha256(data).hexdigest()


@dataclass
class _Ring:
    """One large array of a buffer, written as a ring: an add writes row ``head`` (then ``head`` moves on), may
    rewrite the ``before`` rows behind it and may write the ``after`` rows ahead of it.

    :param name: attribute path in the buffer (``start_frames.frames``)
    :param storage: the array (a NumPy array or a torch tensor)
    :param head: the row the next add writes
    :param count: rows written so far (monotonic), for arrays indexed by add step the number of adds
    :param before: rows behind ``head`` that an add may still change
    :param after: rows from ``head`` on that are already written
    :param rows_per_add: most rows one add writes
    :param epoch: which count ``count`` belongs to (``None`` for a buffer that counts its own adds): counts of two
        epochs cannot be compared
    """

    name: str
    storage: Storage
    head: int
    count: int
    before: int = 0
    after: int = 0
    rows_per_add: int = 1
    epoch: int | None = None

    @property
    def length(self) -> int:
        return int(self.storage.shape[0])

    @property
    def row_bytes(self) -> int:
        return int(np.prod(self.storage.shape[1:], dtype=np.int64)) * _dtype(self.storage).itemsize


def _dtype(storage: Storage) -> np.dtype:
    if isinstance(storage, th.Tensor):
        return th.empty(0, dtype=storage.dtype).numpy().dtype
    return storage.dtype


def _host(storage: Storage, start: int, stop: int) -> np.ndarray:
    """Rows ``start:stop`` as a C-contiguous host array (a view for host storage, a copy from a device)."""
    rows = storage[start:stop]
    if isinstance(rows, th.Tensor):
        rows = rows.detach().cpu().numpy()
    return np.ascontiguousarray(rows)


def _sb3_ring_buffer(buffer: Any) -> bool:
    """Whether ``buffer`` has the rings of SB3's ``ReplayBuffer`` (and counts no adds of its own)."""
    return isinstance(buffer, ReplayBuffer) and not isinstance(buffer, (DictReplayBuffer, FrameStackReplayBuffer))


def _last_row(buffer: Any) -> bytes:
    return np.asarray(buffer.actions[buffer.pos - 1]).tobytes()


def count_adds(buffer: Any, continuing: bool = True) -> None:
    """Count the adds of one of SB3's ring buffers since the previous call, from the move of its ``pos``, into
    :data:`ADDS_SEEN`; other buffers are left alone. Called before every add (at most one a step), the count is
    exact; a move of more than one row, or with ``continuing=False`` any change since the previous call, means adds
    it did not see, and a new count begins.

    :param buffer: the replay buffer
    :param continuing: ``False`` where adds may have happened unseen (at the start of a ``learn()``): then the buffer
        must be as the previous call left it (position, ``full``, the newest action row)
    """
    if not _sb3_ring_buffer(buffer):
        return
    pos, full = int(buffer.pos), bool(buffer.full)
    seen = buffer.__dict__.get(ADDS_SEEN)
    moved = None if seen is None else (pos - seen[2]) % buffer.buffer_size
    unchanged = seen is not None and moved == 0 and full == seen[3] and _last_row(buffer) == seen[4]
    # No move but a new newest row: whole turns of the buffer (each add of a 1-row buffer is one), not countable.
    wrapped = moved == 0 and not unchanged
    if seen is None or (moved or 0) > 1 or wrapped or (not continuing and not unchanged):
        seen = [0 if seen is None else seen[0] + 1, 0, pos, full, b""]
    else:
        seen = [seen[0], seen[1] + moved, pos, full, b""]
    seen[4] = _last_row(buffer)
    buffer.__dict__[ADDS_SEEN] = seen


def buffer_rings(buffer: Any) -> list[_Ring] | None:
    """The rings of ``buffer``, or ``None`` for a buffer that is written as a full pickle.

    :param buffer: the replay buffer
    :return: the rings, each with the buffer's count of adds (:func:`count_adds` for SB3's buffers)
    """
    if isinstance(buffer, FrameStackReplayBuffer):
        step, pos = buffer._n_added, buffer.pos
        small = ("actions", "rewards", "dones", "timeouts", "episode_pos", "start_ids")
        # add() marks the previous slot as truncated when a reset cuts an episode: one row behind the head.
        rings = [_Ring(name, getattr(buffer, name), pos, step, before=1) for name in small]
        rings.append(_Ring("frames", buffer.frames, step % buffer._ring_rows, step))
        starts = buffer.start_frames
        per_add = buffer.n_envs * buffer.n_stack
        rings.append(
            _Ring("start_frames.frames", starts.frames, starts.head % starts.capacity, starts.head, 0, 0, per_add)
        )
        return rings
    if _sb3_ring_buffer(buffer):
        epoch, adds = buffer.__dict__.get(ADDS_SEEN, (None, 0))[:2]
        names = ["observations", "next_observations", "actions", "rewards", "dones", "timeouts"]
        # optimize_memory_usage writes the next observation into the row ahead of the head.
        present = [name for name in names if isinstance(vars(buffer).get(name), np.ndarray)]
        return [_Ring(name, getattr(buffer, name), buffer.pos, adds, 1, 1, 1, epoch) for name in present]
    return None


def _get(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


@dataclass
class _Piece:
    """Rows ``start:stop`` of a ring, taken from ``source`` (rows ``offset`` on) when written."""

    ring: str
    start: int
    stop: int
    source: Storage
    offset: int
    copied: bool


@dataclass
class _Mark:
    """What the newest complete checkpoint holds of one live array."""

    storage: weakref.ref
    length: int
    head: int
    count: int
    segments: list[list[Any]]  # [start, stop, chunk or None (zeros), first row in the chunk]
    epoch: int | None = None


@dataclass
class _Base:
    buffer: weakref.ref
    marks: dict[str, _Mark]
    chunks: dict[str, list[Any]]  # chunk or parity file name -> [size, sha256]
    groups: dict[str, list[str]]  # parity file name -> its chunks


class _ParityGroups:
    """The parity files of one checkpoint's new chunks: per array, the XOR of each :data:`PARITY_GROUP` chunks in
    the order written (see the module docstring).

    :param chunk_dir: where the files go
    :param token: unique part of their names
    :param size: chunks per group
    :param written: the list of the checkpoint's new files, appended to
    """

    def __init__(self, chunk_dir: Path, token: str, size: int, written: list[Path]) -> None:
        self.chunk_dir, self.token, self.size, self.written = chunk_dir, token, size, written
        self._open: dict[str, tuple[list[str], np.ndarray]] = {}
        #: parity file name -> its chunks
        self.groups: dict[str, list[str]] = {}
        #: parity file name -> [size, sha256]
        self.files: dict[str, list[Any]] = {}

    def add(self, ring: str, name: str, data: memoryview) -> None:
        """Fold the new chunk ``name`` of array ``ring`` into its group's parity."""
        if self.size <= 0:
            return
        values = np.frombuffer(data, dtype=np.uint8)
        members, parity = self._open.get(ring, ([], np.zeros(0, dtype=np.uint8)))
        if values.size > parity.size:
            parity = np.concatenate([parity, np.zeros(values.size - parity.size, dtype=np.uint8)])
        np.bitwise_xor(parity[: values.size], values, out=parity[: values.size])
        members.append(name)
        self._open[ring] = (members, parity)
        if len(members) >= self.size:
            self._close(ring)

    def close(self) -> None:
        """Write the parity of every group still open."""
        for ring in list(self._open):
            self._close(ring)

    def _close(self, ring: str) -> None:
        members, parity = self._open.pop(ring)
        name = f"parity-{ring}-{self.token}-{len(self.groups)}.bin"
        path = self.chunk_dir / name
        self.written.append(path)
        self.files[f"{CHUNK_DIR}/{name}"] = list(write_file(path, memoryview(parity)))
        self.groups[f"{CHUNK_DIR}/{name}"] = members


#: Buffers rebuilt by :func:`read_replay_buffer`, with what their checkpoint holds: the next checkpoint of a resumed
#: run writes only what was added since (keys are weak: a buffer that is dropped leaves no entry).
_ORIGINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _overlay(segments: list[list[Any]], start: int, stop: int, new: list[list[Any]]) -> list[list[Any]]:
    """The row map ``segments`` with rows ``start:stop`` taken from ``new`` instead."""
    out = []
    for a, b, chunk, first in segments:
        if b <= start or a >= stop:
            out.append([a, b, chunk, first])
            continue
        if a < start:
            out.append([a, start, chunk, first])
        if b > stop:
            out.append([stop, b, chunk, None if chunk is None else first + (stop - a)])
    return sorted(out + new, key=lambda segment: segment[0])


@dataclass
class ReplaySnapshot:
    """A consistent snapshot of a buffer for one checkpoint, taken on the training thread by
    :meth:`ReplayStore.snapshot` and written by :meth:`ReplayStore.write`, in a background thread or not.

    :param state: the pickled small state
    :param pieces: the rows to write, in the order the adds that follow would overwrite them
    :param rings: per ring: length, head, count, dtype, shape, rows_per_add, after, the gap (rows the adds write
        before they reach its first background row) and the background rows
    """

    buffer: Any
    state: bytes
    pieces: list[_Piece]
    rings: dict[str, dict[str, Any]]
    base: _Base | None
    progress: dict[str, int] = field(default_factory=dict)
    done: bool = False
    condition: threading.Condition = field(default_factory=threading.Condition)
    result: _Base | None = None
    written: list[Path] = field(default_factory=list)

    def _advance(self, ring: str, rows: int) -> None:
        with self.condition:
            self.progress[ring] = self.progress.get(ring, 0) + rows
            self.condition.notify_all()

    def _finish(self) -> None:
        with self.condition:
            self.done = True
            self.condition.notify_all()

    def wait_for_adds(self, adds: int) -> None:
        """Block until the background rows that ``adds`` more adds (plus one, for an add the loop makes without a
        callback step) would overwrite are written; return at once when no wrap comes near them.

        :param adds: adds the caller is about to have made since the snapshot
        """
        with self.condition:
            while not self.done:
                behind = False
                for name, ring in self.rings.items():
                    touched = (adds + 1) * ring["rows_per_add"] + ring["after"] - ring["gap"]
                    if touched > 0 and self.progress.get(name, 0) < min(touched, ring["background"]):
                        behind = True
                if not behind:
                    return
                self.condition.wait()


class ReplayStore:
    """The chunk folder of a checkpoint folder, and what its newest checkpoint holds of the live buffer.

    :param root: the ``save_path`` of the checkpoints
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.chunk_dir = self.root / CHUNK_DIR
        self._base: _Base | None = None

    def _valid_base(self, buffer: Any) -> _Base | None:
        base = self._base
        if base is not None and base.buffer() is buffer:
            return base
        origin = _ORIGINS.get(buffer)
        if origin is not None and Path(origin[0]) == self.root.resolve():
            return origin[1]
        return None

    def snapshot(self, buffer: Any) -> ReplaySnapshot | None:
        """Take the snapshot of ``buffer`` for a checkpoint (on the training thread, between two adds).

        :param buffer: the replay buffer
        :return: the snapshot, or ``None`` if the buffer is written as a full pickle
        """
        count_adds(buffer)
        rings = buffer_rings(buffer)
        if rings is None:
            return None
        base = self._valid_base(buffer)
        state = buffer.__dict__.copy()
        pieces: list[_Piece] = []
        info: dict[str, dict[str, Any]] = {}
        for ring in rings:
            length, head = ring.length, ring.head
            mark = None if base is None else base.marks.get(ring.name)
            new = None if mark is None else ring.count - mark.count
            margin = ring.before + ring.after
            incremental = (
                mark is not None
                and new is not None
                and mark.epoch == ring.epoch
                and mark.storage() is ring.storage
                and mark.length == length
                and new >= 0
                and (mark.head + new) % length == head
                and new + margin < length
            )
            if incremental:
                assert mark is not None and new is not None
                start, n_rows = (mark.head - ring.before) % length, new + margin
            else:
                start, n_rows = (head + ring.after) % length, length  # every row, the oldest first
            # The interval's last `margin` rows are those from `head - before` to `head + after`, which the next add
            # may change: copied now, with every row of a small array. The others stay until the adds wrap to them.
            background = 0 if n_rows * ring.row_bytes <= COPY_BYTES else n_rows - margin
            rows = [(start + i) % length for i in range(n_rows)]
            pieces += self._pieces(ring, rows[:background], ring.storage, copy_rows=False)
            pieces += self._pieces(ring, rows[background:], ring.storage, copy_rows=True)
            # Adds write head, head + 1, ...; the first background row is `gap` rows ahead of the head.
            gap = (start - head) % length if background else length
            info[ring.name] = {
                "length": length,
                "head": head,
                "count": ring.count,
                "dtype": _dtype(ring.storage).str,
                "shape": list(ring.storage.shape),
                "rows_per_add": ring.rows_per_add,
                "after": ring.after,
                "gap": gap,
                "background": background,
                "incremental": incremental,
                "storage": weakref.ref(ring.storage),
                "epoch": ring.epoch,
            }
            parent, _, attribute = ring.name.rpartition(".")
            if parent:
                state[parent] = nested = copy.copy(getattr(buffer, parent))
                setattr(nested, attribute, None)
            else:
                state[attribute] = None
        payload = pickle.dumps((type(buffer), state), protocol=pickle.HIGHEST_PROTOCOL)
        return ReplaySnapshot(buffer, payload, pieces, info, base)

    @staticmethod
    def _pieces(ring: _Ring, rows: list[int], storage: Storage, copy_rows: bool) -> list[_Piece]:
        """``rows`` (consecutive in the ring) as linear pieces; copied now if ``copy_rows``."""
        pieces = []
        index = 0
        while index < len(rows):
            start = rows[index]
            stop = min(ring.length, start + len(rows) - index)
            count = stop - start
            if copy_rows:
                pieces.append(_Piece(ring.name, start, stop, _host(storage, start, stop).copy(), 0, True))
            else:
                pieces.append(_Piece(ring.name, start, stop, storage, start, False))
            index += count
        return pieces

    def write(self, snapshot: ReplaySnapshot, folder: Path, token: str) -> dict[str, Any]:
        """Write the snapshot's chunks (fsync'ed) and its small state into ``folder``; return the manifest entry.

        :param snapshot: from :meth:`snapshot`
        :param folder: the checkpoint's temporary folder
        :param token: unique part of the new chunks' names
        :return: ``{"replay_buffer": ..., "chunks": ...}`` for the manifest, and the state file's size and checksum
        """
        try:
            self.chunk_dir.mkdir(exist_ok=True)
            base = snapshot.base
            chunks: dict[str, list[Any]] = {}
            groups: dict[str, list[str]] = {}
            parity = _ParityGroups(self.chunk_dir, token, PARITY_GROUP, snapshot.written)
            segments: dict[str, list[list[Any]]] = {}
            for name, ring in snapshot.rings.items():
                mark = None if base is None or not ring["incremental"] else base.marks[name]
                segments[name] = [] if mark is None else [list(s) for s in mark.segments]
            if base is not None:
                chunks.update(base.chunks)
                groups.update(base.groups)
            for index, piece, start, stop in self._blocks(snapshot):
                offset = piece.offset + start - piece.start
                rows = _host(piece.source, offset, offset + stop - start)
                if not rows.reshape(-1).view(np.uint8).any():
                    new = [start, stop, None, 0]
                else:
                    name = f"{piece.ring}-{start}-{stop}-{token}-{index}.bin"
                    path = self.chunk_dir / name
                    snapshot.written.append(path)
                    data = memoryview(rows).cast("B")
                    chunks[f"{CHUNK_DIR}/{name}"] = list(write_file(path, data))
                    parity.add(piece.ring, f"{CHUNK_DIR}/{name}", data)
                    new = [start, stop, f"{CHUNK_DIR}/{name}", 0]
                segments[piece.ring] = _overlay(segments[piece.ring], start, stop, [new])
                if not piece.copied:
                    snapshot._advance(piece.ring, stop - start)
            snapshot._finish()
            parity.close()
            chunks.update(parity.files)
            groups.update(parity.groups)
            _fsync(self.chunk_dir)
            state_size, state_sha = write_file(folder / REPLAY_STATE_FILE, snapshot.state)
            arrays = {}
            for name, ring in snapshot.rings.items():
                merged = [s for s in segments[name] if s[2] is not None]
                arrays[name] = {k: ring[k] for k in ("dtype", "shape", "head", "count")} | {"segments": merged}
            used = {s[2] for entry in arrays.values() for s in entry["segments"]}
            group_of = {member: group for group, members in groups.items() for member in members}
            used_groups = {group_of[name] for name in used if name in group_of}
            needed = used | used_groups | {member for group in used_groups for member in groups[group]}
            entry = {"format": "chunks", "state": REPLAY_STATE_FILE, "arrays": arrays}
            snapshot.result = _Base(
                weakref.ref(snapshot.buffer),
                {
                    name: _Mark(
                        ring["storage"],
                        ring["length"],
                        ring["head"],
                        ring["count"],
                        arrays[name]["segments"],
                        ring["epoch"],
                    )
                    for name, ring in snapshot.rings.items()
                },
                {name: chunks[name] for name in needed},
                {group: groups[group] for group in used_groups},
            )
            return {
                "replay_buffer": entry,
                "chunks": {name: chunks[name] for name in sorted(needed)},
                "parity": {group: groups[group] for group in sorted(used_groups)},
                "state_file": (state_size, state_sha),
            }
        finally:
            snapshot._finish()

    @staticmethod
    def _blocks(snapshot: ReplaySnapshot) -> list[tuple[int, _Piece, int, int]]:
        """The chunks to write, ``(piece index, piece, start, stop)``: each ring's rows in the order the adds
        would overwrite them, the rings interleaved by the fraction written, so that they all progress together."""
        per_ring: dict[str, list[tuple[int, _Piece, int, int]]] = {}
        rows = {name: 0 for name in snapshot.rings}
        for piece in snapshot.pieces:
            rows[piece.ring] += piece.stop - piece.start
        for index, piece in enumerate(snapshot.pieces):
            ring = snapshot.rings[piece.ring]
            row_bytes = max(1, int(np.prod(ring["shape"][1:], dtype=np.int64)) * np.dtype(ring["dtype"]).itemsize)
            # At least PARITY_GROUP chunks where the rows allow (chunks of MIN_CHUNK_BYTES or more), so that the
            # parity, as large as a group's largest chunk, costs 1 / PARITY_GROUP of the rows.
            striped = max(-(-rows[piece.ring] // max(PARITY_GROUP, 1)), MIN_CHUNK_BYTES // row_bytes)
            step = max(1, min(CHUNK_BYTES // row_bytes, striped))
            for start in range(piece.start, piece.stop, step):
                per_ring.setdefault(piece.ring, []).append((index, piece, start, min(piece.stop, start + step)))
        keyed = [(i / len(blocks), block) for blocks in per_ring.values() for i, block in enumerate(blocks)]
        return [block for _, block in sorted(keyed, key=lambda item: item[0])]

    def committed(self, snapshot: ReplaySnapshot) -> None:
        """The checkpoint of ``snapshot`` is complete: the next one writes only what is added after it."""
        self._base = snapshot.result

    def discard(self, snapshot: ReplaySnapshot) -> None:
        """Delete the chunks a failed write made (no complete checkpoint names them)."""
        for path in snapshot.written:
            path.unlink(missing_ok=True)

    def collect_garbage(self, manifests: list[dict[str, Any]]) -> None:
        """Delete every chunk that none of ``manifests`` (the kept checkpoints') names.

        :param manifests: the manifests of the complete checkpoints
        """
        if not self.chunk_dir.is_dir():
            return
        used = {name for manifest in manifests for name in manifest.get("chunks", {})}
        for path in self.chunk_dir.iterdir():
            if f"{CHUNK_DIR}/{path.name}" not in used:
                path.unlink(missing_ok=True)
        _fsync(self.chunk_dir)


def read_verified(checkpoint: Path, manifest: dict[str, Any], name: str) -> bytes:
    """The bytes of a checkpoint's file, checked against its size and checksum in the manifest.

    :param checkpoint: the checkpoint folder
    :param manifest: its manifest
    :param name: the file's name
    :return: the bytes
    :raises CorruptCheckpointError: if the file is missing or differs
    """
    try:
        data = (checkpoint / name).read_bytes()
    except OSError as error:
        raise CorruptCheckpointError(checkpoint, name, f"cannot be read ({error.strerror})") from error
    expected = manifest.get("sha256", {}).get(name)
    if len(data) != manifest["files"].get(name, len(data)):
        raise CorruptCheckpointError(checkpoint, name, f"has {len(data)} bytes, the manifest {manifest['files'][name]}")
    if expected is not None and hashlib.sha256(data).hexdigest() != expected:
        raise CorruptCheckpointError(checkpoint, name, "does not match its SHA-256 checksum in the manifest")
    return data


def _read_chunk_file(checkpoint: Path, manifest: dict[str, Any], name: str) -> bytes:
    """The bytes of one chunk or parity file, checked against its size and checksum in the manifest."""
    size, sha = manifest["chunks"][name]
    try:
        data = (checkpoint.parent / name).read_bytes()
    except OSError as error:
        raise CorruptCheckpointError(checkpoint, name, f"cannot be read ({error.strerror})") from error
    if len(data) != size:
        raise CorruptCheckpointError(checkpoint, name, f"has {len(data)} bytes, the manifest {size}")
    if hashlib.sha256(data).hexdigest() != sha:
        raise CorruptCheckpointError(checkpoint, name, "does not match its SHA-256 checksum in the manifest")
    return data


def read_chunk(checkpoint: Path, manifest: dict[str, Any], name: str) -> bytes:
    """The bytes of a chunk (or parity file) of a checkpoint, checked against its size and checksum; a missing or
    damaged one is rebuilt from the other files of its parity group (each checked too), and the rebuilt file written
    back in its place, with a warning.

    :param checkpoint: the checkpoint folder
    :param manifest: its manifest
    :param name: the chunk's or parity file's name, relative to the checkpoint's parent
    :return: the bytes
    :raises CorruptCheckpointError: if the chunk differs and its group cannot rebuild it (another of its files is
        damaged too, or the checkpoint has no parity)
    """
    try:
        return _read_chunk_file(checkpoint, manifest, name)
    except CorruptCheckpointError as damage:
        groups = manifest.get("parity", {})
        group = name if name in groups else next((g for g, members in groups.items() if name in members), None)
        if group is None:
            raise
        size, sha = manifest["chunks"][name]
        try:
            files = [f for f in (group, *groups[group]) if f != name]
            others = [_read_chunk_file(checkpoint, manifest, f) for f in files]
        except CorruptCheckpointError as second:
            raise CorruptCheckpointError(
                checkpoint,
                name,
                f"{damage.reason}, and its parity group cannot rebuild it: {second.file} {second.reason}",
            ) from damage
        rebuilt = np.zeros(max(size, *(len(other) for other in others)), dtype=np.uint8)
        for other in others:
            values = np.frombuffer(other, dtype=np.uint8)
            np.bitwise_xor(rebuilt[: values.size], values, out=rebuilt[: values.size])
        data = rebuilt[:size].tobytes()
        if hashlib.sha256(data).hexdigest() != sha:
            raise CorruptCheckpointError(
                checkpoint, name, f"{damage.reason}, and the rebuild from its parity group does not match either"
            ) from damage
        path = checkpoint.parent / name
        repair = path.with_name(f"{path.name}.repair-{os.getpid()}")
        write_file(repair, data)
        os.replace(repair, path)
        _fsync(path.parent)
        warnings.warn(
            f"{checkpoint}: {name} {damage.reason}; rebuilt from its parity group ({group}) and written back.",
            stacklevel=3,
        )
        return data


def read_replay_buffer(checkpoint: str | os.PathLike, manifest: dict[str, Any] | None = None) -> Any:
    """The replay buffer of a checkpoint, either format: rebuilt from its chunks (bitwise the buffer that
    ``load_replay_buffer`` gives for the full pickle of the same buffer, every chunk's size and checksum verified as
    it is read) or unpickled from ``replay_buffer.pkl``. ``load_checkpoint`` also sets its ``device``.

    :param checkpoint: the checkpoint folder
    :param manifest: its manifest; ``None``: read from the folder
    :return: the buffer
    :raises CorruptCheckpointError: if a chunk or the state file is missing or differs
    """
    checkpoint = Path(checkpoint)
    if manifest is None:
        manifest = json.loads((checkpoint / "manifest.json").read_text())
    if "replay_buffer" not in manifest:
        with open(checkpoint / "replay_buffer.pkl", "rb") as file:
            return pickle.load(file)
    entry = manifest["replay_buffer"]
    cls, state = pickle.loads(read_verified(checkpoint, manifest, entry["state"]))
    arrays = {name: np.zeros(spec["shape"], dtype=np.dtype(spec["dtype"])) for name, spec in entry["arrays"].items()}
    by_chunk: dict[str, list[tuple[str, list[Any]]]] = {}
    for name, spec in entry["arrays"].items():
        for segment in spec["segments"]:
            by_chunk.setdefault(segment[2], []).append((name, segment))
    for chunk, uses in by_chunk.items():
        data = read_chunk(checkpoint, manifest, chunk)
        for name, (start, stop, _, first) in uses:
            target = arrays[name]
            rows = np.frombuffer(data, dtype=target.dtype).reshape(-1, *target.shape[1:])
            target[start:stop] = rows[first : first + stop - start]
    frame_stack = issubclass(cls, FrameStackReplayBuffer)
    for name, values in arrays.items():
        parent, _, attribute = name.rpartition(".")
        holder = state if not parent else vars(state[parent])
        if frame_stack and attribute == "frames":
            # As unpickled: FrameStackReplayBuffer.__setstate__ places the frame stores by its storage_device.
            holder[attribute] = frames = PickledFrames(values.shape, values.dtype.str)
            frames.append(values.reshape(-1))
        else:
            holder[attribute] = values
    buffer = cls.__new__(cls)
    if frame_stack:
        buffer.__setstate__(state)
    else:
        buffer.__dict__.update(state)
    return buffer


def register_origin(buffer: Any, root: Path, manifest: dict[str, Any]) -> None:
    """Record that ``buffer`` was rebuilt from the checkpoint of ``manifest`` in ``root``, so that the next
    checkpoint into ``root`` writes only the rows added since (so that a preemption right after a resume still fits
    its grace period). The chunks of a checkpoint of layout 2 have no parity: they go on without it until the
    buffer overwrites their rows.

    :param buffer: the rebuilt buffer, as the model holds it
    :param root: the checkpoints' folder
    :param manifest: the checkpoint's manifest
    """
    rings = buffer_rings(buffer)
    if rings is None:
        return
    arrays = manifest["replay_buffer"]["arrays"]
    marks = {}
    for ring in rings:
        spec = arrays.get(ring.name)
        if spec is None or spec["head"] != ring.head or spec["count"] != ring.count:
            return
        marks[ring.name] = _Mark(
            weakref.ref(ring.storage), ring.length, ring.head, ring.count, spec["segments"], ring.epoch
        )
    chunks = {name: value for name, value in manifest["chunks"].items()}
    groups = {group: list(members) for group, members in manifest.get("parity", {}).items()}
    _ORIGINS[buffer] = (str(Path(root).resolve()), _Base(weakref.ref(buffer), marks, chunks, groups))
