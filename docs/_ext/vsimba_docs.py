"""Sphinx extension of the sb3-vsimba documentation.

- ``vsimba-reexports``: lists the names a package re-exports (its ``__all__``) with links to where they are
  documented. Autodoc documents every object once, in the module that defines it, so ``sb3_vsimba.VSimbaSAC``
  and ``sb3_vsimba.vsimba_sac.VSimbaSAC`` do not become two entries of the index.
- A ``missing-reference`` handler resolves references to re-exported names (``:class:`sb3_vsimba.VSimbaSAC```,
  as docstrings write them) to the defining module's entry.
- ``vsimba-figure`` and ``vsimba-table``: the benchmark results page's figures and tables, drawn at build time
  from the CSV files committed in ``benchmarks/results/`` (config value ``vsimba_results_dir``), so the page
  always shows the data in the repository. The PNGs are written into the build's doctree folder, never into the
  source tree.
"""

from __future__ import annotations

import ast
import csv
import importlib
import importlib.util
import inspect
import math
import os
import re
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

from docutils import nodes
from docutils.parsers.rst import directives
from sphinx.addnodes import pending_xref
from sphinx.application import Sphinx
from sphinx.environment import BuildEnvironment
from sphinx.errors import ExtensionError
from sphinx.pycode import ModuleAnalyzer
from sphinx.util.docutils import SphinxDirective


def canonical_name(obj: Any) -> str | None:
    """The name autodoc documents a class or function under (its defining module), ``None`` for other objects."""
    if inspect.ismodule(obj):
        return obj.__name__
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return f"{obj.__module__}.{obj.__qualname__}"
    return None


def resolve_object(dotted: str) -> Any:
    """Import ``a.b.c`` as an attribute path below the longest importable module prefix; ``None`` if it fails."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj: Any = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for part in parts[i:]:
                obj = getattr(obj, part)
        except AttributeError:
            return None
        return obj
    return None


def _xref(target: str, text: str, reftype: str = "obj") -> pending_xref:
    node = pending_xref(
        "", refdomain="py", reftype=reftype, reftarget=target, refexplicit=True, refwarn=True, py_module=None
    )
    node += nodes.literal(text, text, classes=["xref", "py", f"py-{reftype}"])
    return node


def _table(header: list[str], rows: list[list[nodes.Node | str]], widths: list[int] | None = None) -> nodes.table:
    table = nodes.table(classes=["colwidths-auto"])
    group = nodes.tgroup(cols=len(header))
    table += group
    for width in widths or [1] * len(header):
        group += nodes.colspec(colwidth=width)
    head = nodes.thead()
    group += head
    body = nodes.tbody()
    group += body
    for target, cells in ((head, [header]), (body, rows)):
        for cells_row in cells:
            row = nodes.row()
            for cell in cells_row:
                entry = nodes.entry()
                paragraph = nodes.paragraph()
                paragraph += nodes.Text(cell) if isinstance(cell, str) else cell
                entry += paragraph
                row += entry
            target += row
    return table


def plain_text(rst: str) -> str:
    """The first sentence of a reST paragraph as plain text: roles become their target's name, no literals."""

    def role(match: re.Match[str]) -> str:
        target = match.group(1).strip()
        return target[1:].rsplit(".", 1)[-1] if target.startswith("~") else target

    text = re.sub(r":(?:[\w-]+:)+`([^`]+)`", role, " ".join(rst.split()))
    text = text.replace("``", "")
    for end in re.finditer(r"(?<=[a-z0-9)])\.\s", text):
        if not text[: end.start()].endswith(("e.g", "i.e", "cf", "vs")):
            return text[: end.start()]
    return text.rstrip(".")


def _summary_line(obj: Any) -> str:
    doc = inspect.getdoc(obj) if (inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismodule(obj)) else ""
    return plain_text((doc or "").strip().split("\n\n")[0])


class ReexportsDirective(SphinxDirective):
    """``vsimba-reexports <package>``: a table of the package's ``__all__``, each linked to its entry."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        package = importlib.import_module(self.arguments[0])
        names = getattr(package, "__all__", None)
        if names is None:
            raise self.error(f"{package.__name__} has no __all__ to list")
        rows: list[list[nodes.Node | str]] = []
        for name in names:
            obj = getattr(package, name)
            target = canonical_name(obj)
            label = f"{package.__name__}.{name}"
            if name == "__version__":
                cell: nodes.Node | str = nodes.literal(label, label)
                summary = f"the package version, {obj!r}"
            elif target is None:  # data: linked where a doc comment (``#:``) documents it, else shown by value
                defined_in = _defining_module(package, name)
                if defined_in and ("", name) in ModuleAnalyzer.for_module(defined_in).find_attr_docs():
                    cell = _xref(f"{defined_in}.{name}", label, "data")
                    summary = _summary_line_of_data(defined_in, name)
                else:
                    cell = nodes.literal(label, label)
                    summary = f"= {_short_repr(obj)}"
            else:
                cell = _xref(target, label, "mod" if inspect.ismodule(obj) else "obj")
                summary = _summary_line(obj)
            rows.append([cell, summary])
        return [_table(["name", "summary"], rows, [2, 5])]


def _summary_line_of_data(module_name: str, name: str) -> str:
    lines = ModuleAnalyzer.for_module(module_name).find_attr_docs()["", name]
    return plain_text(" ".join(lines))


def _short_repr(obj: Any, limit: int = 60) -> str:
    text = obj.pattern if isinstance(obj, re.Pattern) else repr(obj)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _defining_module(package: ModuleType, name: str) -> str | None:
    """The submodule of ``package`` that assigns ``name`` at its top level (for data, which has no ``__module__``)."""
    obj = getattr(package, name)
    for module_name, module in sorted(_submodules(package).items()):
        if module is not package and getattr(module, name, None) is obj and name in _assigned_names(module):
            return module_name
    return None


def _submodules(package: ModuleType) -> dict[str, ModuleType]:
    prefix = package.__name__ + "."
    return {name: module for name, module in sys.modules.items() if name.startswith(prefix) and module is not None}


def _assigned_names(module: ModuleType) -> set[str]:
    try:
        tree = ast.parse(inspect.getsource(module))
    except (OSError, TypeError):
        return set()
    names = set()
    for node in tree.body:
        targets = (
            node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        )
        names.update(t.id for t in targets if isinstance(t, ast.Name))
    return names


def resolve_reexport(app: Sphinx, env: BuildEnvironment, node: pending_xref, contnode: nodes.Element) -> Any:
    """Resolve a re-exported name to the entry of the defining module.

    ``sb3_vsimba.VSimbaSAC`` anywhere, and a bare name in the docstring of a package that re-exports it
    (``:class:`TensorboardPurge``` in ``sb3_vsimba.checkpoints``).
    """
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    module = node.get("py:module")
    candidates = [target] if target.startswith("sb3_vsimba") else []
    if module and module.startswith("sb3_vsimba"):
        candidates.append(f"{module}.{target}")
    domain = env.get_domain("py")
    for candidate in candidates:
        obj = resolve_object(candidate)
        canonical = None if obj is None else canonical_name(obj)
        if canonical is not None and canonical != candidate:
            return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], canonical, node, contnode)
    return None


# --- benchmark results ----------------------------------------------------------------------------------------


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _load_benchmark_script(app: Sphinx, name: str) -> ModuleType:
    """Import ``benchmarks/<name>.py`` (the repository's scripts are not a package) to reuse its plotting."""
    path = Path(app.config.vsimba_results_dir).parent / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_vsimba_benchmark_{name}", path)
    if spec is None or spec.loader is None:
        raise ExtensionError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def plot_pendulum_learning(app: Sphinx, csv_path: Path, png_path: Path) -> None:
    """Evaluation return per seed and their mean against env steps, with the -200 target of benchmarks/README.md."""
    from matplotlib.figure import Figure

    rows = read_csv(csv_path)
    seeds = sorted({row["seed"] for row in rows}, key=int)
    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.subplots()
    by_step: dict[int, list[float]] = {}
    for seed in seeds:
        seed_rows = sorted((r for r in rows if r["seed"] == seed), key=lambda r: int(r["timesteps"]))
        x = [int(r["timesteps"]) for r in seed_rows]
        y = [float(r["mean_eval_return"]) for r in seed_rows]
        for step, value in zip(x, y, strict=True):
            by_step.setdefault(step, []).append(value)
        ax.plot(x, y, marker="o", markersize=3, linewidth=1, alpha=0.6, label=f"seed {seed}")
    steps = sorted(by_step)
    ax.plot(steps, [statistics.fmean(by_step[s]) for s in steps], color="black", linewidth=2, label="mean")
    ax.axhline(-200, color="gray", linestyle="--", linewidth=0.8, label="target (-200)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean evaluation return")
    ax.set_title('VSimbaSAC("MlpPolicy") on Pendulum-v1', fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False, loc="lower right")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)


def plot_diagnostics_compare(app: Sphinx, csv_path: Path, png_path: Path) -> None:
    """The Figure-2(b)-style panel, drawn by ``benchmarks/diagnostics_compare.py``'s own ``plot``."""
    script = _load_benchmark_script(app, "diagnostics_compare")
    rows = script.read_csv(csv_path)
    script.plot(rows, png_path, "vsimba/dmc-cartpole-swingup-v0, seed 0, batch 32", learning_starts=100)


def table_pendulum_learning(csv_path: Path) -> tuple[list[str], list[list[str]]]:
    rows = read_csv(csv_path)
    steps = sorted({int(r["timesteps"]) for r in rows})
    seeds = sorted({r["seed"] for r in rows}, key=int)
    value = {(r["seed"], int(r["timesteps"])): float(r["mean_eval_return"]) for r in rows}
    body = [[f"seed {seed}", *(f"{value[seed, s]:.0f}" if (seed, s) in value else "" for s in steps)] for seed in seeds]
    means = [statistics.fmean(value[seed, s] for seed in seeds if (seed, s) in value) for s in steps]
    body.append(["mean", *(f"{m:.0f}" for m in means)])
    return ["env steps", *(f"{s:,}" for s in steps)], body


def _pixel_curves(csv_path: Path) -> dict[str, list[tuple[int, float]]]:
    curves: dict[str, list[tuple[int, float]]] = {}
    for row in read_csv(csv_path):
        curves.setdefault(row["pipeline"], []).append((int(row["env_steps"]), float(row["mean_eval_return"])))
    return {name: sorted(points) for name, points in curves.items()}


def plot_pixel_reward_scaling(app: Sphinx, csv_path: Path, png_path: Path) -> None:
    """Evaluation return per pipeline against env steps (``benchmarks/pixel_reward_scaling.py``)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 3.6))
    ax = fig.subplots()
    for name, points in _pixel_curves(csv_path).items():
        ax.plot([x for x, _ in points], [y for _, y in points], marker="o", markersize=3, label=name)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return")
    ax.set_title("DMC cartpole-balance from pixels, default VSimbaSAC", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)


def table_pixel_reward_scaling(csv_path: Path) -> tuple[list[str], list[list[str]]]:
    curves = _pixel_curves(csv_path)
    steps = sorted({x for points in curves.values() for x, _ in points})
    body = [[name, *(f"{dict(points).get(s, float('nan')):.1f}" for s in steps)] for name, points in curves.items()]
    return ["pipeline", *(f"{s:,} env steps" for s in steps)], body


#: Column labels of the architectures of ``benchmarks/diagnostics_compare.py``.
ARCH_LABELS = {"vsimba": "V-Simba", "drqv2": "DrQ-v2", "impala": "IMPALA"}

#: (metric key, label) of the diagnostics table: the last measurement of each architecture.
DIAGNOSTICS_ROWS = [
    ("sharpness", "sharpness"),
    ("dormant_ratio/encoder", "dormant ratio, encoder"),
    ("dormant_ratio/actor", "dormant ratio, actor"),
    ("dormant_ratio/critic", "dormant ratio, critic"),
    ("feature_diversity", "feature diversity"),
    ("feature_norm", "feature norm"),
    ("param_norm", "parameter norm (all)"),
    ("grad_norm", "gradient norm (all)"),
    ("critic_loss", "critic loss"),
]


def table_diagnostics_compare(csv_path: Path) -> tuple[list[str], list[list[str]]]:
    rows = read_csv(csv_path)
    archs = list(dict.fromkeys(r["arch"] for r in rows))
    last = {
        arch: max((r for r in rows if r["arch"] == arch), key=lambda r: int(float(r["timesteps"]))) for arch in archs
    }
    body = []
    for key, label in DIAGNOSTICS_ROWS:
        cells = [label]
        for arch in archs:
            raw = last[arch].get(key, "")
            cells.append(f"{float(raw):.3g}" if raw not in ("", None) and math.isfinite(float(raw)) else "")
        body.append(cells)
    header = [f"{ARCH_LABELS.get(arch, arch)} ({int(float(last[arch]['timesteps'])):,} agent steps)" for arch in archs]
    return ["metric", *header], body


#: CSV stem -> figure drawer, table maker.
PLOTS: dict[str, Callable[[Sphinx, Path, Path], None]] = {
    "pendulum_learning": plot_pendulum_learning,
    "diagnostics_compare": plot_diagnostics_compare,
    "pixel_reward_scaling": plot_pixel_reward_scaling,
}
TABLES: dict[str, Callable[[Path], tuple[list[str], list[list[str]]]]] = {
    "pendulum_learning": table_pendulum_learning,
    "diagnostics_compare": table_diagnostics_compare,
    "pixel_reward_scaling": table_pixel_reward_scaling,
}


def _csv_path(directive: SphinxDirective, stem: str, known: dict[str, Any]) -> Path:
    if stem not in known:
        raise directive.error(f"no drawer for {stem!r}: known results are {sorted(known)} (docs/_ext/vsimba_docs.py)")
    path = Path(directive.config.vsimba_results_dir) / f"{stem}.csv"
    if not path.is_file():
        raise directive.error(f"{path} is missing: commit the benchmark's CSV or drop the figure from the page")
    directive.env.note_dependency(str(path))
    return path


class ResultsFigureDirective(SphinxDirective):
    """``vsimba-figure <csv stem>`` with an optional caption: the CSV's figure, drawn now."""

    required_arguments = 1
    has_content = True
    option_spec = {"alt": directives.unchanged, "width": directives.unchanged}

    def run(self) -> list[nodes.Node]:
        stem = self.arguments[0]
        csv_path = _csv_path(self, stem, PLOTS)
        out_dir = Path(self.env.app.doctreedir) / "vsimba_figures"
        out_dir.mkdir(parents=True, exist_ok=True)
        png_path = out_dir / f"{stem}.png"
        PLOTS[stem](self.env.app, csv_path, png_path)
        # an image path relative to this page's folder, so Sphinx copies it into _images like any other image
        page_dir = Path(self.env.doc2path(self.env.docname)).parent
        uri = os.path.relpath(png_path, page_dir)
        figure = nodes.figure()
        figure += nodes.image(uri=uri, alt=self.options.get("alt", stem), width=self.options.get("width", "100%"))
        if self.content:
            caption = nodes.caption()
            for parsed in self.parse_text_to_nodes("\n".join(self.content)):
                caption.extend(parsed.children if isinstance(parsed, nodes.paragraph) else [parsed])
            figure += caption
        return [figure]


class ResultsTableDirective(SphinxDirective):
    """``vsimba-table <csv stem>``: the CSV's summary table, computed now."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        stem = self.arguments[0]
        header, body = TABLES[stem](_csv_path(self, stem, TABLES))
        return [_table(header, body)]


def drop_empty_globs(app: Sphinx, docname: str, source: list[str]) -> None:
    """Drop a catch-all toctree line ``folder/*`` while every page of ``folder/`` is listed by name in the page.

    ``index.md`` lists the guides in reading order and ends with ``guide/*``, ``api.md`` likewise with ``api/*``,
    so a new page appears without an edit. Sphinx warns about a glob that matches nothing (a warning without a
    type, so ``suppress_warnings`` cannot silence it), which ``-W`` would turn into a failed build.
    """
    text = source[0]
    for folder in re.findall(r"^([\w-]+)/\*[ \t]*$", text, flags=re.MULTILINE):
        listed = set(re.findall(rf"^({re.escape(folder)}/[\w.-]+)[ \t]*$", text, flags=re.MULTILINE))
        pages = {name for name in app.env.found_docs if name.startswith(f"{folder}/") and name.count("/") == 1}
        if pages <= listed:
            text = re.sub(rf"^{re.escape(folder)}/\*[ \t]*\n", "", text, flags=re.MULTILINE)
    source[0] = text


def setup(app: Sphinx) -> dict[str, Any]:
    app.add_config_value("vsimba_results_dir", "", "env", types=[str])
    app.add_directive("vsimba-reexports", ReexportsDirective)
    app.add_directive("vsimba-figure", ResultsFigureDirective)
    app.add_directive("vsimba-table", ResultsTableDirective)
    app.connect("missing-reference", resolve_reexport)
    app.connect("source-read", drop_empty_globs)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
