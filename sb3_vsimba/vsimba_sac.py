"""VSimbaSAC: SB3's SAC with the V-Simba networks, categorical critic and update (paper, sections 3.3 and 4;
docs/recipe.md, Who trains what, Losses, Optimiser, Augmentation, n-step returns)."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnvWrapper, VecFrameStack, VecNormalize, unwrap_vec_wrapper
from torch.nn import functional as F

from sb3_vsimba.augmentations import random_shift
from sb3_vsimba.baselines import DrQv2Policy, ImpalaPolicy
from sb3_vsimba.buffers import FrameStackReplayBuffer, MemoryEfficientNStepReplayBuffer
from sb3_vsimba.diagnostics import feature_spread
from sb3_vsimba.distributional import categorical_loss, categorical_td_target, edge_mass
from sb3_vsimba.envs.registration import ENV_IDS
from sb3_vsimba.errors import InvalidValueError, check_auto_or_bool
from sb3_vsimba.pipeline import AUTO_OVERLAP, PipelineMixin
from sb3_vsimba.policies import (
    CnnPolicy,
    MlpPolicy,
    MultiInputPolicy,
    VSimbaActor,
    VSimbaCritic,
    VSimbaPolicy,
    VSimbaQNetworks,
)
from sb3_vsimba.torch_layers import AUTO_IMAGE_INPUT_NORMALIZATION
from sb3_vsimba.vec_env import RewardScaler, SamplingNormalizer, VecReturnScaling

SelfVSimbaSAC = TypeVar("SelfVSimbaSAC", bound="VSimbaSAC")

#: ``train/target_clip_fraction`` is averaged over this many updates before it is compared with the threshold.
TARGET_CLIP_WINDOW = 1_000
#: Share of the projected targets' mass on the edge atoms above which the support is said to clip.
TARGET_CLIP_WARNING = 0.1
#: ``train/feature_spread`` (the features' spread across a batch, relative to their size) below which the encoder is
#: said not to tell the observations apart.
FEATURE_SPREAD_WARNING = 1e-3


class VSimbaSAC(PipelineMixin, SAC):
    """Soft Actor-Critic with the V-Simba architecture (Kim et al., "V-Simba").

    The defaults are the paper's hyperparameters (Table 2; docs/recipe.md): AdamW with learning rate 1e-4 and weight
    decay 1e-2 on every parameter (log-temperature included), batch 256, a 1M buffer, ``tau = 5e-3``,
    3-step returns, one gradient step per environment step after 5,000 uniformly random steps, initial
    temperature 0.01, target entropy ``-|A| / 2`` and a single categorical critic.

    One gradient step (:meth:`train`), on one batch whose observations are randomly shifted (DrQ):

    1. actor: ``mean(alpha * log pi(a|s) - Q(s, a))`` on detached encoder features;
    2. temperature: ``alpha * (H - H_target)`` with the actor's entropy ``H`` as a constant;
    3. critic + encoder: cross-entropy to the C51-projected soft TD target, built with the *new* actor and
       temperature, the online encoder (no gradient) at ``s'`` and the target critic head;
    4. Polyak update of the target critic head.

    Differences from SB3's ``SAC`` that users can see: the temperature loss (SB3 uses
    ``-log_alpha * (log_pi + H_target)``), the update order (SB3 updates the critic before the actor),
    ``target_entropy="auto"`` means ``-|A| / 2``, and ``Dict`` observations fall back to
    1-step returns (SB3 has no n-step buffer for them).

    :param policy: ``"CnnPolicy"``, ``"MlpPolicy"``, ``"MultiInputPolicy"`` or a :class:`VSimbaPolicy` class
    :param env: the environment (or its gymnasium id)
    :param learning_rate: learning rate of all optimisers (1e-4), or a schedule
    :param buffer_size: replay capacity in transitions (1M)
    :param learning_starts: uniformly random steps before learning (5,000)
    :param batch_size: minibatch size (256)
    :param tau: Polyak coefficient of the target critic head (5e-3)
    :param gamma: discount; the paper sets it with :func:`sb3_vsimba.heuristic_discount` per suite
    :param train_freq: update the model every ``train_freq`` steps
    :param gradient_steps: gradient steps per update; -1 (SB3's "as many as agent steps collected", the default)
        gives one update per agent step for any number of envs, the paper's update-to-data ratio 1 (a positive
        value counts per vectorised step: with ``n`` envs, 1 would give a ratio of ``1 / n``)
    :param action_noise: optional exploration noise
    :param replay_buffer_class: replay buffer class (SB3's choice when ``None``)
    :param replay_buffer_kwargs: its keyword arguments
    :param optimize_memory_usage: store each observation once (SB3's memory-saving variant). With n-step returns
        on vector observations the buffer is :class:`~sb3_vsimba.buffers.MemoryEfficientNStepReplayBuffer`;
        frame-stacked images always get :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer`, which stores every
        frame once and handles time limits itself (the flag is then set to ``False``, and a
        ``handle_timeout_termination=False`` given with it is dropped with a warning, so that time-limit truncations
        still bootstrap). Elsewhere, as in SB3, it needs ``replay_buffer_kwargs=dict(handle_timeout_termination=False)``
        (refused without it) and ``Dict`` observations do not support it (refused); docs/guide/replay.md, "Which
        buffer", has every combination
    :param n_steps: TD steps (3)
    :param ent_coef: ``"auto_<init>"`` to learn the temperature from ``init`` (``"auto_0.01"``), or a float
    :param target_update_interval: gradient steps between target updates (1)
    :param target_entropy: ``"auto"`` for ``-|A| / 2``, or a float
    :param use_sde: explore with gSDE (generalised state-dependent exploration), as SB3's SAC; not the paper's
    :param sde_sample_freq: with gSDE, sample a new noise matrix every this many steps (-1: once per rollout)
    :param use_sde_at_warmup: with gSDE, explore with it instead of uniform actions before ``learning_starts``
    :param image_pad: random-shift range in pixels (4; 0 disables augmentation)
    :param reward_scaling: the paper's return-variance reward scaling (docs/recipe.md, Reward scaling; Table 1 (g)).
        ``"auto"`` (default): applied by the algorithm (:class:`~sb3_vsimba.vec_env.RewardScaler`, with this
        ``gamma``) unless the env already normalises rewards, i.e. its outermost ``VecNormalize`` has
        ``norm_reward=True`` (:class:`~sb3_vsimba.vec_env.VecReturnScaling`, as ``make_vsimba_env`` builds).
        ``True``: applied by the algorithm in any case (at sampling time it replaces a ``VecNormalize``'s reward
        normalisation, never adds to it). ``False``: the algorithm adds none (the env's own normalisation, if any,
        applies as in SB3's SAC). Rewards are stored raw and scaled when sampled; the statistics are saved with the
        model
    :param compile: compile the networks with ``torch.compile`` (through ``nn.Module.compile``, so parameter names
        and saved models are unchanged). Meant for GPUs; CPU timings against eager: benchmarks/README.md, "What
        makes (a) fast". Where ``torch.compile`` cannot run (no compiler toolchain,
        unsupported platform) a warning says so and the networks stay eager.
    :param overlap_env: run each update while the VecEnv's workers step (``step_async``, update, ``step_wait``;
        :class:`~sb3_vsimba.pipeline.PipelineMixin`): the update does not see the transition in flight, the rest is
        SB3's loop. ``"auto"``: on when the envs step in ``SubprocVecEnv`` workers, decided at each ``learn()``
        (off for a ``DummyVecEnv``, whose envs step in the main process, for rollouts counted in episodes and for a
        ``HerReplayBuffer``: :meth:`~sb3_vsimba.pipeline.PipelineMixin.overlaps_env_steps`); ``True`` / ``False``
        force it; see docs/guide/speed.md
    :param prefetch: sample the next replay batch of a ``train()`` call in a background thread while the current
        update runs (on CUDA on a side stream); bitwise the same batches. It helps when a call runs several gradient
        steps (``n_envs > 1`` with ``gradient_steps=-1``, or ``train_freq > 1``)
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: keyword arguments of the policy (see :class:`VSimbaPolicy`, ablation switches). Its
        ``input_normalization`` (``"auto"`` by default) is decided here for the image policies (``CnnPolicy``,
        ``MultiInputPolicy``): ``"channel"`` (the paper's port) when every env is one of the paper's ``vsimba/``
        envs, ``"frame"`` (keeps brightness, :class:`~sb3_vsimba.torch_layers.FrameLayerNorm`) otherwise; the
        decision is written into ``policy_kwargs`` and so saved with the model (docs/recipe.md, Encoder)
    :param verbose: verbosity level
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": CnnPolicy,
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        "DrQv2Policy": DrQv2Policy,
        "ImpalaPolicy": ImpalaPolicy,
    }
    policy: VSimbaPolicy
    actor: VSimbaActor
    critic: VSimbaCritic
    critic_target: VSimbaQNetworks

    def __init__(
        self,
        policy: str | type[VSimbaPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 5_000,
        batch_size: int = 256,
        tau: float = 5e-3,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = -1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 3,
        ent_coef: str | float = "auto_0.01",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        image_pad: int = 4,
        reward_scaling: bool | str = "auto",
        compile: bool = False,
        overlap_env: bool | Literal["auto"] = "auto",
        prefetch: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        self.image_pad = image_pad
        self.compile = compile
        self.overlap_env = check_auto_or_bool("overlap_env", overlap_env, AUTO_OVERLAP)
        self.prefetch = prefetch
        self.reward_scaling = check_auto_or_bool(
            "reward_scaling", reward_scaling, "scale unless the env already normalises rewards"
        )
        self.reward_scaler: RewardScaler | None = None
        self._target_clip_window = (0.0, 0)
        self._target_clip_warned = False
        self._feature_spread_checked = False
        if isinstance(env, str) and env.startswith("vsimba/"):
            # SB3 would gym.make the id as it is: single frames, raw rewards, gamma 0.99.
            warnings.warn(
                f"VSimbaSAC got the env id {env!r}: SB3 builds it without the paper's frame stack (3) and reward "
                "scaling, and gamma stays as passed. For the paper's recipe use `venv, gamma = "
                f"make_vsimba_env({env!r})` and `VSimbaSAC(policy, venv, gamma=gamma)`.",
                stacklevel=2,
            )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self._input_normalization_reason = self._resolve_input_normalization()
        if _init_setup_model:
            self._setup_model()

    def _image_policy(self) -> bool:
        """Whether the policy has V-Simba image encoders, whose input normalisation ``"auto"`` leaves to the env."""
        policy_class = self.policy_class
        return isinstance(policy_class, type) and issubclass(policy_class, (CnnPolicy, MultiInputPolicy))

    def _uses_paper_envs(self) -> bool:
        """Whether every env of the VecEnv is one of the package's ``vsimba/`` envs (the paper's suites)."""
        if self.env is None:
            return False
        return all(spec is not None and spec.id in ENV_IDS for spec in self.env.get_attr("spec"))

    def _resolve_input_normalization(self) -> str | None:
        """Turn the image policies' ``input_normalization="auto"`` into a named normalisation in ``policy_kwargs``
        (so that ``save()`` keeps it), and say why.

        :return: why it was chosen, ``None`` when the user named it or the policy has no V-Simba image encoder
        """
        self.policy_kwargs = dict(self.policy_kwargs)  # not the caller's dict
        if not self._image_policy() or self.policy_kwargs.get("input_normalization", "auto") != "auto":
            return None
        if self._uses_paper_envs():
            self.policy_kwargs["input_normalization"] = "channel"
            return "the paper's envs (vsimba/ ids): the per-pixel channel LayerNorm of the paper's port"
        self.policy_kwargs["input_normalization"] = AUTO_IMAGE_INPUT_NORMALIZATION
        return (
            "not one of the paper's envs: the LayerNorm over the whole frame, which keeps brightness (a per-pixel "
            "channel LayerNorm maps gray, white and black pixels, and single-channel images, to one value)"
        )

    def _setup_model(self) -> None:
        if self.target_entropy == "auto":
            self.target_entropy = -0.5 * float(np.prod(self.action_space.shape))
        if self._image_policy() and "input_normalization" not in self.policy_kwargs:
            # Saved before the input normalisation was a choice: those models used the channel LayerNorm.
            self.policy_kwargs["input_normalization"] = "channel"
            self._input_normalization_reason = "a model saved before the choice existed, which used it"
        reason = getattr(self, "_input_normalization_reason", None)
        if reason is not None and self.verbose >= 1:
            print(
                f"VSimbaSAC: image input normalisation {self.policy_kwargs['input_normalization']!r} ({reason}); "
                "set policy_kwargs=dict(input_normalization=...) to choose."
            )
        scaling = self._vec_normalize_env
        if isinstance(scaling, VecReturnScaling) and not np.isclose(scaling.gamma, self.gamma):
            warnings.warn(
                f"VSimbaSAC(gamma={self.gamma}) but the env's VecReturnScaling discounts returns with "
                f"gamma={scaling.gamma} (the paper uses one discount for both, heuristic_discount of the episode "
                "length): pass `gamma=gamma` from `venv, gamma = make_vsimba_env(...)`.",
                stacklevel=3,
            )
        if isinstance(self.observation_space, spaces.Dict) and self.replay_buffer_class is None and self.n_steps > 1:
            warnings.warn(
                f"SB3 has no n-step replay buffer for Dict observations: using 1-step returns instead of "
                f"n_steps={self.n_steps}.",
                stacklevel=2,
            )
            self.n_steps = 1
        n_stack = self._frame_stack_size()
        self._check_memory_optimization(n_stack)
        if self.replay_buffer_class is None and n_stack is not None:
            self.replay_buffer_class = FrameStackReplayBuffer
            self.replay_buffer_kwargs = {
                "n_stack": n_stack,
                "n_steps": self.n_steps,
                "gamma": self.gamma,
                "storage_device": "auto",  # frames in GPU memory when they fit there (docs/guide/speed.md)
                **self.replay_buffer_kwargs,
            }
            # It stores every frame once already: what optimize_memory_usage asks for, with timeouts and n-steps.
            self.optimize_memory_usage = False
        elif (
            self.replay_buffer_class is None
            and self.optimize_memory_usage
            and self.n_steps > 1
            and not isinstance(self.observation_space, spaces.Dict)
        ):
            # SB3's NStepReplayBuffer refuses optimize_memory_usage; this subclass supports it.
            self.replay_buffer_class = MemoryEfficientNStepReplayBuffer
            self.replay_buffer_kwargs = {"n_steps": self.n_steps, "gamma": self.gamma, **self.replay_buffer_kwargs}
        with warnings.catch_warnings():
            if "n_steps" in self.replay_buffer_kwargs:
                # The buffer gets n_steps explicitly (ours, or SB3's NStepReplayBuffer restored by load()).
                warnings.filterwarnings("ignore", message=".*n_steps=.* is ignored because a custom")
            super()._setup_model()
        self._configure_reward_scaling()
        if self.ent_coef_optimizer is not None:
            # The paper optimises the temperature like every other parameter (AdamW, weight decay included).
            self.ent_coef_optimizer = self.policy.optimizer_class(
                [self.log_ent_coef], lr=self.lr_schedule(1), **self.policy.optimizer_kwargs
            )  # type: ignore[call-arg]
        if self.compile:
            self._compile_networks()

    def _configure_reward_scaling(self) -> None:
        """Decide, for the current env, whether the algorithm scales the rewards (``reward_scaling``), keeping the
        statistics of a loaded model; at ``verbose >= 1`` say what was decided."""
        if self.env is None:
            return  # loaded without an env: decided by set_env()
        vec_normalize = self._vec_normalize_env
        env_scales = vec_normalize is not None and bool(vec_normalize.norm_reward)
        self._refuse_nested_reward_normalization()
        wanted = self.reward_scaling is True or (self.reward_scaling == "auto" and not env_scales)
        if not wanted:
            if self.reward_scaler is not None:
                warnings.warn(
                    f"This model scaled its rewards itself (scale {self.reward_scaler.reward_scale:.4g}); with "
                    f"reward_scaling={self.reward_scaling!r} and this env "
                    f"({type(vec_normalize).__name__ if env_scales else 'raw rewards'}) it no longer does.",
                    stacklevel=3,
                )
            self.reward_scaler = None
            if self.verbose >= 1:
                reason = (
                    f"the env's {type(vec_normalize).__name__} normalises rewards"
                    if env_scales
                    else "reward_scaling=False: rewards stay raw"
                )
                print(f"VSimbaSAC: no reward scaling by the algorithm ({reason}).")
            return
        if self.reward_scaler is None:
            # On the paper's envs G restarts at every episode end (the paper, and VecReturnScaling's default); elsewhere
            # it restarts at terminations only, as the TD target bootstraps through time limits: on short
            # time-limited episodes a G cut at each truncation would measure a shorter horizon than the critic learns.
            self.reward_scaler = RewardScaler(
                self.n_envs,
                self.gamma,
                support_bound=self._support_bound(),
                restart_on_truncation=self._uses_paper_envs(),
            )
        else:
            self.reward_scaler.set_num_envs(self.n_envs)
        if self.verbose >= 1:
            print(
                f"VSimbaSAC: scaling rewards by the return-variance scale (gamma={self.reward_scaler.gamma}, support "
                f"bound {self.reward_scaler.support_bound}) at sampling time"
                + (f", instead of the env's {type(vec_normalize).__name__}" if env_scales else "")
                + "; reward_scaling=False turns it off."
            )

    def _support_bound(self) -> float:
        """How far the scaled returns may reach: the smaller distance from 0 to a bound of the critic's support (a
        one-sided support, e.g. ``v_max=0`` for all-negative rewards, uses its other bound); 5 for a scalar critic."""
        support = getattr(self.critic.q_networks, "support", None)
        if support is None or not self.critic.q_networks.categorical:
            return 5.0
        v_min, v_max = float(support[0]), float(support[-1])
        if not v_min <= 0.0 <= v_max or v_min == v_max:
            raise InvalidValueError(
                f"The critic's support [{v_min:g}, {v_max:g}] does not contain 0, so no reward scale fits returns "
                "into it: choose v_min <= 0 <= v_max in policy_kwargs, or turn the scaling off (reward_scaling=False)."
            )
        return min(abs(v) for v in (v_min, v_max) if v != 0.0)

    def _refuse_nested_reward_normalization(self) -> None:
        """SB3 reads raw rewards and observations from the outermost ``VecNormalize`` only (``get_original_reward``,
        ``get_original_obs``). One that normalises rewards below it hands already-scaled rewards to the replay buffer,
        refused when they are scaled again at sampling (by the outermost one or by the algorithm; with
        ``reward_scaling=False`` and an outermost one that leaves rewards alone they are scaled once, as in SB3's SAC).
        One that normalises observations below it hands the buffer observations normalised with the statistics of
        their collection, never normalised again: always refused."""
        env = self.env
        outer = self._vec_normalize_env
        scaled_again = bool(outer is not None and outer.norm_reward) or self.reward_scaling is not False
        while isinstance(env, VecEnvWrapper):
            if isinstance(env, VecNormalize) and env is not outer and env.norm_reward and scaled_again:
                raise InvalidValueError(
                    f"The env has a {type(env).__name__} with norm_reward=True below its outermost "
                    f"{type(outer).__name__}: its rewards would be scaled twice. Keep one VecNormalize that "
                    "normalises rewards, outermost (make_vsimba_env puts VecReturnScaling there), or pass "
                    "reward_scaling=False with an outermost VecNormalize that does not normalise rewards."
                )
            if isinstance(env, VecNormalize) and env is not outer and env.norm_obs:
                raise InvalidValueError(
                    f"The env has a {type(env).__name__} with norm_obs=True below its outermost "
                    f"{type(outer).__name__}: the replay buffer would store observations normalised with the "
                    "statistics of their collection, never normalised again at sampling. Make the VecNormalize with "
                    "norm_obs=True (and norm_reward=False) the outermost wrapper, without VecReturnScaling, and keep "
                    "reward_scaling='auto': the algorithm then scales the rewards."
                )
            env = env.venv

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self._configure_reward_scaling()

    def _sampling_env(self) -> VecNormalize | SamplingNormalizer | None:
        """What ``replay_buffer.sample(env=...)`` gets: the env's ``VecNormalize`` as in SB3, or, when the algorithm
        scales the rewards, a :class:`~sb3_vsimba.vec_env.SamplingNormalizer` with its scaler."""
        if self.reward_scaler is None:
            return self._vec_normalize_env
        return SamplingNormalizer(self._vec_normalize_env, self.reward_scaler)

    def sample_replay(self, batch_size: int) -> ReplayBufferSamples:
        """A replay batch as :meth:`train` samples it: observations normalised by the env's ``VecNormalize`` (if any)
        and rewards scaled with the current statistics.

        :param batch_size: number of transitions
        :return: the batch
        """
        if self.replay_buffer is None:
            raise ValueError("The model has no replay buffer yet: call learn() or load_replay_buffer() first")
        return self.replay_buffer.sample(batch_size, env=self._sampling_env())  # type: ignore[arg-type]

    def _compile_networks(self) -> None:
        """``torch.compile`` the encoder, the actor's trunk and the critic heads (online and target) in place, after
        checking on a tiny function that ``torch.compile`` works on this device; otherwise warn and stay eager."""
        try:
            probe = th.compile(lambda x: th.relu(x) * 2.0)
            probe(th.ones(8, device=self.device))
        except Exception as error:  # torch.compile fails in many ways where it is unsupported
            warnings.warn(
                f"VSimbaSAC(compile=True): torch.compile does not work on {self.device} here "
                f"({type(error).__name__}: {(str(error).splitlines() or [''])[0]}); the networks stay eager.",
                stacklevel=3,
            )
            return
        modules = [self.critic.features_extractor, self.actor.trunk, self.critic.q_networks, self.critic_target]
        if not self.policy.share_features_extractor:
            modules.append(self.actor.features_extractor)
        for module in modules:
            module.compile()

    def _check_memory_optimization(self, n_stack: int | None) -> None:
        """Keep time-limit bootstrapping under ``optimize_memory_usage`` where the buffer can, and refuse the flag with
        a message that names the fix where it cannot (docs/guide/replay.md, "Which buffer").

        SB3's memory-saving buffers cannot tell a truncated episode's last observation from the next episode's first,
        hence SB3's rule that the flag needs ``handle_timeout_termination=False``: time-limit truncations then end
        episodes without bootstrapping. Frame stacks get :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer`, which
        stores every frame once and handles time limits itself, so that rule's ``handle_timeout_termination=False``
        is dropped there (with a warning): every DMC episode ends at its time limit and would otherwise never
        bootstrap.

        :param n_stack: frames per observation of a ``VecFrameStack`` of images, else ``None``
        """
        if not self.optimize_memory_usage or self.replay_buffer_class is not None:
            return  # an explicit buffer class gets SB3's behaviour
        if n_stack is not None:
            if not self.replay_buffer_kwargs.get("handle_timeout_termination", True):
                warnings.warn(
                    "optimize_memory_usage=True on frame-stacked images: FrameStackReplayBuffer stores every frame "
                    "once and handles time limits itself, so replay_buffer_kwargs' handle_timeout_termination=False "
                    "(SB3's rule for its memory-saving buffer) is dropped and time-limit truncations bootstrap. To "
                    "treat them as terminations, pass handle_timeout_termination=False without optimize_memory_usage.",
                    stacklevel=3,
                )
                self.replay_buffer_kwargs = {
                    key: value
                    for key, value in self.replay_buffer_kwargs.items()
                    if key != "handle_timeout_termination"
                }
            return
        if isinstance(self.observation_space, spaces.Dict):
            raise InvalidValueError(
                "optimize_memory_usage=True: SB3's DictReplayBuffer, the buffer of Dict observations, does not support "
                "it. Pass optimize_memory_usage=False."
            )
        if self.replay_buffer_kwargs.get("handle_timeout_termination", True):
            raise InvalidValueError(
                "optimize_memory_usage=True stores each observation once, and that buffer (SB3's ReplayBuffer variant) "
                "cannot tell a time-limit truncation from the next episode's start. As in SB3, pass "
                "replay_buffer_kwargs=dict(handle_timeout_termination=False) with it (time-limit truncations then end "
                "episodes without bootstrapping), or keep optimize_memory_usage=False (truncations bootstrap); "
                "frame-stacked images (VecFrameStack) keep bootstrapping either way."
            )

    def _frame_stack_size(self) -> int | None:
        """Frames per observation when the env stacks image frames with SB3's ``VecFrameStack`` (or a subclass),
        else ``None``."""
        if self.env is None or not is_image_space(self.observation_space, normalized_image=True):
            return None
        stacker = unwrap_vec_wrapper(self.env, VecFrameStack)
        return None if stacker is None else stacker.stacked_obs.n_stack

    def _augment(self, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor | dict[str, th.Tensor]:
        """Random-shift every image of an observation batch (uint8, before any float conversion)."""
        if self.image_pad <= 0:
            return obs
        if isinstance(obs, dict):
            return {k: random_shift(v, self.image_pad) if v.dim() == 4 else v for k, v in obs.items()}
        return random_shift(obs, self.image_pad) if obs.dim() == 4 else obs

    def _critic_target(
        self,
        next_features: th.Tensor,
        rewards: th.Tensor,
        discounts: th.Tensor,
        dones: th.Tensor,
        alpha: th.Tensor,
        next_actor_features: th.Tensor | None = None,
    ) -> th.Tensor:
        """The soft TD target of the current actor and temperature and the target head (docs/recipe.md, Losses): the
        projected categorical distribution ``(B, n_atoms)``, or the scalar target ``(B, 1)`` of the MSE critic.
        ``next_actor_features`` are the actor's own encoder's (``share_features_extractor=False``), else
        ``next_features`` serve both."""
        q_networks = self.critic.q_networks
        actor_features = next_features if next_actor_features is None else next_actor_features
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob_from_features(actor_features)
            next_outputs = self.critic_target(next_features, next_actions)
            entropy_bonus = -alpha * next_log_prob.unsqueeze(-1)
            if q_networks.categorical:
                # Clipped double Q on distributions: the head with the lower expected value, per sample.
                lowest = self.critic_target.expected(next_outputs).argmin(dim=0)
                next_logits = next_outputs[lowest, th.arange(lowest.shape[0], device=lowest.device)]
                next_probs = F.softmax(next_logits, dim=-1)
                return categorical_td_target(rewards, discounts, dones, next_probs, entropy_bonus, q_networks.support)
            next_q = self.critic_target.expected(next_outputs).min(dim=0).values.unsqueeze(-1)
            return rewards + discounts * (1.0 - dones) * (next_q + entropy_bonus)

    def _critic_loss_to(self, features: th.Tensor, actions: th.Tensor, target: th.Tensor) -> th.Tensor:
        """The loss of every critic head, on encoder features, towards a fixed ``target`` of
        :meth:`_critic_target`: cross-entropy for
        the categorical critic, MSE for the scalar one, summed over the heads."""
        q_networks = self.critic.q_networks
        outputs = q_networks(features, actions)
        if q_networks.categorical:
            return th.stack([categorical_loss(logits, target) for logits in outputs]).sum()
        return th.stack([F.mse_loss(q, target) for q in outputs]).sum()

    def td_target(self, replay_data: ReplayBufferSamples, next_observations: PyTorchObs | None = None) -> th.Tensor:
        """The TD target of :meth:`train` for a replay batch, with the current actor, temperature and target head
        (docs/recipe.md, Losses): the projected categorical distribution ``(B, n_atoms)``, or the scalar target
        ``(B, 1)`` of the MSE critic. Computed without gradients; next actions are sampled from torch's global RNG.

        :param replay_data: a replay batch (rewards, discounts, dones and, by default, next observations)
        :param next_observations: the next observations as the target should see them (e.g. randomly shifted, as
            in training); ``None``: ``replay_data.next_observations`` as stored
        :return: the target, without gradient
        """
        next_obs = replay_data.next_observations if next_observations is None else next_observations
        with th.no_grad():
            next_features = self.critic.extract_features(next_obs, self.critic.features_extractor)
            next_actor_features = self.policy.actor_features(next_obs, next_features)
        return self._critic_target(
            next_features,
            replay_data.rewards,
            self._discounts(replay_data),
            replay_data.dones,
            self._ent_coef(),
            next_actor_features,
        )

    def critic_loss_to(self, observations: PyTorchObs, actions: th.Tensor, target: th.Tensor) -> th.Tensor:
        """The critic (and encoder) loss of :meth:`train` towards a fixed ``target`` of :meth:`td_target`;
        differentiable with respect to the encoder and the critic heads (e.g. for
        :func:`sb3_vsimba.diagnostics.sharpness`).

        :param observations: the observations as the loss should see them (e.g. randomly shifted)
        :param actions: the batch's actions
        :param target: from :meth:`td_target`
        :return: the scalar loss (summed over the critic heads)
        """
        features = self.critic.extract_features(observations, self.critic.features_extractor)
        return self._critic_loss_to(features, actions, target)

    def critic_loss(self, replay_data: ReplayBufferSamples, augment: bool = True) -> th.Tensor:
        """The critic (and encoder) loss of :meth:`train` on a replay batch, with the current networks and
        temperature: :meth:`critic_loss_to` towards :meth:`td_target`. It samples actions (and shifts) from
        torch's global RNG.

        :param replay_data: a batch from the replay buffer (e.g. :meth:`sample_replay`)
        :param augment: apply the random shift as in training
        :return: the scalar loss
        """
        prepare = self._augment if augment else (lambda obs: obs)
        observations, next_observations = prepare(replay_data.observations), prepare(replay_data.next_observations)
        target = self.td_target(replay_data, next_observations)
        return self.critic_loss_to(observations, replay_data.actions, target)

    def _discounts(self, replay_data: ReplayBufferSamples) -> th.Tensor:
        if replay_data.discounts is not None:
            return replay_data.discounts
        return th.full_like(replay_data.rewards, self.gamma)

    def _ent_coef(self) -> th.Tensor:
        return th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)

        logs: dict[str, list[th.Tensor]] = {
            k: [] for k in ("actor_loss", "critic_loss", "ent_coef", "entropy", "q_mean", "feature_spread")
        }
        if self.ent_coef_optimizer is not None:
            logs["ent_coef_loss"] = []
        if self.critic.q_networks.categorical:
            logs["target_clip_fraction"] = []

        self._train_steps(gradient_steps, batch_size, logs)
        # One host synchronisation per train() call, for all logged scalars together (and the finiteness check).
        means = th.stack([th.stack(v).float().mean() for v in logs.values()]).cpu().tolist()
        if not np.all(np.isfinite(means)):
            self._raise_non_finite(", ".join(k for k, v in zip(logs, means, strict=True) if not np.isfinite(v)))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, value in zip(logs, means, strict=True):
            self.logger.record(f"train/{key}", value)
        if "target_clip_fraction" in logs:
            self._watch_target_clipping(means[list(logs).index("target_clip_fraction")], gradient_steps)
        if not self._feature_spread_checked:
            self._feature_spread_checked = True
            self._check_feature_spread(means[list(logs).index("feature_spread")])

    def _check_feature_spread(self, spread: float) -> None:
        """Warn, once, when the encoder gives every observation of the first batches the same features: the agent
        is then blind, whatever it learns (a per-pixel channel LayerNorm on gray or single-channel frames, or
        observations that do not change)."""
        if spread >= FEATURE_SPREAD_WARNING:
            return
        encoder = self.critic.features_extractor
        encoders = getattr(encoder, "encoders", {"": encoder}).values()
        modes = {getattr(e, "input_normalization", None) for e in encoders}
        named = " and ".join(sorted(m for m in modes if isinstance(m, str)))
        fix = (
            f"The image input normalisation is {named!r}, which maps every pixel whose channels are "
            "equal (gray, white, black, single-channel frames) to one value: pass "
            "policy_kwargs=dict(input_normalization='frame') (keeps brightness; docs/recipe.md, Encoder)."
            if modes & {"channel", "shift"}
            else "Check that the observations change with the state (render the right camera, or the right keys)."
        )
        warnings.warn(
            f"The encoder's features hardly differ across the first training batch: train/feature_spread = "
            f"{spread:.3g} (below {FEATURE_SPREAD_WARNING:g}; unrelated observations give about 0.1 to 1), so the "
            f"agent cannot tell its observations apart. {fix}",
            stacklevel=2,
        )

    def _watch_target_clipping(self, fraction: float, gradient_steps: int) -> None:
        """Warn once when the projected TD targets' mass on the support's edge atoms averages above
        ``TARGET_CLIP_WARNING`` over ``TARGET_CLIP_WINDOW`` updates: the returns then lie outside the support and
        the categorical critic learns little."""
        total, count = self._target_clip_window
        total, count = total + fraction * gradient_steps, count + gradient_steps
        if count < TARGET_CLIP_WINDOW:
            self._target_clip_window = (total, count)
            return
        self._target_clip_window = (0.0, 0)
        if self._target_clip_warned or total / count <= TARGET_CLIP_WARNING:
            return
        self._target_clip_warned = True
        support = self.critic.q_networks.support
        warnings.warn(
            f"The critic's TD targets put {100 * total / count:.1f}% of their probability mass on the edge atoms of "
            f"the support [{support[0].item():g}, {support[-1].item():g}] over the last {count} updates (at env step "
            f"{self.num_timesteps}; train/target_clip_fraction): the returns exceed the support, so the critic "
            f"cannot tell values apart. {self._clipping_advice()}",
            stacklevel=2,
        )

    def _clipping_advice(self) -> str:
        """What scales the rewards now, and the fixes that fit that case (docs/guide/reward_scaling.md)."""
        widen = "widen the support (policy_kwargs=dict(v_min=..., v_max=...))"
        vec_normalize = self._vec_normalize_env
        if self.reward_scaler is not None:
            scaler, who = self.reward_scaler, "the algorithm (reward_scaling)"
        elif isinstance(vec_normalize, VecReturnScaling) and vec_normalize.norm_reward:
            scaler, who = vec_normalize, "the env's VecReturnScaling"
        elif vec_normalize is not None and vec_normalize.norm_reward:
            return (
                f"Here the env's {type(vec_normalize).__name__} normalises rewards by the return's standard deviation "
                "alone, which does not bound the returns. Fixes: VecReturnScaling instead (make_vsimba_env), or "
                f"reward_scaling=True, or {widen}."
            )
        else:
            return (
                f"Here nothing scales the rewards (reward_scaling={self.reward_scaling!r}). Fixes: turn reward scaling "
                f"on (reward_scaling='auto' or True, or make_vsimba_env), or {widen}."
            )
        advice = f"Here {who} scales rewards already (scale {scaler.reward_scale:.4g}). Fixes: "
        if scaler.restart_on_truncation:
            advice += (
                "if episodes end at a time limit, its return restarts there while the TD target bootstraps through "
                "it, so short time-limited episodes under-measure the horizon: carry it through truncations "
                "(VecReturnScaling(restart_on_truncation=False), or the algorithm's scaling on an env that is not "
                "one of the paper's); "
            )
        return advice + f"check that gamma is the scaling's gamma; or {widen}."

    def _raise_non_finite(self, what: str) -> None:
        """Stop training on a non-finite value, naming it and the parameter groups that went non-finite."""
        groups = {
            "encoder": self.critic.features_extractor.parameters(),
            "actor": self.policy.actor_parameters(),
            "critic": self.critic.q_networks.parameters(),
            "critic_target": self.critic_target.parameters(),
        }
        if self.log_ent_coef is not None:
            groups["log_ent_coef"] = [self.log_ent_coef]
        bad_params = [name for name, params in groups.items() if not all(th.isfinite(p).all() for p in params)]
        raise FloatingPointError(
            f"Non-finite training values at update {self._n_updates} (env step {self.num_timesteps}): "
            f"{what}; non-finite parameters in: {', '.join(bad_params) or 'none'}. "
            "Check the rewards and observations (sb3_vsimba's reward scaling, VecCheckNan) and the learning rate."
        )

    def _train_steps(self, gradient_steps: int, batch_size: int, logs: dict[str, list[th.Tensor]]) -> None:
        """The gradient steps of :meth:`train`, in the order of docs/recipe.md, Who trains what, collecting the logged
        scalars as tensors."""
        actor_params = self.actor.optimizer.param_groups[0]["params"]
        encoder = self.critic.features_extractor
        q_networks = self.critic.q_networks
        sampling_env = self._sampling_env()
        batches = self.replay_batches(gradient_steps, batch_size, env=sampling_env)
        for gradient_step in range(gradient_steps):
            data = next(batches)
            discounts = self._discounts(data)
            if self.use_sde:
                self.actor.reset_noise()  # as SB3's SAC.train: log_std has changed since the last draw
            observations, next_observations = self._augment(data.observations), self._augment(data.next_observations)
            features = self.critic.extract_features(observations, encoder)
            with th.no_grad():
                next_features = self.critic.extract_features(next_observations, encoder)

            # 1. Actor, on detached features (or its own encoder's); only the actor's weights get gradients.
            alpha = actor_alpha = self._ent_coef()
            actions_pi, log_prob = self.actor.action_log_prob_from_features(
                self.policy.actor_features(observations, features)
            )
            q_pi = q_networks.q_values(features.detach(), actions_pi).min(dim=0).values
            actor_loss = (alpha * log_prob - q_pi).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward(inputs=actor_params)
            self.actor.optimizer.step()

            # 2. Temperature: alpha * (H - H_target), the entropy H a constant from the actor step.
            entropy = -log_prob.detach().mean()
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef_loss = (th.exp(self.log_ent_coef) * (entropy - self.target_entropy)).sum()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
                logs["ent_coef_loss"].append(ent_coef_loss.detach())
                alpha = self._ent_coef()

            # 3. Critic and encoder, towards the target of the new actor and temperature (with its own encoder, when
            # not shared, after the actor step: the features of next_features otherwise).
            with th.no_grad():
                next_actor_features = self.policy.actor_features(next_observations, next_features)
            target = self._critic_target(next_features, data.rewards, discounts, data.dones, alpha, next_actor_features)
            critic_loss = self._critic_loss_to(features, data.actions, target)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # 4. Target critic head.
            if gradient_step % self.target_update_interval == 0:
                with th.no_grad():
                    th._foreach_lerp_(list(self.critic_target.parameters()), list(q_networks.parameters()), self.tau)

            logs["actor_loss"].append(actor_loss.detach())
            logs["critic_loss"].append(critic_loss.detach())
            logs["ent_coef"].append(actor_alpha.reshape(()))  # as SB3: the value the actor loss used
            logs["entropy"].append(entropy)
            logs["q_mean"].append(q_pi.detach().mean())
            logs["feature_spread"].append(feature_spread(features))
            if "target_clip_fraction" in logs:
                logs["target_clip_fraction"].append(edge_mass(target))

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # SimbaV2 normalises state inputs with running statistics of the collected observations.
        update_statistics = getattr(self.critic.features_extractor, "update_statistics", None)
        if update_statistics is not None:
            update_statistics(obs_as_tensor(new_obs, self.device))
        if self.reward_scaler is not None:
            raw = reward if self._vec_normalize_env is None else self._vec_normalize_env.get_original_reward()
            starts = np.ones(len(raw), dtype=bool) if self._last_episode_starts is None else self._last_episode_starts
            truncated = getattr(self, "_last_truncations", None)
            self.reward_scaler.update(
                raw, starts, truncated if truncated is not None and len(truncated) == len(raw) else None
            )
            self._last_truncations = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # SB3's off-policy loop leaves this at the reset's ones; the reward scaler needs it per step (it is what
        # on-policy algorithms keep there, and learn() and checkpoint restarts set it to ones after a reset).
        self._last_episode_starts = np.asarray(dones, dtype=bool)

    def learn(
        self: SelfVSimbaSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "VSimbaSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfVSimbaSAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
