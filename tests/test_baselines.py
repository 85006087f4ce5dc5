"""The comparison policies against DrQ-v2's published networks (transcribed below from facebookresearch/drqv2,
drqv2.py), IMPALA's figure and the parameter count of docs/recipe.md; VSimbaSAC trains them on a rendered DMC env."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.baselines import DrQv2Encoder, DrQv2Policy, DrQv2QNetworks, ImpalaEncoder, ImpalaPolicy
from sb3_vsimba.env_util import make_vsimba_env


def make_policy(cls=DrQv2Policy, action_dim=6, shape=(9, 84, 84), **kwargs):
    obs_space = spaces.Box(0, 255, shape, np.uint8)
    return cls(obs_space, spaces.Box(-1, 1, (action_dim,), np.float32), lambda _: 1e-4, **kwargs)


def n_params(*modules):
    return sum(p.numel() for p in {id(p): p for m in modules for p in m.parameters()}.values())


# DrQ-v2's networks as published (drqv2.py: Encoder, Actor, Critic), for counts and for outputs.
class ReferenceEncoder(nn.Module):
    def __init__(self, in_channels):
        super().__init__()
        self.convnet = nn.Sequential(
            nn.Conv2d(in_channels, 32, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1),
            nn.ReLU(),
        )

    def forward(self, obs):
        obs = obs / 255.0 - 0.5
        return self.convnet(obs).view(obs.shape[0], -1)


class ReferenceActor(nn.Module):
    def __init__(self, repr_dim, action_dim, feature_dim, hidden_dim):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.policy = nn.Sequential(
            nn.Linear(feature_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, action_dim),
        )

    def forward(self, obs):
        return th.tanh(self.policy(self.trunk(obs)))  # DrQ-v2's mean action


class ReferenceCritic(nn.Module):
    def __init__(self, repr_dim, action_dim, feature_dim, hidden_dim):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())
        self.Q1 = nn.Sequential(
            nn.Linear(feature_dim + action_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, 1),
        )
        self.Q2 = nn.Sequential(
            nn.Linear(feature_dim + action_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, 1),
        )

    def forward(self, obs, action):
        h_action = th.cat([self.trunk(obs), action], dim=-1)
        return self.Q1(h_action), self.Q2(h_action)


@pytest.fixture
def no_orthogonal_init(monkeypatch):
    """Counting parameters does not need the (slow) QR decompositions of orthogonal initialisation."""
    monkeypatch.setattr(nn.init, "orthogonal_", lambda tensor, gain=1.0: tensor)


@pytest.mark.parametrize("action_dim", [1, 6, 21])
def test_drqv2_parameter_count(no_orthogonal_init, action_dim):
    policy = make_policy(action_dim=action_dim)
    ours = n_params(policy.actor, policy.critic)  # no target network, the shared encoder once
    # DrQ-v2's own (DDPG) networks have the count of docs/recipe.md, Parameter counts ...
    reference = n_params(
        ReferenceEncoder(9), *(cls(39200, action_dim, 50, 1024) for cls in (ReferenceActor, ReferenceCritic))
    )
    assert reference == 7_258_190 + 3_073 * action_dim
    # ... and the SAC actor adds its log-std head Linear(1024 -> A) to them.
    assert n_params(policy.actor.log_std) == 1_025 * action_dim
    assert ours - n_params(policy.actor.log_std) == reference
    assert ours == 7_258_190 + 4_098 * action_dim
    assert policy.encoder.features_dim == 32 * 35 * 35
    # the target network is the critic's trunk and Q-networks, not the encoder
    assert n_params(policy.critic_target) == n_params(policy.critic.q_networks)
    assert not any(isinstance(m, nn.Conv2d) for m in policy.critic_target.modules())


def test_impala_encoder_shape_and_count(no_orthogonal_init):
    policy = make_policy(ImpalaPolicy)
    encoder = policy.encoder
    assert isinstance(encoder, ImpalaEncoder) and encoder.features_dim == 32 * 11 * 11
    # Espeholt et al. 2018, Figure 3: per stage conv(c_in -> c) + 2 residual blocks of two conv(c -> c), 3x3 + bias.
    count = sum(9 * c_in * c + c + 2 * 2 * (9 * c * c + c) for c_in, c in [(9, 16), (16, 32), (32, 32)])
    assert n_params(encoder) == count == 98_464
    # the predictors are DrQ-v2's (plus the SAC actor's log-std head), on 3,872 features
    assert isinstance(policy.critic.q_networks, DrQv2QNetworks)
    predictors = n_params(ReferenceActor(3872, 6, 50, 1024), ReferenceCritic(3872, 6, 50, 1024)) + 1_025 * 6
    assert n_params(policy.actor, policy.critic) - n_params(encoder) == predictors


def copy_weights(policy, encoder, actor, critic):
    """Load our weights into the reference networks (the layers correspond one to one)."""
    encoder.convnet.load_state_dict(policy.encoder.convnet.state_dict())
    ours = policy.actor.trunk
    actor.trunk.load_state_dict(ours[0].state_dict())
    for ref_index, layer in ((0, ours[1][0]), (2, ours[1][2]), (4, policy.actor.mu)):
        actor.policy[ref_index].load_state_dict(layer.state_dict())
    q_networks = policy.critic.q_networks
    critic.trunk.load_state_dict(q_networks.trunk.state_dict())
    critic.Q1.load_state_dict(q_networks.heads[0].state_dict())
    critic.Q2.load_state_dict(q_networks.heads[1].state_dict())


def test_drqv2_outputs_match_the_published_networks():
    th.manual_seed(0)
    policy = make_policy(action_dim=3, shape=(9, 32, 32), hidden_dim=64)
    encoder, actor, critic = ReferenceEncoder(9), ReferenceActor(2592, 3, 50, 64), ReferenceCritic(2592, 3, 50, 64)
    copy_weights(policy, encoder, actor, critic)
    obs = th.randint(0, 256, (5, 9, 32, 32), dtype=th.uint8)
    actions = th.rand(5, 3) * 2 - 1
    with th.no_grad():
        features = policy.critic.extract_features(obs, policy.encoder)
        th.testing.assert_close(features, encoder(obs.float()))
        th.testing.assert_close(policy.actor(obs, deterministic=True), actor(encoder(obs.float())))
        q1, q2 = critic(features, actions)
        th.testing.assert_close(policy.critic.q_networks(features, actions), th.stack([q1, q2]))
        th.testing.assert_close(th.cat(policy.critic(obs, actions), 1), th.cat([q1, q2], 1))


def test_drqv2_initialisation_and_optimiser():
    th.manual_seed(0)
    policy = make_policy(action_dim=2, shape=(9, 32, 32), hidden_dim=64)
    conv = policy.encoder.convnet[2].weight.flatten(1)  # (32, 288): orthogonal rows with gain sqrt(2)
    th.testing.assert_close(conv @ conv.T, 2.0 * th.eye(32), atol=1e-4, rtol=0)
    hidden = policy.critic.q_networks.heads[0][2].weight
    th.testing.assert_close(hidden @ hidden.T, th.eye(64), atol=1e-4, rtol=0)
    assert all(not m.bias.any() for m in policy.modules() if isinstance(m, (nn.Linear, nn.Conv2d)))
    # DrQ-v2's Adam: no weight decay
    for optimizer in (policy.actor.optimizer, policy.critic.optimizer):
        assert optimizer.defaults["weight_decay"] == 0.0 and optimizer.defaults["eps"] == 1e-8


@pytest.mark.parametrize("cls", [DrQv2Policy, ImpalaPolicy])
def test_gradient_routing(cls):
    th.manual_seed(0)
    policy = make_policy(cls, action_dim=2, shape=(9, 32, 32), hidden_dim=64)
    encoder_ids = {id(p) for p in policy.encoder.parameters()}
    actor_opt = {id(p) for g in policy.actor.optimizer.param_groups for p in g["params"]}
    critic_opt = {id(p) for g in policy.critic.optimizer.param_groups for p in g["params"]}
    assert not encoder_ids & actor_opt and encoder_ids <= critic_opt
    obs = th.randint(0, 256, (4, 9, 32, 32), dtype=th.uint8)
    actions, log_prob = policy.actor.action_log_prob(obs)
    (log_prob.sum() - policy.critic(obs, actions)[0].sum()).backward(inputs=policy.actor_parameters())
    assert all(p.grad is None for p in policy.encoder.parameters())
    policy.actor.action_log_prob(obs)[1].sum().backward()  # the actor reads detached features
    assert all(p.grad is None for p in policy.encoder.parameters())
    policy.critic(obs, actions.detach())[0].sum().backward()
    assert all(p.grad is not None for p in policy.encoder.parameters())


def test_sac_actor_std_is_bounded_and_learned():
    th.manual_seed(0)
    policy = make_policy(action_dim=2, shape=(9, 32, 32), hidden_dim=64)
    features = th.randn(7, policy.encoder.features_dim) * 100
    mean, log_std = policy.actor.dist_params(features)
    assert mean.shape == log_std.shape == (7, 2)
    assert (log_std >= -10).all() and (log_std <= 2).all() and log_std.std() > 0


@pytest.mark.parametrize("cls", [DrQv2Policy, ImpalaPolicy])
def test_vsimba_sac_trains_and_reloads_on_a_rendered_env(cls, tmp_path):
    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-balance-v0", seed=0, env_kwargs={"image_size": 32})
    model = VSimbaSAC(
        cls,
        venv,
        gamma=gamma,
        buffer_size=200,
        learning_starts=40,
        batch_size=8,
        seed=0,
        policy_kwargs={"hidden_dim": 64},
    )
    before = [p.detach().clone() for p in model.policy.encoder.parameters()]
    model.learn(60)
    assert model._n_updates == 20
    assert np.isfinite(model.logger.name_to_value["train/critic_loss"])
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.encoder.parameters(), strict=True))
    obs = venv.reset()
    action = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model.zip")
    loaded = VSimbaSAC.load(tmp_path / "model.zip", env=venv)
    assert type(loaded.policy) is cls and loaded.policy.hidden_dim == 64
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], action)
    # the policy saves and loads on its own too (SB3's BasePolicy.save: _get_constructor_parameters)
    model.policy.save(tmp_path / "policy.pt")
    policy = cls.load(tmp_path / "policy.pt")
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], action)


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="at least 15"):
        make_policy(shape=(9, 14, 14))
    with pytest.raises(ValueError, match="DrQv2Encoder needs image observations"):
        DrQv2Encoder(spaces.Box(-1, 1, (5,), np.float32))
    with pytest.raises(ValueError, match="ImpalaEncoder expects channel-first"):
        ImpalaEncoder(spaces.Box(0, 255, (32, 32, 9), np.uint8))
    with pytest.raises(ValueError, match="at least one stage"):
        ImpalaEncoder(spaces.Box(0, 255, (9, 32, 32), np.uint8), channels=())
    with pytest.raises(ValueError, match="n_critics"):
        DrQv2QNetworks(10, 2, n_critics=0)
