"""The image input normalisation: what each choice keeps of a frame, the ``"auto"`` rule on each observation kind and
on the frames themselves, per image key, the choice saved with the model and decided again on another env
(docs/recipe.md, Encoder). The blindness check: tests/test_guards.py."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import DictImageEnv, RandomImageEnv
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.torch_layers import (
    ChannelLayerNorm,
    FrameLayerNorm,
    ShiftChannelLayerNorm,
    ShiftL2Norm,
    VSimbaEncoder,
    image_input_normalization,
    shift_and_l2_normalize,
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

    def __init__(self, channels: int = 3, action_dim: int = 2):
        self.observation_space = spaces.Box(0, 255, (channels, 32, 32), np.uint8)
        self.action_space = spaces.Box(-1, 1, (action_dim,), np.float32)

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
        for m in ("channel", "shift", "frame", "shift-l2", False)
    }
    assert diff["channel"] == 0.0  # every pixel's channels are equal: one value after a per-pixel LayerNorm
    assert diff["shift"] < 1e-5  # only the sign of (gray - 3.0) survives, the same for every pixel
    assert diff["frame"] > 0.5 and diff[False] > 0.5 and diff["shift-l2"] > 0.1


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


def test_shift_l2_keeps_brightness_and_matches_simbav2s_embedding():
    """``"shift-l2"`` is SimbaV2's shift then l2 on each pixel: gray squares of different brightness, and
    single-channel images, give different features where the per-pixel LayerNorms give one value."""
    th.manual_seed(0)
    for channels in (3, 1):
        space = spaces.Box(0, 255, (channels, 32, 32), np.uint8)
        encoder = VSimbaEncoder(space, input_normalization="shift-l2")
        assert encoder.stem.in_channels == channels + 1  # the appended constant channel
        dim, bright = square_frames(channels, value=80), square_frames(channels, value=240)
        with th.no_grad():
            assert (encoder(dim) - encoder(bright)).abs().max() > 0.1  # the same squares, another gray level
        assert max_feature_difference(encoder, bright) > 0.1  # the per-pixel LayerNorms give exactly 0
    # Its definition: [x, 3] / ||[x, 3]|| per pixel (SimbaV2's state embedding, shift_and_l2_normalize), then the
    # per-channel affine.
    norm = ShiftL2Norm(3).double()
    with th.no_grad():
        for p in norm.parameters():
            p.add_(0.1 * th.randn_like(p))
    x = th.rand(2, 3, 5, 6, dtype=th.float64) - 0.5
    want = shift_and_l2_normalize(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
    want = want * norm.norm.weight.view(1, -1, 1, 1) + norm.norm.bias.view(1, -1, 1, 1)
    th.testing.assert_close(norm(x), want)


@pytest.mark.parametrize("shape", [(9, 32, 32), (3, 16, 17)])
def test_shift_l2_encoder_matches_the_textbook_encoder(shape):
    """The encoder's fast path (uint8 pixels, the affine folded into the stem) against the plain NCHW encoder of
    tests/test_fast_path.py fed the definition's output, values and gradients."""
    from types import SimpleNamespace

    from test_fast_path import outputs_and_grads, perturbed_encoder, textbook_features

    th.manual_seed(0)
    enc = perturbed_encoder(shape, input_normalization="shift-l2")
    rest = SimpleNamespace(
        offset=0.0, input_normalization=None, stem=enc.stem, stem_norm=enc.stem_norm, blocks=enc.blocks
    )

    def textbook(images):
        x = images - enc.offset
        x = th.cat([x, th.full_like(x[:, :1], 3.0)], dim=1)
        x = x / x.norm(dim=1, keepdim=True)
        x = x * enc.input_norm.norm.weight.view(1, -1, 1, 1) + enc.input_norm.norm.bias.view(1, -1, 1, 1)
        return textbook_features(rest, x)

    pixels = th.randint(0, 256, (3, *shape), dtype=th.uint8)
    grad_out = th.randn(3, enc.features_dim, dtype=th.float64)
    want, want_grads = outputs_and_grads(enc, lambda x: textbook(x.double() / 255), pixels, grad_out)
    for images in (pixels, pixels.double() / 255):
        got, got_grads = outputs_and_grads(enc, enc, images, grad_out)
        th.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
        for name, grad in want_grads.items():
            th.testing.assert_close(got_grads[name], grad, rtol=1e-9, atol=1e-10, msg=name)


PAPER_ID = "vsimba/dmc-cartpole-swingup-v0"


class Grayscale(gym.ObservationWrapper):
    """Channel-first luminance frames: ``(1, H, W)``, or ``(3, H, W)`` with the luminance in every channel."""

    def __init__(self, env: gym.Env, keep_channels: bool = False):
        super().__init__(env)
        _, height, width = env.observation_space.shape
        self.keep_channels = keep_channels
        self.observation_space = spaces.Box(0, 255, (3 if keep_channels else 1, height, width), np.uint8)

    def observation(self, observation):
        luminance = np.tensordot([0.299, 0.587, 0.114], observation.astype(np.float32), axes=1)[None]
        gray = np.round(luminance).astype(np.uint8)
        return np.repeat(gray, 3, axis=0) if self.keep_channels else gray


class GrayAndColour(gym.ObservationWrapper):
    """``{"rgb": the frame, "gray": its single-channel luminance}``."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.gray = Grayscale(env)
        self.observation_space = spaces.Dict({"rgb": env.observation_space, "gray": self.gray.observation_space})

    def observation(self, observation):
        return {"rgb": observation, "gray": self.gray.observation(observation)}


def paper_env(wrapper=None, frame_stack: int = 3, **wrapper_kwargs):
    """The paper's cartpole at 32x32 pixels behind ``wrapper``, frame-stacked as make_vsimba_env stacks."""
    from sb3_vsimba import VecPaddedFrameStack

    def make():
        env = gym.make(PAPER_ID, image_size=32)
        return env if wrapper is None else wrapper(env, **wrapper_kwargs)

    venv = make_vec_env(make, n_envs=1, seed=0)
    return VecPaddedFrameStack(venv, frame_stack) if frame_stack > 1 else venv


def rollout(venv, steps: int = 24) -> th.Tensor:
    """Observations of random actions, as the model stores them."""
    venv.action_space.seed(0)
    observations = [venv.reset()]
    for _ in range(steps):
        observations.append(venv.step(np.array([venv.action_space.sample()]))[0])
    return th.as_tensor(np.concatenate(observations))


def test_a_paper_env_behind_a_grayscale_frame_stack_gets_a_seeing_normalisation():
    """A paper id, single-channel frames stacked three times: three channels, but one per frame. "auto" takes the
    normalisation that keeps brightness, whose features differ for frames that differ (the port's would be blind to
    everything that does not move)."""
    from sb3_vsimba.diagnostics import blind_pair_fraction
    from sb3_vsimba.guards import still_frames

    venv = paper_env(Grayscale)
    model = vsimba(venv)
    assert model.policy_kwargs["input_normalization"] == "frame"
    assert "1-channel frames" in model._input_normalization_reason
    frames = rollout(venv)
    explicit = vsimba(venv, policy_kwargs=dict(input_normalization="channel")).policy.encoder
    with th.no_grad():
        for probe in (frames, still_frames(frames, 1)):
            assert blind_pair_fraction(probe, model.policy.encoder(probe))[0] == 0.0
        assert blind_pair_fraction(still_frames(frames, 1), explicit(still_frames(frames, 1)))[0] == 1.0


def test_near_gray_colour_frames_of_a_paper_env_are_decided_again_before_the_first_update():
    """Three channels per frame, but the luminance in each: the channel count looks like the paper's, the first
    frames the model trains on do not. Before its first update the choice becomes "frame", in place (the same
    parameters, so the optimiser keeps them), with a warning."""
    model = vsimba(paper_env(Grayscale, keep_channels=True))
    assert model.policy_kwargs["input_normalization"] == "channel"  # the frames have not been seen yet
    weight = model.policy.encoder.input_norm.weight
    with pytest.warns(UserWarning, match=r"'channel'.*maps the near-gray pixels of these frames \(100.0% .*'frame'"):
        model.learn(22)
    assert model._n_updates == 2
    assert model.policy_kwargs["input_normalization"] == "frame"
    assert isinstance(model.policy.encoder.input_norm, FrameLayerNorm)
    assert model.policy.encoder.input_norm.weight is weight
    assert any(p is weight for group in model.critic.optimizer.param_groups for p in group["params"])


def test_set_env_onto_gray_frames_decides_from_the_new_env_s_frames_not_the_buffer_s():
    """Trained on a paper env's colour frames, then set_env onto the same env in gray: the buffer still holds colour
    frames, but the choice is made on the frames of the env it now trains on, before its next update."""
    model = vsimba(paper_env())
    model.learn(24)
    assert model.policy_kwargs["input_normalization"] == "channel"
    model.set_env(paper_env(Grayscale, keep_channels=True))
    with pytest.warns(UserWarning, match="near-gray"):
        model.learn(2, reset_num_timesteps=False)
    assert model.policy_kwargs["input_normalization"] == "frame"
    assert isinstance(model.policy.encoder.input_norm, FrameLayerNorm)


class ChannelStack(gym.Wrapper):
    """The last ``n`` frames concatenated along the channels, newest last, as a gym wrapper (not ``VecFrameStack``)
    stacks them: ``(n C, H, W)`` frames that no VecEnv wrapper describes."""

    def __init__(self, env: gym.Env, n: int = 3):
        super().__init__(env)
        channels, height, width = env.observation_space.shape
        self.n, self.frames = n, []
        self.observation_space = spaces.Box(0, 255, (n * channels, height, width), np.uint8)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.frames = [obs] * self.n
        return np.concatenate(self.frames), info

    def step(self, action):
        obs, *rest = self.env.step(action)
        self.frames = [*self.frames[1:], obs]
        return np.concatenate(self.frames), *rest


def test_near_gray_share_judges_the_newest_three_channels_of_any_multiple_of_three():
    from sb3_vsimba.guards import near_gray_share

    colour = th.zeros(2, 3, 4, 4, dtype=th.uint8)
    colour[:, 0] = 200  # red: channels 200 levels apart
    gray = th.full((2, 3, 4, 4), 90, dtype=th.uint8)
    assert near_gray_share(th.cat([colour, colour, gray], dim=1), 9) == 1.0
    assert near_gray_share(th.cat([gray, gray, colour], dim=1), 9) == 0.0
    assert near_gray_share(th.cat([gray, colour], dim=1), 6) == 0.0
    assert near_gray_share(gray.float() / 255, 3) == 1.0
    assert near_gray_share(gray[:, :2], 2) is None and near_gray_share(gray[:, :1], 1) is None


def test_near_gray_frames_stacked_by_a_gym_wrapper_are_decided_again():
    """Nine channels per observation and no VecFrameStack: "auto" reads them as colour (a multiple of three) and
    takes the port's "channel" on a paper env; the first frames, near-gray in their newest three channels, decide
    again before the first update."""
    venv = paper_env(lambda env: ChannelStack(Grayscale(env, keep_channels=True)), frame_stack=1)
    assert venv.observation_space.shape == (9, 32, 32)
    model = vsimba(venv)
    assert model.policy_kwargs["input_normalization"] == "channel"
    with pytest.warns(UserWarning, match=r"'channel'.*maps the near-gray pixels of these frames \(100.0% .*'frame'"):
        model.learn(21)
    assert model.policy_kwargs["input_normalization"] == "frame" and model._n_updates == 1
    assert isinstance(model.policy.encoder.input_norm, FrameLayerNorm)


def multi(env, **kwargs):
    return VSimbaSAC("MultiInputPolicy", env, buffer_size=100, n_steps=1, seed=0, **kwargs)


def assert_same_after_loading(model: VSimbaSAC, path, env) -> VSimbaSAC:
    """Save, load onto ``env``, and check the input normalisations, their reason and the features came back."""
    model.save(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = VSimbaSAC.load(path, env=env)
    assert loaded.policy_kwargs["input_normalization"] == model.policy_kwargs["input_normalization"]
    assert loaded._input_normalization_reason == model._input_normalization_reason
    for key, encoder in loaded.policy.encoder.encoders.items():
        assert type(encoder.input_norm) is type(model.policy.encoder.encoders[key].input_norm)
    obs = {k: th.as_tensor(v) for k, v in env.reset().items()}
    with th.no_grad():
        th.testing.assert_close(loaded.policy.encoder(obs), model.policy.encoder(obs))
    return loaded


def test_auto_decides_per_image_key(tmp_path):
    """A colour key and a single-channel key of one paper env: the port's normalisation where the frames are colour,
    the brightness-keeping one where they are not; saved and loaded as a dict of one per key."""
    venv = paper_env(GrayAndColour, frame_stack=1)
    model = multi(venv)
    assert model.policy_kwargs["input_normalization"] == {"gray": "frame", "rgb": "channel"}
    encoders = model.policy.encoder.encoders
    assert isinstance(encoders["rgb"].input_norm, ChannelLayerNorm)
    assert isinstance(encoders["gray"].input_norm, FrameLayerNorm)
    loaded = assert_same_after_loading(model, tmp_path / "auto", venv)
    assert loaded.policy_kwargs["input_normalization"] == {"gray": "frame", "rgb": "channel"}
    assert "gray: " in loaded._input_normalization_reason and "rgb: " in loaded._input_normalization_reason


def test_a_named_dict_takes_effect_per_key_and_is_saved(tmp_path):
    """``input_normalization={key: mode}`` names each image key's mode: each encoder gets its own (``"shift-l2"``'s
    stem reads ``C + 1`` channels), ``"auto"`` decides nothing, and the dict comes back from a save and a load."""
    venv = paper_env(GrayAndColour, frame_stack=1)
    named = {"gray": "frame", "rgb": "shift-l2"}
    model = multi(venv, policy_kwargs=dict(input_normalization=named))
    assert model.policy_kwargs["input_normalization"] == named and model._input_normalization_reason is None
    encoders = model.policy.encoder.encoders
    assert isinstance(encoders["rgb"].input_norm, ShiftL2Norm) and encoders["rgb"].stem.in_channels == 3 + 1
    assert isinstance(encoders["gray"].input_norm, FrameLayerNorm) and encoders["gray"].stem.in_channels == 1
    assert model.policy.encoder.vector is None
    loaded = assert_same_after_loading(model, tmp_path / "named", venv)
    assert loaded.policy_kwargs["input_normalization"] == named


@pytest.mark.parametrize(
    "value, message",
    [
        (
            {"rgb": "frame"},
            r"it misses the image keys \['gray'\]\. A dict names every image key once: \['gray', 'rgb'\]",
        ),
        (
            {"rgb": "frame", "gray": "frame", "depth": "frame"},
            r"\['depth'\] are not image keys of the observations\. A dict names every image key once",
        ),
        ({"RGB": "frame", "gray": "frame"}, r"it misses the image keys \['rgb'\]; \['RGB'\] are not image keys"),
        (
            {"rgb": "layer", "gray": "frame"},
            r"input_normalization='layer' is not an image input normalisation: .*'frame'",
        ),
        (
            {"rgb": "auto", "gray": "frame"},
            r"'auto' decides for every image key or for none\. Pass input_normalization='auto', or name",
        ),
    ],
)
def test_a_dict_must_name_every_image_key_once_with_a_known_mode(value, message):
    from sb3_vsimba.errors import InvalidValueError

    with pytest.raises(InvalidValueError, match=message):
        multi(paper_env(GrayAndColour, frame_stack=1), policy_kwargs=dict(input_normalization=value))


def test_a_dict_may_not_name_a_vector_key():
    from sb3_vsimba.errors import InvalidValueError

    with pytest.raises(InvalidValueError, match=r"\['state'\] are not image keys of the observations"):
        multi(
            DummyVecEnv([DictImageEnv]), policy_kwargs=dict(input_normalization={"pixels": "frame", "state": "frame"})
        )


def test_a_model_moved_to_a_single_channel_env_decides_again(tmp_path):
    """Trained on a paper env (colour, one frame: the port's "channel"), then loaded onto a user's single-channel
    camera stacked three times (the same observation space): the saved choice would be blind there, so it is
    decided again, with a warning; the loaded weights are the saved ones. set_env does the same in place."""
    from sb3_vsimba import VecPaddedFrameStack

    trained = vsimba(paper_env(frame_stack=1))
    assert trained.policy_kwargs["input_normalization"] == "channel"
    trained.learn(22)
    trained.save(tmp_path / "paper")

    def mono():
        return VecPaddedFrameStack(DummyVecEnv([lambda: GraySquareEnv(1, action_dim=1)]), 3)

    with pytest.warns(UserWarning, match="decided again for this env, 'frame'"):
        loaded = VSimbaSAC.load(tmp_path / "paper", env=mono())
    assert loaded.policy_kwargs["input_normalization"] == "frame"
    assert isinstance(loaded.policy.encoder.input_norm, FrameLayerNorm)
    for (name, saved), got in zip(
        trained.policy.state_dict().items(), loaded.policy.state_dict().values(), strict=True
    ):
        th.testing.assert_close(got, saved, msg=name)
    assert max_feature_difference(loaded.policy.encoder, square_frames(3)) > 0.1
    weight = trained.policy.encoder.input_norm.weight
    with pytest.warns(UserWarning, match="decided again"):
        trained.set_env(mono())
    assert isinstance(trained.policy.encoder.input_norm, FrameLayerNorm)
    assert trained.policy.encoder.input_norm.weight is weight


def test_a_paper_model_loaded_onto_its_env_behind_a_grayscale_wrapper_decides_again(tmp_path):
    """Trained by make_vsimba_env on the colour cartpole ("channel"), loaded onto the same id behind a grayscale
    wrapper that keeps three channels (the same observation space, ids, env class and frame stack): the wrapper makes
    another env signature, so the check is scheduled afresh, and before the first update there the near-gray frames
    decide the choice again, to "frame", with a warning; the check then logs that it sees."""
    from sb3_vsimba import make_vsimba_env
    from sb3_vsimba.envs.registration import suite_info
    from sb3_vsimba.guards import env_signature
    from sb3_vsimba.vec_env import VecPaddedFrameStack, VecReturnScaling

    venv, gamma = make_vsimba_env(PAPER_ID, env_kwargs=dict(image_size=32))
    trained = vsimba(venv, gamma=gamma)
    assert trained.policy_kwargs["input_normalization"] == "channel"
    trained.learn(22)
    trained.save(tmp_path / "paper")
    gray = VecReturnScaling(
        VecPaddedFrameStack(
            make_vec_env(lambda: Grayscale(gym.make(PAPER_ID, image_size=32), keep_channels=True), n_envs=1, seed=0),
            3,
            padding=suite_info(PAPER_ID).frame_padding,
        ),
        gamma=gamma,
    )
    assert gray.observation_space == venv.observation_space
    assert env_signature(gray) != env_signature(venv) and "Grayscale" in env_signature(gray)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the channels alone do not show it
        loaded = VSimbaSAC.load(tmp_path / "paper", env=gray)
    assert loaded.policy_kwargs["input_normalization"] == "channel" and loaded._n_updates == 2
    with pytest.warns(UserWarning, match=r"near-gray pixels of these frames \(100.0% .*decided again for this env"):
        loaded.learn(1, reset_num_timesteps=False)
    assert loaded._n_updates == 3 and loaded.policy_kwargs["input_normalization"] == "frame"
    assert isinstance(loaded.policy.encoder.input_norm, FrameLayerNorm)
    assert loaded.logger.name_to_value["train/blind_pairs"] == 0.0


class VecGrayscale(VecEnvWrapper):
    """The luminance in every channel, as a VecEnv wrapper: no env signature shows it."""

    def _gray(self, obs: np.ndarray) -> np.ndarray:
        luminance = np.tensordot([0.299, 0.587, 0.114], obs.astype(np.float32), axes=([0], [1]))
        return np.repeat(np.round(luminance).astype(np.uint8)[:, None], 3, axis=1)

    def reset(self):
        return self._gray(self.venv.reset())

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for info in infos:
            if "terminal_observation" in info:
                info["terminal_observation"] = self._gray(info["terminal_observation"][None])[0]
        return self._gray(obs), rewards, dones, infos


def test_a_model_resumed_on_frames_its_env_signature_misses_decides_again(tmp_path):
    """The same ids, gym wrappers and frame stack, so the saved schedule continues (nothing logged off it), but a
    VecEnv wrapper turns the frames gray: the frames are looked at before the first update after every load
    regardless of the schedule, and the choice is decided again."""
    from sb3_vsimba import VecPaddedFrameStack
    from sb3_vsimba.guards import env_signature

    def cartpole(gray: bool):
        venv = make_vec_env(lambda: gym.make(PAPER_ID, image_size=32), n_envs=1, seed=0)
        return VecPaddedFrameStack(VecGrayscale(venv) if gray else venv, 3)

    colour = cartpole(gray=False)
    trained = vsimba(colour)
    trained.learn(22)
    trained.save(tmp_path / "paper")
    gray = cartpole(gray=True)
    assert env_signature(gray) == env_signature(colour)
    loaded = VSimbaSAC.load(tmp_path / "paper", env=gray)
    assert loaded.policy_kwargs["input_normalization"] == "channel"
    with pytest.warns(UserWarning, match="near-gray pixels of these frames.*decided again for this env, 'frame'"):
        loaded.learn(1, reset_num_timesteps=False)
    assert loaded.policy_kwargs["input_normalization"] == "frame"
    assert loaded._blindness_next_update == trained._blindness_next_update == 10_000
    assert "train/blind_pairs" not in loaded.logger.name_to_value  # off the schedule: warned, not logged


def test_a_named_choice_is_kept_on_another_env(tmp_path):
    """A normalisation the user named stays, even where it is blind (an ablation may want it): the blindness check
    says so before the first update."""
    model = vsimba(DummyVecEnv([lambda: GraySquareEnv(3)]), policy_kwargs=dict(input_normalization="channel"))
    model.save(tmp_path / "named")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loaded = VSimbaSAC.load(tmp_path / "named", env=DummyVecEnv([lambda: GraySquareEnv(3)]))
    assert loaded.policy_kwargs["input_normalization"] == "channel" and loaded._input_normalization_reason is None
    with pytest.warns(UserWarning, match="input normalisation 'channel'"):
        loaded.learn(22)
