"""The whole gradient step of ``VSimbaSAC(compile="update")`` as one captured function (docs/guide/speed.md,
"Compiled updates"; the update itself: docs/recipe.md, Who trains what, Losses, Optimiser).

Eager PyTorch runs a V-Simba gradient step as hundreds of separate operator calls: the augmentation, three
forward and backward passes, three optimiser steps, the target lerp and the logged scalars, each call paying
Python, the dispatcher and (on a GPU) a kernel launch. ``compile=True`` compiles the networks but leaves that
glue eager. Here the step is one function of tensors that ``torch.compile`` traces whole (``fullgraph=True``):

- the gradients come from ``torch.func`` (``vjp`` of the encoder, ``grad`` of the actor and critic losses, over
  ``functional_call`` of the policy's own modules), so forward and backward of all three losses land in one
  inference graph: one compiled-region call per gradient step, no autograd graph at run time;
- the optimisers are stepped inside it on their own state tensors (``exp_avg``, ``exp_avg_sq``, ``step``), so
  ``optimizer.state_dict()``, ``save``/``load`` and checkpoints stay those of eager mode and interchangeable with it:
  a fused group (the paper's AdamW) by the fused kernel itself (:func:`fused_adam`, an operator the compiler calls in
  place), any other by ``torch.optim``'s functional Adam in its capturable form;
- what it reads of the model comes in as arguments: the learning rates, ``tau``, ``target_entropy``, ``gamma`` and a
  fixed ``ent_coef`` as tensors filled at every ``train()`` call (schedules and changes between calls take effect
  without a recompilation, in the CUDA graphs too), ``image_pad`` and the tanh correction's ``epsilon`` as constants
  of the trace (a change traces and records the step anew);
- the random numbers (the shifts of the augmentation, the actor's and the target's Gaussian noise) are drawn before
  the call, by the same calls in the same order as the eager step draws them, into static input buffers. The captured
  step so sees the eager step's numbers: after a seeded run the two modes differ by float reassociation only;
- the batch is copied into the same static buffers (with frames stored on the batches' device and no prefetch
  thread, the buffer gathers the frames into them directly), and the logged scalars come back as one tensor, read
  with the other ``train()`` values at its single host synchronisation;
- where the eager encoder runs in batch chunks (on a CPU, ``VSimbaEncoder.cpu_chunk_bytes``), the compiled step runs
  in equal chunks of half that size: whole-batch maps are too large for the allocator to recycle, and their fresh
  pages cost a fifth of a step.

On CUDA the same compiled step is then recorded once as a CUDA graph (``torch.cuda.CUDAGraph``, after two warm-up
steps) and replayed: one graph launch per gradient step. Its inputs are the static buffers, the parameters and the
optimiser states, whose addresses the graph keeps; the graph is recorded again when an optimiser's state tensors are
replaced (``optimizer.load_state_dict``). The recording waits for the prefetch thread's batch and captures in
``thread_local`` mode; where it fails, a warning says why and the compiled step runs without the graph.

Why ``torch.func`` and not compiled autograd (``torch._dynamo.config.compiled_autograd``): compiled autograd compiles
each ``backward()`` into its own graph beside the forward graphs and cannot trace the fused optimiser steps, which
break the graph: 18 region calls and 15 graph breaks per step, measured on the eager step compiled whole; the
functional step is one region, its backward fused with its forward (benchmarks/README.md, "Compiled updates").

What it does not capture is refused before training (:func:`check_supported`): gSDE (its exploration matrix is
resampled through ``torch.distributions`` at every step) and optimisers other than Adam and AdamW.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, NamedTuple

import torch as th
from stable_baselines3.common import preprocessing
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch import nn
from torch.func import functional_call, grad_and_value, vjp
from torch.optim.adam import adam

from sb3_vsimba.augmentations import shift_images
from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.distributional import edge_mass
from sb3_vsimba.errors import InvalidValueError
from sb3_vsimba.policies import squashed_gaussian
from sb3_vsimba.torch_layers import VSimbaEncoder

if TYPE_CHECKING:
    from sb3_vsimba.vsimba_sac import VSimbaSAC

#: ``torch.compile`` keyword arguments of the captured step (``TORCH_COMPILE_OVERRIDE_BACKENDS`` can override the
#: backend).
COMPILE_KWARGS: dict[str, Any] = dict(backend="inductor", fullgraph=True, dynamic=False)
#: Gradient steps run compiled before the CUDA graph is recorded (the first compiles, the second settles memory).
CUDA_GRAPH_WARMUP = 2


def check_compile(value: Any) -> bool | str:
    """``VSimbaSAC``'s ``compile``: ``False``, ``True`` or ``"update"``; anything else is refused.

    :param value: what was passed
    :return: the setting
    """
    if isinstance(value, bool) or value == "update":
        return value
    raise InvalidValueError(
        f"compile must be False (eager), True (the networks compiled) or 'update' (the whole gradient step "
        f"compiled), got {value!r}"
    )


def check_supported(model: VSimbaSAC) -> None:
    """Refuse, naming the fix, what the captured step does not compute as the eager step does.

    :param model: the model whose update would be captured
    """
    fix = "use compile=True (the networks compiled, the step eager) or compile=False"
    if model.use_sde:
        raise InvalidValueError(
            f"VSimbaSAC(compile='update') does not capture gSDE (use_sde=True): its exploration matrix is resampled "
            f"through torch.distributions at every gradient step. Pass use_sde=False, or {fix}."
        )
    optimizers = [model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    for optimizer in optimizers:
        if optimizer is not None and type(optimizer) not in (th.optim.Adam, th.optim.AdamW):
            raise InvalidValueError(
                f"VSimbaSAC(compile='update') steps the optimisers inside the captured step with the Adam(W) kernels, "
                f"but this model has a {type(optimizer).__name__}: pass "
                f"policy_kwargs=dict(optimizer_class=th.optim.AdamW) (the paper's) or Adam, or {fix}."
            )
        if optimizer is not None and any(group.get("differentiable") for group in optimizer.param_groups):
            raise InvalidValueError(
                f"VSimbaSAC(compile='update') cannot step an optimiser with differentiable=True: {fix}."
            )


class _Root(nn.Module):
    """The policy under one root, so that one ``functional_call`` swaps in any of its parameters for a call of any
    function of its modules (the methods of the actor and critic, not only ``forward``)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, function: Callable[..., Any], *args: Any) -> Any:
        return function(*args)


class _GroupState(NamedTuple):
    """An optimiser param group's parameter names and its own state tensors, for the step inside the graph."""

    params: list[str]
    exp_avgs: list[th.Tensor]
    exp_avg_sqs: list[th.Tensor]
    max_exp_avg_sqs: list[th.Tensor]
    steps: list[th.Tensor]


class _Values(NamedTuple):
    """The model's values that the step reads and a user may change between ``train()`` calls, as tensors refilled at
    every call: a CUDA graph would replay a Python number, or a tensor replaced since, as it was recorded."""

    tau: th.Tensor
    target_entropy: th.Tensor
    #: The discount of batches without n-step ``discounts``.
    gamma: th.Tensor
    #: A fixed temperature (``ent_coef_tensor``, copied).
    ent_coef: th.Tensor


class _Draws(NamedTuple):
    """The random numbers of one gradient step, in the order the eager step draws them."""

    obs_shifts: dict[str, th.Tensor]
    next_obs_shifts: dict[str, th.Tensor]
    actor_noise: th.Tensor
    target_noise: th.Tensor


class CapturedUpdate:
    """One gradient step of a :class:`~sb3_vsimba.vsimba_sac.VSimbaSAC` (its ``_train_steps`` loop body) as one
    compiled function, with the optimisers stepped inside it (module docstring).

    :param model: the model; its policy, optimisers and temperature are used (and updated) in place
    :param log_keys: the logged scalars, in the order the returned row holds them (``train()``'s keys)
    """

    def __init__(self, model: VSimbaSAC, log_keys: list[str]):
        check_supported(model)
        # SB3's preprocessing of Dict observations asks of each key's space whether it holds images; the answer is a
        # constant of the space, which the compiler would otherwise trace as a NumPy computation and branch on.
        th.compiler.assume_constant_result(preprocessing.is_image_space)
        self.model = model
        self.log_keys = list(log_keys)
        self._root = _Root(model.policy)
        names = {id(p): name for name, p in self._root.named_parameters()}
        self._encoder_names = [names[id(p)] for p in model.critic.features_extractor.parameters()]
        self._q_names = [names[id(p)] for p in model.critic.q_networks.parameters()]
        self._target_names = [names[id(p)] for p in model.critic_target.parameters()]
        self._actor_names = [names[id(p)] for p in model.policy.actor_parameters()]
        self._names = names
        self._params = dict(self._root.named_parameters())
        self._device = model.device
        #: Replay the step as a CUDA graph (on CUDA devices).
        self.use_graph = self._device.type == "cuda"
        self._step = th.compile(self._gradient_step, **COMPILE_KWARGS)
        self._static: tuple[ReplayBufferSamples, _Draws] | None = None
        self._layout: tuple[Any, ...] = ()
        self._encoder_chunks = 1
        self._lrs: list[list[th.Tensor]] = []
        dtype = next(model.actor.parameters()).dtype
        self._values = _Values(*(th.zeros((), dtype=dtype, device=self._device) for _ in _Values._fields))
        #: The values last filled into ``_values`` and ``_lrs``, in :meth:`set_values`'s order.
        self._filled: list[float] = []
        self._graphs: dict[tuple[Any, ...], tuple[th.cuda.CUDAGraph, th.Tensor]] = {}
        self._graph_addresses: list[int] = []
        self._graph_pool: Any = None
        self._capture_stream: Any = None
        self._runs: dict[tuple[Any, ...], int] = {}
        self._inputs: tuple[list[list[_GroupState]], tuple[Any, ...], tuple[Any, ...]] = ([], (), ())
        self._check_addresses = True
        self._graph_failed = False

    # ------------------------------------------------------------------------------------------- inputs

    def _optimizers(self) -> list[th.optim.Optimizer]:
        model = self.model
        optimizers = [model.actor.optimizer, model.critic.optimizer]
        return optimizers + ([model.ent_coef_optimizer] if model.ent_coef_optimizer is not None else [])

    def _group_states(self) -> list[list[_GroupState]]:
        """Each optimiser's param groups with their state tensors, initialised as ``optimizer.step()`` would (the
        same dtypes, so that eager steps can follow captured ones), the step counts on the parameters' device.

        The param groups stay as the user built them, ``capturable`` included (they are saved with the model, and
        eager Adam refuses ``capturable=True`` on a CPU): the step reads the counts on the device, as a CUDA graph
        must, with the functional Adam in its capturable form, and eager Adam takes them there too."""
        states = []
        for optimizer in self._optimizers():
            groups = []
            for group in optimizer.param_groups:
                for p in group["params"]:
                    param_state = optimizer.state[p]
                    if not param_state:
                        param_state.update(_initial_state(p, group))
                    elif param_state["step"].device != p.device:  # a non-capturable group's count, on the host
                        param_state["step"] = param_state["step"].to(p.device)
                state = [optimizer.state[p] for p in group["params"]]
                groups.append(
                    _GroupState(
                        [self._names.get(id(p), "log_ent_coef") for p in group["params"]],
                        [s["exp_avg"] for s in state],
                        [s["exp_avg_sq"] for s in state],
                        [s["max_exp_avg_sq"] for s in state] if group["amsgrad"] else [],
                        [s["step"] for s in state],
                    )
                )
            states.append(groups)
        return states

    def _configs(self) -> tuple[tuple[tuple[Any, ...], ...], ...]:
        """The param groups' hyperparameters other than the learning rate (constants of the compiled step)."""
        return tuple(
            tuple(
                (
                    float(group["betas"][0]),
                    float(group["betas"][1]),
                    float(group["weight_decay"]),
                    float(group["eps"]),
                    bool(group["amsgrad"]),
                    bool(group["maximize"]),
                    isinstance(optimizer, th.optim.AdamW) or bool(group.get("decoupled_weight_decay", False)),
                    bool(group.get("fused")),
                )
                for group in optimizer.param_groups
            )
            for optimizer in self._optimizers()
        )

    def set_values(self) -> None:
        """Copy the param groups' learning rates (set by SB3's schedule) and the model's values of :class:`_Values`
        into the step's tensors, at every ``train()`` call: no recompilation, no host read, and a fill only where the
        value changed since the last (a fixed ``ent_coef`` is copied each time: it is a tensor)."""
        model, values = self.model, self._values
        optimizers = self._optimizers()
        if [len(o.param_groups) for o in optimizers] != [len(lrs) for lrs in self._lrs]:
            self._lrs = [
                [th.zeros((), device=self._device) for _ in optimizer.param_groups] for optimizer in optimizers
            ]
            self._filled = []
        tensors = [values.tau, values.target_entropy, values.gamma, *(lr for lrs in self._lrs for lr in lrs)]
        wanted = [float(model.tau), float(model.target_entropy), float(model.gamma)]
        wanted += [float(group["lr"]) for optimizer in optimizers for group in optimizer.param_groups]
        for index, (tensor, value) in enumerate(zip(tensors, wanted, strict=True)):
            if index >= len(self._filled) or self._filled[index] != value:
                tensor.fill_(value)
        self._filled = wanted
        if model.log_ent_coef is None:
            values.ent_coef.copy_(model.ent_coef_tensor)

    def _load(self, data: ReplayBufferSamples) -> tuple[ReplayBufferSamples, _Draws]:
        """The batch in the static input buffers, and this step's random numbers drawn into theirs, by the calls and
        in the order of the eager step (:func:`~sb3_vsimba.augmentations.random_shift` for the observations, then
        the next observations, per image key; the actor's noise; the target's)."""
        layout = ([t.shape for t in _flatten(data)], self.model.image_pad > 0)
        if self._static is None or layout != self._layout:
            # Another batch size compiles (and records) its own step, once; image_pad=0 draws no shifts.
            self._static, self._layout = self._allocate(data), layout
            self._encoder_chunks = self._chunks(data.observations)
        batch, draws = self._static
        for static, value in zip(_flatten(batch), _flatten(data), strict=True):
            if value.data_ptr() != static.data_ptr():  # the buffer may have gathered the frames into it already
                static.copy_(value, non_blocking=True)
        pad = self.model.image_pad
        for shifts in (draws.obs_shifts, draws.next_obs_shifts):
            for offsets in shifts.values():
                offsets.random_(0, 2 * pad + 1)
        draws.actor_noise.normal_()
        draws.target_noise.normal_()
        return batch, draws

    def _allocate(self, data: ReplayBufferSamples) -> tuple[ReplayBufferSamples, _Draws]:
        def empty(value: Any) -> Any:
            if isinstance(value, dict):
                return {key: empty(v) for key, v in value.items()}
            return None if value is None else th.empty_like(value, memory_format=th.contiguous_format)

        batch = ReplayBufferSamples(*(empty(value) for value in data))

        def shifts(observations: th.Tensor | dict[str, th.Tensor]) -> dict[str, th.Tensor]:
            images = observations if isinstance(observations, dict) else {"": observations}
            if self.model.image_pad <= 0:
                return {}
            size = (data.actions.shape[0], 2)
            return {k: th.empty(size, dtype=th.long, device=self._device) for k, v in images.items() if v.dim() == 4}

        # The eager step draws its noise like the actor's means: in the actor's dtype.
        noise = th.empty_like(data.actions, dtype=next(self.model.actor.parameters()).dtype)
        draws = _Draws(shifts(data.observations), shifts(data.next_observations), noise, th.empty_like(noise))
        return batch, draws

    def _chunks(self, observations: Any) -> int:
        """Equal batch chunks for the critic's encoder: where the eager encoder runs in chunks (on a CPU,
        ``VSimbaEncoder.cpu_chunk_bytes``: maps small enough for the allocator to recycle instead of mapping fresh
        pages at every call), chunks of at most half its size (the faster of the two sizes measured,
        benchmarks/README.md); else 1."""
        extractor = self.model.critic.features_extractor
        encoders = getattr(extractor, "encoders", {"": extractor})
        images = observations if isinstance(observations, dict) else {"": observations}
        batch = next(_flatten(observations)).shape[0]
        sizes = [
            encoder._chunk_size(images[key])
            for key, encoder in encoders.items()
            if isinstance(encoder, VSimbaEncoder) and key in images
        ]
        return max([1] + [-(-batch // max(1, size // 2)) for size in sizes if size < batch])

    def modules_replaced(self) -> None:
        """After a module of the policy was replaced in place (the guards' switch of an input normalisation, after
        ``set_env`` or ``load``): trace and record the step anew, which would otherwise go on computing the old one."""
        use_graph = self.use_graph
        self.__init__(self.model, self.log_keys)  # type: ignore[misc]
        self.use_graph = use_graph

    def static_observations(self) -> tuple[Any, Any] | None:
        """The static buffers of the observations and next observations (for a replay buffer that gathers into
        them), ``None`` before the first step."""
        return None if self._static is None else (self._static[0].observations, self._static[0].next_observations)

    # ------------------------------------------------------------------------------------------- running

    def train_steps(self, gradient_steps: int, batch_size: int) -> list[th.Tensor]:
        """The gradient steps of one ``train()`` call, on batches from the model's ``replay_batches``.

        :param gradient_steps: gradient steps
        :param batch_size: transitions per batch
        :return: per step, the logged scalars (``log_keys``) as one tensor
        """
        model = self.model
        self._prepare()
        with self._gathering(gradient_steps):
            batches = model.replay_batches(gradient_steps, batch_size, env=model._sampling_env())
            return [self(next(batches), step % model.target_update_interval == 0) for step in range(gradient_steps)]

    def _prepare(self) -> None:
        """What the steps of a ``train()`` call share, gathered once per call (between calls they may change, within
        one nothing but the steps themselves touches them): the learning rates and values (:meth:`set_values`), the
        optimisers' state tensors and settings, the constants of the trace; and the addresses that the CUDA graphs
        read, checked at the call's first step (after the static buffers are allocated, if they are)."""
        self.set_values()
        self._inputs = (self._group_states(), self._configs(), self._constants())
        self._check_addresses = True

    def _gathering(self, gradient_steps: int) -> contextlib.AbstractContextManager[None]:
        """Frames stored as tensors are gathered straight into the static observation buffers (no copy of the
        pixels), unless a background thread prefetches the batches of this ``train()`` call (``prefetch`` with two
        gradient steps or more), which would write them during the step.

        :param gradient_steps: the gradient steps of the call
        """
        buffer, static = self.model.replay_buffer, self.static_observations()
        if (
            isinstance(buffer, FrameStackReplayBuffer)
            and static is not None
            and not self.model.prefetches(gradient_steps)
        ):
            return buffer.gathering_into(*static)
        return contextlib.nullcontext()

    def __call__(self, data: ReplayBufferSamples, update_target: bool) -> th.Tensor:
        """Run one gradient step on ``data``, within :meth:`train_steps` (or after :meth:`_prepare`).

        :param data: the replay batch
        :param update_target: lerp the target head this step (``target_update_interval``)
        :return: the logged scalars of the step, ``(len(log_keys),)``, in ``log_keys`` order
        """
        batch, draws = self._load(data)
        states, configs, constants = self._inputs
        args = (
            self._params,
            self.model.log_ent_coef,
            states,
            configs,
            batch,
            draws,
            self._lrs,
            self._values,
            constants,
            update_target,
        )
        if self.use_graph and not self._graph_failed:
            return self._replay(args)
        with th.no_grad():
            return self._step(*args)

    def _constants(self) -> tuple[Any, ...]:
        """The Python values of the model that the traced step reads as constants (a change traces and records it
        anew): the augmentation's pad and the tanh correction's epsilon."""
        return self.model.image_pad, self.model.actor.action_dist.epsilon

    def _replay(self, args: tuple[Any, ...]) -> th.Tensor:
        """The CUDA path: after ``CUDA_GRAPH_WARMUP`` compiled runs of a variant of the step (the optimisers'
        hyperparameters, the constants of :meth:`_constants` and whether the target is updated), record it as a CUDA
        graph over the static tensors and replay it from then on. New static buffers or optimiser state tensors
        (``optimizer.load_state_dict``) are at other addresses than the graphs read: the graphs are then recorded
        again, after warm-up runs (which compile what the new tensors need compiled, outside the recording)."""
        if self._check_addresses:
            self._check_addresses = False
            addresses = [t.data_ptr() for t in _flatten(args)]
            if addresses != self._graph_addresses:
                self._graphs.clear()
                self._runs.clear()
                self._graph_addresses = addresses
        variant = args[3], args[-2], args[-1]
        if variant not in self._graphs:
            self._runs[variant] = self._runs.get(variant, 0) + 1
            if self._runs[variant] <= CUDA_GRAPH_WARMUP:
                with th.no_grad():
                    return self._step(*args)
            self.model.wait_for_prefetch()  # no sampling beside the recording
            try:
                self._graphs[variant] = self._record(args)
            except Exception as error:  # capture fails in several ways where an op cannot be recorded
                self._graph_failed = True
                warnings.warn(
                    f"VSimbaSAC(compile='update'): the gradient step could not be recorded as a CUDA graph "
                    f"({type(error).__name__}: {(str(error).splitlines() or [''])[0]}); it runs compiled without one.",
                    stacklevel=4,
                )
                with th.no_grad():
                    return self._step(*args)
        graph, output = self._graphs[variant]
        graph.replay()
        return output.clone()

    def _record(self, args: tuple[Any, ...]) -> tuple[th.cuda.CUDAGraph, th.Tensor]:
        """Record the compiled step as a CUDA graph (nothing runs yet); the graphs share one memory pool, as they
        never run at the same time. The capture refuses what cannot be recorded in this thread only
        (``capture_error_mode="thread_local"``); the prefetch thread, which :meth:`_replay` waits for, makes no call
        during it."""
        if self._graph_pool is None:
            self._graph_pool, self._capture_stream = th.cuda.graph_pool_handle(), th.cuda.Stream(self._device)
        graph = th.cuda.CUDAGraph()
        # The outer context gives the caller's stream back also where the capture fails to end (torch.cuda.graph
        # then leaves its own stream current).
        with th.cuda.stream(self._capture_stream), th.no_grad():
            capture = th.cuda.graph(
                graph, pool=self._graph_pool, stream=self._capture_stream, capture_error_mode="thread_local"
            )
            with capture:
                output = self._step(*args)
        return graph, output

    # ------------------------------------------------------------------------------------------- the step

    def _call(self, params: dict[str, th.Tensor], function: Callable[..., Any], *args: Any) -> Any:
        """``function(*args)`` with the policy's parameters taken from ``params``."""
        return functional_call(self._root, params, (function, *args))

    def _gradient_step(
        self,
        params: dict[str, th.Tensor],
        log_ent_coef: th.Tensor | None,
        states: list[list[_GroupState]],
        configs: tuple[tuple[tuple[Any, ...], ...], ...],
        batch: ReplayBufferSamples,
        draws: _Draws,
        lrs: list[list[th.Tensor]],
        values: _Values,
        constants: tuple[Any, ...],
        update_target: bool,
    ) -> th.Tensor:
        """The eager step of ``VSimbaSAC._train_steps``, functionally: the same losses in the same order, the
        optimisers stepped in place. What it reads of the model beyond its modules comes in ``values`` (tensors) and
        ``constants`` (:meth:`_constants`), so that a CUDA graph of it replays what eager mode would compute."""
        pad, epsilon = constants
        model = self.model
        policy, critic, actor = model.policy, model.critic, model.actor
        q_networks = critic.q_networks
        encoder = critic.features_extractor
        observations = _augment(batch.observations, draws.obs_shifts, pad)
        next_observations = _augment(batch.next_observations, draws.next_obs_shifts, pad)
        discounts = batch.discounts if batch.discounts is not None else values.gamma.expand_as(batch.rewards)

        encoder_params = {name: params[name] for name in self._encoder_names}

        def encode(p: dict[str, th.Tensor], obs: Any) -> th.Tensor:
            parts = [
                self._call({**params, **p}, critic.extract_features, part, encoder) for part in _split(obs, chunks)
            ]
            return th.cat(parts) if len(parts) > 1 else parts[0]

        chunks = self._encoder_chunks
        features, encoder_vjp = vjp(lambda p: encode(p, observations), encoder_params)
        next_features = encode({}, next_observations)

        # 1. Actor, on detached features (or its own encoder's).
        actor_alpha = alpha = th.exp(log_ent_coef) if log_ent_coef is not None else values.ent_coef

        def actor_loss(actor_params: dict[str, th.Tensor]) -> tuple[th.Tensor, tuple[th.Tensor, th.Tensor]]:
            current = {**params, **actor_params}
            actor_features = self._call(current, policy.actor_features, observations, features)
            mean, log_std = self._call(current, actor.dist_params, actor._own(actor_features))
            actions, log_prob = squashed_gaussian(mean, log_std, draws.actor_noise, epsilon)
            q_pi = self._call(current, q_networks.q_values, features, actions).min(dim=0).values
            return (actor_alpha * log_prob - q_pi).mean(), (log_prob, q_pi)

        actor_params = {name: params[name] for name in self._actor_names}
        actor_grads, (actor_loss_value, (log_prob, q_pi)) = grad_and_value(actor_loss, has_aux=True)(actor_params)
        self._adam(0, actor_grads, params, states, configs, lrs)

        # 2. Temperature: alpha * (H - H_target), the entropy a constant. d/d log_alpha = alpha * (H - H_target).
        entropy = -log_prob.mean()
        logs = {}
        if log_ent_coef is not None and model.ent_coef_optimizer is not None:
            gradient = th.exp(log_ent_coef) * (entropy - values.target_entropy)  # of the loss, its sum
            self._adam(2, {"log_ent_coef": gradient}, {"log_ent_coef": log_ent_coef}, states, configs, lrs)
            logs["ent_coef_loss"] = gradient.sum()
            alpha = th.exp(log_ent_coef)

        # 3. Critic and encoder, towards the target of the new actor and temperature.
        next_actor_features = self._call(params, policy.actor_features, next_observations, next_features)
        mean, log_std = self._call(params, actor.dist_params, actor._own(next_actor_features))
        next_actions, next_log_prob = squashed_gaussian(mean, log_std, draws.target_noise, epsilon)
        sampled = (next_actions, next_log_prob)
        target = self._call(
            params, model._critic_target, next_features, batch.rewards, discounts, batch.dones, alpha, None, sampled
        )

        def critic_loss(q_params: dict[str, th.Tensor], critic_features: th.Tensor) -> th.Tensor:
            return self._call({**params, **q_params}, model._critic_loss_to, critic_features, batch.actions, target)

        q_params = {name: params[name] for name in self._q_names}
        (q_grads, feature_grads), critic_loss_value = grad_and_value(critic_loss, argnums=(0, 1))(q_params, features)
        (encoder_grads,) = encoder_vjp(feature_grads)
        self._adam(1, {**encoder_grads, **q_grads}, params, states, configs, lrs)

        # 4. Target critic head.
        if update_target:
            targets = [params[name] for name in self._target_names]
            # A weight per tensor: a tensor given as the one Scalar weight would be read to the host.
            th._foreach_lerp_(targets, [params[name] for name in self._q_names], [values.tau] * len(targets))

        logs.update(
            actor_loss=actor_loss_value,
            critic_loss=critic_loss_value,
            ent_coef=actor_alpha.reshape(()),
            entropy=entropy,
            q_mean=q_pi.mean(),
        )
        if q_networks.categorical:
            logs["target_clip_fraction"] = edge_mass(target)
        return th.stack([logs[key].reshape(()) for key in self.log_keys])

    def _adam(
        self,
        index: int,
        grads: dict[str, th.Tensor],
        params: dict[str, th.Tensor],
        states: list[list[_GroupState]],
        configs: tuple[tuple[tuple[Any, ...], ...], ...],
        lrs: list[list[th.Tensor]],
    ) -> None:
        """Optimiser ``index``'s step on its own state: the fused kernel of a fused group (:func:`fused_adam`), else
        torch.optim's functional Adam in its capturable form (no host reads), which the compiler fuses."""
        for state, config, lr in zip(states[index], configs[index], lrs[index], strict=True):
            beta1, beta2, weight_decay, eps, amsgrad, maximize, decoupled, fused = config
            tensors = (
                [params[name] for name in state.params],
                [grads[name] for name in state.params],
                state.exp_avgs,
                state.exp_avg_sqs,
                state.max_exp_avg_sqs,
                state.steps,
            )
            if fused:
                fused_adam(*tensors, lr, [beta1, beta2, weight_decay, eps], [amsgrad, maximize, decoupled])
                continue
            adam(
                *tensors,
                foreach=True,
                capturable=True,
                amsgrad=amsgrad,
                beta1=beta1,
                beta2=beta2,
                lr=lr,
                weight_decay=weight_decay,
                eps=eps,
                maximize=maximize,
                decoupled_weight_decay=decoupled,
            )


@th.library.custom_op(
    "sb3_vsimba::fused_adam", mutates_args=("params", "exp_avgs", "exp_avg_sqs", "max_exp_avg_sqs", "steps")
)
def fused_adam(
    params: list[th.Tensor],
    grads: list[th.Tensor],
    exp_avgs: list[th.Tensor],
    exp_avg_sqs: list[th.Tensor],
    max_exp_avg_sqs: list[th.Tensor],
    steps: list[th.Tensor],
    lr: th.Tensor,
    hyperparameters: list[float],
    flags: list[bool],
) -> None:
    """The step of a fused Adam(W) (``torch.optim``'s ``_fused_adam``: the step counts, then one fused kernel), as an
    operator the compiler calls in place. Written as a custom operator because the compiler traces neither
    ``torch.optim``'s fused path (disabled for it) nor the fused kernel with a tensor learning rate (no meta
    kernel); in the graph it is the eager kernel, so the update is the eager optimiser's, at its speed (on a CPU
    the compiler's own code for the functional Adam took about 150 ms per step on this CPU, the fused kernel a few).

    :param hyperparameters: ``[beta1, beta2, weight_decay, eps]``
    :param flags: ``[amsgrad, maximize, decoupled_weight_decay]``
    """
    beta1, beta2, weight_decay, eps = hyperparameters
    amsgrad, maximize, decoupled = flags
    # The fused kernel reads a parameter, its gradient and its moments element by element in memory order: a gradient
    # laid out otherwise (a channels-last convolution weight's, from torch.func) is copied into the parameter's layout.
    grads = [g if g.stride() == p.stride() else th.empty_like(p).copy_(g) for p, g in zip(params, grads, strict=True)]
    th._foreach_add_(steps, 1)
    kernel = th._fused_adamw_ if decoupled else th._fused_adam_
    kernel(
        params,
        grads,
        exp_avgs,
        exp_avg_sqs,
        max_exp_avg_sqs,
        steps,
        amsgrad=amsgrad,
        lr=lr,
        beta1=beta1,
        beta2=beta2,
        weight_decay=weight_decay,
        eps=eps,
        maximize=maximize,
        grad_scale=None,
        found_inf=None,
    )


@fused_adam.register_fake
def _fused_adam_fake(*args: Any) -> None:
    """Nothing to infer: the operator only updates its arguments in place."""


def _initial_state(param: th.Tensor, group: dict[str, Any]) -> dict[str, th.Tensor]:
    """The state ``torch.optim.Adam._init_group`` gives a parameter at its first step, the step count on the
    parameter's device (where a capturable or fused group keeps it; another keeps it on the host)."""
    state = {
        "step": th.zeros((), dtype=th.float32 if group["fused"] else _scalar_dtype(), device=param.device),
        "exp_avg": th.zeros_like(param, memory_format=th.preserve_format),
        "exp_avg_sq": th.zeros_like(param, memory_format=th.preserve_format),
    }
    if group["amsgrad"]:
        state["max_exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
    return state


def _augment(observations: Any, shifts: dict[str, th.Tensor], pad: int) -> Any:
    """The random shift of the eager step, with the offsets drawn into ``shifts`` (in ``[0, 2 * pad]``, per key)."""
    if isinstance(observations, dict):
        return {k: shift_images(v, shifts[k] - pad) if k in shifts else v for k, v in observations.items()}
    return shift_images(observations, shifts[""] - pad) if "" in shifts else observations


def _scalar_dtype() -> th.dtype:
    """The dtype of a non-fused Adam's step counts (``torch.optim``'s ``_get_scalar_dtype``)."""
    return th.float64 if th.get_default_dtype() == th.float64 else th.float32


def _split(observations: Any, chunks: int) -> list[Any]:
    """``chunks`` nearly equal parts of an observation batch (a tensor, or a dict of tensors split alike)."""
    if chunks == 1:
        return [observations]
    if isinstance(observations, dict):
        parts = {key: th.tensor_split(value, chunks) for key, value in observations.items()}
        return [{key: part[i] for key, part in parts.items()} for i in range(chunks)]
    return list(th.tensor_split(observations, chunks))


def _flatten(value: Any) -> Iterator[th.Tensor]:
    """The tensors of nested tuples, lists and dicts, in order."""
    if isinstance(value, th.Tensor):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _flatten(item)
    elif isinstance(value, (tuple, list)):
        for item in value:
            yield from _flatten(item)
