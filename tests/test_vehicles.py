"""Tests for auv_marl.vehicles: the BlueROV2 Heavy preset, derived matrices, validation, mismatch
variants and the flat parameter layout read by the dynamics kernel."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from auv_marl import dynamics as d
from auv_marl.vehicles import PARAM_SIZE, VEHICLE_PRESETS, Vehicle, bluerov2_heavy

# von Benzon et al. 2022, Table A1 (model) and Table 4 (generalised force limits)
TABLE = dict(
    mass=13.5,
    volume=0.0134,
    rho=1000.0,
    gravity=9.82,
    inertia=(0.26, 0.23, 0.37),
    r_g=(0.0, 0.0, 0.0),
    r_b=(0.0, 0.0, -0.01),
    added_mass=(6.36, 7.12, 18.68, 0.189, 0.135, 0.222),
    linear_damping=(13.7, 0.0, 33.0, 0.0, 0.8, 0.0),
    quadratic_damping=(141.0, 217.0, 190.0, 1.19, 0.47, 1.5),
    tau_max=(85.0, 85.0, 120.0, 26.0, 14.0, 22.0),
)

OFFSET = Vehicle(r_g=(0.012, -0.007, 0.02), r_b=(0.004, 0.003, -0.015), inertia=(0.3, 0.25, 0.4))


# --------------------------------------------------------------------------- defaults
@pytest.mark.parametrize("field", list(TABLE))
def test_defaults_are_von_benzon_2022(field):
    v = Vehicle()
    assert getattr(v, field) == TABLE[field]
    assert getattr(bluerov2_heavy(), field) == TABLE[field]


def test_weight_buoyancy_and_trim():
    v = Vehicle()
    assert v.weight == pytest.approx(13.5 * 9.82, rel=1e-15)
    assert v.buoyancy == pytest.approx(1000.0 * 9.82 * 0.0134, rel=1e-15)
    assert v.weight - v.buoyancy == pytest.approx(13.5 * 9.82 - 1000 * 9.82 * 0.0134, abs=1e-12)
    assert v.weight - v.buoyancy == pytest.approx(0.982, abs=1e-12)  # 0.1 kg heavy in fresh water
    # sea water: buoyancy scales with rho, the vehicle becomes light
    sea = bluerov2_heavy(rho=1025.0)
    assert sea.rho == 1025.0 and sea.buoyancy == pytest.approx(1025 * 9.82 * 0.0134)
    assert sea.weight < sea.buoyancy
    assert VEHICLE_PRESETS["bluerov2_heavy"]() == Vehicle()
    assert bluerov2_heavy(mass=14.0).mass == 14.0


def test_mass_matrices():
    v = Vehicle()
    np.testing.assert_array_equal(v.M_RB, np.diag([13.5, 13.5, 13.5, 0.26, 0.23, 0.37]))
    np.testing.assert_array_equal(v.M_A, np.diag(TABLE["added_mass"]))
    np.testing.assert_array_equal(v.M, v.M_RB + v.M_A)
    np.testing.assert_allclose(np.diag(v.M), [19.86, 20.62, 32.18, 0.449, 0.365, 0.592], rtol=1e-14)
    # off-centre CG (Fossen 2021, Eq. 3.44): [[m I, -m S(r_g)], [m S(r_g), I_g - m S(r_g)^2]]
    m, (xg, yg, zg) = OFFSET.mass, OFFSET.r_g
    S = np.array([[0, -zg, yg], [zg, 0, -xg], [-yg, xg, 0]])
    M = OFFSET.M_RB
    np.testing.assert_allclose(M[:3, :3], m * np.eye(3), atol=0)
    np.testing.assert_allclose(M[:3, 3:], -m * S, atol=1e-15)
    np.testing.assert_allclose(M[3:, :3], m * S, atol=1e-15)
    np.testing.assert_allclose(M[3:, 3:], np.diag(OFFSET.inertia) - m * S @ S, atol=1e-15)
    # parallel-axis theorem, written out: I_xx about CO = I_x + m (yg^2 + zg^2), I_xy = -m xg yg
    assert M[3, 3] == pytest.approx(0.3 + m * (yg**2 + zg**2), rel=1e-14)
    assert M[3, 4] == pytest.approx(-m * xg * yg, rel=1e-14)
    for veh in (v, OFFSET):
        np.testing.assert_allclose(veh.M, veh.M.T, rtol=0, atol=1e-15)  # symmetric to round-off
        assert np.linalg.eigvalsh(veh.M).min() > 0
        assert np.linalg.eigvalsh(veh.M_RB).min() > 0


def test_stabiliser_gains():
    v = Vehicle()
    jx, jy = v.M[3, 3], v.M[4, 4]
    kp_r, kd_r, kp_p, kd_p = v.stabiliser_gains
    # closed loop J s^2 + kd s + kp has natural frequency wn and damping zeta
    wn, zeta = v.stabiliser_wn, v.stabiliser_zeta
    assert wn > 0 and 0 < zeta  # on by default (ArduSub Stabilize mode)
    assert math.sqrt(kp_r / jx) == pytest.approx(wn) and kd_r / (2 * math.sqrt(kp_r * jx)) == pytest.approx(
        zeta
    )
    assert math.sqrt(kp_p / jy) == pytest.approx(wn) and kd_p / (2 * math.sqrt(kp_p * jy)) == pytest.approx(
        zeta
    )
    assert Vehicle(stabiliser_wn=0.0).stabiliser_gains == (0.0, 0.0, 0.0, 0.0)
    w = Vehicle(stabiliser_wn=3.0, stabiliser_zeta=0.5)
    assert w.stabiliser_gains == pytest.approx((jx * 9, 2 * 0.5 * 3 * jx, jy * 9, 2 * 0.5 * 3 * jy))


# --------------------------------------------------------------------------- params() layout
@pytest.mark.parametrize(
    "v",
    [Vehicle(), OFFSET, Vehicle(stabiliser_wn=2.0).with_mismatch(0.1, -0.2, 0.3)],
    ids=["default", "offset", "mismatch"],
)
def test_params_layout(v):
    p = v.params()
    assert PARAM_SIZE == d.N_PARAMS == 105 == sum(k for _, k in d.PARAM_LAYOUT)
    assert p.shape == (105,) and p.dtype == np.float64
    np.testing.assert_array_equal(p[d.P_M].reshape(6, 6), v.M)
    Minv = p[d.P_MINV].reshape(6, 6)
    np.testing.assert_allclose(Minv @ v.M, np.eye(6), atol=1e-12)
    np.testing.assert_allclose(v.M @ Minv, np.eye(6), atol=1e-12)
    np.testing.assert_array_equal(p[d.P_DL], v.linear_damping)
    np.testing.assert_array_equal(p[d.P_DQ], v.quadratic_damping)
    assert p[d.P_W] == v.weight and p[d.P_B] == v.buoyancy
    np.testing.assert_array_equal(p[d.P_RG], v.r_g)
    np.testing.assert_array_equal(p[d.P_RB], v.r_b)
    np.testing.assert_array_equal(p[d.P_STAB], v.stabiliser_gains)
    np.testing.assert_array_equal(p[d.P_TMAX], v.tau_max)
    np.testing.assert_array_equal(p[d.P_HEAD], (*v.heading_gains, 0.0))  # off unless a scenario asks
    # the slices tile 0..N_PARAMS exactly once
    covered = np.zeros(d.N_PARAMS, int)
    for s in (d.P_M, d.P_MINV, d.P_DL, d.P_DQ, d.P_RG, d.P_RB, d.P_STAB, d.P_TMAX, d.P_HEAD):
        covered[s] += 1
    covered[d.P_W] += 1
    covered[d.P_B] += 1
    np.testing.assert_array_equal(covered, 1)
    # a fresh array each call
    q = v.params()
    q[0] = -1.0
    assert v.params()[0] == p[0]


# --------------------------------------------------------------------------- with_mismatch
@pytest.mark.parametrize("dm, da, dd", [(0.2, -0.3, 0.5), (-0.5, 1.0, -0.9), (0.0, 0.0, 0.0)])
def test_with_mismatch_scales_and_keeps_trim(dm, da, dd):
    v = OFFSET
    before = v.to_dict()
    t = v.with_mismatch(mass=dm, added_mass=da, damping=dd)
    assert v.to_dict() == before  # original untouched
    assert isinstance(t, Vehicle) and (t is not v)
    assert t.mass == pytest.approx(v.mass * (1 + dm), rel=1e-15)
    assert t.volume == pytest.approx(v.volume * (1 + dm), rel=1e-15)
    np.testing.assert_allclose(t.inertia, np.asarray(v.inertia) * (1 + dm), rtol=1e-15)
    np.testing.assert_allclose(t.added_mass, np.asarray(v.added_mass) * (1 + da), rtol=1e-15)
    np.testing.assert_allclose(t.linear_damping, np.asarray(v.linear_damping) * (1 + dd), rtol=1e-15)
    np.testing.assert_allclose(t.quadratic_damping, np.asarray(v.quadratic_damping) * (1 + dd), rtol=1e-15)
    # trim kept: (W - B) / W unchanged, W - B scales with the mass
    assert (t.weight - t.buoyancy) / t.weight == pytest.approx((v.weight - v.buoyancy) / v.weight, rel=1e-12)
    assert t.weight - t.buoyancy == pytest.approx((v.weight - v.buoyancy) * (1 + dm), rel=1e-12)
    # everything else is the same
    for f in (
        "rho",
        "gravity",
        "r_g",
        "r_b",
        "tau_max",
        "radius",
        "stabiliser_wn",
        "stabiliser_zeta",
        "name",
    ):
        assert getattr(t, f) == getattr(v, f), f
    # the rigid-body inertia (incl. parallel-axis terms) scales with the mass
    np.testing.assert_allclose(t.M_RB, v.M_RB * (1 + dm), rtol=1e-14, atol=1e-16)
    if dm == da == dd == 0.0:
        assert t == v


@pytest.mark.parametrize("field", ["mass", "added_mass", "damping"])
@pytest.mark.parametrize("bad", [-1.0, -1.5, float("nan"), float("inf")])
def test_with_mismatch_rejects_bad_errors(field, bad):
    with pytest.raises(ValueError, match=f"mismatch.{field}"):
        Vehicle().with_mismatch(**{field: bad})


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "field, value",
    [
        ("mass", -1.0),
        ("mass", 0.0),
        ("mass", float("nan")),
        ("mass", float("inf")),
        ("volume", 0.0),
        ("rho", -1000.0),
        ("gravity", 0.0),
        ("radius", -0.4),
        ("inertia", (0.26, 0.23)),
        ("inertia", (0.26, 0.23, 0.37, 0.1)),
        ("inertia", (0.26, -0.23, 0.37)),
        ("inertia", (0.26, float("nan"), 0.37)),
        ("r_g", (0.0, 0.0)),
        ("r_b", (0.0, 0.0, float("inf"))),
        ("added_mass", (1.0,) * 5),
        ("added_mass", (1.0, 1.0, 1.0, 1.0, 1.0, -0.1)),
        ("linear_damping", (1.0,) * 7),
        ("linear_damping", (-1.0,) + (1.0,) * 5),
        ("quadratic_damping", (float("nan"),) * 6),
        ("tau_max", (85.0, 85.0, 120.0, 26.0, 14.0, 0.0)),
        ("tau_max", (85.0,) * 3),
        ("stabiliser_wn", -1.0),
        ("stabiliser_wn", float("nan")),
        ("stabiliser_zeta", -0.1),
    ],
)
def test_bad_values_raise_naming_the_field(field, value):
    with pytest.raises(ValueError, match=rf"vehicle\.{field}"):
        Vehicle(**{field: value})


def test_valid_edge_values_accepted_and_coerced():
    v = Vehicle(
        inertia=[1, 2, 3], r_g=np.array([0.0, 0.0, 0.01]), linear_damping=np.zeros(6), stabiliser_wn=0
    )
    assert v.inertia == (1.0, 2.0, 3.0) and all(isinstance(i, float) for i in v.inertia)
    assert v.r_g == (0.0, 0.0, 0.01)
    assert v.linear_damping == (0.0,) * 6
    hash(v)  # frozen dataclass of tuples: hashable
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.mass = 1.0  # type: ignore[misc]
    assert Vehicle(**Vehicle().to_dict()) == Vehicle()
