"""Every script in examples/ runs as it stands in its ``--smoke`` mode (seconds), as a user starts it, and the docs
show each one (``docs/examples.md`` includes the files)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((REPO / "examples").glob("*.py"))

#: What each example prints when it worked (a regular expression of its last lines).
EXPECTED = {
    "custom_pixel_env.py": r"replay buffer: FrameStackReplayBuffer; mean return -?[\d.]+ before, -?[\d.]+ after",
    "mujoco_pixels.py": r"mean return [\d.]+ \+/- [\d.]+",
    "her_goal_env.py": r"FetchReach-v4 after 120 steps: success rate [\d.]+",
    "drqv2_comparison.py": r"parameters +[\d,]+ +[\d,]+ +[\d.]+\n.*learn seconds / step.*\n.*evaluation return",
    "resume_after_kill.py": r"killed the training process after its checkpoint at 50 agent steps\n"
    r"(?s:.*)finished at 100 agent steps; evaluated at \[50, 100\]",
    "sweep_from_python.py": r"seed_0: done\n1 runs started; wrote .*scores\.md",
    "evaluate_and_record.py": r"video: videos/agent-step-0-to-step-50\.mp4",
}


def test_every_example_has_an_expected_output() -> None:
    assert {path.name for path in EXAMPLES} == set(EXPECTED)


def test_docs_include_every_example() -> None:
    page = (REPO / "docs" / "examples.md").read_text()
    included = set(re.findall(r"^```\{literalinclude\} \.\./examples/(\S+\.py)$", page, flags=re.MULTILINE))
    assert included == {path.name for path in EXAMPLES}


@pytest.mark.timeout(600)
@pytest.mark.parametrize("example", EXAMPLES, ids=[path.stem for path in EXAMPLES])
def test_example_runs_in_smoke_mode(example: Path, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """In a folder of its own (whatever it writes lands there), one thread, headless rendering."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "RAY_TMPDIR": str(tmp_path_factory.mktemp("r")),  # a short path: Ray's socket paths are limited
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    command = [sys.executable, str(example), "--smoke"]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=540)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{example.name} failed:\n{output[-6000:]}"
    assert re.search(EXPECTED[example.name], result.stdout), f"{example.name} printed:\n{result.stdout[-4000:]}"
    assert "Traceback" not in output, output[-6000:]
