"""Incremental replay-buffer checkpoints: one append-only copy of the buffer's arrays in checksummed chunk files.

A checkpoint's replay buffer is its small state (``replay_state.pkl``: every attribute but the large arrays,
pickled) plus, for each large array, a *row map*: which chunk file holds which rows. A checkpoint writes only the
rows written since the previous one (the buffer's rings are append-only: an add writes the row at the head and at
most one row beside it), as new chunk files in ``<save_path>/replay_chunks/``; its manifest names every chunk it
needs with its size and SHA-256. Chunk files are written once, under a unique name, and never rewritten: when the
buffer wraps, the overwritten rows go into new chunks, and a chunk is deleted once no kept checkpoint names it.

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
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from sb3_vsimba.buffers import FrameStackReplayBuffer, PickledFrames
from sb3_vsimba.checkpoints.layout import _fsync

CHUNK_DIR = "replay_chunks"
REPLAY_STATE_FILE = "replay_state.pkl"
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
    """

    name: str
    storage: Storage
    head: int
    count: int
    before: int = 0
    after: int = 0
    rows_per_add: int = 1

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


def buffer_rings(buffer: Any, adds: int) -> list[_Ring] | None:
    """The rings of ``buffer``, or ``None`` for a buffer that is written as a full pickle.

    :param buffer: the replay buffer
    :param adds: adds since the start of the run (``num_timesteps // n_envs``), the counter of SB3's buffers,
        which keep none
    :return: the rings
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
    if isinstance(buffer, ReplayBuffer) and not isinstance(buffer, DictReplayBuffer):
        names = ["observations", "next_observations", "actions", "rewards", "dones", "timeouts"]
        # optimize_memory_usage writes the next observation into the row ahead of the head.
        present = [name for name in names if isinstance(vars(buffer).get(name), np.ndarray)]
        return [_Ring(name, getattr(buffer, name), buffer.pos, adds, before=1, after=1) for name in present]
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


@dataclass
class _Base:
    buffer: weakref.ref
    marks: dict[str, _Mark]
    chunks: dict[str, list[Any]]  # chunk name -> [size, sha256]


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

    def snapshot(self, buffer: Any, adds: int) -> ReplaySnapshot | None:
        """Take the snapshot of ``buffer`` for a checkpoint (on the training thread, between two adds).

        :param buffer: the replay buffer
        :param adds: ``num_timesteps // n_envs``
        :return: the snapshot, or ``None`` if the buffer is written as a full pickle
        """
        rings = buffer_rings(buffer, adds)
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
            segments: dict[str, list[list[Any]]] = {}
            for name, ring in snapshot.rings.items():
                mark = None if base is None or not ring["incremental"] else base.marks[name]
                segments[name] = [] if mark is None else [list(s) for s in mark.segments]
            if base is not None:
                chunks.update(base.chunks)
            for index, piece, start, stop in self._blocks(snapshot):
                offset = piece.offset + start - piece.start
                rows = _host(piece.source, offset, offset + stop - start)
                if not rows.reshape(-1).view(np.uint8).any():
                    new = [start, stop, None, 0]
                else:
                    name = f"{piece.ring}-{start}-{stop}-{token}-{index}.bin"
                    path = self.chunk_dir / name
                    snapshot.written.append(path)
                    chunks[f"{CHUNK_DIR}/{name}"] = list(write_file(path, memoryview(rows).cast("B")))
                    new = [start, stop, f"{CHUNK_DIR}/{name}", 0]
                segments[piece.ring] = _overlay(segments[piece.ring], start, stop, [new])
                if not piece.copied:
                    snapshot._advance(piece.ring, stop - start)
            snapshot._finish()
            _fsync(self.chunk_dir)
            state_size, state_sha = write_file(folder / REPLAY_STATE_FILE, snapshot.state)
            arrays = {}
            for name, ring in snapshot.rings.items():
                merged = [s for s in segments[name] if s[2] is not None]
                arrays[name] = {k: ring[k] for k in ("dtype", "shape", "head", "count")} | {"segments": merged}
            used = {s[2] for entry in arrays.values() for s in entry["segments"]}
            entry = {"format": "chunks", "state": REPLAY_STATE_FILE, "arrays": arrays}
            snapshot.result = _Base(
                weakref.ref(snapshot.buffer),
                {
                    name: _Mark(ring["storage"], ring["length"], ring["head"], ring["count"], arrays[name]["segments"])
                    for name, ring in snapshot.rings.items()
                },
                {name: chunks[name] for name in used},
            )
            return {
                "replay_buffer": entry,
                "chunks": {name: chunks[name] for name in sorted(used)},
                "state_file": (state_size, state_sha),
            }
        finally:
            snapshot._finish()

    @staticmethod
    def _blocks(snapshot: ReplaySnapshot) -> list[tuple[int, _Piece, int, int]]:
        """The chunks to write, ``(piece index, piece, start, stop)``: each ring's rows in the order the adds
        would overwrite them, the rings interleaved by the fraction written, so that they all progress together."""
        per_ring: dict[str, list[tuple[int, _Piece, int, int]]] = {}
        for index, piece in enumerate(snapshot.pieces):
            ring = snapshot.rings[piece.ring]
            row_bytes = int(np.prod(ring["shape"][1:], dtype=np.int64)) * np.dtype(ring["dtype"]).itemsize
            step = max(1, CHUNK_BYTES // max(row_bytes, 1))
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
    root = checkpoint.parent
    arrays = {name: np.zeros(spec["shape"], dtype=np.dtype(spec["dtype"])) for name, spec in entry["arrays"].items()}
    by_chunk: dict[str, list[tuple[str, list[Any]]]] = {}
    for name, spec in entry["arrays"].items():
        for segment in spec["segments"]:
            by_chunk.setdefault(segment[2], []).append((name, segment))
    for chunk, uses in by_chunk.items():
        size, sha = manifest["chunks"][chunk]
        try:
            data = (root / chunk).read_bytes()
        except OSError as error:
            raise CorruptCheckpointError(checkpoint, chunk, f"cannot be read ({error.strerror})") from error
        if len(data) != size:
            raise CorruptCheckpointError(checkpoint, chunk, f"has {len(data)} bytes, the manifest {size}")
        if hashlib.sha256(data).hexdigest() != sha:
            raise CorruptCheckpointError(checkpoint, chunk, "does not match its SHA-256 checksum in the manifest")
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


def register_origin(buffer: Any, root: Path, manifest: dict[str, Any], adds: int) -> None:
    """Record that ``buffer`` was rebuilt from the checkpoint of ``manifest`` in ``root``, so that the next
    checkpoint into ``root`` writes only the rows added since.

    :param buffer: the rebuilt buffer, as the model holds it
    :param root: the checkpoints' folder
    :param manifest: the checkpoint's manifest
    :param adds: ``num_timesteps // n_envs`` of the checkpoint
    """
    rings = buffer_rings(buffer, adds)
    if rings is None:
        return
    arrays = manifest["replay_buffer"]["arrays"]
    marks = {}
    for ring in rings:
        spec = arrays.get(ring.name)
        if spec is None or spec["head"] != ring.head or spec["count"] != ring.count:
            return
        marks[ring.name] = _Mark(weakref.ref(ring.storage), ring.length, ring.head, ring.count, spec["segments"])
    chunks = {name: value for name, value in manifest["chunks"].items()}
    _ORIGINS[buffer] = (str(Path(root).resolve()), _Base(weakref.ref(buffer), marks, chunks))
