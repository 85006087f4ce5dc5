"""DeepMind Control Suite pixel tasks, through shimmy's gymnasium port (docs/recipe.md, DeepMind Control Suite)."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_vsimba.envs.extras import import_extra
from sb3_vsimba.envs.registration import ACTION_REPEAT, DMC_TASKS, unknown_name_error
from sb3_vsimba.envs.rendering import (
    check_image_size,
    check_render_mode,
    check_rendering,
    disable_shadows,
    resolve_camera,
)
from sb3_vsimba.envs.wrappers import ActionRepeat, PixelObservation

#: Camera per domain (docs/recipe.md, DeepMind Control Suite): id 2 (``"y"``) for quadruped, 0 otherwise.
DEFAULT_CAMERAS: dict[str, int] = {"quadruped": 2}


class UnitActions(gym.ActionWrapper):
    """Float32 actions in [-1, 1] (clipped to it), mapped affinely onto the task's bounds.

    Most DMC tasks already take [-1, 1] (then the map is the identity up to dtype); quadruped's
    bounds differ. gymnasium's ``RescaleAction`` would keep dm_control's float64 dtype, which SB3
    warns about.

    :param env: a shimmy DMC env
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._low = env.action_space.low
        self._high = env.action_space.high
        self.action_space = spaces.Box(-1.0, 1.0, shape=env.action_space.shape, dtype=np.float32)

    def action(self, action: np.ndarray) -> np.ndarray:
        unit = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return self._low + (unit + 1.0) * 0.5 * (self._high - self._low)


def make_dmc_env(
    domain: str,
    task: str,
    image_size: int = 84,
    camera: int | str | None = None,
    action_repeat: int = ACTION_REPEAT,
    shadows: bool = True,
    render_mode: str | None = "rgb_array",
) -> gym.Env:
    """A DMC task with pixel observations: ``Box(0, 255, (3, image_size, image_size), uint8)``.

    The task's own 1000-step limit ends an episode with ``truncated=True`` (500 agent steps at
    action repeat 2); ``reset(seed=s)`` seeds the task. Actions are float32 in [-1, 1], rescaled where the
    task's bounds differ (quadruped). Registered as ``vsimba/dmc-<domain>-<task>-v0``.

    :param domain: dm_control domain, e.g. ``"cartpole"``
    :param task: dm_control task, e.g. ``"swingup"``
    :param image_size: frame height and width (84 in the paper, Appendix B)
    :param camera: camera name or id; default :data:`DEFAULT_CAMERAS`, else 0
    :param action_repeat: simulator steps per agent step, rewards summed (2 in the paper, Appendix E)
    :param shadows: render shadows (the default); ``False`` renders faster on CPU but changes
        the images (docs/recipe.md, Headless rendering)
    :param render_mode: must be ``"rgb_array"`` (pixels come from ``render()``)
    :return: the pixel env
    """
    check_render_mode(render_mode)
    if (domain, task) not in DMC_TASKS:
        raise unknown_name_error("DMC task", f"{domain}-{task}", (f"{d}-{t}" for d, t in DMC_TASKS))
    suite = import_extra("dm_control.suite", "dmc")
    compatibility = import_extra("shimmy.dm_control_compatibility", "dmc")
    check_rendering()

    dm_env = suite.load(domain, task)
    model = dm_env.physics.model
    camera_id = resolve_camera(
        DEFAULT_CAMERAS.get(domain, 0) if camera is None else camera,
        [model.id2name(index, "camera") for index in range(model.ncam)],
    )
    check_image_size(image_size, model.vis.global_.offwidth, model.vis.global_.offheight)
    if not shadows:
        disable_shadows(model)
    env: gym.Env = compatibility.DmControlCompatibilityV0(
        dm_env,
        render_mode="rgb_array",
        render_kwargs={"width": image_size, "height": image_size, "camera_id": camera_id},
    )
    env = ActionRepeat(UnitActions(env), action_repeat)
    return PixelObservation(env, image_size)
