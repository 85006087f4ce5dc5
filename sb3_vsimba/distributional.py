"""The categorical (C51-style) critic's support, projection and loss (paper, section 4.3 "Predictor" and
Table 2 "Output"; docs/recipe.md, Losses). Pure functions of tensors, independent of any network."""

from __future__ import annotations

import torch as th
from torch.nn import functional as F


def make_support(
    n_atoms: int = 101, v_min: float = -5.0, v_max: float = 5.0, device: th.device | str = "cpu"
) -> th.Tensor:
    """The fixed return support ``linspace(v_min, v_max, n_atoms)`` (101 atoms on [-5, 5], paper Table 2).

    :param n_atoms: number of atoms (at least 2)
    :param v_min: lower bound
    :param v_max: upper bound
    :param device: torch device of the result
    :return: ``(n_atoms,)`` support
    """
    if n_atoms < 2 or not v_min < v_max:
        raise ValueError(f"A support needs n_atoms >= 2 and v_min < v_max, got {n_atoms}, [{v_min}, {v_max}].")
    return th.linspace(v_min, v_max, n_atoms, device=device)


def expected_value(logits: th.Tensor, support: th.Tensor) -> th.Tensor:
    """``Q = sum_i softmax(logits)_i * z_i`` over the last axis.

    :param logits: ``(..., K)`` logits
    :param support: ``(K,)`` atoms ``z``
    :return: ``(...)`` expected values
    """
    return (F.softmax(logits, dim=-1) * support).sum(-1)


def project_distribution(atoms: th.Tensor, probs: th.Tensor, support: th.Tensor) -> th.Tensor:
    """Project the distribution that puts mass ``probs[b, j]`` on ``atoms[b, j]`` onto the fixed ``support``
    (Bellemare et al. 2017, Algorithm 1; docs/recipe.md, Losses).

    Atoms are clipped to the support's bounds; each atom's mass is split between its floor and ceil
    neighbours, the lower one weighted ``u + [l == u] - b`` and the upper one ``b - l``, where ``b`` is the
    atom's fractional position on the support.

    :param atoms: ``(B, n)`` target atom locations (e.g. ``r + gamma * z``)
    :param probs: ``(B, n)`` their probabilities
    :param support: ``(K,)`` evenly spaced support
    :return: ``(B, K)`` projected probabilities
    """
    n_atoms = support.shape[0]
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (n_atoms - 1)
    b = (atoms.clamp(v_min, v_max) - v_min) / delta
    lower, upper = b.floor(), b.ceil()
    lower_weight = probs * (upper + (lower == upper).to(probs.dtype) - b)
    upper_weight = probs * (b - lower)
    projected = th.zeros(atoms.shape[0], n_atoms, dtype=probs.dtype, device=probs.device)
    projected.scatter_add_(1, lower.long().clamp_(0, n_atoms - 1), lower_weight)
    projected.scatter_add_(1, upper.long().clamp_(0, n_atoms - 1), upper_weight)
    return projected


def categorical_td_target(
    rewards: th.Tensor,
    discounts: th.Tensor,
    dones: th.Tensor,
    next_probs: th.Tensor,
    next_entropy_bonus: th.Tensor,
    support: th.Tensor,
) -> th.Tensor:
    """The projected soft categorical TD target (docs/recipe.md, Losses):
    ``z'_i = R_n + gamma_n * (1 - done) * (z_i - alpha * log pi(a'|s'))``, projected onto the support with the
    target head's probabilities.

    :param rewards: ``(B, 1)`` n-step returns ``R_n``
    :param discounts: ``(B, 1)`` ``gamma ** n_used``
    :param dones: ``(B, 1)`` termination at the window's end
    :param next_probs: ``(B, K)`` target-head probabilities at ``(s', a')``
    :param next_entropy_bonus: ``(B, 1)`` ``-alpha * log pi(a'|s')``
    :param support: ``(K,)`` support
    :return: ``(B, K)`` target probabilities
    """
    atoms = rewards + discounts * (1.0 - dones) * (support.unsqueeze(0) + next_entropy_bonus)
    return project_distribution(atoms, next_probs, support)


def categorical_loss(logits: th.Tensor, target_probs: th.Tensor) -> th.Tensor:
    """Cross-entropy ``-mean_b sum_i p_target_i * log_softmax(logits)_i`` (the KL to the target up to a
    constant).

    :param logits: ``(B, K)`` online logits
    :param target_probs: ``(B, K)`` projected target probabilities (no gradient)
    :return: the scalar loss
    """
    return -(target_probs * F.log_softmax(logits, dim=-1)).sum(-1).mean()


def edge_mass(target_probs: th.Tensor) -> th.Tensor:
    """The mean probability mass of projected targets on the support's two edge atoms: the share of the TD targets
    the projection clipped (plus any mass legitimately at the bounds). Near 0 when the returns fit the support; near
    1 when they lie far outside it, where every target collapses onto an edge atom and carries no information.

    :param target_probs: ``(B, K)`` projected target probabilities
    :return: a 0-d tensor in [0, 1]
    """
    return (target_probs[:, 0] + target_probs[:, -1]).mean()
