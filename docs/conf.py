"""Sphinx configuration: the Markdown pages of docs/ (myst-parser) and autodoc of the public API.

Build: ``python -m sphinx -W -b html docs OUT_DIR``, warnings as errors, as .ci/run builds it (needs the
``docs`` extra: ``pip install -e '.[docs]'``).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

project = "magnav-hil"
author = "magnav-hil contributors"
copyright = "magnav-hil contributors, Apache-2.0"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "**/.ipynb_checkpoints"]

myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]
# ref.python: unit-like names in docstrings' type fields (m, K, t_s) match attributes of several classes
suppress_warnings = ["myst.xref_missing", "myst.header", "misc.highlighting_failure", "ref.python"]

autosummary_generate = True
autosummary_imported_members = False
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_use_ivar = True  # "Attributes" sections as fields: a dataclass field is described once

html_theme = "alabaster"


# The docstrings are plain text with magnitudes written |B|: reST would read every |…| as a substitution
# reference. Escape the bars outside literal blocks, inline literals and table rows before autodoc parses.
_BAR = re.compile(r"(?<!\\)\|")


def _escape_bars(app: object, what: str, name: str, obj: object, options: object, lines: list[str]) -> None:
    base_indent = 0
    literal_indent: int | None = None  # indentation of the paragraph that opened a literal block
    opens_literal = False
    for i, line in enumerate(lines):
        stripped = line.strip()
        indent = len(line) - len(line.lstrip())
        if literal_indent is not None:
            if not stripped or indent > literal_indent:
                continue
            literal_indent = None
        if opens_literal and stripped:
            literal_indent = base_indent
            opens_literal = False
            if indent > base_indent:
                continue
        if stripped.endswith("::"):
            opens_literal, base_indent = True, indent
        if (stripped.startswith("|") and stripped.endswith("|") and stripped.count("|") > 2) or \
                stripped.startswith(("+-", "+=")):  # a grid table's row or border
            continue
        parts = line.split("``")
        lines[i] = "``".join(p if k % 2 else _BAR.sub(r"\\|", p) for k, p in enumerate(parts))


def setup(app: object) -> None:
    app.connect("autodoc-process-docstring", _escape_bars)  # type: ignore[attr-defined]
