"""Suite-independent gymnasium wrappers of the pixel pipeline (docs/recipe.md, Environment pipeline).

Per environment, the suite factories build
``simulator -> suite adapter -> ActionRepeat -> [SuccessReward] -> EpisodeSuccess -> PixelObservation``.
The pixel wrapper sits outside the action repeat so that only the last sub-step is rendered.
"""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def frame_space(image_size: int) -> spaces.Box:
    """The observation space of one channel-first RGB frame: ``Box(0, 255, (3, H, W), uint8)``.

    :param image_size: frame height and width ``H = W``
    :return: the frame space
    """
    return spaces.Box(low=0, high=255, shape=(3, image_size, image_size), dtype=np.uint8)


def to_channel_first(frame: Any, shape: tuple[int, ...]) -> np.ndarray:
    """Turn a ``(H, W, 3)`` rendered frame into a contiguous ``(3, H, W)`` uint8 array.

    :param frame: what ``render()`` returned
    :param shape: the expected channel-first shape, checked so that a renderer configured with
        another size fails here rather than in the policy
    :return: the channel-first frame
    """
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise TypeError(
            f"render() must return an (H, W, 3) array; got {type(frame).__name__} "
            f"{getattr(frame, 'shape', '')} (create the env with render_mode='rgb_array')"
        )
    chw = np.ascontiguousarray(frame.transpose(2, 0, 1), dtype=np.uint8)
    if chw.shape != shape:
        raise ValueError(
            f"render() returned a frame of shape {frame.shape} (HWC), expected {shape} (CHW): "
            "render at the size the observation space declares"
        )
    return chw


class ActionRepeat(gym.Wrapper):
    """Repeat each action ``repeat`` times and sum the rewards (docs/recipe.md, Environment pipeline).

    The episode ends at the first sub-step that terminates or truncates. The returned ``info`` is
    the last sub-step's, except that its ``"success"`` (when the suite reports one) is whether any
    sub-step succeeded, so that success reached mid-repeat is not lost, and ``"success_steps"`` counts
    the sub-steps (env steps) that succeeded, for :class:`EpisodeSuccess`'s sustained criterion.

    :param env: the environment to wrap
    :param repeat: sub-steps per agent step (>= 1)
    """

    def __init__(self, env: gym.Env, repeat: int = 2) -> None:
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"action_repeat must be a positive int, got {repeat!r}")
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        total_reward = 0.0
        success_steps = 0
        for _ in range(self.repeat):
            observation, reward, terminated, truncated, info = self.env.step(action)
            total_reward += float(reward)
            success_steps += bool(info.get("success", False))
            if terminated or truncated:
                break
        if "success" in info:
            info = {**info, "success": success_steps > 0, "success_steps": success_steps}
        return observation, total_reward, terminated, truncated, info


class SuccessReward(gym.Wrapper):
    """Sparse reward: 1 if the task succeeded during this agent step, else 0 (docs/recipe.md, Environment pipeline).

    Placed outside :class:`ActionRepeat`, so the reward stays in {0, 1} per agent step rather than
    counting sub-steps.
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, _, terminated, truncated, info = self.env.step(action)
        return observation, float(bool(info["success"])), terminated, truncated, info


class EpisodeSuccess(gym.Wrapper):
    """Put ``info["is_success"]``, whether success was reached so far in this episode, in every info.

    The paper's success rate counts an episode as a success if success was reached at any step
    (docs/recipe.md, Evaluation protocol), while SB3's ``EvalCallback`` and ``Monitor(info_keywords=...)`` read
    ``is_success`` from the last info of the episode only; carrying the running "any" makes the two
    agree. ``info["success"]`` (this step's success) is left as the suite reports it.

    With ``sustained_steps``, every info also carries ``"is_sustained_success"``: whether success held on
    more than ``sustained_steps`` env steps of the episode so far (counted through :class:`ActionRepeat`'s
    ``"success_steps"``), the criterion of the DrM / VRL3 Adroit evaluation code (docs/recipe.md).

    :param env: the environment to wrap (its infos carry ``"success"``)
    :param sustained_steps: env steps with success that a sustained success must exceed (``None``: not recorded)
    """

    def __init__(self, env: gym.Env, sustained_steps: int | None = None) -> None:
        super().__init__(env)
        self._succeeded = False
        self.sustained_steps = sustained_steps
        self._success_steps = 0

    def _flags(self) -> dict[str, bool]:
        flags = {"is_success": self._succeeded}
        if self.sustained_steps is not None:
            flags["is_sustained_success"] = self._success_steps > self.sustained_steps
        return flags

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        self._succeeded = False
        self._success_steps = 0
        return observation, {**info, **self._flags()}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._succeeded = self._succeeded or bool(info["success"])
        self._success_steps += int(info.get("success_steps", bool(info["success"])))
        return observation, reward, terminated, truncated, {**info, **self._flags()}


class PixelObservation(gym.ObservationWrapper):
    """Replace the observation by the rendered frame, channel-first: ``Box(0, 255, (3, H, W), uint8)``.

    Written here rather than using gymnasium's ``AddRenderObservation`` because that one resets the
    env in its constructor to learn the frame shape (a wasted reset, which on Meta-World also draws
    a task variation), and yields channel-last frames. The env must be created with
    ``render_mode="rgb_array"`` at ``image_size``; ``render()`` still returns the ``(H, W, 3)`` frame
    for videos.

    :param env: an env whose ``render()`` returns ``(image_size, image_size, 3)`` uint8 frames
    :param image_size: frame height and width
    """

    def __init__(self, env: gym.Env, image_size: int) -> None:
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"PixelObservation needs an env made with render_mode='rgb_array', got {env.render_mode!r}"
            )
        super().__init__(env)
        self.observation_space = frame_space(image_size)

    def observation(self, observation: Any) -> np.ndarray:
        return to_channel_first(self.env.render(), self.observation_space.shape)


class TerminalFrame(gym.Wrapper):
    """Render the last frame of an episode into ``info["terminal_frame"]`` (as ``render()`` returns it).

    SB3's VecEnvs reset a finished env inside their ``step``, so a VecEnv wrapper above them
    (:class:`sb3_vsimba.vec_env.VecPixelObservation`) cannot render the terminal state any more.
    This wrapper does that one render where the env lives (inside a ``SubprocVecEnv`` worker). It
    must be the outermost wrapper, so that it sees every end of episode the VecEnv sees.

    :param env: an env made with ``render_mode="rgb_array"``
    """

    def __init__(self, env: gym.Env) -> None:
        if env.render_mode != "rgb_array":
            raise ValueError(f"TerminalFrame needs an env made with render_mode='rgb_array', got {env.render_mode!r}")
        super().__init__(env)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            info = {**info, "terminal_frame": self.env.render()}
        return observation, reward, terminated, truncated, info
