import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch.nn import functional as F

from sb3_vsimba.torch_layers import (
    ResidualMLP,
    SimbaStateExtractor,
    VSimbaCombinedExtractor,
    VSimbaEncoder,
    shift_and_l2_normalize,
)


def image_space(c=9, h=84, w=84):
    return spaces.Box(0, 255, (c, h, w), np.uint8)


def channel_ln(x, ln):
    """Textbook channel LayerNorm on NCHW: normalise each pixel's channel vector."""
    mean = x.mean(1, keepdim=True)
    var = x.var(1, keepdim=True, unbiased=False)
    y = (x - mean) / th.sqrt(var + ln.eps)
    if ln.weight is not None:
        y = y * ln.weight.view(1, -1, 1, 1) + ln.bias.view(1, -1, 1, 1)
    return y


def reference_encoder(enc, images):
    """The encoder of docs/recipe.md, Encoder, written plainly in NCHW with explicit 1x1 convolutions."""
    x = images.float() / 255.0 - 0.5
    x = channel_ln(x, enc.input_norm.norm)
    x = F.max_pool2d(
        channel_ln(F.conv2d(x, enc.stem.weight, enc.stem.bias, stride=2, padding=1), enc.stem_norm.norm), 2
    )
    for block in enc.blocks:
        h = F.conv2d(x, block.conv.weight, block.conv.bias, padding=1)
        h = channel_ln(h, block.norm)
        h = F.conv2d(h, block.pointwise1.weight[:, :, None, None], block.pointwise1.bias)
        h = F.conv2d(F.relu(h), block.pointwise2.weight[:, :, None, None], block.pointwise2.bias)
        x = channel_ln(F.max_pool2d(x + h, 2), block.out_norm.norm)
    return x.reshape(x.shape[0], -1)


def test_encoder_matches_reference_and_shapes():
    th.manual_seed(0)
    enc = VSimbaEncoder(image_space(), input_normalization="channel")  # the paper's envs' (docs/recipe.md, Encoder)
    for p in enc.parameters():  # non-trivial LayerNorm affine parameters too
        p.data.add_(0.1 * th.randn_like(p))
    images = th.randint(0, 256, (4, 9, 84, 84), dtype=th.uint8)
    out = enc(images.float() / 255.0)
    assert enc.features_dim == 800 and out.shape == (4, 800)
    th.testing.assert_close(out, reference_encoder(enc, images), rtol=1e-4, atol=1e-4)


def test_encoder_parameter_count_and_init():
    enc = VSimbaEncoder(image_space())
    # input LN 18, stem 2624 + LN 64, per block conv 9248 + LN 64 + PW 4224 + 4128 + LN 64
    assert sum(p.numel() for p in enc.parameters()) == 18 + 2624 + 64 + 2 * (9248 + 64 + 4224 + 4128 + 64)
    w = enc.stem.weight.flatten(1)  # (32, 81): orthogonal rows
    th.testing.assert_close(w @ w.T, th.eye(32), atol=1e-5, rtol=0)
    assert th.all(enc.stem.bias == 0) and th.all(enc.input_norm.norm.weight == 1)


@pytest.mark.parametrize(
    ("size", "features"), [((84, 84), 800), ((64, 64), 512), ((15, 15), 32), ((100, 64), 6 * 4 * 32)]
)
def test_encoder_other_sizes(size, features):
    enc = VSimbaEncoder(image_space(3, *size))
    assert enc.features_dim == features
    assert enc(th.rand(2, 3, *size)).shape == (2, features)


def test_encoder_bad_inputs():
    with pytest.raises(ValueError, match="at least 15"):
        VSimbaEncoder(image_space(9, 14, 84))
    with pytest.raises(ValueError, match="MlpPolicy"):
        VSimbaEncoder(spaces.Box(-1, 1, (17,), np.float32))
    with pytest.raises(ValueError, match="normalize_images=False"):
        VSimbaEncoder(spaces.Box(0, 1, (9, 84, 84), np.float32))
    with pytest.raises(ValueError, match="channel-first"):
        VSimbaEncoder(spaces.Box(0, 255, (84, 84, 9), np.uint8))
    # already-normalised floats are fine when declared
    assert VSimbaEncoder(spaces.Box(0, 1, (9, 84, 84), np.float32), normalized_image=True).features_dim == 800


def test_encoder_ablations():
    no_ln = VSimbaEncoder(image_space(), use_layer_norm=False)
    assert not any(isinstance(m, (th.nn.LayerNorm,)) for m in no_ln.modules())
    no_affine = VSimbaEncoder(image_space(), layer_norm_affine=False)
    assert all(m.weight is None for m in no_affine.modules() if isinstance(m, th.nn.LayerNorm))
    no_input = VSimbaEncoder(image_space(), input_normalization=False)
    assert isinstance(no_input.input_norm, th.nn.Identity)
    th.manual_seed(0)
    x = th.rand(2, 9, 84, 84)
    res, nores = VSimbaEncoder(image_space()), VSimbaEncoder(image_space(), use_residual=False)
    nores.load_state_dict(res.state_dict())
    assert not th.allclose(res(x), nores(x))


def test_residual_mlp_structure():
    mlp = ResidualMLP(800, 128, 1)
    x = th.randn(5, 800)
    h = mlp[1](mlp[0](x))
    block = mlp[2]
    expected = mlp[3](h + block.fc2(F.relu(block.fc1(block.norm(h)))))
    th.testing.assert_close(mlp(x), expected)
    assert sum(p.numel() for p in mlp.parameters()) == 235008  # the actor trunk of docs/recipe.md, Predictor heads


def test_shift_and_l2_norm():
    x = th.tensor([[0.0, 0.0], [4.0, 0.0]])
    y = shift_and_l2_normalize(x)
    th.testing.assert_close(y, th.tensor([[0.0, 0.0, 1.0], [0.8, 0.0, 0.6]]))


def test_state_extractor_running_statistics():
    rng = np.random.default_rng(0)
    space = spaces.Box(-np.inf, np.inf, (3,), np.float32)
    ext = SimbaStateExtractor(space)
    data = rng.normal([1.0, -2.0, 5.0], [0.5, 2.0, 3.0], size=(4000, 3)).astype(np.float32)
    for chunk in np.split(data, 8):
        ext.update_statistics(th.as_tensor(chunk))
    th.testing.assert_close(ext.normalizer.obs_mean, th.as_tensor(data.mean(0)), atol=1e-4, rtol=1e-4)
    th.testing.assert_close(ext.normalizer.obs_var, th.as_tensor(data.var(0)), atol=1e-3, rtol=1e-3)
    feats = ext(th.as_tensor(data[:5]))
    assert feats.shape == (5, 4)
    th.testing.assert_close(feats.norm(dim=1), th.ones(5))


def test_combined_extractor():
    space = spaces.Dict({"pixels": image_space(9, 32, 32), "state": spaces.Box(-1, 1, (4,), np.float32)})
    ext = VSimbaCombinedExtractor(space)
    obs = {"pixels": th.rand(2, 9, 32, 32), "state": th.rand(2, 4)}
    assert ext.features_dim == ext.encoders["pixels"].features_dim + 5
    assert ext(obs).shape == (2, ext.features_dim)
