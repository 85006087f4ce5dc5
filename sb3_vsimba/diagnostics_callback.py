"""The paper's stability diagnostics measured during ``learn()`` (paper, Figure 2(b) and appendix A).

:class:`DiagnosticsCallback` samples a replay batch every ``every_n_steps`` agent steps, runs
:func:`compute_diagnostics` on it and logs the results to SB3's logger under ``diagnostics/`` (tensorboard, CSV,
stdout), then dumps the logger at the current step as SB3's ``EvalCallback`` does, so each measurement is one row
of ``progress.csv`` at its own step. The metrics themselves are the plain functions of :mod:`sb3_vsimba.diagnostics`;
this module chooses the module groups, the batch and the losses.

A measurement leaves training exactly as it was: it runs inside ``torch.random.fork_rng`` and restores NumPy's
global random state (SB3's buffers sample with ``np.random``), takes gradients with ``torch.autograd.grad`` (no
``.grad`` is written), steps no optimiser, and only reads the replay buffer. The same seed gives the same
parameters with and without the callback (tested inside ``learn()`` on a rendered DMC env).

Cost: the sharpness dominates, each of its Hessian-vector products being a double backward through encoder and critic;
everything else is three no-grad forward passes and two backward passes. At the paper's rate (every 10,000 updates) the
calls are a small share of training; the first call of a process is slower (one-time kernel set-up). Measured figures:
benchmarks/README.md, "What one diagnostics call costs".
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn

from sb3_vsimba.diagnostics import (
    ActivationRecorder,
    dormant_ratio,
    effective_feature_norm,
    effective_norm,
    effective_param_norm,
    feature_diversity,
    sharpness,
)
from sb3_vsimba.policies import VSimbaPolicy
from sb3_vsimba.torch_layers import VSimbaConvBlock, VSimbaEncoder

if TYPE_CHECKING:
    from sb3_vsimba.vsimba_sac import VSimbaSAC


def critic_loss_closure(
    model: VSimbaSAC, data: ReplayBufferSamples, observations: th.Tensor, next_observations: th.Tensor
) -> Callable[[], th.Tensor]:
    """The critic + encoder loss of ``VSimbaSAC.train`` (step 3; docs/recipe.md, Losses) on a fixed batch, as a function
    of the encoder's and critic heads' parameters.

    The TD target is built once, here, by :meth:`VSimbaSAC.td_target`, the target ``train`` uses (current actor
    and temperature, next actions sampled from torch's global RNG, online encoder at ``s'``, target head); the
    returned closure recomputes only the online side (:meth:`VSimbaSAC.critic_loss_to`), so it can be differentiated
    twice (:func:`~sb3_vsimba.diagnostics.sharpness`).

    :param model: the VSimbaSAC model
    :param data: the replay batch (rewards, discounts, dones and actions are read from it)
    :param observations: ``data.observations`` as the loss should see them (augmented, as in training)
    :param next_observations: ``data.next_observations`` likewise
    :return: a zero-argument callable returning the scalar loss
    """
    target = model.td_target(data, next_observations)

    def loss() -> th.Tensor:
        return model.critic_loss_to(observations, data.actions, target)

    return loss


def _channel_last_activations(module: nn.Module) -> set[int]:
    """Ids of the nonlinearities of ``module`` that act on channel-last maps ``(B, H, W, C)``: the ReLUs of V-Simba's
    conv blocks, which sit between pointwise ``nn.Linear`` layers applied to the NHWC view."""
    return {id(block.act) for block in module.modules() if isinstance(block, VSimbaConvBlock)}


def _record(
    module: nn.Module, forward_fn: Callable[[], th.Tensor], exclude: Iterable[nn.Module] = ()
) -> tuple[list[th.Tensor] | None, th.Tensor]:
    """Run ``forward_fn`` without gradient, recording ``module``'s nonlinearities. Returns the activations, channel
    first (channel-last maps moved, so a unit is always dim 1), or ``None`` when ``module`` has no nonlinearity
    modules (e.g. the state extractor of ``MlpPolicy``), and the forward's result."""
    try:
        recorder = ActivationRecorder(module, exclude=exclude)
    except ValueError:
        recorder = None
    with th.no_grad():
        if recorder is None:
            return None, forward_fn()
        with recorder:
            result = forward_fn()
    channel_last = _channel_last_activations(module)
    layers = []
    for key, activation in recorder.activations.items():
        # repeated calls of one module are recorded as "name:1", "name:2", ...
        owner = recorder.targets[key.split(":")[0]]
        layers.append(activation.movedim(-1, 1) if id(owner) in channel_last else activation)
    return layers, result


@contextlib.contextmanager
def _whole_batches(module: nn.Module) -> Iterator[None]:
    """No CPU batch chunks in the V-Simba encoders of ``module``: each layer's activations are recorded once, over
    the whole batch, so that a unit's dormancy score is normalised over the batch (appendix A), as on a GPU."""
    encoders = [m for m in module.modules() if isinstance(m, VSimbaEncoder)]
    saved = [m.__dict__.get("cpu_chunk_bytes") for m in encoders]
    for encoder in encoders:
        encoder.cpu_chunk_bytes = 0
    try:
        yield
    finally:
        for encoder, value in zip(encoders, saved, strict=True):
            if value is None:
                del encoder.cpu_chunk_bytes
            else:
                encoder.cpu_chunk_bytes = value


def compute_diagnostics(
    model: VSimbaSAC,
    data: ReplayBufferSamples,
    tau: float = 0.1,
    sharpness_max_iter: int = 20,
    sharpness_tol: float = 1e-3,
    sharpness_method: Literal["lanczos", "power"] = "lanczos",
) -> dict[str, float]:
    """All diagnostics of the paper's Figure 2(b) on one replay batch (appendix A, "Metrics").

    The observations are augmented as in training (``model._augment``, DrQ's random shift) and every metric sees
    that same batch. Module groups: ``encoder`` (the shared features extractor), ``actor`` (the actor without the
    encoder) and ``critic`` (the critic heads without the encoder; the target head is not measured). Keys:

    - ``dormant_ratio/{encoder,actor,critic}``: ReDo dormant ratio with threshold ``tau`` of each group's
      nonlinearity outputs (encoder on the observations, actor on the encoder features, critic on the features and
      the replay actions);
    - ``feature_diversity``, ``feature_norm``: of the encoder features;
    - ``param_norm`` (all three groups) and ``param_norm/{encoder,actor,critic}``: effective parameter norms;
    - ``grad_norm`` and ``grad_norm/{encoder,actor,critic}``: effective norms of the gradients of the critic loss
      (encoder and critic) and of the actor loss ``mean(alpha log pi - min Q)`` (actor), the gradients training
      would apply;
    - ``critic_loss``: the loss on this batch (:func:`critic_loss_closure`);
    - ``sharpness``: the largest Hessian eigenvalue of the critic loss with respect to encoder + critic
      parameters, and ``sharpness_converged`` (1 when the tolerance was met before the iteration cap);
    - ``seconds``: the wall time of this call.

    A group without nonlinearity modules has no dormant-ratio key, one without parameters (the state extractor of
    ``MlpPolicy`` holds only running statistics) no norm keys.

    Draws from torch's global RNG (augmentation, actor samples); :class:`DiagnosticsCallback` forks it. Writes no
    ``.grad``, steps no optimiser and changes no parameter.

    :param model: a VSimbaSAC model (any :class:`~sb3_vsimba.policies.VSimbaPolicy`, comparison policies included)
    :param data: a replay batch, e.g. ``model.sample_replay(256)``
    :param tau: the dormancy threshold (0.1 in the paper)
    :param sharpness_max_iter: the cap on Hessian-vector products
    :param sharpness_tol: the relative tolerance of the eigenvalue
    :param sharpness_method: ``"lanczos"`` (the paper's) or ``"power"``
    :return: ``{key: value}``
    """
    start = time.perf_counter()
    policy = model.policy
    encoder, actor, critic, q_networks = policy.encoder, policy.actor, policy.critic, policy.critic.q_networks
    observations = model._augment(data.observations)
    next_observations = model._augment(data.next_observations)
    results: dict[str, float] = {}

    with _whole_batches(encoder):
        encoder_layers, features = _record(encoder, lambda: critic.extract_features(observations, encoder))
    actor_layers, _ = _record(actor, lambda: actor.dist_params(features)[0], exclude=[encoder])
    critic_layers, _ = _record(q_networks, lambda: q_networks(features, data.actions))
    for group, layers in (("encoder", encoder_layers), ("actor", actor_layers), ("critic", critic_layers)):
        if layers is not None:
            results[f"dormant_ratio/{group}"] = dormant_ratio(layers, tau)
    results["feature_diversity"] = feature_diversity(features)
    results["feature_norm"] = effective_feature_norm(features)

    groups = {
        "encoder": list(encoder.parameters()),
        "actor": policy.actor_parameters(),
        "critic": list(q_networks.parameters()),
    }
    for group, params in groups.items():
        if params:
            results[f"param_norm/{group}"] = effective_param_norm(params)
    results["param_norm"] = effective_param_norm([p for params in groups.values() for p in params])

    loss_fn = critic_loss_closure(model, data, observations, next_observations)
    critic_params = groups["encoder"] + groups["critic"]
    with th.enable_grad():
        critic_loss = loss_fn()
        critic_grads = th.autograd.grad(critic_loss, critic_params, allow_unused=True)
        actions_pi, log_prob = actor.action_log_prob_from_features(policy.actor_features(observations, features))
        q_pi = q_networks.q_values(features, actions_pi).min(dim=0).values
        actor_loss = (model._ent_coef() * log_prob - q_pi).mean()
        actor_grads = th.autograd.grad(actor_loss, groups["actor"], allow_unused=True)
    grads = {
        "encoder": critic_grads[: len(groups["encoder"])],
        "critic": critic_grads[len(groups["encoder"]) :],
        "actor": actor_grads,
    }
    reached = {group: [g for g in group_grads if g is not None] for group, group_grads in grads.items()}
    for group, group_grads in reached.items():
        if group_grads:
            results[f"grad_norm/{group}"] = effective_norm(group_grads)
    results["grad_norm"] = effective_norm([g for group_grads in reached.values() for g in group_grads])
    results["critic_loss"] = critic_loss.item()

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        results["sharpness"] = sharpness(
            loss_fn, critic_params, max_iter=sharpness_max_iter, tol=sharpness_tol, method=sharpness_method
        )
    results["sharpness_converged"] = float(not any("max_iter" in str(w.message) for w in caught))
    results["seconds"] = time.perf_counter() - start
    return results


class DiagnosticsCallback(BaseCallback):
    """Log the paper's stability diagnostics (Figure 2(b); appendix A) every ``every_n_steps`` agent steps.

    Each measurement samples ``batch_size`` transitions from the replay buffer, computes
    :func:`compute_diagnostics`, records every value under ``diagnostics/<key>`` and dumps the logger at the
    current step. It does not change the training result (see the module docstring); it measures as soon as the
    buffer holds a transition, before learning starts too (the networks at initialisation).

    Usage::

        model = VSimbaSAC("CnnPolicy", env)
        model.set_logger(configure("logs", ["csv", "tensorboard"]))
        model.learn(1_000_000, callback=DiagnosticsCallback(every_n_steps=10_000))

    :param every_n_steps: agent steps (``model.num_timesteps``) between measurements (10,000, the paper's rate)
    :param batch_size: replay transitions per measurement (256, the paper's)
    :param tau: the dormancy threshold (0.1)
    :param sharpness_max_iter: the cap on Hessian-vector products of the sharpness (20)
    :param sharpness_tol: its relative tolerance (1e-3)
    :param sharpness_method: ``"lanczos"`` or ``"power"``
    :param verbose: 1 prints each measurement's duration
    """

    def __init__(
        self,
        every_n_steps: int = 10_000,
        batch_size: int = 256,
        tau: float = 0.1,
        sharpness_max_iter: int = 20,
        sharpness_tol: float = 1e-3,
        sharpness_method: Literal["lanczos", "power"] = "lanczos",
        verbose: int = 0,
    ):
        super().__init__(verbose)
        if isinstance(every_n_steps, bool) or not isinstance(every_n_steps, int) or every_n_steps < 1:
            raise ValueError(f"every_n_steps must be a positive int (the paper: 10_000), got {every_n_steps!r}")
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 2:
            raise ValueError(
                f"batch_size must be an int >= 2 (feature diversity compares samples; the paper: 256), got "
                f"{batch_size!r}"
            )
        if not (math.isfinite(tau) and tau >= 0):
            raise ValueError(f"tau must be a finite number >= 0 (the paper: 0.1), got {tau}")
        if sharpness_method not in ("lanczos", "power"):
            raise ValueError(f"sharpness_method must be 'lanczos' or 'power', got {sharpness_method!r}")
        if sharpness_max_iter < 1 or not (math.isfinite(sharpness_tol) and sharpness_tol > 0):
            raise ValueError(
                f"sharpness_max_iter must be >= 1 and sharpness_tol > 0, got {sharpness_max_iter} and {sharpness_tol}"
            )
        self.every_n_steps = every_n_steps
        self.batch_size = batch_size
        self.tau = tau
        self.sharpness_max_iter = sharpness_max_iter
        self.sharpness_tol = sharpness_tol
        self.sharpness_method = sharpness_method
        self._next_step = every_n_steps

    def _init_callback(self) -> None:
        if not isinstance(self.model.policy, VSimbaPolicy):
            raise TypeError(
                f"DiagnosticsCallback measures VSimbaSAC's networks (a VSimbaPolicy), got {type(self.model).__name__} "
                f"with {type(self.model.policy).__name__}: train with sb3_vsimba.VSimbaSAC."
            )

    def _on_training_start(self) -> None:
        self._next_step = (self.model.num_timesteps // self.every_n_steps + 1) * self.every_n_steps

    def _on_step(self) -> bool:
        # SB3 calls the callback before storing the step's transition: the very first call sees an empty buffer.
        if self.num_timesteps < self._next_step or self.model.replay_buffer.size() == 0:  # type: ignore[union-attr]
            return True
        self._next_step = (self.num_timesteps // self.every_n_steps + 1) * self.every_n_steps
        metrics = self.measure()
        for key, value in metrics.items():
            self.logger.record(f"diagnostics/{key}", value)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        if self.verbose >= 1:
            print(f"diagnostics at step {self.num_timesteps}: {metrics['seconds']:.1f} s")
        return True

    def measure(self) -> dict[str, float]:
        """One measurement on a fresh replay batch, with torch's and NumPy's random states restored afterwards."""
        model = self.model
        device = model.device
        devices = [] if device.type == "cpu" else [device.index if device.index is not None else 0]
        numpy_state = np.random.get_state()
        try:
            with th.random.fork_rng(devices=devices, device_type=device.type if devices else "cuda"):
                data = model.sample_replay(self.batch_size)
                return compute_diagnostics(
                    model,  # type: ignore[arg-type]
                    data,
                    tau=self.tau,
                    sharpness_max_iter=self.sharpness_max_iter,
                    sharpness_tol=self.sharpness_tol,
                    sharpness_method=self.sharpness_method,
                )
        finally:
            np.random.set_state(numpy_state)
