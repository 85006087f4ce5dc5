import copy
import inspect
import math

import numpy as np
import pytest
import torch as th
from helpers import DictImageEnv, RandomImageEnv
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from test_distributional import brute_force_projection
from torch.nn import functional as F

from sb3_vsimba import CnnPolicy, VSimbaSAC
from sb3_vsimba.torch_layers import shift_and_l2_normalize


def small_model(env=None, **kwargs):
    kwargs = {"buffer_size": 500, "learning_starts": 100, "batch_size": 8, "seed": 0, **kwargs}
    return VSimbaSAC("CnnPolicy", env or RandomImageEnv(), **kwargs)


def test_paper_defaults():
    defaults = {k: p.default for k, p in inspect.signature(VSimbaSAC.__init__).parameters.items()}
    assert defaults["learning_rate"] == 1e-4 and defaults["batch_size"] == 256
    assert defaults["buffer_size"] == 1_000_000 and defaults["tau"] == 5e-3
    assert defaults["n_steps"] == 3 and defaults["learning_starts"] == 5_000
    assert defaults["train_freq"] == 1 and defaults["gradient_steps"] == -1
    model = small_model(RandomImageEnv(action_dim=6))
    assert model.target_entropy == -3.0
    assert math.isclose(model.log_ent_coef.item(), math.log(0.01), rel_tol=1e-6)
    assert isinstance(model.ent_coef_optimizer, th.optim.AdamW)
    assert model.ent_coef_optimizer.defaults["weight_decay"] == 1e-2
    assert isinstance(model.replay_buffer, NStepReplayBuffer) and model.replay_buffer.n_steps == 3
    assert model.policy.critic.q_networks.support.shape == (101,)
    assert len(model.policy.critic.q_networks.heads) == 1


def fixed_batch(model, batch_size=8, seed=0):
    gen = th.Generator().manual_seed(seed)
    shape = model.observation_space.shape
    a_dim = model.action_space.shape[0]
    return ReplayBufferSamples(
        observations=th.randint(0, 256, (batch_size, *shape), dtype=th.uint8, generator=gen),
        actions=th.rand(batch_size, a_dim, generator=gen) * 2 - 1,
        next_observations=th.randint(0, 256, (batch_size, *shape), dtype=th.uint8, generator=gen),
        dones=(th.rand(batch_size, 1, generator=gen) < 0.3).float(),
        rewards=th.randn(batch_size, 1, generator=gen) * 2,
        discounts=0.99 ** th.randint(1, 4, (batch_size, 1), generator=gen).float(),
    )


def head_outputs(head, feats, actions):
    emb = head.action_embed(shift_and_l2_normalize(actions))
    return head.out(head.trunk(th.cat([feats, emb], 1)))


def reference_update(policy, log_alpha, batch, target_entropy, tau, lr):
    """One V-Simba update written out plainly (docs/recipe.md, Who trains what and Losses)."""
    enc, actor, qnets, target = policy.encoder, policy.actor, policy.critic.q_networks, policy.critic_target
    support = qnets.support
    hp = dict(lr=lr, weight_decay=1e-2, betas=(0.9, 0.999), eps=1e-8)
    actor_opt = th.optim.AdamW(policy.actor_parameters(), **hp)
    critic_opt = th.optim.AdamW([*enc.parameters(), *qnets.parameters()], **hp)
    alpha_opt = th.optim.AdamW([log_alpha], **hp)

    def q_of(outputs):
        return (F.softmax(outputs, -1) * support).sum(-1) if qnets.categorical else outputs.squeeze(-1)

    def sample(feats):
        mean, log_std = actor.dist_params(feats)
        u = th.distributions.Normal(mean, log_std.exp()).rsample()
        a = th.tanh(u)
        logp = th.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1) - th.log(1 - a**2 + 1e-6).sum(-1)
        return a, logp

    feats = enc(batch.observations.float() / 255)
    with th.no_grad():
        next_feats = enc(batch.next_observations.float() / 255)
    alpha = log_alpha.detach().exp()
    a_pi, logp = sample(feats.detach())
    q_pi = th.stack([q_of(head_outputs(h, feats.detach(), a_pi)) for h in qnets.heads]).min(0).values
    actor_opt.zero_grad()
    (alpha * logp - q_pi).mean().backward()
    actor_opt.step()
    alpha_opt.zero_grad()
    (log_alpha.exp() * (-logp.detach().mean() - target_entropy)).sum().backward()
    alpha_opt.step()
    alpha = log_alpha.detach().exp()
    with th.no_grad():
        a2, logp2 = sample(next_feats)
        outs = th.stack([head_outputs(h, next_feats, a2) for h in target.heads])
        pick = q_of(outs).argmin(0)
        if qnets.categorical:
            chosen = outs[pick, th.arange(len(pick))]
            atoms = batch.rewards + batch.discounts * (1 - batch.dones) * (support - alpha * logp2[:, None])
            target_probs = brute_force_projection(
                atoms.double(), F.softmax(chosen, -1).double(), support.double()
            ).float()
        else:
            next_q = q_of(outs).min(0).values[:, None] - alpha * logp2[:, None]
            target_q = batch.rewards + batch.discounts * (1 - batch.dones) * next_q
    critic_opt.zero_grad()
    loss = 0
    for h in qnets.heads:
        out = head_outputs(h, feats, batch.actions)
        if qnets.categorical:
            loss = loss - (target_probs * F.log_softmax(out, -1)).sum(-1).mean()
        else:
            loss = loss + ((out - target_q) ** 2).mean()
    loss.backward()
    critic_opt.step()
    with th.no_grad():
        for p, tp in zip(qnets.parameters(), target.parameters(), strict=True):
            tp.mul_(1 - tau).add_(tau * p)


@pytest.mark.parametrize("policy_kwargs", [{}, {"n_critics": 2}, {"critic_type": "mse"}])
def test_train_step_matches_reference(policy_kwargs):
    # The paper's encoder (test_fast_path.py checks each input normalisation against its definition in float64).
    model = small_model(image_pad=0, policy_kwargs=dict(policy_kwargs, input_normalization="channel"))
    model.learn(10)  # sets up the logger; no update before learning_starts
    batch = fixed_batch(model)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    ref_policy = copy.deepcopy(model.policy)
    initial = copy.deepcopy(model.policy.state_dict())
    ref_alpha = model.log_ent_coef.detach().clone().requires_grad_(True)
    alpha_before = ref_alpha.exp().item()
    th.manual_seed(123)
    model.train(gradient_steps=1, batch_size=8)
    th.manual_seed(123)
    reference_update(ref_policy, ref_alpha, batch, model.target_entropy, model.tau, 1e-4)
    got, want = model.policy.state_dict(), ref_policy.state_dict()
    assert got.keys() == want.keys()
    for key in want:
        # AdamW's first step moves each weight by about lr * sign(grad): where a gradient is ~1e-9, float
        # rounding may flip that sign, so allow a handful of such elements (a wrong update moves most of them).
        diff = (got[key] - want[key]).abs()
        assert diff.max() <= 2.1e-4 and (diff > 1e-6).float().mean() < 1e-4, key
    moved = [k for k in want if not th.equal(want[k], initial[k])]
    assert any(k.startswith("actor.trunk") for k in moved) and any("features_extractor" in k for k in moved)
    assert any(k.startswith("critic_target") for k in moved)
    th.testing.assert_close(model.log_ent_coef.detach(), ref_alpha.detach())
    assert model.log_ent_coef.item() != math.log(0.01)
    for key in ("train/actor_loss", "train/critic_loss", "train/ent_coef", "train/entropy", "train/q_mean"):
        assert key in model.logger.name_to_value
    # As SB3 logs it: the temperature the actor loss used, before this step's temperature update.
    assert model.logger.name_to_value["train/ent_coef"] == pytest.approx(alpha_before, rel=1e-6)
    assert model.log_ent_coef.exp().item() != pytest.approx(alpha_before, rel=1e-6)


def test_encoder_moves_only_through_critic():
    model = small_model(image_pad=0)
    model.learn(10)
    batch = fixed_batch(model)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    before = copy.deepcopy(model.policy.encoder.state_dict())
    model.critic.optimizer.step = lambda *a, **k: None  # freeze the critic + encoder step
    model.train(1, 8)
    after = model.policy.encoder.state_dict()
    assert all(th.equal(before[k], after[k]) for k in before)


def test_temperature_loss_gradient():
    """d/d log_alpha of alpha * (H - H_target) is alpha * (H - H_target): alpha falls when entropy is high."""
    model = small_model(image_pad=0)
    model.learn(10)
    model.replay_buffer.sample = lambda *args, **kwargs: fixed_batch(model)
    model.target_entropy = -1e6  # any entropy is above target: alpha must shrink
    model.train(1, 8)
    assert model.log_ent_coef.item() < math.log(0.01)
    model.target_entropy = 1e6
    start = model.log_ent_coef.item()
    model.train(1, 8)
    assert model.log_ent_coef.item() > start


def test_augmentation_is_applied_in_the_update():
    model = small_model(image_pad=4)
    model.learn(10)
    batch = fixed_batch(model)
    seen = []
    encoder = model.policy.encoder
    hook = encoder.register_forward_pre_hook(lambda mod, args: seen.append(args[0].clone()))
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    # The guards' look at the frames before the first update runs the encoder on un-augmented observations, outside
    # the update: done before the hook, so that it sees the update's inputs only.
    model.guards.before_train()
    seen.clear()
    model.train(1, 8)
    hook.remove()
    obs, next_obs = seen[0], seen[1]
    assert not th.equal(obs, batch.observations.float() / 255)
    assert not th.equal(next_obs, batch.next_observations.float() / 255)
    assert obs.shape == batch.observations.shape


def test_learns_with_nstep_buffer_and_dict_obs():
    model = small_model(learning_starts=20)
    model.learn(40)
    assert model._n_updates == 20
    with pytest.warns(UserWarning, match="1-step"):
        dict_model = VSimbaSAC("MultiInputPolicy", DictImageEnv(), buffer_size=100, learning_starts=10, batch_size=4)
    dict_model.learn(20)
    assert dict_model._n_updates == 10


def test_mlp_policy_updates_running_statistics():
    from stable_baselines3.common.callbacks import BaseCallback

    class Record(BaseCallback):
        def __init__(self):
            super().__init__()
            self.seen = []

        def _on_step(self):
            self.seen.append(self.locals["new_obs"].copy())
            return True

    model = VSimbaSAC("MlpPolicy", "Pendulum-v1", buffer_size=300, learning_starts=50, batch_size=8, seed=0)
    record = Record()
    model.learn(80, callback=record)
    seen = np.concatenate(record.seen)
    normalizer = model.policy.encoder.normalizer
    assert normalizer.obs_count.item() == pytest.approx(80, abs=1e-3)
    th.testing.assert_close(normalizer.obs_mean, th.as_tensor(seen.mean(0)), rtol=1e-4, atol=1e-4)
    th.testing.assert_close(normalizer.obs_var, th.as_tensor(seen.var(0)), rtol=1e-3, atol=1e-4)


def test_bad_inputs():
    from gymnasium import spaces

    class FloatImages(RandomImageEnv):
        def __init__(self):
            super().__init__()
            self.observation_space = spaces.Box(0, 1, (9, 32, 32), np.float32)

    class Discrete(RandomImageEnv):
        def __init__(self):
            super().__init__()
            self.action_space = spaces.Discrete(3)

    with pytest.raises(ValueError, match="MlpPolicy"):
        VSimbaSAC("CnnPolicy", "Pendulum-v1", buffer_size=10)
    with pytest.raises(ValueError, match="normalize_images=False"):
        VSimbaSAC("CnnPolicy", FloatImages(), buffer_size=10)
    VSimbaSAC("CnnPolicy", FloatImages(), buffer_size=10, policy_kwargs=dict(normalize_images=False))
    with pytest.raises(ValueError, match="at least 15"):
        VSimbaSAC("CnnPolicy", RandomImageEnv(shape=(9, 12, 12)), buffer_size=10)
    with pytest.raises(AssertionError, match="Box"):
        VSimbaSAC("CnnPolicy", Discrete(), buffer_size=10)
    env = RandomImageEnv()
    with pytest.raises(ValueError, match="only configures gSDE"):  # gSDE itself works: tests/test_sac_compat.py
        CnnPolicy(env.observation_space, env.action_space, lambda _: 1e-4, log_std_init=-2.0)


def test_a_vsimba_env_id_warns_that_sb3_builds_it_without_the_recipe():
    with pytest.warns(UserWarning, match=r"make_vsimba_env\('vsimba/dmc-cartpole-balance-v0'\)"):
        model = VSimbaSAC("CnnPolicy", "vsimba/dmc-cartpole-balance-v0", buffer_size=10)
    assert model.observation_space.shape == (3, 84, 84)  # what the warning is about: one frame, no stack
    model.env.close()


def test_a_discount_other_than_the_reward_scalings_warns():
    import warnings

    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_vsimba.vec_env import VecReturnScaling

    venv = VecReturnScaling(DummyVecEnv([RandomImageEnv]), gamma=0.95)
    with pytest.warns(UserWarning, match=r"gamma=0.99\) but the env's VecReturnScaling .* gamma=0.95"):
        VSimbaSAC("CnnPolicy", venv, buffer_size=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        VSimbaSAC("CnnPolicy", venv, buffer_size=10, gamma=0.95)


def test_frame_stacked_images_default_to_the_frame_dedup_buffer():
    from stable_baselines3.common.buffers import ReplayBuffer
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack

    from sb3_vsimba.buffers import FrameStackReplayBuffer

    def stacked():
        return VecFrameStack(DummyVecEnv([lambda: RandomImageEnv(shape=(3, 32, 32), episode_length=7)]), 3, "first")

    model = VSimbaSAC("CnnPolicy", stacked(), buffer_size=200, learning_starts=20, batch_size=4, seed=0)
    buffer = model.replay_buffer
    assert isinstance(buffer, FrameStackReplayBuffer)
    assert (buffer.n_stack, buffer.n_steps, buffer.gamma) == (3, 3, model.gamma)
    model.learn(40)
    assert model._n_updates == 20
    explicit = VSimbaSAC("CnnPolicy", stacked(), buffer_size=50, replay_buffer_class=ReplayBuffer)
    assert type(explicit.replay_buffer) is ReplayBuffer
    assert isinstance(small_model().replay_buffer, NStepReplayBuffer)  # no frame stacker: SB3's n-step buffer
    assert not isinstance(small_model().replay_buffer, FrameStackReplayBuffer)


def test_non_finite_parameter_stops_training_with_a_clear_message():
    model = small_model(image_pad=0)
    model.learn(10)
    model.replay_buffer.sample = lambda *args, **kwargs: fixed_batch(model)
    with th.no_grad():
        model.critic.q_networks.heads[0].out.bias[0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"update 0 .*non-finite parameters in: .*critic"):
        model.train(1, 8)


def test_non_finite_reward_is_named():
    model = small_model(image_pad=0)
    model.learn(10)
    batch = fixed_batch(model)
    batch.rewards[0] = float("nan")
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    expected = r"critic_loss, target_clip_fraction; non-finite parameters in: encoder, critic"
    with pytest.raises(FloatingPointError, match=expected):
        model.train(1, 8)


def test_critic_loss_method_matches_train():
    model = small_model(image_pad=0)
    model.learn(10)
    batch = fixed_batch(model)
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    model.log_ent_coef.requires_grad_(False)
    model.ent_coef_optimizer = None  # keep alpha fixed between the two evaluations
    model.ent_coef_tensor = th.tensor(0.01)
    th.manual_seed(5)
    model.actor.action_log_prob_from_features(th.zeros(8, model.policy.encoder.features_dim))  # as train's actor step
    loss = model.critic_loss(batch, augment=False)
    assert loss.requires_grad
    model.actor.optimizer.step = lambda *a, **k: None  # train's critic target then uses the same actor
    th.manual_seed(5)
    model.train(1, 8)
    assert model.logger.name_to_value["train/critic_loss"] == pytest.approx(loss.item(), rel=1e-5)


def test_comparison_policies_are_aliases():
    from sb3_vsimba.baselines import DrQv2Policy, ImpalaPolicy

    for name, cls in (("DrQv2Policy", DrQv2Policy), ("ImpalaPolicy", ImpalaPolicy)):
        model = VSimbaSAC(name, RandomImageEnv(), buffer_size=10)
        assert type(model.policy) is cls


def paper_cartpole_hash(steps: int = 120) -> str:
    """sha256 of every parameter (the policy's state dict, then the log-temperature) after a short run on the paper's
    pipeline (``make_vsimba_env``, the package's defaults but a small buffer and batch)."""
    import hashlib

    from sb3_vsimba import make_vsimba_env

    venv, gamma = make_vsimba_env("vsimba/dmc-cartpole-swingup-v0", seed=0)
    model = VSimbaSAC("CnnPolicy", venv, gamma=gamma, learning_starts=100, batch_size=16, buffer_size=1000, seed=0)
    model.learn(steps)
    venv.close()
    digest = hashlib.sha256()
    for tensor in model.policy.state_dict().values():
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    digest.update(model.log_ent_coef.detach().cpu().numpy().tobytes())
    return digest.hexdigest()


#: ``paper_cartpole_hash()`` at the commit before the run-time guards moved out of ``VSimbaSAC`` and the blindness
#: check left the gradient steps (da0a457), with the torch build and CPU kernels it was measured on.
PAPER_HASH = "e5569016f60b4cb31796ad2245e0a9f2464d3ccc1e0d29782b7eacad32bc3543"
PAPER_HASH_PLATFORM = ("2.13.0+cpu", "AVX512")


def test_the_paper_path_trains_bitwise_as_before_the_guards_moved(one_torch_thread):
    """The paper's pipeline computes what it computed before: ``"auto"`` still picks the port's channel LayerNorm
    there, and the blindness check (which samples the replay buffer and runs the encoder before the first update)
    leaves every random number generator and parameter as it was. The recorded hash holds for the build and CPU
    kernels it was recorded with (floating-point results differ between kernels)."""
    platform = (th.__version__, th.backends.cpu.get_cpu_capability())
    if platform != PAPER_HASH_PLATFORM:
        pytest.skip(f"the recorded hash is for torch {PAPER_HASH_PLATFORM}, this is {platform}")
    assert paper_cartpole_hash() == PAPER_HASH


def test_the_blindness_check_changes_no_training_result(one_torch_thread, monkeypatch):
    """On any platform: the same paper run with the guards' pre-update check switched off gives bitwise the same
    parameters, so the check draws no random numbers and changes nothing (the reference the recorded hash cannot
    give elsewhere)."""
    from sb3_vsimba.guards import VSimbaGuards

    with_check = paper_cartpole_hash()
    monkeypatch.setattr(VSimbaGuards, "before_train", lambda self: None)
    assert paper_cartpole_hash() == with_check
