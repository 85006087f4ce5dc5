"""Every keyword of SB3's ``SAC`` and ``SACPolicy`` works with VSimbaSAC or fails with a clear error
(docs/guide/sac_compat.md), and the paper's defaults are unchanged."""

import hashlib
import inspect

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import DictImageEnv, RandomImageEnv
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.baselines import DrQv2Policy
from sb3_vsimba.buffers import MemoryEfficientNStepReplayBuffer
from sb3_vsimba.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, VSimbaPolicy, net_arch_to_heads
from sb3_vsimba.torch_layers import ResidualMLP, ResidualMLPBlock, VSimbaEncoder

TINY = dict(buffer_size=300, learning_starts=16, batch_size=8, seed=0)


class RandomVectorEnv(RandomImageEnv):
    """RandomImageEnv with a 3-dimensional vector observation."""

    def __init__(self, episode_length=20):
        super().__init__(episode_length=episode_length)
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        _, reward, terminated, truncated, info = super().step(action)
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), reward, terminated, truncated, info


def make_policy(cls=MlpPolicy, shape=(3,), action_dim=2, **kwargs):
    obs_space = spaces.Box(0, 255, shape, np.uint8) if len(shape) == 3 else spaces.Box(-1, 1, shape, np.float32)
    return cls(obs_space, spaces.Box(-1, 1, (action_dim,), np.float32), lambda _: 1e-3, **kwargs)


def head_shape(mlp: ResidualMLP) -> tuple[int, int]:
    return mlp.output_dim, sum(isinstance(m, ResidualMLPBlock) for m in mlp)


def ids(params) -> set[int]:
    return {id(p) for p in params}


@pytest.mark.parametrize(
    ("sb3_class", "ours"),
    [(SAC, VSimbaSAC), (SACPolicy, VSimbaPolicy)],
)
def test_every_sb3_keyword_is_in_the_signature(sb3_class, ours):
    theirs = set(inspect.signature(sb3_class.__init__).parameters)
    assert theirs - set(inspect.signature(ours.__init__).parameters) == set()


# Names, shapes and optimiser parameter lists of VSimbaSAC("CnnPolicy", env) for (9, 84, 84) images and 6 actions,
# hashed with the code from before every SAC keyword was supported (see _digest).
BEFORE_SAC_KEYWORDS = {
    "architecture": "e77c26e3bb2af16e",
    "actor_optimizer": "e08f4c7b308c72f3",
    "critic_optimizer": "b415c38991448aa9",
    "ent_coef_optimizer": "2e0fd15e087cd5e2",
}
PAPER_ADAMW = dict(lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-2, amsgrad=False, fused=True)


def _digest(lines: list[str]) -> str:
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:16]


@pytest.mark.parametrize("action_dim", [1, 6])
def test_paper_defaults_are_unchanged(one_torch_thread, action_dim):
    model = VSimbaSAC("CnnPolicy", RandomImageEnv(shape=(9, 84, 84), action_dim=action_dim), buffer_size=10)
    policy = model.policy
    assert policy.share_features_extractor and not policy.use_sde and model.n_steps == 3
    assert policy.net_arch == dict(pi=[128], qf=[512, 512])
    assert head_shape(policy.actor.trunk) == (128, 1)
    assert [head_shape(h.trunk) for h in policy.critic.q_networks.heads] == [(512, 2)]
    assert isinstance(policy.encoder, VSimbaEncoder) and policy.encoder.features_dim == 800
    assert policy.encoder.projection is None
    assert policy.actor.features_extractor is policy.critic.features_extractor
    assert all(isinstance(b.act, nn.ReLU) for b in policy.modules() if isinstance(b, ResidualMLPBlock))
    unique = {id(p): p for p in [*policy.actor.parameters(), *policy.critic.parameters()]}
    assert sum(p.numel() for p in unique.values()) == 5_004_663 + 386 * action_dim
    assert ids(model.critic_target.parameters()).isdisjoint(unique)
    assert sum(p.numel() for p in model.critic_target.parameters()) == sum(
        p.numel() for p in policy.critic.q_networks.parameters()
    )

    names = {id(p): n for n, p in policy.named_parameters()}
    names[id(model.log_ent_coef)] = "log_ent_coef"
    optimizers = dict(
        actor_optimizer=model.actor.optimizer,
        critic_optimizer=model.critic.optimizer,
        ent_coef_optimizer=model.ent_coef_optimizer,
    )
    for name, optimizer in optimizers.items():
        assert type(optimizer) is th.optim.AdamW
        assert {k: optimizer.defaults[k] for k in PAPER_ADAMW} == PAPER_ADAMW
        assert len(optimizer.param_groups) == 1
        if action_dim == 6:
            assert _digest([names[id(p)] for p in optimizer.param_groups[0]["params"]]) == BEFORE_SAC_KEYWORDS[name]
    assert ids(model.actor.optimizer.param_groups[0]["params"]) == ids(policy.actor_parameters())
    assert ids(model.critic.optimizer.param_groups[0]["params"]) == ids(policy.critic.parameters())
    if action_dim == 6:
        architecture = [f"{n}:{tuple(p.shape)}" for n, p in policy.named_parameters()]
        assert _digest(architecture) == BEFORE_SAC_KEYWORDS["architecture"]


@pytest.mark.parametrize(
    ("net_arch", "actor", "critic"),
    [
        ([64, 64], (64, 2), (64, 2)),
        ([16], (16, 1), (16, 1)),
        (dict(pi=[32], qf=[16, 16, 16]), (32, 1), (16, 3)),
    ],
)
def test_net_arch_maps_onto_the_residual_heads(net_arch, actor, critic):
    policy = make_policy(net_arch=net_arch, n_critics=2)
    assert head_shape(policy.actor.trunk) == actor
    assert [head_shape(h.trunk) for h in policy.critic.q_networks.heads] == [critic, critic]
    assert policy.net_arch == dict(pi=[actor[0]] * actor[1], qf=[critic[0]] * critic[1])
    # the policy saves the resolved sizes, so loading rebuilds the same heads
    params = policy._get_constructor_parameters()
    assert (params["actor_hidden_dim"], params["actor_num_blocks"]) == actor
    assert (params["critic_hidden_dim"], params["critic_num_blocks"]) == critic


def test_net_arch_of_the_paper_is_the_default():
    default, explicit = make_policy(), make_policy(net_arch=dict(pi=[128], qf=[512, 512]))
    shapes = [[(n, p.shape) for n, p in policy.state_dict().items()] for policy in (default, explicit)]
    assert shapes[0] == shapes[1]


@pytest.mark.parametrize("net_arch", [[64, 32], [], dict(pi=[64]), dict(pi=[64], vf=[64]), [0], 64, [64.0]])
def test_unsupported_net_arch_lists_the_supported_forms(net_arch):
    with pytest.raises(ValueError, match=r"Supported forms: None .* dict\(pi="):
        net_arch_to_heads(net_arch)
    with pytest.raises(ValueError, match="Supported forms"):
        make_policy(net_arch=net_arch)


def test_net_arch_and_head_sizes_are_exclusive():
    with pytest.raises(ValueError, match=r"either net_arch=.* or actor_hidden_dim"):
        make_policy(net_arch=[64], actor_hidden_dim=32)


def test_activation_fn_reaches_the_heads_not_the_encoder():
    policy = make_policy(CnnPolicy, shape=(3, 16, 16), activation_fn=nn.Tanh)
    blocks = [m for m in policy.modules() if isinstance(m, ResidualMLPBlock)]
    assert len(blocks) == 1 + 2 + 2 and all(  # actor, critic, target critic
        isinstance(b.act, nn.Tanh) for b in blocks
    )
    assert all(isinstance(b.act, nn.ReLU) for b in policy.encoder.blocks)


def test_features_dim_projects_the_encoder_output():
    natural = make_policy(CnnPolicy, shape=(3, 16, 16))
    same = make_policy(CnnPolicy, shape=(3, 16, 16), features_extractor_kwargs=dict(features_dim=32))
    projected = make_policy(CnnPolicy, shape=(3, 16, 16), features_extractor_kwargs=dict(features_dim=8))
    assert natural.encoder.features_dim == 32 and same.encoder.projection is None
    assert sum(p.numel() for p in same.parameters()) == sum(p.numel() for p in natural.parameters())
    encoder = projected.encoder
    assert encoder.features_dim == 8 and isinstance(encoder.projection[0], nn.Linear)
    obs = th.randint(0, 256, (4, 3, 16, 16), dtype=th.uint8)
    features = projected.critic.extract_features(obs, encoder)
    assert features.shape == (4, 8)
    with th.no_grad():
        unprojected = encoder.blocks(
            encoder.stem_pool(encoder.stem_norm(encoder.stem(encoder.input_norm(obs / 255.0 - 0.5))))
        )
        th.testing.assert_close(features, encoder.projection(unprojected.flatten(1)), rtol=1e-4, atol=1e-4)
    assert projected.critic.q_networks.heads[0].trunk[0].in_features == 8 + 128
    with pytest.raises(ValueError, match="features_dim must be a positive int"):
        make_policy(CnnPolicy, shape=(3, 16, 16), features_extractor_kwargs=dict(features_dim=0))


def test_cnn_output_dim_projects_each_image_of_a_dict():
    obs_space = DictImageEnv().observation_space
    policy = MultiInputPolicy(
        obs_space, spaces.Box(-1, 1, (2,)), lambda _: 1e-3, features_extractor_kwargs=dict(cnn_output_dim=16)
    )
    assert policy.encoder.encoders["pixels"].features_dim == 16
    assert policy.encoder.features_dim == 16 + 4  # the 3-dim state, shifted and L2-normalised


@pytest.mark.parametrize("share", [True, False])
def test_share_features_extractor_routes_gradients(share):
    th.manual_seed(0)
    policy = make_policy(CnnPolicy, shape=(3, 16, 16), share_features_extractor=share)
    actor_encoder, critic_encoder = policy.actor.features_extractor, policy.critic.features_extractor
    assert (actor_encoder is critic_encoder) == share
    actor_opt = ids(p for g in policy.actor.optimizer.param_groups for p in g["params"])
    critic_opt = ids(p for g in policy.critic.optimizer.param_groups for p in g["params"])
    assert actor_opt.isdisjoint(critic_opt)
    assert ids(critic_encoder.parameters()) <= critic_opt and ids(policy.critic.q_networks.parameters()) <= critic_opt
    assert ids(policy.actor.trunk.parameters()) <= actor_opt
    assert (ids(actor_encoder.parameters()) <= actor_opt) == (not share)

    obs = th.randint(0, 256, (8, 3, 16, 16), dtype=th.uint8)
    actions, log_prob = policy.actor.action_log_prob(obs)
    (log_prob.mean() - policy.critic(obs, actions)[0].mean()).backward(inputs=list(policy.actor_parameters()))
    assert all(p.grad is not None for p in policy.actor.trunk.parameters())
    if share:  # the actor reads the shared encoder's features detached: no gradient reaches it
        assert all(p.grad is None for p in critic_encoder.parameters())
    else:  # the actor loss trains the actor's own encoder, and only that one
        assert all(p.grad is not None for p in actor_encoder.parameters())
        assert all(p.grad is None for p in critic_encoder.parameters())

    policy.zero_grad(set_to_none=True)
    policy.critic(obs, actions.detach())[0].sum().backward()
    assert all(p.grad is not None for p in critic_encoder.parameters())
    if not share:
        assert all(p.grad is None for p in actor_encoder.parameters())


@pytest.mark.parametrize("share", [True, False])
def test_share_features_extractor_in_training(share):
    model = VSimbaSAC("MlpPolicy", RandomVectorEnv(), policy_kwargs=dict(share_features_extractor=share), **TINY)
    actor_encoder, critic_encoder = model.actor.features_extractor, model.critic.features_extractor
    # running observation statistics are the data's: one normaliser for both encoders
    assert actor_encoder.normalizer is critic_encoder.normalizer
    model.learn(24)
    assert critic_encoder.normalizer.obs_count > 20
    # with images, both encoders train: the critic's by the critic loss, the actor's own by the actor loss
    image = VSimbaSAC(
        "CnnPolicy", RandomImageEnv(shape=(3, 16, 16)), policy_kwargs=dict(share_features_extractor=share), **TINY
    )
    image.learn(20)
    encoders = (image.actor.features_extractor, image.critic.features_extractor)
    before = [[p.detach().clone() for p in encoder.parameters()] for encoder in encoders]
    image.train(gradient_steps=1, batch_size=8)
    for encoder, old in zip(encoders, before, strict=True):
        assert any(not th.equal(p, q) for p, q in zip(encoder.parameters(), old, strict=True))
    assert (encoders[0] is encoders[1]) == share


def test_gsde():
    env = RandomVectorEnv()
    model = VSimbaSAC("MlpPolicy", env, use_sde=True, sde_sample_freq=4, use_sde_at_warmup=True, **TINY)
    actor = model.actor
    assert isinstance(actor.log_std, nn.Parameter) and actor.log_std.shape == (128, 2)
    th.testing.assert_close(actor.get_std(), th.full((128, 2), float(np.exp(-3.0))))
    model.learn(40)
    obs = th.as_tensor(np.stack([env.observation_space.sample() for _ in range(5)]))
    actor.reset_noise(batch_size=1)
    with th.no_grad():
        first, second = actor(obs), actor(obs)
        # gSDE: the noise is a function of the state until the exploration matrix is resampled
        th.testing.assert_close(first, second)
        actor.reset_noise(batch_size=1)
        assert not th.allclose(actor(obs), first)
        latent = actor.trunk(actor._features(obs))
        th.testing.assert_close(actor(obs, deterministic=True), th.tanh(actor.mu(latent)))
        actions, log_prob = actor.action_log_prob(obs)
        reference = actor.action_dist.proba_distribution(actor.mu(latent), actor.log_std, latent)
        th.testing.assert_close(log_prob, reference.log_prob(actions), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("keyword", [dict(log_std_init=-2.0), dict(use_expln=True), dict(clip_mean=1.0)])
def test_gsde_only_keywords_need_use_sde(keyword):
    with pytest.raises(ValueError, match=r"only configures gSDE.*use_sde=True"):
        make_policy(**keyword)
    make_policy(use_sde=True, **keyword)


def test_gsde_is_refused_where_the_actor_has_none():
    with pytest.raises(ValueError, match="DrQv2Policy's actor does not support gSDE"):
        make_policy(DrQv2Policy, shape=(3, 16, 16), use_sde=True)


def _fill(buffer: ReplayBuffer, n: int, seed: int = 0) -> None:
    """SB3's collection loop on 2 envs: after a done the next step starts from a new (reset) observation."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(2, 3)).astype(np.float32)
    for t in range(n):
        next_obs = rng.normal(size=(2, 3)).astype(np.float32)
        dones = np.array([t % 7 == 6, t % 5 == 4])
        buffer.add(obs, next_obs, rng.uniform(-1, 1, (2, 2)), rng.normal(size=2), dones, [{}, {}])
        obs = np.where(dones[:, None], rng.normal(size=(2, 3)).astype(np.float32), next_obs)


@pytest.mark.parametrize("n_added", [13, 45])
def test_memory_efficient_n_step_buffer_matches_sb3(n_added):
    space, action_space = spaces.Box(-5, 5, (3,), np.float32), spaces.Box(-1, 1, (2,), np.float32)
    kwargs = dict(n_envs=2, handle_timeout_termination=False, n_steps=3, gamma=0.9)
    ours = MemoryEfficientNStepReplayBuffer(40, space, action_space, optimize_memory_usage=True, **kwargs)
    reference = NStepReplayBuffer(40, space, action_space, **kwargs)
    _fill(ours, n_added)
    _fill(reference, n_added)
    assert not hasattr(ours, "next_observations") and ours.full == reference.full
    # every row SB3's memory-optimised sampling may draw (not the oldest when full: its observation is overwritten)
    rows = np.arange(ours.buffer_size if ours.full else ours.pos)
    if ours.full:
        rows = rows[rows != ours.pos]
    np.random.seed(0)
    got = ours._get_samples(rows)
    np.random.seed(0)
    expected = reference._get_samples(rows)
    for field in ("observations", "actions", "dones", "rewards", "discounts"):
        th.testing.assert_close(getattr(got, field), getattr(expected, field), msg=field)
    # Next observations agree wherever the target uses them; after a termination (done, multiplied by 0 in the
    # target) the row holds the reset observation, as in SB3's memory-optimised ReplayBuffer.
    live = got.dones[:, 0] == 0
    assert 0 < live.sum() < len(live)
    th.testing.assert_close(got.next_observations[live], expected.next_observations[live])


def test_optimize_memory_usage_with_n_step_returns():
    venv = make_vec_env(RandomVectorEnv, n_envs=2, seed=0)
    model = VSimbaSAC(
        "MlpPolicy",
        venv,
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
        **TINY,
    )
    buffer = model.replay_buffer
    assert isinstance(buffer, MemoryEfficientNStepReplayBuffer) and buffer.n_steps == 3 and buffer.gamma == 0.99
    assert buffer.optimize_memory_usage and not hasattr(buffer, "next_observations")
    model.learn(40)
    assert model._n_updates > 0


def test_optimize_memory_usage_with_frame_stacks_uses_the_frame_store():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    from sb3_vsimba.buffers import FrameStackReplayBuffer

    venv = VecFrameStack(DummyVecEnv([lambda: RandomImageEnv(shape=(1, 16, 16))]), 3, channels_order="first")
    model = VSimbaSAC("CnnPolicy", venv, optimize_memory_usage=True, **TINY)
    assert isinstance(model.replay_buffer, FrameStackReplayBuffer) and not model.optimize_memory_usage


@pytest.mark.parametrize("n_critics", [1, 3])
def test_n_critics_and_optimizer_class(n_critics):
    policy = make_policy(n_critics=n_critics, optimizer_class=th.optim.Adam, optimizer_kwargs=dict(eps=1e-5))
    assert len(policy.critic.q_networks.heads) == n_critics
    assert len(policy.critic(th.zeros(4, 3), th.zeros(4, 2))) == n_critics
    for optimizer in (policy.actor.optimizer, policy.critic.optimizer):
        assert type(optimizer) is th.optim.Adam and optimizer.defaults["eps"] == 1e-5
