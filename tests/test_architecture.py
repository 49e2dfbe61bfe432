"""The layering the README promises, on full dotted module names.

The repository's folders ``auv_marl/``, ``policies/`` and ``experiments/`` install as the packages
``auv_marl``, ``auv_marl.policies`` and ``auv_marl.experiments`` (``package-dir`` in
``pyproject.toml``). The rules, checked on the source (so a lazy import inside a function counts):

- the env (``auv_marl`` outside its two subpackages) never imports ``auv_marl.policies`` or
  ``auv_marl.experiments``; ``auv_marl.policies`` never imports ``auv_marl.experiments``;
- nothing imports the bare names ``policies`` or ``experiments``: they are not what the project
  installs, and in a user's project they are the user's own packages;
- within the env, and within ``auv_marl.policies``, imports go one way: no import cycle (a lazy
  import that only dodges a cycle at import time is still one).
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: repository folder -> the dotted package it installs as
PACKAGES = {"auv_marl": "auv_marl", "policies": "auv_marl.policies", "experiments": "auv_marl.experiments"}
BARE = ("policies", "experiments")


def module_name(path: Path) -> str:
    """The dotted name ``path`` (a .py file of the repository) installs or imports as."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    parts[0] = PACKAGES.get(parts[0], parts[0])
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def from_module(node: ast.ImportFrom, package: str) -> str:
    """The full dotted module of ``from ... import``, relative levels resolved against ``package``."""
    if not node.level:
        return node.module or ""
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imported_modules(path: Path, name: str | None = None) -> set[str]:
    """Every module ``path`` (whose dotted name is ``name``, by default :func:`module_name`)
    imports, relative imports resolved to full dotted names (``from m import x`` yields ``m`` and
    ``m.x``, since x may be a submodule)."""
    name = name or module_name(path)
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mod = from_module(node, package)
            names.add(mod)
            names |= {f"{mod}.{a.name}" for a in node.names}
    return names


def sources(folder: str) -> list[Path]:
    files = sorted((ROOT / folder).rglob("*.py"))
    assert files, folder
    return files


def _within(mod: str, package: str) -> bool:
    return mod == package or mod.startswith(package + ".")


def test_module_names():
    assert module_name(ROOT / "policies" / "mpc.py") == "auv_marl.policies.mpc"
    assert module_name(ROOT / "experiments" / "__init__.py") == "auv_marl.experiments"
    assert module_name(ROOT / "auv_marl" / "formation.py") == "auv_marl.formation"
    rel = imported_modules(ROOT / "policies" / "registry.py")
    assert "auv_marl.policies.parameters" in rel  # `from .parameters import ...` resolved


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("auv_marl", ("auv_marl.policies", "auv_marl.experiments")),
        ("policies", ("auv_marl.experiments",)),
    ],
)
def test_layering(folder, forbidden):
    bad = {}
    for f in sources(folder):
        hits = sorted(m for m in imported_modules(f) if any(_within(m, p) for p in forbidden))
        if hits:
            bad[str(f.relative_to(ROOT))] = hits
    assert not bad, f"layering violated: {bad}"


def bare_imports(path: Path, name: str | None = None) -> list[str]:
    return sorted(m for m in imported_modules(path, name) if any(_within(m, b) for b in BARE))


@pytest.mark.parametrize("folder", ["auv_marl", "policies", "experiments", "tests"])
def test_no_bare_package_names(folder):
    bad = {str(f.relative_to(ROOT)): bare_imports(f) for f in sources(folder) if bare_imports(f)}
    assert not bad, (
        f"imports of names the project does not install (use auv_marl.policies / auv_marl.experiments): {bad}"
    )


@pytest.mark.parametrize(
    "line, caught",
    [
        ("import policies", True),
        ("import policies.registry", True),
        ("from policies import registry", True),
        ("from experiments.cli import main", True),
        ("from auv_marl.policies import registry", False),
        ("from . import registry", False),  # inside auv_marl.experiments: auv_marl.experiments.registry
        ("import policies_of_mine", False),
    ],
)
def test_checker_catches_a_bare_import(tmp_path, line, caught):
    """The rule above is not vacuous: it catches every spelling of a bare import, and only those."""
    f = tmp_path / "probe.py"
    f.write_text(line + "\n")
    assert bool(bare_imports(f, "auv_marl.experiments.probe")) == caught


def test_bare_names_are_not_installed(tmp_path):
    """From a directory of the user's, the installed project exposes only ``auv_marl``."""
    code = (
        "import importlib.util, auv_marl.policies, auv_marl.experiments\n"
        "print(importlib.util.find_spec('policies'), importlib.util.find_spec('experiments'))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["None", "None"]


# ------------------------------------------------------------------ private names stay in their module
def _is_module(dotted: str) -> bool:
    import importlib.util

    try:
        return importlib.util.find_spec(dotted) is not None
    except (ImportError, ValueError, AttributeError):
        return False


def private_uses(path: Path, name: str | None = None) -> list[str]:
    """Another module's underscore names used by ``path``: ``from m import _x`` and ``m._x``
    (``m`` a name bound to one of our modules by an import; dunders are not private, and the
    standard library's documented underscore API, such as ``os._exit``, is not ours to judge)."""
    name = name or module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    modules, hits = {}, []

    def ours(mod: str) -> bool:
        return mod == "auv_marl" or mod.startswith("auv_marl.")

    def private(attr: str) -> bool:
        return attr.startswith("_") and not (attr.startswith("__") and attr.endswith("__"))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    modules[a.asname] = a.name
                else:
                    root = a.name.split(".")[0]
                    modules[root] = root
        elif isinstance(node, ast.ImportFrom):
            mod = from_module(node, package)
            for a in node.names:
                if private(a.name) and ours(mod):
                    hits.append(f"from {mod} import {a.name}")
                elif _is_module(f"{mod}.{a.name}"):
                    modules[a.asname or a.name] = f"{mod}.{a.name}"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            chain, v = [], node.value
            while isinstance(v, ast.Attribute):
                chain.append(v.attr)
                v = v.value
            if isinstance(v, ast.Name) and v.id in modules:
                dotted = ".".join([modules[v.id], *reversed(chain)])
                if ours(dotted) and (not chain or _is_module(dotted)):
                    hits.append(f"{dotted}.{node.attr}")
    return sorted(set(hits))


@pytest.mark.parametrize("folder", ["auv_marl", "policies", "experiments", "tests"])
def test_no_private_names_across_modules(folder):
    bad = {str(f.relative_to(ROOT)): private_uses(f) for f in sources(folder) if private_uses(f)}
    assert not bad, f"another module's private names used (make them public, or keep them inside): {bad}"


@pytest.mark.parametrize(
    "line, caught",
    [
        ("from auv_marl.dynamics import _rhs_one", True),
        ("from auv_marl import dynamics\ndynamics._rhs_one", True),
        ("import auv_marl.dynamics as d\nd._rhs_one", True),
        ("import auv_marl\nauv_marl.dynamics._rhs_one", True),
        ("from auv_marl import dynamics\ndynamics.rk4_batch", False),
        ("class A:\n    def f(self):\n        return self._x", False),
        ("from __future__ import annotations", False),
        ("import os\nos._exit", False),  # the standard library's documented API
        ("from .. import dynamics\ndynamics._rhs_one", True),  # a relative import of ours
    ],
)
def test_private_checker(tmp_path, line, caught):
    f = tmp_path / "probe.py"
    f.write_text(line + "\n")
    assert bool(private_uses(f, "auv_marl.experiments.probe")) == caught


# ------------------------------------------------------------------ no import cycles
def module_edges(path: Path, name: str, modules: set[str]) -> set[str]:
    """The modules of ``modules`` that ``path`` (dotted name ``name``) imports, a function-local
    import included: ``import a.b`` is an edge to ``a.b``; ``from a import b`` to the submodule
    ``a.b`` when it is one, else to ``a`` (a name defined in ``a``). A package's ``__init__`` counts
    only when a name defined there is imported, since Python runs every parent package first
    anyway (that is no cycle)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in modules}
        elif isinstance(node, ast.ImportFrom):
            mod = from_module(node, package)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if sub in modules:
                    out.add(sub)
                elif mod in modules:
                    out.add(mod)
    out.discard(name)
    return out


def import_graph(folders=tuple(PACKAGES)) -> dict[str, set[str]]:
    """module -> the modules of ours it imports (:func:`module_edges`), over every .py file of
    ``folders``."""
    files = {module_name(f): f for folder in folders for f in sources(folder)}
    return {m: module_edges(f, m, set(files)) for m, f in files.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: each strongly connected component of more than one module
    (Tarjan's algorithm, iterative), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return sorted(found)


def _layer(mod: str) -> str:
    """Which layer a module of ours is in: "policies", "experiments" or the env ("auv_marl")."""
    for sub in ("auv_marl.policies", "auv_marl.experiments"):
        if _within(mod, sub):
            return sub
    return "auv_marl"


@pytest.mark.parametrize("layer", ["auv_marl", "auv_marl.policies"])
def test_no_import_cycles(layer):
    """Within the env, and within the policies, every import goes one way: no module imports
    (however indirectly, a function-local import counted) a module that imports it."""
    graph = {
        m: {d for d in deps if _layer(d) == layer} for m, deps in import_graph().items() if _layer(m) == layer
    }
    assert len(graph) > 5, sorted(graph)
    assert not cycles(graph), f"import cycles in {layer}: {cycles(graph)}"


def test_the_cycle_finder_finds_cycles(tmp_path):
    """:func:`cycles` and :func:`module_edges` are not vacuous: a two-module cycle through a
    function-local import is found, a package importing its submodule is not a cycle, and nor is
    a submodule importing a sibling through the package (``from . import sibling``)."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import A\n")
    (pkg / "a.py").write_text("from . import b\nA = 1\n")
    (pkg / "b.py").write_text("def f():\n    from .a import A\n    return A\n")
    (pkg / "c.py").write_text("from pkg import A\n")
    mods = {"pkg", "pkg.a", "pkg.b", "pkg.c"}
    graph = {
        m: module_edges(pkg / (f"{m.split('.')[-1]}.py" if "." in m else "__init__.py"), m, mods)
        for m in mods
    }
    assert graph == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.b"}, "pkg.b": {"pkg.a"}, "pkg.c": {"pkg"}}
    assert cycles(graph) == [["pkg.a", "pkg.b"]]


#: facts with one home: (what, a regular expression for a second home, the one file allowed)
ONE_HOME = [
    ("agent names", r"""f["']auv_\{i\}""", "auv_marl/layout.py"),
    (
        "thread pins",
        r"""["'](OMP|OPENBLAS|MKL|NUMBA)_NUM_THREADS["']""",
        "auv_marl/threads.py",
    ),
    (
        "action width",
        r"""\((self\.n|B, n|n|self\.num_envs|self\.n_episodes, self\.n_agents|8, n), 5\)""",
        None,
    ),
]


def second_homes(pattern: str, home: str | None, paths, root: Path = ROOT) -> list[str]:
    """The files (relative to ``root``) other than ``home`` whose text matches ``pattern``."""
    rx = re.compile(pattern)
    rels = [p.relative_to(root).as_posix() for p in paths]
    return [r for p, r in zip(paths, rels) if r != home and rx.search(p.read_text())]


@pytest.mark.parametrize("what, pattern, home", ONE_HOME, ids=[w for w, *_ in ONE_HOME])
def test_a_fact_is_written_in_one_place(what, pattern, home):
    """The agent names (``layout.agent_names``), the thread pins (``threads.pin_threads``) and the
    action width (``layout.ACTION_SIZE``) are each written once in the package's code."""
    paths = [p for folder in PACKAGES for p in sources(folder)]
    assert not second_homes(pattern, home, paths), f"{what}: written outside its home"


@pytest.mark.parametrize(
    "what, line",
    [
        ("agent names", 'names = [f"auv_{i}" for i in range(3)]'),
        ("thread pins", 'for v in ("OMP_NUM_THREADS",):\n    os.environ.setdefault(v, "1")'),
        ("action width", "a = np.zeros((self.n, 5))"),
    ],
)
def test_the_one_home_check_finds_a_second_home(tmp_path, what, line):
    (tmp_path / "x.py").write_text(line + "\n")
    _, pattern, home = next(h for h in ONE_HOME if h[0] == what)
    assert second_homes(pattern, home, [tmp_path / "x.py"], tmp_path) == ["x.py"]
