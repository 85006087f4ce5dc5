"""How a console command reports a user error: one line, ``sb3-vsimba: error: MESSAGE``, and exit status 2.

Shared by the ``sb3-vsimba`` command (:mod:`sb3_vsimba.cli`) and ``python -m sb3_vsimba.train``. It lives below
both so that the trainer never imports the command line, which imports the trainer.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import NoReturn

from sb3_vsimba.buffers import InsufficientMemoryError
from sb3_vsimba.checkpoints import InsufficientDiskSpaceError
from sb3_vsimba.envs import RenderingUnavailableError
from sb3_vsimba.errors import UsageError

#: The exceptions that are mistakes in what the user asked for, not bugs: ``sb3-vsimba`` reports them on one line.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError,  # the command line, the YAML, a missing input or optional package (sb3_vsimba.errors)
    RenderingUnavailableError,  # pre-flight: no OpenGL backend renders offscreen (names the packages to install)
    InsufficientMemoryError,  # pre-flight: the replay buffer at full capacity does not fit in memory
    InsufficientDiskSpaceError,  # pre-flight: the checkpoints do not fit on the disk
)

#: Set to 1 (or pass ``--debug``) to see the traceback of a user error.
DEBUG_ENV = "SB3_VSIMBA_DEBUG"


@contextmanager
def parser_errors_raise() -> Iterator[None]:
    """Make argparse parsers raise :class:`~sb3_vsimba.errors.UsageError` instead of printing their usage and exiting.

    Patched on the class because rl-zoo3 builds its parser inside ``rl_zoo3.train.train``, out of reach of a subclass.
    """

    def error(parser: argparse.ArgumentParser, message: str) -> NoReturn:
        raise UsageError(f"{message} (`{parser.prog} -h` lists the options)")

    original = argparse.ArgumentParser.error
    argparse.ArgumentParser.error = error  # type: ignore[method-assign,assignment]
    try:
        yield
    finally:
        argparse.ArgumentParser.error = original  # type: ignore[method-assign]


def run_command(command: Callable[[list[str]], object], argv: Sequence[str] | None = None) -> None:
    """Run ``command(argv)``, reporting a user error (:data:`USER_ERRORS`) as one line on stderr and exit status 2.

    ``--debug`` (anywhere in ``argv``, removed before ``command`` sees it) or ``SB3_VSIMBA_DEBUG=1`` prints the
    error's traceback first. Any other exception is a bug and propagates with its traceback.

    :param command: the command, given the arguments
    :param argv: command-line arguments (``sys.argv[1:]`` when ``None``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    try:
        with parser_errors_raise():
            command([arg for arg in argv if arg != "--debug"])
    except USER_ERRORS as error:
        if debug:
            traceback.print_exc()
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"sb3-vsimba: error: {message}", file=sys.stderr)
        sys.exit(2)
