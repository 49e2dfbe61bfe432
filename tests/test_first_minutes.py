"""A user's first minutes: the README says how to install (torch's CPU build first, each extra in
quoted brackets), the Gymnasium id works from a fresh interpreter in its ``module:id`` form, the
training snippets run torch on one thread, and a long ``render`` shows its progress."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from click.testing import CliRunner

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_the_readme_says_how_to_install_torch_first_and_each_extra_quoted():
    install = README[README.index("## Install") :]
    install = install[: install.index("\n## ", 3)]
    torch_at = install.index("pip install torch==2.13.0")
    extras = [m.start() for m in re.finditer(r"pip install -e '\.\[[a-z0-9,]+\]'", install)]
    assert extras and all(torch_at < i for i in extras), "torch's CPU build must come first"
    for extra in ("sb3", "ray", "rllib", "torchrl", "bench"):
        assert f"| `{extra}` |" in install, f"what the {extra} extra enables"
    assert "CUDA" in install and "set_num_threads(1)" in install
    assert "auv_marl:auv_marl/Formation-v1" in install
    assert "None is shipped yet" not in README


def test_the_gymnasium_id_in_its_module_form_works_from_a_fresh_interpreter():
    code = (
        "import gymnasium, sys\n"
        "assert 'auv_marl' not in sys.modules\n"
        "env = gymnasium.make('auv_marl:auv_marl/Formation-v1', scenario='paper_wc1', max_cycles=3)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs.shape)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    without = subprocess.run(
        [sys.executable, "-c", "import gymnasium; gymnasium.make('auv_marl/Formation-v1')"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "NamespaceNotFound" in without.stderr  # why the README gives the module form


def test_the_torch_snippets_run_on_one_thread():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    torch_blocks = [b for b in blocks if re.search(r"from (stable_baselines3|ray\.rllib|torchrl)", b)]
    assert len(torch_blocks) >= 3
    for b in torch_blocks:
        assert "torch.set_num_threads(1)" in b, b[:200]


def test_render_shows_its_progress(tmp_path, monkeypatch):
    import rich.progress

    from auv_marl.experiments.cli import main

    seen = []
    update = rich.progress.Progress.update

    def spy(self, task, **kw):
        seen.append(kw.get("completed"))
        return update(self, task, **kw)

    monkeypatch.setattr(rich.progress.Progress, "update", spy)
    r = CliRunner().invoke(
        main,
        [
            "render",
            "-s",
            "paper_wc1",
            "-m",
            "pd",
            "--steps",
            "20",
            "--every",
            "10",
            "-o",
            str(tmp_path / "a.gif"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert seen[-1] == 20 and len(seen) >= 20


def test_a_learned_method_without_its_extra_names_the_pip_line(monkeypatch):
    import sys

    from auv_marl.experiments.cli import main

    for mod in [m for m in sys.modules if m == "stable_baselines3" or m.startswith("stable_baselines3.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # as if not installed
    r = CliRunner().invoke(main, ["run", "-s", "paper_wc1", "-m", "rl_ppo", "--steps", "2", "-q"])
    assert r.exit_code == 1, r.output
    assert "pip install" in r.output and "auv-marl[sb3]" in r.output and "Traceback" not in r.output
