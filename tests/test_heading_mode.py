"""The heading set-point mode (``scenario.action_mode = "heading"``): the vehicle's autopilot
holds the commanded heading at the physics rate; the kernel against the readable model; a held
set-point reached and held within the N limit under paper_wc1's disturbances; the rate
feed-forward carrying a turn between triggers; the effort term without N; the layout version."""

from __future__ import annotations

import numpy as np
import pytest

import auv_marl
from auv_marl import dynamics
from auv_marl.reference import Helix, Line
from auv_marl.scenarios import load_scenario
from auv_marl.vehicles import bluerov2_heavy


def heading_scenario(name="paper_wc1", **changes):
    return load_scenario(name).replace(action_mode="heading", **changes)


def test_kernel_matches_the_readable_model_with_the_autopilot():
    rng = np.random.default_rng(0)
    p = bluerov2_heavy().params()
    p[dynamics.P_HEAD][2] = 1.0
    x = rng.normal(size=(64, 12)) * np.r_[[5] * 3, [0.3, 0.3, 3.0], [0.5] * 6]
    tau = rng.normal(size=(64, 6)) * 20
    hs = np.stack([rng.uniform(-4, 4, 64), rng.normal(size=64) * 0.3], -1)
    ref = dynamics.rhs_reference(x, tau, p, heading=hs)
    np.testing.assert_allclose(
        dynamics.rhs(x, tau, p, heading=hs), ref, rtol=0, atol=1e-10 * np.abs(ref).max()
    )
    # the autopilot replaces the commanded N; without it the set-point is ignored
    p_off = bluerov2_heavy().params()
    np.testing.assert_array_equal(dynamics.rhs(x, tau, p_off, heading=hs), dynamics.rhs(x, tau, p_off))
    assert not np.allclose(dynamics.rhs(x, tau, p, heading=hs), dynamics.rhs(x, tau, p_off))


def run_setpoint(sc, setpoint, steps, seed=0):
    """Every agent triggers once at t = 0 with X = Y = Z = 0 and N = setpoint / pi, then holds."""
    env = auv_marl.parallel_env(sc, max_cycles=steps)
    env.reset(seed=seed)
    first = {a: np.r_[0.0, 0.0, 0.0, setpoint / np.pi, 1.0] for a in env.agents}
    hold = {a: np.r_[0.0, 0.0, 0.0, 0.0, -1.0] for a in env.agents}
    psi, effort = [], []
    obs, rew, *_, infos = env.step(first)
    effort.append([infos[a]["r_effort"] for a in env.possible_agents])
    psi.append(env.true_states[:, 5])
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: hold[a] for a in env.agents})
        psi.append(env.true_states[:, 5])
    return env, np.array(psi), np.array(effort)


def test_a_held_setpoint_is_reached_and_held_within_the_n_limit():
    """A 90 deg turn commanded once on a straight path (so no rate feed-forward) with paper_wc1's
    current, force disturbance and model mismatch: reached within 5 deg in 3 s, then held within
    3 deg, the predicted steady offset being d / (I_z wn^2) <= 0.03 rad for its largest yaw moment."""
    sc = heading_scenario(reference=Line(start=(0.0, 22.0, 5.0), velocity=(0.2, 0.0, 0.0)))
    env, psi, effort = run_setpoint(sc, np.pi / 2, steps=750)
    err = np.degrees(np.abs(dynamics.wrap_angle(psi - np.pi / 2)))
    t = 0.02 * np.arange(1, len(psi) + 1)
    assert err[t >= 3.0].max() < 3.0, err[t >= 3.0].max(0)
    assert err[(t >= 2.0) & (t < 3.0)].max() < 5.0
    assert np.all(effort == 0.0)  # the set-point is not effort, and X = Y = Z = 0
    # the demand saturates at the start (a 90 deg error) and the clip keeps it at the limit
    kp, kd = sc.plant.heading_gains
    assert kp * np.pi / 2 > sc.plant.tau_max[5]
    f = env.layout.unpack(env.core.obs[0, 0])
    assert f["held_tau"][3] == pytest.approx(0.5)
    assert env.layout.version == "obs-v1/heading"


def test_the_rate_feed_forward_carries_a_turn_between_triggers():
    """On the helical `tuning` path the leader triggers once with the path's heading as set-point:
    the latched rate feed-forward (its observed ref_r) turns the set-point with the path, so the
    heading follows it for 15 s without another trigger."""
    sc = heading_scenario("tuning", duration=15.0)
    ref = sc.reference
    assert isinstance(ref, Helix)
    env = auv_marl.parallel_env(sc)
    obs, _ = env.reset(seed=1)
    f = env.layout.unpack(obs["auv_0"])
    assert abs(f["ref_r"]) > 0.01  # the path turns
    env.core.x[0, 0, 5] = f["ref_psi"]  # start on the path's heading
    first = {a: np.r_[0, 0, 0, f["ref_psi"] / np.pi, 1.0] for a in env.agents}
    hold = {a: np.r_[0, 0, 0, 0, -1.0] for a in env.agents}
    env.step(first)
    errs = []
    while env.agents:
        env.step({a: hold[a] for a in env.agents})
        errs.append(dynamics.wrap_angle(env.true_states[0, 5] - ref.heading(env.time)))
    assert np.degrees(np.abs(errs)).max() < 3.0
    # without the feed-forward the set-point stays put and the path turns away from it
    assert abs(f["ref_r"]) * 15.0 > np.radians(15)  # an 18 deg turn, followed within 3 deg


def test_presets_run_in_heading_mode_and_moment_mode_stays_the_dataclass_default():
    from auv_marl.scenarios import PRESETS, Scenario

    for name in PRESETS:  # the paper's states are translational: every preset holds heading onboard
        env = auv_marl.parallel_env(name)
        assert env.scenario.action_mode == "heading" and env.layout.version == "obs-v1/heading", name
    assert Scenario.__dataclass_fields__["action_mode"].default == "moment"
    env = auv_marl.parallel_env(load_scenario("paper_wc1").replace(action_mode="moment"))
    assert env.layout.version == "obs-v1/moment"
    with pytest.raises(auv_marl.ScenarioError, match="action_mode"):
        load_scenario("paper_wc1").replace(action_mode="rudder")


EVENT_METHODS = ("etm_mpc", "etm_mpc_prediction", "rbfnn", "detm", "backstepping")


@pytest.fixture(scope="module")
def both_modes():
    """Every event-triggered method on paper_wc1, 15 s, in each mode (seed 0)."""
    from auv_marl.experiments.runner import run_episode

    out = {}
    for m in EVENT_METHODS:
        for mode in ("moment", "heading"):
            sc = load_scenario("paper_wc1").replace(action_mode=mode)
            out[m, mode] = run_episode(sc, m, 0, max_steps=750)[1]
    return out


@pytest.mark.parametrize("method", EVENT_METHODS)
def test_scripted_methods_send_setpoints_and_their_rules_watch_translation_only(both_modes, method):
    """In heading set-point mode the controllers send the desired heading, the vehicle's autopilot
    holds it, and the rules stop firing on heading: yaw-driven events < 10 % of the triggers (they
    are 19-88 % of them in moment mode), with the heading RMS after 10 s no worse."""
    moment, heading = both_modes[method, "moment"]["metrics"], both_modes[method, "heading"]["metrics"]
    assert not both_modes[method, "heading"]["failed"]
    yaw = heading["trigger_causes"].get("plan_heading", 0) + heading["trigger_causes"].get("error_heading", 0)
    assert yaw < 0.10 * sum(heading["triggers"])
    yaw_m = moment["trigger_causes"].get("plan_heading", 0) + moment["trigger_causes"].get("error_heading", 0)
    assert yaw_m > 0.15 * sum(moment["triggers"])  # (what the mode removes)
    assert np.nanmean(heading["steady_rms_heading"]) <= np.nanmean(moment["steady_rms_heading"])
    assert np.nanmax(heading["steady_rms_heading"]) < np.radians(2.0)


def test_pd_in_heading_mode_commands_the_desired_heading():
    from auv_marl.policies.registry import make_team

    sc = heading_scenario()
    env = auv_marl.parallel_env(sc)
    team = make_team("pd", sc, env.layout)
    obs, _ = env.reset(seed=0)
    team.reset(0)
    for _ in range(100):
        actions = team.act(obs, env.agents)
        obs, *_ = env.step(actions)
    f = env.layout.unpack(obs["auv_0"])
    psi_d = float(np.ravel(f["ref_psi"])[0])
    assert actions["auv_0"][3] == pytest.approx(psi_d / np.pi, abs=0.02)  # the set-point, normalised
    assert abs(float(f["euler"][2]) - psi_d) < np.radians(3.0)  # and the autopilot holds it
