"""Tests of the formation errors, the reward terms and the evaluation metrics on hand-made data."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from auv_marl import metrics
from auv_marl.dynamics import Rzyx
from auv_marl.reward import REWARD_TERMS, formation_errors, reward_terms
from auv_marl.scenarios import RewardWeights


# ---------------------------------------------------------------------------------------- formation errors
def test_position_errors_by_hand():
    pos = np.array([[10.0, 20.0, 5.0], [8.0, 17.5, 5.0], [6.0, 13.0, 6.0]])
    ref_pos = np.array([9.0, 21.0, 4.5])
    offsets = np.array([[99.0, 99.0, 99.0], [-2.0, -3.0, 0.0], [-3.0, -7.0, 0.5]])  # row 0 ignored
    z1, z2 = formation_errors(pos, np.zeros((3, 3)), np.zeros((3, 3)), ref_pos, np.zeros(3), offsets)
    np.testing.assert_allclose(z1[0], [1.0, -1.0, 0.5])  # p0 - p_ref
    np.testing.assert_allclose(z1[1], [8 - 10 + 2, 17.5 - 20 + 3, 0.0])  # p1 - p0 - o1
    np.testing.assert_allclose(z1[2], [6 - 10 + 3, 13 - 20 + 7, 6 - 5 - 0.5])
    np.testing.assert_array_equal(z2, 0.0)
    assert z1.shape == z2.shape == (3, 3)


def test_velocity_errors_in_body_axes_by_hand():
    # leader heading north, follower 1 yawed +90 deg (facing east), follower 2 yawed 180 deg
    euler = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi / 2], [0.0, 0.0, math.pi]])
    v0 = np.array([0.3, 0.0, 0.0])
    vel = np.array([v0, v0 + [1.0, 0.0, 0.0], v0 + [0.0, 0.5, 0.2]])  # pure north error for follower 1
    ref_vel = np.array([0.2, 0.1, 0.0])
    _, z2 = formation_errors(np.zeros((3, 3)), vel, euler, np.zeros(3), ref_vel, np.zeros((3, 3)))
    np.testing.assert_allclose(z2[0], [0.1, -0.1, 0.0], atol=1e-12)  # heading north: body = NED
    # facing east, a northward velocity error is to the vehicle's left: -y body (y body points south)
    np.testing.assert_allclose(z2[1], [0.0, -1.0, 0.0], atol=1e-12)
    # facing south, body y (starboard) points west: an eastward error is along -y body; down stays down
    np.testing.assert_allclose(z2[2], [0.0, -0.5, 0.2], atol=1e-12)


def test_velocity_errors_with_pitch_by_hand():
    theta = math.radians(30)
    euler = np.array([[0.0, theta, 0.0]])
    vel = np.array([[1.0, 0.0, 0.0]])  # leader velocity error north, reference at rest
    _, z2 = formation_errors(np.zeros((1, 3)), vel, euler, np.zeros(3), np.zeros(3), np.zeros((1, 3)))
    # nose up by theta: north in body axes is (cos theta, 0, sin theta)
    np.testing.assert_allclose(z2[0], [math.cos(theta), 0.0, math.sin(theta)], atol=1e-12)


def test_formation_errors_given_rotations_match():
    rng = np.random.default_rng(0)
    pos, vel = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    euler = rng.uniform(-0.3, 0.3, size=(4, 3)) + [0, 0, 2.0]
    R = np.stack([Rzyx(*e) for e in euler])
    a = formation_errors(pos, vel, euler, np.ones(3), np.ones(3), np.zeros((4, 3)))
    b = formation_errors(pos, vel, None, np.ones(3), np.ones(3), np.zeros((4, 3)), R=R)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-12)
    # norms are preserved by the rotation
    e_v = vel - np.vstack([np.ones(3), np.repeat(vel[:1], 3, axis=0)])
    np.testing.assert_allclose(np.linalg.norm(a[1], axis=-1), np.linalg.norm(e_v, axis=-1), atol=1e-12)


def test_formation_errors_batched_leading_axes():
    rng = np.random.default_rng(1)
    B, N = 6, 5
    pos, vel = rng.normal(size=(B, N, 3)), rng.normal(size=(B, N, 3))
    euler = rng.uniform(-np.pi, np.pi, size=(B, N, 3)) * [0.1, 0.1, 1.0]
    ref_p, ref_v = rng.normal(size=(B, 3)), rng.normal(size=(B, 3))
    offsets = rng.normal(size=(B, N, 3))
    z1, z2 = formation_errors(pos, vel, euler, ref_p, ref_v, offsets)
    assert z1.shape == z2.shape == (B, N, 3)
    for b in range(B):
        y1, y2 = formation_errors(pos[b], vel[b], euler[b], ref_p[b], ref_v[b], offsets[b])
        np.testing.assert_allclose(z1[b], y1, atol=1e-12)
        np.testing.assert_allclose(z2[b], y2, atol=1e-12)
    # two leading axes, offsets shared (broadcast)
    z1b, _ = formation_errors(
        pos.reshape(2, 3, N, 3),
        vel.reshape(2, 3, N, 3),
        euler.reshape(2, 3, N, 3),
        ref_p.reshape(2, 3, 3),
        ref_v.reshape(2, 3, 3),
        offsets[0],
    )
    np.testing.assert_allclose(
        z1b[1, 2], formation_errors(pos[5], vel[5], euler[5], ref_p[5], ref_v[5], offsets[0])[0]
    )


def test_formation_errors_do_not_modify_inputs():
    pos = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    offsets = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    p0, o0 = pos.copy(), offsets.copy()
    formation_errors(pos, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(3), np.zeros(3), offsets)
    assert np.array_equal(pos, p0) and np.array_equal(offsets, o0)


# ---------------------------------------------------------------------------------------- reward terms
W = RewardWeights(
    z1=2.0, z2=0.5, effort=0.1, trigger_price=0.03, collision=7.0, barrier=3.0, safe_distance=2.0
)


def test_reward_terms_by_hand():
    z1 = np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])  # |z1|^2 = 9, 0
    z2 = np.array([[0.0, 0.3, 0.4], [1.0, 0.0, 0.0]])  # |z2|^2 = 0.25, 1
    tau = np.array([[1.0, -1.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]])  # mean square 0.5, 0.25
    trig = np.array([True, False])
    coll = np.array([False, True])
    clear = np.array([1.0, -0.5])  # inside d_safe = 2: ((2-1)/2)^2 = 0.25; ((2+0.5)/2)^2 = 1.5625
    t = reward_terms(z1, z2, tau, trig, coll, clear, W, heading_error=np.array([0.1, -0.2]))
    assert tuple(t) == REWARD_TERMS
    np.testing.assert_allclose(t["r_heading"], [-W.heading * 0.01, -W.heading * 0.04])
    np.testing.assert_allclose(reward_terms(z1, z2, tau, trig, coll, clear, W)["r_heading"], 0.0)
    np.testing.assert_allclose(t["r_z1"], [-18.0, 0.0])
    np.testing.assert_allclose(t["r_z2"], [-0.125, -0.5])
    np.testing.assert_allclose(t["r_effort"], [-0.05, -0.025])
    np.testing.assert_allclose(t["r_trigger"], [-0.03, 0.0])
    np.testing.assert_allclose(t["r_collision"], [0.0, -7.0])
    np.testing.assert_allclose(t["r_barrier"], [-0.75, -4.6875])
    for v in t.values():
        assert v.shape == (2,)


def test_barrier_is_zero_beyond_safe_distance_and_grows_inside():
    clear = np.array([np.inf, 100.0, 2.5, 2.0, 1.5, 1.0, 0.5, 0.0, -0.5])
    n = clear.size
    t = reward_terms(
        np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 4)), np.zeros(n, bool), np.zeros(n, bool), clear, W
    )
    b = -t["r_barrier"]
    np.testing.assert_array_equal(b[:4], 0.0)  # at and beyond d_safe
    assert np.all(np.diff(b[3:]) > 0)  # strictly growing as the clearance shrinks
    assert b[7] == pytest.approx(W.barrier)  # touching: b = 1
    np.testing.assert_allclose(b[4:], W.barrier * ((W.safe_distance - clear[4:]) / W.safe_distance) ** 2)
    for k in ("r_z1", "r_z2", "r_heading", "r_effort", "r_trigger", "r_collision"):
        np.testing.assert_array_equal(t[k], 0.0)


def test_reward_terms_batched():
    rng = np.random.default_rng(3)
    shape = (4, 5)
    z1, z2, tau = (
        rng.normal(size=shape + (3,)),
        rng.normal(size=shape + (3,)),
        rng.uniform(-1, 1, shape + (4,)),
    )
    trig, coll, clear = rng.random(shape) < 0.5, rng.random(shape) < 0.2, rng.uniform(-1, 3, shape)
    t = reward_terms(z1, z2, tau, trig, coll, clear, W)
    for b in range(shape[0]):
        tb = reward_terms(z1[b], z2[b], tau[b], trig[b], coll[b], clear[b], W)
        for k in REWARD_TERMS:
            assert t[k].shape == shape
            np.testing.assert_allclose(t[k][b], tb[k])


# ---------------------------------------------------------------------------------------- metrics
def test_mse_components():
    z = np.zeros((4, 2, 3))
    z[:, 0, 0] = [1.0, -1.0, 2.0, 0.0]  # mean square 1.5
    z[:, 1, 2] = [3.0, 3.0, 3.0, 3.0]  # 9
    m = metrics.mse_components(z)
    assert m.shape == (2, 3)
    np.testing.assert_allclose(m, [[1.5, 0, 0], [0, 0, 9.0]])


def test_table2_row_max_and_mean_over_agents():
    T = 4
    z1 = np.zeros((T, 3, 3))
    z2 = np.zeros((T, 3, 3))
    z1[:, 0, 0], z1[:, 1, 0], z1[:, 2, 0] = 1.0, 2.0, 3.0  # MSE 1, 4, 9
    z1[:, 1, 1] = [0.0, 0.0, 2.0, 2.0]  # MSE 2 for agent 1 only
    z2[:, 2, 2] = 0.5  # 0.25 for agent 2
    row = metrics.table2_row(z1, z2)
    assert set(row) == {"max", "mean"}
    names = ("z1_x", "z1_y", "z1_z", "z2_u", "z2_v", "z2_w")
    assert tuple(row["max"]) == names and tuple(row["mean"]) == names
    assert row["max"]["z1_x"] == pytest.approx(9.0) and row["mean"]["z1_x"] == pytest.approx(14.0 / 3)
    assert row["max"]["z1_y"] == pytest.approx(2.0) and row["mean"]["z1_y"] == pytest.approx(2.0 / 3)
    assert row["max"]["z2_w"] == pytest.approx(0.25) and row["mean"]["z2_w"] == pytest.approx(0.25 / 3)
    assert row["max"]["z1_z"] == 0.0 and row["mean"]["z2_u"] == 0.0
    assert all(type(v) is float for part in row.values() for v in part.values())


def test_trigger_counts():
    trig = np.array([[1, 0, 0], [1, 1, 0], [0, 1, 0], [1, 0, 0]], dtype=bool)
    np.testing.assert_array_equal(metrics.trigger_counts(trig), [3, 2, 0])
    np.testing.assert_array_equal(
        metrics.trigger_counts(trig.astype(int) * 5), [3, 2, 0]
    )  # any non-zero is one


def _z1_from_norms(norms):
    """(T, N) error norms -> (T, N, 3) errors along x."""
    norms = np.asarray(norms, dtype=float)
    z = np.zeros(norms.shape + (3,))
    z[..., 0] = norms
    return z


def test_convergence_time_hand_sequences():
    t = np.array([1.0, 1.5, 2.0, 2.5, 3.0, 3.5])
    e = np.array(
        [
            [0.1, 0.1, 0.1, 0.1, 0.1, 0.1],  # always below -> t[0]
            [0.5, 0.5, 0.5, 0.5, 0.5, 0.5],  # never -> inf
            [0.5, 0.1, 0.5, 0.1, 0.1, 0.1],  # dips, rises, then stays below from t = 2.5
            [0.5, 0.4, 0.1, 0.1, 0.1, 0.3],  # below, then above at the very end -> inf
            [0.5, 0.2, 0.1, 0.1, 0.1, 0.1],  # exactly tol counts as not converged -> 2.0
            [0.1, 0.3, 0.1, 0.1, 0.1, 0.1],  # starts below, leaves once -> 2.0
        ]
    ).T
    ct = metrics.convergence_time(t, _z1_from_norms(e), tol=0.2)
    assert ct.shape == (6,)
    assert ct[0] == 1.0
    assert math.isinf(ct[1]) and ct[1] > 0
    assert ct[2] == 2.5
    assert math.isinf(ct[3])
    assert ct[4] == 2.0
    assert ct[5] == 2.0


def test_convergence_time_uses_the_norm():
    t = np.array([0.0, 1.0, 2.0])
    z = np.zeros((3, 1, 3))
    z[:, 0] = [[0.3, 0.3, 0.3], [0.1, 0.1, 0.1], [0.1, 0.1, 0.0]]  # norms 0.52, 0.17, 0.14
    assert metrics.convergence_time(t, z, tol=0.2)[0] == 1.0
    assert metrics.convergence_time(t, z, tol=0.15)[0] == 2.0


def test_inter_event_times():
    t = np.arange(10) * 0.5
    trig = np.zeros((10, 3), dtype=bool)
    trig[[0, 1, 4, 9], 0] = True  # gaps 0.5, 1.5, 2.5
    trig[[3], 1] = True  # one trigger -> nan
    iet = metrics.inter_event_times(t, trig)
    assert set(iet) == {"min", "mean", "p10", "median", "p90"}
    assert iet["min"][0] == pytest.approx(0.5) and iet["mean"][0] == pytest.approx(1.5)
    # the distribution of the gaps 0.5, 1.5, 2.5 (numpy's linear percentiles)
    assert iet["p10"][0] == pytest.approx(0.7) and iet["median"][0] == pytest.approx(1.5)
    assert iet["p90"][0] == pytest.approx(2.3)
    for k in iet:
        assert np.isnan(iet[k][1]) and np.isnan(iet[k][2]), k


def test_control_energy():
    dt = 0.1
    tau = np.zeros((3, 2, 2))
    tau[:, 0, 0] = [1.0, 2.0, 0.0]  # sum sq 5
    tau[:, 1, :] = [[10.0, 0.0], [0.0, 20.0], [0.0, 0.0]]  # sum sq 500
    np.testing.assert_allclose(metrics.control_energy(tau, dt), [0.5, 50.0])
    np.testing.assert_allclose(
        metrics.control_energy(tau, dt, tau_max=[2.0, 20.0]), [(0.25 + 1.0) * dt, (25.0 + 1.0) * dt]
    )


def test_clearance_stats_and_max_errors():
    clear = np.array([[1.0, 3.0], [0.5, -0.2], [2.0, 1.0]])
    coll = clear < 0
    cs = metrics.clearance_stats(clear, coll)
    np.testing.assert_allclose(cs["min_clearance"], [0.5, -0.2])
    np.testing.assert_array_equal(cs["collision_steps"], [0, 1])
    z1 = np.zeros((2, 2, 3))
    z1[1, 1] = [3.0, 4.0, 0.0]
    z2 = np.zeros((2, 2, 3))
    z2[0, 0] = [0.0, 0.0, -2.0]
    assert metrics.max_errors(z1, z2) == (5.0, 2.0)


SUMMARY_KEYS = {
    "mse_max",
    "mse_mean",
    "mse_z1_per_agent",
    "triggers",
    "trigger_fraction",
    "max_position_error",
    "max_velocity_error",
    "convergence_time",
    "convergence_tol",
    "inter_event_min",
    "inter_event_mean",
    "inter_event_p10",
    "inter_event_median",
    "inter_event_p90",
    "control_energy",
    "min_clearance",
    "collision_steps",
    "final_position_error",
    "transient_end",
    "transient_ise_z1",
    "transient_ise_z2",
    "steady_rms_z1",
    "steady_rms_z2",
    "steady_rms_z1_norm",
    "steady_rms_z2_norm",
    "steady_rms_heading",
    "transient_ise_heading",
    "inter_event_one_sample_share",
}


def _episode(T=50, N=3, seed=0, finite=True):
    rng = np.random.default_rng(seed)
    dt = 0.1
    t = np.arange(1, T + 1) * dt
    decay = np.exp(-t)[:, None, None]
    z1 = rng.normal(size=(T, N, 3)) * decay
    z2 = rng.normal(size=(T, N, 3)) * 0.1
    trig = rng.random((T, N)) < 0.3
    if finite:
        trig[:2] = True  # everyone triggers at least twice
        z1[-5:] = 0.01  # and converges
    tau = rng.uniform(-1, 1, size=(T, N, 6))
    clear = rng.uniform(0.2, 5.0, size=(T, N))
    return t, z1, z2, trig, tau, clear, clear < 0, dt


def test_summary_keys_values_and_json():
    t, z1, z2, trig, tau, clear, coll, dt = _episode(T=150)  # 15 s: a steady state after 10 s
    he = np.zeros(trig.shape)
    s = metrics.summary(
        t, z1, z2, trig, tau, clear, coll, dt, tau_max=np.full(6, 2.0), tol=0.2, heading_error=he
    )
    assert set(s) == SUMMARY_KEYS
    N = z1.shape[1]
    for k in (
        "mse_z1_per_agent",
        "triggers",
        "trigger_fraction",
        "convergence_time",
        "inter_event_min",
        "inter_event_mean",
        "control_energy",
        "min_clearance",
        "collision_steps",
        "final_position_error",
    ):
        assert isinstance(s[k], list) and len(s[k]) == N, k
    assert s["triggers"] == metrics.trigger_counts(trig).tolist()
    np.testing.assert_allclose(s["trigger_fraction"], trig.mean(axis=0))
    np.testing.assert_allclose(s["mse_z1_per_agent"], np.mean(np.sum(z1**2, axis=-1), axis=0))
    np.testing.assert_allclose(s["control_energy"], metrics.control_energy(tau, dt, np.full(6, 2.0)))
    np.testing.assert_allclose(s["final_position_error"], np.linalg.norm(z1[-1], axis=-1))
    np.testing.assert_allclose(s["convergence_time"], metrics.convergence_time(t, z1, 0.2))
    assert s["convergence_tol"] == 0.2
    assert s["mse_max"] == metrics.table2_row(z1, z2)["max"]
    text = json.dumps(s, allow_nan=False)  # finite episode: strict JSON
    assert json.loads(text) == s


def test_summary_with_nan_and_inf_still_serialises():
    t, z1, z2, trig, tau, clear, coll, dt = _episode(finite=False)
    trig[:, 0] = False  # never triggers: nan inter-event times
    z1[:, 1] = 5.0  # never converges: inf
    s = metrics.summary(t, z1, z2, trig, tau, clear, coll, dt)
    assert s["triggers"][0] == 0 and math.isnan(s["inter_event_min"][0])
    assert math.isinf(s["convergence_time"][1])
    back = json.loads(json.dumps(s))  # Python's JSON (NaN / Infinity), as the runner writes it
    assert set(back) == SUMMARY_KEYS
    assert math.isinf(back["convergence_time"][1]) and math.isnan(back["inter_event_mean"][0])


# ------------------------------------------------------------------ transient and steady state apart
def test_transient_ise_and_steady_rms_on_hand_built_errors():
    dt = 0.1
    t = np.arange(0, 201) * dt  # 0 .. 20 s
    z = np.zeros((t.size, 2, 3))
    z[t < 10 - 1e-9, 0, 0] = 2.0  # agent 0: 2 m of x error during the transient only
    z[t >= 10 - 1e-9, 1, 1] = 0.5  # agent 1: 0.5 m of y error in the steady state only
    ise = metrics.transient_ise(t, z, dt)
    np.testing.assert_allclose(ise[0], [4.0 * 10.0, 0, 0])  # 2^2 m^2 x 10 s
    np.testing.assert_allclose(ise[1], 0.0)
    rms = metrics.steady_rms(t, z)
    np.testing.assert_allclose(rms[0], 0.0)
    np.testing.assert_allclose(rms[1], [0, 0.5, 0])
    # a sinusoid's RMS is its amplitude / sqrt(2)
    s = 0.3 * np.sin(2 * np.pi * 0.5 * t)[:, None]
    assert metrics.steady_rms(t, s)[0] == pytest.approx(0.3 / np.sqrt(2), rel=1e-2)
    # an episode that ended before the steady state has none
    assert np.isnan(metrics.steady_rms(t[:50], z[:50])).all()


def test_one_sample_share_and_wrap():
    trig = np.zeros((10, 3), bool)
    trig[[0, 1, 2, 6], 0] = True  # intervals 1, 1, 4: two of three one-sample
    trig[[0, 5], 1] = True
    assert metrics.one_sample_share(trig)[0] == pytest.approx(2 / 3)
    assert metrics.one_sample_share(trig)[1] == 0.0
    assert np.isnan(metrics.one_sample_share(trig)[2])
    np.testing.assert_allclose(
        metrics.wrap([np.pi + 0.1, -np.pi - 0.1, 0.2]), [-np.pi + 0.1, np.pi - 0.1, 0.2]
    )


def test_summary_heading_measures():
    t, z1, z2, trig, tau, clear, coll, dt = _episode(T=300)
    he = np.full((t.size, z1.shape[1]), 0.1)
    he[:, 1] = 2 * np.pi + 0.05  # wrapped before it is measured
    s = metrics.summary(t, z1, z2, trig, tau, clear, coll, dt, heading_error=he)
    np.testing.assert_allclose(s["steady_rms_heading"], [0.1, 0.05, 0.1], atol=1e-12)
    assert np.isnan(metrics.summary(t, z1, z2, trig, tau, clear, coll, dt)["steady_rms_heading"]).all()
