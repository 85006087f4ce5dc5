"""VSimbaSAC(reward_scaling="auto") (docs/guide/reward_scaling.md): the algorithm scales rewards on any env that
does not already normalise them, bitwise as VecReturnScaling would; the statistics travel with the model; the critic
says when its support clips (train/target_clip_fraction)."""

from __future__ import annotations

import copy
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from sb3_vsimba import ResumableCheckpointCallback, VecPaddedFrameStack, VecReturnScaling, VSimbaSAC, resume
from sb3_vsimba import guards as guards_module
from sb3_vsimba.distributional import categorical_td_target, edge_mass, make_support
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.vec_env import RewardScaler, SamplingNormalizer

pytestmark = [
    pytest.mark.usefixtures("one_torch_thread"),
    pytest.mark.filterwarnings("ignore:FrameStackReplayBuffer. episodes are short"),
]

TINY_POLICY = dict(critic_hidden_dim=32, critic_num_blocks=1, actor_hidden_dim=16, action_embed_dim=16)
GAMMA = 0.9


class LargeRewardFrames(gym.Env):
    """Random 16x16 RGB frames; rewards ``scale * (1 + noise + action[0])``, far beyond the critic's support for a
    large ``scale``; episodes of 6 to 14 steps ending in terminations (even lengths) or truncations (odd)."""

    def __init__(self, scale: float = 100.0) -> None:
        self.observation_space = spaces.Box(0, 255, (3, 16, 16), np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.scale, self.length, self.t = scale, 0, 0

    def _frame(self) -> np.ndarray:
        return self.np_random.integers(0, 256, self.observation_space.shape, dtype=np.uint8)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.length, self.t = int(self.np_random.integers(6, 15)), 0
        return self._frame(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        reward = self.scale * float(1.0 + 0.5 * self.np_random.normal() + action[0])
        end = self.t >= self.length
        return self._frame(), reward, end and self.length % 2 == 0, end and self.length % 2 == 1, {}


class LargeRewardVector(LargeRewardFrames):
    """The same rewards and episodes on 4-d float observations."""

    def __init__(self, scale: float = 100.0) -> None:
        super().__init__(scale)
        self.observation_space = spaces.Box(-10, 10, (4,), np.float32)

    def _frame(self) -> np.ndarray:
        return (3.0 * self.np_random.normal(size=4) + 2.0).astype(np.float32)


def raw_env(n_envs: int = 1, seed: int = 0, frames: bool = True, scale: float = 100.0) -> VecEnv:
    """Frames -> Monitor -> VecEnv -> frame stack: the pipeline without any reward normalisation."""
    env_class = LargeRewardFrames if frames else LargeRewardVector
    venv: VecEnv = DummyVecEnv([lambda: Monitor(env_class(scale)) for _ in range(n_envs)])
    venv.seed(seed)
    return VecPaddedFrameStack(venv, 3) if frames else venv


def make_model(env: VecEnv, **kwargs: Any) -> VSimbaSAC:
    policy = "CnnPolicy" if len(env.observation_space.shape) == 3 else "MlpPolicy"
    options = dict(buffer_size=300, learning_starts=20, batch_size=8, gamma=GAMMA, seed=0, policy_kwargs=TINY_POLICY)
    return VSimbaSAC(policy, env, **{**options, **kwargs})


def assert_equal_parameters(a: VSimbaSAC, b: VSimbaSAC) -> None:
    pa, pb = a.policy.state_dict(), b.policy.state_dict()
    assert pa.keys() == pb.keys()
    for key in pa:
        assert th.equal(pa[key], pb[key]), key
    assert th.equal(a.log_ent_coef, b.log_ent_coef)


# --- The auto rule -------------------------------------------------------------------------------------------------


def test_auto_scales_a_raw_env_and_leaves_the_env_as_it_was():
    env = raw_env()
    model = make_model(env)
    assert isinstance(model.reward_scaler, RewardScaler)
    assert model.reward_scaler.gamma == GAMMA and model.reward_scaler.support_bound == 5.0
    assert model.get_env() is env and model.get_vec_normalize_env() is None


@pytest.mark.parametrize(
    ("wrap", "setting", "scaled_by_algorithm"),
    [
        (lambda v: VecReturnScaling(v, gamma=GAMMA), "auto", False),
        (lambda v: VecNormalize(v, norm_obs=False, norm_reward=True, gamma=GAMMA), "auto", False),
        (lambda v: VecNormalize(v, norm_obs=False, norm_reward=False), "auto", True),
        (lambda v: v, False, False),
        (lambda v: VecReturnScaling(v, gamma=GAMMA), True, True),
    ],
    ids=["VecReturnScaling", "VecNormalize-norm_reward", "VecNormalize-no-norm_reward", "raw-False", "forced-True"],
)
def test_auto_rule_on_each_kind_of_env(wrap, setting, scaled_by_algorithm):
    env = wrap(raw_env())
    model = make_model(env, reward_scaling=setting)
    assert (model.reward_scaler is not None) is scaled_by_algorithm
    model.learn(40)
    batch_rewards = model.sample_replay(8).rewards  # sampling goes through one scale, never two
    assert th.isfinite(batch_rewards).all()
    if scaled_by_algorithm:
        assert isinstance(model._sampling_env(), SamplingNormalizer)
    else:
        assert model._sampling_env() is model.get_vec_normalize_env()


@pytest.mark.parametrize("setting", ["yes", 1, None])
def test_bad_setting_is_refused(setting):
    with pytest.raises(InvalidValueError, match="reward_scaling must be 'auto'"):
        make_model(raw_env(), reward_scaling=setting)


def test_numpy_bools_count_as_bools():
    assert make_model(VecReturnScaling(raw_env(), gamma=GAMMA), reward_scaling=np.True_).reward_scaler is not None
    assert make_model(raw_env(), reward_scaling=np.False_).reward_scaler is None


def test_a_reward_normalising_vec_normalize_below_the_outermost_one_is_refused():
    nested = VecNormalize(VecReturnScaling(raw_env(frames=False), gamma=GAMMA), norm_obs=True, norm_reward=False)
    with pytest.raises(InvalidValueError, match=r"norm_reward=True below its outermost VecNormalize: .* scaled twice"):
        make_model(nested)


@pytest.mark.parametrize(
    ("outer_norm_reward", "setting", "refused"),
    [(False, False, False), (True, False, True), (False, "auto", True), (False, True, True)],
)
def test_a_nested_reward_normaliser_is_refused_only_where_rewards_would_be_scaled_twice(
    outer_norm_reward, setting, refused
):
    """With reward_scaling=False and an outermost VecNormalize that leaves rewards alone, the inner VecReturnScaling
    scales them once (SB3's SAC on that env): accepted, and the buffer stores and samples those scaled rewards."""
    inner = VecReturnScaling(raw_env(frames=False), gamma=GAMMA)
    env = VecNormalize(inner, norm_obs=False, norm_reward=outer_norm_reward, gamma=GAMMA)
    if refused:
        with pytest.raises(InvalidValueError, match="scaled twice"):
            make_model(env, reward_scaling=setting)
        return
    model = make_model(env, reward_scaling=setting, n_steps=1, learning_starts=100)
    scaled = []
    step_wait = inner.step_wait

    def record():
        result = step_wait()
        scaled.append(result[1].copy())
        return result

    inner.step_wait = record
    model.learn(30)
    buffer = model.replay_buffer
    np.testing.assert_allclose(buffer.rewards[:30, 0], np.concatenate(scaled), rtol=1e-6)
    batch = buffer._get_samples(np.arange(30), env=model._sampling_env())
    np.testing.assert_allclose(batch.rewards.numpy()[:, 0], np.concatenate(scaled), rtol=1e-6)
    assert np.abs(np.concatenate(scaled)).max() < 20  # scaled (the raw rewards are about 100)


def test_return_scaling_over_an_observation_normaliser_is_refused():
    """VecReturnScaling over VecNormalize(norm_obs=True): the buffer would store the inner wrapper's normalised
    observations (SB3 reads get_original_obs of the outermost VecNormalize), never normalised again. Refused, naming
    the layout that works (test_vec_normalize_observations_are_normalised_at_sampling_with_the_algorithm_scaling_rewards
    checks it); the same nesting is refused by VSimbaSAC when it is built from VecNormalize objects."""
    observations = VecNormalize(raw_env(frames=False), norm_obs=True, norm_reward=False)
    with pytest.raises(InvalidValueError, match=r"norm_obs=True.*outermost wrapper instead, without VecReturnScaling"):
        VecReturnScaling(observations, gamma=GAMMA)
    nested = VecNormalize(observations, norm_obs=False, norm_reward=False)
    with pytest.raises(InvalidValueError, match="norm_obs=True below its outermost VecNormalize"):
        make_model(nested, reward_scaling=False)


def test_verbose_says_once_what_was_done(capsys):
    make_model(raw_env(), verbose=1)
    make_model(VecReturnScaling(raw_env(), gamma=GAMMA), verbose=1)
    out = capsys.readouterr().out
    assert out.count("VSimbaSAC: scaling rewards by the return-variance scale (gamma=0.9") == 1
    assert out.count("VSimbaSAC: no reward scaling by the algorithm (the env's VecReturnScaling normalises") == 1


def test_make_vsimba_env_gets_no_second_scaling():
    from sb3_vsimba import make_vsimba_env

    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-balance-v0", env_kwargs={"image_size": 32})
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, buffer_size=100, policy_kwargs=TINY_POLICY)
    assert model.reward_scaler is None and model._sampling_env() is venv
    venv.close()


def test_without_time_limit_bootstrapping_the_scalers_return_restarts_at_time_limits():
    """With ``handle_timeout_termination=False`` the TD target stops at time limits, so the algorithm's G restarts
    there too: the horizon it measures is the critic's. Bitwise VecReturnScaling's paper default, which restarts G at
    every episode end (the reference, as above)."""
    no_bootstrap = dict(replay_buffer_kwargs=dict(handle_timeout_termination=False))
    by_algorithm = make_model(raw_env(), **no_bootstrap).learn(90)
    assert not by_algorithm.replay_buffer.handle_timeout_termination
    assert by_algorithm.reward_scaler.restart_on_truncation
    by_wrapper = make_model(VecReturnScaling(raw_env(), gamma=GAMMA), **no_bootstrap).learn(90)
    scaler, wrapper = by_algorithm.reward_scaler, by_wrapper.get_vec_normalize_env()
    assert scaler.ret_rms.count == wrapper.ret_rms.count > 80
    assert scaler.ret_rms.var == wrapper.ret_rms.var and scaler.ret_rms.abs_max == wrapper.ret_rms.abs_max
    np.testing.assert_array_equal(scaler.returns, wrapper.returns)
    assert_equal_parameters(by_algorithm, by_wrapper)
    # Bootstrapping through time limits (the default) carries G through them instead: other statistics.
    carried = make_model(raw_env()).learn(90).reward_scaler
    assert not carried.restart_on_truncation and carried.ret_rms.var != scaler.ret_rms.var


def test_a_return_carried_through_time_limits_is_refused_where_the_td_target_stops_at_them():
    carrying = VecReturnScaling(raw_env(), gamma=GAMMA, restart_on_truncation=False)
    with pytest.raises(InvalidValueError, match=r"restart_on_truncation=False\) carries .* handle_timeout_termination"):
        make_model(carrying, replay_buffer_kwargs=dict(handle_timeout_termination=False))
    make_model(carrying)  # bootstrapping through time limits: the return the wrapper measures is the critic's
    # With reward_scaling=True the algorithm's scaler replaces the wrapper's at sampling: nothing to refuse.
    assert make_model(
        carrying, reward_scaling=True, **dict(replay_buffer_kwargs=dict(handle_timeout_termination=False))
    ).reward_scaler.restart_on_truncation


@pytest.mark.parametrize("n_envs", [1, 2])
def test_auto_on_a_raw_env_trains_bitwise_as_the_env_wrapped_in_vec_return_scaling(n_envs):
    """The independent reference is the package's VecReturnScaling wrapper (tested against the recipe's formula in
    test_vec_env.py): the same seed gives the same statistics, the same stored and sampled rewards and the same
    parameters. On an env that is not one of the paper's, G carries through time-limit truncations, as the wrapper's
    ``restart_on_truncation=False`` does."""
    by_algorithm = make_model(raw_env(n_envs)).learn(90)  # one after the other: they share torch's global RNG
    assert not by_algorithm.reward_scaler.restart_on_truncation
    by_wrapper = make_model(VecReturnScaling(raw_env(n_envs), gamma=GAMMA, restart_on_truncation=False)).learn(90)
    wrapper = by_wrapper.get_vec_normalize_env()
    scaler = by_algorithm.reward_scaler
    assert scaler.ret_rms.count == wrapper.ret_rms.count and scaler.ret_rms.count > 80
    assert scaler.ret_rms.var == wrapper.ret_rms.var and scaler.ret_rms.mean == wrapper.ret_rms.mean
    assert scaler.ret_rms.abs_max == wrapper.ret_rms.abs_max and scaler.reward_scale == wrapper.reward_scale
    np.testing.assert_array_equal(scaler.returns, wrapper.returns)
    np.testing.assert_array_equal(by_algorithm.replay_buffer.rewards, by_wrapper.replay_buffer.rewards)
    assert_equal_parameters(by_algorithm, by_wrapper)
    assert scaler.reward_scale > 50  # rewards of about 100: far from the identity


def test_scaled_batches_follow_the_recipe_formula():
    """Sampled 1-step rewards are the stored raw rewards divided by max(sqrt(var_G + 1e-8), max|G| / 5), with G
    recomputed here from the stored rewards and episode ends (restarting at terminations: on an env that is not one
    of the paper's, G carries through time-limit truncations, as the TD target bootstraps through them)."""
    model = make_model(raw_env(), n_steps=1)
    model.learn(60)
    buffer = model.replay_buffer
    rewards, dones = buffer.rewards[: buffer.pos, 0], buffer.dones[: buffer.pos, 0]
    timeouts = buffer.timeouts[: buffer.pos, 0]
    returns, g = [], 0.0
    for reward, done, timeout in zip(rewards, dones, timeouts, strict=True):
        g = GAMMA * g + float(reward)
        returns.append(g)
        if done and not timeout:
            g = 0.0
    assert timeouts.any() and (dones.astype(bool) & ~timeouts.astype(bool)).any()  # both kinds of episode end
    returns = np.array(returns)
    # Welford from count 1e-4 with mean 0, var 1, as SB3's RunningMeanStd starts.
    count, mean, var = 1e-4, 0.0, 1.0
    for value in returns:
        delta = value - mean
        total = count + 1
        m2 = var * count + delta**2 * count / total
        mean, var, count = mean + delta / total, m2 / total, total
    scale = max(np.sqrt(var + 1e-8), np.abs(returns).max() / 5.0)
    assert model.reward_scaler.reward_scale == pytest.approx(scale, rel=1e-9)
    indices = np.arange(buffer.pos)
    batch = buffer._get_samples(indices, env=model._sampling_env())
    np.testing.assert_allclose(batch.rewards.numpy()[:, 0], rewards / scale, rtol=1e-6)


def test_vec_normalize_observations_are_normalised_at_sampling_with_the_algorithm_scaling_rewards():
    """VecNormalize(norm_obs=True, norm_reward=False) on vector observations: the buffer stores the raw observations
    (SB3's get_original_obs) and batches are normalised with VecNormalize's current statistics, as in SB3's SAC; the
    algorithm scales the rewards."""
    venv = VecNormalize(raw_env(frames=False), norm_obs=True, norm_reward=False)
    model = make_model(venv, n_steps=1)
    assert model.reward_scaler is not None
    model.learn(60)
    buffer = model.replay_buffer
    indices = np.arange(buffer.pos)
    batch = buffer._get_samples(indices, env=model._sampling_env())
    raw = buffer.observations[: buffer.pos, 0]
    assert np.abs(raw).max() > 3  # stored raw, not normalised
    np.testing.assert_allclose(batch.observations.numpy(), venv.normalize_obs(raw), rtol=1e-6)
    np.testing.assert_allclose(
        batch.rewards.numpy()[:, 0], buffer.rewards[: buffer.pos, 0] / model.reward_scaler.reward_scale, rtol=1e-6
    )


# --- The scale is part of the model --------------------------------------------------------------------------------


def test_save_load_and_replay_buffer_carry_the_statistics(tmp_path: Path):
    model = make_model(raw_env())
    model.learn(60)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    scaler = copy.deepcopy(model.reward_scaler)

    loaded = VSimbaSAC.load(tmp_path / "model.zip", env=raw_env(seed=5))
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.reward_scaler is not None and loaded.reward_scaler is not model.reward_scaler
    assert vars(loaded.reward_scaler.ret_rms) == vars(scaler.ret_rms)
    assert loaded.reward_scaler.reward_scale == scaler.reward_scale
    np.random.seed(3)
    expected = model.sample_replay(16)
    np.random.seed(3)
    got = loaded.sample_replay(16)
    assert th.equal(expected.rewards, got.rewards)
    # It continues from the loaded statistics.
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.reward_scaler.ret_rms.count == pytest.approx(scaler.ret_rms.count + 20)
    # Loaded with more envs: the statistics stay, the per-env returns restart.
    wider = VSimbaSAC.load(tmp_path / "model.zip", env=raw_env(2))
    assert vars(wider.reward_scaler.ret_rms) == vars(scaler.ret_rms)
    np.testing.assert_array_equal(wider.reward_scaler.returns, np.zeros(2))


def test_set_env_decides_again():
    model = make_model(raw_env())
    model.learn(30)
    with pytest.warns(UserWarning, match="scaled its rewards itself .* no longer does"):
        model.set_env(VecReturnScaling(raw_env(), gamma=GAMMA))
    assert model.reward_scaler is None
    model.set_env(raw_env())
    assert model.reward_scaler is not None and model.reward_scaler.ret_rms.count == pytest.approx(1e-4)


def test_resume_from_a_checkpoint_is_bitwise_the_uninterrupted_run(tmp_path: Path):
    total, crash = 130, 100

    def run(folder: Path, steps: int) -> VSimbaSAC:
        model = make_model(raw_env())
        model.learn(steps, callback=ResumableCheckpointCallback(50, folder))
        return model

    reference = run(tmp_path / "ref", total)
    run(tmp_path / "run", crash)  # checkpoints at 50 and 100; the "crash" is the end of this process's learn()
    resumed = resume(tmp_path / "run", raw_env(), total, callback=ResumableCheckpointCallback(50, tmp_path / "run"))
    assert resumed.num_timesteps == reference.num_timesteps == total
    assert_equal_parameters(resumed, reference)
    assert vars(resumed.reward_scaler.ret_rms) == vars(reference.reward_scaler.ret_rms)
    np.testing.assert_array_equal(resumed.reward_scaler.returns, reference.reward_scaler.returns)


def test_evaluation_reports_raw_returns():
    """The env the model holds is the user's: Monitor's episode returns (what EvalCallback and the rollout logs
    report) are raw, in the task's units."""
    model = make_model(raw_env())
    model.learn(60)
    returns = [info["r"] for info in model.ep_info_buffer]
    assert returns and np.mean(np.abs(returns)) > 100


# --- train/target_clip_fraction ------------------------------------------------------------------------------------


def brute_force_edge_mass(atoms: np.ndarray, probs: np.ndarray, support: np.ndarray) -> float:
    """C51's projection written out atom by atom: the mass that lands on the first and last atoms, per sample,
    averaged."""
    v_min, v_max, k = support[0], support[-1], len(support)
    dz = (v_max - v_min) / (k - 1)
    total = 0.0
    for b in range(atoms.shape[0]):
        projected = np.zeros(k)
        for j in range(k):
            z = min(max(atoms[b, j], v_min), v_max)
            pos = (z - v_min) / dz
            lower, upper = int(np.floor(pos)), int(np.ceil(pos))
            if lower == upper:
                projected[lower] += probs[b, j]
            else:
                projected[lower] += probs[b, j] * (upper - pos)
                projected[upper] += probs[b, j] * (pos - lower)
        total += projected[0] + projected[-1]
    return total / atoms.shape[0]


def test_edge_mass_matches_a_brute_force_count_on_a_hand_made_batch():
    support = make_support(11, -5.0, 5.0)
    generator = th.Generator().manual_seed(0)
    rewards = th.tensor([[100.0], [-100.0], [0.0], [2.3], [4.9], [-0.7]])
    dones = th.tensor([[0.0], [0.0], [1.0], [0.0], [0.0], [0.0]])
    discounts = th.full((6, 1), 0.9)
    next_probs = th.softmax(th.randn(6, 11, generator=generator), dim=-1)
    bonus = 0.05 * th.randn(6, 1, generator=generator)
    target = categorical_td_target(rewards, discounts, dones, next_probs, bonus, support)
    atoms = (rewards + discounts * (1 - dones) * (support + bonus)).double().numpy()
    expected = brute_force_edge_mass(atoms, next_probs.double().numpy(), support.double().numpy())
    assert edge_mass(target).item() == pytest.approx(expected, abs=1e-6)
    # Rows 0 and 1 are entirely on an edge atom, row 2 (terminal, reward 0) entirely on the middle one.
    assert edge_mass(target[:2]).item() == pytest.approx(1.0)
    assert edge_mass(target[2:3]).item() == pytest.approx(0.0, abs=1e-7)


def test_train_logs_the_edge_mass_of_the_targets_it_used():
    model = make_model(raw_env(), reward_scaling=False, learning_rate=0.0, image_pad=0)
    model.learn(40)
    batch = model.sample_replay(8)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    torch_state = th.get_rng_state()
    model.train(1, batch_size=8)
    logged = model.logger.name_to_value["train/target_clip_fraction"]
    th.set_rng_state(torch_state)
    with th.no_grad():  # replay the actor step's sample, then build the same target
        features = model.critic.extract_features(batch.observations, model.policy.encoder)
        model.actor.action_log_prob_from_features(features)
    expected = edge_mass(model.td_target(batch)).item()
    assert logged == pytest.approx(expected, rel=1e-6)
    assert logged > 0.5  # raw rewards of about 100 against a support of [-5, 5]


def clip_warnings(model: VSimbaSAC, steps: int) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(steps)
    return [str(w.message) for w in caught if "edge atoms" in str(w.message)]


def test_the_clipping_warning_fires_once_without_scaling_and_stays_silent_with_it(monkeypatch):
    monkeypatch.setattr(guards_module, "TARGET_CLIP_WINDOW", 20)
    unscaled = clip_warnings(make_model(raw_env(frames=False), reward_scaling=False), 100)
    assert len(unscaled) == 1
    assert "reward_scaling='auto'" in unscaled[0] and "v_min=..., v_max=..." in unscaled[0]
    assert "% of their probability mass on the edge atoms of the support [-5, 5]" in unscaled[0]
    scaled = make_model(raw_env(frames=False))
    assert clip_warnings(scaled, 100) == []
    assert scaled.logger.name_to_value["train/target_clip_fraction"] < 0.1


class ShortTimeLimitedEpisodes(gym.Env):
    """Rewards ``1 + 0.5 noise + 0.2 action``, 40-step episodes that a time limit ends: the TD target bootstraps
    through every episode end, so the critic learns a horizon of about ``1 / (1 - gamma) = 100`` steps."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = spaces.Box(-1, 1, (1,), np.float32)
        self.t = 0

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        reward = 1.0 + 0.5 * self.np_random.normal() + 0.2 * float(action[0])
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), reward, False, self.t >= 40, {}


def clip_fractions(venv: VecEnv, steps: int) -> tuple[list[float], list[str]]:
    """The logged train/target_clip_fraction of every train() call, and the clipping warnings, of a short run."""
    model = VSimbaSAC(
        "MlpPolicy",
        venv,
        gamma=0.99,
        batch_size=32,
        learning_starts=200,
        learning_rate=1e-3,
        buffer_size=steps,
        seed=0,
        policy_kwargs=dict(critic_hidden_dim=64, critic_num_blocks=1, actor_hidden_dim=32, action_embed_dim=16),
    )
    fractions: list[float] = []
    watch = model.guards.clipping.observe
    model.guards.clipping.observe = lambda fraction, steps_: (fractions.append(fraction), watch(fraction, steps_))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(steps)
    return fractions, [str(w.message) for w in caught if "edge atoms" in str(w.message)]


def test_short_time_limited_episodes_keep_the_targets_inside_the_support(monkeypatch, one_torch_thread):
    """G restarted at every time limit measures 40 steps of a 100-step horizon: the targets clip (the reference run,
    VecReturnScaling's paper default). The algorithm's scaler carries G through truncations and stays inside."""
    monkeypatch.setattr(guards_module, "TARGET_CLIP_WINDOW", 500)

    def env() -> VecEnv:
        venv = DummyVecEnv([lambda: Monitor(ShortTimeLimitedEpisodes())])
        venv.seed(0)
        return venv

    carried, quiet = clip_fractions(env(), 2000)
    assert np.mean(carried[-500:]) < 0.1 and quiet == []
    restarted, warned = clip_fractions(VecReturnScaling(env(), gamma=0.99), 2000)
    assert np.mean(restarted[-500:]) > 0.1
    # The advice fits the case: scaling is on already, so it names the truncations, not "turn reward scaling on".
    assert len(warned) == 1 and "restart_on_truncation=False" in warned[0] and "turn reward scaling on" not in warned[0]


def test_the_support_is_a_policy_keyword():
    model = make_model(
        raw_env(frames=False), policy_kwargs={**TINY_POLICY, "v_min": -20.0, "v_max": 20.0, "n_atoms": 41}
    )
    support = model.critic.q_networks.support
    assert support.shape == (41,) and support[0] == -20 and support[-1] == 20
    assert model.reward_scaler.support_bound == 20.0


@pytest.mark.parametrize(("v_min", "v_max", "bound"), [(-10.0, 0.0, 10.0), (0.0, 3.0, 3.0), (-2.0, 8.0, 2.0)])
def test_the_scaler_fits_one_sided_and_asymmetric_supports(v_min, v_max, bound):
    kwargs = {**TINY_POLICY, "v_min": v_min, "v_max": v_max}
    assert make_model(raw_env(frames=False), policy_kwargs=kwargs).reward_scaler.support_bound == bound


def test_a_support_without_zero_is_refused_with_the_fixes():
    with pytest.raises(InvalidValueError, match=r"support \[1, 5\] does not contain 0.* \(reward_scaling=False\)"):
        make_model(raw_env(frames=False), policy_kwargs={**TINY_POLICY, "v_min": 1.0, "v_max": 5.0})
    model = make_model(raw_env(frames=False), reward_scaling=False, policy_kwargs={**TINY_POLICY, "v_min": 1.0})
    assert model.reward_scaler is None


def test_sampling_normalizer_without_vec_normalize_leaves_observations():
    scaler = RewardScaler(1, 0.9)
    scaler.update(np.array([3.0]), np.array([True]))
    normalizer = SamplingNormalizer(None, scaler)
    obs = np.arange(6.0).reshape(2, 3)
    assert normalizer.normalize_obs(obs) is obs and not normalizer.norm_obs
    np.testing.assert_allclose(normalizer.normalize_reward(np.array([3.0])), [3.0 / scaler.reward_scale], rtol=1e-6)


def test_non_finite_rewards_are_refused_before_they_reach_the_statistics():
    scaler = RewardScaler(2, 0.9)
    scaler.update(np.array([1.0, 2.0]), np.array([True, True]))
    before = copy.deepcopy(vars(scaler.ret_rms)), scaler.returns.copy()
    with pytest.raises(ValueError, match="VSimbaSAC's reward scaling got the reward nan from env 1"):
        scaler.update(np.array([1.0, np.nan]), np.array([False, False]))
    assert vars(scaler.ret_rms) == before[0]
    np.testing.assert_array_equal(scaler.returns, before[1])
