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
from stable_baselines3.common.vec_env import VecNormalize
from torch.nn import functional as F

from sb3_vsimba.augmentations import random_shift
from sb3_vsimba.baselines import DrQv2Policy, ImpalaPolicy
from sb3_vsimba.buffers import FrameStackReplayBuffer, MemoryEfficientNStepReplayBuffer
from sb3_vsimba.compiled_update import CapturedUpdate, check_compile, check_supported
from sb3_vsimba.distributional import categorical_loss, categorical_td_target, edge_mass
from sb3_vsimba.errors import check_auto_or_bool
from sb3_vsimba.guards import VSimbaGuards, frame_stack_size, warn_on_paper_env_id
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
from sb3_vsimba.vec_env import RewardScaler, SamplingNormalizer

SelfVSimbaSAC = TypeVar("SelfVSimbaSAC", bound="VSimbaSAC")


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
    ``target_entropy="auto"`` means ``-|A| / 2``, and ``Dict`` observations fall back to 1-step returns (SB3 has no
    n-step buffer for them). The checks and decisions around the update live in :mod:`sb3_vsimba.guards`.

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
    :param optimize_memory_usage: store each observation once (SB3's memory-saving variant); frame-stacked images
        always get :class:`~sb3_vsimba.buffers.FrameStackReplayBuffer` (every frame once, bootstrapping through time
        limits); :func:`sb3_vsimba.guards.check_memory_optimization` and docs/guide/replay.md have every case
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
        model. Its return restarts where the TD target stops (:func:`sb3_vsimba.guards.scaler_restart_rule`)
    :param compile: ``True``: compile the networks (``nn.Module.compile``: parameter names and saved models unchanged),
        the step around them eager. ``"update"``: the whole gradient step as one compiled function, optimiser steps
        included, on CUDA replayed as a CUDA graph (:class:`~sb3_vsimba.compiled_update.CapturedUpdate`; refused for
        gSDE and optimisers other than Adam(W)). Where each pays: docs/guide/speed.md, "Compiled updates". Where
        ``torch.compile`` cannot run a warning says so and the update stays eager.
    :param overlap_env: run each update while the VecEnv's workers step (:class:`~sb3_vsimba.pipeline.PipelineMixin`):
        the update does not see the transition in flight. ``"auto"``: on when the envs step in ``SubprocVecEnv``
        workers, decided at each ``learn()`` (:meth:`~sb3_vsimba.pipeline.PipelineMixin.overlaps_env_steps`);
        ``True`` / ``False`` force it; docs/guide/speed.md
    :param prefetch: sample the next replay batch of a ``train()`` call in a background thread while the current
        update runs (on CUDA on a side stream); bitwise the same batches. It helps when a call runs several gradient
        steps (``n_envs > 1`` with ``gradient_steps=-1``, or ``train_freq > 1``)
    :param stats_window_size: episodes averaged in the rollout logs
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: keyword arguments of the policy (:class:`VSimbaPolicy`, ablation switches). Its
        ``input_normalization`` (``"auto"``) is decided per image key: the port's ``"channel"`` on the paper's
        ``vsimba/`` envs with colour frames, else ``"frame"``, which keeps brightness
        (:class:`sb3_vsimba.guards.InputNormalizationChoice`; docs/recipe.md, Encoder); saved with the model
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
        compile: bool | Literal["update"] = False,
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
        self.compile = check_compile(compile)
        self.overlap_env = check_auto_or_bool("overlap_env", overlap_env, AUTO_OVERLAP)
        self.prefetch = prefetch
        self.reward_scaling = check_auto_or_bool(
            "reward_scaling", reward_scaling, "scale unless the env already normalises rewards"
        )
        self.reward_scaler: RewardScaler | None = None
        #: The run-time guards (:mod:`sb3_vsimba.guards`); not saved with the model.
        self.guards = VSimbaGuards(self)
        warn_on_paper_env_id(env)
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
        self.policy_kwargs = dict(self.policy_kwargs)  # not the caller's dict
        #: Why ``"auto"`` chose the image input normalisation (``None`` when named); saved with the model.
        self._input_normalization_reason: str | None = None
        if self.guards.input_normalization.applies():
            self.policy_kwargs.setdefault("input_normalization", "auto")  # decided at set-up (sb3_vsimba.guards)
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if self.target_entropy == "auto":
            self.target_entropy = -0.5 * float(np.prod(self.action_space.shape))
        n_stack = frame_stack_size(self.env) if is_image_space(self.observation_space, normalized_image=True) else None
        self.guards.before_build(n_stack)  # may set n_steps and the buffer's kwargs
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
        self.guards.after_build()
        if self.ent_coef_optimizer is not None:
            # The paper optimises the temperature like every other parameter (AdamW, weight decay included).
            self.ent_coef_optimizer = self.policy.optimizer_class(
                [self.log_ent_coef], lr=self.lr_schedule(1), **self.policy.optimizer_kwargs
            )  # type: ignore[call-arg]
        self._captured: CapturedUpdate | None = None
        if self.compile:
            self._compile_networks()

    def _compile_networks(self) -> None:
        """``torch.compile`` the networks in place (``compile=True``) or capture the whole gradient step (``"update"``),
        after checking on a tiny function that ``torch.compile`` works on this device; otherwise warn and stay eager."""
        if self.compile == "update":
            check_supported(self)  # refused before any work, with or without a compiler
        try:
            probe = th.compile(lambda x: th.relu(x) * 2.0)
            probe(th.ones(8, device=self.device))
        except Exception as error:  # torch.compile fails in many ways where it is unsupported
            warnings.warn(
                f"VSimbaSAC(compile={self.compile!r}): torch.compile does not work on {self.device} here "
                f"({type(error).__name__}: {(str(error).splitlines() or [''])[0]}); the networks stay eager.",
                stacklevel=3,
            )
            return
        if self.compile == "update":
            self._captured = CapturedUpdate(self, self._log_keys())
            return
        modules = [self.critic.features_extractor, self.actor.trunk, self.critic.q_networks, self.critic_target]
        if not self.policy.share_features_extractor:
            modules.append(self.actor.features_extractor)
        for module in modules:
            module.compile()

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "guards", "_captured"]

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        super().set_env(env, force_reset=force_reset)
        self.guards.env_changed()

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

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)
        self.guards.before_train()
        keys = self._log_keys()
        if self._captured is not None:
            rows = self._captured.train_steps(gradient_steps, batch_size)
        else:
            rows = self._train_steps(gradient_steps, batch_size, keys)
        # One host synchronisation per train() call, for all logged scalars together (and the finiteness check).
        means = dict(zip(keys, th.stack(rows).mean(0).cpu().tolist(), strict=True))
        self.guards.after_train(means, gradient_steps)  # stops on a non-finite value
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, value in means.items():
            self.logger.record(f"train/{key}", value)

    def _log_keys(self) -> list[str]:
        """The scalars each gradient step logs, in the order of its row of logs."""
        keys = ["actor_loss", "critic_loss", "ent_coef", "entropy", "q_mean"]
        if self.ent_coef_optimizer is not None:
            keys.append("ent_coef_loss")
        return keys + (["target_clip_fraction"] if self.critic.q_networks.categorical else [])

    def _train_steps(self, gradient_steps: int, batch_size: int, keys: list[str]) -> list[th.Tensor]:
        """The gradient steps of :meth:`train`, in the order of docs/recipe.md, Who trains what.

        :return: per step, the logged scalars (``keys``) as one tensor
        """
        rows = []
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
            logs = dict(ent_coef=actor_alpha.reshape(()), entropy=entropy)  # as SB3: the alpha the actor loss used
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef_loss = (th.exp(self.log_ent_coef) * (entropy - self.target_entropy)).sum()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
                logs["ent_coef_loss"] = ent_coef_loss.detach()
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

            logs.update(actor_loss=actor_loss.detach(), critic_loss=critic_loss.detach(), q_mean=q_pi.detach().mean())
            if "target_clip_fraction" in keys:
                logs["target_clip_fraction"] = edge_mass(target)
            rows.append(th.stack([logs[key] for key in keys]))
        return rows

    def _augment(self, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor | dict[str, th.Tensor]:
        """Random-shift every image of an observation batch (uint8, before any float conversion)."""
        if self.image_pad <= 0:
            return obs
        if isinstance(obs, dict):
            return {k: random_shift(v, self.image_pad) if v.dim() == 4 else v for k, v in obs.items()}
        return random_shift(obs, self.image_pad) if obs.dim() == 4 else obs

    def _discounts(self, replay_data: ReplayBufferSamples) -> th.Tensor:
        if replay_data.discounts is not None:
            return replay_data.discounts
        return th.full_like(replay_data.rewards, self.gamma)

    def _ent_coef(self) -> th.Tensor:
        return th.exp(self.log_ent_coef.detach()) if self.log_ent_coef is not None else self.ent_coef_tensor

    def _critic_target(
        self,
        next_features: th.Tensor,
        rewards: th.Tensor,
        discounts: th.Tensor,
        dones: th.Tensor,
        alpha: th.Tensor,
        next_actor_features: th.Tensor | None = None,
        sampled: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> th.Tensor:
        """The soft TD target of the current actor and temperature and the target head (docs/recipe.md, Losses): the
        projected categorical distribution ``(B, n_atoms)``, or the scalar target ``(B, 1)`` of the MSE critic.
        ``next_actor_features`` are the actor's own encoder's (``share_features_extractor=False``), else
        ``next_features`` serve both. ``sampled``: the next actions and their log-probabilities if the caller drew
        them (``compile="update"`` reads its noise from buffers), else they are drawn here."""
        q_networks = self.critic.q_networks
        actor_features = next_features if next_actor_features is None else next_actor_features
        with th.no_grad():
            if sampled is None:
                sampled = self.actor.action_log_prob_from_features(actor_features)
            next_actions, next_log_prob = sampled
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
        """The loss of every critic head, on encoder features, towards a fixed ``target`` of :meth:`_critic_target`:
        cross-entropy for the categorical critic, MSE for the scalar one, summed over the heads."""
        q_networks = self.critic.q_networks
        outputs = q_networks(features, actions)
        if q_networks.categorical:
            return th.stack([categorical_loss(logits, target) for logits in outputs]).sum()
        return th.stack([F.mse_loss(q, target) for q in outputs]).sum()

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
