"""Tests of sb3_vsimba.diagnostics against brute force: explicit loops, explicit Hessians, known spectra."""

import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call

from sb3_vsimba.diagnostics import (
    ActivationRecorder,
    collect_activations,
    dormant_ratio,
    effective_feature_norm,
    effective_grad_norm,
    effective_norm,
    effective_param_norm,
    feature_diversity,
    sharpness,
    unit_scores,
)

# ---------------------------------------------------------------------------------------------------
# Brute-force references, written as loops over the formulas of the paper's appendix A.


def brute_dormant_ratio(layers: list[torch.Tensor], tau: float) -> float:
    dormant = total = 0
    for layer in layers:
        batch, units = layer.shape[0], layer.shape[1]
        per_unit = layer.reshape(batch, units, -1)  # a unit is a channel: average over batch and space
        means = []
        for i in range(units):
            values = [abs(float(v)) for v in per_unit[:, i, :].reshape(-1)]
            means.append(sum(values) / len(values))
        layer_mean = sum(means) / units
        dormant += sum(m / layer_mean <= tau for m in means)
        total += units
    return dormant / total


def brute_feature_diversity(features: torch.Tensor) -> float:
    batch = features.shape[0]
    total = 0.0
    for i in range(batch):
        for j in range(batch):
            cos = F.cosine_similarity(features[i : i + 1], features[j : j + 1]).item()
            total += (1.0 - cos) / 2.0
    return total / batch**2


def l2(t: torch.Tensor) -> float:
    return math.sqrt(sum(float(v) ** 2 for v in t.detach().reshape(-1)))


def flat_hessian(model: nn.Module, loss_of_output) -> torch.Tensor:
    """The Hessian of ``loss_of_output(model(...))`` w.r.t. all parameters flattened into one vector."""
    names = [name for name, _ in model.named_parameters()]
    params = list(model.parameters())
    sizes = [p.numel() for p in params]

    def loss_of_flat(flat: torch.Tensor) -> torch.Tensor:
        chunks = {n: c.view_as(p) for n, c, p in zip(names, flat.split(sizes), params, strict=True)}
        return loss_of_output(lambda x: functional_call(model, chunks, (x,)))

    flat = torch.cat([p.detach().reshape(-1) for p in params])
    return torch.autograd.functional.hessian(loss_of_flat, flat)


def quadratic(
    eigenvalues: list[float], seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[nn.Parameter, torch.Tensor]:
    """A parameter ``x`` and ``A = Q diag(eigenvalues) Q^T`` (random orthogonal ``Q``): L = x^T A x / 2."""
    gen = torch.Generator().manual_seed(seed)
    n = len(eigenvalues)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=torch.float64))
    matrix = q @ torch.diag(torch.tensor(eigenvalues, dtype=torch.float64)) @ q.T
    x = nn.Parameter(torch.randn(n, generator=gen, dtype=torch.float64))
    return nn.Parameter(x.detach().to(dtype)), matrix.to(dtype)


def mlp_problem(seed: int = 0) -> tuple[nn.Module, torch.Tensor, torch.Tensor]:
    """A tiny V-Simba-style MLP (Linear, LayerNorm, ReLU residual block) and a regression batch."""
    torch.manual_seed(seed)

    class Block(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inp = nn.Linear(3, 4)
            self.norm = nn.LayerNorm(4)
            self.up = nn.Linear(4, 8)
            self.act = nn.ReLU()
            self.down = nn.Linear(8, 4)
            self.out = nn.Linear(4, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            h = self.inp(x)
            h = h + self.down(self.act(self.up(self.norm(h))))
            return self.out(h)

    model = Block().double()
    x = torch.randn(16, 3, dtype=torch.float64)
    y = torch.randn(16, 1, dtype=torch.float64)
    return model, x, y


def conv_problem(seed: int = 0) -> tuple[nn.Module, torch.Tensor, torch.Tensor]:
    """A tiny V-Simba-style conv net: Conv, channel LayerNorm, MaxPool, ReLU, Linear."""
    torch.manual_seed(seed)

    class ChannelNorm(nn.Module):
        def __init__(self, channels: int) -> None:
            super().__init__()
            self.norm = nn.LayerNorm(channels)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

    model = nn.Sequential(
        nn.Conv2d(2, 3, 3, padding=1),
        ChannelNorm(3),
        nn.MaxPool2d(2, 2),
        nn.ReLU(),
        nn.Flatten(),
        nn.Linear(3 * 2 * 2, 1),
    ).double()
    x = torch.randn(6, 2, 4, 4, dtype=torch.float64)
    y = torch.randn(6, 1, dtype=torch.float64)
    return model, x, y


# ---------------------------------------------------------------------------------------------------
# Dormant ratio


def test_dormant_ratio_hand_made_layers():
    # layer 1 unit means |h| = [3, 0, 1, 0], layer mean 1: scores [3, 0, 1, 0], two dormant units
    layer1 = torch.tensor([[3.0, 0.0, 1.0, 0.0], [-3.0, 0.0, -1.0, 0.0], [3.0, 0.0, 1.0, 0.0]])
    layer2 = torch.tensor([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # no dormant unit
    assert unit_scores(layer1).tolist() == [3.0, 0.0, 1.0, 0.0]
    assert dormant_ratio([layer1, layer2]) == pytest.approx(2 / 6, abs=1e-15)
    assert dormant_ratio({"a": layer1, "b": layer2}) == dormant_ratio([layer1, layer2])
    assert dormant_ratio(layer2) == 0.0


def test_dormant_ratio_threshold_is_inclusive():
    # nine units with mean |h| 11, one with 1: layer mean 10, the small unit's score is exactly 0.1
    layer = torch.tensor([[11.0] * 9 + [1.0]] * 4)
    assert unit_scores(layer)[-1].item() == 0.1
    assert dormant_ratio(layer, tau=0.1) == 0.1
    assert dormant_ratio(layer, tau=0.0999) == 0.0
    assert dormant_ratio(layer, tau=0.0) == 0.0  # tau = 0 counts only units that are exactly zero


def test_dormant_ratio_conv_unit_is_a_channel():
    # channel 1 is zero except one strong pixel: a per-pixel reading would call most pixels dormant
    maps = torch.ones(2, 3, 2, 2)
    maps[:, 1] = 0.0
    maps[0, 1, 0, 0] = 0.8  # channel 1 mean = 0.1, layer mean = 2.1 / 3, score 1 / 7 > 0.1
    assert unit_scores(maps).shape == (3,)
    assert unit_scores(maps)[1].item() == pytest.approx(0.1 / 0.7)
    assert dormant_ratio(maps) == 0.0
    maps[0, 1, 0, 0] = 0.4  # channel 1 mean = 0.05, layer mean = 2.05 / 3, score 0.073
    assert dormant_ratio(maps) == pytest.approx(1 / 3)


def test_dormant_ratio_channel_last_maps():
    gen = torch.Generator().manual_seed(2)
    maps = torch.relu(torch.randn(4, 5, 3, 3, generator=gen) + torch.linspace(-4.0, 1.0, 5).view(1, 5, 1, 1))
    channel_last = maps.permute(0, 2, 3, 1)  # (B, H, W, C), as a pointwise nn.Linear sees the map
    torch.testing.assert_close(unit_scores(channel_last, unit_dim=-1), unit_scores(maps))
    torch.testing.assert_close(unit_scores(channel_last, unit_dim=3), unit_scores(maps))
    assert dormant_ratio([channel_last], unit_dim=-1) == dormant_ratio([maps]) > 0.0
    assert dormant_ratio([channel_last], unit_dim=-1) == pytest.approx(brute_dormant_ratio([maps], 0.1))
    for bad in (0, 4, -5):
        with pytest.raises(ValueError, match="unit_dim"):
            unit_scores(maps, unit_dim=bad)


def test_dormant_ratio_matches_brute_force_on_mixed_layers():
    gen = torch.Generator().manual_seed(1)
    dense = torch.relu(torch.randn(32, 20, generator=gen) * torch.linspace(0.0, 2.0, 20))
    conv = torch.relu(torch.randn(8, 6, 5, 5, generator=gen) + torch.linspace(-3.0, 1.0, 6).view(1, 6, 1, 1))
    layers = [dense, conv, torch.tanh(torch.randn(4, 7, generator=gen))]
    for tau in (0.0, 0.1, 0.3, 0.8):
        assert dormant_ratio(layers, tau) == pytest.approx(brute_dormant_ratio(layers, tau), abs=1e-12)
    assert 0.0 < dormant_ratio(layers, 0.1) < 1.0


def test_dormant_ratio_dead_layer_and_diverged_network():
    assert dormant_ratio([torch.zeros(4, 5), torch.ones(4, 5)]) == 0.5
    assert math.isnan(dormant_ratio(torch.tensor([[1.0, float("nan")]])))


@pytest.mark.parametrize(
    ("activations", "tau", "match"),
    [
        ([], 0.1, "no activations"),
        (torch.ones(5), 0.1, "batch"),
        (torch.ones(0, 3), 0.1, "batch"),
        (torch.ones(2, 3), -0.1, "tau"),
        (torch.ones(2, 3), float("nan"), "tau"),
    ],
)
def test_dormant_ratio_rejects_bad_input(activations, tau, match):
    with pytest.raises(ValueError, match=match):
        dormant_ratio(activations, tau)


# ---------------------------------------------------------------------------------------------------
# Activation collection


def test_collect_activations_records_each_nonlinearity_output():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 5), nn.ReLU(), nn.Linear(5, 4), nn.Tanh(), nn.Linear(4, 1))
    x = torch.randn(7, 3)
    acts = collect_activations(net, lambda: net(x))
    assert list(acts) == ["1", "3"]
    hidden = torch.relu(net[0](x))
    torch.testing.assert_close(acts["1"], hidden)
    torch.testing.assert_close(acts["3"], torch.tanh(net[2](hidden)))
    assert not any(a.requires_grad for a in acts.values())
    assert all(not m._forward_hooks for m in net.modules())  # hooks removed
    assert all(p.grad is None for p in net.parameters())


def test_collect_activations_exclude_layer_types_and_reuse():
    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = nn.Sequential(nn.Conv2d(1, 2, 3), nn.ReLU())
            self.fc1 = nn.Linear(8, 6)
            self.fc2 = nn.Linear(6, 6)
            self.act = nn.ReLU()  # one instance used at two depths

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.act(self.fc2(self.act(self.fc1(self.encoder(x).flatten(1)))))

    torch.manual_seed(0)
    net = Net()
    x = torch.randn(3, 1, 4, 4)
    everything = collect_activations(net, lambda: net(x))
    assert list(everything) == ["encoder.1", "act", "act:1"]
    assert everything["encoder.1"].shape == (3, 2, 2, 2)
    assert everything["act"].shape == everything["act:1"].shape == (3, 6)
    head = collect_activations(net, lambda: net(x), exclude=[net.encoder])
    assert list(head) == ["act", "act:1"]
    torch.testing.assert_close(head["act:1"], net(x).detach())
    linears = collect_activations(net, lambda: net(x), layer_types=(nn.Linear,))
    assert list(linears) == ["fc1", "fc2"]


def test_activation_recorder_copies_outputs_of_in_place_modules():
    class InPlace(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.act = nn.ReLU(inplace=True)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            h = self.act(x.clone())
            h += 100.0  # alters the ReLU output in place after the hook ran
            return h

    net = InPlace()
    x = torch.tensor([[-1.0, 2.0]])
    with torch.no_grad(), ActivationRecorder(net) as recorder:
        net(x)
    assert recorder.activations["act"].tolist() == [[0.0, 2.0]]


def test_collect_activations_rejects_unhookable_networks():
    class Functional(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc = nn.Linear(2, 2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return F.relu(self.fc(x))

    net = Functional()
    with pytest.raises(ValueError, match="layer_types"):
        collect_activations(net, lambda: net(torch.ones(1, 2)))
    relu_net = nn.Sequential(nn.Linear(2, 2), nn.ReLU())
    with pytest.raises(ValueError, match="ran none"):
        collect_activations(relu_net, lambda: None)
    with pytest.raises(ValueError, match="exclude"):
        collect_activations(relu_net, lambda: relu_net(torch.ones(1, 2)), exclude=[relu_net])


def test_dormant_ratio_of_a_conv_block_through_hooks():
    torch.manual_seed(0)
    block = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 4, 1), nn.ReLU())
    with torch.no_grad():
        block[0].bias[:4] = -50.0  # kills four channels of the first ReLU
    x = torch.rand(5, 3, 6, 6)
    acts = collect_activations(block, lambda: block(x))
    layers = list(acts.values())
    assert dormant_ratio(acts) == pytest.approx(brute_dormant_ratio(layers, 0.1), abs=1e-12)
    assert dormant_ratio(acts["1"]) >= 0.5


# ---------------------------------------------------------------------------------------------------
# Feature diversity


def test_feature_diversity_matches_double_sum():
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(9, 5, generator=gen) + 0.5
    features[3] = 0.0  # a zero row: cosine 0 with every row, as F.cosine_similarity
    features[5] *= 1e-4  # a small row still has its direction
    assert feature_diversity(features) == pytest.approx(brute_feature_diversity(features), abs=1e-7)
    maps = torch.randn(6, 2, 3, 3, generator=gen)
    assert feature_diversity(maps) == pytest.approx(brute_feature_diversity(maps.flatten(1)), abs=1e-7)


def test_feature_diversity_known_values():
    direction = torch.tensor([1.0, 2.0, -1.0])
    collapsed = torch.stack([direction * s for s in (0.5, 1.0, 3.0, 7.0)])
    assert feature_diversity(collapsed) == pytest.approx(0.0, abs=1e-12)
    assert feature_diversity(torch.eye(4)) == pytest.approx(3 / 8)  # (B - 1) / (2B) for orthogonal rows
    assert feature_diversity(torch.stack([direction, -direction])) == pytest.approx(0.5)


def test_feature_diversity_is_linear_in_batch_size():
    # a B x B similarity matrix of this batch would need 80 GB
    features = torch.zeros(100_000, 2)
    features[0::2, 0] = 1.0
    features[1::2, 1] = 2.0  # half the pairs parallel, half orthogonal
    assert feature_diversity(features) == pytest.approx(0.25)


def test_feature_diversity_rejects_bad_shapes():
    with pytest.raises(ValueError, match="batch"):
        feature_diversity(torch.ones(5))
    with pytest.raises(ValueError, match="batch"):
        feature_diversity(torch.ones(0, 3))


# ---------------------------------------------------------------------------------------------------
# Effective norms


def test_effective_norm_matches_formula():
    gen = torch.Generator().manual_seed(0)
    tensors = [torch.randn(3, 4, generator=gen), torch.randn(5, generator=gen) * 3, torch.randn(2, 2, 3, 3)]
    numels = [12, 5, 36]
    norms = [l2(t) for t in tensors]
    expected_p1 = sum(n / 53 * v for n, v in zip(numels, norms, strict=True))
    expected_p2 = math.sqrt(sum(n / 53 * v**2 for n, v in zip(numels, norms, strict=True)))
    assert effective_norm(tensors) == pytest.approx(expected_p1, rel=1e-6)
    assert effective_norm(tensors, p=2) == pytest.approx(expected_p2, rel=1e-6)
    assert effective_norm([tensors[0]]) == pytest.approx(norms[0], rel=1e-6)


def test_effective_param_norm_of_a_linear_layer():
    layer = nn.Linear(3, 2)
    expected = (6 * l2(layer.weight) + 2 * l2(layer.bias)) / 8
    assert effective_param_norm(layer) == pytest.approx(expected, rel=1e-6)
    assert effective_param_norm(layer.parameters()) == effective_param_norm(layer)


def test_effective_grad_norm_uses_parameters_with_gradients():
    torch.manual_seed(0)
    model = nn.ModuleDict({"used": nn.Linear(4, 3), "unused": nn.Linear(4, 3)})
    with pytest.raises(ValueError, match="backward"):
        effective_grad_norm(model)
    model["used"](torch.randn(8, 4)).square().mean().backward()
    used = model["used"]
    expected = (12 * l2(used.weight.grad) + 3 * l2(used.bias.grad)) / 15
    assert effective_grad_norm(model) == pytest.approx(expected, rel=1e-6)


def test_effective_feature_norm_is_a_weighted_mean_of_sample_norms():
    gen = torch.Generator().manual_seed(0)
    flat = torch.randn(5, 4, generator=gen)
    maps = torch.randn(3, 2, 3, 3, generator=gen)
    flat_norm = sum(l2(row) for row in flat) / 5
    maps_norm = sum(l2(sample) for sample in maps) / 3
    assert effective_feature_norm(flat) == pytest.approx(flat_norm, rel=1e-6)
    expected = (4 * flat_norm + 18 * maps_norm) / 22  # weights: per-sample sizes 4 and 18
    assert effective_feature_norm([flat, maps]) == pytest.approx(expected, rel=1e-6)


def test_effective_norms_reject_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        effective_norm([])
    with pytest.raises(ValueError, match="empty"):
        effective_norm([torch.ones(0)])
    with pytest.raises(ValueError, match="p must"):
        effective_norm([torch.ones(2)], p=0)
    with pytest.raises(ValueError, match="batch"):
        effective_feature_norm(torch.ones(3))
    with pytest.raises(ValueError, match="no feature"):
        effective_feature_norm([])


# ---------------------------------------------------------------------------------------------------
# Sharpness


@pytest.mark.parametrize("method", ["lanczos", "power"])
@pytest.mark.parametrize(
    ("eigenvalues", "top"),
    [
        ([10.0, 4.0, 2.0, 1.0, 0.5, 0.1, 0.0, -1.0, -2.0, -3.0], 10.0),
        # the largest-magnitude eigenvalue is negative: sharpness reports the largest algebraic one
        ([-8.0, 3.0, 1.0, 0.5, 0.2, 0.0, -0.5, -1.0, -2.0, -4.0], 3.0),
        ([-1.0, -2.0, -3.0, -5.0, -6.0, -8.0], -1.0),  # negative definite
    ],
)
def test_sharpness_on_a_quadratic_with_known_spectrum(method, eigenvalues, top):
    x, matrix = quadratic(eigenvalues)
    estimate = sharpness(lambda: 0.5 * x @ matrix @ x, [x], max_iter=100, tol=1e-6, method=method)
    assert estimate == pytest.approx(top, rel=1e-2)
    if method == "lanczos":
        assert estimate == pytest.approx(top, rel=1e-6)


@pytest.mark.parametrize("problem", [mlp_problem, conv_problem])
@pytest.mark.parametrize("method", ["lanczos", "power"])
def test_sharpness_matches_explicit_hessian(problem, method):
    model, x, y = problem()
    hessian = flat_hessian(model, lambda forward: F.mse_loss(forward(x), y))
    top = torch.linalg.eigvalsh(hessian)[-1].item()
    estimate = sharpness(
        lambda: F.mse_loss(model(x), y),
        model.parameters(),
        max_iter=20 if method == "lanczos" else 300,
        tol=1e-3 if method == "lanczos" else 1e-7,
        method=method,
    )
    assert estimate == pytest.approx(top, rel=1e-2)


@pytest.mark.parametrize("problem", [mlp_problem, conv_problem])
def test_double_backward_through_layernorm_relu_maxpool_matches_finite_differences(problem):
    """The explicit Hessian above relies on double backward; check it against gradient differences."""
    model, x, y = problem()
    hessian = flat_hessian(model, lambda forward: F.mse_loss(forward(x), y))
    params = list(model.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    sizes = [p.numel() for p in params]

    def gradient(at: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            for p, chunk in zip(params, at.split(sizes), strict=True):
                p.copy_(chunk.view_as(p))
        grads = torch.autograd.grad(F.mse_loss(model(x), y), params)
        return torch.cat([g.reshape(-1) for g in grads])

    step = 1e-6
    columns = []
    for j in range(flat.numel()):
        offset = torch.zeros_like(flat)
        offset[j] = step
        columns.append((gradient(flat + offset) - gradient(flat - offset)) / (2 * step))
    gradient(flat)
    torch.testing.assert_close(torch.stack(columns, dim=1), hessian, atol=1e-5, rtol=1e-4)


def test_sharpness_has_no_side_effects():
    model, x, y = mlp_problem()
    before = [p.detach().clone() for p in model.parameters()]
    model.out.weight.grad = torch.full_like(model.out.weight, 7.0)
    rng = torch.get_rng_state()
    sharpness(lambda: F.mse_loss(model(x), y), model.parameters())
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    assert torch.equal(model.out.weight.grad, torch.full_like(model.out.weight, 7.0))
    assert all(p.grad is None for name, p in model.named_parameters() if name != "out.weight")


def test_sharpness_is_reproducible_with_its_generator():
    model, x, y = mlp_problem()

    def loss() -> torch.Tensor:
        return F.mse_loss(model(x), y)

    # few iterations: the estimate still depends on the start vector
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        default = sharpness(loss, model.parameters(), max_iter=3)
        assert sharpness(loss, model.parameters(), max_iter=3) == default
        seeded = sharpness(loss, model.parameters(), max_iter=3, generator=torch.Generator().manual_seed(0))
        other = sharpness(loss, model.parameters(), max_iter=3, generator=torch.Generator().manual_seed(5))
    assert seeded == default
    assert other != default


def test_sharpness_of_parameters_without_curvature():
    w = nn.Parameter(torch.tensor([1.0, 2.0], dtype=torch.float64))
    unused = nn.Parameter(torch.ones(3, dtype=torch.float64))
    scale = torch.tensor([3.0, 1.0], dtype=torch.float64)
    assert sharpness(lambda: (w * scale).sum(), [w, unused]) == 0.0  # linear: no curvature
    # curvature only in w (Hessian diag(6, 2)): the unused parameter's Hessian rows are zero
    estimate = sharpness(lambda: (w.square() * scale).sum(), [w, unused])
    assert estimate == pytest.approx(6.0, rel=1e-9)


def test_sharpness_lanczos_stays_accurate_in_float32():
    # without reorthogonalisation, float32 Lanczos loses orthogonality here and never meets the tolerance
    rest = torch.rand(298, generator=torch.Generator().manual_seed(0)).tolist()
    x, matrix = quadratic([100.0, 99.0, *rest], dtype=torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        estimate = sharpness(lambda: 0.5 * x @ matrix @ x, [x], max_iter=30, tol=1e-9)
    assert estimate == pytest.approx(100.0, rel=1e-6)


def test_sharpness_warns_when_the_cap_is_reached():
    x, matrix = quadratic([10.0, 9.5, 9.0, 8.5, 8.0, 1.0, 0.5, 0.0, -0.5, -1.0, -2.0, -3.0])
    with pytest.warns(RuntimeWarning, match="max_iter=2"):
        sharpness(lambda: 0.5 * x @ matrix @ x, [x], max_iter=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        exact = sharpness(lambda: 0.5 * x @ matrix @ x, [x], max_iter=12)  # full Krylov space
    assert exact == pytest.approx(10.0, rel=1e-9)


def test_sharpness_rejects_bad_input():
    w = nn.Parameter(torch.ones(2))

    def loss() -> torch.Tensor:
        return w.square().sum()

    with pytest.raises(ValueError, match="method"):
        sharpness(loss, [w], method="arnoldi")
    with pytest.raises(ValueError, match="max_iter"):
        sharpness(loss, [w], max_iter=0)
    with pytest.raises(ValueError, match="tol"):
        sharpness(loss, [w], tol=0.0)
    with pytest.raises(ValueError, match="empty"):
        sharpness(loss, [])
    with pytest.raises(ValueError, match="scalar"):
        sharpness(lambda: w.square(), [w])
    with pytest.raises(ValueError, match="require grad"):
        sharpness(loss, [w, torch.ones(2)])
    with pytest.raises(ValueError, match="dtype"):
        sharpness(loss, [w, nn.Parameter(torch.ones(2, dtype=torch.float64))])

    def detached() -> torch.Tensor:
        with torch.no_grad():
            return loss()

    with pytest.raises(ValueError, match="does not depend"):
        sharpness(detached, [w])
