"""FrameStackReplayBuffer against SB3's NStepReplayBuffer / ReplayBuffer fed the full stacked observations."""

import re
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FrameStackObservation, ReshapeObservation
from helpers import record_transitions
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecFrameStack, VecNormalize

from sb3_vsimba import buffers
from sb3_vsimba.buffers import EpisodeStartFrames, FrameStackReplayBuffer

# Tiny buffers with 1-11 step episodes outgrow the episode-start frame store by design; one test checks the warning.
pytestmark = pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short")

N_STACK = 3
FRAME = (3, 12, 10)  # small, with the channel axis the smallest so SB3's channel-order detection sees it


class RandomFrames(gym.Env):
    """
    Random uint8 frames and rewards. Episode ``i`` lasts ``lengths[i % len(lengths)]`` steps and ends with a
    termination or, when ``truncate[i % len]``, a truncation.
    """

    metadata: dict[str, Any] = {}

    def __init__(self, frame_shape: tuple[int, ...], lengths: list[int], truncate: list[bool], seed: int) -> None:
        self.observation_space = spaces.Box(0, 255, frame_shape, np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.lengths, self.truncate = lengths, truncate
        self.rng = np.random.default_rng(seed)
        self.episode, self.t = -1, 0

    def _frame(self) -> np.ndarray:
        return self.rng.integers(0, 256, self.observation_space.shape, dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        end = self.t >= self.lengths[self.episode % len(self.lengths)]
        truncated = end and self.truncate[self.episode % len(self.truncate)]
        return self._frame(), float(self.rng.normal()), end and not truncated, truncated, {}


# Episode lengths per env: shorter than n_stack and n_steps, and longer; ending in termination or truncation.
SCHEDULES = [([5, 1, 7, 2], [False, True]), ([3, 8, 2], [True, False, False]), ([11, 4], [False, True])]


def gym_stacked(
    frame_shape: tuple[int, ...], padding: str | np.ndarray, n_envs: int = 3, schedules: list = SCHEDULES
) -> VecEnv:
    """gymnasium's FrameStackObservation (padding "reset" like DMC, or a constant frame), channels concatenated."""

    def make(i: int) -> Callable[[], gym.Env]:
        def thunk() -> gym.Env:
            frames = RandomFrames(frame_shape, *schedules[i], seed=i)
            env = FrameStackObservation(frames, N_STACK, padding_type=padding)
            return ReshapeObservation(env, (N_STACK * frame_shape[0], *frame_shape[1:]))

        return thunk

    return DummyVecEnv([make(i) for i in range(n_envs)])


def sb3_stacked(frame_shape: tuple[int, ...], channels_order: str, n_envs: int = 3) -> VecEnv:
    """SB3's VecFrameStack (zero padding)."""
    venv = DummyVecEnv(
        [lambda i=i: RandomFrames(frame_shape, *SCHEDULES[i % len(SCHEDULES)], seed=i) for i in range(n_envs)]
    )
    return VecFrameStack(venv, N_STACK, channels_order=channels_order)


def record(venv: VecEnv, n_steps: int, seed: int = 0) -> list[tuple]:
    """``n_steps`` transitions of random actions from the seeded action space (:func:`record_transitions`)."""
    venv.seed(seed)
    venv.action_space.seed(seed)
    actions = (np.stack([venv.action_space.sample() for _ in range(venv.num_envs)]) for _ in range(n_steps))
    return record_transitions(venv, actions)


def make_pair(
    venv: VecEnv, buffer_size: int, handle_timeout_termination: bool = True, **kwargs: Any
) -> tuple[FrameStackReplayBuffer, NStepReplayBuffer]:
    """Our buffer (with ``kwargs``) and SB3's, same settings: n_steps 3, gamma 0.9."""
    args = (buffer_size, venv.observation_space, venv.action_space)
    common = dict(n_envs=venv.num_envs, n_steps=3, gamma=0.9, handle_timeout_termination=handle_timeout_termination)
    return FrameStackReplayBuffer(*args, n_stack=N_STACK, **common, **kwargs), NStepReplayBuffer(*args, **common)


def samples_at(buffer: ReplayBuffer, slots: np.ndarray, env: VecNormalize | None, seed: int) -> ReplayBufferSamples:
    np.random.seed(seed)  # _get_samples draws the env index of each sample
    return buffer._get_samples(slots, env=env)


def covering_slots(size: int, n_envs: int, seed: int) -> np.ndarray:
    """
    Slot indices such that, with the env indices ``_get_samples`` draws after ``np.random.seed(seed)`` (which
    depend only on how many there are), every (slot, env) pair is sampled.
    """
    n_samples = 2 * size * n_envs
    while True:
        np.random.seed(seed)
        envs = np.random.randint(0, n_envs, size=n_samples)
        if np.bincount(envs, minlength=n_envs).min() >= size:
            break
        n_samples *= 2
    slots = np.zeros_like(envs)
    for env in range(n_envs):
        drawn = np.flatnonzero(envs == env)
        slots[drawn] = np.arange(len(drawn)) % size
    return slots


def assert_same_samples(
    ours: ReplayBuffer, reference: ReplayBuffer, env: VecNormalize | None = None, seed: int = 0
) -> None:
    """Every (slot, env) of the reference, sampled at the same indices from both buffers, is identical."""
    slots = covering_slots(reference.size(), reference.n_envs, seed)
    mine, theirs = samples_at(ours, slots, env, seed), samples_at(reference, slots, env, seed)
    for name in ReplayBufferSamples._fields:  # NumPy compares uint8 several times faster than torch on this CPU
        np.testing.assert_array_equal(getattr(mine, name).numpy(), getattr(theirs, name).numpy(), err_msg=name)


def fill_and_compare(ours: ReplayBuffer, reference: ReplayBuffer, transitions: list[tuple], **kwargs: Any) -> None:
    for i, transition in enumerate(transitions):
        ours.add(*transition)
        reference.add(*transition)
        assert_same_samples(ours, reference, seed=i, **kwargs)


@pytest.mark.parametrize(
    "make_venv",
    [
        pytest.param(lambda: sb3_stacked(FRAME, "first"), id="VecFrameStack-zeros-first"),
        pytest.param(lambda: sb3_stacked(FRAME[1:] + FRAME[:1], "last"), id="VecFrameStack-zeros-last"),
        pytest.param(lambda: gym_stacked(FRAME, "reset"), id="reset-frame-padding"),
    ],
)
def test_matches_nstep_buffer_at_every_step(make_venv: Callable[[], VecEnv]) -> None:
    """Multi-env trajectory with terminations and truncations; the buffer wraps three times."""
    venv = make_venv()
    transitions = record(venv, 75)
    dones = np.array([t[4] for t in transitions])
    truncations = np.array([[info["TimeLimit.truncated"] for info in t[5]] for t in transitions])
    assert truncations.any() and (dones & ~truncations).any()
    ours, reference = make_pair(venv, buffer_size=60)
    fill_and_compare(ours, reference, transitions)
    # Zero and reset-frame padding cost one stored frame per episode: its reset frame.
    assert ours.start_frames.head == venv.num_envs + dones[:-1].sum()


def test_generic_padding_and_short_episodes_grow_the_start_store() -> None:
    """Padding with an arbitrary constant frame (2 distinct frames per episode start) and a tiny start store."""
    padding = np.random.default_rng(7).integers(0, 256, FRAME, dtype=np.uint8)
    venv = gym_stacked(FRAME, padding)
    ours, reference = make_pair(venv, buffer_size=90)
    capacity = ours.start_frames.capacity
    with pytest.warns(UserWarning, match="episode-start frame store grows"):
        fill_and_compare(ours, reference, record(venv, 80))
    assert ours.start_frames.capacity > capacity


@pytest.mark.parametrize("buffer_size, needed", [(8, 8), (7, 6)])
def test_start_store_is_released_just_in_time(buffer_size: int, needed: int) -> None:
    """
    One env, 3-step episodes padded with a constant frame (2 distinct start frames, pushed at steps 0, 3, 6, ...).
    An episode's frames are in use until its 3rd transition leaves the buffer, at step start + 2 + buffer_size.
    With 8 slots the 1st episode's frames are still in use when the 4th episode starts (step 9): 4 episodes,
    8 frames. With 7 slots they are released at step 9, just before the 4th is stored: 6 frames. ``needed``
    frames suffice, one fewer must grow the store.
    """
    padding = np.random.default_rng(8).integers(0, 256, FRAME, dtype=np.uint8)
    venv = gym_stacked(FRAME, padding, n_envs=1, schedules=[([3], [False])])
    transitions = record(venv, 30)
    for capacity, grows in ((needed, False), (needed - 1, True)):
        ours, reference = make_pair(venv, buffer_size=buffer_size)
        ours.start_frames = EpisodeStartFrames(capacity, FRAME, np.dtype(np.uint8), None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fill_and_compare(ours, reference, transitions)
        assert any("frame store grows" in str(w.message) for w in caught) == grows


def test_start_store_growth_warns_once_per_buffer() -> None:
    """Growing from 1 frame to hold 3-step episodes doubles the store several times; one warning says it, and a
    second buffer warns again."""
    padding = np.random.default_rng(9).integers(0, 256, FRAME, dtype=np.uint8)
    venv = gym_stacked(FRAME, padding, n_envs=1, schedules=[([3], [False])])
    transitions = record(venv, 40)
    for _ in range(2):
        ours, reference = make_pair(venv, buffer_size=30)
        ours.start_frames = EpisodeStartFrames(1, FRAME, np.dtype(np.uint8), None)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fill_and_compare(ours, reference, transitions)
        assert ours.start_frames.capacity >= 16  # 1 -> 2 -> 4 -> 8 -> 16 at least: four growths
        assert sum("frame store grows" in str(w.message) for w in caught) == 1


def test_channels_order_is_detected_like_vec_frame_stack() -> None:
    first, last = sb3_stacked(FRAME, None), sb3_stacked(FRAME[1:] + FRAME[:1], None)  # type: ignore[arg-type]
    assert make_pair(first, 30)[0].channels_first
    assert not make_pair(last, 30)[0].channels_first


def test_reward_scaling_at_sampling_time() -> None:
    """VecNormalize scales the raw stored rewards per step (clipped) before the n-step sum, as SB3 does."""
    venv = sb3_stacked(FRAME, "first")
    ours, reference = make_pair(venv, buffer_size=45)
    scaler = VecNormalize(venv, norm_obs=False, norm_reward=True, clip_reward=0.6)
    scaler.ret_rms.var = np.array(0.7)
    transitions = record(venv, 40)
    fill_and_compare(ours, reference, transitions, env=scaler)
    slots = np.arange(ours.size())
    scaled, raw = samples_at(ours, slots, scaler, 0), samples_at(ours, slots, None, 0)
    assert not th.allclose(scaled.rewards, raw.rewards)
    assert scaled.rewards.abs().max() <= 0.6 * (1 + 0.9 + 0.81) + 1e-6
    # Observation normalisation (not for pixels, but SB3 allows it) goes through VecNormalize as in SB3.
    normalizer = VecNormalize(venv, norm_obs=True, norm_reward=False)
    normalizer.obs_rms.mean[:] = 100.0
    assert_same_samples(ours, reference, env=normalizer)
    assert samples_at(ours, slots, normalizer, 0).observations.dtype == th.float32


def test_torch_storage_matches_numpy_storage() -> None:
    venv = sb3_stacked(FRAME[1:] + FRAME[:1], "last")
    transitions = record(venv, 50)
    host, _ = make_pair(venv, buffer_size=45)
    tensors, _ = make_pair(venv, buffer_size=45, storage_device="cpu")
    assert isinstance(tensors.frames, th.Tensor) and isinstance(tensors.start_frames.frames, th.Tensor)
    fill_and_compare(tensors, host, transitions)


def test_without_timeout_handling_truncations_are_terminations() -> None:
    venv = sb3_stacked(FRAME, "first")
    transitions = record(venv, 60)
    ours, reference = make_pair(venv, buffer_size=45, handle_timeout_termination=False)
    fill_and_compare(ours, reference, transitions[:40])
    # A reset without done (a new learn() call) still cuts the open episodes, until their slot is overwritten.
    ours.add(*transitions[0])
    assert ours.timeouts[ours.pos - 2].all()
    for transition in transitions[1:16]:
        ours.add(*transition)
    assert not ours.timeouts.any()


def test_reset_empties_the_buffer() -> None:
    """After a reset (here mid-episode, before the buffer is full) it behaves as a new buffer."""
    venv = sb3_stacked(FRAME, "first")
    transitions = record(venv, 50)
    ours, _ = make_pair(venv, buffer_size=45)
    for transition in transitions[:10]:
        ours.add(*transition)
    ours.reset()
    _, reference = make_pair(venv, buffer_size=45)
    fill_and_compare(ours, reference, transitions[10:])


def test_save_load_round_trip(tmp_path: Any) -> None:
    venv = gym_stacked(FRAME, "reset")
    transitions = record(venv, 70)
    ours, reference = make_pair(venv, buffer_size=60)
    for transition in transitions[:40]:
        ours.add(*transition)
        reference.add(*transition)
    save_to_pkl(tmp_path / "ours.pkl", ours)
    save_to_pkl(tmp_path / "reference.pkl", reference)
    ours, reference = load_from_pkl(tmp_path / "ours.pkl"), load_from_pkl(tmp_path / "reference.pkl")
    assert_same_samples(ours, reference)
    fill_and_compare(ours, reference, transitions[40:])
    # The pickle holds each frame once: about the arrays' bytes, not obs + next_obs.
    frame_bytes = ours.frames.nbytes + ours.start_frames.frames.nbytes
    size = (tmp_path / "ours.pkl").stat().st_size
    assert frame_bytes < size < 1.1 * frame_bytes + 50_000
    assert size < 0.6 * (tmp_path / "reference.pkl").stat().st_size


class TeedBuffer(FrameStackReplayBuffer):
    """Also stores every transition in an SB3 ReplayBuffer, the ground truth for the SAC test."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.twin = ReplayBuffer(*args[:3], n_envs=self.n_envs)

    def add(self, *args: Any) -> None:
        super().add(*args)
        self.twin.add(*args)


def test_sac_save_replay_buffer_and_resume(tmp_path: Any) -> None:
    """model.save_replay_buffer / load_replay_buffer, then training resumes on a freshly reset env."""
    venv = gym_stacked(FRAME, "reset", n_envs=2)
    kwargs = dict(
        buffer_size=200,
        replay_buffer_class=TeedBuffer,
        replay_buffer_kwargs={"n_stack": N_STACK, "n_steps": 3, "gamma": 0.9},
        gamma=0.9,
        learning_starts=10,
        batch_size=8,
        policy_kwargs={"net_arch": [8]},
        seed=0,
    )
    model = SAC("MlpPolicy", venv, **kwargs)
    model.learn(30)
    model.save_replay_buffer(tmp_path / "buffer")
    saved_size, open_at_save = model.replay_buffer.size(), model.replay_buffer._episode_open.copy()
    truncated_at_save = model.replay_buffer.timeouts[saved_size - 1].astype(bool)
    assert (open_at_save & ~truncated_at_save).any()
    resumed = SAC("MlpPolicy", venv, **kwargs)
    resumed.load_replay_buffer(tmp_path / "buffer")
    resumed.learn(30, reset_num_timesteps=False)
    buffer = resumed.replay_buffer
    assert isinstance(buffer, TeedBuffer) and buffer.size() == 2 * saved_size
    # The episodes left open at the save end there as truncated: no n-step window runs into the new episodes.
    np.testing.assert_array_equal(buffer.timeouts[saved_size - 1].astype(bool), open_at_save | truncated_at_save)
    slots, envs = np.meshgrid(np.arange(buffer.size()), np.arange(2), indexing="ij")
    np.testing.assert_array_equal(buffer.observations[slots, envs], buffer.twin.observations[: buffer.size()])
    np.testing.assert_array_equal(buffer.next_observations[slots, envs], buffer.twin.next_observations[: buffer.size()])


def allocated_bytes(buffer: FrameStackReplayBuffer) -> int:
    """Bytes of every array and tensor the buffer (and its episode-start store) holds."""
    held = [*vars(buffer).values(), *vars(buffer.start_frames).values()]
    return sum(a.nbytes for a in held if isinstance(a, np.ndarray | th.Tensor))


def test_memory_at_capacity_for_84x84_rgb() -> None:
    """Allocated bytes per transition <= 1.02 x one frame + action/reward/flag bytes (DMC-length episodes)."""
    venv = gym_stacked((3, 84, 84), "reset", n_envs=1)
    venv.envs[0].unwrapped.lengths = [500]
    ours = FrameStackReplayBuffer(1500, venv.observation_space, venv.action_space, n_stack=N_STACK)
    for transition in record(venv, 1600):
        ours.add(*transition)
    per_transition = allocated_bytes(ours) / 1500
    assert per_transition <= 1.02 * 3 * 84 * 84 + ours.actions[0, 0].nbytes + 3 * 4


def test_memory_check_names_the_numbers_and_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    venv = sb3_stacked(FRAME, "first")
    unchecked = FrameStackReplayBuffer(300, venv.observation_space, venv.action_space, n_envs=3, check_memory=False)
    needed = allocated_bytes(unchecked)

    class Memory:
        available = needed - 1

    monkeypatch.setattr(buffers.psutil, "virtual_memory", Memory)
    with pytest.raises(MemoryError, match=r"smaller buffer_size .* check_memory=False") as error:
        FrameStackReplayBuffer(300, venv.observation_space, venv.action_space, n_envs=3)
    assert re.search(rf"needs {needed} bytes .* only {needed - 1} bytes", str(error.value))
    Memory.available = needed
    FrameStackReplayBuffer(300, venv.observation_space, venv.action_space, n_envs=3)


def test_bad_input_is_rejected_with_the_fix() -> None:
    venv = sb3_stacked(FRAME, "first")
    args = (30, venv.observation_space, venv.action_space)
    with pytest.raises(ValueError, match="optimize_memory_usage=False"):
        FrameStackReplayBuffer(*args, n_envs=3, optimize_memory_usage=True)
    with pytest.raises(ValueError, match="cannot hold n_stack=4"):
        FrameStackReplayBuffer(*args, n_envs=3, n_stack=4)
    with pytest.raises(ValueError, match="channels_order must be"):
        FrameStackReplayBuffer(*args, n_envs=3, channels_order="middle")
    with pytest.raises(TypeError, match="Box observation space"):
        FrameStackReplayBuffer(30, spaces.Discrete(4), venv.action_space)
    with pytest.raises(ValueError, match="cannot hold n_stack=3 frames on its last axis"):
        FrameStackReplayBuffer(*args, n_envs=3, channels_order="last")
    with pytest.raises(ValueError, match="not obs shifted by one frame"):
        FrameStackReplayBuffer(*args, n_envs=3, n_stack=9).add(*record(venv, 1)[0])
    with pytest.raises(ValueError, match=r"expected \(n_envs, \*obs_shape\)"):
        FrameStackReplayBuffer(*args, n_envs=2).add(*record(venv, 1)[0])
    with pytest.raises(IndexError, match="slot indices, env indices"):
        FrameStackReplayBuffer(*args, n_envs=3).observations[0]
    on_tensors = FrameStackReplayBuffer(*args, n_envs=3, storage_device="cpu")
    on_tensors.add(*record(venv, 1)[0])
    with pytest.raises(ValueError, match="norm_obs=False"):
        on_tensors.sample(4, env=VecNormalize(venv, norm_obs=True, norm_reward=False))


def filled(storage_device: str | None, n_add: int = 40, **kwargs: Any) -> tuple[FrameStackReplayBuffer, list[tuple]]:
    """A buffer of 3 envs with reset-frame padding, ``n_add`` transitions in, and the transitions recorded after."""
    venv = gym_stacked(FRAME, "reset")
    transitions = record(venv, n_add + 20)
    buffer = FrameStackReplayBuffer(
        60,
        venv.observation_space,
        venv.action_space,
        n_envs=3,
        n_stack=N_STACK,
        storage_device=storage_device,
        **kwargs,
    )
    for transition in transitions[:n_add]:
        buffer.add(*transition)
    return buffer, transitions[n_add:]


def assert_same_state(loaded: FrameStackReplayBuffer, original: FrameStackReplayBuffer) -> None:
    """Bitwise equal frame stores, arrays and counters."""
    for name in ("frames", "actions", "rewards", "dones", "timeouts", "episode_pos", "start_ids", "_last_next_obs"):
        ours, theirs = getattr(loaded, name), getattr(original, name)
        assert type(ours) is type(theirs), name
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(theirs), err_msg=name)
    assert type(loaded.start_frames.frames) is type(original.start_frames.frames)
    np.testing.assert_array_equal(np.asarray(loaded.start_frames.frames), np.asarray(original.start_frames.frames))
    for name in ("pos", "full", "_n_added", "storage_device"):
        assert getattr(loaded, name) == getattr(original, name), name
    assert (loaded.start_frames.head, loaded.start_frames.tail) == (
        original.start_frames.head,
        original.start_frames.tail,
    )


@pytest.mark.parametrize("storage_device", [None, "cpu", "auto"])
def test_pickle_round_trip_is_bitwise(tmp_path: Any, storage_device: str | None) -> None:
    """save_to_pkl / load_from_pkl (and deepcopy, and protocol 4) restore the buffer bitwise; it samples and goes
    on filling as the original does."""
    import copy
    import pickle

    original, later = filled(storage_device)
    save_to_pkl(tmp_path / "buffer.pkl", original)
    copies = [
        load_from_pkl(tmp_path / "buffer.pkl"),
        copy.deepcopy(original),
        pickle.loads(pickle.dumps(original, protocol=4)),
    ]
    for loaded in copies:
        assert_same_state(loaded, original)
    shallow = copy.copy(original)  # never pickled: shares the frame stores, as a shallow copy does
    assert shallow.frames is original.frames and shallow.start_frames.frames is original.start_frames.frames
    for transition in later:
        for buffer in [original, *copies]:
            buffer.add(*transition)
    for loaded in copies:
        assert_same_state(loaded, original)
        assert_same_samples(loaded, original)


def test_pickle_streams_the_host_store_without_a_copy() -> None:
    """Protocol 5 writes a host store from its own memory: the pickled stand-in's chunk is a view of the frames,
    and a single-chunk load is used in place."""
    for storage_device in (None, "cpu"):
        buffer, _ = filled(storage_device)
        (chunk,) = list(buffers.FramesToPickle(buffer.frames)._chunks())
        assert np.shares_memory(chunk, np.asarray(buffer.frames))
        restored = buffers.PickledFrames(tuple(buffer.frames.shape), buffers._numpy_dtype(buffer.frames).str)
        restored.append(chunk)
        placed = restored.place(buffer.storage_device)
        assert np.shares_memory(np.asarray(placed), chunk) and type(placed) is type(buffer.frames)


@pytest.mark.parametrize("chunk_size", [1, 7, 1000, 10**9])
def test_staged_chunks_rebuild_the_store(chunk_size: int) -> None:
    """The device path of pickling (run here on a CPU tensor): flat host chunks, rebuilt bitwise on the host or as a
    tensor."""
    import pickle

    buffer, _ = filled("cpu", n_add=10)
    store = buffer.start_frames.frames
    stand_in = buffers.FramesToPickle(store)
    stand_in._chunks = lambda: stand_in._staged_chunks(chunk_size)  # type: ignore[method-assign]
    data = pickle.dumps(stand_in, protocol=pickle.HIGHEST_PROTOCOL)
    for device in (None, th.device("cpu")):
        placed = pickle.loads(data).place(device)
        assert isinstance(placed, np.ndarray) if device is None else isinstance(placed, th.Tensor)
        np.testing.assert_array_equal(np.asarray(placed), store.numpy())
    with pytest.raises(ValueError, match="Corrupt pickled frame store"):
        broken = pickle.loads(data)
        broken.chunks.pop()
        broken.place(None)


def test_auto_storage_picks_the_host_without_cuda(caplog: pytest.LogCaptureFixture) -> None:
    """On a CPU-only machine (or batches sampled for the CPU) "auto" keeps NumPy storage, logged once with the size."""
    with caplog.at_level("INFO", logger="sb3_vsimba.buffers"):
        buffer, _ = filled("auto", n_add=5)
    assert buffer.storage_device is None and isinstance(buffer.frames, np.ndarray)
    (record_,) = [r for r in caplog.records if r.name == "sb3_vsimba.buffers"]
    frames, _ = buffers.estimate_memory(60, FRAME, 2, n_envs=3, n_stack=N_STACK)
    assert f"{frames / 1e9:.2f} GB" in record_.getMessage() and "host memory" in record_.getMessage()


def test_auto_storage_rule(monkeypatch: pytest.MonkeyPatch) -> None:
    """The rule with CUDA present (mocked): the device when frames + margin fit in its free memory, else the host."""
    gb = 1024**3
    monkeypatch.setattr(buffers.th.cuda, "is_available", lambda: True)
    monkeypatch.setattr(buffers.th.cuda, "mem_get_info", lambda device: (40 * gb, 80 * gb))  # margin: 8 GB
    cuda = th.device("cuda")
    assert buffers.auto_storage_device(cuda, 32 * gb) == cuda
    assert buffers.auto_storage_device(cuda, 32 * gb + 1) is None
    assert buffers.auto_storage_device(th.device("cpu"), 1) is None


def test_cuda_stored_pickle_loads_without_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """A pickle of a buffer built with storage_device="cuda" (the state faked here) loads on the host with a warning;
    "auto" is decided again on load."""
    import pickle

    original, _ = filled("cpu", n_add=20)
    original.requested_storage_device = "cuda"
    data = pickle.dumps(original, protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.warns(UserWarning, match="CUDA is not available here: the frames go to host memory"):
        loaded = pickle.loads(data)
    assert loaded.storage_device is None and isinstance(loaded.frames, np.ndarray)
    np.testing.assert_array_equal(loaded.frames, original.frames.numpy())
    assert_same_samples(loaded, original)
    original.requested_storage_device = "auto"
    loaded = pickle.loads(pickle.dumps(original, protocol=pickle.HIGHEST_PROTOCOL))
    assert loaded.storage_device is None and isinstance(loaded.start_frames.frames, np.ndarray)
