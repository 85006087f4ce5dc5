"""The documentation site: ``make docs``'s build passes with warnings as errors, and the API reference documents
every public class and function."""

from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
import re
import subprocess
import sys
import zlib
from pathlib import Path
from types import ModuleType

import pytest

import sb3_vsimba

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"


def public_modules() -> list[ModuleType]:
    """``sb3_vsimba`` and every submodule whose dotted name has no component starting with ``_``."""
    modules = [sb3_vsimba]
    for info in pkgutil.walk_packages(sb3_vsimba.__path__, "sb3_vsimba."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            modules.append(importlib.import_module(info.name))
    return modules


def public_api() -> dict[str, set[str]]:
    """Every public class and function, by its defining name (``module.qualname``), with the names it is public
    under: a module's ``__all__``, or for a module without one, the classes and functions it defines whose names
    do not start with ``_``."""
    api: dict[str, set[str]] = {}
    for module in public_modules():
        names = getattr(module, "__all__", None)
        if names is None:
            names = [
                name
                for name, obj in vars(module).items()
                if not name.startswith("_")
                and (inspect.isclass(obj) or inspect.isfunction(obj))
                and obj.__module__ == module.__name__
            ]
        for name in names:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                api.setdefault(f"{obj.__module__}.{obj.__qualname__}", set()).add(f"{module.__name__}.{name}")
    return api


def read_inventory(path: Path) -> dict[str, set[str]]:
    """Sphinx's ``objects.inv`` (format 2) as ``{"py:class": {names}, ...}``."""
    data = path.read_bytes()
    header_end = 0
    for _ in range(4):  # four plain-text header lines, then the zlib-compressed entries
        header_end = data.index(b"\n", header_end) + 1
    if not data.startswith(b"# Sphinx inventory version 2"):
        raise ValueError(f"{path} is not a version-2 Sphinx inventory")
    inventory: dict[str, set[str]] = {}
    for line in zlib.decompress(data[header_end:]).decode().splitlines():
        match = re.match(r"(.+?)\s+(\S+:\S+)\s+-?\d+\s+\S+\s+.*", line)
        if match:
            inventory.setdefault(match.group(2), set()).add(match.group(1))
    return inventory


def missing_from_reference(inventory: dict[str, set[str]]) -> list[str]:
    """Public modules, classes and functions that no entry of the inventory documents, by their defining name."""
    documented = set().union(*(names for role, names in inventory.items() if role.startswith("py:")))
    modules = inventory.get("py:module", set())
    missing = [module.__name__ for module in public_modules() if module.__name__ not in modules]
    for canonical, names in sorted(public_api().items()):
        if canonical not in documented and not names & documented:
            missing.append(canonical)
    return missing


@pytest.fixture(scope="module")
def built_docs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """``make docs``'s command (``-W --keep-going``), into a temporary folder: nothing is written under docs/."""
    out = tmp_path_factory.mktemp("docs")
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html"]
    command += ["-d", str(out / "doctrees"), str(DOCS), str(out / "html")]
    result = subprocess.run(command, capture_output=True, text=True, env=env, cwd=REPO, timeout=900)
    return out / "html", result


def test_docs_build_without_warnings(built_docs: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    html, result = built_docs
    assert result.returncode == 0, f"sphinx-build -W failed:\n{result.stdout[-4000:]}\n{result.stderr[-8000:]}"
    for page in ("index", "installation", "quickstart", "api", "results", "changelog", "recipe"):
        assert (html / f"{page}.html").is_file(), f"docs/{page}.md was not built"
    guides = {path.stem for path in (DOCS / "guide").glob("*.md")}
    assert {"envs", "replay", "cli", "tuning", "checkpoints", "diagnostics"} <= guides
    for guide in guides:  # every page of docs/guide/ is built and in the navigation
        assert (html / "guide" / f"{guide}.html").is_file()
        assert f'href="guide/{guide}.html"' in (html / "index.html").read_text()
    # the results page shows the figures drawn at build time from the committed CSVs
    results = (html / "results.html").read_text()
    for stem in ("pendulum_learning", "diagnostics_compare"):
        image = html / "_images" / f"{stem}.png"
        assert image.is_file() and image.read_bytes().startswith(b"\x89PNG"), f"{stem}.png was not drawn"
        assert f"_images/{stem}.png" in results
    # the changelog page is CHANGELOG.md
    first_entry = next(line for line in (REPO / "CHANGELOG.md").read_text().splitlines() if line.startswith("## "))
    assert first_entry[3:].split(" (")[0] in (html / "changelog.html").read_text()


def test_api_reference_documents_every_public_name(
    built_docs: tuple[Path, subprocess.CompletedProcess[str]],
) -> None:
    html, result = built_docs
    assert (html / "objects.inv").is_file(), f"the build wrote no inventory:\n{result.stderr[-4000:]}"
    inventory = read_inventory(html / "objects.inv")
    missing = missing_from_reference(inventory)
    assert not missing, f"public names missing from the API reference (docs/api/*.md): {missing}"
    # the top-level names users import are linked from docs/api.md, to the entries of their defining modules
    api_page = (html / "api.html").read_text()
    for name in sb3_vsimba.__all__:
        if name != "__version__":
            assert f"sb3_vsimba.{name}</span>" in api_page, name


def test_missing_name_check_names_what_is_missing() -> None:
    """The check against a made-up inventory: one class and one module left out are named, nothing else."""
    inventory: dict[str, set[str]] = {"py:module": {m.__name__ for m in public_modules()}, "py:class": set()}
    for canonical in public_api():
        inventory["py:class"].add(canonical)
    assert missing_from_reference(inventory) == []
    inventory["py:class"].discard("sb3_vsimba.buffers.FrameStackReplayBuffer")
    inventory["py:module"].discard("sb3_vsimba.vec_env")
    assert missing_from_reference(inventory) == ["sb3_vsimba.vec_env", "sb3_vsimba.buffers.FrameStackReplayBuffer"]
    # a name documented under a re-exporting path counts as documented
    inventory["py:class"].add("sb3_vsimba.FrameStackReplayBuffer")
    assert missing_from_reference(inventory) == ["sb3_vsimba.vec_env"]
