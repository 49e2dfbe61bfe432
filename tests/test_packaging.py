"""The project as a user meets it: a wheel built from the tree, installed into a clean virtual
environment, used from a project that has its own ``policies/`` and ``experiments/`` packages;
an install / uninstall / editable-install cycle that leaves nothing behind; the Python floor.

The clean environment has no pip packages of its own: a ``.pth`` file lends it this interpreter's
site-packages for the dependencies (numpy, cvxpy, ...), so nothing is downloaded. ``.pth`` lines
only add directories, they do not run the ``.pth`` files inside them, so the development install's
editable finder is *not* active there: ``auv_marl`` can only come from the wheel.

The wheel's tests are marked ``routes`` (CI's routes step, ``make test-routes``): they build and
install the package, which the 15-minute suite need not pay for at every run.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SITE = sysconfig.get_paths()["purelib"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
ENV.pop("PYTHONPATH", None)


def readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


#: The snippets of the heavy third-party routes, run by the routes steps (``test_ray``,
#: ``test_rllib``, ``test_torchrl``), not inside the 15-minute suite.
ROUTES = ("ray", "ray[rllib]", "torchrl")


def requirements(block: str) -> list[str]:
    """A snippet's ``# requires: a, b`` first line (the optional packages it needs; ``dist[extra]``
    for a distribution's extra)."""
    m = re.match(r"# requires: (.*)\n", block)
    return [x.strip() for x in m.group(1).split(",")] if m else []


def available(requirement: str) -> bool:
    """A module is importable, or (``dist[extra]``) a distribution and every package its extra
    asks for are installed at versions it admits (ray's wheel carries ``ray.rllib`` whether or not
    ``ray[rllib]`` was, and ray[rllib] pins gymnasium)."""
    import importlib.metadata

    from packaging.requirements import Requirement

    name, _, extra = requirement.partition("[")
    if not extra:
        return importlib.util.find_spec(name) is not None
    try:
        dist = importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        return False
    for line in dist.requires or []:
        req = Requirement(line)
        if req.marker is not None and req.marker.evaluate({"extra": extra.rstrip("]")}):
            try:
                have = importlib.metadata.version(req.name)
            except importlib.metadata.PackageNotFoundError:
                return False
            if not req.specifier.contains(have, prereleases=True):
                return False
    return True


def runnable(blocks: list[str], timesteps: int = 256) -> list[str]:
    """The snippets whose optional packages are installed here, training ones run small (their
    ``TIMESTEPS = ...`` line set to ``timesteps``)."""
    out = []
    for b in blocks:
        if all(available(r) for r in requirements(b)):
            out.append(re.sub(r"^TIMESTEPS = .*$", f"TIMESTEPS = {timesteps}", b, flags=re.M))
    return out


def run_route_snippets(route: str, cwd: Path, timesteps: int = 256) -> subprocess.CompletedProcess:
    """The README's snippets that need ``route`` (one of :data:`ROUTES`), run as one script in
    ``cwd`` (training ones small); fails the test if there is none or it fails."""
    blocks = [b for b in runnable(readme_python_blocks(), timesteps) if route in requirements(b)]
    assert blocks, f"the README has no runnable {route} snippet here"
    script = cwd / f"snippet_{re.sub(r'[^a-z]', '_', route)}.py"
    script.write_text("\n\n".join(blocks))
    return run([sys.executable, str(script)], cwd)


def copy_tree(dst: Path) -> Path:
    """The tracked sources, copied, so that building never writes ``build/`` into the work tree."""
    ls = ["git", "ls-files", "--cached", "--others", "--exclude-standard"]
    files = subprocess.run(ls, cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for rel in files:
        if rel.startswith(("tests/", "docs/", ".ci/")) or not (ROOT / rel).is_file():
            continue
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst / rel)
    return dst


def run(cmd, cwd, timeout=600, env=None) -> subprocess.CompletedProcess:
    r = subprocess.run(
        cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env={**ENV, **(env or {})}
    )
    assert r.returncode == 0, f"{cmd}: {r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return r


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = copy_tree(tmp_path_factory.mktemp("src"))
    out = tmp_path_factory.mktemp("dist")
    run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(out),
            str(src),
        ],
        src,
    )
    (whl,) = out.glob("auv_marl-*.whl")
    return whl


def clean_venv(path: Path) -> Path:
    """A virtual environment whose own site-packages is empty but for a ``.pth`` to our deps."""
    run([sys.executable, "-m", "venv", "--without-pip", str(path)], path.parent)
    py = path / "bin" / "python"
    site = run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], path
    ).stdout.strip()
    Path(site, "_deps_from_test_env.pth").write_text(SITE + "\n")
    return py


def user_project(path: Path) -> Path:
    """A user's RL project with its own ``policies`` and ``experiments`` packages."""
    for pkg in ("policies", "experiments"):
        (path / pkg).mkdir(parents=True)
        (path / pkg / "__init__.py").write_text(f"MINE = {pkg!r}\n")
    return path


@pytest.mark.routes  # a wheel built and installed: the routes step, not the suite
def test_wheel_contents(wheel):
    import zipfile

    names = set(zipfile.ZipFile(wheel).namelist())
    assert "auv_marl/__init__.py" in names
    assert "auv_marl/policies/registry.py" in names and "auv_marl/experiments/cli.py" in names
    assert any(n.startswith("auv_marl/scenario_files/") and n.endswith(".toml") for n in names)
    assert any(n.startswith("auv_marl/policies/tuned/") and n.endswith(".toml") for n in names)
    for pkg in ("auv_marl", "auv_marl/policies", "auv_marl/experiments"):  # PEP 561: typed packages
        assert f"{pkg}/py.typed" in names, pkg
    shipped = sorted(
        f"auv_marl/policies/trained/{p.relative_to(ROOT / 'policies' / 'trained').as_posix()}"
        for p in (ROOT / "policies" / "trained").glob("*/*")
        if p.is_file()
    )
    assert set(shipped) <= names, "a shipped policy's file is missing from the wheel"
    import auv_marl

    assert re.search(rf"auv_marl-{re.escape(auv_marl.__version__)}-", wheel.name)  # one version
    top = {n.split("/")[0] for n in names if not n.startswith("auv_marl-")}
    assert top == {"auv_marl"}, f"the wheel installs top-level names besides auv_marl: {top}"


@pytest.mark.routes  # a wheel built and installed: the routes step, not the suite
def test_wheel_in_user_project_runs_readme(wheel, tmp_path):
    py = clean_venv(tmp_path / "venv")
    run([str(py), "-m", "pip", "install", "--no-deps", "-q", str(wheel)], tmp_path)
    proj = user_project(tmp_path / "proj")
    where = run(
        [str(py), "-c", "import auv_marl, policies; print(auv_marl.__file__); print(policies.MINE)"], proj
    )
    path, mine = where.stdout.split()
    assert Path(path).is_relative_to(tmp_path / "venv") and mine == "policies"
    blocks = [b for b in runnable(readme_python_blocks()) if not set(ROUTES) & set(requirements(b))]
    assert blocks and any("auv_marl.policies" in b for b in blocks)
    assert any("sb3_vec_env" in b for b in blocks) or importlib.util.find_spec("supersuit") is None
    script = proj / "readme_snippets.py"
    script.write_text(
        "\n\n".join(blocks) + "\nimport policies, experiments\nassert policies.MINE == 'policies'\n"
    )
    run([str(py), str(script)], proj)
    r = run([str(tmp_path / "venv" / "bin" / "auv-marl"), "list"], proj)
    assert "paper_wc1" in r.stdout and "etm_mpc" in r.stdout


@pytest.mark.routes  # a wheel built and installed: the routes step, not the suite
def test_install_uninstall_then_editable(wheel, tmp_path):
    """numba's cache must not stay behind in site-packages after ``pip uninstall`` (it made the
    next editable install import ``auv_marl`` as an empty namespace package)."""
    py = clean_venv(tmp_path / "venv")
    site = Path(
        run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path
        ).stdout.strip()
    )
    cache = tmp_path / "cache"
    env = {"XDG_CACHE_HOME": str(cache)}
    run([str(py), "-m", "pip", "install", "--no-deps", "-q", str(wheel)], tmp_path)
    # compiles and caches the kernels (one RK4 step)
    run(
        [
            str(py),
            "-c",
            "import auv_marl; e = auv_marl.parallel_env(); e.reset(seed=0); "
            "e.step({a: e.action_space(a).sample() for a in e.agents})",
        ],
        tmp_path,
        env=env,
    )
    assert list(cache.rglob("*.nbi")), "the kernels were not cached in the user's cache directory"
    assert not list((site / "auv_marl").rglob("*.nb[ic]")), "numba's cache went into site-packages"
    run([str(py), "-m", "pip", "uninstall", "-y", "-q", "auv-marl"], tmp_path)
    assert not (site / "auv_marl").exists(), f"left behind: {list((site / 'auv_marl').rglob('*'))}"
    src = copy_tree(tmp_path / "src")
    run(
        [str(py), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", "-e", str(src)], tmp_path
    )
    r = run(
        [
            str(py),
            "-c",
            "import auv_marl, auv_marl.policies.registry as r; print(auv_marl.parallel_env, r.__file__)",
        ],
        tmp_path,
    )
    assert "function parallel_env" in r.stdout and str(src) in r.stdout


def test_module_names_are_unambiguous():
    """``auv_marl.env`` is the AEC factory (PettingZoo's convention); the env class lives in
    ``auv_marl.formation``, so ``import auv_marl.formation`` gives a module, not a function."""
    import importlib

    import auv_marl

    assert callable(auv_marl.env) and callable(auv_marl.parallel_env)
    mod = importlib.import_module("auv_marl.formation")
    assert mod.FormationEnv is auv_marl.FormationEnv


def test_python_floor():
    """``requires-python`` is what the dependencies need (pettingzoo 1.28 and mpe2 1.2: 3.11), and
    the interpreter running the suite satisfies it; CI runs it on the floor itself."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    floor = tuple(int(x) for x in re.fullmatch(r">=(\d+)\.(\d+)", meta["requires-python"]).groups())
    assert floor == (3, 11)
    assert sys.version_info[:2] >= floor
    if os.environ.get("AUV_MARL_CI_FLOOR"):
        assert sys.version_info[:2] == floor, f"CI must test on the floor {floor}, not {sys.version_info[:2]}"
