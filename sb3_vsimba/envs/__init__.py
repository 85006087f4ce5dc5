"""The paper's pixel tasks as gymnasium environments: ``vsimba/<suite>-<task>-v0``.

Importing this package sets the headless ``MUJOCO_GL`` default and registers every id; neither
imports a simulator. See :data:`PAPER_TASKS` for the paper's 29 tasks.
"""

from sb3_vsimba.envs.adroit import make_adroit_env
from sb3_vsimba.envs.dmc import make_dmc_env
from sb3_vsimba.envs.metaworld import make_metaworld_env
from sb3_vsimba.envs.registration import ENV_IDS, PAPER_TASKS, SUITES, SuiteInfo, register_envs, suite_info
from sb3_vsimba.envs.rendering import RenderingUnavailableError, check_rendering, configure_mujoco_gl
from sb3_vsimba.envs.wrappers import (
    ActionRepeat,
    EpisodeSuccess,
    PixelObservation,
    SuccessReward,
    TerminalFrame,
)

configure_mujoco_gl()
register_envs()

__all__ = [
    "ENV_IDS",
    "PAPER_TASKS",
    "SUITES",
    "ActionRepeat",
    "EpisodeSuccess",
    "PixelObservation",
    "RenderingUnavailableError",
    "SuccessReward",
    "SuiteInfo",
    "TerminalFrame",
    "check_rendering",
    "configure_mujoco_gl",
    "make_adroit_env",
    "make_dmc_env",
    "make_metaworld_env",
    "register_envs",
    "suite_info",
]
