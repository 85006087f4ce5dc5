"""The package's internal imports: nothing imports the command line (``sb3_vsimba.cli``), and no chain of imports
returns to where it started, counting the imports inside functions and ``if __name__ == "__main__":`` blocks (not
those under ``if TYPE_CHECKING:``, which only a type checker runs)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "sb3_vsimba"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def imported_modules(path: Path) -> dict[str, int]:
    """The package's modules that ``path`` imports anywhere in its code, with the first line importing each."""
    name = module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: dict[str, int] = {}
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {
        id(inner)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
        for statement in node.body
        for inner in ast.walk(statement)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join([*base, *([node.module] if node.module else [])])
            targets = [module, *(f"{module}.{alias.name}" for alias in node.names)]
        else:
            continue
        for target in targets:
            if target in MODULES and target != name:
                found.setdefault(target, node.lineno)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules it imports. An import of an enclosing package is left out: Python runs a package's
    ``__init__`` before any module inside it, so such an edge is no choice of the importing module."""
    return {
        name: {target for target in imported_modules(path) if not name.startswith(f"{target}.")}
        for name, path in MODULES.items()
    }


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` (its modules in import order, the first repeated at the end), ``None`` if it has none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, ())):
            if state.get(target) == 1:
                return [*path[path.index(target) :], target]
            if target not in state and (cycle := visit(target)) is not None:
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_cycle_finder_on_made_up_graphs() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": {"b"}}) == ["b", "c", "b"]


def test_no_module_imports_the_command_line() -> None:
    importers = [
        f"{path.relative_to(REPO)}:{imported_modules(path)['sb3_vsimba.cli']}"
        for name, path in MODULES.items()
        if name != "sb3_vsimba.cli" and "sb3_vsimba.cli" in imported_modules(path)
    ]
    assert not importers, f"the command line imports the trainer and the rest; nothing may import it: {importers}"


def test_internal_imports_have_no_cycle() -> None:
    graph = import_graph()
    assert "sb3_vsimba.train" in graph["sb3_vsimba.cli"]  # the graph sees the imports it is meant to
    cycle = find_cycle(graph)
    assert cycle is None, f"import cycle: {' -> '.join(cycle or [])}"


def test_running_the_trainer_loads_no_command_line() -> None:
    """``python -m sb3_vsimba.train`` reports a user error on one line, as ``sb3-vsimba train`` does, without loading
    ``sb3_vsimba.cli`` or a second copy of the trainer."""
    code = (
        "import runpy, sys\n"
        "sys.argv = ['train', '--env', 'vsimba/dmc-cheeta-run-v0']\n"
        "try:\n"
        "    runpy.run_module('sb3_vsimba.train', run_name='__main__', alter_sys=True)\n"
        "except SystemExit as exit:\n"
        "    print(exit.code, 'sb3_vsimba.cli' in sys.modules, 'sb3_vsimba.train' in sys.modules)\n"
    )
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=240)
    assert result.stdout.split() == ["2", "False", "False"], result.stdout + result.stderr[-3000:]
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("sb3-vsimba: error: Unknown V-Simba env id 'vsimba/dmc-cheeta-run-v0'"), lines
    assert "Traceback" not in result.stderr
