"""Optional suite packages: imported when an env is made, with an install hint when missing."""

import importlib
import warnings
from types import ModuleType

from sb3_vsimba.envs.rendering import configure_mujoco_gl
from sb3_vsimba.errors import MissingExtraError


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
        with warnings.catch_warnings():
            # dm_control initialises GLFW at import; without a display it warns, and check_rendering's error says why.
            warnings.filterwarnings("ignore", module="glfw")
            return importlib.import_module(module)
    except ImportError as error:
        raise MissingExtraError(
            f"This environment needs {module!r}, which is not installed: run `pip install 'sb3-vsimba[{extra}]'` "
            f"(import failed with: {error})"
        ) from error
