"""Meta-World v3 pixel tasks (metaworld 3.1.1, ``Meta-World/MT1``; docs/recipe.md, Meta-World)."""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_vsimba.envs.extras import import_extra
from sb3_vsimba.envs.registration import ACTION_REPEAT, METAWORLD_TASKS, unknown_name_error
from sb3_vsimba.envs.rendering import check_render_mode, make_mujoco_pixel_env
from sb3_vsimba.envs.wrappers import ActionRepeat, EpisodeSuccess, PixelObservation, SuccessReward

#: The camera of docs/recipe.md, Meta-World: ``corner2`` moved to this position (where the built-in ``corner4`` sits).
CORNER2_POSITION = (0.75, 0.075, 0.7)

#: Seed of the 50 goal/object variations MT1 draws a task from at every reset. Fixed, so that
#: training and evaluation envs share the benchmark's variations, as in Meta-World's MT1 protocol.
VARIATIONS_SEED = 0


class MetaWorldEnv(gym.Env):
    """A ``Meta-World/MT1`` env behind a plain gymnasium boundary: upright frames, seeding ``reset``.

    Meta-World's corner cameras are defined upside down: their image-up axis points below the
    horizon, so their frames come out rotated 180 degrees (docs/recipe.md, Meta-World). This env rotates them back,
    deciding from the camera's orientation at reset rather than from its name. Meta-World's own
    ``reset`` ignores ``seed``; this env seeds Meta-World's generator instead, which is the one
    MT1's task selection draws the goal/object variation from.

    It is a ``gym.Env`` rather than a wrapper so that ``unwrapped`` is this class: Meta-World's
    envs define ``compute_reward(action, obs)``, which SB3's ``check_env`` (looking at
    ``env.unwrapped``) takes for the goal-conditioned interface and then rejects the env.

    :param env: a ``Meta-World/MT1`` env made with ``render_mode="rgb_array"``
    :param camera_id: the id of the camera it renders from (-1: the free camera)
    """

    def __init__(self, env: gym.Env, camera_id: int) -> None:
        self.mt1_env = env
        self.camera_id = camera_id
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.render_mode = env.render_mode
        self.metadata = env.metadata
        self._rotate = False

    @property
    def sawyer_env(self) -> Any:
        """Meta-World's own env (``SawyerXYZEnv``): its MuJoCo ``model`` and ``data``."""
        return self.mt1_env.unwrapped

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.sawyer_env.seed(seed)
        observation, info = self.mt1_env.reset(options=options)
        if self.camera_id >= 0:
            image_up = self.sawyer_env.data.cam_xmat[self.camera_id].reshape(3, 3)[:, 1]
            self._rotate = bool(image_up[2] < 0)
        return observation, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        return self.mt1_env.step(action)

    def render(self) -> np.ndarray:
        frame = self.mt1_env.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if self._rotate else frame

    def close(self) -> None:
        self.mt1_env.close()


def make_metaworld_env(
    task: str,
    sparse: bool = False,
    image_size: int = 84,
    camera: int | str = "corner2",
    action_repeat: int = ACTION_REPEAT,
    shadows: bool = True,
    render_mode: str | None = "rgb_array",
) -> gym.Env:
    """A Meta-World v3 task with pixel observations: ``Box(0, 255, (3, image_size, image_size), uint8)``.

    Every reset draws one of MT1's 50 goal/object variations; 500 simulator steps (250 agent
    steps) end an episode with ``truncated=True``. ``info["success"]`` is whether the task was
    solved during this agent step, ``info["is_success"]`` whether it was solved so far in the
    episode. Registered as ``vsimba/metaworld-<task>[-sparse]-v0``.

    :param task: a Meta-World v3 task name without ``-v3``, e.g. ``"hammer"``
    :param sparse: reward = success in {0, 1} instead of Meta-World's shaped reward
    :param image_size: frame height and width (84 in the paper, Appendix B)
    :param camera: camera name or id; the default ``"corner2"`` is moved to :data:`CORNER2_POSITION`
    :param action_repeat: simulator steps per agent step, rewards summed (2 in the paper, Appendix E)
    :param shadows: render shadows (the default); ``False`` renders faster on CPU but changes
        the images (docs/recipe.md, Headless rendering)
    :param render_mode: must be ``"rgb_array"`` (pixels come from ``render()``)
    :return: the pixel env
    """
    check_render_mode(render_mode)
    if task not in METAWORLD_TASKS:
        raise unknown_name_error("Meta-World v3 task", task, METAWORLD_TASKS)
    import_extra("metaworld", "metaworld")  # registers Meta-World/MT1 with gymnasium
    env, camera_id = make_mujoco_pixel_env(
        "Meta-World/MT1", image_size, camera, shadows, env_name=f"{task}-v3", seed=VARIATIONS_SEED
    )
    model = env.unwrapped.model
    if camera_id >= 0 and model.camera(camera_id).name == "corner2":
        model.cam_pos[camera_id] = CORNER2_POSITION
    env = ActionRepeat(MetaWorldEnv(env, camera_id), action_repeat)
    if sparse:
        env = SuccessReward(env)
    return PixelObservation(EpisodeSuccess(env), image_size)
