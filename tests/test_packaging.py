"""The sdist and the wheel as a user gets them: they hold zoo_hyperparams/, pass `twine check`, and an install of the
wheel outside the checkout trains with the paper's values from the YAML; editable installs and plain checkouts read
the repository's folder.

The package is built from a copy of the source tree (a build writes ``*.egg-info`` and ``build/`` into its source)
without build isolation (no download: the running env's setuptools). Fresh venvs get the heavy dependencies from the
running env through a ``.pth`` file (``--system-site-packages`` would give the base interpreter's, not this env's).
"""

import email
import os
import shutil
import site
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest
import yaml

from sb3_vsimba.version import __version__

ROOT = Path(__file__).resolve().parent.parent
YAML_FILES = sorted(path.name for path in (ROOT / "zoo_hyperparams").glob("*.yml"))
#: The paper's numbers that `sb3-vsimba report` reads: package data, in the sdist and the wheel.
PAPER_RESULTS = "sb3_vsimba/data/paper_results.yaml"
ENV_ID = "vsimba/dmc-cartpole-balance-v0"
RUN_NAME = "vsimba-dmc-cartpole-balance-v0"
#: What a build from a fresh clone does not see: .gitignore's entries and caches.
NOT_SOURCE = (".git", ".venv", "venv", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis")
NOT_SOURCE += ("logs", "runs", "_build")

pytestmark = pytest.mark.timeout(300)


def run(command: list, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    """Run ``command`` without the checkout on its path; fail with its output."""
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    result = subprocess.run(
        [str(part) for part in command], cwd=cwd, env=env, capture_output=True, text=True, timeout=240, **kwargs
    )
    assert result.returncode == 0, f"{command} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A copy of the source tree, without what .gitignore leaves out of the repository."""
    copy = tmp_path_factory.mktemp("source") / "sb3-vsimba"
    shutil.copytree(ROOT, copy, ignore=shutil.ignore_patterns(*NOT_SOURCE))
    return copy


@pytest.fixture(scope="module")
def dist(source, tmp_path_factory) -> dict[str, Path]:
    """``python -m build`` of the copy: the sdist, then the wheel built from the unpacked sdist."""
    out = tmp_path_factory.mktemp("dist")
    run([sys.executable, "-m", "build", "--no-isolation", "--outdir", out, source], cwd=source)
    (sdist,) = out.glob("*.tar.gz")
    (wheel,) = out.glob("*.whl")
    return {"sdist": sdist, "wheel": wheel}


def fresh_venv(path: Path) -> Path:
    """A venv without pip whose site-packages come first and then the running env's; its python."""
    run([sys.executable, "-m", "venv", "--without-pip", path], cwd=path.parent)
    python = path / "bin" / "python"
    purelib = run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=path).stdout.strip()
    parents = site.getsitepackages() + ([site.getusersitepackages()] if site.ENABLE_USER_SITE else [])
    (Path(purelib) / "_running_env.pth").write_text("\n".join(parents) + "\n")
    return python


def pip_install(python: Path, *args) -> None:
    run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "-q", *args], cwd=python.parent)


def where_sb3_vsimba(python: Path, cwd: Path) -> tuple[Path, Path]:
    """The imported package's folder and its zoo_hyperparams folder, for ``python`` run in ``cwd``."""
    code = "import sb3_vsimba.train as t; print(t.__file__); print(t.ZOO_HYPERPARAMS)"
    module, folder = run([python, "-c", code], cwd=cwd).stdout.split()
    return Path(module).parent, Path(folder)


def test_sdist_and_wheel_hold_the_yaml_and_every_module(dist):
    assert YAML_FILES == ["sac.yml", "vsimba_sac.yml"]
    prefix = f"sb3_vsimba-{__version__}"
    with tarfile.open(dist["sdist"]) as sdist:
        for name in YAML_FILES:
            member = sdist.extractfile(f"{prefix}/zoo_hyperparams/{name}")
            assert member.read() == (ROOT / "zoo_hyperparams" / name).read_bytes(), name
        assert sdist.extractfile(f"{prefix}/{PAPER_RESULTS}").read() == (ROOT / PAPER_RESULTS).read_bytes()
    with zipfile.ZipFile(dist["wheel"]) as wheel:
        for name in YAML_FILES:
            assert wheel.read(f"sb3_vsimba/zoo_hyperparams/{name}") == (ROOT / "zoo_hyperparams" / name).read_bytes()
        # Every module of the source tree (a subpackage missing from setup.py's list, or without __init__.py, is not).
        modules = {name for name in wheel.namelist() if name.endswith(".py")}
        assert modules == {str(path.relative_to(ROOT)) for path in (ROOT / "sb3_vsimba").rglob("*.py")}
        assert wheel.read(PAPER_RESULTS) == (ROOT / PAPER_RESULTS).read_bytes()
        metadata = email.message_from_bytes(wheel.read(f"{prefix}.dist-info/METADATA"))
        entry_points = wheel.read(f"{prefix}.dist-info/entry_points.txt").decode()
    # One version, from sb3_vsimba/version.py, with its CHANGELOG entry.
    assert metadata["Version"] == __version__ and metadata["Name"] == "sb3-vsimba"
    assert f"\n## {__version__}" in (ROOT / "CHANGELOG.md").read_text()
    assert "sb3-vsimba = sb3_vsimba.cli:main" in entry_points


def test_twine_check_passes(dist):
    result = run([sys.executable, "-m", "twine", "check", "--strict", dist["sdist"], dist["wheel"]], cwd=ROOT)
    assert result.stdout.count("PASSED") == 2, result.stdout


def test_wheel_trains_outside_the_checkout_with_the_yaml_values(dist, tmp_path):
    python = fresh_venv(tmp_path / "venv")
    pip_install(python, dist["wheel"])
    outside = tmp_path / "outside"
    outside.mkdir()
    package, folder = where_sb3_vsimba(python, outside)
    venv = (tmp_path / "venv").resolve()
    assert package.is_relative_to(venv) and not package.is_relative_to(ROOT), package
    assert folder == package / "zoo_hyperparams"

    overrides = {"buffer_size": 100, "learning_starts": 20, "batch_size": 8}
    command = [python.parent / "sb3-vsimba", "train", "--env", ENV_ID, "-n", "40", "-f", "logs", "--eval-freq", "-1"]
    command += ["--num-threads", "1", "--env-kwargs", "action_repeat:8", "--hyperparams"]
    command += [f"{key}:{value}" for key, value in overrides.items()]
    run(command, cwd=outside)

    params = outside / "logs" / "vsimba_sac" / f"{RUN_NAME}_1" / RUN_NAME
    with open(params / "config.yml") as file:
        used = dict(yaml.load(file, Loader=yaml.UnsafeLoader))
    with open(ROOT / "zoo_hyperparams" / "vsimba_sac.yml") as file:
        paper = yaml.safe_load(file)[ENV_ID]
    assert paper["learning_rate"] == 1e-4 and paper["n_steps"] == 3  # the paper's Table 2 values, as a sanity check
    gamma = min(max(1 - 5 / (1000 / 8), 0.95), 0.995)  # the heuristic discount of 125 agent steps per episode
    assert used == {**paper, **overrides, "gamma": pytest.approx(gamma)}
    assert (params.parent / f"{RUN_NAME}.zip").is_file()


def test_editable_install_and_plain_checkout_read_the_repository_folder(source, tmp_path):
    python = fresh_venv(tmp_path / "venv")
    # A plain checkout: the package is imported from the current folder.
    package, folder = where_sb3_vsimba(python, source)
    assert package == source / "sb3_vsimba" and folder == source / "zoo_hyperparams"
    # `pip install -e .` (`make install`): the same folder, from anywhere.
    pip_install(python, "--no-build-isolation", "-e", source)
    outside = tmp_path / "outside"
    outside.mkdir()
    package, folder = where_sb3_vsimba(python, outside)
    assert package == source / "sb3_vsimba" and folder == source / "zoo_hyperparams"
