"""Files written by earlier versions of the package load and resume training: a saved VSimbaSAC model, a
VecReturnScaling's vecnormalize.pkl and a pickled RewardScaler from each commit where their pickled attributes
changed (tests/data/old_pickles/README.md says which commit wrote which file, and how)."""

from __future__ import annotations

import importlib.util
import pickle
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_vsimba import VecReturnScaling, VSimbaSAC
from sb3_vsimba.torch_layers import ChannelLayerNorm, FrameLayerNorm
from sb3_vsimba.vec_env import RewardScaler

pytestmark = pytest.mark.usefixtures("one_torch_thread")

DATA = Path(__file__).parent / "data" / "old_pickles"
_spec = importlib.util.spec_from_file_location("old_pickles_writer", DATA / "write.py")
writer = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(writer)  # type: ignore[union-attr]

#: The commits that wrote the fixtures, and the image input normalisation each model used.
COMMITS = {
    "bb105e5": "channel",  # release 0.1.0: no input_normalization choice, no overlap_env "auto"
    "3e427e6": "channel",  # the last commit before the choice and before restart_on_truncation
    "da0a457": "frame",  # the choice saved (auto on a non-paper env: "frame"), with the feature-spread flag
}


def saved_parameters(path: Path) -> dict[str, th.Tensor]:
    with zipfile.ZipFile(path) as archive, archive.open("policy.pth") as f:
        return th.load(f, map_location="cpu")


@pytest.mark.parametrize("commit", COMMITS)
def test_an_old_model_loads_and_resumes_training(commit):
    path = DATA / f"model-{commit}.zip"
    with open(DATA / f"reward_scaler-{commit}.pkl", "rb") as f:
        pickled_scaler = pickle.load(f)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about: the frames are colour
        model = VSimbaSAC.load(path, env=writer.venv(seed=1))
    for name, tensor in saved_parameters(path).items():
        th.testing.assert_close(model.policy.state_dict()[name], tensor, msg=name)
    mode = COMMITS[commit]
    assert model.policy_kwargs["input_normalization"] == mode
    assert isinstance(model.policy.encoder.input_norm, ChannelLayerNorm if mode == "channel" else FrameLayerNorm)
    # The algorithm's reward scaler comes back with its statistics; its return now carries through time limits, as
    # the TD target bootstraps through them on this env (the earlier code restarted it at every episode end).
    scaler = model.reward_scaler
    assert scaler.ret_rms.count == pickled_scaler.ret_rms.count > 20
    assert scaler.reward_scale == pickled_scaler.reward_scale and not scaler.restart_on_truncation
    updates = model._n_updates
    model.learn(30, reset_num_timesteps=False)
    assert model._n_updates == updates + 30 and model.num_timesteps == 70
    assert scaler.ret_rms.count == pickled_scaler.ret_rms.count + 30
    # The blindness check ran again (a model of da0a457 saved a flag that had turned its check off for good).
    assert model.logger.name_to_value["train/blind_pairs"] == 0.0
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


@pytest.mark.parametrize("commit", COMMITS)
def test_an_old_model_moved_to_a_single_channel_camera_decides_again(commit):
    """The same model on a single-channel camera stacked three times (the same observation space): a saved
    per-pixel channel LayerNorm would be blind there, so it is decided again; a saved "frame" stays."""
    env = VecFrameStack(writer.venv(channels=1), 3, channels_order="first")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = VSimbaSAC.load(DATA / f"model-{commit}.zip", env=env)
    decided = [str(w.message) for w in caught if "decided again" in str(w.message)]
    assert len(decided) == (COMMITS[commit] == "channel")
    assert model.policy_kwargs["input_normalization"] == "frame"
    assert isinstance(model.policy.encoder.input_norm, FrameLayerNorm)
    messages = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(40, reset_num_timesteps=False)
    messages = [str(w.message) for w in caught if "VSimbaSAC" in str(w.message)]
    assert not messages and model.logger.name_to_value["train/blind_pairs"] == 0.0


@pytest.mark.parametrize("commit", COMMITS)
def test_an_old_vecnormalize_pkl_resumes_training(commit):
    """A VecReturnScaling pickled before restart_on_truncation existed (bb105e5, 3e427e6) restarts its return at
    every episode end, as it did; it steps, scales and trains without an AttributeError."""
    scaling = VecReturnScaling.load(str(DATA / f"vecnormalize-{commit}.pkl"), writer.venv(seed=2))
    assert scaling.restart_on_truncation and scaling.ret_rms.count > 25
    count, scale = scaling.ret_rms.count, scaling.reward_scale
    assert scale > 0 and scaling.normalize_reward(np.array([scale]))[0] == pytest.approx(1.0)
    model = VSimbaSAC(
        "CnnPolicy",
        scaling,
        gamma=scaling.gamma,
        buffer_size=100,
        batch_size=8,
        learning_starts=10,
        seed=0,
        policy_kwargs=writer.POLICY_KWARGS,
    )
    model.learn(12)  # one episode end (10 steps, a time limit) on the way
    assert model._n_updates == 2 and scaling.ret_rms.count == count + 12
    assert scaling.returns[0] == pytest.approx(
        sum(0.99 ** (1 - k) * r for k, r in enumerate(raw_rewards(model, 10, 12)))
    )


def raw_rewards(model: VSimbaSAC, start: int, stop: int) -> list[float]:
    """The raw rewards of the steps ``start`` to ``stop - 1`` of one env, as the replay buffer keeps them."""
    return [float(r) for r in model.replay_buffer.rewards[start:stop, 0]]


@pytest.mark.parametrize("commit", COMMITS)
def test_an_old_reward_scaler_pickle_scales_and_updates(commit):
    with open(DATA / f"reward_scaler-{commit}.pkl", "rb") as f:
        scaler = pickle.load(f)
    # Before the choice existed it restarted G at every episode end (the class default fills it in); da0a457's
    # carried G through the time limits of this env, which is not one of the paper's.
    assert isinstance(scaler, RewardScaler) and scaler.restart_on_truncation == (commit != "da0a457")
    count, scale = scaler.ret_rms.count, scaler.reward_scale
    np.testing.assert_allclose(scaler.normalize_reward(np.array([2.0 * scale])), [2.0])
    scaler.update(np.array([0.5]), np.array([False]), np.array([False]))
    assert scaler.ret_rms.count == count + 1
