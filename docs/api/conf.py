"""Sphinx configuration of the API reference: built from the docstrings (autodoc), the CLI from
its click definitions (sphinx-click), and the env's and the registry's tables from the code itself
(the ``auv-table`` directive below), and the JSON output's schema from the file the package ships
(``auv-schema``), so that none of them can drift from what runs.

Build: ``sphinx-build -W -b html docs/api docs/api/_build`` (``tests/test_docs.py`` does, with
warnings as errors)."""

from __future__ import annotations

import numpy as np
from docutils import nodes
from docutils.parsers.rst import Directive, directives
from docutils.statemachine import StringList

import auv_marl

project = "auv-marl"
release = version = auv_marl.__version__
extensions = ["sphinx.ext.autodoc", "sphinx_click"]
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_typehints = "description"
autodoc_inherit_docstrings = False  # the third-party base classes' docstrings are in other formats
# no intersphinx: its inventories would be fetched over the network at every build
exclude_patterns = ["_build"]
html_theme = "alabaster"


def _rows(kind: str) -> tuple[list[str], list[list[str]]]:
    if kind == "observation":
        from auv_marl.layout import FIELD_DOCS

        layout = auv_marl.parallel_env("paper_wc1").layout
        rows = []
        for name in layout.names:
            sl = layout.slice(name)
            lo, hi = float(np.min(layout.low[sl])), float(np.max(layout.high[sl]))
            shape = "×".join(map(str, layout.shape(name)))
            rows.append([f"``{name}``", shape, f"[{lo:g}, {hi:g}]", FIELD_DOCS.get(name, "")])
        return ["field", "shape (paper_wc1)", "bounds", "content"], rows
    if kind == "info":
        return ["key"], [[f"``{k}``"] for k in auv_marl.INFO_KEYS]
    if kind == "methods":
        from auv_marl.policies.registry import list_methods

        return ["method", "what it is"], [[f"``{m}``", d] for m, d in list_methods().items()]
    if kind == "parameters":
        from auv_marl.policies.parameters import RANGES, method_keys
        from auv_marl.policies.registry import SPECS

        scripted = [s for s in SPECS.values() if not s.learned]
        rows = []
        for key, rng in RANGES.items():
            takers = [s.name for s in scripted if key in method_keys(s)]
            rows.append([f"``{key}``", rng.describe(), ", ".join(takers)])
        return ["parameter", "type and range", "methods that take it"], rows
    if kind == "scenarios":
        return ["preset", "what it is"], [[f"``{n}``", d] for n, d in auv_marl.list_scenarios().items()]
    if kind == "units":
        from auv_marl.experiments.output import UNITS

        def unit(u):
            return ", ".join(f"{k}: ``{v}``" for k, v in u.items()) if isinstance(u, dict) else f"``{u}``"

        return ["quantity key", "unit"], [[f"``{k}``", unit(u)] for k, u in UNITS.items()]
    raise ValueError(f"auv-table: unknown table {kind!r}")


class AuvTable(Directive):
    """``.. auv-table:: observation | info | methods | parameters | scenarios``: a table computed
    from the code."""

    required_arguments = 1
    option_spec = {"caption": directives.unchanged}

    def run(self):
        header, rows = _rows(self.arguments[0])
        lines = [f".. list-table:: {self.options.get('caption', '')}", "   :header-rows: 1", ""]
        for row in [header, *rows]:
            cells = [str(c).replace("\n", " ") or "—" for c in row]
            lines.append(f"   * - {cells[0]}")
            lines += [f"     - {c}" for c in cells[1:]]
        node = nodes.section()
        self.state.nested_parse(StringList(lines, source="auv-table"), self.content_offset, node)
        return node.children


class AuvSchema(Directive):
    """``.. auv-schema::``: the JSON Schema of the CLI's JSON output, as the package ships it."""

    def run(self):
        from auv_marl.experiments.output import SCHEMA_PATH

        text = SCHEMA_PATH.read_text()
        node = nodes.literal_block(text, text)
        node["language"] = "json"
        return [node]


def setup(app):
    app.add_directive("auv-table", AuvTable)
    app.add_directive("auv-schema", AuvSchema)
    return {"parallel_read_safe": True}
