"""The API reference (``docs/api``, Sphinx): it builds from the docstrings with warnings as errors,
and holds what a user looks for: every public module, the env's and the registry's tables computed
from the code, and every CLI command."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
pytest.importorskip("sphinx_click")

import auv_marl  # noqa: E402
from auv_marl.policies.registry import list_methods  # noqa: E402

pytestmark = pytest.mark.routes
ROOT = Path(__file__).resolve().parents[1]


def text(path: Path) -> str:
    return html.unescape(re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", path.read_text())))


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("api")
    src = out / "src"
    shutil.copytree(ROOT / "docs" / "api", src, ignore=shutil.ignore_patterns("_build"))
    html_dir = out / "html"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html", str(src), str(html_dir)]
    r = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    return html_dir


def test_reference_builds_without_warnings_and_documents_every_module(built):
    modules = text(built / "py-modindex.html")
    for mod in ("auv_marl.formation", "auv_marl.core", "auv_marl.wrappers", "auv_marl.policies.registry"):
        assert mod in modules
    env = text(built / "env.html")
    assert "FormationEnv" in env and "FormationCore" in env and "Truncation" in env


def test_no_module_is_left_out(built):
    """Every module of the three packages has its entry, but the CLI's (its own page) and those a
    package re-exports whole (documented there, once)."""
    import importlib
    import pkgutil

    index = (built / "py-modindex.html").read_text()
    missing = []
    for pkg in ("auv_marl", "auv_marl.policies", "auv_marl.experiments"):
        for info in pkgutil.walk_packages(importlib.import_module(pkg).__path__, pkg + "."):
            if info.name == "auv_marl.experiments.cli" or f">{info.name}<" in index:
                continue
            mod = importlib.import_module(info.name)
            parent = importlib.import_module(info.name.rpartition(".")[0])
            names = set(getattr(mod, "__all__", ()))
            if not (names and names <= set(getattr(parent, "__all__", ()))):
                missing.append(info.name)
    assert not missing, f"add these to docs/api: {missing}"


def test_tables_are_the_codes(built):
    tables = text(built / "tables.html")
    layout = auv_marl.parallel_env("paper_wc1").layout
    for name in layout.names:
        assert f" {name} " in tables
    for key in auv_marl.INFO_KEYS:
        assert f" {key} " in tables
    for method in list_methods():
        assert f" {method} " in tables
    for preset in auv_marl.list_scenarios():
        assert f" {preset} " in tables


def test_every_cli_command_is_documented(built):
    from auv_marl.experiments.cli import main

    cli = text(built / "cli.html")
    for name, cmd in main.commands.items():
        assert f"auv-marl {name}" in cli
        for p in cmd.params:
            for opt in p.opts:
                if opt.startswith("--"):
                    assert opt in cli, (name, opt)


def test_the_json_output_is_documented(built):
    """The JSON page holds the rules, every quantity's unit and the schema every ``--json`` and
    ``tables.json`` is validated against (tests/test_experiments.py)."""
    from auv_marl.experiments.output import UNITS, schema

    page = text(built / "json.html")
    assert "Every number is labelled" in page and "A quantity has one unit everywhere" in page
    for kind in ("compare", "run", "list", "reproduce"):
        assert f"auv-marl/{kind}/1" in page and f'"{kind}"' in page
    for key in UNITS:
        assert f" {key} " in page, key
    assert set(schema()["$defs"]) >= {"stat", "units", "compare", "run", "list", "reproduce"}
