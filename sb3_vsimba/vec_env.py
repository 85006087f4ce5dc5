"""VecEnv wrappers of the pixel pipeline: pixels from any VecEnv, frame stacking, return scaling.

``make_vsimba_env`` stacks them as ``VecEnv -> VecPaddedFrameStack -> VecReturnScaling``.
:class:`VecReturnScaling` must stay the outermost wrapper, above the frame stack: SB3's off-policy
algorithms store ``get_original_obs()`` of the first ``VecNormalize`` they find, which has to be the
stacked observation the policy saw.
"""

from typing import Literal

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecNormalize,
    unwrap_vec_normalize,
)
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_vsimba.envs.wrappers import TerminalFrame, to_channel_first
from sb3_vsimba.errors import InvalidValueError


class VecPixelObservation(VecEnvWrapper):
    """Replace a VecEnv's observations by its envs' rendered frames, channel-first uint8.

    Frames come from ``venv.get_images()``, so each env renders where it lives: a ``SubprocVecEnv``
    renders in its worker processes, in parallel. The frame of a finished episode has to be
    rendered before the VecEnv auto-resets that env, inside the VecEnv's own ``step``; that is
    :class:`~sb3_vsimba.envs.wrappers.TerminalFrame`'s job. The envs of a ``DummyVecEnv`` are wrapped
    with it here; envs living elsewhere must have been built with it (e.g.
    ``make_vec_env(..., wrapper_class=TerminalFrame)``). ``info["terminal_observation"]`` is then the
    terminal frame, as SB3's buffers and ``VecFrameStack`` expect.

    :param venv: a VecEnv whose envs were made with ``render_mode="rgb_array"`` at ``height x width``,
        e.g. ``make_vec_env("shimmy:dm_control/cartpole-swingup-v0", env_kwargs={"render_mode": "rgb_array",
        "render_kwargs": {"width": 84, "height": 84, "camera_id": 0}})`` (the ``shimmy:`` prefix makes
        gymnasium import shimmy, which registers the ``dm_control/...`` ids, in worker processes too)
    :param height: rendered frame height
    :param width: rendered frame width
    """

    def __init__(self, venv: VecEnv, height: int = 84, width: int = 84) -> None:
        if venv.render_mode != "rgb_array":
            raise ValueError(
                f"VecPixelObservation needs envs made with render_mode='rgb_array', got {venv.render_mode!r}"
            )
        if isinstance(venv, DummyVecEnv):
            venv.envs = [
                env if venv.env_is_wrapped(TerminalFrame, i)[0] else TerminalFrame(env)
                for i, env in enumerate(venv.envs)
            ]
        elif not all(venv.env_is_wrapped(TerminalFrame)):
            raise ValueError(
                f"The envs of this {type(venv).__name__} live outside this process, so VecPixelObservation cannot "
                "render their last frame before the VecEnv resets them: build them with the TerminalFrame wrapper "
                "outermost, e.g. make_vec_env(..., wrapper_class=sb3_vsimba.envs.TerminalFrame)"
            )
        super().__init__(venv, observation_space=spaces.Box(0, 255, (3, height, width), dtype=np.uint8))

    def _frames(self) -> np.ndarray:
        shape = self.observation_space.shape
        return np.stack([to_channel_first(frame, shape) for frame in self.venv.get_images()])

    def reset(self) -> VecEnvObs:
        self.venv.reset()
        return self._frames()

    def step_wait(self) -> VecEnvStepReturn:
        _, rewards, dones, infos = self.venv.step_wait()
        for env_index in np.flatnonzero(dones):
            terminal_frame = infos[env_index].pop("terminal_frame")
            infos[env_index]["terminal_observation"] = to_channel_first(terminal_frame, self.observation_space.shape)
        return self._frames(), rewards, dones, infos


class VecPaddedFrameStack(VecFrameStack):
    """SB3's channel-first ``VecFrameStack`` with the reset padding chosen per suite.

    Frames are stacked frame-major, oldest first: ``(3, 84, 84)`` frames give ``(9, 84, 84)``. At a
    reset, SB3 fills the older slots with zeros, which is the padding for Meta-World; DMC's is copies of the reset
    frame (DrQ-v2; docs/recipe.md, Environment pipeline), which SB3's ``VecFrameStack`` has no option for, hence
    this subclass. ``info["terminal_observation"]`` is the stack SB3 builds, unchanged.

    :param venv: a VecEnv of channel-first frames
    :param n_stack: frames per observation (3 in the paper, Appendix E)
    :param padding: ``"reset"`` (copies of the reset frame) or ``"zeros"`` (SB3's behaviour)
    """

    def __init__(self, venv: VecEnv, n_stack: int = 3, padding: Literal["reset", "zeros"] = "reset") -> None:
        if padding not in ("reset", "zeros"):
            raise ValueError(f"padding must be 'reset' (copies of the reset frame) or 'zeros', got {padding!r}")
        if isinstance(n_stack, bool) or not isinstance(n_stack, (int, np.integer)) or n_stack < 1:
            raise ValueError(f"n_stack must be a positive int (the paper uses 3), got {n_stack!r}")
        space = venv.observation_space
        if is_image_space(space, check_channels=False) and not is_image_space_channels_first(space):  # type: ignore[arg-type]
            raise ValueError(
                f"VecPaddedFrameStack stacks channel-first frames (C, H, W) on their first axis; these frames are "
                f"{space.shape}, channel-last: wrap the VecEnv in SB3's VecTransposeImage first."
            )
        super().__init__(venv, n_stack, channels_order="first")
        self.padding = padding

    def _pad_with_reset_frame(self, env_indices: np.ndarray) -> None:
        stacked = self.stacked_obs.stacked_obs
        channels = stacked.shape[1] // self.stacked_obs.n_stack
        for env_index in env_indices:
            stacked[env_index] = np.tile(stacked[env_index, -channels:], (self.stacked_obs.n_stack, 1, 1))

    def reset(self) -> VecEnvObs:
        observations = super().reset()
        if self.padding == "reset":
            self._pad_with_reset_frame(np.arange(self.num_envs))
        return observations

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, dones, infos = super().step_wait()
        if self.padding == "reset":
            self._pad_with_reset_frame(np.flatnonzero(dones))
        return observations, rewards, dones, infos


class ReturnStatistics(RunningMeanStd):
    """SB3's running mean/variance of the discounted return G, plus ``abs_max = max |G|`` so far.

    Keeping the maximum inside the statistics object means that whatever SB3 does with
    ``VecNormalize.ret_rms`` (pickling, ``sync_envs_normalization`` to an evaluation env) carries it.

    :param epsilon: initial count of the running statistics (docs/recipe.md, Reward scaling: 1e-4)
    """

    def __init__(self, epsilon: float = 1e-4) -> None:
        super().__init__(epsilon=epsilon, shape=())
        self.abs_max = 0.0

    def update(self, arr: np.ndarray) -> None:
        super().update(arr)
        self.abs_max = max(self.abs_max, float(np.max(np.abs(arr))))

    def combine(self, other: RunningMeanStd) -> None:
        super().combine(other)
        self.abs_max = max(self.abs_max, getattr(other, "abs_max", 0.0))

    def copy(self) -> "ReturnStatistics":
        new = ReturnStatistics()
        new.mean, new.var, new.count, new.abs_max = self.mean.copy(), self.var.copy(), float(self.count), self.abs_max
        return new


def _return_scale(ret_rms: ReturnStatistics, epsilon: float, support_bound: float) -> float:
    """The reward divisor ``max(sqrt(var_G + epsilon), G_abs_max / support_bound)`` (docs/recipe.md, Reward scaling;
    SimbaV2): it keeps a scaled return within the critic's support.

    :param ret_rms: running statistics of the discounted return G
    :param epsilon: added to ``var_G`` under the square root
    :param support_bound: the critic's support bound
    :return: the divisor
    """
    return max(float(np.sqrt(ret_rms.var + epsilon)), ret_rms.abs_max / support_bound)


def _scale_rewards(reward: np.ndarray, scale: float) -> np.ndarray:
    """Divide rewards by ``scale`` in float64 and return float32: NumPy would cast the divisor to a float32 reward's
    dtype, where a scale above 3.4e38 is inf (and every scaled reward 0).

    :param reward: rewards of any float dtype
    :param scale: the divisor
    :return: the scaled rewards, float32
    """
    return (np.asarray(reward, dtype=np.float64) / scale).astype(np.float32)


def _check_scaling_parameters(gamma: float, epsilon: float, support_bound: float) -> None:
    """Refuse a discount outside [0, 1] and a non-positive epsilon or support bound.

    :param gamma: discount of the return
    :param epsilon: added to the return variance
    :param support_bound: the critic's support bound
    :raises ValueError: naming the value out of range
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if epsilon <= 0.0 or support_bound <= 0.0:
        raise ValueError(f"epsilon and support_bound must be positive, got {epsilon} and {support_bound}")


def _update_return_statistics(
    ret_rms: ReturnStatistics, returns: np.ndarray, reward: np.ndarray, gamma: float, where: str
) -> tuple[ReturnStatistics, np.ndarray]:
    """One step of the return statistics: ``G <- gamma * G + r`` per env (``returns`` already zeroed where an
    episode starts) and G's running mean, variance and maximum, as ``VecNormalize._update_reward`` computes them.

    Non-finite rewards, or rewards whose return overflows ``var_G`` (computed from ``G^2``), are refused with a
    ``ValueError`` and change nothing: the statistics scale every later sample, so one NaN would silently spoil the
    rest of the run.

    :param ret_rms: the statistics before this step (not modified)
    :param returns: G per env before this step
    :param reward: one reward per env
    :param gamma: discount of G
    :param where: who updates them, for the messages
    :return: the statistics and G after this step
    """
    if not np.isfinite(reward).all():
        env = int(np.flatnonzero(~np.isfinite(reward))[0])
        raise ValueError(
            f"{where} got the reward {reward[env]} from env {env}: rewards must be finite. "
            "make_vsimba_env(..., check_nan=True) (SB3's VecCheckNan) reports where a NaN first appears."
        )
    new_rms = ret_rms.copy()
    with np.errstate(over="ignore", invalid="ignore"):
        new_returns = returns * gamma + reward
        new_rms.update(new_returns)
    if not (np.isfinite(new_rms.var) and np.isfinite(new_rms.mean) and np.isfinite(new_returns).all()):
        raise ValueError(
            f"The rewards {np.asarray(reward).tolist()} overflow the return statistics "
            f"(|G| = {float(np.max(np.abs(new_returns))):.3g}, var_G is computed from G^2): rescale the env's "
            "rewards so that |G| stays well below 1e150."
        )
    return new_rms, new_returns


class VecReturnScaling(VecNormalize):
    """The reward scaling of docs/recipe.md, Reward scaling, as a ``VecNormalize`` that leaves observations untouched.

    Per env ``G <- gamma * (1 - done_prev) * G + r`` on every collected transition; G's running
    variance (Welford, count starting at 1e-4) and ``G_abs_max = max |G|`` are shared by the envs;
    a reward is scaled as ``r / max(sqrt(var_G + epsilon), G_abs_max / support_bound)`` (docs/recipe.md,
    Reward scaling; SimbaV2). SB3's ``VecNormalize`` already updates G in that order (it zeroes G after a
    done, before the next reward is added) and keeps it out of pickles; this class replaces the
    scale (no clipping) and adds ``G_abs_max`` through :class:`ReturnStatistics`.

    SB3's off-policy algorithms store :meth:`get_original_reward` (raw) in the replay buffer and
    call :meth:`normalize_reward` when sampling, so the current scale is applied at sampling time.
    Statistics are saved and loaded with ``save`` / ``VecReturnScaling.load(path, venv)`` as for
    ``VecNormalize``; set ``training = False`` to freeze them (evaluation).

    :param venv: the VecEnv to wrap (outermost: above the frame stack)
    :param training: update the statistics
    :param gamma: discount of G; use the agent's discount (``make_vsimba_env`` passes the heuristic one)
    :param epsilon: added to ``var_G`` under the square root (1e-8, paper Appendix B)
    :param support_bound: the critic's support bound (5, paper Appendix B): a scaled return stays within it
    :param restart_on_truncation: restart G at every episode end, as the paper (default). ``False`` restarts it only
        at terminations and carries it through time-limit truncations (``TimeLimit.truncated``), as the TD target
        bootstraps through them: on short time-limited episodes G then measures the horizon the critic learns
        (docs/guide/reward_scaling.md, "Short episodes")
    """

    def __init__(
        self,
        venv: VecEnv,
        training: bool = True,
        gamma: float = 0.99,
        epsilon: float = 1e-8,
        support_bound: float = 5.0,
        restart_on_truncation: bool = True,
    ) -> None:
        _check_scaling_parameters(gamma, epsilon, support_bound)
        inner = unwrap_vec_normalize(venv)
        if inner is not None and inner.norm_obs:
            # SB3's off-policy algorithms store get_original_obs() of the outermost VecNormalize: here the inner one's
            # normalised observations, which would never be normalised again at sampling.
            raise InvalidValueError(
                f"VecReturnScaling over a {type(inner).__name__} with norm_obs=True: the replay buffer would store its "
                "normalised observations, never normalised again at sampling. Make VecNormalize(norm_obs=True, "
                "norm_reward=False) the outermost wrapper instead, without VecReturnScaling, and keep "
                "VSimbaSAC(reward_scaling='auto'): the algorithm then scales the rewards."
            )
        super().__init__(
            venv,
            training=training,
            norm_obs=False,  # explicit: True would normalise uint8 pixels
            norm_reward=True,
            clip_reward=np.inf,
            gamma=gamma,
            epsilon=epsilon,
        )
        self.support_bound = support_bound
        self.restart_on_truncation = restart_on_truncation
        self.ret_rms = ReturnStatistics()

    @property
    def reward_scale(self) -> float:
        """The current divisor ``max(sqrt(var_G + epsilon), G_abs_max / support_bound)``."""
        return _return_scale(self.ret_rms, self.epsilon, self.support_bound)

    def __setstate__(self, state: dict) -> None:
        """Restore a pickle (``VecReturnScaling.load``), including those written before ``restart_on_truncation``
        existed: they restarted G at every episode end, the paper's rule and still the default."""
        super().__setstate__(state)
        self.__dict__.setdefault("restart_on_truncation", True)

    def _update_reward(self, reward: np.ndarray) -> None:
        """Update G and its statistics, refusing non-finite rewards (they would spoil every later sample)."""
        self.ret_rms, self.returns = _update_return_statistics(
            self.ret_rms, self.returns, reward, self.gamma, type(self).__name__
        )
        self._updated_returns = self.returns.copy()  # VecNormalize zeroes G in place at every done

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = super().step_wait()
        if self.training and not self.restart_on_truncation:
            truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos]) & dones
            self.returns[truncated] = self._updated_returns[truncated]
        return obs, rewards, dones, infos

    def normalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Scale rewards with the current statistics (does not update them); unchanged when ``norm_reward`` is
        False, as in ``VecNormalize``.

        :param reward: raw rewards
        :return: the scaled rewards
        """
        if not self.norm_reward:
            return reward
        return _scale_rewards(reward, self.reward_scale)

    def unnormalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Undo :meth:`normalize_reward` with the current statistics.

        :param reward: scaled rewards
        :return: the raw rewards
        """
        return reward * self.reward_scale


class RewardScaler:
    """:class:`VecReturnScaling`'s statistics and scale kept by the algorithm instead of an env wrapper: what
    ``VSimbaSAC(reward_scaling="auto")`` uses on an env that does not scale its rewards itself (docs/recipe.md,
    Reward scaling; paper, "Design Philosophy I", reward normalization; Table 1 (g)).

    SB3 applies a ``VecNormalize``'s reward scale when it samples the replay buffer (``sample(env=...)``); this
    object is used there the same way (through :class:`SamplingNormalizer`), so the buffer keeps raw rewards and
    every batch is scaled with the current statistics. It is not a VecEnv wrapper, so the user's env, the rewards
    it returns (and callbacks see) and the ``VecNormalize`` SB3 finds in it stay as they were, and the statistics
    are pickled with the model by ``save()``. The update is ``VecNormalize``'s, with the episode starts that
    ``OffPolicyAlgorithm`` tracks (``_last_episode_starts``) in place of the wrapper's own ``dones`` and resets:
    ``G <- gamma * (1 - start) * G + r``, bitwise what :class:`VecReturnScaling` computes.

    :param n_envs: number of envs (one G each)
    :param gamma: discount of G: the agent's discount
    :param epsilon: added to ``var_G`` under the square root (1e-8)
    :param support_bound: the critic's support bound (5): a scaled return stays within it
    :param restart_on_truncation: ``True`` restarts G at every episode start, as :class:`VecReturnScaling` and the
        paper; ``False`` carries G through the starts that follow a time-limit truncation, as the TD target
        bootstraps through them (docs/guide/reward_scaling.md, "Short episodes")
    """

    #: Scalers pickled before the choice existed restarted G at every episode end. ``VSimbaSAC`` sets it again for
    #: its env at set-up (:func:`sb3_vsimba.guards.scaler_restart_rule`).
    restart_on_truncation = True

    def __init__(
        self,
        n_envs: int,
        gamma: float,
        epsilon: float = 1e-8,
        support_bound: float = 5.0,
        restart_on_truncation: bool = True,
    ) -> None:
        _check_scaling_parameters(gamma, epsilon, support_bound)
        self.gamma, self.epsilon, self.support_bound = gamma, epsilon, support_bound
        self.restart_on_truncation = restart_on_truncation
        self.ret_rms = ReturnStatistics()
        self.returns = np.zeros(n_envs)

    @property
    def reward_scale(self) -> float:
        """The current divisor ``max(sqrt(var_G + epsilon), G_abs_max / support_bound)``."""
        return _return_scale(self.ret_rms, self.epsilon, self.support_bound)

    def set_num_envs(self, n_envs: int) -> None:
        """Follow a new env (``set_env`` / ``load(env=...)``): keep the statistics, restart G when the number of envs
        changes (as ``VecNormalize.set_venv`` does).

        :param n_envs: number of envs of the new VecEnv
        """
        if self.returns.shape != (n_envs,):
            self.returns = np.zeros(n_envs)

    def update(
        self, reward: np.ndarray, episode_starts: np.ndarray, after_truncation: np.ndarray | None = None
    ) -> None:
        """Add one collected step of every env to the statistics.

        :param reward: the raw rewards, one per env
        :param episode_starts: which envs started a new episode with this step's observation
        :param after_truncation: which of those starts follow a time-limit truncation (G carries through them unless
            ``restart_on_truncation``); ``None``: none do
        """
        restart = np.asarray(episode_starts, dtype=bool)
        if after_truncation is not None and not self.restart_on_truncation:
            restart = restart & ~np.asarray(after_truncation, dtype=bool)
        returns = np.where(restart, 0.0, self.returns)
        self.ret_rms, self.returns = _update_return_statistics(
            self.ret_rms, returns, np.asarray(reward), self.gamma, "VSimbaSAC's reward scaling"
        )

    def normalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """Scale rewards with the current statistics (does not update them).

        :param reward: raw rewards
        :return: the scaled rewards
        """
        return _scale_rewards(reward, self.reward_scale)


class SamplingNormalizer:
    """What a replay buffer's ``sample(batch_size, env=...)`` is given when the algorithm scales the rewards: the
    env's ``VecNormalize`` (if any) still normalises the observations, :class:`RewardScaler` scales the rewards.

    :param vec_normalize: the ``VecNormalize`` of the training env, or ``None``
    :param reward_scaler: the algorithm's reward scaler
    """

    norm_reward = True

    def __init__(self, vec_normalize: VecNormalize | None, reward_scaler: RewardScaler) -> None:
        self.vec_normalize, self.reward_scaler = vec_normalize, reward_scaler

    @property
    def norm_obs(self) -> bool:
        return self.vec_normalize is not None and self.vec_normalize.norm_obs

    def normalize_obs(self, obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray | dict[str, np.ndarray]:
        return obs if self.vec_normalize is None else self.vec_normalize.normalize_obs(obs)

    def normalize_reward(self, reward: np.ndarray) -> np.ndarray:
        return self.reward_scaler.normalize_reward(reward)
