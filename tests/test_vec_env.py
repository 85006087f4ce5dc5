"""VecReturnScaling against the formula of docs/recipe.md, Reward scaling, and SB3's replay sampling; frame
stacking; VecPixelObservation."""

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, sync_envs_normalization

from sb3_vsimba.envs import TerminalFrame
from sb3_vsimba.vec_env import ReturnStatistics, VecPaddedFrameStack, VecPixelObservation, VecReturnScaling


class ScriptedEnv(gym.Env):
    """Replays a reward script; an episode terminates after each length in ``episode_lengths`` (cycled).

    The observation is ``(3, 4, 4)`` uint8, filled with a value that is distinct for every step of
    every episode (``16 * episode + t + 1``), so frame stacks can be checked value by value.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, rewards: np.ndarray, episode_lengths: tuple[int, ...]) -> None:
        self.observation_space = spaces.Box(0, 255, (3, 4, 4), np.uint8)
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)
        self.rewards, self.episode_lengths = rewards, episode_lengths
        self.total_steps, self.episode, self.t = 0, -1, 0

    def _frame(self) -> np.ndarray:
        return np.full((3, 4, 4), (16 * self.episode + self.t + 1) % 256, dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = float(self.rewards[self.total_steps])
        self.total_steps, self.t = self.total_steps + 1, self.t + 1
        terminated = self.t == self.episode_lengths[self.episode % len(self.episode_lengths)]
        return self._frame(), reward, terminated, False, {}


def scripted_rewards(steps: int, seed: int) -> np.ndarray:
    """Small rewards with rare large spikes, so that both branches of the scale's max are taken."""
    rng = np.random.default_rng(seed)
    return rng.normal(0.5, 1.0, steps) + (rng.random(steps) < 0.05) * rng.normal(0.0, 60.0, steps)


def scripted_venv(steps: int = 200, lengths: tuple[tuple[int, ...], ...] = ((7, 3, 11), (5,))) -> DummyVecEnv:
    return DummyVecEnv(
        [lambda i=i: ScriptedEnv(scripted_rewards(steps + 1, seed=i), lengths[i]) for i in range(len(lengths))]
    )


def recipe_scaled_rewards(
    rewards: np.ndarray, dones: np.ndarray, gamma: float, epsilon: float = 1e-8, bound: float = 5.0
) -> tuple[np.ndarray, list[str]]:
    """The formula of docs/recipe.md, Reward scaling, written out: per-element Welford updates, count starting
    at 1e-4 (mean 0, var 1)."""
    n_envs = rewards.shape[1]
    returns, done_prev = np.zeros(n_envs), np.ones(n_envs)
    count, mean, m2, abs_max = 1e-4, 0.0, 1e-4, 0.0
    scaled, branches = np.zeros_like(rewards), []
    for t in range(len(rewards)):
        returns = gamma * (1 - done_prev) * returns + rewards[t]
        for g in returns:
            count += 1
            delta = g - mean
            mean += delta / count
            m2 += delta * (g - mean)
            abs_max = max(abs_max, abs(g))
        std, floor = np.sqrt(m2 / count + epsilon), abs_max / bound
        branches.append("std" if std >= floor else "abs_max")
        scaled[t] = rewards[t] / max(std, floor)
        done_prev = dones[t].astype(float)
    return scaled, branches


def test_return_scaling_matches_the_recipes_formula():
    gamma, steps = 0.97, 200
    venv = VecReturnScaling(scripted_venv(steps), gamma=gamma)
    observations = venv.reset()
    raw, dones, scaled = [], [], []
    for _ in range(steps):
        frames, reward, done, _ = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert frames.dtype == np.uint8  # observations are not normalised
        raw.append(venv.get_original_reward())
        dones.append(done)
        scaled.append(reward)
    expected, branches = recipe_scaled_rewards(np.array(raw), np.array(dones), gamma)
    assert {"std", "abs_max"} <= set(branches)  # the script exercises both sides of the max
    np.testing.assert_allclose(np.array(scaled), expected, rtol=1e-6)
    np.testing.assert_array_equal(np.array(raw)[:, 0], scripted_rewards(steps + 1, seed=0)[:steps].astype(np.float32))
    assert observations.dtype == np.uint8


def test_sb3_stores_raw_rewards_and_scales_them_when_sampling():
    venv = VecReturnScaling(scripted_venv(), gamma=0.95)
    model = SAC("MlpPolicy", venv, learning_starts=10_000, buffer_size=100, policy_kwargs={"net_arch": [8]}, seed=0)
    assert model.get_vec_normalize_env() is venv
    model.learn(30)  # 15 steps of the 2 envs
    stored = model.replay_buffer.rewards[:15]
    np.testing.assert_array_equal(stored[:, 0], scripted_rewards(201, seed=0)[:15].astype(np.float32))
    np.testing.assert_array_equal(stored[:, 1], scripted_rewards(201, seed=1)[:15].astype(np.float32))

    def sample(env):
        np.random.seed(0)  # SB3's ReplayBuffer samples indices with numpy's global generator
        return model.replay_buffer.sample(16, env=env).rewards.numpy()

    scale_then = venv.reward_scale
    np.testing.assert_allclose(sample(venv), sample(None) / scale_then, rtol=1e-6)
    model.learn(30, reset_num_timesteps=False)
    assert venv.reward_scale != scale_then  # new statistics apply to old transitions at sampling time
    np.testing.assert_allclose(sample(venv), sample(None) / venv.reward_scale, rtol=1e-6)


def test_return_scaling_statistics_save_and_load_like_vecnormalize(tmp_path):
    venv = VecReturnScaling(scripted_venv(), gamma=0.9, epsilon=1e-6, support_bound=3.0)
    venv.reset()
    for _ in range(50):
        venv.step(np.zeros((2, 1), dtype=np.float32))
    venv.save(tmp_path / "scaling.pkl")
    loaded = VecReturnScaling.load(tmp_path / "scaling.pkl", scripted_venv())
    assert type(loaded) is VecReturnScaling and isinstance(loaded.ret_rms, ReturnStatistics)
    for name in ("mean", "var", "count", "abs_max"):
        assert getattr(loaded.ret_rms, name) == getattr(venv.ret_rms, name)
    assert (loaded.gamma, loaded.epsilon, loaded.support_bound) == (0.9, 1e-6, 3.0)
    assert loaded.reward_scale == venv.reward_scale and not loaded.returns.any()


def test_evaluation_env_gets_the_statistics_and_frozen_ones_stay_frozen():
    train, evaluation = VecReturnScaling(scripted_venv()), VecReturnScaling(scripted_venv(), training=False)
    train.reset()
    for _ in range(40):
        train.step(np.zeros((2, 1), dtype=np.float32))
    sync_envs_normalization(train, evaluation)
    assert evaluation.ret_rms.abs_max == train.ret_rms.abs_max > 0
    scale = evaluation.reward_scale
    assert scale == train.reward_scale
    evaluation.reset()
    for _ in range(40):
        evaluation.step(np.zeros((2, 1), dtype=np.float32))
    assert evaluation.reward_scale == scale


def test_return_statistics_copy_and_combine_keep_the_maximum():
    first, second = ReturnStatistics(), ReturnStatistics()
    first.update(np.array([1.0, -7.0]))
    second.update(np.array([3.0]))
    assert first.copy().abs_max == 7.0
    second.combine(first)
    assert second.abs_max == 7.0 and second.count == pytest.approx(3 + 2e-4)


@pytest.mark.parametrize(("kwargs", "message"), [({"gamma": 1.5}, "gamma"), ({"support_bound": 0.0}, "positive")])
def test_return_scaling_rejects_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        VecReturnScaling(scripted_venv(), **kwargs)


# --- frame stacking -----------------------------------------------------------------------------------------


class BruteForceStack:
    """One env's frame stack as a deque, refilled with the padding at every episode start."""

    def __init__(self, n_stack: int, padding: str) -> None:
        self.n_stack, self.padding = n_stack, padding

    def start(self, frame: np.ndarray) -> np.ndarray:
        pad = frame if self.padding == "reset" else np.zeros_like(frame)
        self.frames = deque([pad] * (self.n_stack - 1) + [frame], maxlen=self.n_stack)
        return np.concatenate(self.frames)

    def step(self, frame: np.ndarray, done: bool, terminal_frame: np.ndarray | None) -> tuple[np.ndarray, Any]:
        if not done:
            self.frames.append(frame)
            return np.concatenate(self.frames), None
        self.frames.append(terminal_frame)
        terminal = np.concatenate(self.frames)
        return self.start(frame), terminal


@pytest.mark.parametrize("padding", ["reset", "zeros"])
def test_frame_stack_is_frame_major_oldest_first_with_the_suites_padding(padding):
    lengths = ((4, 1, 6), (2,))
    stacked, sb3 = (
        VecPaddedFrameStack(scripted_venv(40, lengths), 3, padding),
        VecFrameStack(scripted_venv(40, lengths), 3, channels_order="first"),
    )
    twin = scripted_venv(40, lengths)
    assert stacked.observation_space.shape == (9, 4, 4)
    brute = [BruteForceStack(3, padding) for _ in range(2)]
    np.testing.assert_array_equal(
        stacked.reset(), [b.start(frame) for b, frame in zip(brute, twin.reset(), strict=True)]
    )
    sb3_reset = sb3.reset()
    if padding == "zeros":
        np.testing.assert_array_equal(stacked.stacked_obs.stacked_obs, sb3_reset)
    episode_ends = 0
    for _ in range(25):
        action = np.zeros((2, 1), dtype=np.float32)
        observations, _, dones, infos = stacked.step(action)
        sb3_observations = sb3.step(action)[0]
        frames, _, twin_dones, twin_infos = twin.step(action)
        np.testing.assert_array_equal(dones, twin_dones)
        for env_index in range(2):
            expected, terminal = brute[env_index].step(
                frames[env_index], twin_dones[env_index], twin_infos[env_index].get("terminal_observation")
            )
            np.testing.assert_array_equal(observations[env_index], expected)
            if terminal is not None:
                np.testing.assert_array_equal(infos[env_index]["terminal_observation"], terminal)
                episode_ends += 1
        if padding == "zeros":
            np.testing.assert_array_equal(observations, sb3_observations)
    assert episode_ends > 5


def test_frame_stack_rejects_an_unknown_padding():
    with pytest.raises(ValueError, match="padding must be 'reset'"):
        VecPaddedFrameStack(scripted_venv(), 3, padding="edge")


# --- pixels from any VecEnv ---------------------------------------------------------------------------------

DMC_KWARGS = {"render_mode": "rgb_array", "render_kwargs": {"width": 32, "height": 32, "camera_id": 0}}


def test_vec_pixel_observation_renders_every_env_and_the_terminal_frame():
    import shimmy  # noqa: F401  (registers the dm_control/... ids)

    venv = make_vec_env(
        "dm_control/cartpole-swingup-v0",
        n_envs=2,
        seed=0,
        env_kwargs=DMC_KWARGS,
        wrapper_class=TimeLimit,
        wrapper_kwargs={"max_episode_steps": 3},
    )
    pixels = VecPixelObservation(venv, height=32, width=32)
    assert pixels.observation_space == spaces.Box(0, 255, (3, 32, 32), np.uint8)
    twin = gym.make("dm_control/cartpole-swingup-v0", **DMC_KWARGS)
    twin.reset(seed=0)  # make_vec_env resets env i with seed + i
    observations = pixels.reset()
    assert observations.shape == (2, 3, 32, 32) and observations.dtype == np.uint8
    np.testing.assert_array_equal(observations[0], twin.render().transpose(2, 0, 1))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(3, 2, 1)).astype(np.float32)
    for step in range(3):
        observations, _, dones, infos = pixels.step(actions[step])
        twin.step(actions[step][0])
        for env_index in range(2):
            render = venv.envs[env_index].unwrapped.physics.render(32, 32, camera_id=0)
            np.testing.assert_array_equal(observations[env_index], render.transpose(2, 0, 1))
    assert dones.all()
    np.testing.assert_array_equal(infos[0]["terminal_observation"], twin.render().transpose(2, 0, 1))
    assert not np.array_equal(infos[0]["terminal_observation"], observations[0])  # the reset frame differs
    assert "terminal_frame" not in infos[0]
    twin.close()
    pixels.close()


def test_vec_pixel_observation_renders_in_subprocesses():
    # "module:id" makes each worker process import shimmy, which registers the dm_control/... ids
    env_id, kwargs = "shimmy:dm_control/cartpole-swingup-v0", {"n_envs": 2, "seed": 0, "env_kwargs": DMC_KWARGS}
    without_terminal_frames = make_vec_env(env_id, 1, vec_env_cls=SubprocVecEnv, env_kwargs=DMC_KWARGS)
    with pytest.raises(ValueError, match=r"wrapper_class=sb3_vsimba\.envs\.TerminalFrame"):
        VecPixelObservation(without_terminal_frames, 32, 32)
    without_terminal_frames.close()
    parallel = VecPixelObservation(
        make_vec_env(env_id, vec_env_cls=SubprocVecEnv, wrapper_class=TerminalFrame, **kwargs), 32, 32
    )
    local = VecPixelObservation(make_vec_env(env_id, **kwargs), 32, 32)
    np.testing.assert_array_equal(parallel.reset(), local.reset())
    action = np.full((2, 1), 0.5, dtype=np.float32)
    np.testing.assert_array_equal(parallel.step(action)[0], local.step(action)[0])
    parallel.close()
    local.close()


def test_vec_pixel_observation_needs_rgb_array_rendering():
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        VecPixelObservation(scripted_venv())


def test_return_scaling_off_leaves_rewards_raw():
    venv = VecReturnScaling(scripted_venv(20), gamma=0.9)
    venv.reset()
    for _ in range(10):
        venv.step(np.zeros((2, 1), dtype=np.float32))
    raw = np.array([1.5, -2.0], dtype=np.float32)
    assert not np.allclose(venv.normalize_reward(raw), raw)
    venv.norm_reward = False
    np.testing.assert_array_equal(venv.normalize_reward(raw), raw)
