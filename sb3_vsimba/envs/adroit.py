"""Adroit hand pixel tasks (gymnasium-robotics 1.4.2, ``AdroitHand{Door,Hammer,Pen}-v1``; docs/recipe.md, Adroit)."""

import gymnasium as gym

from sb3_vsimba.envs.extras import import_extra
from sb3_vsimba.envs.registration import ACTION_REPEAT, ADROIT_TASKS, SUITES, unknown_name_error
from sb3_vsimba.envs.rendering import check_render_mode, make_mujoco_pixel_env
from sb3_vsimba.envs.wrappers import ActionRepeat, EpisodeSuccess, PixelObservation, SuccessReward

#: The fixed camera used for all three tasks. Of the two cameras every Adroit model has,
#: ``vil_camera`` frames the whole table (hand, object and goal: door and handle, hammer and nail
#: board, pen and target pen); ``fixed`` is a close view from behind the hand that cuts part of
#: the scene off. A fixed camera keeps the background still, which pixel encoders need.
DEFAULT_CAMERA = "vil_camera"

#: Env steps with the goal achieved that an episode must exceed to count as a sustained success: the criterion
#: of the DrM and VRL3 evaluation code that the paper compares against (``info["is_sustained_success"]``).
SUSTAINED_SUCCESS_STEPS: dict[str, int] = {"door": 25, "hammer": 25, "pen": 20}


def make_adroit_env(
    task: str,
    sparse: bool = True,
    image_size: int = 84,
    camera: int | str = DEFAULT_CAMERA,
    action_repeat: int = ACTION_REPEAT,
    shadows: bool = True,
    render_mode: str | None = "rgb_array",
    episode_length: int | None = None,
) -> gym.Env:
    """An Adroit task with pixel observations only (no robot state): ``Box(0, 255, (3, H, W), uint8)``.

    200 simulator steps (100 agent steps; ``episode_length`` changes it) end an episode with
    ``truncated=True``; the tasks never terminate. With ``sparse=True`` (the paper's setting) the reward
    is success in {0, 1} per agent step; gymnasium-robotics' own sparse reward (10 on success, -0.1
    otherwise) is replaced.
    ``info["success"]`` is this agent step's success, ``info["is_success"]`` success so far in the
    episode, ``info["is_sustained_success"]`` whether the goal held on more than
    :data:`SUSTAINED_SUCCESS_STEPS` env steps so far. Registered as ``vsimba/adroit-<task>[-sparse]-v0``.

    :param task: ``"door"``, ``"hammer"`` or ``"pen"``
    :param sparse: reward = success (default) instead of gymnasium-robotics' dense reward
    :param image_size: frame height and width (84 in the paper, Appendix B)
    :param camera: camera name or id, default :data:`DEFAULT_CAMERA`
    :param action_repeat: simulator steps per agent step, rewards summed (2 in the paper, Appendix E)
    :param shadows: render shadows (the default); ``False`` renders faster on CPU but changes
        the images (docs/recipe.md, Headless rendering)
    :param render_mode: must be ``"rgb_array"`` (pixels come from ``render()``)
    :param episode_length: simulator steps per episode (``None``: gymnasium-robotics' 200 for every task; the
        ``pen-v0`` of the DrM / VRL3 code that the paper compares against has 100, docs/guide/sweeps.md)
    :return: the pixel env
    """
    check_render_mode(render_mode)
    if episode_length is None:
        episode_length = SUITES["adroit"].env_steps_per_episode
    if isinstance(episode_length, bool) or not isinstance(episode_length, int) or episode_length < 1:
        raise ValueError(f"episode_length must be a positive int (simulator steps), got {episode_length!r}")
    if task not in ADROIT_TASKS:
        raise unknown_name_error("Adroit task", task, ADROIT_TASKS)
    gymnasium_robotics = import_extra("gymnasium_robotics", "adroit")
    gym.register_envs(gymnasium_robotics)
    env, _ = make_mujoco_pixel_env(
        f"AdroitHand{task.capitalize()}-v1",
        image_size,
        camera,
        shadows,
        reward_type="sparse" if sparse else "dense",
        max_episode_steps=episode_length,
    )
    env = ActionRepeat(env, action_repeat)
    if sparse:
        env = SuccessReward(env)
    return PixelObservation(EpisodeSuccess(env, sustained_steps=SUSTAINED_SUCCESS_STEPS[task]), image_size)
