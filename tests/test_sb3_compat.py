"""SB3's own test patterns (tests/test_run.py, test_save_load.py, test_cnn.py, test_predict.py) with VSimbaSAC in
SAC's place."""

import os

import numpy as np
import pytest
import torch as th
from helpers import RandomImageEnv
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize, VecTransposeImage

from sb3_vsimba import VSimbaSAC

SMALL = dict(buffer_size=200, learning_starts=20, batch_size=4, seed=0)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(train_freq=(1, "episode"), gradient_steps=-1),
        dict(ent_coef=0.05, target_update_interval=2),
        dict(
            learning_rate=lambda progress: 1e-4 * progress,
            action_noise=NormalActionNoise(np.zeros(2), 0.1 * np.ones(2)),
        ),
        dict(n_steps=1, gamma=0.95),
        dict(policy_kwargs=dict(n_critics=2, critic_type="mse", use_layer_norm=False)),
    ],
)
def test_run(kwargs):
    model = VSimbaSAC("CnnPolicy", RandomImageEnv(episode_length=10), **{**SMALL, **kwargs})
    model.learn(40)
    assert model.num_timesteps == 40 and model._n_updates > 0


def test_multi_env_and_vec_normalize():
    venv = VecNormalize(make_vec_env(RandomImageEnv, n_envs=2, seed=0), norm_obs=False, norm_reward=True)
    model = VSimbaSAC("CnnPolicy", venv, **SMALL)
    model.learn(60)
    assert model._vec_normalize_env is venv and venv.ret_rms.count > 1
    assert model.replay_buffer.observations.dtype == np.uint8


def test_save_load_round_trip(tmp_path):
    env = RandomImageEnv(episode_length=10)
    model = VSimbaSAC("CnnPolicy", env, **SMALL, policy_kwargs=dict(n_critics=2))
    model.learn(40)
    obs = np.stack([env.observation_space.sample() for _ in range(5)])
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = VSimbaSAC.load(tmp_path / "model", env=env)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    for (name, p), (_, q) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(p, q), name
    assert th.equal(model.log_ent_coef, loaded.log_ent_coef)
    assert (
        loaded.ent_coef_optimizer.state_dict()["state"][0]["step"]
        == model.ent_coef_optimizer.state_dict()["state"][0]["step"]
    )
    # the shared encoder is still shared after loading
    assert loaded.actor.features_extractor is loaded.critic.features_extractor
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.pos == model.replay_buffer.pos
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.num_timesteps == 50


def test_callbacks_progress_bar_tensorboard(tmp_path):
    env = RandomImageEnv(episode_length=10)
    eval_cb = EvalCallback(RandomImageEnv(episode_length=10), n_eval_episodes=2, eval_freq=15, log_path=str(tmp_path))
    ckpt_cb = CheckpointCallback(save_freq=20, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = VSimbaSAC("CnnPolicy", env, tensorboard_log=str(tmp_path / "tb"), **SMALL)
    model.learn(40, callback=[eval_cb, ckpt_cb], progress_bar=True)
    evaluations = np.load(tmp_path / "evaluations.npz")
    assert evaluations["results"].shape == (2, 2)
    assert sorted(os.listdir(tmp_path / "ckpt")) == [
        "rl_model_20_steps.zip",
        "rl_model_40_steps.zip",
        "rl_model_replay_buffer_20_steps.pkl",
        "rl_model_replay_buffer_40_steps.pkl",
    ]
    runs = os.listdir(tmp_path / "tb")
    assert runs == ["VSimbaSAC_1"]
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "tb" / runs[0]))


def test_predict_channel_last_and_first():
    env = RandomImageEnv(channels_last=True)
    model = VSimbaSAC("CnnPolicy", env, **SMALL)
    assert isinstance(model.get_env(), VecTransposeImage)
    assert model.observation_space.shape == (9, 32, 32)
    env.observation_space.seed(0)
    obs_last = np.stack([env.observation_space.sample() for _ in range(3)])
    obs_first = obs_last.transpose(0, 3, 1, 2)
    a_last, _ = model.predict(obs_last, deterministic=True)
    a_first, _ = model.predict(obs_first, deterministic=True)
    np.testing.assert_array_equal(a_last, a_first)
    single, _ = model.predict(obs_last[0], deterministic=True)
    assert single.shape == (2,)
    # A batch of one takes other float32 convolution kernels than a batch of three (a few 1e-6 apart).
    np.testing.assert_allclose(single, a_last[0], rtol=1e-4, atol=1e-5)
    assert np.all(np.abs(model.predict(obs_last)[0]) <= 1.0)


def test_predict_on_vec_env_obs_and_get_set_parameters():
    venv = DummyVecEnv([RandomImageEnv, RandomImageEnv])
    model = VSimbaSAC("CnnPolicy", venv, **SMALL)
    obs = venv.reset()
    actions, state = model.predict(obs, deterministic=True)
    assert actions.shape == (2, 2) and state is None
    other = VSimbaSAC("CnnPolicy", venv, **{**SMALL, "seed": 1})
    assert not np.array_equal(other.predict(obs, deterministic=True)[0], actions)
    other.set_parameters(model.get_parameters())
    np.testing.assert_array_equal(other.predict(obs, deterministic=True)[0], actions)
