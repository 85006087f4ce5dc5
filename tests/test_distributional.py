import pytest
import torch as th
from torch.nn import functional as F

from sb3_vsimba.distributional import (
    categorical_loss,
    categorical_td_target,
    expected_value,
    make_support,
    project_distribution,
)


def brute_force_projection(atoms, probs, support):
    """Bellemare et al. (2017), Algorithm 1, one atom at a time."""
    v_min, v_max, n = float(support[0]), float(support[-1]), len(support)
    delta = (v_max - v_min) / (n - 1)
    out = th.zeros(atoms.shape[0], n, dtype=th.float64)
    for b in range(atoms.shape[0]):
        for j in range(atoms.shape[1]):
            tz = min(max(float(atoms[b, j]), v_min), v_max)
            pos = (tz - v_min) / delta
            lo, hi = int(pos // 1), int(-(-pos // 1))
            p = float(probs[b, j])
            if lo == hi:
                out[b, lo] += p
            else:
                out[b, lo] += p * (hi - pos)
                out[b, hi] += p * (pos - lo)
    return out


@pytest.mark.parametrize("scale", [0.5, 3.0, 20.0])
def test_projection_matches_brute_force(scale):
    gen = th.Generator().manual_seed(0)
    support = make_support(11, -5.0, 5.0).double()
    atoms = scale * th.randn(7, 11, generator=gen, dtype=th.float64)
    atoms[0, :4] = support[:4]  # exactly on the grid: l == u
    probs = F.softmax(th.randn(7, 11, generator=gen, dtype=th.float64), dim=1)
    projected = project_distribution(atoms, probs, support)
    th.testing.assert_close(projected, brute_force_projection(atoms, probs, support))
    th.testing.assert_close(projected.sum(1), th.ones(7, dtype=th.float64))


def test_projection_preserves_mean_inside_support():
    support = make_support().double()
    gen = th.Generator().manual_seed(1)
    atoms = 0.9 * support.unsqueeze(0) + 0.3 * th.rand(4, 1, generator=gen, dtype=th.float64)
    probs = F.softmax(th.randn(4, 101, generator=gen, dtype=th.float64), dim=1)
    projected = project_distribution(atoms, probs, support)
    th.testing.assert_close((projected * support).sum(1), (probs * atoms).sum(1))


def test_td_target_atoms_and_terminal():
    support = make_support(5, -2.0, 2.0)
    next_probs = th.eye(5)[[4, 0]]  # all mass on +2 / on -2
    rewards = th.tensor([[0.5], [1.0]])
    discounts = th.tensor([[0.25], [0.5]])
    dones = th.tensor([[0.0], [1.0]])
    bonus = th.tensor([[0.0], [100.0]])
    target = categorical_td_target(rewards, discounts, dones, next_probs, bonus, support)
    # first: 0.5 + 0.25 * 2 = 1.0 (an atom); second: terminal -> the reward 1.0 whatever the bonus
    th.testing.assert_close(target, th.tensor([[0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0]]))


def test_loss_is_cross_entropy_and_expected_value():
    gen = th.Generator().manual_seed(2)
    logits = th.randn(3, 101, generator=gen)
    target = F.softmax(th.randn(3, 101, generator=gen), dim=1)
    manual = -sum((target[b] * th.log(F.softmax(logits[b], 0))).sum() for b in range(3)) / 3
    th.testing.assert_close(categorical_loss(logits, target), manual)
    support = make_support()
    th.testing.assert_close(expected_value(logits, support), F.softmax(logits, 1) @ support)


def test_support_validation():
    with pytest.raises(ValueError, match="v_min < v_max"):
        make_support(101, 5.0, -5.0)
