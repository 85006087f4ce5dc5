"""`sb3-vsimba` as a user runs it: a user error is one line on stderr, `sb3-vsimba: error: ...`, and exit status 2;
`--debug` or SB3_VSIMBA_DEBUG=1 adds its traceback; a bug keeps its traceback (exit status 1)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_vsimba.buffers import InsufficientMemoryError
from sb3_vsimba.checkpoints import InsufficientDiskSpaceError
from sb3_vsimba.cli import main
from sb3_vsimba.console import USER_ERRORS
from sb3_vsimba.envs import RenderingUnavailableError
from sb3_vsimba.errors import InputNotFoundError, InvalidValueError, MissingExtraError, UsageError

ENV_ID = "vsimba/dmc-cartpole-balance-v0"
PREFIX = "sb3-vsimba: error: "

pytestmark = pytest.mark.timeout(300)


def sb3_vsimba(tmp_path: Path, *args: str, **env: str | None) -> subprocess.CompletedProcess:
    environment = {**os.environ, "MUJOCO_GL": "egl", **env}
    environment = {key: value for key, value in environment.items() if value is not None}
    command = [sys.executable, "-m", "sb3_vsimba.cli", *args]
    return subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=240)


def train_args(tmp_path: Path, *extra: str) -> list[str]:
    """A tiny cartpole run (episodes of 125 agent steps, a 100-transition buffer) into tmp_path."""
    return ["train", "--env", ENV_ID, "-f", str(tmp_path / "logs"), "--eval-freq", "-1", "--env-kwargs",
            "action_repeat:8", "-n", "50", *extra]  # fmt: skip


def assert_user_error(result: subprocess.CompletedProcess, *fragments: str) -> str:
    """One line on stderr, the error's, with every fragment in it, and exit status 2; the line."""
    assert result.returncode == 2, result.stderr[-3000:]
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(PREFIX), result.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0]
    return lines[0]


def test_user_errors_are_usage_errors_or_failed_preflight_checks():
    assert (UsageError, RenderingUnavailableError, InsufficientMemoryError, InsufficientDiskSpaceError) == USER_ERRORS
    # They keep the builtin types their functions document.
    assert issubclass(InvalidValueError, ValueError) and issubclass(InputNotFoundError, FileNotFoundError)
    assert issubclass(MissingExtraError, ImportError) and issubclass(InsufficientMemoryError, MemoryError)
    assert not issubclass(ValueError, USER_ERRORS) and not issubclass(RuntimeError, USER_ERRORS)


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["train", "--env", "vsimba/dmc-cheeta-run-v0"], ["Unknown V-Simba env id", "vsimba/dmc-cheetah-run-v0"]),
        (["train", "--env", ENV_ID, "-n", "many"], ["-n/--n-timesteps: invalid int value: 'many'", "train -h"]),
        (["plot", "empty", "--out", "figures"], ["No evaluations.npz with evaluations under empty", "--eval-freq"]),
    ],
    ids=["unknown-id", "bad-option-value", "empty-log-folder"],
)
def test_a_user_error_is_one_line_and_status_2(tmp_path, args, fragments):
    (tmp_path / "empty").mkdir()
    assert_user_error(sb3_vsimba(tmp_path, *args), *fragments)
    assert not (tmp_path / "figures").exists()


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["train", "--env", "Pendulm-v1"], ["Unknown gymnasium env id 'Pendulm-v1'", "Did you mean: Pendulum-v1"]),
        (["train", "--env", ENV_ID, "--keep-checkpoints", "0"], ["--keep-checkpoints: expected an int >= 1"]),
        (["train", "--env", ENV_ID, "--resume", "nothing"], ["--resume nothing: "]),
        (["train", "--env", ENV_ID, "--without-replay"], ["--without-replay goes with --resume RUN_DIR"]),
        (["fly"], ["invalid choice: 'fly'", "`sb3-vsimba -h`"]),
        (["enjoy", "--env", ENV_ID, "-f", "nothing"], ["train first"]),
        (["enjoy", "--env", ENV_ID, "-n", "0"], ["--n-episodes must be at least 1"]),
        (["plot", "missing", "--out", "figures"], ["missing is not a folder"]),
    ],
    ids=[
        "unknown-gym-id",
        "bad-value",
        "no-run-to-resume",
        "no-replay-without-resume",
        "no-command",
        "never-trained",
        "no-episodes",
        "no-logs",
    ],
)
def test_more_user_errors_in_process(tmp_path, monkeypatch, capsys, args, fragments):
    # The same handler as above, without the cost of a process per case.
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        main(args)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.splitlines()) == 1 and err.startswith(PREFIX), err
    for fragment in fragments:
        assert fragment in err


def test_failed_preflight_checks_are_user_errors(tmp_path):
    # The replay buffer at full capacity (1e8 stacks of 84x84 RGB frames) does not fit in RAM.
    memory = sb3_vsimba(tmp_path, *train_args(tmp_path, "--hyperparams", "buffer_size:100000000"))
    assert_user_error(memory, "FrameStackReplayBuffer at full capacity", "bytes", "smaller buffer_size")
    # Ten million checkpoints do not fit on the disk: refused before the first training step.
    disk = train_args(tmp_path, "--checkpoint-freq", "10", "--keep-checkpoints", "10000000")
    assert_user_error(sb3_vsimba(tmp_path, *disk, "--hyperparams", "buffer_size:100"), "10000001 checkpoint(s)")
    assert not list((tmp_path / "logs").rglob("*.zip"))
    # A GL backend that cannot render here: GLFW without a display (its failed probe's objects are dropped quietly).
    glfw = sb3_vsimba(tmp_path, *train_args(tmp_path), MUJOCO_GL="glfw", DISPLAY=None, WAYLAND_DISPLAY=None)
    assert_user_error(glfw, "cannot render offscreen with MUJOCO_GL=glfw")


@pytest.mark.parametrize("switch", ["--debug", "SB3_VSIMBA_DEBUG=1"])
def test_debug_shows_the_traceback_of_a_user_error(tmp_path, switch):
    args = ["train", "--env", "vsimba/dmc-cheeta-run-v0"]
    if switch == "--debug":
        result = sb3_vsimba(tmp_path, *args, "--debug")
    else:
        result = sb3_vsimba(tmp_path, *args, SB3_VSIMBA_DEBUG="1")
    assert result.returncode == 2
    lines = result.stderr.splitlines()
    assert lines[0] == "Traceback (most recent call last):" and "check_env_id" in result.stderr
    assert lines[-1].startswith(f"{PREFIX}Unknown V-Simba env id")
    assert lines[-2].startswith("sb3_vsimba.errors.InvalidValueError: Unknown V-Simba env id")


def test_sb3_vsimba_debug_0_is_off(monkeypatch, capsys):
    monkeypatch.setenv("SB3_VSIMBA_DEBUG", "0")
    with pytest.raises(SystemExit):
        main(["train", "--env", "vsimba/dmc-cheeta-run-v0"])
    assert capsys.readouterr().err.startswith(f"{PREFIX}Unknown V-Simba env id")


def test_a_bug_keeps_its_traceback(tmp_path):
    # Any other exception, here a ZeroDivisionError inside a command, is not reported as a user error.
    code = "from sb3_vsimba import cli\ncli.COMMANDS['plot'] = lambda argv: 1 / 0\ncli.main(['plot'])\n"
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert result.returncode == 1
    assert result.stderr.startswith("Traceback (most recent call last):")
    assert result.stderr.splitlines()[-1] == "ZeroDivisionError: division by zero"
    assert PREFIX not in result.stderr
