"""Tests of the experiments package: the ``auv-marl`` CLI end to end (in this process through click's
``CliRunner``; as a subprocess where signals or the process are tested, and once as a smoke test), resumable
sweeps (including a killed ``compare``), the figures (read back from the returned Figures), the
Table 2/3 analogues (against metrics recomputed from the stored runs) and the report's claims.

Workloads are tiny on purpose (``pd``/``backstepping``, ``paper_wc1``, 1-8 s episodes, 1-3 seeds).
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=True)

import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy import optimize, stats  # noqa: E402

import auv_marl  # noqa: E402
from auv_marl import metrics  # noqa: E402
from auv_marl.experiments import (  # noqa: E402
    figures,
    output,
    reproduce,
    runner,  # noqa: E402
    tables,
)
from auv_marl.experiments.runner import load_run, run_episode, save_run  # noqa: E402
from auv_marl.experiments.sweep import RUN_LOG, Job, is_complete, sweep  # noqa: E402
from auv_marl.policies.registry import METHODS  # noqa: E402
from auv_marl.scenarios import PRESETS, load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}
CHEAP = ("pd", "backstepping")
SUBCOMMANDS = ("list", "run", "compare", "reproduce", "render", "bench", "tune", "train")


def default_signals() -> None:
    """In the child before exec: SIGINT and SIGTERM at their default disposition. A process started
    with SIGINT ignored (a background job of a non-interactive shell, as CI may start pytest) passes
    the ignore on to its children, and Python then installs no KeyboardInterrupt handler: the
    interrupt the test sends would be dropped. Ctrl-C reaches a foreground CLI with the default."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def cli_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "auv_marl.experiments.cli", *map(str, args)]


def cli_subprocess(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    """The command in a process of its own, as a user runs it (the smoke test, and where signals,
    the environment or the process's own state are what is tested)."""
    return subprocess.run(
        cli_cmd(*args), cwd=REPO, env=env or ENV, capture_output=True, text=True, timeout=timeout
    )


def cli(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    """The command run in this process by click's ``CliRunner`` (no interpreter start-up per call),
    its result shaped as a finished process's; an exception the command did not turn into a
    message is a traceback on stderr and exit 1, as the real process would show it. ``env`` (a
    process environment) runs it in a subprocess instead."""
    import traceback

    from click.testing import CliRunner

    from auv_marl.experiments.cli import main

    if env is not None:
        return cli_subprocess(*args, env=env, timeout=timeout)
    cwd = os.getcwd()
    os.chdir(REPO)
    try:
        r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)
    finally:
        os.chdir(cwd)
    stderr = r.stderr
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        stderr += "Traceback (most recent call last):\n" + "".join(traceback.format_exception(r.exception))
    return subprocess.CompletedProcess(cli_cmd(*args), r.exit_code, r.stdout, stderr)


def _unit_of(path, units):
    """The unit of the number at ``path`` in a document with these ``units``: that of the last
    quantity key on the path (a component's under ``mse_*``)."""
    unit = None
    for k in path:
        if isinstance(k, str) and k in units:
            unit = units[k]
        elif isinstance(unit, dict) and k in unit:
            unit = unit[k]
    return unit


def _numbers(o, path=()):
    if isinstance(o, bool) or o is None or isinstance(o, str):
        return
    if isinstance(o, (int, float)):
        yield path, o
        return
    for k, v in o.items() if isinstance(o, dict) else enumerate(o):
        yield from _numbers(v, (*path, k))


def validate(doc: dict, kind: str) -> None:
    """``doc`` is a valid ``kind`` document of the output schema (as its own definition and as one
    of the schema's documents), and every number in it is labelled: its key path has a unit in
    the document's ``units``, which are :data:`~auv_marl.experiments.output.UNITS`' (one unit per
    quantity in every document)."""
    import jsonschema

    schema = output.schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(doc, {"$ref": f"#/$defs/{kind}", "$defs": schema["$defs"]})
    jsonschema.validate(doc, schema)
    assert doc["schema"] == f"auv-marl/{kind}/1"
    units = doc.get("units", {})
    assert all(output.UNITS[k] == u for k, u in units.items()), units
    unlabelled = [p for p, _ in _numbers(doc) if not isinstance(_unit_of(p, units), str)]
    assert not unlabelled, f"numbers without a unit: {unlabelled[:5]}"


def log_stems(run_dir: Path) -> list[str]:
    p = Path(run_dir) / RUN_LOG
    if not p.exists():
        return []
    return [json.loads(line)["stem"] for line in p.read_text().splitlines() if line.strip()]


def tmp_files(d: Path) -> list[Path]:
    return [p for p in Path(d).rglob("*") if p.name.endswith(".tmp") or ".tmp" in p.name]


def assert_png(path: Path, min_px: int = 100):
    assert path.is_file() and path.stat().st_size > 1000
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= min_px and img.shape[1] >= min_px
    assert float(np.std(img)) > 0.01, "the PNG is blank"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


@pytest.fixture
def low_dpi(monkeypatch):
    """Saving at the library's 200 dpi is the slow part of a figure test; 40 dpi is as readable."""
    monkeypatch.setattr(figures, "DPI", 40)


# =============================================================================== CLI end to end
def test_list_text_and_json():
    r = cli_subprocess("list")  # the smoke test: the installed command in a process of its own
    assert r.returncode == 0, r.stderr
    for name in (*PRESETS, *METHODS):
        assert name in r.stdout
    r = cli("list", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert {"paper_wc1", "paper_wc2", "obstacles", "cluttered", "tuning"} <= set(d["scenarios"])
    assert set(d["methods"]) == set(METHODS) and set(d["distributions"]) == {"train"}
    assert {"etm_mpc", "rbfnn", "detm", "backstepping", "mpc", "pd"} <= set(d["methods"])
    assert all(isinstance(v, str) and v for v in [*d["scenarios"].values(), *d["distributions"].values()])
    assert all(isinstance(m["description"], str) and m["description"] for m in d["methods"].values())
    validate(d, "list")


@pytest.mark.parametrize("sub", ("", *SUBCOMMANDS))
def test_every_subcommand_has_help(sub):
    r = cli(*([sub] if sub else []), "--help")
    assert r.returncode == 0, r.stderr
    assert "Usage" in r.stdout and "--help" in r.stdout
    expected = {
        "": SUBCOMMANDS,
        "bench": ("--quick", "env", "mpc", "vec", "control", "train", "all"),
        "tune": ("--budget", "--method", "--jobs"),
        "compare": ("--seeds", "--duration", "--jobs"),
        "render": ("--every", ".gif"),
    }.get(sub, ())
    for word in expected:
        assert word in r.stdout


def test_run_writes_files_and_json(tmp_path):
    out = tmp_path / "run"
    r = cli("run", "-s", "paper_wc1", "-m", "pd", "--steps", 50, "-o", out, "--json", "-q")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert (d["scenario"], d["method"], d["seed"], d["steps"]) == ("paper_wc1", "pd", 0, 50)
    assert "config" not in d
    validate(d, "run")
    assert d["agents"] == auv_marl.parallel_env("paper_wc1").possible_agents
    m = d["metrics"]
    for key in (
        "mse_max",
        "mse_mean",
        "triggers",
        "trigger_fraction",
        "max_position_error",
        "convergence_time",
    ):
        assert key in m
    assert set(m["mse_max"]) == set(tables.COMPONENTS)
    assert m["triggers"] == [50] * 5  # pd triggers every step

    stem = "paper_wc1__pd__seed0"
    for suffix in (".npz", ".json", "_top.png"):
        assert (out / f"{stem}{suffix}").is_file(), suffix
    assert_png(out / f"{stem}_top.png")
    traj, rec = load_run(out, stem)
    assert traj.trig.shape == (50, 5) and traj.z1.shape == (51, 5, 3) and traj.t.shape == (51,)
    assert rec["metrics"]["mse_mean"] == pytest.approx(m["mse_mean"], rel=1e-12)
    # the stored metrics are a pure function of the stored arrays
    row = metrics.table2_row(traj.z1, traj.z2)
    assert rec["metrics"]["mse_max"] == pytest.approx(row["max"], rel=1e-12)
    assert rec["metrics"]["triggers"] == metrics.trigger_counts(traj.trig).tolist()
    assert not tmp_files(out) and not (out / ".write_test").exists()


def test_run_text_output():
    r = cli("run", "-s", "paper_wc1", "-m", "backstepping", "--steps", 50, "-q")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("paper_wc1 / backstepping / seed 0 (50 steps in ")
    for i in range(5):
        assert f"auv_{i}" in r.stdout
    assert "wrote" not in r.stdout  # no -o: nothing written


def test_compare_writes_tables_and_resumes(tmp_path):
    out = tmp_path / "cmp"
    args = (
        "compare",
        "-s",
        "paper_wc1",
        "-m",
        "pd",
        "-m",
        "backstepping",
        "--seeds",
        2,
        "--duration",
        2,
        "-o",
        out,
        "--json",
        "-q",
    )
    r = cli(*args)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["episodes"] == 4 and d["run_now"] == 4
    validate(d, "compare")
    t = d["tables"]["paper_wc1"]
    assert t["duration_s"] == 2.0 and t["agents"] == [f"auv_{i}" for i in range(5)]
    assert t["table2"]["seeds"] == {"pd": 2, "backstepping": 2}
    assert set(t["table3"]) == {"pd", "backstepping"}
    assert t["table3"]["pd"]["triggers"]["auv_0"] == {"mean": 100, "ci95": 0, "n": 2}  # 2 s at dt 0.02
    md = (out / "tables.md").read_text()
    assert "pd (n=2)" in md and "backstepping (n=2)" in md
    assert "as printed" not in md and "are not shown: these runs last 2 s" in md  # the paper's are 50 s
    assert md.startswith("**Steady state and transient apart, paper_wc1**") and "|---|" in md
    assert json.loads((out / "tables.json").read_text()) == d  # tables.json is the same document
    stems = sorted(log_stems(out / "runs"))
    assert stems == sorted(f"paper_wc1__{m}__seed{k}__2s" for m in CHEAP for k in range(2))

    r2 = cli(*args)  # everything is complete: nothing rerun, same tables
    assert r2.returncode == 0, r2.stderr
    d2 = json.loads(r2.stdout)
    assert d2["run_now"] == 0 and d2["tables"] == d["tables"]
    assert len(log_stems(out / "runs")) == 4


# =============================================================================== what the user reads
def _terminal(monkeypatch, columns=120):
    """Terminal tables as a user at a fixed-width, colourless terminal sees them."""
    monkeypatch.setenv("COLUMNS", str(columns))
    monkeypatch.setenv("NO_COLOR", "1")


def _table_rec(method, seed, k, duration=50.0, steps=2500):
    """A stored run's record with every metric the tables read, its numbers a function of the
    method's index ``k``, the seed and the agent."""
    n = 5
    trig = [100 * (k + 1) + 10 * i + seed for i in range(n)]
    return {
        "scenario": "paper_wc1",
        "method": method,
        "seed": seed,
        "steps": steps,
        "failed": False,
        "config": {"duration": duration, "dt": 0.02},
        "metrics": {
            "mse_max": {c: 0.5 * (k + 1) + 0.1 * j + 0.01 * seed for j, c in enumerate(tables.COMPONENTS)},
            "mse_mean": {c: 0.25 * (k + 1) + 0.1 * j + 0.01 * seed for j, c in enumerate(tables.COMPONENTS)},
            "triggers": trig,
            "trigger_fraction": [t / steps for t in trig],
            "trigger_causes": {
                "first": n,
                "heartbeat": 20 + seed,
                "error_translation": sum(trig) - n - 20 - seed,
            },
            "computations": trig,
            "qp_solves": [t // 2 for t in trig] if method == "etm_mpc" else [0] * n,
            "steady_rms_z1_norm": [0.05 * (k + 1) + 0.002 * seed] * n,
            "steady_rms_z2_norm": [0.02 * (k + 1) + 0.001 * seed] * n,
            "steady_rms_heading": [0.01 + 0.001 * seed] * n,
            "transient_ise_z1": [[1.0 + k, 0.5, 0.1 * seed]] * n,
            "return": [-400.0 - 10 * k - seed] * n,
            "collision_steps": [0] * n,
        },
    }


def _stub_sweep(monkeypatch, **kw):
    """``compare``'s sweep, stubbed: it returns a :func:`_table_rec` per job (nothing runs)."""
    from auv_marl.experiments import sweep as sweep_mod

    def stub(jobs, out_dir, workers, progress=None, **kwargs):
        order = list(dict.fromkeys(j.method for j in jobs))
        return [_table_rec(j.method, j.seed, order.index(j.method), **kw) for j in jobs], len(jobs)

    monkeypatch.setattr(sweep_mod, "sweep", stub)


COMPARE_ARGS = ("compare", "-s", "paper_wc1", "-m", "etm_mpc", "-m", "pd", "--seeds", 2, "-q")


def test_compare_prints_terminal_tables_and_writes_markdown(tmp_path, monkeypatch):
    """The terminal gets rich's tables (a snapshot at 120 columns, no colour: 50 s runs, so the
    paper's printed values stand beside the paper's method), ``tables.md`` the same in Markdown."""
    _terminal(monkeypatch)
    _stub_sweep(monkeypatch)
    out = tmp_path / "cmp"
    r = cli(*COMPARE_ARGS, "-o", out)
    assert r.returncode == 0, r.stderr
    text = r.stdout.replace(str(out), "OUT")
    snapshot = REPO / "tests" / "data" / "compare_terminal_120.txt"
    if os.environ.get("AUV_MARL_UPDATE_SNAPSHOTS"):
        snapshot.write_text(text)
    assert text == snapshot.read_text(), (
        f"the terminal output changed; if that is meant, rerun with AUV_MARL_UPDATE_SNAPSHOTS=1:\n{text}"
    )
    assert "|" not in text and "**" not in text  # not Markdown
    assert all(len(line) <= 120 and line == line.rstrip() for line in text.splitlines())
    assert "This paper as printed" in text and "1002" in text  # Table 3's printed count for AUV1
    md = (out / "tables.md").read_text()
    assert (
        sum(line.startswith("|---") for line in md.splitlines()) == 5
        and "This paper as printed" in md
        and "| auv_0 (AUV1, leader) |" in md
    )
    validate(json.loads((out / "tables.json").read_text()), "compare")


def test_the_papers_printed_values_stand_only_beside_runs_of_its_length(tmp_path, monkeypatch):
    """The paper's runs are 50 s: beside 3 s runs its printed counts (1,503 triggers) would read
    as ours; they are left out there, and a note says why."""
    _terminal(monkeypatch)
    _stub_sweep(monkeypatch, duration=3.0, steps=150)
    out = tmp_path / "cmp"
    r = cli(*COMPARE_ARGS, "--duration", 3, "-o", out)
    assert r.returncode == 0, r.stderr
    note = "The paper's printed values are of its 50 s runs of working conditions 1 and 2 and are not shown"
    for text in (r.stdout, (out / "tables.md").read_text()):
        assert "as printed" not in text and "1002" not in text
        assert note in " ".join(text.split()) and "these runs last 3 s" in " ".join(text.split())
    # the same rule from Python: shown at 50 s on the working conditions, never elsewhere
    t3 = tables.table3([_table_rec("etm_mpc", 0, 0)], "paper_wc1")
    assert "This paper as printed" in tables.to_markdown(t3=t3, scenario="paper_wc1", duration=50.0)
    for scenario, duration, why in (
        ("paper_wc1", 3.0, "these runs last 3 s"),
        ("paper_wc1", None, "not known"),
        ("obstacles", 50.0, "obstacles is not one of the paper's working conditions"),
    ):
        recs = [{**_table_rec("etm_mpc", 0, 0), "scenario": scenario}]
        md = tables.to_markdown(
            tables.table2(recs, scenario), tables.table3(recs, scenario), scenario, duration
        )
        assert "as printed" not in md and why in md and md.count("are not shown") == 1
    assert (
        tables.run_length([_table_rec("pd", 0, 0), _table_rec("pd", 1, 0, duration=3.0)], "paper_wc1") is None
    )


LIST_SNAPSHOT = """\
Scenarios

  scenario    what
 ─────────────────────────────────────────────
  paper_wc1   the paper's working condition 1

Scenario distributions (training and tuning draws)

  distribution   what
 ───────────────────────────────
  train          training draws

Methods

  method                  what                                          needs
 ──────────────────────────────────────────────────────────────────────────────────────────────────
  pd                      PD, every step
  backstepping_periodic   (periodic baseline) backstepping sampled
                          periodically
  rl_trigger              (learned) PPO decides when to send            [sb3] extra: not installed

[sb3]: stable-baselines3 + torch (not installed); pip install torch==2.13.0 'auv-marl[sb3]' (torch's
CPU build first)

"""


def test_list_aligns_long_names_and_marks_the_methods_that_need_an_extra(monkeypatch):
    """``auv-marl list`` at a fixed width (a snapshot, with a stand-in registry so that it does not
    follow the methods' descriptions): one column per field whatever a name's length, and a
    learned method names the extra it needs, and says when it is not installed."""
    from auv_marl import distributions, scenarios
    from auv_marl.policies import registry

    _terminal(monkeypatch, 100)
    monkeypatch.setattr(scenarios, "list_scenarios", lambda: {"paper_wc1": "the paper's working condition 1"})
    monkeypatch.setattr(distributions, "list_distributions", lambda: {"train": "training draws"})
    methods = {
        "pd": "PD, every step",
        "backstepping_periodic": "(periodic baseline) backstepping sampled periodically",
        "rl_trigger": "(learned) PPO decides when to send",
    }
    monkeypatch.setattr(registry, "list_methods", lambda: methods)
    monkeypatch.setattr(output, "method_extra", lambda name: "sb3" if name.startswith("rl_") else None)
    monkeypatch.setattr(output, "extra_installed", lambda extra: False)
    r = cli("list")
    assert r.returncode == 0, r.stderr
    assert r.stdout == LIST_SNAPSHOT
    lines = r.stdout.splitlines()
    rows = {name: next(ln for ln in lines if ln.startswith(f"  {name} ")) for name in methods}
    starts = {name: row.index(methods[name].split()[0]) for name, row in rows.items()}
    assert len(set(starts.values())) == 1, starts  # every description in one column
    assert rows["rl_trigger"].rstrip().endswith("[sb3] extra: not installed")
    assert "extra" not in rows["pd"] and "extra" not in rows["backstepping_periodic"]
    assert (
        "[sb3]: stable-baselines3 + torch (not installed); pip install torch==2.13.0 'auv-marl[sb3]'"
        in r.stdout
    )
    d = json.loads(cli("list", "--json").stdout)
    validate(d, "list")
    assert d["methods"]["rl_trigger"] == {
        "description": methods["rl_trigger"],
        "extra": "sb3",
        "installed": False,
    }
    assert d["methods"]["pd"]["extra"] is None and d["methods"]["pd"]["installed"] is True
    assert d["extras"]["sb3"]["packages"] == ["stable-baselines3", "torch"]


def test_list_of_the_real_registry_marks_exactly_the_learned_methods(monkeypatch):
    from auv_marl.policies.registry import SPECS

    real = output.importlib.util.find_spec
    monkeypatch.setattr(
        output.importlib.util, "find_spec", lambda m, *a: None if m == "torch" else real(m, *a)
    )
    _terminal(monkeypatch)
    r = cli("list")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    for name, spec in SPECS.items():
        row = next(ln for ln in lines if ln.startswith(f"  {name} "))
        assert row.rstrip().endswith("[sb3] extra: not installed") == spec.learned, row
    d = json.loads(cli("list", "--json").stdout)
    assert {m for m, x in d["methods"].items() if x["extra"] == "sb3"} == {
        m for m, s in SPECS.items() if s.learned
    }
    assert not d["extras"]["sb3"]["installed"]


def test_run_prints_a_terminal_table_and_labelled_json(monkeypatch):
    _terminal(monkeypatch)
    r = cli("run", "-s", "paper_wc1", "-m", "pd", "--steps", 20, "-q")
    assert r.returncode == 0, r.stderr
    rows = [ln for ln in r.stdout.splitlines() if ln.startswith("  auv_")]
    assert [ln.split(")")[0] + ")" for ln in rows] == [f"  {a}" for a in AGENT_LABELS]
    assert all(ln.split()[-3:-1] == ["20", "100.0"] for ln in rows)  # triggers, and % of steps
    d = json.loads(cli("run", "-s", "paper_wc1", "-m", "pd", "--steps", 20, "--json").stdout)
    validate(d, "run")
    assert d["units"]["trigger_fraction"] == "fraction" and d["metrics"]["trigger_fraction"] == [1.0] * 5
    assert d["units"]["mse_max"]["z1_x"] == "m^2" and d["units"]["mse_max"]["z2_u"] == "m^2/s^2"


def test_every_quantity_has_one_unit_in_every_document(tmp_path, monkeypatch):
    """A quantity key has the same unit wherever it occurs: a trigger fraction is a 0-1 fraction
    in the run's metrics, in Table 3 and in the measures alike, an RMS error in m."""
    _stub_sweep(monkeypatch)
    d = json.loads(cli(*COMPARE_ARGS, "-o", tmp_path / "c", "--json").stdout)
    validate(d, "compare")
    t = d["tables"]["paper_wc1"]
    recs = [_table_rec("pd", s, 1) for s in range(2)]
    frac = np.mean([np.mean(r["metrics"]["trigger_fraction"]) for r in recs])
    assert t["measures"]["pd"]["trigger_fraction"]["mean"] == pytest.approx(frac)
    assert np.mean([s["mean"] for s in t["table3"]["pd"]["trigger_fraction"].values()]) == pytest.approx(frac)
    rms = np.mean([r["metrics"]["steady_rms_z1_norm"][0] for r in recs])
    assert t["measures"]["pd"]["steady_rms_z1_norm"]["mean"] == pytest.approx(rms)  # m, as the metric
    run = json.loads(cli("run", "-s", "paper_wc1", "-m", "pd", "--steps", 20, "--json").stdout)
    shared = set(d["units"]) & set(run["units"])
    assert {"trigger_fraction", "triggers", "steady_rms_z1_norm", "mse_max", "return"} <= shared
    assert all(d["units"][k] == run["units"][k] == output.UNITS[k] for k in shared)
    assert run["units"]["trigger_fraction"] == "fraction" and run["units"]["steady_rms_z1_norm"] == "m"


def test_reproduce_json_is_labelled(tmp_path, monkeypatch):
    """``reproduce --json`` (the run stubbed: its summary as :func:`reproduce.reproduce` builds it,
    its claims judged on tiny records): schema-valid, every number with its unit, the channel
    grid as labelled pairs. The real summary is checked by the tiny plan in test_fronts.py."""
    import dataclasses as dc

    plan = reproduce.QUICK
    summary = {
        "episodes": 3,
        "episodes_run_now": 3,
        "sweep_wall_s": 1.5,
        "log_span_s": 1.0,
        "episode_seconds": 2.5,
        "seeds": plan.seeds,
        "moment_seeds": plan.moment_seeds,
        "path_seeds": plan.n_path,
        "noise_seeds": plan.n_noise,
        "robustness_seeds": plan.robustness_seeds,
        "quick": True,
        "plan": dc.asdict(plan),
        "duration": plan.duration,
        "wall_by_scenario_method": {"paper_wc1/etm_mpc": 0.8},
    }
    claims = reproduce.claims([_rec("paper_wc1", "etm_mpc", 0.1) for _ in range(2)], ["etm_mpc"])

    def stub(out_dir, **kw):
        return {"summary": summary, "claims": claims}

    monkeypatch.setattr(reproduce, "reproduce", stub)
    r = cli("reproduce", "--quick", "-o", tmp_path / "r", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    validate(d, "reproduce")
    assert d["summary"]["plan"]["robustness"] == [{"loss": 0.0, "delay": 0.0}, {"loss": 0.3, "delay": 0.5}]
    assert d["units"]["loss"] == "probability" and d["units"]["delay"] == "s" and d["claims"] == claims
    assert any(c["holds"] is None for c in d["claims"])  # n/a is null


def test_render_gif(tmp_path):
    from PIL import Image

    gif = tmp_path / "anim" / "x.gif"
    r = cli("render", "-s", "paper_wc1", "-m", "pd", "--steps", 40, "--every", 20, "-o", gif)
    assert r.returncode == 0, r.stderr
    assert gif.is_file()
    with Image.open(gif) as im:
        assert im.format == "GIF"
        assert getattr(im, "n_frames", 1) >= 2
        assert im.size[0] >= 100 and im.size[1] >= 100
    assert "3 frames" in r.stdout  # t0, step 20, step 40


def test_render_rejects_other_extensions(tmp_path):
    r = cli("render", "-s", "paper_wc1", "-m", "pd", "--steps", 5, "-o", tmp_path / "x.txt")
    assert r.returncode != 0
    assert ".gif" in r.stderr and ".mp4" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.txt").exists()


def test_render_mp4_without_ffmpeg(tmp_path):
    empty = tmp_path / "bin"
    empty.mkdir()
    r = cli(
        "render",
        "-s",
        "paper_wc1",
        "-m",
        "pd",
        "--steps",
        5,
        "-o",
        tmp_path / "x.mp4",
        env={**ENV, "PATH": str(empty)},
    )
    assert r.returncode != 0
    assert "ffmpeg" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.mp4").exists()


# =============================================================================== CLI errors
@pytest.mark.parametrize("sub", ("run", "compare", "render"))
def test_bad_scenario_lists_valid_names(sub, tmp_path):
    extra = ("-o", tmp_path / "x.gif") if sub == "render" else ("-o", tmp_path / "o")
    r = cli(sub, "-s", "no_such_scenario", "-m", "pd", *extra)
    assert r.returncode != 0
    assert "no_such_scenario" in r.stderr and "Traceback" not in r.stderr
    for name in PRESETS:
        assert name in r.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("sub", ("run", "compare", "render"))
def test_bad_method_lists_valid_names(sub, tmp_path):
    extra = ("-o", tmp_path / "x.gif") if sub == "render" else ("-o", tmp_path / "o")
    r = cli(sub, "-s", "paper_wc1", "-m", "no_such_method", *extra)
    assert r.returncode != 0
    assert "no_such_method" in r.stderr and "Traceback" not in r.stderr
    for name in ("etm_mpc", "rbfnn", "detm", "backstepping", "pd"):
        assert name in r.stderr


def test_tune_bad_method_is_rejected_before_running():
    r = cli("tune", "-m", "no_such_method", "--budget", 1)
    assert (
        r.returncode != 0
        and "no_such_method" in r.stderr
        and "pd" in r.stderr
        and "Traceback" not in r.stderr
    )


@pytest.mark.parametrize("sub", ("run", "compare", "render"))
def test_unwritable_output_directory(sub, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    target = blocker / "sub"
    args = {
        "run": ("run", "-s", "paper_wc1", "-m", "pd", "--steps", 5, "-o", target),
        "compare": ("compare", "-s", "paper_wc1", "-m", "pd", "--seeds", 1, "--duration", 1, "-o", target),
        "render": ("render", "-s", "paper_wc1", "-m", "pd", "--steps", 5, "-o", target / "x.gif"),
    }[sub]
    r = cli(*args)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    assert str(target) in r.stderr
    assert "output directory" in r.stderr
    assert blocker.read_text() == "not a directory"


def test_compare_with_scenario_file(tmp_path):
    text = (REPO / "auv_marl" / "scenario_files" / "paper_wc1.toml").read_text()
    assert 'name = "paper_wc1"' in text
    f = tmp_path / "mine.toml"
    f.write_text(text.replace('name = "paper_wc1"', 'name = "mine"'))
    r = cli(
        "compare", "-s", f, "-m", "pd", "--seeds", 1, "--duration", 1, "-o", tmp_path / "o", "-q", "--json"
    )
    assert "Traceback" not in r.stderr
    if r.returncode == 0:  # accepted: it must have run the file's scenario
        assert json.loads(r.stdout)["tables"]["mine"]["table2"]["seeds"]["pd"] == 1
    else:  # or rejected cleanly
        assert "preset" in r.stderr


# =============================================================================== sweeps, resumption
def _jobs4(duration=1.0):
    return [Job("paper_wc1", m, k, duration) for k in range(2) for m in CHEAP]


def test_sweep_in_process_resume_and_corruption(tmp_path):
    out = tmp_path / "runs"
    jobs = _jobs4()
    seen = []
    records, ran = sweep(jobs, out, workers=1, progress=lambda j, r: seen.append((j, r is None)))
    assert ran == 4 and len(records) == 4
    # every job once (in batches of one method, so not in the jobs' order)
    assert sorted(j.stem for j, _ in seen) == sorted(j.stem for j in jobs)
    assert not any(skipped for _, skipped in seen)
    assert all(is_complete(out, j) for j in jobs)
    assert collections.Counter(log_stems(out)) == {j.stem: 1 for j in jobs}
    assert {(r["method"], r["seed"]) for r in records} == {(j.method, j.seed) for j in jobs}
    assert all(r["steps"] == 50 and r["job"]["duration"] == 1.0 for r in records)

    # complete: nothing reruns (duplicates are run once)
    records2, ran2 = sweep(jobs + jobs[:1], out, workers=1)
    assert ran2 == 0 and len(records2) == 4
    assert len(log_stems(out)) == 4

    # corrupt two results, remove one file of a third
    a, b, c, ok = jobs
    npz = out / f"{a.stem}.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    (out / f"{b.stem}.json").write_text("{ garbage, not json")
    (out / f"{c.stem}.npz").unlink()
    assert not is_complete(out, a) and not is_complete(out, b) and not is_complete(out, c)
    assert is_complete(out, ok)

    records3, ran3 = sweep(jobs, out, workers=1)
    assert ran3 == 3 and len(records3) == 4
    assert all(is_complete(out, j) for j in jobs)
    counts = collections.Counter(log_stems(out))
    assert counts == {a.stem: 2, b.stem: 2, c.stem: 2, ok.stem: 1}
    traj, rec = load_run(out, a.stem)
    assert traj.trig.shape == (50, 5) and rec["job"] == a.to_dict()
    assert not tmp_files(out)


def test_is_complete_rejects_wrong_or_partial_results(tmp_path):
    out = tmp_path / "runs"
    job = Job("paper_wc1", "pd", 0, 1.0)
    sweep([job], out)
    assert is_complete(out, job)
    assert not is_complete(out, Job("paper_wc1", "pd", 1, 1.0))  # absent
    js = out / f"{job.stem}.json"
    rec = json.loads(js.read_text())

    js.write_text(json.dumps({**rec, "job": {**rec["job"], "seed": 7}}))  # names another job
    assert not is_complete(out, job)
    js.write_text(json.dumps({k: v for k, v in rec.items() if k != "metrics"}))
    assert not is_complete(out, job)
    js.write_text(json.dumps(rec))
    assert is_complete(out, job)

    npz = out / f"{job.stem}.npz"
    good = npz.read_bytes()
    npz.write_bytes(good[: len(good) // 2])
    assert not is_complete(out, job)
    npz.write_bytes(b"")
    assert not is_complete(out, job)
    # a zip missing a needed array
    npz.write_bytes(good)
    traj, _ = load_run(out, job.stem)
    arrays = {k: v for k, v in traj.arrays().items() if k != "z2"}
    with open(npz, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    assert not is_complete(out, job)
    # flipped bytes inside a compressed member (CRC / zlib error)
    b = bytearray(good)
    for k in range(len(b) // 3, len(b) // 3 + 64):
        b[k] ^= 0xFF
    npz.write_bytes(bytes(b))
    assert not is_complete(out, job)


def test_save_run_is_atomic(tmp_path, monkeypatch):
    """A write that dies midway leaves nothing under the final name and no temporary file."""
    traj, rec = run_episode(load_scenario("paper_wc1"), "pd", 0, max_steps=5)

    def dying_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(runner.np, "savez_compressed", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        save_run(tmp_path, "s", traj, rec)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
    monkeypatch.undo()

    # an existing complete result survives a failed rewrite of its npz
    save_run(tmp_path, "s", traj, rec)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    monkeypatch.setattr(runner.np, "savez_compressed", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        save_run(tmp_path, "s", traj, {**rec, "seed": 99})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    t2, r2 = load_run(tmp_path, "s")
    np.testing.assert_array_equal(t2.z1, traj.z1)
    assert r2["seed"] == 0


# a killed sweep and its rerun: tests/test_sweep_faults.py (deterministic fault injection)


# =============================================================================== figures
@pytest.fixture(scope="module")
def wc1():
    return load_scenario("paper_wc1")


@pytest.fixture(scope="module")
def trajs(wc1):
    """Two short episodes (100 steps, 2 s)."""
    return {m: run_episode(wc1, m, 0, max_steps=100)[0] for m in CHEAP}


AGENT_LABELS = ["auv_0 (AUV1, leader)", "auv_1 (AUV2)", "auv_2 (AUV3)", "auv_3 (AUV4)", "auv_4 (AUV5)"]


def _agent_lines(ax):
    return [ln for ln in ax.lines if ln.get_label().startswith("auv_")]


def test_top_view_plots_the_recorded_paths(trajs, wc1, tmp_path, low_dpi):
    tr = trajs["pd"]
    obst = load_scenario("obstacles").obstacle_set()
    png = tmp_path / "top.png"
    fig = figures.top_view(tr, wc1, png, obstacles=obst)
    ax = fig.axes[0]
    lines = _agent_lines(ax)
    assert [ln.get_label() for ln in lines] == AGENT_LABELS
    for i, ln in enumerate(lines):  # east right, north up
        np.testing.assert_array_equal(ln.get_xdata(), tr.eta[:, i, 1])
        np.testing.assert_array_equal(ln.get_ydata(), tr.eta[:, i, 0])
    (ref,) = [ln for ln in ax.lines if ln.get_label() == "leader reference"]
    np.testing.assert_array_equal(ref.get_xdata(), tr.ref_pos[:, 1])
    np.testing.assert_array_equal(ref.get_ydata(), tr.ref_pos[:, 0])
    dotted = [ln for ln in ax.lines if ln.get_linestyle() == ":"]
    assert len(dotted) == 4
    for i, ln in enumerate(dotted, start=1):  # desired follower path: the actual one minus its error z1
        np.testing.assert_allclose(tr.eta[:, i, 1] - ln.get_xdata(), tr.z1[:, i, 1], atol=1e-9)
        np.testing.assert_allclose(tr.eta[:, i, 0] - ln.get_ydata(), tr.z1[:, i, 0], atol=1e-9)
    circles = [p for p in ax.patches if isinstance(p, matplotlib.patches.Circle)]
    assert len(circles) == len(obst)
    for k, cp in enumerate(circles):
        assert cp.center == pytest.approx((obst.center[k, 1], obst.center[k, 0]))
        assert cp.radius == pytest.approx(obst.radius[k])
    assert "[m]" in ax.get_xlabel() and "[m]" in ax.get_ylabel()
    assert_png(png)


def test_fig_paths_one_axes_per_method(trajs, wc1, tmp_path, low_dpi):
    png = tmp_path / "paths.png"
    fig = figures.fig_paths(trajs, wc1, None, png)
    assert [ax.get_title() for ax in fig.axes] == list(trajs)
    for ax, tr in zip(fig.axes, trajs.values()):
        lines = _agent_lines(ax)
        assert len(lines) == 5
        for i, ln in enumerate(lines):
            np.testing.assert_array_equal(ln.get_xdata(), tr.eta[:, i, 1])
            np.testing.assert_array_equal(ln.get_ydata(), tr.eta[:, i, 0])
        assert "[m]" in ax.get_xlabel()
    assert_png(png)
    four = {f"{m}{k}": tr for k in range(2) for m, tr in trajs.items()}
    fig = figures.fig_paths(four, wc1, None)
    visible = [ax for ax in fig.axes if ax.axison]
    assert [ax.get_title() for ax in visible] == list(four)
    assert len(fig.axes) - len(visible) == 2  # a 2x3 grid with two empty cells switched off


@pytest.mark.parametrize(
    "kind,getter,unit",
    [
        ("position", lambda tr: tr.eta[:, :, :3], "[m]"),
        ("position_error", lambda tr: tr.z1, "[m]"),
        ("velocity", lambda tr: tr.nu[:, :, :3], "[m/s]"),
        ("velocity_error", lambda tr: tr.z2, "[m/s]"),
    ],
)
def test_fig_states_plots_the_recorded_arrays(trajs, kind, getter, unit, tmp_path, low_dpi):
    tr = trajs["backstepping"]
    png = tmp_path / f"{kind}.png"
    fig = figures.fig_states(tr, kind, png, title=kind)
    data = getter(tr)
    assert len(fig.axes) == 3
    for c, ax in enumerate(fig.axes):
        assert len(ax.lines) == 5
        assert [ln.get_label() for ln in ax.lines] == AGENT_LABELS
        for i, ln in enumerate(ax.lines):
            np.testing.assert_array_equal(ln.get_xdata(), tr.t)
            np.testing.assert_array_equal(ln.get_ydata(), data[:, i, c])
        assert ax.get_ylabel().endswith(unit)
    assert "[s]" in fig.axes[-1].get_xlabel()
    assert_png(png)


def test_fig_states_bad_kind(trajs):
    with pytest.raises(ValueError, match="kind"):
        figures.fig_states(trajs["pd"], "acceleration")


def test_fig_disturbance_plots_lumped_and_estimate(trajs, tmp_path, low_dpi):
    tr = trajs["pd"]
    T, n = tr.lumped.shape[:2]
    png = tmp_path / "dist.png"
    fig = figures.fig_disturbance(tr, png)
    assert len(fig.axes) == 3 * n
    assert np.all(np.isnan(tr.estimate))  # pd has no estimator: only the true term is drawn
    for i in range(n):
        for c in range(3):
            ax = fig.axes[3 * i + c]
            assert len(ax.lines) == 1
            np.testing.assert_array_equal(ax.lines[0].get_xdata(), tr.t[:T])
            np.testing.assert_array_equal(ax.lines[0].get_ydata(), tr.lumped[:, i, c])
        assert fig.axes[3 * i].get_ylabel() == f"{AGENT_LABELS[i]}\n[m/s²]"
    assert all("[s]" in ax.get_xlabel() for ax in fig.axes[-3:])
    assert_png(png)

    est = np.random.default_rng(0).normal(size=tr.lumped.shape)
    est[:, 2] = np.nan  # AUV3 has no estimate
    fig = figures.fig_disturbance(dataclasses.replace(tr, estimate=est))
    for i in range(n):
        for c in range(3):
            ax = fig.axes[3 * i + c]
            if i == 2:
                assert len(ax.lines) == 1
            else:
                assert [ln.get_label() for ln in ax.lines] == ["true (lumped)", "estimate"]
                np.testing.assert_array_equal(ax.lines[1].get_ydata(), est[:, i, c])


def test_fig_triggers_one_panel_per_method(trajs, tmp_path, low_dpi):
    png = tmp_path / "trig.png"
    fig = figures.fig_triggers(trajs, png)
    assert len(fig.axes) == len(trajs)
    for ax, (m, tr) in zip(fig.axes, trajs.items()):
        assert ax.get_ylabel() == m
        assert [t.get_text() for t in ax.get_yticklabels()] == AGENT_LABELS
        assert len(ax.collections) == 5
        t = tr.t[: tr.trig.shape[0]]
        for i, coll in enumerate(ax.collections):
            segs = coll.get_segments()
            xs = np.array([s[0, 0] for s in segs])
            np.testing.assert_array_equal(xs, t[tr.trig[:, i]])
            assert all(s[0, 1] == pytest.approx(i + 0.6) and s[1, 1] == pytest.approx(i + 1.4) for s in segs)
    assert "[s]" in fig.axes[-1].get_xlabel()
    # pd triggers every step, backstepping (ETM) less often
    assert len(fig.axes[0].collections[0].get_segments()) == trajs["pd"].trig.shape[0]
    assert len(fig.axes[1].collections[0].get_segments()) < trajs["backstepping"].trig.shape[0]
    assert_png(png)


def test_every_figure_names_the_agents_as_the_env_does(trajs, wc1):
    """One naming: wherever a figure (or a table) names an AUV, it is the env's agent name with the
    paper's number beside it (auv_0 (AUV1, leader), ...), never the paper's number alone; and a
    colour-mapped artist would have a labelled colour bar (none of these figures has one)."""
    import re

    agents = auv_marl.parallel_env("paper_wc1").possible_agents
    tr = trajs["pd"]
    figs = {
        "top_view": figures.top_view(tr, wc1),
        "fig_paths": figures.fig_paths(trajs, wc1, None),
        "fig_states": figures.fig_states(tr, "position"),
        "fig_disturbance": figures.fig_disturbance(tr),
        "fig_triggers": figures.fig_triggers(trajs),
        "fig_inter_event": figures.fig_inter_event(trajs, wc1.dt),
    }
    for name, fig in figs.items():
        fig.canvas.draw()
        named = []
        for text in fig.findobj(matplotlib.text.Text):
            t = text.get_text()
            for m in re.finditer(r"AUV(\d+)", t):
                k = int(m.group(1)) - 1
                assert t[: m.start()].endswith(f"{agents[k]} ("), (name, t)  # "auv_k (AUVk+1"
                named.append(k)
        if name != "fig_inter_event":
            assert sorted(set(named)) == list(range(len(agents))), (name, named)
        for ax in fig.axes:
            for artist in ax.collections + ax.images:
                if artist.get_array() is not None and artist.colorbar is None:
                    raise AssertionError(f"{name}: a colour scale without a colour bar")
                if artist.get_array() is not None:
                    assert artist.colorbar.ax.get_ylabel(), name
    legend = [t.get_text() for t in figs["top_view"].axes[0].get_legend().get_texts()]
    assert [x.split(" ")[0] for x in legend if x.startswith("auv_")] == agents
    t3 = tables.table3([{**r, "scenario": "paper_wc1"} for r in [_table_rec("pd", 0, 0)]], "paper_wc1")
    rows = _md_tables(tables.to_markdown(t3=t3, scenario="paper_wc1"))[0][1:]
    assert [r[0].split(" ")[0] for r in rows] == agents


def test_fig_inter_event_histograms_count_every_interval(trajs, tmp_path, low_dpi):
    png = tmp_path / "iet.png"
    fig = figures.fig_inter_event(trajs, 0.02, png)
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0].startswith("pd: min 0.02 s, one-sample 100%")  # every step: one-sample intervals
    for patch, (m, tr) in zip(ax.patches, trajs.items()):
        gaps = sum(max(int(tr.trig[:, i].sum()) - 1, 0) for i in range(tr.trig.shape[1]))
        heights = patch.get_path().vertices[:, 1]
        assert heights.max() <= gaps, m  # no bar holds more intervals than there are
    one = float(
        np.mean(
            np.concatenate([np.diff(np.flatnonzero(trajs["backstepping"].trig[:, i])) for i in range(5)]) == 1
        )
    )
    assert f"one-sample {one:.0%}" in labels[1]
    assert ax.get_xscale() == "log"
    assert_png(png)


# =============================================================================== tables
@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("swept") / "runs"
    jobs = [Job("paper_wc1", m, k, 2.0) for k in range(2) for m in CHEAP]
    records, ran = sweep(jobs, out, workers=1)
    assert ran == 4
    return records, out, jobs


def _mean_ci(v):
    v = np.asarray(v, float)
    return v.mean(), stats.t.ppf(0.975, v.size - 1) * np.std(v, ddof=1) / np.sqrt(v.size)


def test_tables_equal_metrics_recomputed_from_stored_runs(swept):
    records, out, jobs = swept
    t2 = tables.table2(records, "paper_wc1")
    t3 = tables.table3(records, "paper_wc1")
    assert set(t2["mse_max"]) == set(CHEAP) and t2["seeds"] == {"pd": 2, "backstepping": 2}
    for m in CHEAP:
        rows, counts, fracs = [], [], []
        for j in (j for j in jobs if j.method == m):
            traj, _ = load_run(out, j.stem)
            rows.append(metrics.table2_row(traj.z1, traj.z2))
            counts.append(metrics.trigger_counts(traj.trig))
            fracs.append(metrics.trigger_counts(traj.trig) / traj.trig.shape[0])
        for kind in ("max", "mean"):
            for c in tables.COMPONENTS:
                mean, ci = _mean_ci([r[kind][c] for r in rows])
                got = t2[f"mse_{kind}"][m][c]
                assert got["mean"] == pytest.approx(mean, rel=1e-10, abs=1e-14)
                assert got["ci95"] == pytest.approx(ci, rel=1e-9, abs=1e-14)
                assert got["ci95"] >= 0 and got["n"] == 2
        assert t3[m]["seeds"] == 2 and list(t3[m]["triggers"]) == [f"auv_{i}" for i in range(5)]
        for i in range(5):
            mean, ci = _mean_ci([c[i] for c in counts])
            assert t3[m]["triggers"][f"auv_{i}"] == pytest.approx(
                {"mean": mean, "ci95": ci, "n": 2}, abs=1e-9
            )
            mean, ci = _mean_ci([f[i] for f in fracs])
            got = t3[m]["trigger_fraction"][f"auv_{i}"]
            assert got == pytest.approx({"mean": mean, "ci95": ci, "n": 2}, abs=1e-12)
    assert all(c == {"mean": 100.0, "ci95": 0.0, "n": 2} for c in t3["pd"]["triggers"].values())


def test_tables_edge_cases(swept):
    records = swept[0]
    t2 = tables.table2(records, "paper_wc1", ["pd", "etm_mpc"])
    assert t2["seeds"] == {"pd": 2, "etm_mpc": 0}
    assert all(math.isnan(t2["mse_max"]["etm_mpc"][c]["mean"]) for c in tables.COMPONENTS)
    assert all(t2["mse_max"]["etm_mpc"][c]["n"] == 0 for c in tables.COMPONENTS)
    assert "etm_mpc" not in tables.table3(records, "paper_wc1", ["pd", "etm_mpc"])
    assert tables.table3(records, "paper_wc2") == {}
    assert tables.table2(records, "paper_wc2")["seeds"] == {}
    md = tables.to_markdown(t2=t2, scenario="paper_wc1")
    assert "etm_mpc (n=0)" in md and "–" in md
    # one seed: CI 0; non-finite values are dropped
    assert tables.mean_ci([2.5])[0] == 2.5 and math.isnan(tables.mean_ci([2.5])[1])
    assert tables.pm((2.5, math.nan), 1) == "2.5 (n/a, 1 seed)" and tables.pm((2.5, 0.0), 1) == "2.5 ± 0.0"
    assert tables.mean_ci([1.0, 3.0, math.inf, None]) == pytest.approx(_mean_ci([1.0, 3.0]))
    assert all(math.isnan(x) for x in tables.mean_ci([]))


def _md_tables(md: str) -> list[list[list[str]]]:
    out, cur = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            if not line.startswith("|---"):
                cur.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif cur:
            out.append(cur)
            cur = []
    if cur:
        out.append(cur)
    return out


def test_to_markdown_shows_printed_values_beside_ours(swept):
    records = swept[0]
    relabelled = [{**r, "method": "etm_mpc"} if r["method"] == "pd" else r for r in records]
    t2 = tables.table2(relabelled, "paper_wc1")
    t3 = tables.table3(relabelled, "paper_wc1")
    md = tables.to_markdown(t2, t3, "paper_wc1", duration=50.0)  # runs of the paper's length
    mse, avg, trig = _md_tables(md)
    for tab, kind, printed in ((mse, "max", "1.8244"), (avg, "mean", "1.0486")):
        hdr = tab[0]
        assert "This paper as printed" in hdr and "Backstepping as printed" in hdr
        row = next(r for r in tab if r[0] == "z1_x")
        assert row[hdr.index("This paper as printed")] == printed
        s = t2[f"mse_{kind}"]["etm_mpc"]["z1_x"]
        assert row[hdr.index("etm_mpc (n=2)")] == f"{s['mean']:.4f} ± {s['ci95']:.4f}"
    bs_row = next(r for r in mse if r[0] == "z2_w")
    assert bs_row[mse[0].index("Backstepping as printed")] == "3.0135"
    hdr = trig[0]
    assert [r[0] for r in trig[1:]] == AGENT_LABELS
    assert trig[1][hdr.index("This paper as printed")] == "1002"
    assert trig[5][hdr.index("This paper as printed")] == "1385"
    assert trig[1][hdr.index("Backstepping as printed")] == "1503"
    assert trig[1][hdr.index("etm_mpc (n=2)")] == "100 ± 0 (100.0 %)"
    # other scenarios: working condition 2's printed counts, none for the obstacle scenarios
    t3b = tables.table3([{**r, "scenario": "paper_wc2"} for r in relabelled], "paper_wc2")
    assert _md_tables(tables.to_markdown(t3=t3b, scenario="paper_wc2", duration=50.0))[0][1][-2] == "701"


# =============================================================================== report pieces
def _rec(
    scenario,
    method,
    steady,
    triggers=(10, 10, 10, 10, 10),
    conv=(1.0,) * 5,
    coll=(0,) * 5,
    clear=(1.0,) * 5,
    seed=0,
    rate=0.05,
):
    return {
        "scenario": scenario,
        "method": method,
        "seed": seed,
        "config": {"dt": 0.02},
        "metrics": {
            "mse_mean": {c: steady for c in tables.COMPONENTS},
            "steady_rms_z1_norm": [steady] * 5,
            "transient_ise_z1": [[steady] * 3] * 5,
            "steady_rms_heading": [0.01] * 5,
            "trigger_fraction": [rate] * 5,
            "triggers": list(triggers),
            "convergence_time": list(conv),
            "convergence_tol": 0.2,
            "max_position_error": 2.0,
            "max_velocity_error": 0.5,
            "collision_steps": list(coll),
            "min_clearance": list(clear),
        },
    }


def _claim(cl, start):
    hits = [c for c in cl if c["claim"].startswith(start)]
    assert len(hits) == 1, [c["claim"] for c in cl]
    return hits[0]


def test_claims_follow_the_numbers():
    """At the tuned points the claims are paired tests over seeds, Holm-corrected within each
    claim: 8 seeds in which etm_mpc is better in every pair hold (exact p 2/256, times 2 by Holm);
    the same numbers with 2 seeds cannot (p 0.5); a reversal fails."""
    methods = ["etm_mpc", "rbfnn", "backstepping", "pd"]
    s = "paper_wc2"

    def team(etm_steady, etm_rate, n=8):
        recs = [
            _rec(s, "etm_mpc", etm_steady + 0.001 * k, (5, 8, 8, 8, 8), seed=k, rate=etm_rate)
            for k in range(n)
        ]
        recs += [_rec(s, "rbfnn", 0.20 + 0.002 * k, (9,) * 5, seed=k, rate=0.10) for k in range(n)]
        recs += [_rec(s, "backstepping", 0.30 + 0.003 * k, (20,) * 5, seed=k, rate=0.20) for k in range(n)]
        recs += [_rec(s, "pd", 0.0, (1,) * 5, seed=k, rate=1.0) for k in range(n)]  # not a paper method
        return recs

    cl = reproduce.claims(team(0.05, 0.04), methods)
    best = _claim(cl, "ETM-MPC has the lowest steady-state ‖z1‖ RMS at the tuned points (paper_wc2")
    assert best["verdict"] == "holds" and best["holds"] is True
    assert best["detail"].startswith("etm_mpc 5.35") and "pd" not in best["detail"]
    assert "p_Holm = 0.0156" in best["detail"]  # 2 / 2^8, times 2 hypotheses
    # the fewest triggers is a front claim only: at the tuned points the tuning chose every rate
    assert not [c for c in cl if "fewest triggers" in c["claim"]]
    leader = _claim(cl, "the leader auv_0 (AUV1) triggers least (paper_wc2")
    assert leader["holds"] is True and "auv_0 (AUV1, leader) 5, auv_1 (AUV2) 8" in leader["detail"]
    assert not [c for c in cl if "paper_wc1" in c["claim"] or "obstacles" in c["claim"]]

    few = reproduce.claims([r for r in team(0.05, 0.04) if r["seed"] < 2], methods)
    low = _claim(few, "ETM-MPC has the lowest steady-state")
    assert low["verdict"] == "undecided" and low["holds"] is None  # p >= 0.5 with 2 pairs: cannot decide

    cl2 = reproduce.claims(team(0.25, 0.15), methods)  # worse than rbfnn on both: the claims fail
    assert _claim(cl2, "ETM-MPC has the lowest steady-state")["verdict"] == "fails"

    # obstacle avoidance: any collision step of ETM-MPC breaks it
    for coll, holds in (((0,) * 5, True), ((0, 0, 3, 0, 0), False)):
        recs4 = [
            _rec("obstacles", "etm_mpc", 0.1, coll=coll, clear=(0.4, 0.5, 0.6, 0.7, 0.8)),
            _rec("obstacles", "pd", 0.1, coll=(1,) * 5),
        ]
        c = _claim(
            reproduce.claims(recs4, ["etm_mpc", "pd"]), "the formation avoids the obstacles (obstacles)"
        )
        assert c["holds"] is holds and "0.40 m" in c["detail"] and "pd 5" in c["detail"]
    assert reproduce.claims([], methods) == []


def test_claims_convergence(monkeypatch):
    recs = [_rec("paper_wc1", "etm_mpc", 0.1, conv=(0.5, 1.0, 2.0, 2.5, 1.5)) for _ in range(2)]
    cl = reproduce.claims(recs, ["etm_mpc"])
    conv = _claim(cl, "errors converge within about 3 s")
    assert conv["holds"] is True and "after 2.5 ± 0.0 s" in conv["detail"]
    assert _claim(cl, "maximum position error 3.8 m")["holds"] is None
    monkeypatch.setattr(reproduce, "_initial_error_bound", lambda sc: 4.3)  # slow bisection, checked above
    late = [_rec("paper_wc1", "etm_mpc", 0.1, conv=(0.5, 1.0, 5.0, 2.5, 1.5))] * 2
    assert _claim(reproduce.claims(late, ["etm_mpc"]), "errors converge")["holds"] is False
    never = [_rec("paper_wc1", "etm_mpc", 0.1, conv=(0.5, math.inf, 1.0, 1.0, 1.0)), recs[0]]
    c = _claim(reproduce.claims(never, ["etm_mpc"]), "errors converge")
    assert c["holds"] is False and "1 of 2 runs never settle" in c["detail"]


def test_minimum_time():
    m, F = 20.0, 40.0
    free = [metrics.minimum_time(d, F, m, 0.0, 0.0) for d in (0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(free, free[1:]))
    for d, t in zip((0.5, 1.0, 2.0, 4.0), free):
        assert t == pytest.approx(2 * math.sqrt(d * m / F), rel=0.01)
    drag = [metrics.minimum_time(d, F, m, 5.0, 10.0) for d in (0.5, 2.0, 4.0)]
    assert all(a < b for a, b in zip(drag, drag[1:]))
    assert all(td > tf for td, tf in zip(drag, (free[0], free[2], free[3])))
    assert metrics.minimum_time(0.0, F, m, 5.0, 10.0) == 0.0
    # linear drag only has a closed form: full thrust to t_s, then full reverse thrust to rest
    lin = 40.0  # strong: drag-dominated (terminal speed 1 m/s)
    V, tc = F / lin, m / lin  # terminal speed, time constant

    def rest_to_rest(ts):
        v1 = V * (1 - math.exp(-ts / tc))
        t2 = tc * math.log((v1 + V) / V)
        return V * ts - V * tc * (1 - math.exp(-ts / tc)) + tc * v1 - V * t2, ts + t2

    for d in (1.0, 3.0):
        ts = optimize.brentq(lambda s, d=d: rest_to_rest(s)[0] - d, 1e-6, 100.0)
        t_lin = metrics.minimum_time(d, F, m, lin, 0.0)
        assert t_lin == pytest.approx(rest_to_rest(ts)[1], rel=0.01)
        assert t_lin > 2 * math.sqrt(d * m / F)
        assert metrics.minimum_time(d, F, m, lin, 10.0) > t_lin
    assert metrics.minimum_time(-2.0, F, m, 5.0, 10.0) == pytest.approx(drag[1])


# =============================================================================== bench peer
def test_bench_peer_is_found():
    """The installed mpe2 provides the peer under its current name (``simple_spread_v4`` since 1.2)."""
    from auv_marl.experiments import bench

    name, factory = bench.load_peer()
    assert name in ("simple_spread_v4", "simple_spread_v3")
    peer = factory(N=5, max_cycles=10, continuous_actions=True)
    peer.reset(seed=0)
    assert len(peer.agents) == 5


def test_bench_without_peer_fails_loudly(monkeypatch, capsys):
    """A missing peer is an error (exit 2, naming the fix) before anything is timed, not a silently
    shorter table; ``--no-peer`` is the explicit way to skip it."""
    from auv_marl.experiments import bench

    monkeypatch.setattr(bench, "PEER_MODULES", ("mpe2.no_such_env_v9",))
    with pytest.raises(bench.PeerMissing, match="no-peer"):
        bench.load_peer()
    assert bench.main(["env", "--quick"]) == 2
    err = capsys.readouterr().err
    assert "mpe2.no_such_env_v9" in err and "--no-peer" in err


def test_bench_control_and_train_time_their_parts_apart():
    """bench control times a method's batched control and the env's step in one loop (a ratio of
    the two), bench train the training's env and features as shares of its wall time."""
    from auv_marl.experiments import bench

    r = bench.bench_control(quick=True, methods=["pd"], rows=(5,))
    cell = r["paper_wc1"]["pd"][5]
    assert cell["control_us"] > 0 and cell["env_us"] > 0
    assert cell["ratio"] == pytest.approx(cell["control_us"] / cell["env_us"])
    t = bench.train_rate("rl_trigger", 2, 100)
    assert t["agent_steps"] >= 100 and t["agent_steps_per_s"] > 0
    assert 0 < t["env_share"] < 1 and 0 < t["features_share"] < 1
    assert t["env_share"] + t["features_share"] < 1  # PPO's own update takes the rest


def test_damaged_or_mismatched_results_are_recomputed(tmp_path):
    """Reliability issue, items 3 and 4: a flipped byte inside a compressed member (a zlib error
    on reading), an npz copied from another job, and an npz whose arrays were cut to half the
    episode all count as not complete; a rerun recomputes exactly those."""
    import zipfile

    out = tmp_path / "runs"
    jobs = [Job("paper_wc1", "pd", k, 1.0) for k in range(4)]
    sweep(jobs, out)
    assert all(is_complete(out, j) for j in jobs)
    a, b, c, ok = jobs
    npz = out / f"{a.stem}.npz"
    with zipfile.ZipFile(npz) as zf:  # the data offset of the first member, past its local header
        info = zf.infolist()[0]
    data = bytearray(npz.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    data[start + info.compress_size // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    (out / f"{b.stem}.npz").write_bytes((out / f"{ok.stem}.npz").read_bytes())  # another job's
    traj, _ = load_run(out, c.stem)
    half = {k: v[: max(1, len(v) // 2)] if np.ndim(v) else v for k, v in traj.arrays().items()}
    with open(out / f"{c.stem}.npz", "wb") as fh:
        np.savez_compressed(fh, **half)
    assert [is_complete(out, j) for j in jobs] == [False, False, False, True]
    _, ran = sweep(jobs, out)
    assert ran == 3 and all(is_complete(out, j) for j in jobs)


@pytest.mark.parametrize(
    "args, hint",
    [
        (("run", "-s", "paper_wc1", "-m", "pd", "--seed", "-1"), "--seed"),
        (("compare", "-s", "paper_wc1", "-m", "pd", "--duration", "nan"), "--duration"),
        (("compare", "-s", "paper_wc1", "-m", "pd", "--duration", "inf"), "--duration"),
        (("compare", "-s", "paper_wc1", "-m", "pd", "--duration", "0.013"), "--duration"),
    ],
)
def test_cli_edges_are_usage_errors(tmp_path, args, hint):
    """Reliability issue, item 9 (part): bad flags are usage errors (exit 2) naming the flag,
    before any episode runs."""
    r = cli(*args, "-o", tmp_path / "o")
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert hint in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o" / "runs").exists()


def test_render_into_a_directory_fails_before_running(tmp_path):
    d = tmp_path / "movie.gif"
    d.mkdir()
    r = cli("render", "-s", "paper_wc1", "-m", "pd", "-o", d, "--steps", 5000)
    assert r.returncode == 2 and "directory" in r.stderr


def test_a_second_sweep_on_a_locked_directory_is_refused(tmp_path):
    """The lock a running sweep (and every worker it forked) holds: another sweep on the same
    directory is refused naming the holder, and runs once the lock is free."""
    import fcntl

    from auv_marl.experiments.sweep import LOCK_FILE, SweepLocked

    out = tmp_path / "runs"
    out.mkdir()
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, b"4242")
    job = Job("paper_wc1", "pd", 0, 0.2)
    try:
        with pytest.raises(SweepLocked, match="pid 4242"):
            sweep([job], out)
        assert not is_complete(out, job)
    finally:
        os.close(fd)
    _, ran = sweep([job], out)
    assert ran == 1


def test_an_interrupted_parallel_sweep_stops_at_once_and_leaves_nothing(tmp_path, monkeypatch):
    """Ctrl-C in a -j 2 sweep (raised here, deterministically, when the first result arrives): no
    pending batch starts, the batches in flight are ended, no worker process is left, the lock is
    free; the rerun completes the rest, and each episode is logged once (one in flight at the
    interrupt may have finished unlogged). Batches of 2 episodes here, so 4 of the 8 are pending."""
    import multiprocessing

    from auv_marl.experiments import sweep as sweep_module

    monkeypatch.setattr(sweep_module, "MAX_BATCH", 2)
    out = tmp_path / "runs"
    jobs = [Job("paper_wc1", "pd", k, 1.0) for k in range(8)]

    def interrupt(job, rec):
        if rec is not None:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep(jobs, out, workers=2, progress=interrupt)
    assert multiprocessing.active_children() == []
    done = [j for j in jobs if is_complete(out, j)]
    assert 1 <= len(done) <= 4  # the first batch, and at most the other one in flight
    _, ran = sweep(jobs, out, workers=2)
    assert ran == len(jobs) - len(done) and all(is_complete(out, j) for j in jobs)
    counts = collections.Counter(log_stems(out))
    assert sum(counts[j.stem] != 1 for j in jobs) <= 2, counts


# =============================================================================== results that are current
def test_job_params_name_their_own_results(tmp_path):
    base = Job("paper_wc1", "pd", 0, 0.5)
    variant = Job("paper_wc1", "pd", 0, 0.5, params={"pd.wn": 1.2})
    assert variant == Job("paper_wc1", "pd", 0, 0.5, params=(("pd.wn", 1.2),))  # dict or pairs, sorted
    assert variant.stem != base.stem and "__p" in variant.stem
    assert Job("paper_wc1", "pd", 0, 0.5, params={"pd.wn": 1.3}).stem != variant.stem
    records, ran = sweep([base, variant], tmp_path)
    assert ran == 2 and is_complete(tmp_path, base) and is_complete(tmp_path, variant)
    by_stem = {Job(**r["job"]).stem: r for r in records}
    assert by_stem[variant.stem]["job"]["params"] == {"pd.wn": 1.2}
    assert by_stem[variant.stem]["metrics"] != by_stem[base.stem]["metrics"]  # the override ran
    for bad, word in [
        ({"pd.wn": [1]}, "finite number"),
        ({"pd.wn": float("nan")}, "finite number"),
        (3, "dict"),
    ]:
        with pytest.raises(TypeError, match=word):
            Job("paper_wc1", "pd", 0, params=bad)


def test_results_of_another_config_method_or_env_semantics_are_recomputed(tmp_path, monkeypatch):
    import auv_marl
    from auv_marl.policies import registry

    text = (REPO / "auv_marl" / "scenario_files" / "paper_wc1.toml").read_text()
    f = tmp_path / "mine.toml"
    f.write_text(text)
    job = Job(str(f), "pd", 0, 0.5)
    out = tmp_path / "runs"
    sweep([job], out)
    assert is_complete(out, job)
    # the scenario file edited: its result is not current
    f.write_text(text.replace("[noise]", "[noise]\n# edited", 1).replace("dt = 0.02", "dt = 0.025"))
    assert "dt = 0.025" in f.read_text()
    assert not is_complete(out, job)
    f.write_text(text)
    assert is_complete(out, job)
    # the method's tuned parameters changed
    tuned = tmp_path / "tuned"
    tuned.mkdir()
    (tuned / "pd.toml").write_text("[params]\n'pd.wn' = 0.5\n")
    monkeypatch.setattr(registry, "TUNED_DIR", tuned)
    assert not is_complete(out, job)
    monkeypatch.undo()
    assert is_complete(out, job)
    # the env semantics moved on
    monkeypatch.setattr(auv_marl, "ENV_SEMANTICS", "core-v999/obs-v1")
    assert not is_complete(out, job)
    _, ran = sweep([job], out)
    assert ran == 1 and is_complete(out, job)


def test_run_log_recovers_a_result_whose_line_was_never_written(tmp_path):
    jobs = _jobs4(0.5)[:2]
    sweep(jobs, tmp_path)
    log = tmp_path / RUN_LOG
    lines = log.read_text().splitlines()
    log.write_text(lines[0] + "\n" + '{"stem": "cut sh')  # the second line lost, a third cut mid-write
    _, ran = sweep(jobs, tmp_path)
    assert ran == 0
    entries = []
    for line in log.read_text().splitlines():
        try:
            entries.append(json.loads(line))
        except ValueError:
            assert line == '{"stem": "cut sh'  # the cut line stays on its own line, unread
    assert collections.Counter(e["stem"] for e in entries) == {j.stem: 1 for j in jobs}
    assert [e.get("recovered", False) for e in entries] == [False, True]


def test_a_failing_job_stops_a_parallel_sweep_with_its_error(tmp_path, monkeypatch):
    from auv_marl.experiments import sweep as sweep_module

    bad = [Job("paper_wc1", "pd", k, 0.5, params={"pd.no_such_gain": 1.0}) for k in range(3)]
    with pytest.raises(ValueError, match="pd: unknown parameter 'pd.no_such_gain'"):
        sweep(bad, tmp_path, workers=2)  # refused before any episode runs
    assert not any(tmp_path.glob("*.npz"))
    run_batch = sweep_module.run_batch

    def fails_on_seed_1(jobs, out_dir):  # the forked workers inherit it
        if any(job.seed == 1 for job in jobs):
            raise TypeError(f"{jobs[0].stem}: no_such_gain")
        return run_batch(jobs, out_dir)

    monkeypatch.setattr(sweep_module, "run_batch", fails_on_seed_1)
    jobs = [Job("paper_wc1", "pd", k, 0.5) for k in range(3)]
    with pytest.raises(TypeError, match="no_such_gain"):
        sweep(jobs, tmp_path, workers=2)
    import multiprocessing

    assert multiprocessing.active_children() == []  # every worker ended and reaped
    assert not any(tmp_path.glob(".*.tmp"))


def test_measures_table_counts_failed_episodes_apart_and_shows_no_ci_for_one_seed():
    def rec(method, seed, rms, failed=False, collided=0):
        return {
            "scenario": "s",
            "method": method,
            "seed": seed,
            "failed": failed,
            "metrics": {
                "steady_rms_z1_norm": [rms, rms],
                "steady_rms_z2_norm": [0.01, 0.01],
                "steady_rms_heading": [0.01, 0.03],
                "transient_ise_z1": [[1.0, 2.0, 0.0], [1.0, 2.0, 0.0]],
                "trigger_fraction": [0.1, 0.3],
                "collision_steps": [collided, 0],
            },
        }

    records = [
        rec("a", 0, 0.02),
        rec("a", 1, 0.04),
        rec("a", 2, 1e-9, failed=True),
        rec("b", 0, 0.05, collided=3),
    ]
    t = tables.measures(records, "s", ["a", "b"])
    assert t["a"]["seeds"] == 3 and t["a"]["failed"] == 1 and t["a"]["collided"] == 0
    assert t["a"]["steady_rms_z1_norm"]["mean"] == pytest.approx(0.03)  # m, the failed seed left out
    assert t["a"]["steady_rms_z1_norm"]["n"] == 2
    assert t["a"]["transient_ise_z1"]["mean"] == pytest.approx(3.0)  # summed over components
    assert t["a"]["trigger_fraction"]["mean"] == pytest.approx(0.2)  # a fraction, as in the metrics
    assert t["a"]["steady_rms_heading"]["mean"] == pytest.approx(0.02)  # rad
    assert t["b"]["collided"] == 1
    md = tables.measures_markdown(t, "s")
    row_a = next(line for line in md.splitlines() if line.startswith("| a |"))
    assert row_a.split(" | ")[4:9:4] == ["3 ± 13", "20 ± 0"]  # shown in cm and % of steps
    row_b = next(line for line in md.splitlines() if line.startswith("| b |"))
    assert "n/a, 1 seed" in row_b and "±" not in row_b


@pytest.mark.parametrize("method", ["pd", "detm", "etm_mpc", "backstepping"])
def test_every_trigger_has_a_cause_and_table3_counts_computations_and_qp_solves(method):
    from auv_marl.policies.triggers import CAUSES

    traj, rec = run_episode(load_scenario("paper_wc1"), method, 0, max_steps=150)
    m = rec["metrics"]
    codes = traj.extra["cause"]
    assert codes.shape == traj.trig.shape
    np.testing.assert_array_equal(codes >= 0, traj.trig)  # a cause exactly where a trigger is
    assert sum(m["trigger_causes"].values()) == sum(m["triggers"])
    assert set(m["trigger_causes"]) <= set(CAUSES) - {"unspecified"}
    assert m["trigger_causes"]["first"] == 5  # every agent's first step
    assert m["computations"] == m["triggers"]
    assert all(0 <= q <= k for q, k in zip(m["qp_solves"], m["triggers"]))
    if method == "pd":
        assert set(m["trigger_causes"]) == {"first", "periodic"}
    if method == "etm_mpc":
        assert sum(m["qp_solves"]) > 0
    else:
        assert sum(m["qp_solves"]) == 0


# =============================================================================== tuning (Optuna)
def _tune_small(tmp_path, budget, name="a", jobs=1):
    from auv_marl.experiments import tune as tuning

    return tuning.tune(
        "pd",
        budget=budget,
        seed=3,
        jobs=jobs,
        out_dir=tmp_path / name,
        seeds=(1000,),
        heldout=(2000,),
        duration=10.4,
    )


def test_tuning_study_is_seeded_resumable_and_stores_its_front(tmp_path):
    import tomllib

    from auv_marl.experiments import tune as tuning

    first = _tune_small(tmp_path, 2)
    resumed = _tune_small(tmp_path, 3)  # the same study, continued to 3 trials
    fresh = _tune_small(tmp_path, 3, name="b")  # uninterrupted
    again = _tune_small(tmp_path, 3, name="c", jobs=2)  # in parallel batches of 2
    assert resumed["meta"]["trials"] == 3 and first["meta"]["trials"] == 2
    params = lambda r: sorted((p["trial"], tuple(sorted(p["params"].items()))) for p in r["front"])  # noqa: E731
    assert params(resumed) == params(fresh), "a resumed study continues as the uninterrupted one"
    assert params(again) == params(fresh), "each trial's sampler is seeded by (seed, trial number)"
    assert resumed["front"] == fresh["front"]
    stored = tomllib.loads((tmp_path / "a" / "pd.toml").read_text())
    assert stored["meta"]["optimiser"].startswith("optuna") and stored["meta"]["rule"] == tuning.CHOICE_RULE
    assert stored["params"] == resumed["params"] and set(stored["values"]) == set(tuning.OBJECTIVES)
    assert stored["front"] and all(set(p["values"]) == set(tuning.OBJECTIVES) for p in stored["front"])
    assert "heldout" in stored and not stored["heldout"]["failed"]
    assert all(d.action_mode == "heading" for d in tuning.tuning_scenarios((1000,), "heading", 10.4))


def test_choice_rule_takes_the_most_accurate_point_under_the_trigger_cap():
    from auv_marl.experiments.tune import TRIGGER_CAP, choose

    def point(rms, rate):
        return {"values": {"steady_rms_z1": rms, "trigger_rate": rate}}

    front = [point(0.01, 0.5), point(0.02, TRIGGER_CAP), point(0.03, 0.02)]
    assert choose(front, every_step=False) is front[1]
    assert choose(front, every_step=True) is front[0]
    assert choose([point(0.01, 0.5), point(0.02, 0.3)], every_step=False)["values"]["trigger_rate"] == 0.3


def test_compare_param_overrides_run_apart_from_the_tuned_results(tmp_path):
    out = tmp_path / "cmp"
    base = (
        "compare",
        "-s",
        "paper_wc1",
        "-m",
        "backstepping",
        "--seeds",
        1,
        "--duration",
        1,
        "-o",
        out,
        "-q",
        "--json",
    )
    r1 = cli(*base)
    r2 = cli(*base, "-p", "trig.every=5")
    assert r1.returncode == 0 and r2.returncode == 0, r2.stderr
    t1 = json.loads(r1.stdout)["tables"]["paper_wc1"]["table3"]["backstepping"]
    t2 = json.loads(r2.stdout)["tables"]["paper_wc1"]["table3"]["backstepping"]
    assert t2["triggers"]["auv_0"]["mean"] == 10  # every 5th of 50 steps
    assert t1["triggers"]["auv_0"]["mean"] != 10
    assert len(list((out / "runs").glob("*.json"))) == 2  # stored apart
    for bad in ("etm.delta", "delta=1", "etm.delta=abc", "etm.delta=nan"):
        r = cli(*base, "-p", bad)
        assert r.returncode == 2 and "Traceback" not in r.stderr and bad.split("=")[0] in r.stderr


def test_compare_randomised_layout_and_mode_run_apart_and_change_the_episode(tmp_path):
    out = tmp_path / "cmp"
    base = (
        "compare",
        "-s",
        "paper_wc1",
        "-m",
        "pd",
        "--seeds",
        2,
        "--duration",
        1,
        "-o",
        out,
        "-q",
        "--json",
    )
    runs = [cli(*base, *extra) for extra in ((), ("--randomise-layout",), ("--mode", "moment"))]
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    assert len(list((out / "runs").glob("*.json"))) == 6  # three variants x two seeds, stored apart
    recs = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))]
    starts = {json.dumps(r["config"]["initial"]) for r in recs}
    assert len(starts) == 3  # the fixed layout (both fixed variants) and one draw per seed
    assert {r["config"]["action_mode"] for r in recs} == {"heading", "moment"}
    r = cli(*base, "--mode", "rudder")
    assert r.returncode == 2 and "Traceback" not in r.stderr
