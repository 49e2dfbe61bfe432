"""Physics-identity tests for auv_marl.dynamics (Fossen 6-DOF model, compiled kernel, RK4).

Conventions: x = (eta, nu), eta = (x, y, z, phi, theta, psi) NED / ZYX Euler, nu = (u, v, w, p, q, r).
Where a closed form exists the test compares against it; everything else is an identity the model
must satisfy (orthogonality, skew-symmetry, energy balance, integrator order, equilibria).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from auv_marl import dynamics as d
from auv_marl.vehicles import Vehicle

RNG_SEED = 20240611


# --------------------------------------------------------------------------- helpers
def _rng(k: int = 0) -> np.random.Generator:
    return np.random.default_rng(RNG_SEED + k)


def _neutral(**kw) -> Vehicle:
    """Exactly neutrally buoyant BlueROV2 Heavy (volume = mass / rho); CB 1 cm above CG by default."""
    mass = kw.pop("mass", 13.5)
    rho = kw.pop("rho", 1000.0)
    return Vehicle(mass=mass, rho=rho, volume=mass / rho, **kw)


def _skew(a):
    a = np.asarray(a, float)
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _euler_from_R(R):
    """ZYX Euler angles (phi, theta, psi) of a body->NED rotation matrix (|theta| < pi/2)."""
    phi = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    theta = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    psi = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([phi, theta, psi], -1)


def _random_states(rng, lead, vel=1.0, ang=0.6):
    x = np.empty(tuple(lead) + (12,))
    x[..., :3] = rng.normal(0.0, 5.0, tuple(lead) + (3,))
    x[..., 3] = rng.uniform(-ang, ang, lead)
    x[..., 4] = rng.uniform(-ang, ang, lead)
    x[..., 5] = rng.uniform(-np.pi, np.pi, lead)
    x[..., 6:9] = rng.normal(0.0, vel, tuple(lead) + (3,))
    x[..., 9:] = rng.normal(0.0, vel, tuple(lead) + (3,))
    return x


def _energy(x, p):
    return d.kinetic_energy(x, p) + d.potential_energy(x, p)


def _simulate(x0, tau, p, dt, n, substeps=1, **kw):
    """Trajectory (n+1, ...) of rk4_step with inputs held constant."""
    xs = [np.asarray(x0, float)]
    for _ in range(n):
        xs.append(d.rk4_step(xs[-1], tau, p, dt, substeps=substeps, **kw))
    return np.stack(xs)


# Off-centre CG exercises every off-diagonal block of M_RB (and therefore of C and M^-1).
OFFSET_CG = _neutral(r_g=(0.012, -0.007, 0.02), r_b=(0.004, 0.003, -0.015), name="offset")


# =========================================================================== gnc functions
def test_rzyx_orthonormal_det1_batched():
    rng = _rng(1)
    phi, theta, psi = (rng.uniform(-np.pi, np.pi, (4, 5)) for _ in range(3))
    R = d.Rzyx(phi, theta, psi)
    assert R.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-13)
    # element (b, n) equals the scalar call
    np.testing.assert_allclose(R[2, 3], d.Rzyx(phi[2, 3], theta[2, 3], psi[2, 3]), atol=0)


def test_rzyx_is_yaw_pitch_roll_composition():
    """R = Rz(psi) Ry(theta) Rx(phi) (Fossen 2021, Eq. 2.18), and R(0, 0, psi) is the planar yaw."""
    rng = _rng(2)
    for phi, theta, psi in rng.uniform(-np.pi, np.pi, (10, 3)):
        c, s = np.cos, np.sin
        Rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
        Ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
        Rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
        np.testing.assert_allclose(d.Rzyx(phi, theta, psi), Rz @ Ry @ Rx, atol=1e-14)
    psi = 0.7
    np.testing.assert_allclose(
        d.Rzyx(0.0, 0.0, psi),
        [[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]],
        atol=1e-15,
    )
    # heading 90 deg: body surge points east in NED
    np.testing.assert_allclose(d.Rzyx(0.0, 0.0, np.pi / 2) @ [1.0, 0, 0], [0, 1.0, 0], atol=1e-15)


def test_tzyx_matches_finite_difference_of_euler_angles():
    """Theta_dot = T(phi, theta) omega for a small body rotation R(t+h) = R(t) expm(h S(omega))."""
    rng = _rng(3)
    h = 1e-6
    for _ in range(20):
        phi, theta = rng.uniform(-1.2, 1.2, 2)
        psi = rng.uniform(-3.0, 3.0)
        omega = rng.normal(0.0, 1.0, 3)
        R = d.Rzyx(phi, theta, psi)
        Ep = _euler_from_R(R @ expm(h * _skew(omega)))
        Em = _euler_from_R(R @ expm(-h * _skew(omega)))
        fd = d.wrap_angle(Ep - Em) / (2 * h)
        np.testing.assert_allclose(d.Tzyx(phi, theta) @ omega, fd, atol=1e-7)


def test_tzyx_closed_forms():
    # level: identity; at phi = 0 the known closed form
    np.testing.assert_allclose(d.Tzyx(0.0, 0.0), np.eye(3), atol=0)
    th = 0.4
    np.testing.assert_allclose(
        d.Tzyx(0.0, th), [[1, 0, np.tan(th)], [0, 1, 0], [0, 0, 1 / np.cos(th)]], atol=1e-15
    )
    # inverse (Fossen 2021, Eq. 2.42): T^-1 = [[1, 0, -s th], [0, c phi, c th s phi], [0, -s phi, c th c phi]]
    rng = _rng(4)
    phi, theta = rng.uniform(-1.3, 1.3, (2, 7))
    Tinv = np.zeros((7, 3, 3))
    Tinv[:, 0, 0] = 1
    Tinv[:, 0, 2] = -np.sin(theta)
    Tinv[:, 1, 1] = np.cos(phi)
    Tinv[:, 1, 2] = np.cos(theta) * np.sin(phi)
    Tinv[:, 2, 1] = -np.sin(phi)
    Tinv[:, 2, 2] = np.cos(theta) * np.cos(phi)
    np.testing.assert_allclose(d.Tzyx(phi, theta) @ Tinv, np.broadcast_to(np.eye(3), (7, 3, 3)), atol=1e-12)


def test_smtrx_is_cross_product_and_skew():
    rng = _rng(5)
    a, b = rng.normal(size=(2, 6, 3))
    S = d.Smtrx(a)
    assert S.shape == (6, 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", S, b), np.cross(a, b), atol=1e-14)
    np.testing.assert_allclose(S, -np.swapaxes(S, -1, -2), atol=0)


def test_hmtrx_inverse_and_parallel_axis():
    rng = _rng(6)
    r = rng.normal(0.0, 0.3, (5, 3))
    H = d.Hmtrx(r)
    assert H.shape == (5, 6, 6)
    np.testing.assert_allclose(H @ d.Hmtrx(-r), np.broadcast_to(np.eye(6), (5, 6, 6)), atol=1e-15)
    np.testing.assert_allclose(np.linalg.inv(H), d.Hmtrx(-r), atol=1e-14)
    # H(r) maps a velocity at CO to a velocity at the point r: v_r = v + omega x r
    nu = rng.normal(size=6)
    np.testing.assert_allclose((H[0] @ nu)[:3], nu[:3] + np.cross(nu[3:], r[0]), atol=1e-14)
    np.testing.assert_allclose((H[0] @ nu)[3:], nu[3:], atol=0)
    # M_RB about CO = H(r_g)^T M_RB^CG H(r_g)  (Fossen 2021, Eq. 3.44)
    v = OFFSET_CG
    M_cg = np.diag([v.mass] * 3 + list(v.inertia))
    Hg = d.Hmtrx(v.r_g)
    np.testing.assert_allclose(v.M_RB, Hg.T @ M_cg @ Hg, atol=1e-14)


def test_eulerang_block_structure():
    rng = _rng(7)
    phi, theta, psi = rng.uniform(-1.0, 1.0, (3, 2, 4))
    J = d.eulerang(phi, theta, psi)
    assert J.shape == (2, 4, 6, 6)
    np.testing.assert_array_equal(J[..., :3, :3], d.Rzyx(phi, theta, psi))
    np.testing.assert_array_equal(J[..., 3:, 3:], d.Tzyx(phi, theta))
    np.testing.assert_array_equal(J[..., :3, 3:], 0.0)
    np.testing.assert_array_equal(J[..., 3:, :3], 0.0)


@pytest.mark.parametrize("vehicle", [Vehicle(), OFFSET_CG], ids=["default", "offset_cg"])
def test_m2c_skew_symmetric_and_workless(vehicle):
    rng = _rng(8)
    nu = rng.normal(size=(9, 6))
    for M in (vehicle.M, vehicle.M_RB, vehicle.M_A):
        C = d.m2c(M, nu)
        assert C.shape == (9, 6, 6)
        np.testing.assert_allclose(C, -np.swapaxes(C, -1, -2), atol=1e-14)
        np.testing.assert_allclose(np.einsum("ni,nij,nj->n", nu, C, nu), 0.0, atol=1e-12)
    # C(0) = 0 and C is linear in nu
    np.testing.assert_array_equal(d.m2c(vehicle.M, np.zeros(6)), 0.0)
    np.testing.assert_allclose(d.m2c(vehicle.M, 2.5 * nu), 2.5 * d.m2c(vehicle.M, nu), atol=1e-13)


def test_m2c_product_equals_linear_velocity_independent_CRB():
    """The Kirchhoff product C(nu) nu for M_RB equals that of Fossen's Eq. 3.57 parametrisation
    C_RB = [[m S(w), -m S(w) S(r_g)], [m S(r_g) S(w), -S(I_b w)]] (the form Property 10.1 needs)."""
    v = OFFSET_CG
    m, rg = v.mass, np.asarray(v.r_g)
    Ib = v.M_RB[3:, 3:]
    rng = _rng(9)
    for nu in rng.normal(size=(10, 6)):
        w = nu[3:]
        C = np.zeros((6, 6))
        C[:3, :3] = m * _skew(w)
        C[:3, 3:] = -m * _skew(w) @ _skew(rg)
        C[3:, :3] = m * _skew(rg) @ _skew(w)
        C[3:, 3:] = -_skew(Ib @ w)
        np.testing.assert_allclose(d.m2c(v.M_RB, nu) @ nu, C @ nu, atol=1e-13)
    # diagonal added mass: Fossen 2021 Eq. 6.43 (C_A(nu) nu) for M_A = diag(a)
    a = np.asarray(v.added_mass)
    for nu in rng.normal(size=(5, 6)):
        Mv = a * nu
        expect = np.concatenate(
            [np.cross(nu[3:], Mv[:3]), np.cross(nu[:3], Mv[:3]) + np.cross(nu[3:], Mv[3:])]
        )
        np.testing.assert_allclose(d.m2c(v.M_A, nu) @ nu, expect, atol=1e-13)


def test_m2c_bad_shapes():
    with pytest.raises(ValueError, match="m2c"):
        d.m2c(np.eye(5), np.zeros(6))
    with pytest.raises(ValueError, match="m2c"):
        d.m2c(np.eye(6), np.zeros(5))


@pytest.mark.parametrize("vehicle", [Vehicle(), OFFSET_CG, Vehicle().with_mismatch(0.2, -0.3, 0.5)])
def test_mass_matrix_symmetric_positive_definite(vehicle):
    M = vehicle.M
    np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-15)
    assert np.linalg.eigvalsh(M).min() > 0


def test_gvect_zero_for_level_neutral_vehicle():
    W = B = 132.57
    rb = rg = np.array([0.01, -0.02, 0.03])
    np.testing.assert_array_equal(d.gvect(W, B, 0.0, 0.0, rg, rb), np.zeros(6))
    # with CG == CB and W == B it vanishes at any attitude
    rng = _rng(10)
    th, ph = rng.uniform(-1.5, 1.5, (2, 8))
    np.testing.assert_allclose(d.gvect(W, B, th, ph, rg, rb), 0.0, atol=1e-13)


def test_gvect_small_known_cases():
    v = Vehicle()
    W, B = v.weight, v.buoyancy
    rg, rb = np.asarray(v.r_g), np.asarray(v.r_b)
    # heavy vehicle, level: g = (0, 0, -(W - B), 0, 0, 0); the net force tau - g pushes it down (+z NED)
    np.testing.assert_allclose(d.gvect(W, B, 0.0, 0.0, rg, rb), [0, 0, -(W - B), 0, 0, 0], atol=1e-15)
    # pitched by theta: surge and heave components of the net weight
    th = 0.3
    g = d.gvect(W, B, th, 0.0, rg, rb)
    np.testing.assert_allclose(g[:3], [(W - B) * np.sin(th), 0.0, -(W - B) * np.cos(th)], atol=1e-14)
    # CB 1 cm above CG: a righting moment BG * B * sin(angle) opposing the roll / pitch
    ph = 0.2
    g = d.gvect(W, B, 0.0, ph, rg, rb)
    assert g[3] == pytest.approx(0.01 * B * np.sin(ph), rel=1e-12)
    g = d.gvect(W, B, th, 0.0, rg, rb)
    assert g[4] == pytest.approx(0.01 * B * np.sin(th), rel=1e-12)


def test_gvect_matches_force_definition():
    """g = -[f_g + f_b; r_g x f_g + r_b x f_b] with f_g = R^T (0, 0, W), f_b = -R^T (0, 0, B)
    (Fossen 2021, Eqs. 4.3-4.5), for random attitudes and CG/CB positions; independent of psi."""
    rng = _rng(11)
    for _ in range(20):
        W, B = rng.uniform(50, 200, 2)
        rg, rb = rng.normal(0, 0.1, (2, 3))
        phi, theta, psi = rng.uniform(-1.4, 1.4, 3)
        R = d.Rzyx(phi, theta, psi)
        fg = R.T @ [0, 0, W]
        fb = -R.T @ [0, 0, B]
        expect = -np.concatenate([fg + fb, np.cross(rg, fg) + np.cross(rb, fb)])
        np.testing.assert_allclose(d.gvect(W, B, theta, phi, rg, rb), expect, atol=1e-12)


def test_gvect_is_gradient_of_potential_energy():
    """g(eta) = J(eta)^T dU/deta, i.e. nu^T g = dU/dt (the restoring force is conservative)."""
    v = dataclasses.replace(OFFSET_CG, volume=0.0131)  # heavy, off-centre CG and CB
    p = v.params()
    rng = _rng(12)
    h = 1e-6
    for x in _random_states(rng, (6,)):
        grad = np.empty(6)
        for i in range(6):
            xp, xm = x.copy(), x.copy()
            xp[i] += h
            xm[i] -= h
            grad[i] = (d.potential_energy(xp, p) - d.potential_energy(xm, p)) / (2 * h)
        J = d.eulerang(*x[3:6])
        g = d.gvect(v.weight, v.buoyancy, x[4], x[3], v.r_g, v.r_b)
        np.testing.assert_allclose(J.T @ grad, g, atol=1e-6)


def test_wrap_angle_is_one_arithmetic_in_python_and_in_kernels():
    """The kernels call the same :func:`~auv_marl.dynamics.wrap_angle` (numba's register_jitable),
    and every other spelling of the wrap is it: bit for bit, in float64 and in float32."""
    import numba

    from auv_marl import metrics
    from auv_marl.policies import batch

    @numba.njit
    def compiled(a, out):
        for i in range(a.size):
            out[i] = d.wrap_angle(a[i])

    rng = _rng(5)
    a = np.r_[rng.normal(scale=20.0, size=2000), [-np.pi, np.pi, 0.0, -0.0, 3 * np.pi, -7 * np.pi, 1e6]]
    want = (a + np.pi) % (2 * np.pi) - np.pi  # the arithmetic the goldens were recorded with
    out = np.empty_like(a)
    compiled(a, out)
    for got in (d.wrap_angle(a), out, metrics.wrap(a), batch.wrap(a), np.array([d.wrap_angle(x) for x in a])):
        np.testing.assert_array_equal(got, want)
    a32 = a.astype(np.float32)
    assert d.wrap_angle(a32).dtype == np.float32
    np.testing.assert_array_equal(d.wrap_angle(a32), (a32 + np.pi) % (2 * np.pi) - np.pi)
    assert metrics.wrap(a32).dtype == np.float64  # the metrics' float64 face


def test_wrap_angle_and_rotation_batch():
    a = np.array([-10.0, -np.pi, -1.0, 0.0, 3.0, np.pi, 7.5, 100.0])
    w = d.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    np.testing.assert_allclose(d.wrap_angle([-0.5, 0.5]), [-0.5, 0.5], atol=1e-15)
    # compiled rotation twin
    x = _random_states(_rng(13), (7,), ang=np.pi)
    R = np.empty((7, 3, 3))
    d.rotation_batch(x, R)
    np.testing.assert_allclose(R, d.Rzyx(x[:, 3], x[:, 4], x[:, 5]), atol=1e-15)


# =========================================================================== kernel vs reference
def _random_inputs(rng, lead, p):
    x = _random_states(rng, lead)
    tau = rng.normal(0.0, 60.0, tuple(lead) + (6,))  # large enough that the clip is active sometimes
    tau_d = rng.normal(0.0, 20.0, tuple(lead) + (6,))
    v_c = rng.normal(0.0, 0.7, tuple(lead) + (3,))
    return x, tau, np.broadcast_to(p, tuple(lead) + (d.N_PARAMS,)), tau_d, v_c


@pytest.mark.parametrize("lead", [(), (7,), (3, 5)], ids=["single", "agents", "batch_agents"])
@pytest.mark.parametrize("vehicle", [Vehicle(), OFFSET_CG], ids=["default", "offset_cg"])
def test_kernel_matches_reference(lead, vehicle):
    rng = _rng(20)
    x, tau, p, tau_d, v_c = _random_inputs(rng, lead, vehicle.params())
    ref = d.rhs_reference(x, tau, p, tau_d, v_c)
    out = d.rhs(x, tau, p, tau_d, v_c)
    assert out.shape == tuple(lead) + (12,)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max()))
    # without disturbance / current (the None defaults)
    np.testing.assert_allclose(
        d.rhs(x, tau, p), d.rhs_reference(x, tau, p), rtol=0, atol=1e-10 * max(1.0, np.abs(ref).max())
    )


def test_kernel_reference_clip_is_exercised():
    """The random inputs above must actually saturate some channels, else the clip goes untested."""
    rng = _rng(20)
    x, tau, p, _, _ = _random_inputs(rng, (3, 5), Vehicle().params())
    stab = tau.copy()
    kp_r, kd_r, kp_p, kd_p = Vehicle().stabiliser_gains
    stab[..., 3] += -kp_r * x[..., 3] - kd_r * x[..., 9]
    stab[..., 4] += -kp_p * x[..., 4] - kd_p * x[..., 10]
    sat = np.abs(stab) > np.asarray(Vehicle().tau_max)
    assert sat.any(axis=(0, 1)).all() and (~sat).any(axis=(0, 1)).all()


def test_kernel_heterogeneous_per_agent_params():
    vehicles = [Vehicle(), OFFSET_CG, Vehicle(stabiliser_wn=0.0).with_mismatch(0.3, -0.2, 0.4)]
    P = np.stack([v.params() for v in vehicles])  # (3, 102)
    rng = _rng(21)
    x, tau, _, tau_d, v_c = _random_inputs(rng, (4, 3), P[0])
    out = d.rhs(x, tau, P, tau_d, v_c)  # params broadcast over the batch axis
    assert out.shape == (4, 3, 12)
    ref = d.rhs_reference(x, tau, P, tau_d, v_c)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    # each agent column equals the single-vehicle call with that vehicle's params
    for n, v in enumerate(vehicles):
        np.testing.assert_allclose(
            out[:, n], d.rhs(x[:, n], tau[:, n], v.params(), tau_d[:, n], v_c[:, n]), rtol=0, atol=0
        )
    # and the vehicles really differ
    assert not np.allclose(out[:, 0], out[:, 1])
    # rk4_step with heterogeneous params equals per-agent steps
    step = d.rk4_step(x, tau, P, 0.05, substeps=2, tau_d=tau_d, v_current=v_c)
    for n, v in enumerate(vehicles):
        np.testing.assert_array_equal(
            step[:, n], d.rk4_step(x[:, n], tau[:, n], v.params(), 0.05, 2, tau_d[:, n], v_c[:, n])
        )


def test_rk4_step_equals_generic_rk4_on_reference():
    """The compiled integrator is classical RK4 of the reference RHS, substeps of dt/substeps."""
    rng = _rng(22)
    P = np.stack([Vehicle().params(), OFFSET_CG.params()])
    x, tau, _, tau_d, v_c = _random_inputs(rng, (2,), P[0])

    def f(x_, u_, p_):
        return d.rhs_reference(x_, u_, p_, tau_d, v_c)

    dt, n = 0.1, 3
    y = x.copy()
    for _ in range(n):
        y = d.rk4(f, y, tau, dt / n, P)
    out = d.rk4_step(x, tau, P, dt, substeps=n, tau_d=tau_d, v_current=v_c)
    np.testing.assert_allclose(out, y, rtol=0, atol=1e-11)
    assert not np.allclose(out, x)


def test_rhs_and_rk4_step_do_not_mutate_inputs():
    rng = _rng(23)
    P = np.stack([Vehicle().params(), OFFSET_CG.params()])
    x, tau, _, tau_d, v_c = _random_inputs(rng, (2,), P[0])
    args = [x, tau, P, tau_d, v_c]
    copies = [a.copy() for a in args]
    d.rhs(*args)
    d.rhs_reference(*args)
    d.rk4_step(x, tau, P, 0.1, 4, tau_d, v_c)
    for a, c in zip(args, copies):
        np.testing.assert_array_equal(a, c)
    # read-only inputs are accepted (nothing is written to them)
    for a in args:
        a.setflags(write=False)
    out = d.rk4_step(x, tau, P, 0.1, 4, tau_d, v_c)
    np.testing.assert_array_equal(out, d.rk4_step(*copies[:3], 0.1, 4, *copies[3:]))
    assert out.flags.writeable and not np.shares_memory(out, x)
    r = d.rhs(*args)
    assert not np.shares_memory(r, x)


def test_output_shapes_follow_broadcast_leading_axes():
    p = Vehicle().params()
    x = _random_states(_rng(24), (2, 3))
    assert d.rhs(x, np.zeros(6), p).shape == (2, 3, 12)
    assert d.rhs(x[0, 0], np.zeros((4, 6)), p).shape == (4, 12)
    assert d.rhs(x[0, 0], np.zeros(6), np.stack([p, p, p])).shape == (3, 12)
    assert d.rhs(x, np.zeros(6), p, v_current=np.zeros((5, 1, 1, 3))).shape == (5, 2, 3, 12)
    assert d.rk4_step(x, np.zeros((2, 1, 6)), p, 0.1).shape == (2, 3, 12)
    assert d.rk4_step(x[0, 0], np.zeros(6), p, 0.1).shape == (12,)
    # broadcast rows equal the explicit ones
    np.testing.assert_array_equal(d.rhs(x[0, 0], np.zeros((4, 6)), p)[2], d.rhs(x[0, 0], np.zeros(6), p))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(x=np.zeros(11)), "x"),
        (dict(x=np.zeros((3, 13))), "x"),
        (dict(tau=np.zeros(5)), "tau"),
        (dict(params=np.zeros(101)), "params"),
        (dict(tau_d=np.zeros(5)), "tau_d"),
        (dict(v_current=np.zeros(2)), "v_current"),
        (dict(x=np.zeros((3, 12)), tau=np.zeros((4, 6))), "shape"),  # leading axes that do not broadcast
    ],
)
def test_bad_shapes_raise(kwargs, match):
    a = dict(x=np.zeros(12), tau=np.zeros(6), params=Vehicle().params(), tau_d=None, v_current=None)
    a.update(kwargs)
    with pytest.raises(ValueError, match=match):
        d.rhs(a["x"], a["tau"], a["params"], a["tau_d"], a["v_current"])
    with pytest.raises(ValueError, match=match):
        d.rk4_step(a["x"], a["tau"], a["params"], 0.1, 1, a["tau_d"], a["v_current"])


@pytest.mark.parametrize(
    "dt, substeps", [(0.0, 1), (-0.1, 1), (np.nan, 1), (np.inf, 1), (0.1, 0), (0.1, 1.5)]
)
def test_rk4_step_bad_dt_substeps(dt, substeps):
    with pytest.raises(ValueError, match="dt" if substeps == 1 else "substeps"):
        d.rk4_step(np.zeros(12), np.zeros(6), Vehicle().params(), dt, substeps)


def test_reference_bad_params_shape():
    with pytest.raises(ValueError, match="params"):
        d.rhs_reference(np.zeros(12), np.zeros(6), np.zeros(100))


# =========================================================================== actuator model (analytic)
def test_actuator_stabiliser_then_clip_then_disturbance():
    v = _neutral(r_b=(0.0, 0.0, 0.0))  # W = B, CG = CB: no restoring force at any attitude
    p = v.params()
    M = v.M
    kp_r, kd_r, kp_p, kd_p = v.stabiliser_gains
    # small roll: the stabiliser moment is -kp phi (unclipped)
    x = np.zeros(12)
    x[3] = 0.1
    np.testing.assert_allclose(d.rhs(x, np.zeros(6), p)[9], -kp_r * 0.1 / M[3, 3], rtol=1e-12)
    # large roll: command + stabiliser saturates at -tau_max[K]
    x[3] = 2.0
    assert kp_r * 2.0 > v.tau_max[3]
    np.testing.assert_allclose(d.rhs(x, np.zeros(6), p)[9], -v.tau_max[3] / M[3, 3], rtol=1e-12)
    # a commanded +K that cancels the stabiliser is added *before* the clip
    np.testing.assert_allclose(d.rhs(x, [0, 0, 0, kp_r * 2.0, 0, 0], p)[9], 0.0, atol=1e-12)
    # pitch rate: derivative term -kd q
    x = np.zeros(12)
    x[10] = 0.5
    xd = d.rhs(x, np.zeros(6), p)
    Mq = v.linear_damping[4] * 0.5 + v.quadratic_damping[4] * 0.25
    np.testing.assert_allclose(xd[10], (-kd_p * 0.5 - Mq) / M[4, 4], rtol=1e-12)
    # commanded surge beyond the limit is clipped; the disturbance is not
    x = np.zeros(12)
    np.testing.assert_allclose(d.rhs(x, [500.0, 0, 0, 0, 0, 0], p)[6], v.tau_max[0] / M[0, 0], rtol=1e-12)
    np.testing.assert_allclose(d.rhs(x, [-500.0, 0, 0, 0, 0, 0], p)[6], -v.tau_max[0] / M[0, 0], rtol=1e-12)
    np.testing.assert_allclose(
        d.rhs(x, np.zeros(6), p, tau_d=[500.0, 0, 0, 0, 0, 0])[6], 500.0 / M[0, 0], rtol=1e-12
    )
    np.testing.assert_allclose(
        d.rhs(x, [500.0, 0, 0, 0, 0, 0], p, tau_d=[-100.0, 0, 0, 0, 0, 0])[6],
        (v.tau_max[0] - 100.0) / M[0, 0],
        rtol=1e-12,
    )
    # stabiliser off: no moment from attitude
    x[3], x[4] = 0.3, -0.2
    np.testing.assert_allclose(
        d.rhs(x, np.zeros(6), _neutral(r_b=(0, 0, 0), stabiliser_wn=0.0).params()), 0.0, atol=1e-15
    )


def test_heavy_vehicle_sinks_to_terminal_heave_speed():
    """Default vehicle is (W - B) = 0.982 N heavy: initial heave acceleration (W - B) / M33, terminal
    speed where 33 w + 190 w^2 = W - B; it sinks straight down (+z NED), level."""
    v = Vehicle()
    p = v.params()
    x0 = np.zeros(12)
    assert d.rhs(x0, np.zeros(6), p)[8] == pytest.approx((v.weight - v.buoyancy) / v.M[2, 2], rel=1e-12)
    a, b, c = v.quadratic_damping[2], v.linear_damping[2], v.weight - v.buoyancy
    w_term = (-b + math.sqrt(b * b + 4 * a * c)) / (2 * a)
    x = x0
    for _ in range(20):
        x = d.rk4_step(x, np.zeros(6), p, 1.0, substeps=10)
    assert x[8] == pytest.approx(w_term, abs=1e-9)
    assert x[2] > 0.0
    np.testing.assert_allclose(x[[0, 1, 3, 4, 5, 6, 7, 9, 10, 11]], 0.0, atol=1e-14)


# =========================================================================== physics along trajectories
@pytest.mark.parametrize("r_b", [(0.0, 0.0, -0.01), (0.0, 0.0, 0.0)], ids=["cb_above", "cb_equal"])
def test_neutral_vehicle_at_rest_stays_at_rest(r_b):
    v = _neutral(r_b=r_b)
    x0 = np.zeros((2, 12))
    x0[:, :3] = [[3.0, -2.0, 7.0], [0.0, 0.0, 0.0]]
    x0[:, 5] = [1.1, -2.5]
    x = x0
    for _ in range(200):
        x = d.rk4_step(x, np.zeros(6), v.params(), 0.1, substeps=2)
    np.testing.assert_allclose(x, x0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.rhs(x0, np.zeros(6), v.params()), 0.0, atol=1e-15)


@pytest.mark.parametrize(
    "vehicle",
    [
        Vehicle(stabiliser_wn=0.0),
        _neutral(stabiliser_wn=0.0),
        dataclasses.replace(OFFSET_CG, stabiliser_wn=0.0),
        dataclasses.replace(OFFSET_CG, stabiliser_wn=0.0, volume=0.0131),
    ],
    ids=["default_heavy", "neutral", "offset_cg", "offset_cg_heavy"],
)
def test_energy_never_increases_without_inputs(vehicle):
    """dE/dt = -nu^T D(nu) nu <= 0 for E = T + U when tau = 0, no current, stabiliser off."""
    p = vehicle.params()
    rng = _rng(30)
    x0 = _random_states(rng, (6,), vel=0.6, ang=0.8)
    x0[:, :3] = 0.0
    traj = _simulate(x0, np.zeros(6), p, 0.02, 500)
    E = _energy(traj, p)  # (n+1, 6)
    scale = np.abs(E[0]) + d.kinetic_energy(x0, p)
    dE = np.diff(E, axis=0)
    assert np.all(dE <= 1e-9 * scale), dE.max(axis=0) / scale
    assert np.all(E[-1] < E[0] - 0.5 * d.kinetic_energy(x0, p))
    # and the instantaneous balance: dE/dt = -nu^T D nu, with T, U evaluated from rhs
    x = traj[::50].reshape(-1, 12)
    xd = d.rhs(x, np.zeros(6), p)
    M = vehicle.M
    nu = x[:, 6:]
    dT = np.einsum("ni,ij,nj->n", nu, M, xd[:, 6:])
    h = 1e-6
    dU = (d.potential_energy(x + h * xd, p) - d.potential_energy(x - h * xd, p)) / (2 * h)
    Dnu = np.asarray(vehicle.linear_damping) * nu + np.asarray(vehicle.quadratic_damping) * np.abs(nu) * nu
    np.testing.assert_allclose(dT + dU, -np.einsum("ni,ni->n", nu, Dnu), atol=1e-6)


def _smooth_vehicle(wn):
    """Linear damping only (no |nu| kink; the zero sway / roll / yaw coefficients of Table A1 made
    positive so the motion stays bounded) and an off-centre CG: a smooth right-hand side."""
    return Vehicle(
        r_g=(0.01, -0.005, 0.02),
        linear_damping=(13.7, 20.0, 33.0, 1.0, 0.8, 1.0),
        quadratic_damping=(0.0,) * 6,
        stabiliser_wn=wn,
    )


@pytest.mark.parametrize("wn", [0.0, 3.0], ids=["stab_off", "stab_on"])
def test_rk4_kernel_global_error_is_fourth_order(wn):
    v = _smooth_vehicle(wn)
    p = v.params()
    rng = _rng(31)
    x0 = _random_states(rng, (3,), vel=0.5, ang=0.5)
    tau = rng.uniform(-1.0, 1.0, (3, 6)) * [10.0, 10.0, 10.0, 0.3, 0.3, 0.3]  # far inside tau_max
    v_c = rng.normal(0.0, 0.3, (3, 3))
    T = 2.0
    ref = d.rk4_step(x0, tau, p, T, substeps=4096, v_current=v_c)
    errs = [np.abs(d.rk4_step(x0, tau, p, T, substeps=n, v_current=v_c) - ref).max() for n in (32, 64, 128)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert errs[-1] > 1e-11, errs  # well above round-off, so the ratios mean something
    assert np.all((orders > 3.5) & (orders < 4.5)), (errs, orders)
    # the clip is inactive along the reference trajectory
    traj = _simulate(x0, tau, p, T / 128, 128, v_current=v_c)
    kp_r, kd_r, kp_p, kd_p = v.stabiliser_gains
    K = tau[:, 3] - kp_r * traj[..., 3] - kd_r * traj[..., 9]
    Mm = tau[:, 4] - kp_p * traj[..., 4] - kd_p * traj[..., 10]
    assert np.abs(K).max() < v.tau_max[3] and np.abs(Mm).max() < v.tau_max[4]


def test_generic_rk4_order_on_linear_ode():
    """x_dot = A x + B u with u constant has x(T) = expm of the augmented matrix; RK4 error ~ dt^4,
    and one step matches the 4th-order Taylor polynomial of expm(A dt) exactly."""
    rng = _rng(32)
    A = rng.normal(size=(4, 4)) - 1.5 * np.eye(4)
    Bm = rng.normal(size=(4, 2))
    u = np.array([0.7, -1.2])
    x0 = rng.normal(size=4)

    def f(x, u_, prm):
        A_, B_ = prm
        return A_ @ x + B_ @ u_

    aug = np.zeros((6, 6))
    aug[:4, :4], aug[:4, 4:] = A, Bm
    T = 2.0
    exact = (expm(aug * T) @ np.concatenate([x0, u]))[:4]
    errs = []
    for n in (20, 40, 80):
        x = x0.copy()
        for _ in range(n):
            x = d.rk4(f, x, u, T / n, (A, Bm))
        errs.append(np.abs(x - exact).max())
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.5) & (orders < 4.5)), (errs, orders)
    # one step with u = 0 is sum_{k<=4} (A h)^k / k! applied to x0
    h = 0.3
    Ah = A * h
    taylor = np.eye(4) + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    np.testing.assert_allclose(d.rk4(f, x0, np.zeros(2), h, (A, Bm)), taylor @ x0, atol=1e-13)


@pytest.mark.parametrize(
    "X, X_eff", [(10.0, 10.0), (40.0, 40.0), (85.0, 85.0), (200.0, 85.0), (-30.0, -30.0)]
)
def test_constant_surge_force_reaches_damping_balance(X, X_eff):
    """13.7 u + 141 u|u| = X at steady state (thrust above tau_max is clipped to 85 N)."""
    v = _neutral()
    p = v.params()
    a, b = v.quadratic_damping[0], v.linear_damping[0]
    u_star = math.copysign((-b + math.sqrt(b * b + 4 * a * abs(X_eff))) / (2 * a), X_eff)
    x = np.zeros(12)
    tau = np.array([X, 0, 0, 0, 0, 0])
    for _ in range(30):
        x = d.rk4_step(x, tau, p, 1.0, substeps=20)
    assert x[6] == pytest.approx(u_star, abs=1e-8)
    assert b * x[6] + a * abs(x[6]) * x[6] == pytest.approx(X_eff, rel=1e-6)
    np.testing.assert_allclose(x[[1, 2, 3, 4, 5, 7, 8, 9, 10, 11]], 0.0, atol=1e-12)
    # heading 0: the vehicle moves along NED north at u*
    np.testing.assert_allclose(d.ned_velocity(x), [u_star, 0, 0], atol=1e-8)


@pytest.mark.parametrize(
    "stab_wn, r_b, attitude",
    [
        (8.0, (0.0, 0.0, -0.01), (0.0, 0.0, 0.9)),  # level, stabiliser on
        (0.0, (0.0, 0.0, 0.0), (0.25, -0.15, -2.2)),  # tilted, CG = CB, stabiliser off
    ],
    ids=["level", "tilted"],
)
def test_zero_relative_velocity_drifts_with_current(stab_wn, r_b, attitude):
    v = _neutral(r_b=r_b, stabiliser_wn=stab_wn)
    p = v.params()
    v_c = np.array([0.4, -0.3, 0.1])
    x0 = np.zeros(12)
    x0[3:6] = attitude
    R = d.Rzyx(*attitude)
    x0[6:9] = R.T @ v_c
    np.testing.assert_allclose(d.rhs(x0, np.zeros(6), p, v_current=v_c)[6:], 0.0, atol=1e-14)
    T, n = 20.0, 100
    traj = _simulate(x0, np.zeros(6), p, T / n, n, v_current=v_c)
    np.testing.assert_allclose(d.ned_velocity(traj), np.broadcast_to(v_c, (n + 1, 3)), atol=1e-12)
    np.testing.assert_allclose(traj[-1, :3], T * v_c, atol=1e-10)
    np.testing.assert_allclose(traj[-1, 3:], x0[3:], atol=1e-12)


def test_spinning_vehicle_in_current_still_drifts_with_current():
    """A vehicle yawing with zero relative linear velocity keeps nu_r = (0, 0, 0, 0, 0, r): the
    body-frame velocity must rotate (nu_c_dot = -omega x nu_c) so that the NED velocity stays v_c."""
    v = _neutral(r_b=(0.0, 0.0, 0.0), stabiliser_wn=0.0)
    p = v.params()
    v_c = np.array([0.5, 0.2, -0.05])
    x0 = np.zeros(12)
    x0[5] = 0.3
    x0[6:9] = d.Rzyx(0.0, 0.0, 0.3).T @ v_c
    x0[11] = 1.2
    traj = _simulate(x0, np.zeros(6), p, 0.05, 200, substeps=2, v_current=v_c)
    assert abs(d.wrap_angle(traj[-1, 5] - traj[0, 5])) > 0.5  # it really turned
    np.testing.assert_allclose(d.ned_velocity(traj), np.broadcast_to(v_c, traj.shape[:1] + (3,)), atol=1e-9)
    # yaw rate decays by the yaw damping only: (Iz + N_rdot) r_dot = -N_r|r| |r| r
    Izz = v.M[5, 5]
    k = v.quadratic_damping[5] / Izz
    t = 0.05 * np.arange(201)
    np.testing.assert_allclose(traj[:, 11], 1.2 / (1 + k * 1.2 * t), rtol=1e-6)


def test_stabiliser_levels_the_vehicle():
    on = _neutral()  # default stabiliser_wn / stabiliser_zeta
    off = _neutral(stabiliser_wn=0.0)
    wn, zeta = on.stabiliser_wn, on.stabiliser_zeta
    assert wn > 0
    x0 = np.zeros(12)
    x0[3], x0[4] = 0.3, -0.2
    n, dt = 100, 0.05  # 5 s
    tr_on = _simulate(x0, np.zeros(6), on.params(), dt, n, substeps=4)
    tr_off = _simulate(x0, np.zeros(6), off.params(), dt, n, substeps=4)
    assert abs(tr_on[-1, 3]) < 1e-3 and abs(tr_on[-1, 4]) < 1e-3
    # and at least as fast as half the closed-loop decay rate zeta * wn
    bound = 0.3 * np.exp(-0.5 * zeta * wn * 5.0) + 1e-12
    assert np.abs(tr_on[-1, 3:5]).max() < bound and np.abs(tr_on[-1, 9:11]).max() < wn * bound
    # well damped (zeta = 0.9 gives ~0.2 % overshoot): roll never swings far past level
    assert tr_on[:, 3].min() > -0.03 and tr_on[:, 4].max() < 0.02
    # without it, only the 1 cm BG righting moment acts: roll keeps oscillating (period ~3 s) with a
    # slowly decaying amplitude (roll has quadratic damping only)
    assert abs(tr_off[-1, 3]) > 1e-2
    assert np.abs(tr_off[-40:, 3]).max() > 0.05
    assert tr_off[:, 3].min() < -0.1  # it swings through level rather than settling
    # stabiliser gains place the linearised roll/pitch inertia's poles at wn, zeta
    kp_r, kd_r, kp_p, kd_p = on.stabiliser_gains
    M = on.M
    assert kp_r == pytest.approx(M[3, 3] * wn**2) and kd_r == pytest.approx(2 * zeta * wn * M[3, 3])
    assert kp_p == pytest.approx(M[4, 4] * wn**2) and kd_p == pytest.approx(2 * zeta * wn * M[4, 4])
    assert off.stabiliser_gains == (0.0, 0.0, 0.0, 0.0)


def test_galilean_invariance_in_uniform_current():
    """Hydrodynamics see only nu_r and restoring forces only the attitude, so in a uniform constant
    current v_c a trajectory is the still-water one carried along: eta_c(t) = eta(t) + (v_c t, 0),
    nu_c(t) = nu(t) + (R(t)^T v_c, 0), started from nu_c(0) = nu(0) + (R(0)^T v_c, 0)."""
    vehicles = [Vehicle(), OFFSET_CG]
    P = np.stack([v.params() for v in vehicles])
    rng = _rng(33)
    x0 = _random_states(rng, (2,), vel=0.5, ang=0.4)
    tau = rng.uniform(-1.0, 1.0, (2, 6)) * [30.0, 30.0, 30.0, 2.0, 2.0, 2.0]
    tau_d = rng.normal(0.0, 3.0, (2, 6))
    v_c = np.array([[0.6, -0.4, 0.15], [-0.3, 0.5, -0.1]])
    xc0 = x0.copy()
    xc0[:, 6:9] += np.einsum("nji,nj->ni", d.Rzyx(x0[:, 3], x0[:, 4], x0[:, 5]), v_c)
    T, n = 6.0, 30  # RK4 h = 1/320 s: the two discretisations agree to ~1e-9
    still = _simulate(x0, tau, P, T / n, n, substeps=64, tau_d=tau_d)
    moving = _simulate(xc0, tau, P, T / n, n, substeps=64, tau_d=tau_d, v_current=v_c)
    t = (T / n) * np.arange(n + 1)[:, None, None]
    np.testing.assert_allclose(moving[..., :3], still[..., :3] + t * v_c, atol=5e-9)
    np.testing.assert_allclose(moving[..., 3:6], still[..., 3:6], atol=5e-9)
    R = d.Rzyx(still[..., 3], still[..., 4], still[..., 5])
    np.testing.assert_allclose(
        moving[..., 6:9], still[..., 6:9] + np.einsum("...ji,...j->...i", R, v_c), atol=5e-9
    )
    np.testing.assert_allclose(moving[..., 9:], still[..., 9:], atol=5e-9)
    assert np.abs(still[-1, :, 9:]).max() > 1e-2  # the motion is genuinely 6-DOF


def test_yaw_and_translation_invariance_without_current():
    """With no current, rotating the initial heading by a and the initial position about the NED
    z-axis by a (and translating it) rotates and translates the whole trajectory; nu is unchanged."""
    v = OFFSET_CG
    p = v.params()
    rng = _rng(34)
    x0 = _random_states(rng, (3,), vel=0.5, ang=0.4)
    tau = rng.uniform(-1.0, 1.0, (3, 6)) * [30.0, 30.0, 30.0, 2.0, 2.0, 2.0]
    a, shift = 1.3, np.array([4.0, -7.0, 2.0])
    Rz = d.Rzyx(0.0, 0.0, a)
    xr0 = x0.copy()
    xr0[:, :3] = x0[:, :3] @ Rz.T + shift
    xr0[:, 5] += a
    ref = _simulate(x0, tau, p, 0.1, 40, substeps=2)
    rot = _simulate(xr0, tau, p, 0.1, 40, substeps=2)
    np.testing.assert_allclose(rot[..., :3], ref[..., :3] @ Rz.T + shift, atol=1e-9)
    np.testing.assert_allclose(rot[..., 3:5], ref[..., 3:5], atol=1e-10)
    np.testing.assert_allclose(d.wrap_angle(rot[..., 5] - ref[..., 5] - a), 0.0, atol=1e-10)
    np.testing.assert_allclose(rot[..., 6:], ref[..., 6:], atol=1e-10)


# =========================================================================== derived quantities
def test_kinetic_energy_ned_velocity_and_acceleration():
    v = OFFSET_CG
    p = v.params()
    rng = _rng(40)
    x = _random_states(rng, (5,))
    np.testing.assert_allclose(
        d.kinetic_energy(x, p), 0.5 * np.einsum("ni,ij,nj->n", x[:, 6:], v.M, x[:, 6:]), rtol=1e-14
    )
    # ned_velocity is the position derivative of the kinematics
    xd = d.rhs(x, np.zeros(6), p)
    np.testing.assert_allclose(d.ned_velocity(x), xd[:, :3], atol=1e-14)
    # ned_acceleration = d/dt ned_velocity along the flow: central difference of one RK4 step
    # forward and one RK4 step of the time-reversed flow backward
    h = 1e-5
    tau = rng.normal(0, 10, (5, 6))
    xd = d.rhs(x, tau, p)
    xb = d.rk4(lambda y, u_, p_: -d.rhs(y, u_, p_), x, tau, h, p)
    fd = (d.ned_velocity(d.rk4_step(x, tau, p, h)) - d.ned_velocity(xb)) / (2 * h)
    np.testing.assert_allclose(d.ned_acceleration(x, xd), fd, atol=1e-7)


def test_diagnostics_batch_true_acceleration_and_lumped_term():
    true = Vehicle().with_mismatch(0.2, 0.3, -0.25)
    nom = Vehicle()
    rng = _rng(41)
    n = 6
    x, tau, _, tau_d, v_c = _random_inputs(rng, (n,), nom.params())
    pt = np.ascontiguousarray(np.broadcast_to(true.params(), (n, d.N_PARAMS)))
    pn = np.ascontiguousarray(np.broadcast_to(nom.params(), (n, d.N_PARAMS)))
    acc, lumped = np.empty((n, 3)), np.empty((n, 3))
    d.diagnostics_batch(x, tau, np.zeros((x.shape[0], 2)), tau_d, v_c, pt, pn, acc, lumped)
    xd_t = d.rhs(x, tau, pt, tau_d, v_c)
    xd_n = d.rhs(x, tau, pn)
    np.testing.assert_allclose(acc, d.ned_acceleration(x, xd_t), atol=1e-10)
    np.testing.assert_allclose(lumped, d.ned_acceleration(x, xd_t) - d.ned_acceleration(x, xd_n), atol=1e-10)
