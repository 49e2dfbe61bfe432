"""Deterministic fault injection into a real ``auv-marl compare`` sweep: at every named point
(after a submit; a worker done but not yet logged; mid-npz; between npz and JSON), each of
SIGINT, SIGTERM and SIGKILL, sent to the sweep's parent alone or to its whole process group,
with ``-j 1`` and ``-j 2``; then a rerun (the suite runs a subset covering every pair of these;
``make stress`` the 48). After each: 0 results lost, 0 episodes run twice, 0
processes left behind, every damaged file recomputed (:mod:`tests.sweep_trials`). No timing
decides anything: the fault fires at a point of the code, not at a moment."""

from __future__ import annotations

import itertools
import signal

import pytest

from auv_marl.experiments import faults

from .sweep_trials import reference_metrics, trial

# the occurrence at which each point fires: after some work is done where the point allows it
OCCURRENCE = {"submitted": 2, "done_unlogged": 1, "mid_npz": 2, "npz_json": 1}
# the local pool's points and targets (``ray_task`` and ``self`` are the Ray backend's: test_ray.py)
MATRIX = list(itertools.product(OCCURRENCE, faults.SIGNALS, ("parent", "group"), (1, 2)))
# the suite runs a covering subset: every point with every signal, and every pair of any two of
# (point, signal, target, workers) at least once (12 of the 48 trials); the other 36 are marked
# ``stress`` and run with the randomised trials in `make stress`
_TW = {"A": ("parent", 1), "B": ("parent", 2), "C": ("group", 1), "D": ("group", 2)}
_DESIGN = {"submitted": "ADB", "done_unlogged": "DAC", "mid_npz": "BCD", "npz_json": "CBA"}
PAIRWISE = [(pt, sig, *_TW[c]) for pt, cs in _DESIGN.items() for sig, c in zip(faults.SIGNALS, cs)]
MATRIX_PARAMS = [
    pytest.param(*m, id=str(m), marks=() if m in PAIRWISE else pytest.mark.stress) for m in MATRIX
]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return reference_metrics(tmp_path_factory.mktemp("clean"))


def test_the_suites_subset_covers_every_pair_of_the_matrix():
    for i, j in itertools.combinations(range(4), 2):
        assert {(m[i], m[j]) for m in MATRIX} == {(m[i], m[j]) for m in PAIRWISE}, (i, j)


@pytest.mark.parametrize(("point", "sig", "target", "workers"), MATRIX_PARAMS)
def test_fault_then_rerun(tmp_path, reference, point, sig, target, workers):
    spec = f"{point}:{sig}:{target}@{OCCURRENCE[point]}"
    o = trial(tmp_path, workers, reference, fault=spec)
    assert not o.no_effect, o.first_stderr
    assert o.first_rc != 0, f"the sweep finished despite the fault: {o.first_stderr}"
    if sig != "SIGKILL":  # a stop that the sweep handles: a clean message, not a traceback
        assert "Traceback" not in o.first_stderr, o.first_stderr
        expected = 1 if sig == "SIGINT" else 143  # click's "Aborted!"; SystemExit(128 + SIGTERM)
        assert o.first_rc == expected, (o.first_rc, o.first_stderr)
    assert o.left_behind == [], f"processes left behind: {o.left_behind}"
    assert o.rerun_rc == 0, o.rerun_stderr
    assert o.lost == 0, "results lost"
    assert o.twice == 0, "episodes run twice (or logged twice)"
    assert o.recomputed_complete == 0, "a result complete before the rerun was recomputed"
    assert o.tmp_left == 0, "a half-written temporary file was left"


def test_fault_spec_errors_name_the_part():
    for spec, word in [
        ("nowhere:SIGINT:parent", "point"),
        ("mid_npz:SIGHUP:parent", "signal"),
        ("mid_npz:SIGINT:everyone", "target"),
        ("mid_npz:SIGINT", "expected"),
        ("mid_npz:SIGINT:parent@0", "occurrence"),
    ]:
        with pytest.raises(ValueError, match=word):
            faults.parse(spec)
    assert faults.parse("mid_npz:SIGKILL:group@3") == ("mid_npz", signal.SIGKILL, "group", 3)


def test_no_fault_configured_is_a_no_op(monkeypatch):
    monkeypatch.delenv(faults.ENV_VAR, raising=False)
    for point in faults.POINTS:
        faults.fault_point(point)  # returns at once
    monkeypatch.setenv(faults.ENV_VAR, "mid_npz:SIGKILL:group")
    faults.fault_point("npz_json")  # another point: nothing happens
