"""Replay memory that keeps each frame of frame-stacked observations once (docs/recipe.md, Replay memory).

SB3's ``ReplayBuffer`` stores every stacked observation twice (``obs`` and ``next_obs``): 500k transitions
of ``(9, 84, 84)`` uint8 take 63.5 GB, and its ``optimize_memory_usage`` cannot be combined with timeout
handling or with ``NStepReplayBuffer``. :class:`FrameStackReplayBuffer` stores one frame per transition (the
newest frame of ``next_obs``) plus the frames of each episode's first observation, and rebuilds both stacks
at sample time.
"""

import contextlib
import copy
import logging
import math
import os
import warnings
from collections import deque
from collections.abc import Iterator
from typing import Any

import numpy as np
import psutil
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vsimba.errors import InvalidValueError

Storage = np.ndarray | th.Tensor

logger = logging.getLogger(__name__)

#: ``storage_device="auto"`` keeps the frames on the GPU only if this much device memory stays free beside them (for
#: the networks, activations and batches): the larger of these bytes and this fraction of the device's memory.
AUTO_MARGIN_BYTES = 2 * 1024**3
AUTO_MARGIN_FRACTION = 0.1
#: The share of the GPU that the process may use, in (0, 1]: ``sb3-vsimba sweep`` sets it for runs with a fractional
#: ``--gpus-per-run``. ``storage_device="auto"`` then plans for that share of the GPU's memory: runs that start
#: together each see the whole GPU free, and would each put their frames there.
GPU_SHARE_ENV = "SB3_VSIMBA_GPU_SHARE"
#: Size of the host chunks in which a device-stored frame store is copied into a pickle.
PICKLE_CHUNK_BYTES = 64 * 1024**2


class InsufficientMemoryError(MemoryError):
    """The replay buffer at full capacity would not fit in the available memory (checked before allocating)."""


def _start_capacity(rows: int, n_envs: int, n_stack: int) -> int:
    """Episode-start frames reserved: enough for episodes of >= 100 transitions (one stored frame each)."""
    return math.ceil(rows * n_envs / 100) + n_envs * n_stack


def estimate_memory(
    buffer_size: int,
    frame_shape: tuple[int, ...],
    action_dim: int,
    n_envs: int = 1,
    n_stack: int = 3,
    dtype: np.dtype | type = np.uint8,
    action_dtype: np.dtype | type = np.float32,
) -> tuple[int, int]:
    """Bytes a :class:`FrameStackReplayBuffer` holds at full capacity, as it checks before allocating.

    :param buffer_size: transitions of all envs together (the buffer's ``buffer_size``)
    :param frame_shape: shape of one frame, e.g. ``(3, 84, 84)``
    :param action_dim: size of an action
    :param n_envs: parallel envs
    :param n_stack: frames per stacked observation
    :param dtype: dtype of the frames
    :param action_dtype: dtype of the stored actions
    :return: bytes of the frames (on the storage device) and of the other arrays (host RAM)
    """
    rows = max(buffer_size // n_envs, 1)
    frame_bytes = math.prod(frame_shape) * np.dtype(dtype).itemsize
    frames = ((rows + n_stack) * n_envs + _start_capacity(rows, n_envs, n_stack)) * frame_bytes
    # action, float32 reward/done/timeout, uint8 episode_pos, int64 start_ids; the last stacked next_obs per env
    per_slot = action_dim * np.dtype(action_dtype).itemsize + 3 * 4 + 1 + 8 * n_stack
    host = rows * n_envs * per_slot + n_envs * (n_stack * frame_bytes + 1)
    return frames, host


def _allocate(shape: tuple[int, ...], dtype: np.dtype, device: th.device | None) -> Storage:
    """Zero-filled storage: a NumPy array (``device=None``) or a tensor on ``device``.

    ``np.zeros`` maps untouched pages lazily, so host memory is only used as the buffer fills; a CPU tensor
    shares such an array instead of zero-filling (and touching) every page as ``th.zeros`` would.
    """
    if device is None:
        return np.zeros(shape, dtype=dtype)
    if device.type == "cpu":
        return th.from_numpy(np.zeros(shape, dtype=dtype))
    return th.zeros(shape, dtype=th.from_numpy(np.zeros(0, dtype=dtype)).dtype, device=device)


def _indices(storage: Storage, *indices: np.ndarray) -> tuple[np.ndarray | th.Tensor, ...]:
    """Index arrays in the form ``storage`` accepts (only these small integer arrays cross to the device)."""
    if isinstance(storage, th.Tensor):
        return tuple(th.as_tensor(index, device=storage.device) for index in indices)
    return indices


def _take(storage: Storage, rows: np.ndarray, out: th.Tensor | None = None) -> Storage:
    """``storage[rows]`` for 1-D ``rows`` (into ``out`` for a tensor ``storage``); tensors use ``index_select``, a
    cheaper kernel than advanced indexing."""
    if isinstance(storage, th.Tensor):
        return th.index_select(storage, 0, th.as_tensor(rows, device=storage.device), out=out)
    return storage[rows]


def _values(storage: Storage, values: np.ndarray) -> np.ndarray | th.Tensor:
    """``values`` in the form ``storage`` accepts for an assignment."""
    if isinstance(storage, th.Tensor):
        return th.as_tensor(values).to(storage.device)
    return values


def _numpy_dtype(storage: Storage) -> np.dtype:
    if isinstance(storage, th.Tensor):
        return th.empty(0, dtype=storage.dtype).numpy().dtype
    return storage.dtype


def _nbytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return math.prod(shape) * np.dtype(dtype).itemsize


class PickledFrames:
    """A frame store as it comes out of a pickle: flat NumPy chunks, whatever device held the frames when pickled,
    put in place by :meth:`place` (from :meth:`FrameStackReplayBuffer.__setstate__`).

    :param shape: Shape of the frame store
    :param dtype: NumPy dtype string of the frames
    """

    def __init__(self, shape: tuple[int, ...], dtype: str) -> None:
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)
        self.chunks: list[np.ndarray] = []

    # The unpickler (and copy.deepcopy) hands over the chunks streamed by FramesToPickle through these.
    def append(self, chunk: np.ndarray) -> None:
        self.chunks.append(chunk)

    def extend(self, chunks: list[np.ndarray]) -> None:
        self.chunks.extend(chunks)

    def place(self, device: th.device | None) -> Storage:
        """The frames as NumPy storage (``device=None``) or a tensor on ``device``, releasing the chunks.

        A single host chunk becomes the storage without a copy (a host-stored buffer is pickled as one chunk, and
        a protocol-5 pickle loads it as a writable array); several chunks are copied one at a time into storage
        allocated on ``device``, so a GPU never holds a second copy.

        :param device: ``None`` for NumPy storage, else the torch device of the storage
        :return: the frame storage
        """
        chunks, self.chunks = self.chunks, []
        if sum(chunk.size for chunk in chunks) != math.prod(self.shape):
            raise ValueError(
                f"Corrupt pickled frame store: chunks of {[c.size for c in chunks]} values for {self.shape}"
            )
        if len(chunks) == 1 and (device is None or device.type == "cpu"):
            frames = chunks[0] if chunks[0].flags.writeable else chunks[0].copy()
            frames = frames.astype(self.dtype, copy=False).reshape(self.shape)
            return frames if device is None else th.from_numpy(frames)
        storage = _allocate(self.shape, self.dtype, device)
        flat = storage.reshape(-1)
        start = 0
        while chunks:
            chunk = chunks.pop(0)
            flat[start : start + chunk.size] = _values(flat, chunk)
            start += chunk.size
        return storage


class FramesToPickle:
    """Stand-in for a frame store in a buffer's pickled state: it pickles as :class:`PickledFrames`, its data streamed
    into the pickle rather than copied beside the store.

    Host storage (a NumPy array or a CPU tensor) goes as one NumPy view of itself, which pickle protocol 5 (SB3's
    ``save_to_pkl`` uses the highest) writes straight from the store's memory: no copy. Device storage goes in
    host chunks of :data:`PICKLE_CHUNK_BYTES`, each copied when the pickler reaches it: one host copy of the frames
    while pickling (torch's own tensor pickling holds two, the host tensor and its serialised bytes). The unpickler
    keeps the loaded chunks until it returns: loading a device-stored pickle holds one host copy for that time.

    :param storage: The frame store
    """

    def __init__(self, storage: Storage) -> None:
        self.storage = storage

    def __reduce__(self) -> tuple[Any, ...]:
        args = (tuple(self.storage.shape), _numpy_dtype(self.storage).str)
        return PickledFrames, args, None, self._chunks()

    def _chunks(self) -> Iterator[np.ndarray]:
        storage = self.storage
        if isinstance(storage, np.ndarray):
            yield np.ascontiguousarray(storage).reshape(-1)
        elif storage.device.type == "cpu":
            yield storage.contiguous().numpy().reshape(-1)
        else:
            yield from self._staged_chunks(max(1, PICKLE_CHUNK_BYTES // storage.element_size()))

    def _staged_chunks(self, chunk_size: int) -> Iterator[np.ndarray]:
        """The tensor's values in flat host chunks of ``chunk_size``, each copied when the pickler asks for it.

        The pickler's memo keeps every pickled chunk alive until it returns, so a device store costs one host copy
        of the frames while it is pickled; reusing one staging chunk would be smaller but is only correct while the
        pickler writes each chunk before it asks for the next, which CPython's C pickler does not (it reads one ahead).
        """
        assert isinstance(self.storage, th.Tensor)
        flat = self.storage.reshape(-1)
        for start in range(0, flat.numel(), chunk_size):
            yield flat[start : start + chunk_size].cpu().numpy()


def auto_storage_device(device: th.device, frames_bytes: int) -> th.device | None:
    """What ``storage_device="auto"`` picks: ``device`` if it is a CUDA device and ``frames_bytes`` fit in its free
    memory with the margin of :data:`AUTO_MARGIN_BYTES` / :data:`AUTO_MARGIN_FRACTION`, else ``None`` (host NumPy
    storage). With :data:`GPU_SHARE_ENV` set (a run of a sweep with a fractional ``--gpus-per-run``), the frames
    and the margin must fit in that share of the device's memory as well as in its free memory. The choice is
    logged (``logging`` at INFO level, logger ``sb3_vsimba.buffers``) with the sizes.

    :param device: The device batches are sampled for
    :param frames_bytes: Bytes of the frame store at full capacity
    :return: the storage device, or ``None`` for host NumPy storage
    """
    if device.type != "cuda" or not th.cuda.is_available():
        reason = "CUDA is not available" if device.type == "cuda" else f"batches are sampled for {device}"
        logger.info(
            "FrameStackReplayBuffer(storage_device='auto'): the frames (%.2f GB at full capacity) go to host "
            "memory: %s.",
            frames_bytes / 1e9,
            reason,
        )
        return None
    free, total = th.cuda.mem_get_info(device)
    share = _gpu_share()
    budget = total if share is None else int(share * total)
    margin = max(AUTO_MARGIN_BYTES, int(AUTO_MARGIN_FRACTION * budget))
    fits = frames_bytes + margin <= min(free, budget)
    logger.info(
        "FrameStackReplayBuffer(storage_device='auto'): the frames (%.2f GB at full capacity) go to %s: %.2f GB of "
        "%s are free%s, %.2f GB are kept free beside the frames.",
        frames_bytes / 1e9,
        device if fits else "host memory",
        free / 1e9,
        device,
        "" if share is None else f", this run's share ({GPU_SHARE_ENV}={share:g}) is {budget / 1e9:.2f} GB",
        margin / 1e9,
    )
    return device if fits else None


def _gpu_share() -> float | None:
    """The GPU share of :data:`GPU_SHARE_ENV` (``None``: unset, the whole GPU)."""
    text = os.environ.get(GPU_SHARE_ENV, "").strip()
    if not text:
        return None
    try:
        share = float(text)
    except ValueError:
        share = math.nan
    if not 0 < share <= 1:
        raise InvalidValueError(
            f"{GPU_SHARE_ENV}={text!r} must be the share of the GPU this process may use, a number in (0, 1] "
            "(sb3-vsimba sweep sets it from --gpus-per-run); unset it to plan for the whole GPU."
        )
    return share


class EpisodeStartFrames:
    """The frames of each episode's first observation, in a FIFO ring addressed by absolute ids.

    The first observation of an episode is the only one whose frames are not the newest frame of some
    transition's ``next_obs``: it holds the reset frame and whatever padding the frame stacker used (zeros for
    SB3's ``VecFrameStack``, copies of the reset frame for DMC). Each distinct non-zero frame is kept once, so
    both of those paddings cost one frame per episode. Episodes leave the buffer in the order they entered it,
    so their frames are released first in, first out. When episodes are so short that the ring is full, it
    grows rather than drop frames that live transitions still need, warning the first time only: the store
    doubles each time, so one short run would otherwise warn several times about the same cause.

    :param capacity: Initial number of frames
    :param frame_shape: Shape of one frame
    :param dtype: Frame dtype
    :param device: ``None`` for NumPy storage, else the torch device holding the frames
    """

    # Whether the store warned that it grows (a class default, for stores pickled before it existed).
    _growth_warned = False

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], dtype: np.dtype, device: th.device | None) -> None:
        self.frame_shape = frame_shape
        self.dtype = dtype
        self.device = device
        self.frames = _allocate((capacity, *frame_shape), dtype, device)
        self.head = 0  # id of the next frame stored
        self.tail = 0  # id of the oldest frame still referenced
        # (add step from which an episode's frames are unused, head after they were stored)
        self._expiry: deque[tuple[int, int]] = deque()

    @property
    def capacity(self) -> int:
        return self.frames.shape[0]

    def push(self, frames: np.ndarray, expires_at: int) -> int:
        """Store ``frames`` (``(k, *frame_shape)``, ``k >= 1``).

        :param frames: The frames to store
        :param expires_at: The add step from which no transition in the buffer refers to them
        :return: The id of the first stored frame; the others follow consecutively
        """
        if self.head + len(frames) - self.tail > self.capacity:
            self._grow(max(2 * self.capacity, self.head + len(frames) - self.tail))
        ids = np.arange(self.head, self.head + len(frames))
        (rows,) = _indices(self.frames, ids % self.capacity)
        self.frames[rows] = _values(self.frames, frames)
        first = self.head
        self.head += len(frames)
        self._expiry.append((expires_at, self.head))
        return first

    def expire(self, step: int) -> None:
        """Release the frames of the episodes that no transition refers to from add step ``step`` on.

        :param step: the add step from which on the released episodes' frames are no longer referred to
        """
        while self._expiry and self._expiry[0][0] <= step:
            self.tail = self._expiry.popleft()[1]

    def gather(self, ids: np.ndarray) -> Storage:
        """The frames with the given ids; id ``-1`` stands for an all-zero frame.

        :param ids: frame ids
        :return: the frames, one per id
        """
        frames = _take(self.frames, ids % self.capacity)
        (zero,) = _indices(frames, ids < 0)
        frames[zero] = 0
        return frames

    def _grow(self, capacity: int) -> None:
        frame_bytes = math.prod(self.frame_shape) * self.dtype.itemsize
        if not self._growth_warned:
            self._growth_warned = True
            warnings.warn(
                f"FrameStackReplayBuffer: episodes are short for the buffer size, the episode-start frame store "
                f"grows from {self.capacity} to {capacity} frames ({capacity * frame_bytes / 1e9:.2f} GB), beyond "
                "the memory estimated at construction (said once: it grows further as needed without a warning)."
            )
        live = np.arange(self.tail, self.head)
        frames = _allocate((capacity, *self.frame_shape), self.dtype, self.device)
        (rows,) = _indices(frames, live % capacity)
        frames[rows] = _take(self.frames, live % self.capacity)
        self.frames = frames


class FrameStackView:
    """Read-only stand-in for ``ReplayBuffer.observations`` / ``next_observations``.

    ``view[slots, envs]`` rebuilds the stacks of those transitions, so SB3's
    ``NStepReplayBuffer._get_samples`` (n-step windows, write-head cut, reward scaling) runs unchanged on a
    :class:`FrameStackReplayBuffer`.

    :param buffer: The buffer whose frames are read
    :param offset: 0 for observations, 1 for next observations (stacks one frame later)
    """

    def __init__(self, buffer: "FrameStackReplayBuffer", offset: int) -> None:
        self.buffer = buffer
        self.offset = offset

    @property
    def shape(self) -> tuple[int, ...]:
        return (self.buffer.buffer_size, self.buffer.n_envs, *self.buffer.obs_shape)

    def __getitem__(self, key: tuple[Any, Any]) -> Storage:
        if not (isinstance(key, tuple) and len(key) == 2):
            raise IndexError(
                f"Index a FrameStackView with (slot indices, env indices), as ReplayBuffer does; got {key!r}"
            )
        slots, envs = np.broadcast_arrays(np.asarray(key[0]), np.asarray(key[1]))
        stacks = self.buffer._stacks(slots.ravel(), envs.ravel(), self.offset)
        return stacks.reshape(*slots.shape, *self.buffer.obs_shape)


class FrameStackReplayBuffer(NStepReplayBuffer):
    """n-step replay buffer for frame-stacked observations that stores each frame once (docs/recipe.md, Replay memory).

    Sampling has exactly the semantics of SB3's ``NStepReplayBuffer`` (whose ``_get_samples`` it reuses):
    ``R_n = sum_k gamma^k r_k`` cut at the first termination or truncation, ``discounts`` =
    ``gamma^(steps used)``, ``dones`` = termination at the window end, windows never cross an episode boundary
    or the write head, and the env's ``VecNormalize`` (or ``VecReturnScaling``) scales the raw stored rewards
    at sampling time, per step before summing.

    Storage per transition is the newest frame of ``next_obs``; the frames of an episode's first observation
    go to :class:`EpisodeStartFrames`. ``add`` checks that ``next_obs`` is ``obs`` shifted by one frame and
    that an episode's observation continues the previous ``next_obs``, so what the buffer rebuilds is exactly
    what the policy saw, padding included. An observation that does not continue an episode left open (the
    env was reset without ``done``, e.g. by a new ``learn()`` call after ``load_replay_buffer``) closes that
    episode as truncated, so n-step windows never run from one episode into the next (like HER's
    ``truncate_last_trajectory``).

    :param buffer_size: Max number of transitions (over all envs)
    :param observation_space: The stacked observation space, e.g. ``(9, 84, 84)`` for 3 RGB frames
    :param action_space: Action space
    :param device: PyTorch device of the sampled batches
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Must be ``False``: this buffer already keeps every frame once
    :param handle_timeout_termination: Treat truncation (``TimeLimit.truncated``) as non-terminal
    :param n_stack: Number of frames per observation (3 in the paper)
    :param n_steps: Number of steps of the n-step return (3 in the paper; docs/recipe.md, n-step returns)
    :param gamma: Discount of the n-step return
    :param channels_order: Axis the frames are stacked on, ``"first"`` or ``"last"``; ``None`` detects it
        as ``VecFrameStack`` does (smallest dimension of an image space, else last)
    :param storage_device: ``None`` keeps frames in host NumPy arrays; a torch device (e.g. ``"cuda"``) keeps
        them in tensors there and samples by torch indexing, without host-to-device copies of whole stacks;
        ``"auto"`` picks ``device`` when it is a CUDA device whose free memory holds the frames at full capacity
        with a margin, else the host (:func:`auto_storage_device`, which logs the choice). A pickled buffer is
        device-agnostic: unpickling places the frames by this setting again, on the host where CUDA is missing.
    :param check_memory: Raise :class:`InsufficientMemoryError` before allocating if the buffer at full capacity
        would not fit in the available memory (host RAM, or the storage device's free memory for the frames)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_stack: int = 3,
        n_steps: int = 3,
        gamma: float = 0.99,
        channels_order: str | None = None,
        storage_device: th.device | str | None = None,
        check_memory: bool = True,
    ) -> None:
        if not isinstance(observation_space, spaces.Box):
            raise TypeError(f"FrameStackReplayBuffer needs a Box observation space (stacks), got {observation_space}")
        if optimize_memory_usage:
            raise ValueError(
                "FrameStackReplayBuffer already stores every frame once: pass optimize_memory_usage=False "
                "(SB3's variant cannot be combined with timeout handling or n-step returns)."
            )
        if not 1 <= n_stack < 255 or n_steps < 1:
            raise ValueError(f"Need 1 <= n_stack < 255 and n_steps >= 1, got n_stack={n_stack}, n_steps={n_steps}")
        # Bypass NStepReplayBuffer/ReplayBuffer.__init__: they allocate full obs and next_obs arrays.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.n_steps = n_steps
        self.gamma = gamma
        self.n_stack = n_stack
        self.channels_first = self._detect_channels_first(observation_space, channels_order)

        stack_axis = 0 if self.channels_first else len(self.obs_shape) - 1
        if self.obs_shape[stack_axis] % n_stack:
            raise ValueError(
                f"The observation shape {self.obs_shape} cannot hold n_stack={n_stack} frames on its "
                f"{'first' if self.channels_first else 'last'} axis: pass the n_stack and channels_order of "
                "the frame stacker that produced these observations."
            )
        frame_shape = list(self.obs_shape)
        frame_shape[stack_axis] //= n_stack
        self.frame_shape = tuple(frame_shape)
        dtype = np.dtype(observation_space.dtype)
        #: The storage_device asked for (``None``, ``"auto"`` or a device name), resolved again when unpickled.
        self.requested_storage_device = None if storage_device is None else str(storage_device)
        if self.requested_storage_device not in (None, "auto"):
            storage_device = th.device(storage_device)
            if storage_device.type == "cuda" and not th.cuda.is_available():
                raise ValueError(
                    "storage_device='cuda' was requested but CUDA is not available: use storage_device=None or 'auto'"
                )

        # Frames of the newest B + n_stack steps: the oldest transition's obs needs n_stack frames before it.
        self._ring_rows = self.buffer_size + n_stack
        start_capacity = _start_capacity(self.buffer_size, n_envs, n_stack)
        action_dtype = np.dtype(self._maybe_cast_dtype(action_space.dtype))
        frames, host = estimate_memory(
            buffer_size, self.frame_shape, self.action_dim, n_envs, n_stack, dtype, action_dtype
        )
        self.storage_device = (
            auto_storage_device(self.device, frames) if self.requested_storage_device == "auto" else storage_device
        )
        if check_memory:
            self._check_memory(frames=frames, host=host)

        self.frames = _allocate((self._ring_rows, n_envs, *self.frame_shape), dtype, self.storage_device)
        self.start_frames = EpisodeStartFrames(start_capacity, self.frame_shape, dtype, self.storage_device)
        self.actions = np.zeros((self.buffer_size, n_envs, self.action_dim), dtype=action_dtype)
        self.rewards = np.zeros((self.buffer_size, n_envs), dtype=np.float32)
        self.dones = np.zeros((self.buffer_size, n_envs), dtype=np.float32)
        self.timeouts = np.zeros((self.buffer_size, n_envs), dtype=np.float32)
        # Position in the episode, capped at n_stack (from there on, stacks need no episode-start frame).
        self.episode_pos = np.zeros((self.buffer_size, n_envs), dtype=np.uint8)
        # Per stack position of the episode's first observation: EpisodeStartFrames id, -1 for a zero frame.
        self.start_ids = np.zeros((self.buffer_size, n_envs, n_stack), dtype=np.int64)
        self._last_next_obs = np.zeros((n_envs, *self.obs_shape), dtype=dtype)
        self._episode_open = np.zeros(n_envs, dtype=bool)
        self._n_added = 0

    @property
    def observations(self) -> FrameStackView:  # type: ignore[override]
        return FrameStackView(self, offset=0)

    @property
    def next_observations(self) -> FrameStackView:  # type: ignore[override]
        return FrameStackView(self, offset=1)

    @staticmethod
    def _detect_channels_first(observation_space: spaces.Box, channels_order: str | None) -> bool:
        if channels_order is None:
            return is_image_space(observation_space) and is_image_space_channels_first(observation_space)
        if channels_order not in ("first", "last"):
            raise ValueError(f"channels_order must be 'first', 'last' or None (auto-detect), got {channels_order!r}")
        return channels_order == "first"

    def _check_memory(self, frames: int, host: int) -> None:
        """Raise if ``frames`` bytes (on the storage device) plus ``host`` bytes of RAM do not fit."""
        needs = [(frames + host, "RAM", psutil.virtual_memory().available)]
        if self.storage_device is not None and self.storage_device.type == "cuda":
            needs = [
                (frames, str(self.storage_device), th.cuda.mem_get_info(self.storage_device)[0]),
                (host, "RAM", needs[0][2]),
            ]
        for needed, where, available in needs:
            if needed > available:
                fitting = int(self.buffer_size * self.n_envs * available / needed)
                raise InsufficientMemoryError(
                    f"FrameStackReplayBuffer at full capacity (buffer_size={self.buffer_size * self.n_envs}) "
                    f"needs {needed} bytes ({needed / 1e9:.2f} GB) of {where}, but only {available} bytes "
                    f"({available / 1e9:.2f} GB) are available. Use a smaller buffer_size (about {fitting} "
                    "fits), or pass check_memory=False to allocate anyway (memory is touched as the buffer fills)."
                )

    def _split(self, stacks: np.ndarray) -> np.ndarray:
        """``(n_envs, *obs_shape)`` stacks -> ``(n_envs, n_stack, *frame_shape)`` frames, oldest first."""
        if self.channels_first:
            return stacks.reshape(len(stacks), self.n_stack, *self.frame_shape)
        frames = stacks.reshape(len(stacks), *self.obs_shape[:-1], self.n_stack, self.frame_shape[-1])
        return np.moveaxis(frames, -2, 1)

    def _join(self, frames: Storage) -> Storage:
        """Inverse of :meth:`_split`."""
        if not self.channels_first:
            frames = frames.movedim(1, -2) if isinstance(frames, th.Tensor) else np.moveaxis(frames, 1, -2)
        return frames.reshape(len(frames), *self.obs_shape)

    def _as_stacks(self, stacks: np.ndarray, name: str) -> np.ndarray:
        stacks = np.asarray(stacks)
        if stacks.shape != (self.n_envs, *self.obs_shape):
            expected = (self.n_envs, *self.obs_shape)
            raise ValueError(f"{name} has shape {stacks.shape}, expected (n_envs, *obs_shape) = {expected}")
        dtype = self._last_next_obs.dtype
        if not np.can_cast(stacks.dtype, dtype, "safe"):
            raise TypeError(
                f"{name} has dtype {stacks.dtype}, but the buffer stores {dtype} frames (a cast would wrap or truncate "
                "values): pass observations of the observation space's dtype."
            )
        return stacks

    def _check_step(
        self, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: list[dict]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Refuse a transition's action, reward, done or infos before ``add`` stores anything of it.

        :return: action, reward, done and the truncation flags converted to the storage dtypes (a conversion that
            fails, e.g. of strings, fails here, before any write)
        """
        if np.size(action) != self.n_envs * self.action_dim:
            raise ValueError(
                f"action has shape {np.shape(action)}, expected (n_envs, action_dim) = {(self.n_envs, self.action_dim)}"
            )
        for name, value in (("reward", reward), ("done", done)):
            if np.shape(value) != (self.n_envs,):
                raise ValueError(f"{name} has shape {np.shape(value)}, expected (n_envs,) = ({self.n_envs},)")
        if len(infos) != self.n_envs:
            raise ValueError(f"infos has {len(infos)} dicts, expected one per env ({self.n_envs})")
        with np.errstate(over="ignore"):
            overflows = np.isfinite(reward) & ~np.isfinite(np.asarray(reward, dtype=self.rewards.dtype))
        if overflows.any():
            raise ValueError(
                f"The reward {np.asarray(reward)[overflows][0]} overflows the buffer's {self.rewards.dtype} storage: "
                "rescale the env's rewards."
            )
        if not all(isinstance(info, dict) for info in infos):
            raise ValueError(f"infos must be one dict per env, got {[type(info).__name__ for info in infos]}")
        truncated = [info.get("TimeLimit.truncated", False) for info in infos] if self.handle_timeout_termination else 0
        converted = []
        for name, value, storage in (
            ("action", action, self.actions),
            ("reward", reward, self.rewards),
            ("done", done, self.dones),
            ("infos' TimeLimit.truncated", truncated, self.timeouts),
        ):
            try:
                converted.append(np.asarray(value, dtype=storage.dtype))
            except (TypeError, ValueError) as error:
                raise ValueError(f"{name} cannot be stored as {storage.dtype} ({error}); got {value!r}") from error
        action, reward, done, truncated = converted
        return action.reshape((self.n_envs, self.action_dim)), reward, done, np.broadcast_to(truncated, (self.n_envs,))

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        obs = self._as_stacks(obs, "obs")
        next_obs = self._as_stacks(next_obs, "next_obs")
        action, reward, done, truncated = self._check_step(action, reward, done, infos)
        obs_frames, next_frames = self._split(obs), self._split(next_obs)
        shifted = (obs_frames[:, 1:] == next_frames[:, :-1]).reshape(self.n_envs, -1).all(axis=1)
        if not shifted.all():
            raise ValueError(
                f"next_obs of env {np.flatnonzero(~shifted)[0]} is not obs shifted by one frame: these are not "
                f"stacks of n_stack={self.n_stack} frames on the {'first' if self.channels_first else 'last'} "
                "axis. Pass the n_stack and channels_order of the frame stacker (as in VecFrameStack). A "
                "VecNormalize that normalises observations (norm_obs=True) also breaks the frames; use "
                "norm_obs=False (the policy scales pixels itself)."
            )

        step = self._n_added
        self.start_frames.expire(step)
        previous = (self.pos - 1) % self.buffer_size
        continues = self._episode_open & (obs == self._last_next_obs).reshape(self.n_envs, -1).all(axis=1)
        self.timeouts[previous, self._episode_open & ~continues] = 1.0

        episode_pos = np.where(continues, np.minimum(self.episode_pos[previous].astype(np.int64) + 1, self.n_stack), 0)
        start_ids = self.start_ids[previous].copy()
        for env_idx in np.flatnonzero(~continues):
            start_ids[env_idx] = self._store_episode_start(obs_frames[env_idx], step)

        self.frames[step % self._ring_rows] = _values(self.frames, next_frames[:, -1])
        self.episode_pos[self.pos] = episode_pos
        self.start_ids[self.pos] = start_ids
        self.actions[self.pos] = action
        self.rewards[self.pos] = reward
        self.dones[self.pos] = done
        # Always written: a slot may hold an episode cut by a reset (above) from its previous pass.
        self.timeouts[self.pos] = truncated

        self._last_next_obs[...] = next_obs
        self._episode_open = ~done.astype(bool)
        self._n_added += 1
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _store_episode_start(self, frames: np.ndarray, step: int) -> np.ndarray:
        """Store the distinct non-zero frames of an episode's first observation; return per-position ids."""
        ids = np.full(self.n_stack, -1, dtype=np.int64)
        distinct: list[np.ndarray] = []
        for position, frame in enumerate(frames):
            if not frame.any():
                continue
            match = next((i for i, kept in enumerate(distinct) if np.array_equal(kept, frame)), None)
            if match is None:
                distinct.append(frame)
                match = len(distinct) - 1
            ids[position] = match
        if distinct:
            # Transitions of steps step .. step + n_stack - 1 may refer to these frames; the last of them is
            # overwritten at step + n_stack - 1 + buffer_size.
            first = self.start_frames.push(np.stack(distinct), expires_at=step + self.n_stack - 1 + self.buffer_size)
            ids[ids >= 0] += first
        return ids

    def _stacks(self, slots: np.ndarray, envs: np.ndarray, offset: int) -> Storage:
        """Rebuild the stacks of transitions ``(slots, envs)`` (1-D), by vectorised indexing.

        An episode's frames form the sequence ``V = [first observation's n_stack frames, newest frame of each
        next_obs]``; a transition at episode position ``d`` has ``obs = V[d : d + n]`` and
        ``next_obs = V[d + 1 : d + 1 + n]``. Positions ``>= n`` are frames of the previous steps in the ring.
        """
        steps = self._n_added - 1 - (self.pos - 1 - slots) % self.buffer_size
        positions = np.arange(self.n_stack) + offset
        rows = (steps[:, None] + positions - self.n_stack) % self._ring_rows * self.n_envs + envs[:, None]
        ring = self.frames.reshape(self._ring_rows * self.n_envs, *self.frame_shape)
        out = self._gather_target(offset, len(slots))
        frames = _take(ring, rows.ravel(), out).reshape(len(slots), self.n_stack, *self.frame_shape)
        in_sequence = self.episode_pos[slots, envs].astype(np.int64)[:, None] + positions
        sample_idx, stack_idx = np.nonzero(in_sequence < self.n_stack)
        if len(sample_idx):
            ids = self.start_ids[slots[sample_idx], envs[sample_idx], in_sequence[sample_idx, stack_idx]]
            sample_idx, stack_idx = _indices(frames, sample_idx, stack_idx)
            frames[sample_idx, stack_idx] = self.start_frames.gather(ids)
        return self._join(frames)

    #: The tensors that :meth:`gathering_into` names: (observations, next observations), or ``None``.
    _gather_targets: tuple[th.Tensor, th.Tensor] | None = None

    @contextlib.contextmanager
    def gathering_into(self, observations: th.Tensor, next_observations: th.Tensor) -> Iterator[None]:
        """Within the block, :meth:`sample` gathers the stacks into these two tensors (the static input buffers of a
        captured update, :mod:`sb3_vsimba.compiled_update`) instead of new ones, so the batch's pixels are written once
        on their device. Only where the frames are tensors on the tensors' device, the stacks channel-first and the
        batch of their size; elsewhere sampling is as usual.

        :param observations: ``(batch_size, *obs_shape)`` contiguous tensor for the observations
        :param next_observations: the same for the next observations
        """
        self._gather_targets = (observations, next_observations)
        try:
            yield
        finally:
            self._gather_targets = None

    def _gather_target(self, offset: int, n: int) -> th.Tensor | None:
        """The tensor of :meth:`gathering_into` for ``n`` stacks at ``offset``, viewed as ``n * n_stack`` frames."""
        if self._gather_targets is None or not isinstance(self.frames, th.Tensor) or not self.channels_first:
            return None
        out = self._gather_targets[offset]
        fits = out.shape == (n, *self.obs_shape) and out.dtype == self.frames.dtype and out.is_contiguous()
        return out.view(n * self.n_stack, *self.frame_shape) if fits and out.device == self.frames.device else None

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """``batch_size`` transitions drawn uniformly with replacement (so a batch may exceed the stored data).

        :param batch_size: Number of transitions
        :param env: The env's ``VecNormalize`` (or ``VecReturnScaling``), which scales the rewards
        :return: the batch, with n-step rewards and ``discounts``
        """
        if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        if self.size() == 0:
            raise ValueError(
                "Cannot sample from an empty FrameStackReplayBuffer: add transitions first (SB3 samples once "
                "learning_starts steps are collected)."
            )
        return super().sample(batch_size, env=env)

    def reset(self) -> None:
        super().reset()
        # Frames are addressed by absolute add step, so they stay valid; only the open episodes must end.
        self._episode_open[:] = False

    def __getstate__(self) -> dict[str, Any]:
        """The state with both frame stores as :class:`FramesToPickle`: device-agnostic, without a host copy."""
        state = self.__dict__.copy()
        state["frames"] = FramesToPickle(self.frames)
        state["start_frames"] = start_frames = copy.copy(self.start_frames)
        start_frames.frames = FramesToPickle(self.start_frames.frames)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore a pickled buffer, placing its frames by ``storage_device`` as requested at construction: on the
        host where that was a CUDA device and CUDA is missing here (with a warning), and ``"auto"`` decided again."""
        self.__dict__.update(state)
        stores = [self.frames, self.start_frames.frames]
        if all(isinstance(store, FramesToPickle) for store in stores):  # copy.copy: the state was never pickled
            self.frames, self.start_frames.frames = (store.storage for store in stores)
            return
        if not all(isinstance(store, PickledFrames) for store in stores):
            return  # pickled without __getstate__ (before it existed): the stores are arrays or tensors already
        requested = state.get("requested_storage_device")
        if requested == "auto":
            device = auto_storage_device(self.device, sum(_nbytes(s.shape, s.dtype) for s in stores))
        elif requested is None:
            device = None
        else:
            device = th.device(requested)
            if device.type == "cuda" and not th.cuda.is_available():
                warnings.warn(
                    f"This FrameStackReplayBuffer kept its frames on {requested} when it was pickled, but CUDA is not "
                    "available here: the frames go to host memory (storage_device=None).",
                    stacklevel=2,
                )
                device = None
        self.storage_device = self.start_frames.device = device
        self.frames = stores[0].place(device)
        self.start_frames.frames = stores[1].place(device)

    @staticmethod
    def _normalize_obs(obs: Storage, env: VecNormalize | None = None) -> Storage:
        """SB3's observation normalisation, without ``VecNormalize``'s defensive deep copy of the batch when it
        does not normalise observations (``norm_obs=False``, as for pixels): rebuilt stacks are fresh arrays.
        """
        if env is None or not env.norm_obs:
            return obs
        if isinstance(obs, th.Tensor):
            raise ValueError(
                "Frames kept on a torch storage_device cannot go through VecNormalize's observation "
                "normalisation: use VecNormalize(norm_obs=False) (the policy scales pixels itself)."
            )
        return env.normalize_obs(obs)

    def to_torch(self, array: Storage, copy: bool = False) -> th.Tensor:
        """Convert a batch array to a tensor on ``device``.

        For a CUDA ``device`` the batch goes through page-locked memory (torch's caching host allocator, which
        keeps a block until the copy reading it has finished) with a non-blocking copy, so sampling the next
        batch on the host overlaps the transfer of this one instead of waiting for it (SB3's ``th.tensor`` copy
        is synchronous from pageable memory).

        :param array: A NumPy array, or a tensor gathered from ``storage_device`` frames
        :param copy: Copy NumPy data on the CPU. Unlike SB3's default, ``False``: every array ``_get_samples``
            converts is already a fresh gather (fancy indexing copies), and copying a pixel batch again costs
            more than gathering it.
        :return: the tensor on ``device``
        """
        if isinstance(array, th.Tensor):
            return array.to(self.device, non_blocking=array.is_pinned())
        if self.device.type == "cuda":
            return th.from_numpy(np.require(array, requirements="C")).pin_memory().to(self.device, non_blocking=True)
        return super().to_torch(array, copy=copy)


class _FollowingObservations:
    """``next_observations[i, env]`` of a memory-optimised buffer: ``observations[(i + 1) % size, env]``."""

    def __init__(self, observations: np.ndarray):
        self.observations = observations

    def __getitem__(self, index: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        rows, envs = index
        return self.observations[(rows + 1) % self.observations.shape[0], envs]


class MemoryEfficientNStepReplayBuffer(NStepReplayBuffer):
    """SB3's ``NStepReplayBuffer`` with ``optimize_memory_usage=True``, which SB3 refuses: each observation is stored
    once, the next observation of row ``i`` being row ``i + 1`` (SB3's ``ReplayBuffer`` variant). The n-step
    returns are SB3's own computation; the last step of every n-step window ends at or before the newest row
    (SB3 cuts windows there), whose following observation is the newest one stored. As with SB3's variant, timeouts
    cannot be handled (``handle_timeout_termination=False``) and ``learn()`` after a reset of the step count
    truncates the last stored episode.

    :param args: ``ReplayBuffer``'s arguments
    :param n_steps: steps of the returns
    :param gamma: their discount
    :param kwargs: ``ReplayBuffer``'s keyword arguments
    """

    def __init__(self, *args: Any, n_steps: int = 3, gamma: float = 0.99, **kwargs: Any):
        # NStepReplayBuffer.__init__ only stores n_steps and gamma, then refuses optimize_memory_usage.
        ReplayBuffer.__init__(self, *args, **kwargs)
        self.n_steps = n_steps
        self.gamma = gamma

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if not self.optimize_memory_usage:
            return super()._get_samples(batch_inds, env)
        self.next_observations = _FollowingObservations(self.observations)  # type: ignore[assignment]
        try:
            return super()._get_samples(batch_inds, env)
        finally:
            del self.next_observations  # SB3's memory-optimised buffer has no such array
