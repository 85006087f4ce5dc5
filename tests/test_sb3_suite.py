"""SB3's own SAC tests, run against VSimbaSAC (docs/guide/sac_compat.md).

The pinned SB3 sdist is downloaded from the package index (its test files are not copied into this repository), the
test files below are extracted, a ``conftest.py`` puts ``VSimbaSAC`` in ``stable_baselines3.SAC``'s place, and
``pytest -k sac`` runs them in a subprocess. Every case must pass except the documented exclusions in
``tests/sb3_suite_exclusions.txt`` (at most 3), which must still fail (a stale exclusion is an error too). Marked
``slow`` (minutes on a 2-core CPU); CI runs it as its own step (``.ci/run``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

SB3_VERSION = "2.9.2"
SB3_TEST_FILES = (
    "test_run.py",
    "test_save_load.py",
    "test_cnn.py",
    "test_predict.py",
    "test_deterministic.py",
    "test_train_eval_mode.py",
    "test_callbacks.py",
    "test_n_step_replay.py",
    "test_tensorboard.py",
    "test_dict_env.py",
)
#: ``pytest -k sac`` cases of those files in SB3 2.9.2.
N_SAC_CASES = 46
EXCLUSIONS_FILE = Path(__file__).with_name("sb3_suite_exclusions.txt")
MAX_EXCLUSIONS = 3

CONFTEST = '''"""Written by sb3-vsimba's tests/test_sb3_suite.py: SB3's tests with VSimbaSAC in SAC's place."""

import stable_baselines3

from sb3_vsimba import VSimbaSAC

stable_baselines3.SAC = VSimbaSAC
'''
# SB3's own pytest settings (its pyproject.toml): the `expensive` marker, and warnings that are not errors.
PYTEST_INI = """[pytest]
markers =
    expensive: marks tests as expensive
filterwarnings =
    ignore::DeprecationWarning
"""


def read_exclusions(path: Path = EXCLUSIONS_FILE) -> dict[str, str]:
    """The excluded test ids (or id prefixes covering all parametrisations) and their reasons."""
    exclusions = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            test_id, _, reason = line.partition(" | ")
            assert reason.strip(), f"{path.name}: the exclusion {test_id!r} needs a reason after ' | '"
            exclusions[test_id.strip()] = reason.strip()
    return exclusions


def is_excluded(test_id: str, exclusions: dict[str, str]) -> bool:
    return any(test_id == e or test_id.startswith(e + "[") for e in exclusions)


def fetch_sb3_tests(destination: Path) -> None:
    """Download SB3's sdist and extract :data:`SB3_TEST_FILES` into ``destination``; skip if the index is out of
    reach."""
    sdist_dir = destination / "sdist"
    command = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:"]
    command += [f"stable-baselines3=={SB3_VERSION}", "-d", str(sdist_dir)]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.skip(f"the package index did not answer in 300 s: SB3 {SB3_VERSION}'s tests were not run")
    if result.returncode != 0:
        last = (result.stderr.strip().splitlines() or ["no output"])[-1]
        pytest.skip(f"cannot download the stable-baselines3=={SB3_VERSION} sdist ({last}): SB3's tests were not run")
    (archive,) = sdist_dir.glob("stable_baselines3-*.tar.gz")
    with tarfile.open(archive) as tar:
        for name in SB3_TEST_FILES:
            member = tar.extractfile(f"stable_baselines3-{SB3_VERSION}/tests/{name}")
            assert member is not None, name
            (destination / name).write_bytes(member.read())
    (destination / "conftest.py").write_text(CONFTEST)
    (destination / "pytest.ini").write_text(PYTEST_INI)


def outcomes(report: Path) -> dict[str, tuple[str, str]]:
    """``test id -> (outcome, message)`` from a JUnit XML report."""
    results = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        test_id = f"{case.get('classname', '').replace('.', '/')}.py::{case.get('name')}"
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            element = case.find(tag)
            if element is not None:
                outcome = "skipped" if tag == "skipped" else "failed"
                message = (element.get("message") or "").splitlines()[0][:300] if element.get("message") else ""
                break
        results[test_id] = (outcome, message)
    return results


def test_exclusions_are_few_and_explained():
    exclusions = read_exclusions()
    assert 0 < len(exclusions) <= MAX_EXCLUSIONS
    assert all(test_id.split("::")[0] in SB3_TEST_FILES for test_id in exclusions)


@pytest.mark.slow
def test_sb3_sac_suite_passes_with_vsimba_sac(tmp_path):
    suite = tmp_path / "sb3_tests"
    suite.mkdir()
    fetch_sb3_tests(suite)
    report = tmp_path / "report.xml"
    command = [sys.executable, "-m", "pytest", "-k", "sac", "-q", "-p", "no:cacheprovider"]
    command += [f"--junitxml={report}", f"--basetemp={tmp_path / 'basetemp'}", *SB3_TEST_FILES]
    repo_root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [repo_root, os.environ.get("PYTHONPATH")]))}
    env.setdefault("MUJOCO_GL", "egl")
    result = subprocess.run(command, cwd=suite, env=env, capture_output=True, text=True, timeout=3600)
    assert report.exists(), result.stdout[-3000:] + result.stderr[-3000:]
    results = outcomes(report)
    summary = (result.stdout.strip().splitlines() or [""])[-1]
    assert len(results) == N_SAC_CASES, f"expected SB3 {SB3_VERSION}'s {N_SAC_CASES} SAC cases: {summary}"

    exclusions = read_exclusions()
    failed = {test_id: message for test_id, (outcome, message) in results.items() if outcome == "failed"}
    unexpected = {test_id: message for test_id, message in failed.items() if not is_excluded(test_id, exclusions)}
    assert not unexpected, "SB3 tests failing with VSimbaSAC:\n" + "\n".join(f"{k}: {v}" for k, v in unexpected.items())
    stale = [e for e in exclusions if not any(is_excluded(test_id, {e: ""}) for test_id in failed)]
    assert not stale, f"excluded but passing now (remove them from {EXCLUSIONS_FILE.name}): {stale}"
    passed = sum(outcome == "passed" for outcome, _ in results.values())
    assert passed >= N_SAC_CASES - len(failed) - 2, summary  # at most the 2 CUDA cases skipped (on a CPU)
