"""Stability diagnostics of the V-Simba paper (appendix A, "Metrics"), as pure functions.

The paper argues (its Figure 2(b) and appendix A) that V-Simba keeps learning dynamics healthy where
DrQ-v2's network does not, and measures it with four probes: the sharpness of the loss landscape, the
dormant ratio, the feature diversity and the effective feature / parameter / gradient norms. Each one
is a plain function of tensors here, so it works on any network and on any SB3 policy; a callback only
has to pick the modules, run a batch through them and log the floats. Neither SB3 nor torch ships these
metrics, hence they are written here (SimbaV2's reference code, ``scale_rl/networks/metrics.py``, is
the model for the dormant ratio and the feature norm).

Readings this module fixes where the paper is loose:

- dormant ratio: a unit is an output feature of a layer (dim 1, or ``unit_dim``); for conv maps
  ``(B, C, H, W)`` it is a channel, its activation averaged over batch and space. The layers are the
  outputs of the nonlinearity modules (:data:`ACTIVATION_TYPES`) of a module group. V-Simba's only
  nonlinearities are the ReLUs inside its blocks (encoder: after each pointwise expansion; actor and
  critic: inside each residual MLP block); its stem, LayerNorms and pooling have none, so they are not
  layers for this metric. Hooks see only ``nn.ReLU`` modules, not ``F.relu`` calls; a ReLU applied to
  channel-last maps ``(B, H, W, C)`` (a pointwise ``nn.Linear`` on permuted maps) needs ``unit_dim=-1``.
- effective norm: ``sum_i w_i ||theta_i||_2`` with ``w_i = numel_i / sum_j numel_j`` is the default (``p=1``,
  docs/recipe.md, Diagnostics); the paper writes the left side squared, which SimbaV2's reference code computes as
  ``sqrt(sum_i w_i ||theta_i||_2^2)``: ``p=2`` gives that reading.
- sharpness: the largest *algebraic* eigenvalue ``lambda_max`` of the Hessian, as the paper writes
  (``lambda_max(nabla^2 L)``), not the largest in magnitude: when the loss sits near a saddle whose most
  negative curvature dominates, the reported value is still the top of the spectrum (it may be negative
  only when the Hessian is negative definite).

Cost: ``sharpness`` dominates. Each of its at most ``max_iter`` Hessian-vector products is a double backward
through the loss's graph, and it keeps ``max_iter`` Lanczos vectors of the parameters' size (20 x 4.77M float32 =
0.38 GB for the V-Simba critic) plus the double-backward graph. The dormant ratio costs two no-grad forwards with
hooks; the other metrics are cheap reductions. Timings per part and per call: benchmarks/README.md, "What one
diagnostics call costs".
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import TracebackType
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

#: The nonlinearity modules whose outputs count as a layer's activations for :func:`dormant_ratio`.
#: Nonlinearities applied as functions (``F.relu`` inside ``forward``) cannot be hooked: such a network
#: needs ``layer_types`` naming modules it does have.
ACTIVATION_TYPES: tuple[type[nn.Module], ...] = (
    nn.ReLU,
    nn.LeakyReLU,
    nn.ELU,
    nn.GELU,
    nn.SiLU,
    nn.Mish,
    nn.Tanh,
)


class ActivationRecorder:
    """Context manager that records the outputs of chosen submodules during forward passes.

    Inside the ``with`` block every call of a matching submodule stores a detached copy of its output
    (a copy, so later in-place operations of the network cannot alter it). A module called ``k`` times
    gives ``k`` entries, ``name``, ``name:1``, ..., ``name:{k-1}``, so one ``nn.ReLU`` instance reused at
    several depths is still measured layer by layer. Hooks are removed on exit.

    :param module: the network (or module group: encoder, actor, critic) to record
    :param layer_types: the module types to record, by default the nonlinearities
        (:data:`ACTIVATION_TYPES`), i.e. "the activations after each nonlinearity" (paper, appendix A)
    :param exclude: submodules whose whole subtree is skipped, e.g. the features extractor that SB3's
        actor and critic hold as a child, when it is measured as a group of its own
    """

    def __init__(
        self,
        module: nn.Module,
        layer_types: tuple[type[nn.Module], ...] = ACTIVATION_TYPES,
        exclude: Iterable[nn.Module] = (),
    ) -> None:
        excluded = {id(sub) for root in exclude for sub in root.modules()}
        self.targets = {
            name: sub
            for name, sub in module.named_modules()
            if isinstance(sub, layer_types) and id(sub) not in excluded
        }
        if not self.targets:
            type_names = ", ".join(t.__name__ for t in layer_types)
            raise ValueError(
                f"{type(module).__name__} has no submodule of type ({type_names}) outside `exclude`. "
                "Nonlinearities applied as functions (F.relu) cannot be hooked: pass `layer_types` "
                "naming module types the network contains."
            )
        self.activations: dict[str, torch.Tensor] = {}
        self._handles: list[torch.utils.hooks.RemovableHandle] = []

    def _hook(self, name: str) -> Callable[[nn.Module, tuple, torch.Tensor], None]:
        def record(_module: nn.Module, _inputs: tuple, output: torch.Tensor) -> None:
            if not isinstance(output, torch.Tensor):
                raise TypeError(f"module {name!r} returned {type(output).__name__}, not a Tensor")
            key, call = name, 1
            while key in self.activations:
                key, call = f"{name}:{call}", call + 1
            self.activations[key] = output.detach().clone()

        return record

    def __enter__(self) -> ActivationRecorder:
        self.activations = {}
        self._handles = [sub.register_forward_hook(self._hook(name)) for name, sub in self.targets.items()]
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []


def collect_activations(
    module: nn.Module,
    forward_fn: Callable[[], object],
    layer_types: tuple[type[nn.Module], ...] = ACTIVATION_TYPES,
    exclude: Iterable[nn.Module] = (),
) -> dict[str, torch.Tensor]:
    """Run ``forward_fn`` without gradient and return the outputs of ``module``'s nonlinearities.

    Example, the critic group of a SAC policy without its encoder::

        acts = collect_activations(
            policy.critic, lambda: policy.critic(obs, actions), exclude=[policy.critic.features_extractor]
        )
        dormant_ratio(acts)

    :param module: the module group whose submodules are recorded
    :param forward_fn: a zero-argument callable that runs the forward pass (its result is discarded)
    :param layer_types: module types to record (see :class:`ActivationRecorder`)
    :param exclude: submodules whose subtree is not recorded
    :return: ``{qualified module name: activation}`` in call order
    """
    with torch.no_grad(), ActivationRecorder(module, layer_types, exclude) as recorder:
        forward_fn()
    if not recorder.activations:
        raise ValueError(
            f"forward_fn ran none of the recorded modules of {type(module).__name__} "
            f"({', '.join(recorder.targets)}): it must call `module` (or the recorded submodules)."
        )
    return recorder.activations


def unit_scores(activation: torch.Tensor, unit_dim: int = 1) -> torch.Tensor:
    """ReDo unit scores of one layer (paper, appendix A, "Dormant ratio"; Sokar et al. 2023).

    ``s_i = E_x |h_i(x)| / ((1/H) sum_k E_x |h_k(x)|)``, with the expectation over the batch (dim 0) and
    over every other dim except ``unit_dim``: for conv maps a unit is a channel, averaged over space.
    A layer whose activations are all zero has all scores zero (all its units are dormant), not ``nan``.

    :param activation: activations of one layer, batch first: ``(B, H)``, ``(B, C, H, W)``, ...
    :param unit_dim: the dim of the units: 1 for ``(B, H)`` and PyTorch's channel-first conv maps, -1 for
        channel-last maps ``(B, H, W, C)`` (e.g. pointwise ``nn.Linear`` layers applied to permuted maps)
    :return: ``(H,)`` float64 scores, averaging 1 over the layer
    """
    if activation.ndim < 2 or activation.shape[0] == 0:
        raise ValueError(
            f"an activation must be (batch, units, ...) with batch > 0, got shape {tuple(activation.shape)}; "
            "add the batch dimension to a single sample with unsqueeze(0)"
        )
    ndim = activation.ndim
    if not -ndim <= unit_dim < ndim or unit_dim % ndim == 0 or activation.shape[unit_dim] == 0:
        raise ValueError(
            f"unit_dim must name a non-empty dim other than the batch dim 0 of shape {tuple(activation.shape)}"
        )
    reduce_dims = [d for d in range(ndim) if d != unit_dim % ndim]
    mean_abs = activation.detach().abs().mean(dim=reduce_dims, dtype=torch.float64)
    # tiny floor: a dead layer (all means 0) gives 0 / tiny = 0 instead of 0 / 0
    return mean_abs / mean_abs.mean().clamp_min(torch.finfo(torch.float64).tiny)


def dormant_ratio(
    activations: Sequence[torch.Tensor] | Mapping[str, torch.Tensor] | torch.Tensor,
    tau: float = 0.1,
    unit_dim: int = 1,
) -> float:
    """Fraction of tau-dormant units over all units of all layers (paper, appendix A; docs/recipe.md, Diagnostics).

    A unit is dormant when its score (:func:`unit_scores`) is ``<= tau``; the scores are normalised per
    layer, the fraction is taken over the units of all layers together (as SimbaV2's and ReDo's
    "total"). Non-finite activations (a diverged network) give ``nan``.

    :param activations: one tensor per layer (``(B, H)`` or conv ``(B, C, H, W)``), e.g. the output of
        :func:`collect_activations`; a single tensor is one layer
    :param tau: the dormancy threshold, 0.1 in the paper; 0 counts only units that are exactly zero
    :param unit_dim: the dim of the units in every layer (see :func:`unit_scores`)
    :return: the dormant fraction in [0, 1]
    """
    if not (math.isfinite(tau) and tau >= 0):
        raise ValueError(f"tau must be a finite number >= 0 (the paper uses 0.1), got {tau}")
    if isinstance(activations, torch.Tensor):
        layers = [activations]
    elif isinstance(activations, Mapping):
        layers = list(activations.values())
    else:
        layers = list(activations)
    if not layers:
        raise ValueError("no activations given: pass one tensor per layer (see collect_activations)")
    scores = torch.cat([unit_scores(layer, unit_dim).cpu() for layer in layers])
    if not torch.isfinite(scores).all():
        return math.nan
    return (scores <= tau).double().mean().item()


def feature_diversity(features: torch.Tensor, eps: float = 1e-8) -> float:
    """Mean pairwise cosine distance of a batch (paper, appendix A, "Feature diversity"; ConvNeXt-V2).

    ``(1/B^2) sum_i sum_j (1 - cos(X_i, X_j)) / 2`` in O(B * D): with unit rows ``u_i``,
    ``sum_ij cos(X_i, X_j) = ||sum_i u_i||^2``. Rows are normalised as in
    :func:`torch.nn.functional.cosine_similarity` (``x / max(||x||, eps)``), so a zero row has cosine 0
    with every row, itself included. 0 means collapsed features (all rows parallel), 0.5 mutually
    orthogonal rows on average.

    :param features: ``(B, D)`` features (extra trailing dims are flattened), e.g. the encoder output
    :param eps: the norm floor of the normalisation
    :return: the diversity in [0, 1]
    """
    if features.ndim < 2 or features.shape[0] == 0:
        raise ValueError(f"features must be (batch, dim, ...) with batch > 0, got shape {tuple(features.shape)}")
    unit = F.normalize(features.detach().flatten(1).double(), dim=1, eps=eps)
    mean_cos = unit.sum(dim=0).square().sum() / unit.shape[0] ** 2
    return ((1.0 - mean_cos) / 2.0).clamp_min(0.0).item()


#: Frames count as different when their root-mean-square pixel difference (pixels scaled to [0, 1]) exceeds this:
#: one gray level.
FRAME_DIFFERENCE = 1 / 255
#: Features count as the same when their root-mean-square difference, relative to the features' root mean square,
#: is below this times the frames' difference. Encoders that see the difference stay orders of magnitude above it,
#: blind ones give 0 up to float rounding (measured: docs/guide/diagnostics.md).
FEATURE_DIFFERENCE = 1e-3


def blind_pair_fraction(
    frames: torch.Tensor,
    features: torch.Tensor,
    frame_difference: float = FRAME_DIFFERENCE,
    feature_difference: float = FEATURE_DIFFERENCE,
    eps: float = 1e-12,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether frames that differ give features that differ: among the pairs of a probe batch whose frames differ
    (root-mean-square difference ``d`` above ``frame_difference``, pixels scaled to [0, 1]), the share whose
    features do not (root-mean-square difference relative to the features' root mean square below
    ``feature_difference * d``). 0 for an encoder that tells every such pair apart; 1 for one that gives them all the
    same features (a per-pixel channel LayerNorm on gray or single-channel frames). The ratio of the two distances
    is scale-free, so one threshold fits any encoder, and it measures the encoder's response to what differs, not
    the batch's spread (which static content shifted by augmentation, or other inputs concatenated to the
    features, would supply). Pairs, not a sample: ``B (B - 1) / 2`` distances of a probe of ``B``.

    Tensors, not floats: ``VSimbaSAC`` reads every encoder's figures with one host synchronisation per check.

    :param frames: ``(B, ...)`` the probe observations (uint8 pixels, or floats scaled to [0, 1])
    :param features: ``(B, D)`` their features (extra trailing dims are flattened)
    :param frame_difference: frames closer than this count as the same
    :param feature_difference: features closer than this times the frames' difference count as the same
    :param eps: floor of the features' root mean square
    :return: the share of differing pairs with the same features (NaN without such pairs), and how many pairs
        differ, as 0-d tensors
    """
    if frames.shape[0] != features.shape[0] or frames.shape[0] < 2:
        raise ValueError(
            f"frames and features need the same batch of at least 2, got {tuple(frames.shape)} and "
            f"{tuple(features.shape)}"
        )
    x = frames.detach().flatten(1).double()
    x = x / 255.0 if frames.dtype == torch.uint8 else x
    f = features.detach().flatten(1).double()
    rows, cols = torch.triu_indices(x.shape[0], x.shape[0], 1, device=x.device)
    frame_distance = torch.cdist(x, x)[rows, cols] / math.sqrt(x.shape[1])
    rms = f.square().mean().sqrt().clamp_min(eps)
    feature_distance = torch.cdist(f, f)[rows, cols] / (math.sqrt(f.shape[1]) * rms)
    differ = frame_distance > frame_difference
    blind = differ & (feature_distance < feature_difference * frame_distance)
    count = differ.sum()
    return blind.sum() / count, count  # 0 / 0 is NaN: nothing to judge


def _weighted_norm_mean(norms: Sequence[float], dims: Sequence[int], p: float) -> float:
    """``(sum_i w_i n_i^p)^(1/p)`` with ``w_i = dim_i / sum_j dim_j`` (appendix A's dimension weights)."""
    if not (math.isfinite(p) and p > 0):
        raise ValueError(f"p must be a finite number > 0 (1: the default reading, 2: SimbaV2's), got {p}")
    total = sum(dims)
    if total == 0:
        raise ValueError("all tensors are empty: the effective norm needs at least one element")
    return sum(d / total * n**p for n, d in zip(norms, dims, strict=True)) ** (1.0 / p)


def effective_norm(tensors: Iterable[torch.Tensor], p: float = 1.0) -> float:
    """Effective norm of a set of vectors and matrices (paper, appendix A, "Norms"; SimbaV2).

    ``sum_i w_i ||t_i||_2`` (Frobenius for matrices and conv kernels), ``w_i = numel_i / sum_j numel_j``;
    with ``p != 1``, ``(sum_i w_i ||t_i||_2^p)^(1/p)`` (``p=2``: SimbaV2's reference code).

    :param tensors: the tensors, e.g. a module's parameters
    :param p: the power of the weighted mean of norms
    :return: the effective norm
    """
    tensors = [t.detach() for t in tensors]
    if not tensors:
        raise ValueError("no tensors given: the effective norm needs at least one tensor")
    norms = [torch.linalg.vector_norm(t, dtype=torch.float64).item() for t in tensors]
    return _weighted_norm_mean(norms, [t.numel() for t in tensors], p)


def _parameters(params: nn.Module | Iterable[torch.Tensor]) -> list[torch.Tensor]:
    return list(params.parameters() if isinstance(params, nn.Module) else params)


def effective_param_norm(params: nn.Module | Iterable[torch.Tensor], p: float = 1.0) -> float:
    """Effective parameter norm ``||theta||_eff`` (paper, appendix A, "Norms"): :func:`effective_norm`
    of every parameter tensor (weights, biases, LayerNorm affines).

    :param params: a module (all its parameters) or the parameter tensors
    :param p: see :func:`effective_norm`
    :return: the effective norm
    """
    return effective_norm(_parameters(params), p)


def effective_grad_norm(params: nn.Module | Iterable[torch.Tensor], p: float = 1.0) -> float:
    """Effective gradient norm (paper, appendix A, "Norms"): :func:`effective_norm` of the ``.grad`` of the
    parameters that have one, weighted by their own sizes; parameters without a gradient are left out.

    :param params: a module (all its parameters) or the parameter tensors
    :param p: see :func:`effective_norm`
    :return: the effective norm
    """
    grads = [q.grad for q in _parameters(params) if q.grad is not None]
    if not grads:
        raise ValueError("no parameter has a .grad: run loss.backward() on the loss of these parameters first")
    return effective_norm(grads, p)


def effective_feature_norm(features: torch.Tensor | Sequence[torch.Tensor], p: float = 1.0) -> float:
    """Effective feature norm (paper, appendix A, "Norms"): per feature tensor, the L2 norm of each sample's
    feature vector averaged over the batch (SimbaV2's ``featnorm``); several tensors (layers) are
    combined with the dimension weights ``w_i = D_i / sum_j D_j``, ``D_i`` the per-sample size.

    :param features: ``(B, D, ...)`` features (trailing dims flattened), or a sequence of them
    :param p: see :func:`effective_norm`
    :return: the effective norm
    """
    tensors = [features] if isinstance(features, torch.Tensor) else list(features)
    if not tensors:
        raise ValueError("no feature tensors given")
    for t in tensors:
        if t.ndim < 2 or t.shape[0] == 0:
            raise ValueError(f"features must be (batch, dim, ...) with batch > 0, got shape {tuple(t.shape)}")
    norms = [torch.linalg.vector_norm(t.detach().flatten(1), dim=1, dtype=torch.float64).mean().item() for t in tensors]
    return _weighted_norm_mean(norms, [t[0].numel() for t in tensors], p)


def _lanczos_top(
    matvec: Callable[[torch.Tensor], torch.Tensor], start: torch.Tensor, max_iter: int, tol: float
) -> tuple[float, bool]:
    """Largest Ritz value of symmetric Lanczos with full reorthogonalisation (Golub & Van Loan, 10.1).

    Converged when the Ritz residual ``|beta_k y_k[-1]|`` (an eigenvalue lies within it) is at most
    ``tol * |theta|``. Returns ``(theta, converged)``.
    """
    steps = min(max_iter, start.numel())
    basis = start.new_empty(steps, start.numel())
    q = start / torch.linalg.vector_norm(start)
    alphas: list[float] = []
    betas: list[float] = []
    theta, residual = math.nan, math.inf
    for j in range(steps):
        basis[j] = q
        w = matvec(q)
        alpha = torch.dot(w, q).item()
        w = w - alpha * q - (betas[-1] * basis[j - 1] if j > 0 else 0.0)
        for _ in range(2):  # Gram-Schmidt twice keeps the basis orthogonal to working precision
            w = w - basis[: j + 1].T @ (basis[: j + 1] @ w)
        beta = torch.linalg.vector_norm(w).item()
        alphas.append(alpha)
        tridiagonal = (
            torch.diag(torch.tensor(alphas, dtype=torch.float64))
            + torch.diag(torch.tensor(betas, dtype=torch.float64), 1)
            + torch.diag(torch.tensor(betas, dtype=torch.float64), -1)
        )
        ritz_values, ritz_vectors = torch.linalg.eigh(tridiagonal)
        theta = ritz_values[-1].item()
        residual = abs(beta * ritz_vectors[-1, -1].item())
        if residual <= tol * abs(theta):
            return theta, True
        betas.append(beta)
        q = w / beta
    # a full Krylov space (steps == dimension) is exact up to rounding
    return theta, steps == start.numel()


def _power_top(
    matvec: Callable[[torch.Tensor], torch.Tensor],
    start: torch.Tensor,
    max_iter: int,
    tol: float,
    shift: float = 0.0,
) -> tuple[float, bool]:
    """Dominant (largest-magnitude) eigenvalue of ``A - shift * I`` by power iteration with Rayleigh
    quotients; converged when the quotient changes by at most ``tol`` relatively. Returns
    ``(eigenvalue of A - shift * I, converged)``.
    """
    v = start / torch.linalg.vector_norm(start)
    previous = math.nan
    for _ in range(max_iter):
        w = matvec(v) - shift * v
        rayleigh = torch.dot(v, w).item()
        norm = torch.linalg.vector_norm(w).item()
        if norm == 0.0:  # A v = 0 from a random start: the operator is zero (almost surely)
            return rayleigh, True
        if abs(rayleigh - previous) <= tol * abs(rayleigh):
            return rayleigh, True
        previous = rayleigh
        v = w / norm
    return previous, False


def sharpness(
    loss_fn: Callable[[], torch.Tensor],
    params: Iterable[torch.Tensor],
    max_iter: int = 20,
    tol: float = 1e-3,
    method: Literal["lanczos", "power"] = "lanczos",
    generator: torch.Generator | None = None,
) -> float:
    """Sharpness of the loss landscape: the largest eigenvalue of the Hessian of the loss with respect to
    ``params`` (paper, appendix A, "Sharpness"; docs/recipe.md, Diagnostics), from Hessian-vector products.

    ``loss_fn`` is called once; its gradient is taken with ``create_graph=True`` and every
    Hessian-vector product is a double backward through that graph (``torch.autograd.grad``, which
    leaves ``.grad`` untouched; parameters are not modified). The start vector is drawn from
    ``generator``, never from torch's global RNG, so training randomness is not disturbed.

    The result is the largest *algebraic* eigenvalue (``lambda_max`` as the paper writes). Lanczos
    (default) finds it directly: its largest Ritz value, stopped when the Ritz residual is at most
    ``tol * |lambda|``, after at most ``max_iter`` products. Power iteration finds the eigenvalue of
    largest magnitude ``mu``; when ``mu < 0`` a second run on ``H - mu I`` (positive semi-definite, top
    eigenvalue ``lambda_max - mu``) recovers ``lambda_max``, so it may take ``2 * max_iter`` products and
    it converges slowly when eigenvalues are close; prefer Lanczos. A warning is issued when the cap is
    reached before the tolerance.

    :param loss_fn: zero-argument callable returning the scalar loss (e.g. the critic loss on a fixed
        replay batch, augmentation drawn beforehand)
    :param params: the parameters (all requiring grad, one device and dtype), e.g. encoder + critic
    :param max_iter: the cap on Hessian-vector products (per power-iteration run); Lanczos keeps
        ``max_iter`` vectors of the parameter size in memory
    :param tol: the relative tolerance
    :param method: ``"lanczos"`` or ``"power"``
    :param generator: the generator of the random start vector (on any device); by default a fresh one
        seeded with 0, so repeated calls on the same loss agree
    :return: the estimate of ``lambda_max``
    """
    if method not in ("lanczos", "power"):
        raise ValueError(f"method must be 'lanczos' or 'power', got {method!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1 (the cap on Hessian-vector products), got {max_iter}")
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a finite number > 0, got {tol}")
    params = list(params)
    if not params:
        raise ValueError("params is empty: pass the parameters to differentiate, e.g. critic.parameters()")
    frozen = [i for i, q in enumerate(params) if not q.requires_grad]
    if frozen:
        raise ValueError(f"params {frozen} do not require grad: leave frozen parameters out of `params`")
    if len({(q.device, q.dtype) for q in params}) > 1:
        raise ValueError("params must share one device and dtype, got several; estimate each group separately")
    device, dtype = params[0].device, params[0].dtype

    with torch.enable_grad():
        loss = loss_fn()
        if not isinstance(loss, torch.Tensor) or loss.numel() != 1:
            raise ValueError("loss_fn must return a scalar tensor (reduce the loss with .mean())")
        if not loss.requires_grad:
            raise ValueError("the loss does not depend on params: build it from the module, not under no_grad")
        grads = torch.autograd.grad(loss.reshape(()), params, create_graph=True, allow_unused=True)
    # a gradient without a graph is constant in params: its rows of the Hessian are zero
    curved = [(i, g) for i, g in enumerate(grads) if g is not None and g.requires_grad]
    if not curved:
        return 0.0
    sizes = [q.numel() for q in params]

    def hessian_vector_product(vector: torch.Tensor) -> torch.Tensor:
        pieces = [piece.view_as(q) for piece, q in zip(vector.split(sizes), params, strict=True)]
        products = torch.autograd.grad(
            [g for _, g in curved],
            params,
            grad_outputs=[pieces[i] for i, _ in curved],
            retain_graph=True,
            allow_unused=True,
            materialize_grads=True,
        )
        return torch.cat([product.reshape(-1) for product in products])

    if generator is None:
        generator = torch.Generator().manual_seed(0)
    start = torch.randn(sum(sizes), generator=generator, device=generator.device, dtype=dtype).to(device)

    if method == "lanczos":
        top, converged = _lanczos_top(hessian_vector_product, start, max_iter, tol)
    else:
        top, converged = _power_top(hessian_vector_product, start, max_iter, tol)
        if top < 0:
            shifted, converged_shifted = _power_top(hessian_vector_product, start, max_iter, tol, shift=top)
            top, converged = shifted + top, converged and converged_shifted
    if not converged:
        warnings.warn(
            f"sharpness ({method}) reached max_iter={max_iter} Hessian-vector products before tol={tol}; "
            "the estimate may be below the true largest eigenvalue: raise max_iter or tol.",
            RuntimeWarning,
            stacklevel=2,
        )
    return top
