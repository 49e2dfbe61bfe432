"""What an adversary's files and names get: nothing runs code it was not given, and nothing is
written where it was not told.

- A scenario or file name that would leave the output directory (``../``, an absolute path, a
  symlink) is refused, naming the allowed characters.
- A planted file at every load site (a trained policy's weights, architecture and normaliser, the
  SB3 ``model.zip`` and pickled normaliser auv-marl no longer reads, a training checkpoint and each
  of its members, an earlier version's checkpoint with its pickled env, an old pickled checkpoint)
  runs nothing: each payload below would create a marker file if unpickled (the negative control
  shows it does), and the marker never appears. Statically, no module unpickles where it reads.
- A stored result's JSON is proven by its npz: an edited metric or a NaN token is recomputed.
- Tuning and training write to their output directory; shipping into an installed package is
  refused, naming where it would write.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from auv_marl.experiments.cli import main
from auv_marl.scenarios import ScenarioError, load_scenario, save_scenario


class _Payload:
    """Unpickling this runs ``os.system`` (the attack): it touches the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _evil(marker: Path) -> bytes:
    return pickle.dumps(_Payload(marker))


def test_the_payload_runs_when_unpickled_the_negative_control(tmp_path):
    marker = tmp_path / "ran"
    pickle.loads(_evil(marker))
    assert marker.exists()


def _cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


# ---------------------------------------------------------------------------- path confinement
@pytest.mark.parametrize(
    "name", ["../../ESCAPED", "/tmp/ESCAPED", "a/b", "..", ".hidden", "-x", "", "a" * 101]
)
def test_a_scenario_name_that_is_not_one_safe_path_component_is_refused(tmp_path, name):
    sc = load_scenario("paper_wc1")
    path = tmp_path / "evil.toml"
    text = save_scenario(sc, path).read_text().replace('name = "paper_wc1"', f"name = {json.dumps(name)}", 1)
    path.write_text(text)
    with pytest.raises(ScenarioError, match=r"scenario\.name must be 1-100 characters of letters, digits"):
        load_scenario(path)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        r = _cli("run", "-s", path, "-m", "pd", "--steps", 2, "-o", tmp_path / "out" / "a", "-q")
    finally:
        os.chdir(cwd)
    assert r.exit_code == 2 and "scenario.name" in r.output and "Traceback" not in r.output
    assert not list(tmp_path.rglob("*ESCAPED*")) and not Path("/tmp/ESCAPED__pd__seed0.npz").exists()


def test_a_symlink_in_the_output_directory_is_not_followed_out_of_it(tmp_path):
    from auv_marl.experiments.paths import PathError, confined

    outside = tmp_path / "outside.npz"
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.npz").symlink_to(outside)
    with pytest.raises(PathError, match="outside"):
        confined(out, "run.npz")
    assert confined(out, "other.npz") == out.resolve() / "other.npz"


def test_a_scenario_file_with_odd_characters_gets_a_safe_stem(tmp_path):
    from auv_marl.experiments.sweep import Job

    weird = tmp_path / "my scenario;$(x)..toml"
    save_scenario(load_scenario("paper_wc1"), weird)
    stem = Job(str(weird), "pd", 0).stem
    assert "/" not in stem and " " not in stem and ";" not in stem and "$" not in stem


# ------------------------------------------------------------------------- planted files: policies
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny trained rl_trigger folder (its real files), to plant payloads in copies of."""
    pytest.importorskip("stable_baselines3")
    from auv_marl.experiments import train as tr

    d = tmp_path_factory.mktemp("trained")
    hyper = {"n_episodes": 2, "n_steps": 16, "batch_size": 80, "n_epochs": 1, "net_arch": [16]}
    tr.train("rl_trigger", 160, seed=0, out_dir=d, hyper=hyper, checkpoint_s=0.0)
    return d


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _load(d: Path):
    from auv_marl.formation import FormationEnv
    from auv_marl.policies.registry import load_team

    sc = load_scenario("paper_wc1").replace(duration=0.2)
    return load_team(d, sc, FormationEnv(sc).layout)


def test_the_loader_reads_no_model_zip_nor_pickled_normaliser(tmp_path, trained):
    d = _copy(trained, tmp_path / "p")
    marker = tmp_path / "ran"
    (d / "model.zip").write_bytes(_evil(marker))  # a planted SB3 archive ...
    (d / "normaliser.pkl").write_bytes(_evil(marker))  # ... and a pickled normaliser
    team = _load(d)  # loads from the weights, the JSON config and the npz alone
    assert team.agents and team.policy.stored is not None and not marker.exists()


@pytest.mark.parametrize("member", ["policy.pt", "policy.pt (zip)", "normaliser.npz"])
def test_a_planted_weights_or_normaliser_file_is_refused_and_runs_nothing(tmp_path, trained, member):
    import torch

    d = _copy(trained, tmp_path / "p")
    marker = tmp_path / "ran"
    if member == "policy.pt":
        (d / "policy.pt").write_bytes(_evil(marker))  # a plain pickle where the weights belong
    elif member == "policy.pt (zip)":
        torch.save({"w": _Payload(marker)}, d / "policy.pt")  # torch's own format, holding the payload
    else:
        np.savez(d / "normaliser.npz", obs_mean=np.array([_Payload(marker)], dtype=object))
    name = member.split()[0]
    with pytest.raises(ValueError, match=name.replace(".", r"\.")):
        _load(d)
    assert not marker.exists()


def test_a_policy_json_that_is_not_strict_json_or_names_another_network_is_refused(tmp_path, trained):
    d = _copy(trained, tmp_path / "p")
    cfg = json.loads((d / "policy.json").read_text())
    for bad, words in (
        ({**cfg, "net_arch": [16, 16]}, "not the weights"),
        ({**cfg, "activation": "os.system"}, "activation"),
        ({**cfg, "net_arch": "16"}, "net_arch"),
        ({**cfg, "format": 99}, "format"),
    ):
        (d / "policy.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=words):
            _load(d)
    (d / "policy.json").write_text(json.dumps(cfg).replace("-1.5", "NaN"))
    with pytest.raises(ValueError, match="strict JSON"):
        _load(d)


def test_a_planted_shipped_policy_reached_through_the_registry_runs_nothing(tmp_path, trained, monkeypatch):
    from auv_marl.formation import FormationEnv
    from auv_marl.policies import registry

    monkeypatch.setattr(registry, "TRAINED_DIR", tmp_path / "trained")
    d = _copy(trained, tmp_path / "trained" / "rl_trigger")
    marker = tmp_path / "ran"
    (d / "policy.pt").write_bytes(_evil(marker))
    sc = load_scenario("paper_wc1").replace(duration=0.2)
    with pytest.raises(ValueError, match="policy.pt"):
        registry.make_team("rl_trigger", sc, FormationEnv(sc).layout)
    assert not marker.exists()


# ------------------------------------------------------------------- planted files: checkpoints
def _rewrite(zip_path: Path, member: str, data: bytes) -> None:
    with zipfile.ZipFile(zip_path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members[member] = data
    with zipfile.ZipFile(zip_path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)


def _state(zip_path: Path) -> dict:
    with zipfile.ZipFile(zip_path) as z:
        return json.loads(z.read("state.json"))


CHECKPOINT_PLANTS = [
    "env.pkl",  # an earlier version's pickled env, planted beside the rest
    "format 1",  # an earlier version's state
    "parameters.pt",
    "arrays.npz",  # an object array (a pickle inside the npz)
    "env tree",  # the env's state tree naming a callable where its type goes
    "truncated",
    "old pickle",
]


@pytest.mark.parametrize("member", CHECKPOINT_PLANTS)
def test_a_planted_or_damaged_checkpoint_is_refused_and_runs_nothing(tmp_path, trained, member):
    from auv_marl.experiments import train as tr

    d = _copy(trained, tmp_path / "p")
    marker = tmp_path / "ran"
    ckpt = d / "checkpoint.zip"
    if member == "env.pkl":
        _rewrite(ckpt, "env.pkl", _evil(marker))
    elif member == "format 1":
        _rewrite(ckpt, "state.json", json.dumps({**_state(ckpt), "format": 1}).encode())
    elif member == "parameters.pt":
        _rewrite(ckpt, "parameters.pt", _evil(marker))
    elif member == "arrays.npz":
        buf = io.BytesIO()
        np.savez(buf, **{"env.returns": np.array([_Payload(marker)], dtype=object)})
        _rewrite(ckpt, "arrays.npz", buf.getvalue())
    elif member == "env tree":
        state = _state(ckpt)
        state["env"]["node"]["type"] = "posix.system"
        _rewrite(ckpt, "state.json", json.dumps(state).encode())
    elif member == "truncated":
        ckpt.write_bytes(ckpt.read_bytes()[:5000])
    else:  # an earlier version's pickled checkpoint, alone in the folder
        ckpt.unlink()
        (d / "checkpoint.pkl").write_bytes(_evil(marker))
    hyper = {"n_episodes": 2, "n_steps": 16, "batch_size": 80, "n_epochs": 1, "net_arch": [16]}
    with pytest.raises(tr.CheckpointError) as err:
        tr.train("rl_trigger", 320, seed=0, out_dir=d, hyper=hyper, resume=True)
    assert not marker.exists()
    msg = str(err.value)
    assert "checkpoint" in msg and "\n" not in msg
    if member in ("env.pkl", "format 1"):
        assert "earlier auv-marl" in msg and "start the run again" in msg
    if member == "arrays.npz":
        assert "allow_pickle" in msg
    if member == "env tree":
        assert "env is posix.system but this run builds" in msg
    r = _cli("train", "-m", "rl_trigger", "--timesteps", 320, "-o", d, "--resume", "-q")
    assert r.exit_code != 0 and "Traceback" not in r.output and "checkpoint" in r.output
    assert not marker.exists()


def test_a_checkpoint_of_another_configuration_is_refused_naming_where_it_differs(tmp_path, trained):
    """The env is rebuilt from the run's settings: a checkpoint whose state does not fit it (here
    its settings edited to 3 episodes, the state saved for 2) is refused, naming the path."""
    from auv_marl.experiments import train as tr

    d = _copy(trained, tmp_path / "p")
    ckpt = d / "checkpoint.zip"
    state = _state(ckpt)
    state["meta"]["hyper"]["n_episodes"] = 3
    _rewrite(ckpt, "state.json", json.dumps(state).encode())
    with pytest.raises(
        tr.CheckpointError, match=r"checkpoint's env\.\S+ is \(10,.* but this run builds \(15,"
    ):
        tr.train("rl_trigger", 320, seed=0, out_dir=d, resume=True)


#: the pickle family: a module whose loader runs what a file names
PICKLERS = {
    "pickle",
    "_pickle",
    "cPickle",
    "cloudpickle",
    "dill",
    "joblib",
    "shelve",
    "marshal",
    "pickletools",
}
#: what of them writes, or names an error: never a load
WRITERS = {"dumps", "dump", "PicklingError", "HIGHEST_PROTOCOL", "DEFAULT_PROTOCOL"}
#: stable-baselines3's loaders (they unpickle)
SB3_LOADERS = {"PPO", "A2C", "SAC", "TD3", "DQN", "BaseAlgorithm", "VecNormalize"}


def _dotted(node) -> str:
    import ast

    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def _unpickling_sites(source: str) -> list[str]:
    """Where ``source`` could unpickle: a pickle-family loader imported or used, ``torch.load``
    without ``weights_only=True``, ``np.load`` without ``allow_pickle=False``, an SB3 ``load``,
    ``read_pickle``; lazy imports inside functions count."""
    import ast

    tree = ast.parse(source)
    names: dict[str, str] = {}  # local name -> the pickle-family module it is
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PICKLERS:
                    names[a.asname or a.name.split(".")[0]] = a.name
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in PICKLERS:
            out += [f"line {node.lineno}: from {node.module} import {a.name}" for a in node.names]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            base = _dotted(node.value)
            if base in names and node.attr not in WRITERS:
                out.append(f"line {node.lineno}: {base}.{node.attr}")
            if node.attr in ("read_pickle", "Unpickler", "load_from_zip_file"):
                out.append(f"line {node.lineno}: .{node.attr}")
        if isinstance(node, ast.Call):
            func = _dotted(node.func)
            kw = {k.arg: k.value for k in node.keywords}

            def const(name, value, kw=kw):
                return isinstance(kw.get(name), ast.Constant) and kw[name].value is value

            if func == "torch.load" and not const("weights_only", True):
                out.append(f"line {node.lineno}: torch.load without weights_only=True")
            if func in ("np.load", "numpy.load") and not const("allow_pickle", False):
                out.append(f"line {node.lineno}: np.load without allow_pickle=False")
            if func.endswith(".load") and func.split(".")[0] in SB3_LOADERS:
                out.append(f"line {node.lineno}: {func}")
    return out


def test_the_load_site_checker_finds_what_would_unpickle():
    bad = (
        "import pickle as p\nimport numpy as np\nimport torch\n"
        "def f(x):\n    from cloudpickle import loads\n    p.loads(x)\n    np.load(x)\n"
        "    torch.load(x)\n    PPO.load(x)\n    np.load(x, allow_pickle=False)\n    p.dumps(x)\n"
    )
    found = _unpickling_sites(bad)
    assert len(found) == 5, found
    assert not _unpickling_sites("import pickle\npickle.dumps(1)\n")


def test_no_module_unpickles_at_a_load_site():
    """Over every module of the three packages: nothing that reads a file can unpickle it. The
    training checkpoint's module and the state module import no pickle-family module at all
    (``experiments/sweep.py`` uses ``pickle.dumps`` to check that an error crosses processes)."""
    root = Path(__file__).resolve().parents[1]
    found = {}
    for folder in ("auv_marl", "policies", "experiments"):
        for path in sorted((root / folder).rglob("*.py")):
            text = path.read_text()
            sites = _unpickling_sites(text)
            if sites:
                found[str(path.relative_to(root))] = sites
    assert not found, found
    for rel in ("experiments/train.py", "auv_marl/state.py", "policies/rl.py"):
        from .test_architecture import imported_modules

        mods = {m.split(".")[0] for m in imported_modules(root / rel)}
        assert not mods & PICKLERS, (rel, mods & PICKLERS)


# ------------------------------------------------------------------------ proven result records
def _compare(out: Path):
    return _cli(
        "compare", "-s", "paper_wc1", "-m", "pd", "--seeds", 1, "--duration", 1, "-o", out, "-q", "--json"
    )


def test_an_edited_or_nan_bearing_result_json_is_recomputed_not_reported(tmp_path):
    out = tmp_path / "cmp"
    first = _compare(out)
    assert first.exit_code == 0, first.output
    want = json.loads(first.output)["tables"]["paper_wc1"]["table3"]["pd"]["triggers"]
    (js,) = (out / "runs").glob("*.json")
    rec = json.loads(js.read_text())
    rec["metrics"]["triggers"] = [1, 1, 1, 1, 1]
    js.write_text(json.dumps(rec))
    again = _compare(out)
    assert json.loads(again.output)["run_now"] == 1, "an edited metric must be recomputed"
    assert json.loads(again.output)["tables"]["paper_wc1"]["table3"]["pd"]["triggers"] == want
    text = js.read_text()
    js.write_text(text.replace('"wall_time_s": ', '"wall_time_s": NaN, "x": ', 1))
    third = _compare(out)
    assert json.loads(third.output)["run_now"] == 1, "a NaN token is not strict JSON: recomputed"
    assert "NaN" not in js.read_text()


# ------------------------------------------------------------------- nothing into the package
def test_shipping_into_an_installed_package_is_refused_naming_where(tmp_path, monkeypatch):
    from auv_marl.experiments import paths
    from auv_marl.policies import registry

    site = tmp_path / "site-packages"
    monkeypatch.setattr(paths, "installed_roots", lambda: [site.resolve()])
    monkeypatch.setattr(registry, "TRAINED_DIR", site / "auv_marl" / "policies" / "trained")
    monkeypatch.setattr(registry, "TUNED_DIR", site / "auv_marl" / "policies" / "tuned")
    r = _cli("train", "-m", "rl_trigger", "--timesteps", 10, "-o", tmp_path / "t", "--ship", "-q")
    assert r.exit_code == 1 and "inside the installed package" in r.output and "trained" in r.output
    assert not (tmp_path / "t" / "checkpoint.zip").exists(), "refused before training"
    r = _cli("tune", "-m", "pd", "--budget", 1, "-o", tmp_path / "u", "--ship", "-q")
    assert r.exit_code == 1 and "inside the installed package" in r.output and "tuned" in r.output
    assert not site.exists()


def test_tune_writes_its_result_to_its_output_directory_and_ships_only_when_asked(tmp_path, monkeypatch):
    from auv_marl.experiments import tune
    from auv_marl.policies import registry

    monkeypatch.setattr(registry, "TUNED_DIR", tmp_path / "tuned")
    (tmp_path / "tuned").mkdir()
    res = tune.tune("pd", budget=1, out_dir=tmp_path / "out", seeds=(1000,), heldout=(2000,), duration=10.4)
    assert (tmp_path / "out" / "pd.toml").is_file() and res["meta"]["trials"] == 1
    assert not list((tmp_path / "tuned").iterdir()), "nothing shipped unasked"
    assert tune.ship(tmp_path / "out", "pd") == tmp_path / "tuned" / "pd.toml"
    assert (tmp_path / "tuned" / "pd.toml").read_text() == (tmp_path / "out" / "pd.toml").read_text()


def test_evaluate_scores_a_trained_folder_without_shipping_it(tmp_path, trained, monkeypatch):
    from auv_marl.policies import registry

    monkeypatch.setattr(registry, "TRAINED_DIR", tmp_path / "trained")
    r = _cli("evaluate", trained, "--duration", 0.5, "--json")
    assert r.exit_code == 0, r.output
    ev = json.loads(r.output)
    assert ev["scenario"] == "paper_wc1" and ev["duration"] == 0.5 and 0 < ev["trigger_fraction"] <= 1
    assert not (tmp_path / "trained").exists()
    r = _cli("evaluate", tmp_path)
    assert r.exit_code == 1 and "run.json" in r.output
