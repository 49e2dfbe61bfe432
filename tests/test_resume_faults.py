"""Kill-and-resume of the tuning and the training, by deterministic fault injection
(:mod:`auv_marl.experiments.faults`): at every named point of a tuning study (inside ``ask``, at a
trial's evaluation, inside a batch's ``tell``, half-way through a batch's journal line, between
batches) and of a training run (at a rollout's start after its checkpoint, half-way through a
checkpoint's write), SIGTERM, SIGINT or SIGKILL to the process or its group; then the same command
resumed. The resumed result must equal the uninterrupted one bit for bit: the study's journal (every
trial's parameters and objective values) and its front, the trained weights, and the CSV log's
rows but for its clock columns. Marked ``faults`` (``make test-faults``, a CI step of its own)."""

from __future__ import annotations

import csv
import itertools
import json
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from auv_marl.experiments.faults import DIR_VAR, ENV_VAR

from .sweep_trials import GONE_S, base_env, session_processes

pytestmark = pytest.mark.faults

#: a small study: pd (2 dimensions, NSGA-II population 8), 9 trials, so the kills land in the
#: evolutionary part as well as the random first population; one 10.2 s tuning draw per trial
TUNE_ARGS = (
    "'pd', budget=9, seed=3, jobs={jobs}, out_dir={out!r}, seeds=(1000,), heldout=(2000,), duration=10.2"
)
TUNE = "from auv_marl.experiments.tune import tune; tune(" + TUNE_ARGS + ")"
#: a tiny PPO (2 episodes x 5 agents, 16-step rollouts), 4 rollouts, a checkpoint at every one; the
#: final evaluation over 12 s
TRAIN = (
    "from auv_marl.experiments import train as t; t.EVALUATION['duration'] = 12.0; "
    "t.train('rl_trigger', 640, seed=3, out_dir={out!r}, resume={resume}, checkpoint_s=0.0, "
    "hyper={{'n_episodes': 2, 'n_steps': 16, 'batch_size': 80, 'n_epochs': 1, 'net_arch': [16]}})"
)


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    """``code`` in a new session (so a signal to its group reaches it alone); waits until every
    process of the session is gone."""
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        preexec_fn=lambda: (signal.signal(signal.SIGINT, signal.SIG_DFL), None)[1],
    )
    out, err = p.communicate(timeout=600)
    deadline = time.monotonic() + GONE_S
    while session_processes(p.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not session_processes(p.pid), f"processes left behind: {session_processes(p.pid)}"
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def _faulted(code: str, spec: str, tmp: Path) -> subprocess.CompletedProcess:
    counter = tmp / "fault-count"
    counter.mkdir()
    r = _run(code, {**base_env(), ENV_VAR: spec, DIR_VAR: str(counter)})
    assert "had no effect" not in r.stderr, r.stderr
    assert r.returncode != 0, f"finished despite the fault {spec}: {r.stderr}"
    return r


# ------------------------------------------------------------------------------------- tuning
def _study(out: Path) -> dict:
    """Every trial's parameters and values in order (the journal's batches flattened: their size
    is the number of trial workers) and the stored result but for its clock and date."""
    (journal,) = out.glob("*.jsonl")
    header, *batches = [json.loads(line) for line in journal.read_text().splitlines()]
    trials = [t for b in batches for t in b["trials"]]
    assert [b["first"] for b in batches] == list(
        itertools.accumulate([0] + [len(b["trials"]) for b in batches])
    )[:-1]
    result = tomllib.loads((out / "pd.toml").read_text())
    for k in ("wall_s_this_run", "date"):
        result["meta"].pop(k)
    return {"header": header, "trials": trials, "result": result}


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """The uninterrupted studies, with one and two trial workers (run here: the same code as the
    subprocess runs, without its start-up)."""
    from auv_marl.experiments.tune import tune

    out = {}
    for jobs in (1, 2):
        d = tmp_path_factory.mktemp(f"tune{jobs}")
        eval("tune(" + TUNE_ARGS.format(jobs=jobs, out=str(d)) + ")", {"tune": tune})
        out[jobs] = _study(d)
    assert out[1] == out[2], "the study depends on the number of trial workers"
    return out


TUNE_MATRIX = [
    # point, occurrence (past the first population of 8 where it can be: 24 asks fill it), signal,
    # target, trial workers
    ("tune_ask", 25, "SIGKILL", "parent", 2),
    ("tune_ask", 3, "SIGTERM", "parent", 1),
    ("tune_evaluate", 9, "SIGKILL", "group", 2),
    ("tune_tell", 9, "SIGTERM", "parent", 2),
    ("tune_journal", 5, "SIGKILL", "parent", 2),
    ("tune_journal", 2, "SIGTERM", "group", 1),
    ("tune_told", 8, "SIGINT", "parent", 1),
    ("tune_told", 4, "SIGKILL", "group", 2),
]


@pytest.mark.xdist_group("tune")  # one worker runs them, on one reference fixture
@pytest.mark.parametrize(("point", "k", "sig", "target", "jobs"), TUNE_MATRIX, ids=lambda v: str(v))
def test_a_killed_study_resumes_as_the_uninterrupted_one(tmp_path, tuned, point, k, sig, target, jobs):
    out = tmp_path / "study"
    code = TUNE.format(jobs=jobs, out=str(out))
    _faulted(code, f"{point}:{sig}:{target}@{k}", tmp_path)
    r = _run(code, base_env())
    assert r.returncode == 0, r.stderr
    assert _study(out) == tuned[jobs]
    assert not list(out.glob(".*.tmp")), "a half-written file was left"


# ----------------------------------------------------------------------------------- training
def _trained(out: Path) -> dict:
    import numpy as np
    import torch

    state = torch.load(out / "policy.pt", map_location="cpu", weights_only=True)
    with open(out / "logs" / "progress.csv", newline="") as fh:  # columns by name: SB3 orders them by a set
        log = [{k: v for k, v in row.items() if not k.startswith("time/")} for row in csv.DictReader(fh)]
    run = json.loads((out / "run.json").read_text())
    return {
        "weights": {k: np.asarray(v).tobytes() for k, v in state.items()},
        "log": log,
        "evaluation": run["evaluation"],
        "done": run["done"],
    }


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("train")
    r = _run(TRAIN.format(out=str(d), resume=False), base_env())
    assert r.returncode == 0, r.stderr
    return _trained(d)


TRAIN_MATRIX = [
    ("train_rollout", 2, "SIGTERM", "parent"),
    ("train_rollout", 3, "SIGKILL", "group"),
    ("train_ckpt", 2, "SIGKILL", "parent"),
    ("train_ckpt", 3, "SIGINT", "group"),
]


@pytest.mark.parametrize(("point", "k", "sig", "target"), TRAIN_MATRIX, ids=lambda v: str(v))
def test_a_killed_training_resumes_as_the_uninterrupted_one(tmp_path, trained, point, k, sig, target):
    out = tmp_path / "run"
    _faulted(TRAIN.format(out=str(out), resume=False), f"{point}:{sig}:{target}@{k}", tmp_path)
    assert (out / "checkpoint.zip").is_file()
    r = _run(TRAIN.format(out=str(out), resume=True), base_env())
    assert r.returncode == 0, r.stderr
    got = _trained(out)
    assert got["weights"] == trained["weights"], "the resumed weights differ"
    assert got["log"] == trained["log"], "the resumed CSV log differs (its clock columns aside)"
    assert got["evaluation"] == trained["evaluation"] and got["done"] == trained["done"]
    assert not list(out.glob(".*.tmp")), "a half-written file was left"
