"""The image input normalisation: what each choice keeps of a frame, the ``"auto"`` rule on each observation kind,
the choice saved with the model, and the warning on features that cannot tell frames apart (docs/recipe.md,
Encoder)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import DictImageEnv, RandomImageEnv
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.torch_layers import (
    ChannelLayerNorm,
    FrameLayerNorm,
    ShiftChannelLayerNorm,
    VSimbaEncoder,
    image_input_normalization,
)


def square_frames(channels: int, size: int = 32, value: int = 255) -> th.Tensor:
    """Four frames that differ only in gray content: a square of equal channels at four places on black."""
    frames = th.zeros(4, channels, size, size, dtype=th.uint8)
    for i, (row, col) in enumerate([(2, 2), (10, 20), (20, 5), (24, 24)]):
        frames[i, :, row : row + 6, col : col + 6] = value
    return frames


class GraySquareEnv(gym.Env):
    """A gray square at a random place on black (equal channels everywhere), 40-step episodes ended by a time limit
    elsewhere; reward: the square's row."""

    metadata = {"render_modes": []}

    def __init__(self, channels: int = 3):
        self.observation_space = spaces.Box(0, 255, (channels, 32, 32), np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)

    def _obs(self):
        frame = np.zeros(self.observation_space.shape, np.uint8)
        self.row, col = self.np_random.integers(0, 26, 2)
        frame[:, self.row : self.row + 6, col : col + 6] = 200
        return frame

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        return self._obs(), float(self.row) / 26, False, False, {}


def max_feature_difference(encoder: th.nn.Module, frames: th.Tensor) -> float:
    with th.no_grad():
        features = encoder(frames)
    return float((features - features[0]).abs().max())


@pytest.mark.parametrize("channels", [3, 1, 9])
def test_what_each_normalisation_keeps_of_gray_content(channels):
    th.manual_seed(0)
    frames = square_frames(channels)
    space = spaces.Box(0, 255, frames.shape[1:], np.uint8)
    diff = {
        m: max_feature_difference(VSimbaEncoder(space, input_normalization=m), frames)
        for m in ("channel", "shift", "frame", False)
    }
    assert diff["channel"] == 0.0  # every pixel's channels are equal: one value after a per-pixel LayerNorm
    assert diff["shift"] < 1e-5  # only the sign of (gray - 3.0) survives, the same for every pixel
    assert diff["frame"] > 0.5 and diff[False] > 0.5


def test_shift_keeps_the_sign_of_a_lone_gray_value():
    # One channel and the shift inside the pixel range: a pixel maps to +-1 by its side of the shift, not its value.
    norm = ShiftChannelLayerNorm(1, affine=False, shift=0.0)
    x = th.tensor([-0.4, -0.1, 0.1, 0.4]).view(4, 1, 1, 1)
    out = norm(x).flatten(1)
    th.testing.assert_close(out[:, 0], th.tensor([-1.0, -1.0, 1.0, 1.0]), atol=1e-3, rtol=0)
    # A coloured pixel keeps its brightness: the direction of x - shift changes with it.
    norm3 = ShiftChannelLayerNorm(3, affine=False)
    red = th.tensor([0.5, -0.5, -0.5]).view(1, 3, 1, 1)
    dark_red = th.tensor([0.0, -0.5, -0.5]).view(1, 3, 1, 1)
    assert (norm3(red) - norm3(dark_red)).abs().max() > 0.1


@pytest.mark.parametrize("mode", ["channel", "shift", "frame"])
def test_each_normalisation_matches_its_definition(mode):
    th.manual_seed(0)
    norm = {"channel": ChannelLayerNorm, "shift": ShiftChannelLayerNorm, "frame": FrameLayerNorm}[mode](9).double()
    with th.no_grad():
        for p in norm.parameters():
            p.add_(0.1 * th.randn_like(p))
    x = th.rand(2, 9, 5, 6, dtype=th.float64) - 0.5
    if mode == "shift":
        x_ = th.cat([x, th.full_like(x[:, :1], 3.0)], dim=1)
        dims = (1,)
    else:
        x_, dims = x, ((1,) if mode == "channel" else (1, 2, 3))
    mean, var = x_.mean(dims, keepdim=True), x_.var(dims, keepdim=True, unbiased=False)
    want = (x_ - mean) / th.sqrt(var + 1e-6) * norm.weight.view(1, -1, 1, 1) + norm.bias.view(1, -1, 1, 1)
    th.testing.assert_close(norm(x), want)
    assert norm.out_channels == want.shape[1]


def test_unknown_normalisation_names_the_choices():
    with pytest.raises(ValueError, match="'frame'"):
        image_input_normalization("layer")
    assert image_input_normalization(True) == "channel" and image_input_normalization(False) is None


def vsimba(env, **kwargs):
    return VSimbaSAC("CnnPolicy", env, buffer_size=200, batch_size=8, learning_starts=20, seed=0, **kwargs)


@pytest.mark.parametrize("channels", [3, 1])
def test_default_sees_gray_and_single_channel_frames(channels):
    model = vsimba(DummyVecEnv([lambda: GraySquareEnv(channels)]))
    assert model.policy_kwargs["input_normalization"] == "frame"
    assert model.policy.encoder.input_normalization == "frame"
    assert max_feature_difference(model.policy.encoder, square_frames(channels)) > 0.5


def test_auto_rule_on_each_observation_kind(tmp_path):
    image = vsimba(DummyVecEnv([lambda: RandomImageEnv((3, 32, 32))]))
    assert image.policy.encoder.input_normalization == "frame"
    multi = VSimbaSAC("MultiInputPolicy", DummyVecEnv([DictImageEnv]), buffer_size=100, n_steps=1)
    assert multi.policy_kwargs["input_normalization"] == "frame"
    assert {e.input_normalization for e in multi.policy.encoder.encoders.values()} == {"frame"}
    assert multi.policy.encoder.vector.input_normalization is True
    vector = VSimbaSAC("MlpPolicy", make_vec_env("Pendulum-v1"), buffer_size=100)
    assert "input_normalization" not in vector.policy_kwargs  # no image encoder: nothing to decide
    assert vector.policy.encoder.input_normalization is True
    named = vsimba(DummyVecEnv([lambda: RandomImageEnv((3, 32, 32))]), policy_kwargs=dict(input_normalization="shift"))
    assert isinstance(named.policy.encoder.input_norm, ShiftChannelLayerNorm)
    assert named.policy.encoder.stem.in_channels == 4
    drq = VSimbaSAC("DrQv2Policy", DummyVecEnv([lambda: RandomImageEnv((3, 32, 32))]), buffer_size=100)
    assert "input_normalization" not in drq.policy_kwargs  # DrQ-v2's encoder has none, and refuses the switch


def test_paper_envs_keep_the_channel_layer_norm():
    from sb3_vsimba import make_vsimba_env

    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0")
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, buffer_size=100)
    assert model.policy_kwargs["input_normalization"] == "channel"
    assert isinstance(model.policy.encoder.input_norm, ChannelLayerNorm)
    # Table 1 (b) still removes the input normalisation there.
    ablated = VSimbaSAC("CnnPolicy", venv, gamma=gamma, buffer_size=100, policy_kwargs=dict(input_normalization=False))
    assert isinstance(ablated.policy.encoder.input_norm, th.nn.Identity)


def test_choice_is_saved_with_the_model_and_said_once(tmp_path, capsys):
    env = DummyVecEnv([lambda: GraySquareEnv(1)])
    model = vsimba(env, verbose=1)
    said = capsys.readouterr().out
    assert said.count("image input normalisation 'frame'") == 1 and "keeps brightness" in said
    model.save(tmp_path / "model")
    loaded = VSimbaSAC.load(tmp_path / "model", env=env)
    assert loaded.policy.encoder.input_normalization == "frame"
    frames = square_frames(1)
    th.testing.assert_close(loaded.policy.encoder(frames), model.policy.encoder(frames))


def test_model_saved_before_the_choice_loads_the_channel_layer_norm(tmp_path):
    env = DummyVecEnv([lambda: RandomImageEnv((3, 32, 32))])
    model = vsimba(env, policy_kwargs=dict(input_normalization="channel"))
    del model.policy_kwargs["input_normalization"]  # as a model saved by an earlier version
    model.save(tmp_path / "old")
    loaded = VSimbaSAC.load(tmp_path / "old", env=env)
    assert loaded.policy.encoder.input_normalization == "channel"


@pytest.mark.parametrize("mode, warns", [("channel", True), ("frame", False)])
def test_warning_on_features_that_cannot_tell_frames_apart(mode, warns, one_torch_thread):
    model = vsimba(DummyVecEnv([lambda: GraySquareEnv(3)]), policy_kwargs=dict(input_normalization=mode))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(24)
    spread = [w for w in caught if "train/feature_spread" in str(w.message)]
    logged = model.logger.name_to_value["train/feature_spread"]  # no episode ended: not dumped yet
    assert (logged < 1e-3) == warns
    if warns:
        assert len(spread) == 1
        message = str(spread[0].message)
        assert "train/feature_spread = 0" in message and "input_normalization='frame'" in message
    else:
        assert not spread
