import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_vsimba.policies import CnnPolicy, MlpPolicy
from sb3_vsimba.torch_layers import VSimbaEncoder


def make_policy(action_dim=6, shape=(9, 84, 84), cls=CnnPolicy, **kwargs):
    obs_space = spaces.Box(0, 255, shape, np.uint8) if len(shape) == 3 else spaces.Box(-1, 1, shape, np.float32)
    return cls(obs_space, spaces.Box(-1, 1, (action_dim,), np.float32), lambda _: 1e-4, **kwargs)


def n_params(params):
    return sum(p.numel() for p in {id(p): p for p in params}.values())


@pytest.mark.parametrize("action_dim", [1, 6, 21])
def test_parameter_count_matches_recipe(action_dim):
    policy = make_policy(action_dim)
    total = n_params([*policy.actor.parameters(), *policy.critic.parameters()])
    assert total == 5_004_663 + 386 * action_dim
    # the target network is the critic head only
    assert n_params(policy.critic_target.parameters()) == n_params(policy.critic.q_networks.parameters())


def test_one_encoder_trained_by_the_critic_only():
    policy = make_policy()
    encoder = policy.encoder
    assert isinstance(encoder, VSimbaEncoder)
    assert policy.actor.features_extractor is encoder and policy.critic.features_extractor is encoder
    enc_ids = {id(p) for p in encoder.parameters()}
    actor_opt = {id(p) for g in policy.actor.optimizer.param_groups for p in g["params"]}
    critic_opt = {id(p) for g in policy.critic.optimizer.param_groups for p in g["params"]}
    assert not enc_ids & actor_opt
    assert enc_ids <= critic_opt
    assert actor_opt == {id(p) for p in policy.actor_parameters()}
    assert not any(isinstance(m, VSimbaEncoder) for m in policy.critic_target.modules())
    opt = policy.actor.optimizer
    assert isinstance(opt, th.optim.AdamW) and opt.defaults["weight_decay"] == 1e-2 and opt.defaults["eps"] == 1e-8


def test_other_optimizers_get_their_own_defaults_as_in_sb3():
    sgd = make_policy(2, shape=(4,), cls=MlpPolicy, optimizer_class=th.optim.SGD)
    assert isinstance(sgd.critic.optimizer, th.optim.SGD)  # no AdamW keyword (betas, eps) forced on it
    adam = make_policy(2, shape=(4,), cls=MlpPolicy, optimizer_class=th.optim.Adam)
    assert adam.actor.optimizer.defaults["weight_decay"] == 0  # Adam's, not the paper's decoupled AdamW decay
    assert adam.actor.optimizer.defaults == th.optim.Adam([th.zeros(1, requires_grad=True)], lr=1e-4).defaults


def test_gradient_routing():
    th.manual_seed(0)
    policy = make_policy(shape=(9, 32, 32))
    obs = th.randint(0, 256, (4, 9, 32, 32), dtype=th.uint8)
    actions, log_prob = policy.actor.action_log_prob(obs)
    q = policy.critic(obs, actions)[0]
    (log_prob.mean() - q.mean()).backward(inputs=policy.actor_parameters())
    assert all(p.grad is None for p in policy.encoder.parameters())
    assert all(p.grad is not None for p in policy.actor_parameters())
    # the actor never passes gradient into the encoder, even with a plain backward
    policy.actor.action_log_prob(obs)[1].sum().backward()
    assert all(p.grad is None for p in policy.encoder.parameters())
    policy.critic(obs, actions.detach())[0].sum().backward()
    assert all(p.grad is not None for p in policy.encoder.parameters())


def test_actor_log_std_bounds_and_deterministic():
    th.manual_seed(0)
    policy = make_policy(shape=(9, 32, 32))
    with th.no_grad():
        policy.actor.log_std.bias.fill_(1e3)
        feats = th.randn(3, policy.encoder.features_dim)
        _, log_std = policy.actor.dist_params(feats)
        th.testing.assert_close(log_std, th.full_like(log_std, 2.0))
        policy.actor.log_std.bias.fill_(-1e3)
        assert th.allclose(policy.actor.dist_params(feats)[1], th.tensor(-10.0))
        obs = th.randint(0, 256, (3, 9, 32, 32), dtype=th.uint8)
        det = policy.actor(obs, deterministic=True)
        th.testing.assert_close(det, th.tanh(policy.actor.dist_params(policy.actor._features(obs))[0]))


def test_twin_critics_and_ablations():
    twin = make_policy(n_critics=2)
    single = make_policy()
    head = n_params(single.critic.q_networks.parameters())
    assert n_params(twin.critic.q_networks.parameters()) == 2 * head
    mse = make_policy(critic_type="mse")
    assert mse.critic.q_networks.heads[0].out.out_features == 1
    no_ln = make_policy(use_layer_norm=False)
    assert not any(isinstance(m, th.nn.LayerNorm) for m in no_ln.modules())
    no_affine = make_policy(layer_norm_affine=False)
    assert all(m.weight is None for m in no_affine.modules() if isinstance(m, th.nn.LayerNorm))
    no_input = make_policy(input_normalization=False)
    assert isinstance(no_input.critic.q_networks.heads[0].action_embed[1], th.nn.Identity)
    assert isinstance(no_input.encoder.input_norm, th.nn.Identity)
    with pytest.raises(ValueError, match="critic_type"):
        make_policy(critic_type="quantile")


def test_mlp_policy_features():
    policy = make_policy(shape=(3,), cls=MlpPolicy)
    assert policy.encoder.features_dim == 4
    total = n_params([*policy.actor.parameters(), *policy.critic.parameters()])
    assert total < 5_000_000
