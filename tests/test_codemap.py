"""docs/codemap.md against the code: every module and data file of sb3_vsimba/ is listed once, every listed one
exists, and each module imports only from the groups that its group may use."""

from __future__ import annotations

import re

from test_imports import MODULES, PACKAGE, REPO, import_graph

CODEMAP = REPO / "docs" / "codemap.md"


def read_codemap(text: str) -> tuple[dict[str, str], dict[str, set[str]]]:
    """``({listed name: group}, {group: groups it may use})`` from the page's ``### Group`` sections, each with a
    ``Uses: ...`` line (group names, ``nothing`` or ``everything``) and a table whose first column names modules."""
    members: dict[str, str] = {}
    uses: dict[str, set[str]] = {}
    sections = re.split(r"^### ", text.split("\n## ", 2)[1], flags=re.MULTILINE)[1:]
    for section in sections:
        group = section.splitlines()[0].strip().lower()
        match = re.search(r"^Uses: ([^.]+)\.", section, flags=re.MULTILINE)
        assert match, f"the codemap's group {group!r} has no 'Uses: ...' line"
        uses[group] = {name.strip().lower() for name in match.group(1).split(",")} - {"nothing"}
        for name in re.findall(r"^\| `([^`]+)` \|", section, flags=re.MULTILINE):
            assert name not in members, f"{name} is listed twice in the codemap"
            members[name] = group
    groups = set(uses)
    for group, used in uses.items():
        if "everything" in used:
            uses[group] = groups
        unknown = uses[group] - groups
        assert not unknown, f"the codemap's group {group!r} uses unknown groups {unknown}"
    return members, uses


def module_of(listed: str) -> str:
    return listed if listed == "sb3_vsimba" else f"sb3_vsimba.{listed}"


def forbidden_imports(
    graph: dict[str, set[str]], members: dict[str, str], uses: dict[str, set[str]]
) -> list[tuple[str, str]]:
    """The ``(importer, imported)`` pairs where the imported module's group is neither the importer's nor one that
    the importer's group may use."""
    group = {module_of(name): g for name, g in members.items()}
    return sorted(
        (module, target)
        for module, targets in graph.items()
        for target in targets
        if module in group and target in group and group[target] not in uses[group[module]] | {group[module]}
    )


def test_every_module_and_data_file_is_listed_and_exists() -> None:
    members, _ = read_codemap(CODEMAP.read_text())
    listed_modules = {module_of(name) for name in members if not name.endswith(".yaml") and "/" not in name}
    listed_files = {name for name in members if "/" in name}
    assert listed_modules == set(MODULES), (
        f"add to docs/codemap.md: {sorted(set(MODULES) - listed_modules)}; "
        f"listed but missing: {sorted(listed_modules - set(MODULES))}"
    )
    data_files = {
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*")
        if path.is_file() and path.suffix not in (".py", ".pyc") and "__pycache__" not in path.parts
    }
    assert listed_files == data_files, f"data files: in sb3_vsimba/ {sorted(data_files)}, listed {sorted(listed_files)}"


def test_modules_import_only_from_the_groups_they_may_use() -> None:
    members, uses = read_codemap(CODEMAP.read_text())
    assert uses["command line"] == set(uses)  # the CLI may use everything ...
    assert not any("command line" in used for group, used in uses.items() if group != "command line")  # nothing else
    wrong = forbidden_imports(import_graph(), members, uses)
    assert not wrong, f"imports that docs/codemap.md's groups forbid: {wrong}"


def test_the_import_check_finds_a_forbidden_import() -> None:
    """A made-up map and graph: the networks importing an env and anything importing the CLI are found."""
    page = """# Map\n\n## Modules\n\n### Foundations\n\nUses: nothing.\n\n| module | what |\n|---|---|\n| `errors` | e |
\n### Networks\n\nUses: foundations.\n\n| module | what |\n|---|---|\n| `policies` | p |\n
### Environments\n\nUses: foundations.\n\n| module | what |\n|---|---|\n| `envs` | v |\n
### Command line\n\nUses: everything.\n\n| module | what |\n|---|---|\n| `cli` | c |\n\n## Next\n"""
    members, uses = read_codemap(page)
    assert members == {"errors": "foundations", "policies": "networks", "envs": "environments", "cli": "command line"}
    graph = {
        "sb3_vsimba.policies": {"sb3_vsimba.errors", "sb3_vsimba.envs"},
        "sb3_vsimba.envs": {"sb3_vsimba.cli"},
        "sb3_vsimba.cli": {"sb3_vsimba.policies", "sb3_vsimba.envs", "sb3_vsimba.errors"},
    }
    assert forbidden_imports(graph, members, uses) == [
        ("sb3_vsimba.envs", "sb3_vsimba.cli"),
        ("sb3_vsimba.policies", "sb3_vsimba.envs"),
    ]
