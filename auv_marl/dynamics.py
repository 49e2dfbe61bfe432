"""Fossen 6-DOF rigid-body + hydrodynamics model, as pure functions of arrays.

State of one vehicle: ``x = (eta, nu)`` with ``eta = (x, y, z, phi, theta, psi)`` (NED position, m;
ZYX Euler angles, rad) and ``nu = (u, v, w, p, q, r)`` (body-fixed linear and angular velocity).
Every function here is vectorised over leading axes (agents, and an optional batch axis before
them) and never mutates its inputs.

The model (Fossen 2021, *Handbook of Marine Craft Hydrodynamics and Motion Control*, Eqs. 10.138
and 2.40)::

    eta_dot = J(eta) nu
    M nu_r_dot + C(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau + tau_d,     nu_r = nu - nu_c

with ``M = M_RB + M_A``, ``D(nu_r) = D_lin + diag(D_quad) |nu_r|`` and ``g`` from weight and buoyancy.
Current formulation: Fossen's *relative-velocity* form for an irrotational ocean current that is
constant in NED (Fossen 2021, Sec. 10.3, Property 10.1): ``nu_c = (R^T v_c^n, 0, 0, 0)``, so
``nu_c_dot = -omega x nu_c`` and ``nu_dot = nu_r_dot + nu_c_dot``. The environment holds the
current over each control period, which is what makes this form exact within a period. The
Coriolis-centripetal product ``C(nu_r) nu_r`` is formed with Kirchhoff's expression (Fossen's
``m2c(M, nu)``), whose product equals that of the linear-velocity-independent C_RB the property
requires.

Actuator model: the commanded ``tau = (X, Y, Z, K, M, N)`` is clipped to the vehicle's generalised
force limits; the onboard roll/pitch stabiliser (as ArduSub's Stabilize mode on a real BlueROV2)
adds ``K = -kp phi - kd p`` and ``M = -kp theta - kd q`` to the K, M commands before that clip. It is
evaluated at every Runge-Kutta stage, i.e. it runs continuously at the physics rate.

Two implementations of the same right-hand side live here: :func:`rhs_reference`, a readable numpy
composition of Fossen's ``gnc`` functions (``Smtrx``, ``Rzyx``, ``Tzyx``, ``eulerang``, ``m2c``,
``gvect``), and the compiled kernel behind :func:`rhs` and :func:`rk4_step` (numba, one call for
all vehicles). Tests hold the two equal.
"""

from __future__ import annotations

import numpy as np

from .jit import jitable, kernel

__all__ = [
    "Smtrx",
    "Hmtrx",
    "Rzyx",
    "Tzyx",
    "eulerang",
    "m2c",
    "gvect",
    "rhs",
    "rhs_reference",
    "rk4_step",
    "rk4",
    "ned_velocity",
    "ned_acceleration",
    "kinetic_energy",
    "potential_energy",
    "wrap_angle",
    "rk4_batch",
    "diagnostics_batch",
    "rotation_batch",
    "PARAM_LAYOUT",
    "N_PARAMS",
]

# --------------------------------------------------------------------------- parameter layout
#: The flat parameter vector built by ``Vehicle.params()`` (auv_marl.vehicles), defined here once:
#: (name, size) in order. The offsets ``O_*``, the slices ``P_*`` and ``N_PARAMS`` are derived from
#: it; the compiled kernel reads the offsets (numba freezes module globals at compile time).
PARAM_LAYOUT = (
    ("M", 36),  # M = M_RB + M_A, row-major 6x6
    ("MINV", 36),  # M^-1
    ("DL", 6),  # linear damping magnitudes
    ("DQ", 6),  # quadratic damping magnitudes
    ("W", 1),  # weight (N)
    ("B", 1),  # buoyancy (N)
    ("RG", 3),  # r_g (m)
    ("RB", 3),  # r_b (m)
    ("STAB", 4),  # kp_roll, kd_roll, kp_pitch, kd_pitch
    ("TMAX", 6),  # generalised force limits
    ("HEAD", 3),  # heading autopilot: kp_psi, kd_psi, enabled (1.0) or not (0.0)
)
_starts = dict(zip([n for n, _ in PARAM_LAYOUT], np.cumsum([0] + [k for _, k in PARAM_LAYOUT[:-1]]).tolist()))
O_M, O_MINV, O_DL, O_DQ, O_W, O_B, O_RG, O_RB, O_STAB, O_TMAX, O_HEAD = (
    int(_starts[n]) for n, _ in PARAM_LAYOUT
)
N_PARAMS = int(sum(k for _, k in PARAM_LAYOUT))
P_M = slice(O_M, O_M + 36)
P_MINV = slice(O_MINV, O_MINV + 36)
P_DL = slice(O_DL, O_DL + 6)
P_DQ = slice(O_DQ, O_DQ + 6)
P_W, P_B = O_W, O_B
P_RG = slice(O_RG, O_RG + 3)
P_RB = slice(O_RB, O_RB + 3)
P_STAB = slice(O_STAB, O_STAB + 4)
P_TMAX = slice(O_TMAX, O_TMAX + 6)
P_HEAD = slice(O_HEAD, O_HEAD + 3)


# --------------------------------------------------------------------------- Fossen's gnc, vectorised
def Smtrx(a):
    """Skew-symmetric matrix S(a) with S(a) b = a x b (Fossen 2021, Eq. 2.10). (...,3) -> (...,3,3)."""
    a = np.asarray(a, dtype=float)
    z = np.zeros_like(a[..., 0])
    return np.stack(
        [
            np.stack([z, -a[..., 2], a[..., 1]], -1),
            np.stack([a[..., 2], z, -a[..., 0]], -1),
            np.stack([-a[..., 1], a[..., 0], z], -1),
        ],
        -2,
    )


def Hmtrx(r):
    """System transformation matrix H(r) = [[I, S(r)^T], [0, I]] (Fossen 2021, Eq. 3.29).

    (..., 3) -> (..., 6, 6)."""
    r = np.asarray(r, dtype=float)
    H = np.zeros(r.shape[:-1] + (6, 6))
    H[..., :3, :3] = np.eye(3)
    H[..., 3:, 3:] = np.eye(3)
    H[..., :3, 3:] = np.swapaxes(Smtrx(r), -1, -2)
    return H


def Rzyx(phi, theta, psi):
    """Rotation matrix body -> NED for ZYX Euler angles (Fossen 2021, Eq. 2.18). -> (...,3,3)."""
    phi, theta, psi = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (phi, theta, psi)))
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    return np.stack(
        [
            np.stack([cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth], -1),
            np.stack([spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi], -1),
            np.stack([-sth, cth * sphi, cth * cphi], -1),
        ],
        -2,
    )


def Tzyx(phi, theta):
    """Euler-angle rate transformation, Theta_dot = T omega (Fossen 2021, Eq. 2.41); singular at
    theta = +-90 deg. -> (...,3,3)."""
    phi, theta = np.broadcast_arrays(np.asarray(phi, dtype=float), np.asarray(theta, dtype=float))
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    z, o = np.zeros_like(phi), np.ones_like(phi)
    return np.stack(
        [
            np.stack([o, sphi * sth / cth, cphi * sth / cth], -1),
            np.stack([z, cphi, -sphi], -1),
            np.stack([z, sphi / cth, cphi / cth], -1),
        ],
        -2,
    )


def eulerang(phi, theta, psi):
    """J(eta) = diag(Rzyx, Tzyx), with eta_dot = J nu (Fossen 2021, Eq. 2.40). -> (...,6,6)."""
    R = Rzyx(phi, theta, psi)
    T = Tzyx(phi, theta)
    J = np.zeros(R.shape[:-2] + (6, 6))
    J[..., :3, :3] = R
    J[..., 3:, 3:] = T
    return J


def m2c(M, nu):
    """Coriolis-centripetal matrix C(nu) from a 6x6 inertia matrix M, Kirchhoff's form
    (Fossen 2021, Eq. 3.63 / gnc.m2c). M (...,6,6), nu (...,6) -> (...,6,6)."""
    M = np.asarray(M, dtype=float)
    nu = np.asarray(nu, dtype=float)
    if M.shape[-2:] != (6, 6) or nu.shape[-1] != 6:
        raise ValueError(f"m2c: expected M (...,6,6) and nu (...,6), got {M.shape} and {nu.shape}")
    M = 0.5 * (M + np.swapaxes(M, -1, -2))
    dt_dnu = np.einsum("...ij,...j->...i", M, nu)
    S1 = Smtrx(dt_dnu[..., :3])
    S2 = Smtrx(dt_dnu[..., 3:])
    shape = np.broadcast_shapes(M.shape[:-2], nu.shape[:-1]) + (6, 6)
    C = np.zeros(shape)
    C[..., :3, 3:] = -S1
    C[..., 3:, :3] = -S1
    C[..., 3:, 3:] = -S2
    return C


def gvect(W, B, theta, phi, r_bg, r_bb):
    """Restoring forces g(eta) for weight W and buoyancy B with CG at r_bg and CB at r_bb (body
    axes, relative to CO) (Fossen 2021, Eq. 4.6). -> (...,6)."""
    W, B, theta, phi = (np.asarray(v, dtype=float) for v in (W, B, theta, phi))
    rg = np.asarray(r_bg, dtype=float)
    rb = np.asarray(r_bb, dtype=float)
    sth, cth = np.sin(theta), np.cos(theta)
    sphi, cphi = np.sin(phi), np.cos(phi)
    xg, yg, zg = rg[..., 0], rg[..., 1], rg[..., 2]
    xb, yb, zb = rb[..., 0], rb[..., 1], rb[..., 2]
    return np.stack(
        np.broadcast_arrays(
            (W - B) * sth,
            -(W - B) * cth * sphi,
            -(W - B) * cth * cphi,
            -(yg * W - yb * B) * cth * cphi + (zg * W - zb * B) * cth * sphi,
            (zg * W - zb * B) * sth + (xg * W - xb * B) * cth * cphi,
            -(xg * W - xb * B) * cth * sphi - (yg * W - yb * B) * sth,
        ),
        -1,
    )


@jitable
def wrap_angle(a):
    """Angles wrapped to [-pi, pi): ``(a + pi) % 2pi - pi``, elementwise, in ``a``'s own dtype (an
    array-like is taken as an array; a float32 array stays float32). The one place the wrap is
    written: every law, rule, metric and the compiled kernels (it is :func:`~auv_marl.jit.jitable`)
    call it, so they all wrap alike, bit for bit."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------- readable reference RHS
def _as_params(params):
    p = np.asarray(params, dtype=float)
    if p.shape[-1] != N_PARAMS:
        raise ValueError(
            f"params: expected a trailing axis of {N_PARAMS} (Vehicle.params()), got shape {p.shape}"
        )
    return p


def _actuator(x, tau, p, heading=None):
    """Commanded tau (...,6) + stabiliser on K, M (+ the heading autopilot's N where enabled),
    clipped to the force limits."""
    tau = np.array(np.broadcast_to(tau, x.shape[:-1] + (6,)), dtype=float)
    kp_r, kd_r, kp_p, kd_p = (p[..., P_STAB][..., i] for i in range(4))
    tau[..., 3] += -kp_r * x[..., 3] - kd_r * x[..., 9]
    tau[..., 4] += -kp_p * x[..., 4] - kd_p * x[..., 10]
    if heading is not None:
        kp_h, kd_h, on = (p[..., P_HEAD][..., i] for i in range(3))
        hs = np.broadcast_to(heading, x.shape[:-1] + (2,))
        err = wrap_angle(hs[..., 0] - x[..., 5])
        tau[..., 5] = np.where(on > 0.5, kp_h * err + kd_h * (hs[..., 1] - x[..., 11]), tau[..., 5])
    tmax = p[..., P_TMAX]
    return np.clip(tau, -tmax, tmax)


def rhs_reference(x, tau, params, tau_d=None, v_current=None, heading=None):
    """The model written with Fossen's functions (slow, for reading and for cross-checking the
    kernel). Arguments as :func:`rhs`."""
    x = np.asarray(x, dtype=float)
    p = _as_params(params)
    tau = np.asarray(tau, dtype=float)
    tau_d = np.zeros(6) if tau_d is None else np.asarray(tau_d, dtype=float)
    v_c = np.zeros(3) if v_current is None else np.asarray(v_current, dtype=float)
    lead = np.broadcast_shapes(x.shape[:-1], p.shape[:-1], tau.shape[:-1], tau_d.shape[:-1], v_c.shape[:-1])
    x = np.broadcast_to(x, lead + (12,))
    p = np.broadcast_to(p, lead + (N_PARAMS,))
    tau = np.broadcast_to(tau, lead + (6,))
    tau_d = np.broadcast_to(tau_d, lead + (6,))
    v_c = np.broadcast_to(v_c, lead + (3,))
    phi, theta, psi = x[..., 3], x[..., 4], x[..., 5]
    nu = x[..., 6:]
    R = Rzyx(phi, theta, psi)
    J = eulerang(phi, theta, psi)
    nu_c = np.concatenate([np.einsum("...ji,...j->...i", R, v_c), np.zeros(lead + (3,))], -1)
    nu_r = nu - nu_c
    M = p[..., P_M].reshape(lead + (6, 6))
    Dnu = p[..., P_DL] * nu_r + p[..., P_DQ] * np.abs(nu_r) * nu_r
    g = gvect(p[..., P_W], p[..., P_B], theta, phi, p[..., P_RG], p[..., P_RB])
    Cnu = np.einsum("...ij,...j->...i", m2c(M, nu_r), nu_r)
    force = _actuator(x, tau, p, heading) + tau_d - Cnu - Dnu - g
    nu_r_dot = np.linalg.solve(M, force[..., None])[..., 0]
    omega = nu[..., 3:]
    nu_c_dot = np.concatenate([-np.cross(omega, nu_c[..., :3]), np.zeros(lead + (3,))], -1)
    eta_dot = np.einsum("...ij,...j->...i", J, nu)
    return np.concatenate([eta_dot, nu_r_dot + nu_c_dot], -1)


# --------------------------------------------------------------------------- compiled kernel
@kernel
def _rhs_one(x, tau, hs, taud, vc, p, out):  # pragma: no cover - compiled
    phi, theta, psi = x[3], x[4], x[5]
    u, v, w, pp, q, r = x[6], x[7], x[8], x[9], x[10], x[11]
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    R00 = cpsi * cth
    R01 = -spsi * cphi + cpsi * sth * sphi
    R02 = spsi * sphi + cpsi * cphi * sth
    R10 = spsi * cth
    R11 = cpsi * cphi + sphi * sth * spsi
    R12 = -cpsi * sphi + sth * spsi * cphi
    R20 = -sth
    R21 = cth * sphi
    R22 = cth * cphi
    # current in body axes, nu_c = R^T v_c
    uc = R00 * vc[0] + R10 * vc[1] + R20 * vc[2]
    vcb = R01 * vc[0] + R11 * vc[1] + R21 * vc[2]
    wc = R02 * vc[0] + R12 * vc[1] + R22 * vc[2]
    nr = np.empty(6)
    nr[0] = u - uc
    nr[1] = v - vcb
    nr[2] = w - wc
    nr[3] = pp
    nr[4] = q
    nr[5] = r
    # actuator: command + stabiliser, clipped
    f = np.empty(6)
    for i in range(6):
        f[i] = tau[i]
    f[3] += -p[O_STAB] * phi - p[O_STAB + 1] * pp
    f[4] += -p[O_STAB + 2] * theta - p[O_STAB + 3] * q
    if p[O_HEAD + 2] > 0.5:  # heading autopilot: PD on the wrapped error, rate feed-forward
        err = wrap_angle(hs[0] - psi)
        f[5] = p[O_HEAD] * err + p[O_HEAD + 1] * (hs[1] - r)
    for i in range(6):
        tm = p[O_TMAX + i]
        if f[i] > tm:
            f[i] = tm
        elif f[i] < -tm:
            f[i] = -tm
        f[i] += taud[i]
    # Coriolis-centripetal product (Kirchhoff): a = M11 v + M12 w, b = M21 v + M22 w
    mv = np.zeros(6)
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += p[O_M + i * 6 + j] * nr[j]
        mv[i] = s
    a0, a1, a2, b0, b1, b2 = mv[0], mv[1], mv[2], mv[3], mv[4], mv[5]
    # top: omega x a ; bottom: v x a + omega x b
    f[0] -= q * a2 - r * a1
    f[1] -= r * a0 - pp * a2
    f[2] -= pp * a1 - q * a0
    f[3] -= (nr[1] * a2 - nr[2] * a1) + (q * b2 - r * b1)
    f[4] -= (nr[2] * a0 - nr[0] * a2) + (r * b0 - pp * b2)
    f[5] -= (nr[0] * a1 - nr[1] * a0) + (pp * b1 - q * b0)
    # damping
    for i in range(6):
        f[i] -= p[O_DL + i] * nr[i] + p[O_DQ + i] * abs(nr[i]) * nr[i]
    # restoring forces (gvect)
    W, B = p[O_W], p[O_B]
    xg, yg, zg = p[O_RG], p[O_RG + 1], p[O_RG + 2]
    xb, yb, zb = p[O_RB], p[O_RB + 1], p[O_RB + 2]
    f[0] -= (W - B) * sth
    f[1] -= -(W - B) * cth * sphi
    f[2] -= -(W - B) * cth * cphi
    f[3] -= -(yg * W - yb * B) * cth * cphi + (zg * W - zb * B) * cth * sphi
    f[4] -= (zg * W - zb * B) * sth + (xg * W - xb * B) * cth * cphi
    f[5] -= -(xg * W - xb * B) * cth * sphi - (yg * W - yb * B) * sth
    # nu_r_dot = M^-1 f ; nu_dot = nu_r_dot + nu_c_dot, nu_c_dot = -omega x nu_c
    for i in range(6):
        s = 0.0
        for j in range(6):
            s += p[O_MINV + i * 6 + j] * f[j]
        out[6 + i] = s
    out[6] -= q * wc - r * vcb
    out[7] -= r * uc - pp * wc
    out[8] -= pp * vcb - q * uc
    # kinematics
    out[0] = R00 * u + R01 * v + R02 * w
    out[1] = R10 * u + R11 * v + R12 * w
    out[2] = R20 * u + R21 * v + R22 * w
    out[3] = pp + (sphi * q + cphi * r) * sth / cth
    out[4] = cphi * q - sphi * r
    out[5] = (sphi * q + cphi * r) / cth


@kernel
def _rhs_batch(x, tau, hs, taud, vc, p, out):  # pragma: no cover - compiled
    for k in range(x.shape[0]):
        _rhs_one(x[k], tau[k], hs[k], taud[k], vc[k], p[k], out[k])


@kernel
def rk4_batch(x, tau, hs, taud, vc, p, h, n_sub, out):  # pragma: no cover - compiled
    """RK4 over every row: x (M, 12), the held command tau (M, 6), the heading set-point and rate
    feed-forward hs (M, 2) (read only where the params enable the heading autopilot), the
    disturbance taud (M, 6) and current vc (M, 3) held over the step; ``n_sub`` substeps of
    ``h``; result in out (M, 12)."""
    k1 = np.empty(12)
    k2 = np.empty(12)
    k3 = np.empty(12)
    k4 = np.empty(12)
    y = np.empty(12)
    xs = np.empty(12)
    for k in range(x.shape[0]):
        for i in range(12):
            xs[i] = x[k, i]
        for _ in range(n_sub):
            _rhs_one(xs, tau[k], hs[k], taud[k], vc[k], p[k], k1)
            for i in range(12):
                y[i] = xs[i] + 0.5 * h * k1[i]
            _rhs_one(y, tau[k], hs[k], taud[k], vc[k], p[k], k2)
            for i in range(12):
                y[i] = xs[i] + 0.5 * h * k2[i]
            _rhs_one(y, tau[k], hs[k], taud[k], vc[k], p[k], k3)
            for i in range(12):
                y[i] = xs[i] + h * k3[i]
            _rhs_one(y, tau[k], hs[k], taud[k], vc[k], p[k], k4)
            for i in range(12):
                xs[i] = xs[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(12):
            out[k, i] = xs[i]


def _flat_inputs(x, tau, params, tau_d, v_current, heading=None):
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (12,):
        raise ValueError(f"x: expected a trailing axis of 12 (eta, nu), got shape {x.shape}")
    p = _as_params(params)
    tau = np.asarray(tau, dtype=float)
    if tau.shape[-1:] != (6,):
        raise ValueError(f"tau: expected a trailing axis of 6 (X, Y, Z, K, M, N), got shape {tau.shape}")
    lead = np.broadcast_shapes(x.shape[:-1], tau.shape[:-1], p.shape[:-1])
    parts = [x, tau, p]
    parts.append(np.zeros(6) if tau_d is None else np.asarray(tau_d, dtype=float))
    parts.append(np.zeros(3) if v_current is None else np.asarray(v_current, dtype=float))
    parts.append(np.zeros(2) if heading is None else np.asarray(heading, dtype=float))
    if parts[3].shape[-1:] != (6,) or parts[4].shape[-1:] != (3,) or parts[5].shape[-1:] != (2,):
        raise ValueError("tau_d must end in 6, v_current in 3 and heading in 2 (set-point, rate)")
    lead = np.broadcast_shapes(lead, parts[3].shape[:-1], parts[4].shape[:-1], parts[5].shape[:-1])
    # always fresh, writable, C-contiguous float64 copies: one compiled signature for numba
    flat = [
        np.array(
            np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1]), dtype=np.float64, order="C"
        )
        for a in parts
    ]
    return lead, flat


def rhs(x, tau, params, tau_d=None, v_current=None, heading=None):
    """x_dot = f(x, tau) of the model above, for all vehicles in one compiled call.

    x (...,12); tau (...,6) commanded generalised force (X, Y, Z, K, M, N) before the stabiliser and
    the clip; params (...,N_PARAMS) from ``Vehicle.params()``; tau_d (...,6) external body-frame
    force; v_current (...,3) ocean current velocity in NED; heading (...,2) the heading autopilot's
    set-point (rad) and rate feed-forward (rad/s), used only where the params enable the autopilot
    (it then replaces tau's N). Leading axes broadcast.
    """
    lead, (xf, tf, pf, df, cf, hf) = _flat_inputs(x, tau, params, tau_d, v_current, heading)
    out = np.empty_like(xf)
    _rhs_batch(xf, tf, hf, df, cf, pf, out)
    return out.reshape(lead + (12,))


def rk4_step(x, tau, params, dt, substeps=1, tau_d=None, v_current=None, heading=None):
    """Advance the state by ``dt`` with ``substeps`` classical RK4 steps, the inputs (command,
    disturbance, current) held constant over ``dt``. Arguments as :func:`rhs`."""
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt: must be a positive finite number, got {dt!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps: must be a positive integer, got {substeps!r}")
    lead, (xf, tf, pf, df, cf, hf) = _flat_inputs(x, tau, params, tau_d, v_current, heading)
    out = np.empty_like(xf)
    rk4_batch(xf, tf, hf, df, cf, pf, float(dt) / int(substeps), int(substeps), out)
    return out.reshape(lead + (12,))


def rk4(f, x, u, dt, params):
    """One generic classical RK4 step of ``x_dot = f(x, u, params)`` (python-control's
    ``updfcn`` shape); used to test the integrator's order independently of the kernel."""
    k1 = f(x, u, params)
    k2 = f(x + 0.5 * dt * k1, u, params)
    k3 = f(x + 0.5 * dt * k2, u, params)
    k4 = f(x + dt * k3, u, params)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


# --------------------------------------------------------------------------- derived quantities
def ned_velocity(x):
    """p_dot = R(Theta) v, NED linear velocity. (...,12) -> (...,3)."""
    x = np.asarray(x, dtype=float)
    R = Rzyx(x[..., 3], x[..., 4], x[..., 5])
    return np.einsum("...ij,...j->...i", R, x[..., 6:9])


def ned_acceleration(x, x_dot):
    """p_ddot = R (v_dot + omega x v), NED linear acceleration from a state and its derivative."""
    x = np.asarray(x, dtype=float)
    x_dot = np.asarray(x_dot, dtype=float)
    R = Rzyx(x[..., 3], x[..., 4], x[..., 5])
    acc_b = x_dot[..., 6:9] + np.cross(x[..., 9:12], x[..., 6:9])
    return np.einsum("...ij,...j->...i", R, acc_b)


def kinetic_energy(x, params):
    """T = 1/2 nu^T M nu (rigid body + added mass), J."""
    x = np.asarray(x, dtype=float)
    p = _as_params(params)
    M = p[..., P_M].reshape(p.shape[:-1] + (6, 6))
    nu = x[..., 6:]
    return 0.5 * np.einsum("...i,...ij,...j->...", nu, M, nu)


def potential_energy(x, params):
    """Restoring potential U(eta) = -W z_CG + B z_CB (NED z down), J; g(eta) is its gradient
    mapped to the body axes."""
    x = np.asarray(x, dtype=float)
    p = _as_params(params)
    R = Rzyx(x[..., 3], x[..., 4], x[..., 5])
    zg = x[..., 2] + np.einsum("...j,...j->...", R[..., 2, :], p[..., P_RG])
    zb = x[..., 2] + np.einsum("...j,...j->...", R[..., 2, :], p[..., P_RB])
    return -p[..., P_W] * zg + p[..., P_B] * zb


# --------------------------------------------------------------------------- env fast paths
@kernel
def rotation_batch(x, R):  # pragma: no cover - compiled
    """R[k] = Rzyx(x[k, 3:6]) for every row (the compiled twin of :func:`Rzyx`)."""
    for k in range(x.shape[0]):
        cphi, sphi = np.cos(x[k, 3]), np.sin(x[k, 3])
        cth, sth = np.cos(x[k, 4]), np.sin(x[k, 4])
        cpsi, spsi = np.cos(x[k, 5]), np.sin(x[k, 5])
        R[k, 0, 0] = cpsi * cth
        R[k, 0, 1] = -spsi * cphi + cpsi * sth * sphi
        R[k, 0, 2] = spsi * sphi + cpsi * cphi * sth
        R[k, 1, 0] = spsi * cth
        R[k, 1, 1] = cpsi * cphi + sphi * sth * spsi
        R[k, 1, 2] = -cpsi * sphi + sth * spsi * cphi
        R[k, 2, 0] = -sth
        R[k, 2, 1] = cth * sphi
        R[k, 2, 2] = cth * cphi


@kernel
def nominal_acceleration_batch(x, tau, hs, params, acc):  # pragma: no cover - compiled
    """Per row: the NED acceleration R(v_dot + omega x v) of one model ``params`` (P,) at the
    row's state and command, no disturbance and no current (:func:`diagnostics_batch`'s
    ``acc_true`` with those, in the same arithmetic)."""
    xd = np.empty(12)
    zero6 = np.zeros(6)
    zero3 = np.zeros(3)
    R = np.empty((1, 3, 3))
    for k in range(x.shape[0]):
        _nominal_acceleration_one(x, tau, hs, params, zero6, zero3, xd, R, acc, k)


@kernel
def nominal_acceleration_rows(x, tau, hs, params, acc):  # pragma: no cover - compiled
    """:func:`nominal_acceleration_batch` with a model per row, ``params`` (M, P)."""
    xd = np.empty(12)
    zero6 = np.zeros(6)
    zero3 = np.zeros(3)
    R = np.empty((1, 3, 3))
    for k in range(x.shape[0]):
        _nominal_acceleration_one(x, tau, hs, params[k], zero6, zero3, xd, R, acc, k)


@kernel
def _nominal_acceleration_one(x, tau, hs, p, zero6, zero3, xd, R, acc, k):  # pragma: no cover - compiled
    _rhs_one(x[k], tau[k], hs[k], zero6, zero3, p, xd)
    rotation_batch(x[k : k + 1], R)
    u, v, w, pp, q, r = x[k, 6], x[k, 7], x[k, 8], x[k, 9], x[k, 10], x[k, 11]
    ab0 = xd[6] + q * w - r * v
    ab1 = xd[7] + r * u - pp * w
    ab2 = xd[8] + pp * v - q * u
    for i in range(3):
        acc[k, i] = R[0, i, 0] * ab0 + R[0, i, 1] * ab1 + R[0, i, 2] * ab2


@kernel
def diagnostics_batch(x, tau, hs, taud, vc, p_true, p_nom, acc_true, lumped):  # pragma: no cover - compiled
    """Per row: the true NED acceleration R(v_dot + omega x v) and the lumped unknown term, the
    true minus the nominal model's NED acceleration (no disturbance, no current) at the same state
    and command."""
    xd_t = np.empty(12)
    xd_n = np.empty(12)
    zero6 = np.zeros(6)
    zero3 = np.zeros(3)
    R = np.empty((1, 3, 3))
    for k in range(x.shape[0]):
        _rhs_one(x[k], tau[k], hs[k], taud[k], vc[k], p_true[k], xd_t)
        _rhs_one(x[k], tau[k], hs[k], zero6, zero3, p_nom[k], xd_n)
        rotation_batch(x[k : k + 1], R)
        u, v, w, p, q, r = x[k, 6], x[k, 7], x[k, 8], x[k, 9], x[k, 10], x[k, 11]
        ab0 = xd_t[6] + q * w - r * v
        ab1 = xd_t[7] + r * u - p * w
        ab2 = xd_t[8] + p * v - q * u
        d0, d1, d2 = xd_t[6] - xd_n[6], xd_t[7] - xd_n[7], xd_t[8] - xd_n[8]
        for i in range(3):
            acc_true[k, i] = R[0, i, 0] * ab0 + R[0, i, 1] * ab1 + R[0, i, 2] * ab2
            lumped[k, i] = R[0, i, 0] * d0 + R[0, i, 1] * d1 + R[0, i, 2] * d2
