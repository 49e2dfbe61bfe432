"""The env's whole interface against goldens recorded before the batched-core refactor (see
:mod:`tests.golden`): every preset, random actions and the ``pd`` and ``etm_mpc`` teams, 150 steps
each. Bit for bit where the machine rounds as the recording one did (same architecture, numba and
numpy, and numpy's elementary functions alike); elsewhere within the measured tolerance with every
decision the same. Never skipped."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import auv_marl.core
import auv_marl.stages

from . import golden as G

RECORD = json.loads(G.ENV_GOLDEN.read_text())
EXACT, WHY = G.comparison_mode(RECORD["recorded_on"])
CHEAP = "paper_wc1/random"  # 0.15 s


@pytest.fixture(scope="module")
def stored():
    """The stored trajectory of the cheap run, loaded once (copy before changing it)."""
    return G.load_trajectories(G.ENV_TRAJECTORIES, [CHEAP])[CHEAP]


@pytest.mark.parametrize("key", sorted(RECORD["runs"]))
def test_env_matches_golden(key):
    _, report = G.check_env_run(key, RECORD)
    assert report is None, (
        f"{key}: the env moved from its golden (compared {WHY})\n{report}\n"
        "if intended, regenerate with python -m tests.golden and say why in the commit"
    )


def test_the_golden_file_says_where_it_was_recorded():
    on = RECORD["recorded_on"]
    assert set(G.EXACT_KEYS) <= set(on) and on["arch"] and on["numba"] and on["numpy"]
    assert RECORD["trajectories"] == G.ENV_TRAJECTORIES.name and RECORD["steps"] == G.ENV_STEPS


def test_stored_trajectories_are_the_digested_ones():
    """The .npz holds everything the digests cover: they are recomputed from it bit for bit."""
    runs = G.load_trajectories(G.ENV_TRAJECTORIES)
    assert sorted(runs) == sorted(RECORD["runs"])
    for key, tr in runs.items():
        want = RECORD["runs"][key]
        assert G.env_digests(tr) == {"steps": want["steps"], "fields": want["fields"]}, key
        assert tr.steps == G.ENV_STEPS + 1 and G.ACTION in tr.fields
        assert set(tr.margins) == set(G.ENV_DECISIONS)
        assert tr.fields["obs"].dtype == np.float32 and tr.fields[G.ACTION].dtype == np.float32


def test_the_cpu_name_decides_nothing():
    here = G.fp_signature()
    assert G.comparison_mode({**here, "cpu": "emeraldrapids", "numpy_simd": ["X86_V3"]}, here)[0]
    for key, other in [
        ("arch", "aarch64"),
        ("numba", "0.61.0"),
        ("numpy", "2.2.0"),
        ("numeric_fingerprint", "0" * 16),
    ]:
        exact, why = G.comparison_mode({**here, key: other}, here)
        assert not exact and key in why


def test_the_open_loop_replay_is_the_closed_loop():
    """The tolerance path drives the env by the recorded actions: that replay is the run itself."""
    closed = G.record_env_episode("paper_wc1", "pd")
    replay = G.record_env_episode("paper_wc1", "pd", replay=closed)
    assert G.compare_trajectories(replay, closed, exact=True).ok


# ----------------------------------------------------------------------------- a perturbed env
@pytest.fixture
def z1_nudged(monkeypatch):
    """The env with the leader's true x error nudged by ``delta`` m from step 40 on (reset is
    call 0 of the errors; a reward term reads it, nothing feeds it back)."""
    calls = {"n": 0, "delta": 0.0}
    errors = auv_marl.stages.formation_errors

    def nudged(*a, **kw):
        z1, z2 = errors(*a, **kw)
        if calls["n"] >= 40:
            z1 = z1.copy()
            z1[:, 0, 0] += calls["delta"]
        calls["n"] += 1
        return z1, z2

    monkeypatch.setattr(auv_marl.stages, "formation_errors", nudged)

    def nudge(delta):
        calls.update(n=0, delta=delta)

    return nudge


def test_a_perturbed_env_fails_bit_for_bit_with_its_first_step_field_and_agent(z1_nudged, stored):
    want = stored if EXACT else G.record_env_episode(*CHEAP.split("/"))  # before the nudge
    z1_nudged(1e-9)
    if EXACT:  # the golden test itself
        _, rep = G.check_env_run(CHEAP, RECORD)
    else:
        got = G.record_env_episode(*CHEAP.split("/"))
        rep = G.compare_env_run(got, want, exact=True)
    assert rep is not None and not rep.ok
    first = rep.first
    assert (first.step, first.field, first.agent) == (40, "reward", "auv_0"), rep
    assert [d.field for d in rep.deviations] == ["reward", "info.z1", "info.r_z1"], rep
    z1 = next(d for d in rep.deviations if d.field == "info.z1")
    assert (z1.step, z1.agent, z1.component) == (40, "auv_0", 0)
    assert z1.max_abs == pytest.approx(1e-9, rel=1e-3) and z1.entries == len(range(40, 151))
    text = str(rep)
    assert "first difference at step 40, field reward, agent auv_0" in text
    assert "largest deviation" in text and "info.z1[0]" in text


def test_the_tolerance_passes_a_small_nudge_and_fails_a_large_one(z1_nudged, stored):
    z1_nudged(1e-12)  # ~1e-11 relative: inside rtol 1e-6 / atol 1e-9
    rep = G.compare_env_run(G.record_env_episode(*CHEAP.split("/"), replay=stored), stored, exact=False)
    assert rep.ok, rep
    z1_nudged(1e-5)
    rep = G.compare_env_run(G.record_env_episode(*CHEAP.split("/"), replay=stored), stored, exact=False)
    assert not rep.ok and rep.first.step == 40 and rep.first.agent == "auv_0"
    z1 = next(d for d in rep.deviations if d.field == "info.z1")
    assert z1.component == 0 and z1.max_abs == pytest.approx(1e-5, rel=1e-6)


# ----------------------------------------------------------------------------- the tolerance path
def test_the_tolerance_path_passes_on_the_true_data(stored):
    """Recorded on another machine (faked numpy version): open loop, within the tolerance."""
    other = {**RECORD, "recorded_on": {**RECORD["recorded_on"], "numpy": "0.0.0"}}
    got, rep = G.check_env_run(CHEAP, other, golden=stored)
    assert rep is None, rep
    assert G.compare_env_run(got, stored, exact=False).compared == stored.steps


def _flip(tr, name, k, i):
    out = tr.copy()
    out.fields[name][k, i] = ~out.fields[name][k, i]
    return out


@pytest.mark.parametrize("decision", ["info.triggered", "info.collided"])
def test_the_tolerance_path_fails_on_a_flipped_decision_unless_its_margin_was_tiny(stored, decision):
    m = stored.margins[decision]
    k, i = (int(v) for v in np.argwhere((m > 0.1) & np.isfinite(m) & stored.live)[60])
    agent = stored.agents[i]
    flipped = _flip(stored, decision, k, i)
    rep = G.compare_env_run(flipped, stored, exact=False)
    assert not rep.ok and (rep.first.step, rep.first.field, rep.first.agent) == (k, decision, agent), rep

    tiny = stored.copy()
    tiny.margins[decision][k, i] = 1e-12  # as if the recording had decided within 1e-12 of the threshold
    later = flipped.copy()  # what follows a flip is another episode: not compared
    later.fields["reward"][k + 3, i] += 1.0
    rep = G.compare_env_run(later, tiny, exact=False)
    assert rep.ok and rep.excused == [(k, decision, agent, 1e-12)] and rep.compared == k, rep
    assert "allowed: " + decision in str(rep)
    assert not G.compare_env_run(later, tiny, exact=True).ok  # bit for bit, nothing is excused


def test_the_tolerance_path_on_a_cpu_without_avx512():
    """A real other machine: numpy's SIMD limited to AVX2 (NPY_DISABLE_CPU_FEATURES) rounds the
    heading reward otherwise, so the digests differ; the fingerprint sees it and the tolerance
    path passes."""
    from numpy._core._multiarray_umath import __cpu_features__

    if platform.machine() != "x86_64" or not __cpu_features__.get("X86_V4"):
        pytest.skip("needs an x86-64 CPU with AVX-512 to emulate one without")
    code = (
        "import json; from tests import golden as G; r = json.loads(G.ENV_GOLDEN.read_text()); "
        f"k = {CHEAP!r}; got = G.record_env_episode(*k.split('/')); "
        "print(G.env_digests(got)['steps'] == r['runs'][k]['steps'], G.comparison_mode(r['recorded_on'])[0], "
        "G.check_env_run(k, r)[1] is None)"
    )
    env = {
        **os.environ,
        "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",
        "PYTHONWARNINGS": "ignore",
    }
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=env,
        cwd=Path(__file__).parents[1],
        check=True,
    )
    assert out.stdout.split() == ["False", "False", "True"], out.stdout + out.stderr
