"""Errors in what the user asked for, as opposed to bugs.

The ``sb3-vsimba`` command (:mod:`sb3_vsimba.cli`) prints a user error as one line, ``sb3-vsimba: error: ...``, and
exits with status 2; any other exception is a bug and keeps its traceback. The user errors are :class:`UsageError`
and its subclasses, plus the failed pre-flight checks that :data:`sb3_vsimba.console.USER_ERRORS` lists.

The subclasses also derive from the builtin type that the raising function documents, so that ``except ValueError``
and ``except FileNotFoundError`` keep working for Python callers.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class UsageError(Exception):
    """A mistake in the command line or the configuration: the message names the problem and the fix."""


class InvalidValueError(UsageError, ValueError):
    """An unknown name (env id, task, algorithm) or an option or hyperparameter value out of range."""


class InputNotFoundError(UsageError, FileNotFoundError):
    """A file or folder the user named does not exist or holds nothing usable (e.g. a log folder without runs)."""


class MissingExtraError(UsageError, ImportError):
    """An optional dependency of what was asked for is not installed: the message names the sb3-vsimba extra."""


def check_auto_or_bool(name: str, value: Any, auto_means: str) -> bool | str:
    """
    ``value`` as ``"auto"`` or a Python bool (NumPy bools too); anything else, ``1`` included, is refused.

    :param name: The keyword, for the message
    :param value: What was passed
    :param auto_means: What ``"auto"`` does, for the message
    :return: ``"auto"``, ``True`` or ``False``
    :raises InvalidValueError: for any other value
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value == "auto":
        return value
    raise InvalidValueError(f"{name} must be 'auto' ({auto_means}), True or False, got {value!r}")
