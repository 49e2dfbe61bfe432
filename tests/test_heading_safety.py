"""Tests of the heading and safety features of commit 7bb3102: the heading law's yaw disturbance
observer (``auv_marl.policies.common.HeadingLaws``), the yaw rate in the leader's packets
(``ref_r``), the backstepping laws' barrier safety filters (``auv_marl.policies.avoidance.safety_filters``
and ``safety_filters_acceleration``), the ETM rules' barrier safety event
(``auv_marl.policies.triggers.TimedBatch``) and the prediction-error rule's residual filter. The
batched laws run with one row (or a few) where one agent's would do.

The closed-loop episodes are shortened to what still shows the effect (runtime: ~35 s on one core).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from auv_marl.channel import ChannelConfig
from auv_marl.disturbances import OceanCurrent, SensorNoise
from auv_marl.experiments.runner import rollout
from auv_marl.formation import FormationEnv
from auv_marl.obstacles import Sphere
from auv_marl.policies.avoidance import APF, safety_filters, safety_filters_acceleration
from auv_marl.policies.batch import CAUSE_CODES, Fields, stack_params
from auv_marl.policies.common import HeadingLaws, NominalModel
from auv_marl.policies.registry import build, load_tuned
from auv_marl.policies.triggers import DynamicETMBatch, PredictionErrorETMBatch, StaticETMBatch
from auv_marl.scenarios import load_scenario
from auv_marl.vehicles import Vehicle, bluerov2_heavy

from .test_policies import (
    LINE,
    SEED,
    SETPOINT,
    drive,
    fields,
    heading_error_deg,
    held_pd_episode,
    nominal,
    single,
    step_index,
)


# ============================================================================ 1. HeadingLaws
def yaw_axis(
    law: HeadingLaws,
    delta: float,
    T: float,
    dt: float = 0.02,
    psi0: float = 0.3,
    psi_d: float = 0.0,
    duplicate=False,
):
    """Closed loop of ``law`` on the pure yaw axis J_z r_dot = N - d_l r - d_q |r| r + J_z delta of
    each of its rows (the law's own nominal parameters, delta an unknown constant yaw acceleration),
    N held over each control step (zero-order hold, RK4 with 4 substeps). Called in the order
    BatchPolicy uses: observe, command, commit. ``duplicate``: observe a second time at each time
    stamp with a wrong yaw rate (must be ignored). Returns t (K,) and psi, r, estimate (K, rows)
    (K = T/dt + 1)."""
    m, M = law.model, law.rows
    jz, dl, dq, scale = m.jz, float(m.dl[5]), float(m.dq[5]), float(m.cmd_scale[3])

    def rate(r, n):
        return (n - dl * r - dq * np.abs(r) * r) / jz + delta

    def fields(t, r):
        nu = np.zeros((M, 6))
        nu[:, 5] = r
        return {"time": np.full(M, t), "nu": nu}

    steps = round(T / dt)
    psi, r = np.full(M, psi0), np.zeros(M)
    t_out, out = np.zeros(steps + 1), np.zeros((3, steps + 1, M))
    law.reset(np.ones(M, bool))
    for k in range(steps + 1):
        t = k * dt
        est = law.observe(fields(t, r), dt)
        if duplicate:
            np.testing.assert_array_equal(law.observe(fields(t, r + 0.7), dt), est)
        t_out[k], out[:, k] = t, (psi, r, law.estimate)
        if k == steps:
            break
        n = law.command(psi, r, np.full(M, psi_d), np.zeros(M))
        cmd = np.zeros((M, 4))
        cmd[:, 3] = np.clip(n / scale, -1.0, 1.0)
        law.commit(cmd)
        n_held = cmd[:, 3] * scale
        h = dt / 4
        for _ in range(4):  # RK4 of (psi, r)
            k1p, k1r = r, rate(r, n_held)
            k2p, k2r = r + h / 2 * k1r, rate(r + h / 2 * k1r, n_held)
            k3p, k3r = r + h / 2 * k2r, rate(r + h / 2 * k2r, n_held)
            k4p, k4r = r + h * k3r, rate(r + h * k3r, n_held)
            psi = psi + h / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
            r = r + h / 6 * (k1r + 2 * k2r + 2 * k3r + k4r)
    return t_out, *out


def step_index_t(t, when):
    return int(np.searchsorted(t, when - 1e-9))


DELTA = 1.0  # rad/s^2: J_z delta = 0.59 N m, far inside the 22 N m yaw limit (no saturation)


@pytest.mark.parametrize("vehicle", [bluerov2_heavy(), Vehicle()], ids=["bluerov2_heavy", "default"])
def test_heading_observer_estimates_the_yaw_disturbance_and_removes_the_steady_error(vehicle):
    """With the observer (L = 3 rad/s, row 0) the estimate converges to delta at the observer's
    bandwidth (delta_hat_dot = L (delta - delta_hat): within 1 % after 2 s = 6 / L) and the heading
    settles on psi_d; without it (observer_wn = 0, row 1 of the same law) the PD law's steady state
    r = 0, J_z wn^2 e + J_z delta = 0 leaves e = psi_d - psi = -delta / wn^2 (1/16 rad = 3.6 deg
    for wn = 4)."""
    model = NominalModel(vehicle)
    wn, L = 4.0, 3.0
    t, psi, r, est = yaw_axis(HeadingLaws(model, 2, wn=wn, observer_wn=[L, 0.0]), DELTA, T=10.0)
    assert abs(est[step_index_t(t, 2.0), 0] - DELTA) < 0.01 * DELTA
    assert abs(est[-1, 0] - DELTA) < 1e-4
    late = t >= 6.0
    assert np.abs(psi[late, 0]).max() < 1e-3, (
        f"steady heading error {np.degrees(np.abs(psi[late, 0]).max()):.3f} deg"
    )
    assert np.abs(r[late, 0]).max() < 1e-3

    assert np.all(est[:, 1] == 0.0), "observer_wn = 0: no estimate"
    e_ss = DELTA / wn**2
    assert e_ss > 0.06  # 3.6 deg: a clear gap to the observer's ~0
    np.testing.assert_allclose(psi[late, 1], e_ss, rtol=0.01)  # psi_d = 0: psi = -e = delta / wn^2
    # a row of a two-row law is the same law alone
    alone = yaw_axis(HeadingLaws(model, 1, wn=wn, observer_wn=L), DELTA, T=10.0)
    np.testing.assert_array_equal(alone[1][:, 0], psi[:, 0])


def test_heading_observer_observe_twice_at_one_time_stamp_is_a_no_op():
    """A controller and its fallback share one law: a second observe at the same time stamp (here
    with a wrong yaw rate) changes nothing, so the closed loop is the same as with one call."""
    model = NominalModel(bluerov2_heavy())
    once = yaw_axis(HeadingLaws(model, 1, 4.0), DELTA, T=3.0)
    twice = yaw_axis(HeadingLaws(model, 1, 4.0), DELTA, T=3.0, duplicate=True)
    for a, b in zip(once, twice):
        np.testing.assert_array_equal(a, b)
    assert abs(once[3][-1, 0] - DELTA) < 0.01  # the estimate does move (the comparison is not vacuous)


def test_heading_observer_uses_the_held_moment():
    """The observer takes the moment committed for the coming step: a law that is never told the
    held moment (commit skipped) attributes the moment the loop applies to the disturbance and
    estimates the wrong delta."""
    model = NominalModel(bluerov2_heavy())

    class NoCommit(HeadingLaws):
        def commit(self, command):
            pass

    _, _, _, est = yaw_axis(NoCommit(model, 1, 4.0), DELTA, T=10.0)
    _, _, _, good = yaw_axis(HeadingLaws(model, 1, 4.0), DELTA, T=10.0)
    assert abs(good[-1, 0] - DELTA) < 1e-4
    assert abs(est[-1, 0] - DELTA) > 0.5 * DELTA  # steady state: N = -J_z delta, so delta_hat -> 0


@pytest.mark.parametrize(
    "kw",
    [{"wn": 0.0}, {"wn": -1.0}, {"zeta": 0.0}, {"observer_wn": -0.1}, {"wn": [4.0, 0.0]}],
    ids=["wn0", "wn-", "zeta0", "observer-", "one-row"],
)
def test_heading_law_bad_parameters_raise_valueerror(kw):
    with pytest.raises(ValueError):
        HeadingLaws(NominalModel(Vehicle()), 2, **{"wn": 4.0, **kw})


def test_heading_law_accepts_observer_off():
    law = HeadingLaws(NominalModel(Vehicle()), 1, 4.0, observer_wn=0.0)
    assert law.L[0] == 0.0


# ============================================================================ 2. heading closed loop
PD_GAINS = {"pd.wn": 0.8, "pd.heading_wn": 4.0}  # the defaults, fixed here: retuning must not move the test


def test_pd_leader_heading_on_paper_wc1_is_held_by_the_observer():
    """paper_wc1 (composite force with a yaw moment, 10 % mismatch), pd: the leader's heading error
    after 10 s stays well below what the PD heading law alone leaves, on every one of four
    disturbance draws (measured on 20 s, seeds 0-3: 0.8-1.7 deg with the observer vs 2.7-5.6 deg
    without). Gains fixed (the tuned heading_wn shrinks both errors as 1 / wn^2). Moment mode: the
    heading law commands the yaw moment (in the presets' heading mode the autopilot holds it)."""
    sc = load_scenario("paper_wc1").replace(duration=20.0, action_mode="moment")
    errs = {"observer": [], "none": []}
    for seed in range(4):
        for label, extra in (("observer", {}), ("none", {"pd.heading_observer_wn": 0.0})):
            env = FormationEnv(sc)
            traj = rollout(env, build("pd", sc, env.layout, {**PD_GAINS, **extra}), seed)
            errs[label].append(
                float(heading_error_deg(traj, sc.reference)[step_index(traj, 10.0) :, 0].max())
            )
    obs_, none = np.array(errs["observer"]), np.array(errs["none"])
    assert (obs_ < 2.5).all(), errs
    assert (none > 2.5 * obs_).all(), errs
    assert none.mean() > 4.0, errs


# ============================================================================ 3. ref_r
def test_packets_carry_the_leaders_measured_yaw_rate_and_the_leader_sees_the_path_rate():
    """Ideal channel, leader-only graph, sensor noise on (so "measured" differs from true), an
    event-triggered method (the leader holds between packets). A packet sent at step k is in the
    followers' observation at k + 1 on: their ``ref_r`` is the leader's measured yaw rate nu[5] at
    its last trigger step, and its age that step's age. The leader's own ``ref_r`` is the reference
    path's heading rate (v_x a_y - v_y a_x) / |v_h|^2 now."""
    sc = load_scenario("paper_wc2").replace(duration=4.0, channel=ChannelConfig(packet_rate=math.inf))
    assert sc.channel.ideal and sc.noise.angular_velocity > 0
    env = FormationEnv(sc)
    team = build("backstepping", sc, env.layout, load_tuned("backstepping"))
    L = env.layout
    obs, _ = env.reset(seed=SEED)
    team.reset(SEED)
    last = None  # (time, measured r, measured psi) of the leader's last trigger
    n_checked, n_held, r_ref = 0, 0, []
    diff_true = 0.0
    while env.agents:
        f0 = L.unpack(obs["auv_0"])
        t = float(f0["time"])
        _, v, a = (x[0] for x in sc.reference.evaluate(np.array([t])))
        r_path = (v[0] * a[1] - v[1] * a[0]) / (v[0] ** 2 + v[1] ** 2)
        np.testing.assert_allclose(float(f0["ref_r"]), r_path, rtol=1e-5, atol=1e-7)
        r_ref.append(r_path)
        for agent in env.agents[1:]:
            fi = L.unpack(obs[agent])
            if last is None:
                assert fi["ref_valid"] == 0 and fi["ref_r"] == 0
                continue
            assert fi["ref_valid"] == 1
            assert fi["ref_r"] == last[1], f"t={t:.2f} {agent}: ref_r {fi['ref_r']} != leader's r {last[1]}"
            assert fi["ref_psi"] == last[2]
            assert abs(float(fi["ref_age"]) - (t - last[0])) < 1e-5
            n_checked += 1
            n_held += bool(t - last[0] > sc.dt + 1e-9)
        actions = team.act(obs)
        if actions["auv_0"][4] > 0:
            last = (t, f0["nu"][5], f0["euler"][2])
            diff_true = max(diff_true, abs(float(f0["nu"][5]) - float(env.true_states[0, 11])))
        obs, *_ = env.step(actions)
    assert n_checked > 100 and n_held > 10, "some follower steps see a held (older) packet"
    assert diff_true > 1e-4, "the noise makes measured and true yaw rate differ"
    assert np.ptp(r_ref) > 1e-3, "the reference path turns (ref_r is not trivially constant)"


# ============================================================================ 4. safety filters
APF_CFG = APF(vehicle_radius=0.4, influence=2.0, barrier_rate=1.0, barrier_margin=0.2)


def as_rows(layout, *fs) -> Fields:
    """Agents' fields (dicts of float64 arrays, one per row) as the rows of a :class:`Fields`,
    packed in float64 (nothing rounded)."""
    x = np.zeros((len(fs), layout.size))
    for i, f in enumerate(fs):
        for k, v in f.items():
            x[i, layout.slice(k)] = np.asarray(v, float).reshape(-1)
    return Fields(layout, x)


class Scene:
    """One agent's observation fields (``f``, float64) and its layout; the batched filters on it as
    one row."""

    def __init__(self, layout, f):
        self.layout, self.f = layout, f

    def velocity(self, mu, cfg=APF_CFG, **changes) -> np.ndarray:
        return safety_filters(np.asarray(mu, float)[None], as_rows(self.layout, {**self.f, **changes}), cfg)[
            0
        ]

    def acceleration(self, u, cfg=APF_CFG, **changes) -> np.ndarray:
        F = as_rows(self.layout, {**self.f, **changes})
        return safety_filters_acceleration(np.asarray(u, float)[None], F, cfg)[0]


@pytest.fixture(scope="module")
def sphere_ahead():
    """A real single-AUV observation (AUV at (0, 0, 5) heading north) with a sphere of radius 1
    centred 3 m ahead: obs_rel = (3, 0, 0), surface distance 2, barrier h = 2 - 0.4 - 0.2 = 1.4 m."""
    sc = single(SETPOINT, duration=1.0, obstacles=(Sphere(center=(3.0, 0.0, 5.0), radius=1.0),))
    env = FormationEnv(sc)
    obs, _ = env.reset(seed=SEED)
    f = {k: np.array(v, dtype=float) for k, v in env.layout.unpack(obs["auv_0"]).items()}
    j = int(np.flatnonzero(f["obs_valid"] > 0.5)[0])
    np.testing.assert_allclose(f["obs_rel"][j], [3.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(f["obs_distance"][j], 2.0, atol=1e-6)
    assert not (f["nb_valid"] > 0.5).any()
    return Scene(env.layout, f)


H = 2.0 - 0.4 - 0.2
N_OUT = np.array([-1.0, 0.0, 0.0])  # the obstacle's outward normal at the vehicle


def test_velocity_filter_stops_at_the_barrier_boundary_along_the_normal(sphere_ahead):
    mu = np.array([2.0, 0.3, -0.1])  # closing at 2 m/s > alpha h = 1.4 m/s
    out = sphere_ahead.velocity(mu)
    assert N_OUT @ out == pytest.approx(-APF_CFG.barrier_rate * H, abs=1e-9), "exactly on the boundary"
    np.testing.assert_allclose(out, [H, 0.3, -0.1], atol=1e-9)  # only the normal component changed
    d = out - mu
    assert np.linalg.norm(d - (d @ N_OUT) * N_OUT) < 1e-12
    assert np.all(mu == [2.0, 0.3, -0.1]), "the input is not modified in place"


@pytest.mark.parametrize(
    "mu", [[-0.5, 0.2, 0.0], [1.0, -0.4, 0.3], [0.0, 2.0, 0.0]], ids=["away", "slow_approach", "sideways"]
)
def test_velocity_filter_leaves_a_safe_velocity_alone(sphere_ahead, mu):
    mu = np.array(mu)
    np.testing.assert_array_equal(sphere_ahead.velocity(mu), mu)


def test_velocity_filter_leaves_motion_towards_a_distant_obstacle_alone(sphere_ahead):
    f = sphere_ahead.f
    # centre 12 m ahead: surface 11 m away, beyond the 2 m influence
    far = {"obs_rel": f["obs_rel"] * 4.0, "obs_distance": f["obs_distance"] + 9.0}
    mu = np.array([3.0, 0.0, 0.0])
    np.testing.assert_array_equal(sphere_ahead.velocity(mu, **far), mu)


def test_velocity_filter_with_barrier_rate_zero_is_off(sphere_ahead):
    mu = np.array([2.0, 0.3, -0.1])
    off = APF(vehicle_radius=0.4, barrier_rate=0.0)
    np.testing.assert_array_equal(sphere_ahead.velocity(mu, off), mu)
    u = np.array([3.0, 0.0, 0.0])
    np.testing.assert_array_equal(sphere_ahead.acceleration(u, off, vel_ned=np.array([1.0, 0.0, 0.0])), u)
    # per row: the filter on in row 0, off in row 1 (one stacked config), the same scene
    both = stack_params([APF_CFG, APF(**{**APF_CFG.__dict__, "barrier_rate": 0.0})])
    F = as_rows(sphere_ahead.layout, sphere_ahead.f, sphere_ahead.f)
    out = safety_filters(np.stack([mu, mu]), F, both)
    np.testing.assert_allclose(out[0], sphere_ahead.velocity(mu), rtol=0, atol=0)
    np.testing.assert_array_equal(out[1], mu)


def test_velocity_filter_counts_the_neighbours_motion(sphere_ahead):
    """A neighbour's last packet (position extrapolated over its age by its velocity) is a moving
    body: the condition is on the relative velocity, n' (mu - v_other) >= -alpha h."""
    f = sphere_ahead.f
    nb_pos, nb_vel, age = np.array([0.0, 2.0, 5.0]), np.array([0.0, 0.5, 0.0]), 0.4
    changes = {"obs_valid": np.zeros_like(f["obs_valid"]), "nb_valid": np.eye(len(f["nb_valid"]))[0]}
    for key, value in (("nb_pos", nb_pos), ("nb_vel", nb_vel), ("nb_age", age)):
        changes[key] = np.zeros_like(f[key])
        changes[key][0] = value
    now = nb_pos + nb_vel * age  # (0, 2.2, 5): 2.2 m east
    n = (f["pos"] - now) / np.linalg.norm(f["pos"] - now)  # (0, -1, 0)
    h = np.linalg.norm(f["pos"] - now) - 2 * 0.4 - 0.2  # 1.2 m
    mu = np.array([0.1, 1.5, 0.0])  # closing at 1.0 m/s relative: allowed
    np.testing.assert_array_equal(sphere_ahead.velocity(mu, **changes), mu)
    mu = np.array([0.1, 2.0, 0.0])  # closing at 1.5 m/s > alpha h
    out = sphere_ahead.velocity(mu, **changes)
    assert n @ (out - nb_vel) == pytest.approx(-APF_CFG.barrier_rate * h, abs=1e-9)
    np.testing.assert_allclose(out, [0.1, 0.5 + h, 0.0], atol=1e-9)


def test_acceleration_filter_enforces_the_second_order_barrier(sphere_ahead):
    """n' u >= -2 alpha h_dot - alpha^2 h, h_dot = n' v (measured velocity): moving towards the
    obstacle at 1 m/s (h_dot = -1, h = 1.4 m), the bound is 2 alpha - alpha^2 h = 0.6 m/s^2 away
    from it: an acceleration of 1 m/s^2 towards it becomes a braking 0.6 m/s^2, the other
    components untouched."""
    a = APF_CFG.barrier_rate
    v = np.array([1.0, 0.2, 0.0])
    h_dot = N_OUT @ v
    bound = -2 * a * h_dot - a * a * H
    assert bound == pytest.approx(0.6)
    u = np.array([1.0, -0.3, 0.2])
    out = sphere_ahead.acceleration(u, vel_ned=v)
    assert N_OUT @ out == pytest.approx(bound, abs=1e-9)
    np.testing.assert_allclose(out, [-0.6, -0.3, 0.2], atol=1e-9)
    # already satisfied: pushing towards it while moving away, or braking enough
    for v, u_ok in (([-0.5, 0.0, 0.0], [1.0, 0.0, 0.0]), ([1.0, 0.0, 0.0], [-0.7, 0.4, 0.0])):
        u_ok = np.array(u_ok)
        np.testing.assert_array_equal(sphere_ahead.acceleration(u_ok, vel_ned=np.array(v)), u_ok)


# ============================================================================ 5. obstacles closed loop
OBSTACLE_METHODS = ("rbfnn", "detm", "backstepping")


def _collision_steps(method, duration, extra=None) -> int:
    sc = load_scenario("obstacles").replace(duration=duration)
    env = FormationEnv(sc)
    traj = rollout(env, build(method, sc, env.layout, {**load_tuned(method), **(extra or {})}), SEED)
    return int(traj.collided.sum())


@pytest.mark.parametrize("method", OBSTACLE_METHODS)
def test_backstepping_family_passes_the_obstacles_without_collision(method):
    """Tuned gains; every obstacle (and inter-vehicle) encounter of the preset lies before 42 s
    (measured closest approaches at 22-39 s; 50 s episodes have 0 collision steps too)."""
    n = _collision_steps(method, 42.0)
    assert n == 0, f"{method}: {n} collision steps"


def test_without_the_barrier_filter_the_formation_collides():
    """The same preset with the filter off (apf.barrier_rate = 0; the potential field alone):
    rbfnn drives agent 3 into an obstacle at ~20-28 s (measured 388 collision steps; detm 515,
    backstepping 507), so the filter is what keeps the test above at zero."""
    n = _collision_steps("rbfnn", 30.0, {"apf.barrier_rate": 0.0})
    assert n > 50, f"{n} collision steps without the filter"


# ============================================================================ 6. safety event
@pytest.fixture(scope="module")
def layout1():
    return FormationEnv(single(SETPOINT, duration=10.0)).layout


def _approach(layout, speed, rel=(2.0, 0.0, 0.0), distance=1.0, valid=True):
    """Two steps of a leader at the reference (no tracking error to speak of), moving north at
    ``speed`` with an obstacle whose centre is ``rel`` away and surface ``distance`` away (not a
    valid one: ``valid=False``)."""
    obs = {
        "obs_valid": np.eye(4)[0] * valid,
        "obs_rel": np.r_[rel, np.zeros(9)],
        "obs_distance": np.r_[distance, np.zeros(3)],
        "obs_radius": np.r_[np.linalg.norm(rel) - distance, np.zeros(3)],
    }
    dt = 0.02
    return [fields(layout, [speed * dt * k, 0, 0, speed, 0, 0], t=k * dt, **obs) for k in range(2)], dt


def _safety(layout, speed, margin=0.2, valid=True):
    """The second step's decision of a rule whose own event never fires (a fixed threshold of 1 km)
    with the safety event (radius 0.4 m, rate 1/s, ``margin``): whether it triggered, and why."""
    seq, dt = _approach(layout, speed, valid=valid)
    rule = StaticETMBatch(1, sigma=0.0, eps=1e3, max_interval=math.inf, safety_rate=1.0, safety_margin=margin)
    rule.reset(np.ones(1, bool))
    first = rule.decide(seq[0], dt, {})
    rule.triggered(seq[0], np.zeros((1, 4)), {}, first.trigger)
    d = rule.decide(seq[1], dt, {})
    return bool(d.trigger[0]), int(d.cause[0]), float(d.margin[0])


def test_the_safety_event_is_the_first_order_barrier_condition(layout1):
    """h = surface distance - radius - margin = 1.0 - 0.4 - 0.2 = 0.4 m, rate 1/s: closing faster
    than 0.4 m/s violates, slower or moving away does not; the decision's margin is |h_dot + rate
    h| (the rule's own threshold is far)."""
    for speed, expect in ((0.5, True), (0.41, True), (0.39, False), (0.0, False), (-0.5, False)):
        fired, cause, margin = _safety(layout1, speed)
        assert fired is expect, speed
        assert cause == (CAUSE_CODES["safety"] if expect else -1), speed
        assert margin == pytest.approx(abs(0.4 - speed), abs=1e-6), speed
    assert _safety(layout1, 0.3, margin=0.4)[0]  # h = 0.2: 0.3 m/s is now too fast
    assert not _safety(layout1, 0.3, margin=0.4, valid=False)[0], "no valid obstacle"


RULES = {
    "static": lambda rate: StaticETMBatch(1, sigma=0.1, eps=0.02, safety_rate=rate),
    "fixed": lambda rate: StaticETMBatch(1, sigma=0.0, eps=0.05, safety_rate=rate),
    "dynamic": lambda rate: DynamicETMBatch(1, safety_rate=rate),
    "prediction": lambda rate: PredictionErrorETMBatch(1, NominalModel(Vehicle()), safety_rate=rate),
}


@pytest.mark.parametrize("rule", RULES)
def test_etm_safety_event_fires_when_closing_on_an_obstacle_too_fast(layout1, rule):
    """Step 0 is the first-step trigger; on step 1 the tracking condition alone is silent (the
    state moved by one step of its own velocity), but the vehicle closes at 0.5 m/s on a barrier
    that allows 0.4 m/s: the rule fires. Moving away, or with safety_rate = 0, it does not."""
    seq, dt = _approach(layout1, 0.5)
    assert list(drive(RULES[rule](1.0), seq, dt)) == [True, True]
    assert list(drive(RULES[rule](0.0), seq, dt)) == [True, False], "the tracking condition is silent"
    away, dt = _approach(layout1, -0.5)
    assert list(drive(RULES[rule](1.0), away, dt)) == [True, False]


def test_registry_rules_carry_the_safety_event():
    sc = load_scenario("obstacles")
    layout = FormationEnv(sc).layout
    for m in ("backstepping", "detm", "rbfnn", "etm_mpc", "etm_mpc_prediction"):
        rule = build(m, sc, layout, load_tuned(m)).policy.rule  # per row: auv_1 is row 1
        assert np.all(rule.safety_rate > 0) and rule.radius[1] == sc.vehicle.radius, m


def test_safety_parameters_must_be_nonnegative():
    for kw in ({"safety_rate": -1.0}, {"safety_margin": -0.1}, {"radius": -0.4}):
        with pytest.raises(ValueError):
            StaticETMBatch(1, **kw)


# ============================================================================ 7. residual filter
NOISE = SensorNoise(
    position=0.02, attitude=0.002, linear_velocity=0.01, angular_velocity=0.002
)  # paper_wc2's


HORIZON = 4.0  # s: the rule's heartbeat


def _prediction_triggers(sc, residual_filter) -> int:
    """Triggers of PD commands held by the prediction-error rule."""
    return int(held_pd_episode(sc, horizon=HORIZON, residual_filter=residual_filter)[0].sum())


def test_residual_filter_keeps_the_prediction_rule_quiet_on_sensor_noise():
    """Nominal plant, sensor noise only (paper_wc2's levels): the raw residual crosses delta = 0.05
    on noise alone (measured 428 triggers in 1000 steps); the filtered one (tau = 0.1 s, and the
    prediction restarted from the filtered state) never: the 5 triggers are the first step and the
    4 s horizon heartbeats (restarting from the raw, noisy measurement doubles them). With a
    current the model does not know, the filtered rule still fires."""
    duration = 20.0
    sc = nominal(single(SETPOINT, duration=duration, action_mode="moment")).replace(noise=NOISE)
    assert sc.noise.active and sc.plant == sc.vehicle
    filtered, raw = _prediction_triggers(sc, 0.1), _prediction_triggers(sc, 0.0)
    assert raw > 200, raw
    heartbeats = math.ceil(duration / HORIZON)
    assert filtered <= heartbeats + 1, (filtered, raw)
    pushed = _prediction_triggers(sc.replace(current=OceanCurrent(velocity=(0.2, 0.1, 0.0))), 0.1)
    assert pushed > filtered + 10, (pushed, filtered)


def test_residual_filter_must_be_nonnegative():
    with pytest.raises(ValueError):
        PredictionErrorETMBatch(1, NominalModel(Vehicle()), residual_filter=-0.1)


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        (
            "residual_filter",
            [0.1, -0.1, 0.1, np.nan],
            "residual_filter must be a finite number >= 0; rows [1, 3]",
        ),
        ("delta", [0.05, 0.05, 0.0, 0.05], "delta must be a finite number > 0; rows [2]"),
        ("heading_weight", [1.0, np.inf, 1.0, 1.0], "heading_weight must be a finite number >= 0; rows [1]"),
        (
            "min_interval",
            [0.0, 0.0, 0.0, 5.0],
            "min_interval must be <= max_interval and <= the horizon; rows [3]",
        ),
        ("noise_velocity", [0.01, -1.0, 0.01, 0.01], "noise_velocity must be a finite standard deviation"),
        ("false_alarm", [1e-3, 1e-3, 1.0, 1e-3], "false_alarm must be in (0, 1); rows [2]"),
        ("delta", [0.05, 0.05, 0.05], "delta must be one value or one per row (4), got shape (3,)"),
    ],
)
def test_the_batched_prediction_rule_names_the_parameter_and_the_rows(key, value, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        PredictionErrorETMBatch(4, NominalModel(Vehicle()), **{key: np.array(value)})


def test_prediction_stays_exact_across_the_heartbeat_on_the_nominal_plant():
    """Nominal plant, no noise, a moving reference: the held-command prediction is the plant, so
    the (filtered) residual stays ~0 between triggers, also after the horizon heartbeats."""
    trig, err = held_pd_episode(nominal(single(LINE, duration=8.2, action_mode="moment")), horizon=HORIZON)
    assert list(np.flatnonzero(trig)) == [0, 200, 400]  # the first step and the 4 s heartbeats only
    assert err[1:200].max() < 1e-5, "before the first heartbeat the prediction is exact"
    assert err[201:].max() < 1e-5, f"after a heartbeat the residual reaches {err[201:].max():.3f}"
