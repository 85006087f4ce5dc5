"""Sphinx configuration of the sb3-vsimba documentation (Read the Docs theme, markdown pages, autodoc).

Build: ``make docs`` (``sphinx-build -W --keep-going -b html docs docs/_build/html``). The build needs no network:
no intersphinx inventories are fetched; names of SB3, gymnasium and torch appear as plain text.
"""

import os
import sys
from pathlib import Path

DOCS_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS_DIR / "_ext"))
sys.path.insert(0, str(DOCS_DIR.parent))
# Importing the package sets a headless MUJOCO_GL default too; no page renders anything.
os.environ.setdefault("MUJOCO_GL", "egl")

from sb3_vsimba.version import __version__  # noqa: E402

project = "sb3-vsimba"
author = "sb3-vsimba contributors"
copyright = "sb3-vsimba contributors"
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.viewcode",
    "sphinx_rtd_theme",
    "vsimba_docs",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# Every object is documented once, in the module that defines it; packages that re-export names list them with
# links (the ``vsimba-reexports`` directive of ``_ext/vsimba_docs.py``).
autodoc_default_options = {
    "members": True,
    "ignore-module-all": True,
    "show-inheritance": True,
    "member-order": "bysource",
}
autodoc_class_signature = "separated"
autodoc_typehints = "signature"
autoclass_content = "class"
# Methods that only override a gymnasium or torch method would show that library's docstring (not ours, and not
# always valid reST).
autodoc_inherit_docstrings = False
python_use_unqualified_type_names = True

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-vsimba {release}"
html_theme_options = {"navigation_depth": 3, "collapse_navigation": False}
html_static_path = ["_static"]
html_css_files = ["tables.css"]

# The benchmark CSVs the results page draws (``_ext/vsimba_docs.py``).
vsimba_results_dir = str(DOCS_DIR.parent / "benchmarks" / "results")
