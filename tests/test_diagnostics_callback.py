"""DiagnosticsCallback inside learn() on a rendered DMC env (training unchanged, CSV keys), and compute_diagnostics
against the plain metric functions, brute force and VSimbaSAC.train's own critic loss."""

import copy
import csv
import math
import warnings

import numpy as np
import pytest
import torch as th
from helpers import RandomImageEnv
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from test_diagnostics import brute_feature_diversity, l2

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.baselines import DrQv2Policy
from sb3_vsimba.diagnostics import collect_activations, dormant_ratio, effective_grad_norm, sharpness
from sb3_vsimba.diagnostics_callback import DiagnosticsCallback, compute_diagnostics, critic_loss_closure
from sb3_vsimba.env_util import make_vsimba_env

GROUPS = ("encoder", "actor", "critic")
KEYS = [
    *(f"dormant_ratio/{g}" for g in GROUPS),
    "feature_diversity",
    "feature_norm",
    "param_norm",
    *(f"param_norm/{g}" for g in GROUPS),
    "grad_norm",
    *(f"grad_norm/{g}" for g in GROUPS),
    "critic_loss",
    "sharpness",
    "sharpness_converged",
    "seconds",
]
SMALL_VSIMBA = {"actor_hidden_dim": 32, "critic_hidden_dim": 64}
SMALL_DRQV2 = {"hidden_dim": 64}


def rendered_run(callback, log_dir):
    """A short run on a rendered DMC task with small heads: 20 random steps, then 20 updates."""
    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-balance-v0", seed=0, env_kwargs={"image_size": 32})
    model = VSimbaSAC(
        "CnnPolicy",
        venv,
        gamma=gamma,
        buffer_size=100,
        learning_starts=20,
        batch_size=8,
        seed=0,
        policy_kwargs=SMALL_VSIMBA,
    )
    model.set_logger(configure(str(log_dir), ["csv"]))
    model.learn(40, callback=callback)
    # the global random states a later draw would see
    model.rng_after = (th.get_rng_state(), np.random.get_state()[1].copy())
    return model


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    return rendered_run(None, tmp_path_factory.mktemp("plain"))


def assert_same_training(a, b):
    for (name, x), y in zip(a.policy.state_dict().items(), b.policy.state_dict().values(), strict=True):
        assert th.equal(x, y), name
    assert th.equal(a.log_ent_coef, b.log_ent_coef)
    assert th.equal(a.rng_after[0], b.rng_after[0]) and np.array_equal(a.rng_after[1], b.rng_after[1])
    for opt_a, opt_b in ((a.actor.optimizer, b.actor.optimizer), (a.critic.optimizer, b.critic.optimizer)):
        for s_a, s_b in zip(opt_a.state.values(), opt_b.state.values(), strict=True):
            assert th.equal(s_a["exp_avg_sq"], s_b["exp_avg_sq"])


def test_callback_leaves_training_unchanged_and_logs_to_csv(reference_run, tmp_path):
    measured = rendered_run(DiagnosticsCallback(every_n_steps=20, batch_size=8), tmp_path / "diag")
    assert reference_run._n_updates == measured._n_updates == 20
    assert_same_training(reference_run, measured)

    with open(tmp_path / "diag" / "progress.csv") as f:
        rows = [row for row in csv.DictReader(f) if row.get("diagnostics/sharpness")]
    assert [int(row["time/total_timesteps"]) for row in rows] == [20, 40]  # before and after learning starts
    for row in rows:
        for key in KEYS:
            assert math.isfinite(float(row[f"diagnostics/{key}"])), key
        assert 0 <= float(row["diagnostics/dormant_ratio/critic"]) <= 1
        assert 0 < float(row["diagnostics/feature_diversity"]) <= 1


class CarelessSampling(BaseCallback):
    """A control: samples the replay buffer without restoring NumPy's random state."""

    def _on_step(self):
        if self.num_timesteps % 20 == 0:
            self.model.replay_buffer.sample(8)
        return True


def test_the_comparison_detects_a_callback_that_disturbs_training(reference_run, tmp_path):
    disturbed = rendered_run(CarelessSampling(), tmp_path / "careless")
    with pytest.raises(AssertionError):
        assert_same_training(reference_run, disturbed)


def filled_model(policy="CnnPolicy", learning_rate=1e-4, image_pad=4, policy_kwargs=SMALL_VSIMBA):
    model = VSimbaSAC(
        policy,
        RandomImageEnv(shape=(9, 32, 32), action_dim=2),
        learning_rate=learning_rate,
        buffer_size=200,
        learning_starts=100,
        batch_size=8,
        image_pad=image_pad,
        seed=0,
        policy_kwargs=policy_kwargs,
    )
    model.learn(60)  # fills the buffer, no update yet
    return model


@pytest.mark.parametrize(("policy", "kwargs"), [("CnnPolicy", SMALL_VSIMBA), (DrQv2Policy, SMALL_DRQV2)])
def test_critic_loss_is_the_one_train_minimises(policy, kwargs):
    """With learning rate 0 an update changes nothing, so train()'s logged critic loss is the loss of the batch it
    sampled; replaying its random draws (batch, two shifts, the actor step's sample) gives the same batch here."""
    model = filled_model(policy, learning_rate=0.0, policy_kwargs=kwargs)
    numpy_state, torch_state = np.random.get_state(), th.get_rng_state()
    model.train(1, batch_size=8)
    logged = model.logger.name_to_value["train/critic_loss"]
    np.random.set_state(numpy_state)
    th.set_rng_state(torch_state)
    data = model.sample_replay(8)
    obs, next_obs = model._augment(data.observations), model._augment(data.next_observations)
    with th.no_grad():
        model.actor.action_log_prob_from_features(model.critic.extract_features(obs, model.policy.encoder))
    loss = critic_loss_closure(model, data, obs, next_obs)()
    assert loss.item() == pytest.approx(logged, rel=1e-6)


@pytest.mark.parametrize(
    ("policy", "kwargs", "encoder_unit_dim"), [("CnnPolicy", SMALL_VSIMBA, -1), (DrQv2Policy, SMALL_DRQV2, 1)]
)
def test_compute_diagnostics_against_the_metric_functions(policy, kwargs, encoder_unit_dim):
    model = filled_model(policy, image_pad=0, policy_kwargs=kwargs)  # no augmentation: the batch is data itself
    data = model.replay_buffer.sample(16)
    th.manual_seed(1)
    results = compute_diagnostics(model, data)
    assert sorted(results) == sorted(KEYS)

    policy = model.policy
    encoder, actor, q_networks = policy.encoder, policy.actor, policy.critic.q_networks
    features = policy.critic.extract_features(data.observations, encoder).detach()
    # V-Simba's conv-block ReLUs act on channel-last maps; DrQ-v2's on channel-first ones
    acts = collect_activations(encoder, lambda: encoder(data.observations.float() / 255))
    assert results["dormant_ratio/encoder"] == dormant_ratio(acts, unit_dim=encoder_unit_dim)
    acts = collect_activations(actor, lambda: actor.dist_params(features), exclude=[encoder])
    assert results["dormant_ratio/actor"] == dormant_ratio(acts)
    acts = collect_activations(q_networks, lambda: q_networks(features, data.actions))
    assert results["dormant_ratio/critic"] == dormant_ratio(acts)
    assert results["feature_diversity"] == pytest.approx(brute_feature_diversity(features), rel=1e-6)
    assert results["feature_norm"] == pytest.approx(features.norm(dim=1).mean().item(), rel=1e-6)
    params = list(encoder.parameters())
    formula = sum(p.numel() * l2(p) for p in params) / sum(p.numel() for p in params)
    assert results["param_norm/encoder"] == pytest.approx(formula, rel=1e-9)

    # the gradients training would apply: critic loss -> encoder + critic heads, actor loss -> actor
    th.manual_seed(1)
    loss_fn = critic_loss_closure(model, data, data.observations, data.next_observations)
    loss_fn().backward()
    actions, log_prob = actor.action_log_prob_from_features(features)
    alpha = model.log_ent_coef.detach().exp()
    (alpha * log_prob - q_networks.q_values(features, actions).min(dim=0).values).mean().backward(
        inputs=policy.actor_parameters()
    )
    assert results["grad_norm/encoder"] == pytest.approx(effective_grad_norm(encoder), rel=1e-6)
    assert results["grad_norm/critic"] == pytest.approx(effective_grad_norm(q_networks), rel=1e-6)
    assert results["grad_norm/actor"] == pytest.approx(effective_grad_norm(policy.actor_parameters()), rel=1e-6)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert results["sharpness"] == sharpness(loss_fn, [*encoder.parameters(), *q_networks.parameters()])
    assert results["sharpness_converged"] == float(not caught)


def test_encoder_dormancy_is_scored_over_the_whole_batch_despite_cpu_chunks():
    model = filled_model("CnnPolicy", image_pad=0, policy_kwargs=SMALL_VSIMBA)
    encoder = model.policy.encoder
    data = model.replay_buffer.sample(16)
    chunked = collect_activations(encoder, lambda: encoder(data.observations))
    encoder.cpu_chunk_bytes = 3 * encoder._largest_map * 4  # 3 samples per chunk: 6 calls of each layer
    assert len(collect_activations(encoder, lambda: encoder(data.observations))) == 6 * len(chunked)
    results = compute_diagnostics(model, data)
    assert encoder.cpu_chunk_bytes == 3 * encoder._largest_map * 4  # restored
    del encoder.cpu_chunk_bytes
    assert encoder._chunk_size(data.observations) >= 16  # the default: one chunk for this small batch
    assert results["dormant_ratio/encoder"] == dormant_ratio(chunked, unit_dim=-1)


def test_measure_touches_no_grad_parameter_rng_or_buffer():
    model = filled_model()
    callback = DiagnosticsCallback(batch_size=16)
    callback.init_callback(model)
    th.manual_seed(3)
    for p in model.policy.parameters():
        p.grad = th.randn_like(p)
    before = copy.deepcopy(model.policy.state_dict())
    grads = [p.grad.clone() for p in model.policy.parameters()]
    buffer = copy.deepcopy(model.replay_buffer.__dict__)
    numpy_state, torch_state = np.random.get_state(), th.get_rng_state()

    results = callback.measure()
    assert set(results) == set(KEYS)
    assert all(th.equal(p.grad, g) for p, g in zip(model.policy.parameters(), grads, strict=True))
    assert all(th.equal(v, model.policy.state_dict()[k]) for k, v in before.items())
    assert th.equal(th.get_rng_state(), torch_state)
    after = np.random.get_state()
    assert after[0] == numpy_state[0] and np.array_equal(after[1], numpy_state[1]) and after[2:] == numpy_state[2:]
    for key, value in buffer.items():
        if isinstance(value, np.ndarray):
            assert np.array_equal(value, model.replay_buffer.__dict__[key]), key
        elif isinstance(value, (int, float, bool)):
            assert value == model.replay_buffer.__dict__[key], key


def test_state_policy_without_encoder_nonlinearities():
    model = VSimbaSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, learning_starts=100, seed=0)
    model.learn(30)
    results = compute_diagnostics(model, model.replay_buffer.sample(16))
    # SimbaStateExtractor has no nonlinearity module and no parameter (only running statistics)
    assert set(KEYS) - set(results) == {"dormant_ratio/encoder", "param_norm/encoder", "grad_norm/encoder"}


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="every_n_steps"):
        DiagnosticsCallback(every_n_steps=0)
    with pytest.raises(ValueError, match="batch_size"):
        DiagnosticsCallback(batch_size=1)
    with pytest.raises(ValueError, match="sharpness_method"):
        DiagnosticsCallback(sharpness_method="arnoldi")
    with pytest.raises(TypeError, match="VSimbaSAC"):
        SAC("MlpPolicy", "Pendulum-v1").learn(1, callback=DiagnosticsCallback())
