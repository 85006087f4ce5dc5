"""The fast path of the V-Simba update computes what the plain path computes.

Fast path: uint8 pixels straight into the encoder (scale folded into the input LayerNorm's epsilon), the input
LayerNorm's affine folded into the stem convolution, batch chunks on the CPU, the actor's squashed Gaussian written
out, fused AdamW, one host synchronisation per ``train()``. Plain path: a textbook NCHW encoder fed SB3's
``float() / 255``, SB3's distribution class, the single-tensor AdamW.
"""

import copy
import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from helpers import RandomImageEnv
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch.nn import functional as F

from sb3_vsimba import VSimbaSAC
from sb3_vsimba.policies import default_optimizer_kwargs
from sb3_vsimba.torch_layers import AddOnEdges, VSimbaEncoder, padded_edges


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """These tensors are small: one intra-op thread is faster, and far faster on a shared, loaded machine."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def channel_ln(x, ln):
    """LayerNorm over the channels of an NCHW map, from its definition."""
    mean = x.mean(1, keepdim=True)
    var = x.var(1, keepdim=True, unbiased=False)
    y = (x - mean) / th.sqrt(var + ln.eps)
    return y if ln.weight is None else y * ln.weight.view(1, -1, 1, 1) + ln.bias.view(1, -1, 1, 1)


def frame_ln(x, gn):
    """LayerNorm over each sample's whole (C, H, W) map with a per-channel affine, from its definition."""
    mean = x.mean((1, 2, 3), keepdim=True)
    var = x.var((1, 2, 3), keepdim=True, unbiased=False)
    y = (x - mean) / th.sqrt(var + gn.eps)
    return y if gn.weight is None else y * gn.weight.view(1, -1, 1, 1) + gn.bias.view(1, -1, 1, 1)


def textbook_features(enc, images):
    """The encoder of docs/recipe.md, Encoder, on ``images`` scaled to [0, 1], in NCHW with explicit 1x1
    convolutions."""
    x = images - enc.offset
    if enc.input_normalization == "channel":
        x = channel_ln(x, enc.input_norm.norm)
    elif enc.input_normalization == "shift":
        x = channel_ln(th.cat([x, th.full_like(x[:, :1], enc.input_norm.shift)], dim=1), enc.input_norm.norm)
    elif enc.input_normalization == "frame":
        x = frame_ln(x, enc.input_norm.norm)
    x = F.max_pool2d(
        channel_ln(F.conv2d(x, enc.stem.weight, enc.stem.bias, stride=2, padding=1), enc.stem_norm.norm), 2
    )
    for block in enc.blocks:
        h = channel_ln(F.conv2d(x, block.conv.weight, block.conv.bias, padding=1), block.norm)
        h = F.conv2d(h, block.pointwise1.weight[:, :, None, None], block.pointwise1.bias)
        h = F.conv2d(F.relu(h), block.pointwise2.weight[:, :, None, None], block.pointwise2.bias)
        x = channel_ln(F.max_pool2d(x + h, 2), block.out_norm.norm)
    return x.reshape(x.shape[0], -1)


class TextbookEncoder(VSimbaEncoder):
    """VSimbaEncoder's parameters with the textbook forward, fed SB3's preprocessed floats (the plain path)."""

    scales_uint8_images = False

    def forward(self, observations):
        return textbook_features(self, observations)


def perturbed_encoder(shape, **kwargs):
    enc = VSimbaEncoder(spaces.Box(0, 255, shape, np.uint8), **kwargs).double()
    with th.no_grad():
        for p in enc.parameters():  # non-trivial LayerNorm scales and biases too
            p.add_(0.1 * th.randn_like(p))
    return enc


def outputs_and_grads(enc, forward, images, grad_out):
    enc.zero_grad()
    out = forward(images)
    (out * grad_out).sum().backward()
    return out.detach(), {name: p.grad.clone() for name, p in enc.named_parameters()}


# Even and odd sizes: an odd side puts the zero padding under the stem's last output row or column too.
@pytest.mark.parametrize("shape", [(9, 32, 32), (9, 15, 15), (3, 16, 17)])
@pytest.mark.parametrize(
    "kwargs",
    [
        {"input_normalization": "channel"},
        {"input_normalization": "channel", "layer_norm_affine": False},
        {"input_normalization": False},
        {"input_normalization": "shift"},
        {"input_normalization": "frame"},
        {"input_normalization": "frame", "layer_norm_affine": False},
    ],
)
def test_encoder_matches_textbook_values_and_gradients(shape, kwargs):
    th.manual_seed(0)
    enc = perturbed_encoder(shape, **kwargs)
    pixels = th.randint(0, 256, (3, *shape), dtype=th.uint8)
    grad_out = th.randn(3, enc.features_dim, dtype=th.float64)
    want, want_grads = outputs_and_grads(enc, lambda x: textbook_features(enc, x.double() / 255), pixels, grad_out)
    for images in (pixels, pixels.double() / 255):  # uint8 (the policy's input) and SB3's scaled floats
        got, got_grads = outputs_and_grads(enc, enc, images, grad_out)
        th.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
        for name, grad in want_grads.items():
            th.testing.assert_close(got_grads[name], grad, rtol=1e-9, atol=1e-10, msg=name)


def test_cpu_chunks_give_the_whole_batch_result():
    th.manual_seed(0)
    enc = perturbed_encoder((9, 32, 32))
    pixels = th.randint(0, 256, (10, 9, 32, 32), dtype=th.uint8)
    grad_out = th.randn(10, enc.features_dim, dtype=th.float64)
    enc.cpu_chunk_bytes = 0
    whole, whole_grads = outputs_and_grads(enc, enc, pixels, grad_out)
    enc.cpu_chunk_bytes = 3 * enc._largest_map * 8  # 3 samples of float64 per chunk: 4 chunks
    assert enc._chunk_size(pixels) == 3
    chunked, chunked_grads = outputs_and_grads(enc, enc, pixels, grad_out)
    th.testing.assert_close(chunked, whole, rtol=1e-12, atol=1e-12)
    for name, grad in whole_grads.items():
        th.testing.assert_close(chunked_grads[name], grad, rtol=1e-10, atol=1e-12, msg=name)


def test_default_chunk_keeps_maps_small():
    enc = VSimbaEncoder(spaces.Box(0, 255, (9, 84, 84), np.uint8))
    batch = th.zeros(256, 9, 84, 84, dtype=th.uint8)
    chunk = enc._chunk_size(batch)
    assert 1 <= chunk < 256 and chunk * 9 * 84 * 84 * 4 <= enc.cpu_chunk_bytes  # the input map is the largest
    th.set_num_threads(2)
    try:
        assert enc._chunk_size(batch) == chunk  # any number of threads
    finally:
        th.set_num_threads(1)
    enc.cpu_chunk_bytes = 0
    assert enc._chunk_size(batch) == 256  # switched off: whole batches


@pytest.mark.parametrize(("size", "edges"), [(84, [slice(0, 1)]), (15, [slice(0, 1), slice(7, 8)])])
def test_padded_edges_are_the_rows_that_read_padding(size, edges):
    out_size = (size + 1) // 2
    assert padded_edges(size, out_size) == edges
    # Brute force: convolve a constant image; rows that read padding differ from the inside.
    out = F.conv2d(th.ones(1, 1, size, size, dtype=th.float64), th.ones(1, 1, 3, 3, dtype=th.float64), None, 2, 1)
    differs = [i for i in range(out_size) if not th.equal(out[0, 0, i, 1:-1], out[0, 0, 1, 1:-1])]
    assert differs == [s.start for s in edges]


def test_add_on_edges_gradients():
    th.manual_seed(0)
    maps = th.randn(2, 3, 5, 6, dtype=th.float64, requires_grad=True)
    edges = th.zeros(1, 3, 5, 6, dtype=th.float64)
    edges[:, :, [0, -1]] = th.randn(1, 3, 2, 6, dtype=th.float64)
    edges[:, :, 1:-1, [0]] = th.randn(1, 3, 3, 1, dtype=th.float64)
    edges.requires_grad_(True)
    rows, cols = [slice(0, 1), slice(4, 5)], [slice(0, 1)]
    th.testing.assert_close(AddOnEdges.apply(maps.clone(), edges, rows, cols), maps + edges)
    assert th.autograd.gradcheck(lambda m, e: AddOnEdges.apply(m.clone(), e, rows, cols), (maps, edges))


def test_policy_hands_uint8_pixels_to_the_encoder():
    model = VSimbaSAC("CnnPolicy", RandomImageEnv(), buffer_size=10)
    seen = []
    model.policy.encoder.register_forward_pre_hook(lambda module, args: seen.append(args[0].dtype))
    pixels = th.randint(0, 256, (4, 9, 32, 32), dtype=th.uint8)
    fast = model.critic.extract_features(pixels, model.policy.encoder)
    model.actor.extract_features(pixels, model.policy.encoder)
    assert seen == [th.uint8, th.uint8]
    th.testing.assert_close(fast, model.policy.encoder(pixels.float() / 255), rtol=1e-5, atol=1e-5)


def test_actor_sampling_matches_sb3_distribution():
    model = VSimbaSAC("CnnPolicy", RandomImageEnv(action_dim=6), buffer_size=10)
    features = 3 * th.randn(64, model.policy.encoder.features_dim)
    th.manual_seed(1)
    actions, log_prob = model.actor.action_log_prob_from_features(features)
    th.manual_seed(1)
    want_actions, want_log_prob = SquashedDiagGaussianDistribution(6).log_prob_from_params(
        *model.actor.dist_params(features)
    )
    th.testing.assert_close(actions, want_actions, rtol=0, atol=0)
    # SB3 recomputes (u - mean) / std from u = mean + noise * std, which rounds when std is tiny.
    th.testing.assert_close(log_prob, want_log_prob, rtol=1e-4, atol=1e-3)


def test_fused_adamw_is_the_default_and_matches_the_loop():
    assert default_optimizer_kwargs(th.optim.AdamW)["fused"] is True
    assert "fused" not in default_optimizer_kwargs(th.optim.RAdam)  # only where the optimiser offers it
    th.manual_seed(0)
    params = [th.randn(300, 70), th.randn(70)]
    grads = [[th.randn_like(p) for p in params] for _ in range(5)]
    results = []
    for fused in (False, True):
        copies = [p.clone().requires_grad_(True) for p in params]
        opt = th.optim.AdamW(copies, lr=1e-3, weight_decay=1e-2, eps=1e-8, fused=fused)
        for step_grads in grads:
            for p, g in zip(copies, step_grads, strict=True):
                p.grad = g.clone()
            opt.step()
        results.append(copies)
    for plain, fused in zip(*results, strict=True):
        th.testing.assert_close(fused, plain, rtol=1e-6, atol=1e-7)


def image_batch(batch_size=8, shape=(9, 32, 32), action_dim=2, seed=0):
    gen = th.Generator().manual_seed(seed)
    return ReplayBufferSamples(
        observations=th.randint(0, 256, (batch_size, *shape), dtype=th.uint8, generator=gen),
        actions=th.rand(batch_size, action_dim, generator=gen) * 2 - 1,
        next_observations=th.randint(0, 256, (batch_size, *shape), dtype=th.uint8, generator=gen),
        dones=(th.rand(batch_size, 1, generator=gen) < 0.3).float(),
        rewards=th.randn(batch_size, 1, generator=gen),
        discounts=0.99 ** th.randint(1, 4, (batch_size, 1), generator=gen).float(),
    )


def train_logs(model, batch, steps):
    model.replay_buffer.sample = lambda *args, **kwargs: batch
    th.manual_seed(7)  # the same actions and random shifts on both paths
    logs = []
    for _ in range(steps):
        model.train(gradient_steps=1, batch_size=batch.observations.shape[0])
        logs.append({k: model.logger.name_to_value[f"train/{k}"] for k in ("actor_loss", "critic_loss", "ent_coef")})
    return logs


@pytest.mark.parametrize("policy_kwargs", [{}, {"n_critics": 2}])
def test_fast_and_plain_updates_give_the_same_losses(policy_kwargs):
    fast = VSimbaSAC(
        "CnnPolicy", RandomImageEnv(), buffer_size=50, learning_starts=10, seed=0, policy_kwargs=policy_kwargs
    )
    plain_kwargs = dict(
        features_extractor_class=TextbookEncoder,
        optimizer_kwargs={k: v for k, v in default_optimizer_kwargs(th.optim.AdamW).items() if k != "fused"},
        **policy_kwargs,
    )
    plain = VSimbaSAC(
        "CnnPolicy", RandomImageEnv(), buffer_size=50, learning_starts=10, seed=0, policy_kwargs=plain_kwargs
    )
    plain.policy.load_state_dict(fast.policy.state_dict())
    plain.log_ent_coef.data.copy_(fast.log_ent_coef.data)
    fast.policy.encoder.cpu_chunk_bytes = 3 * fast.policy.encoder._largest_map * 4  # chunks of 3 samples
    for model in (fast, plain):
        model.learn(10)  # logger set up, no update yet
    batch = image_batch()
    fast_logs, plain_logs = train_logs(fast, batch, steps=3), train_logs(plain, batch, steps=3)
    for fast_step, plain_step in zip(fast_logs, plain_logs, strict=True):
        for key, value in plain_step.items():
            assert fast_step[key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
    for key, value in plain.policy.state_dict().items():
        th.testing.assert_close(fast.policy.state_dict()[key], value, rtol=1e-3, atol=5e-4, msg=key)


def test_train_synchronises_with_the_host_once(monkeypatch):
    model = VSimbaSAC("CnnPolicy", RandomImageEnv(), buffer_size=50, learning_starts=10, batch_size=8, seed=0)
    model.learn(20)
    calls = []
    for name in ("item", "tolist", "__bool__", "numpy"):
        original = getattr(th.Tensor, name)

        def counted(self, *args, _name=name, _original=original, **kwargs):
            calls.append(_name)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(th.Tensor, name, counted)
    model.train(gradient_steps=4, batch_size=8)
    assert calls == ["tolist"]


def test_compile_falls_back_to_eager_with_a_warning(monkeypatch):
    def unavailable(*args, **kwargs):
        raise RuntimeError("no compiler toolchain")

    monkeypatch.setattr(th, "compile", unavailable)
    with pytest.warns(UserWarning, match="torch.compile does not work .*no compiler toolchain.*stay eager"):
        model = VSimbaSAC("CnnPolicy", RandomImageEnv(), buffer_size=20, learning_starts=5, batch_size=4, compile=True)
    assert model.policy.encoder._compiled_call_impl is None
    model.learn(8)
    assert model._n_updates == 3


@pytest.mark.slow
def test_compiled_update_matches_eager():
    eager = VSimbaSAC("CnnPolicy", RandomImageEnv(), buffer_size=50, learning_starts=10, seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        compiled = VSimbaSAC("CnnPolicy", RandomImageEnv(), buffer_size=50, learning_starts=10, seed=0, compile=True)
    assert not [w for w in caught if "compile=True" in str(w.message)]  # a fallback would make this test vacuous
    assert compiled.policy.encoder._compiled_call_impl is not None
    compiled.policy.load_state_dict(copy.deepcopy(eager.policy.state_dict()))
    for model in (eager, compiled):
        model.learn(10)
    batch = image_batch()
    for eager_step, compiled_step in zip(train_logs(eager, batch, 2), train_logs(compiled, batch, 2), strict=True):
        for key, value in eager_step.items():
            assert compiled_step[key] == pytest.approx(value, rel=1e-4, abs=1e-5), key
