"""Optional suite packages: imported when an env is made, with an install hint when missing."""

import importlib
from types import ModuleType

from sb3_vsimba.envs.rendering import configure_mujoco_gl


def import_extra(module: str, extra: str) -> ModuleType:
    """Import a suite's simulator package, after setting the ``MUJOCO_GL`` default.

    The suites are optional extras of sb3-vsimba, so registering their ids imports nothing; the
    package is needed only when an env is made.

    :param module: the module to import, e.g. ``"dm_control.suite"``
    :param extra: the sb3-vsimba extra that installs it, e.g. ``"dmc"``
    :return: the imported module
    """
    configure_mujoco_gl()
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ImportError(
            f"This environment needs {module!r}, which is not installed: run `pip install 'sb3-vsimba[{extra}]'` "
            f"(import failed with: {error})"
        ) from error
