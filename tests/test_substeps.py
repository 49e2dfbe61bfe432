"""Integration accuracy of the env's physics and golden-trajectory regression."""

import numpy as np
import pytest

from auv_marl import dynamics
from auv_marl.scenarios import PRESETS, load_scenario

from .golden import EVERY, GOLDEN, SEED, STEPS, record_pd_episode


@pytest.fixture(scope="module")
def recorded():
    """A 50 s closed-loop PD episode of paper_wc2 (time-varying current, force noise)."""
    return record_pd_episode("paper_wc2", seed=SEED)


def _replay(x0, taus, tds, vcs, params, dt, substeps):
    x, out = x0.copy(), [x0[:, :3]]
    for k in range(len(taus)):
        x = dynamics.rk4_step(x, taus[k], params, dt, substeps, tds[k], vcs[k])
        out.append(x[:, :3])
    return np.array(out)


def test_open_loop_replay_reproduces_the_env(recorded):
    env, xs, taus, tds, vcs = recorded
    assert taus.shape[0] == env.scenario.steps == 2500
    pos = _replay(xs[0], taus, tds, vcs, env.plant.params(), env.scenario.dt, env.scenario.substeps)
    np.testing.assert_allclose(pos, xs[:, :, :3], rtol=0, atol=1e-9)


def test_halving_the_substep_moves_no_position_by_more_than_1mm(recorded):
    env, xs, taus, tds, vcs = recorded
    sc = env.scenario
    a = _replay(xs[0], taus, tds, vcs, env.plant.params(), sc.dt, sc.substeps)
    b = _replay(xs[0], taus, tds, vcs, env.plant.params(), sc.dt, 2 * sc.substeps)
    moved = np.abs(a - b).max()
    assert moved < 1e-3, f"halving the substep moved a position by {moved * 1e3:.3f} mm"
    # and the recorded motion is not trivial: the vehicles travel metres
    assert np.ptp(xs[:, :, 0]) > 5.0


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_uses_the_validated_substep(name):
    sc = load_scenario(name)
    assert sc.dt <= 0.02 and sc.substeps >= 1


def test_golden_trajectory():
    with np.load(GOLDEN) as z:
        golden = z["states"]
    _, xs, _, _, _ = record_pd_episode(steps=STEPS)
    np.testing.assert_allclose(
        xs[::EVERY],
        golden,
        rtol=0,
        atol=1e-8,
        err_msg="physics drifted from the golden run; if intended, regenerate with python -m tests.golden",
    )
