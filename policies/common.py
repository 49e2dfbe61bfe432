"""What every scripted controller shares, over M rows (episodes x agents): the nominal model and
its force map, the heading law, the command filter; and :func:`desired_motion`, the desired motion
of one agent's observation for a user's own per-agent controller or rule.

Translation is handled as the paper's Eq. (6): through the nominal inverse dynamics each vehicle's
NED translation is a double integrator p_ddot = u (+ the lumped unknown term, which an estimator may
supply as f_hat). :func:`force_maps` gives the affine map tau_xyz = A u + b that realises a NED
acceleration u at the current state, so a constraint on the body-frame force limits is linear in u.

The row functions take a :class:`~auv_marl.policies.batch.Fields` (or any mapping of named arrays
with a leading row axis) and arrays with a leading row axis.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from auv_marl import dynamics
from auv_marl.vehicles import Vehicle

from .batch import desired_rows

__all__ = [
    "NominalModel",
    "DesiredMotion",
    "desired_motion",
    "extrapolate_packet",
    "rotations",
    "cross_rows",
    "force_maps",
    "body_forces",
    "commands",
    "saturate_rows",
    "tau6_rows",
    "setpoint_inputs",
    "ned_accelerations",
    "HeadingLaws",
    "CommandFilters",
    "filter_discretisation",
]


class NominalModel:
    """The scenario's nominal vehicle as a controller sees it (never the true plant)."""

    def __init__(self, vehicle: Vehicle, heading_setpoint: bool = False):
        self.vehicle = vehicle
        self.heading_setpoint = bool(heading_setpoint)
        """The scenario's heading set-point mode (``action_mode = "heading"``): the vehicle's own
        autopilot holds the commanded heading, so the N channel of a command is the set-point
        psi / pi, not a moment, and the model's predictions run that autopilot."""
        self.params = vehicle.params()
        if self.heading_setpoint:  # the autopilot is part of the vehicle (as the core sets it)
            self.params[dynamics.O_HEAD + 2] = 1.0
        self.m = np.diag(vehicle.M)[:3].copy()
        self.tau_max = np.asarray(vehicle.tau_max, dtype=float)
        self.cmd_scale = self.tau_max[[0, 1, 2, 5]]
        self.dl = np.asarray(vehicle.linear_damping, dtype=float)
        self.dq = np.asarray(vehicle.quadratic_damping, dtype=float)
        self.W_minus_B = vehicle.weight - vehicle.buoyancy
        self.jz = float(vehicle.M[5, 5])
        if any(vehicle.r_g) or np.count_nonzero(vehicle.M - np.diag(np.diag(vehicle.M))):
            raise ValueError(
                "NominalModel: the force map assumes r_g = 0 and a diagonal M (the BlueROV2's); "
                f"got r_g={vehicle.r_g}"
            )


@dataclass
class DesiredMotion:
    """One agent's desired motion now (:func:`desired_motion`)."""

    p: np.ndarray
    """Desired NED position (3,), m."""
    v: np.ndarray
    """Desired NED velocity (3,), m/s."""
    a: np.ndarray
    """Desired NED acceleration (3,), m/s^2."""
    psi: float
    """Desired heading, rad."""
    valid: bool
    """A reference (the leader's own, or a packet from it) exists."""
    r: float = 0.0
    """Desired yaw rate, rad/s (the heading rate of the reference path)."""


class _OneRow:
    """One agent's observation fields (a mapping of arrays, ``layout.unpack`` of one observation)
    as one row of :class:`~auv_marl.policies.batch.Fields`."""

    def __init__(self, f: Mapping[str, np.ndarray]):
        self.f = f

    def __getitem__(self, name: str) -> np.ndarray:
        return np.asarray(self.f[name], dtype=float)[None]


def desired_motion(f: Mapping[str, np.ndarray]) -> DesiredMotion:
    """What the agent should do now, from its own observation fields ``f`` (``layout.unpack`` of
    one observation): the reference (leader) or the leader's last packet extrapolated over its age
    plus the formation offset (follower); hold position without any. The one-agent face of
    :func:`~auv_marl.policies.batch.desired_rows` (the same computation, on one row), for a
    user's own per-agent controller or rule; memoised in ``f`` (a fresh dict every step), since
    controller and trigger rule both ask."""
    cached = f.get("_desired") if isinstance(f, dict) else None
    if cached is not None:
        return cached
    d = desired_rows(_OneRow(f))
    out = DesiredMotion(d.p[0], d.v[0], d.a[0], float(d.psi[0]), bool(d.valid[0]), float(d.r[0]))
    if isinstance(f, dict):
        f["_desired"] = out
    return out


def extrapolate_packet(pos, vel, acc, tau, tau_a: float = 1.0):
    """A leader packet extrapolated ``tau`` seconds ahead (scalar or array), with the packet's
    acceleration decaying as exp(-t / tau_a): constant acceleration over a short horizon, constant
    velocity over a long one, so a 4 s MPC horizon does not fly off along a momentary curvature."""
    if np.ndim(tau) == 0:
        tau = float(tau)
        e = math.exp(-tau / tau_a)
    else:
        tau = np.asarray(tau, dtype=float)[..., None]
        e = np.exp(-tau / tau_a)
    v = vel + acc * tau_a * (1 - e)
    p = pos + vel * tau + acc * tau_a * (tau - tau_a * (1 - e))
    a = acc * e
    return p, v, a


def rotations(euler: np.ndarray) -> np.ndarray:
    """Rzyx for every row of ``euler`` (M, 3) -> (M, 3, 3) (the matrix of
    :func:`auv_marl.dynamics.Rzyx`)."""
    phi, theta, psi = euler[:, 0], euler[:, 1], euler[:, 2]
    cphi, sphi = np.cos(phi), np.sin(phi)
    cth, sth = np.cos(theta), np.sin(theta)
    cpsi, spsi = np.cos(psi), np.sin(psi)
    R = np.empty((euler.shape[0], 3, 3))
    R[:, 0, 0] = cpsi * cth
    R[:, 0, 1] = -spsi * cphi + cpsi * sth * sphi
    R[:, 0, 2] = spsi * sphi + cpsi * cphi * sth
    R[:, 1, 0] = spsi * cth
    R[:, 1, 1] = cpsi * cphi + sphi * sth * spsi
    R[:, 1, 2] = -cpsi * sphi + sth * spsi * cphi
    R[:, 2, 0] = -sth
    R[:, 2, 1] = cth * sphi
    R[:, 2, 2] = cth * cphi
    return R


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for every row (M, 3) (np.cross costs several times more on small arrays)."""
    out = np.empty_like(a, dtype=float)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def force_maps(model: NominalModel, F, f_hat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(A (M, 3, 3), b (M, 3)) with tau_xyz = A u + b giving NED acceleration u under the nominal
    model plus the estimate ``f_hat`` (M, 3) of the unknown term, for every row (translational
    inertia, Coriolis, damping, restoring: the translational rows of Fossen's model with M, D
    diagonal and r_g = 0, as the BlueROV2's). ``F`` needs ``euler`` and ``nu``."""
    euler, nu = F["euler"], F["nu"]
    v, w = nu[:, :3], nu[:, 3:6]
    R = rotations(euler)
    Rt = R.transpose(0, 2, 1)
    m = model.m
    A = m[None, :, None] * Rt
    acc_b = cross_rows(w, v) if f_hat is None else np.einsum("mij,mj->mi", Rt, f_hat) + cross_rows(w, v)
    wb = model.W_minus_B
    theta, phi = euler[:, 1], euler[:, 0]
    cth = np.cos(theta)
    g = np.stack([wb * np.sin(theta), -wb * cth * np.sin(phi), -wb * cth * np.cos(phi)], axis=1)
    b = -m * acc_b + cross_rows(w, m * v) + model.dl[:3] * v + model.dq[:3] * np.abs(v) * v + g
    return A, b


def body_forces(model: NominalModel, F, u: np.ndarray, f_hat: np.ndarray | None = None) -> np.ndarray:
    """The body force (M, 3) realising NED acceleration ``u`` (M, 3) (:func:`force_maps`)."""
    A, b = force_maps(model, F, f_hat)
    return np.einsum("mij,mj->mi", A, u) + b


def commands(model: NominalModel, tau_xyz: np.ndarray, n_yaw: np.ndarray) -> np.ndarray:
    """Normalised (X, Y, Z, N) commands (M, 4), not yet clipped; in set-point mode ``n_yaw`` is
    already the normalised set-point (:meth:`HeadingLaws.command`)."""
    out = np.concatenate([tau_xyz, n_yaw[:, None]], axis=1) / model.cmd_scale
    if model.heading_setpoint:
        out[:, 3] = n_yaw
    return out


class HeadingLaws:
    """The heading law every method shares, with a yaw disturbance observer, for M rows (``wn``,
    ``zeta`` and ``observer_wn`` per row).

    The nominal yaw axis is ``J_z r_dot = N - d_l r - d_q |r| r + J_z delta``, with delta the
    unknown yaw acceleration (external moment, model mismatch, coupling). The moment is
    computed-torque PD on the nominal yaw axis: inertia-scaled PD on the wrapped heading error and
    on the yaw-rate error against the path's heading rate r_d, with yaw-damping compensation
    (closed-loop poles at wn, zeta), minus J_z delta_hat. A nonlinear disturbance observer (Chen
    2000, "A nonlinear disturbance observer for robotic manipulators", IEEE TIE 47(4)):
    ``delta_hat = z + L r, z_dot = -L z - L (L r + (N - d_l r - d_q |r| r) / J_z)``, so that
    delta_hat_dot = L (delta - delta_hat) without differentiating the measured rate. N is the
    moment actually held over the last step (:meth:`commit`), so event-triggered holds are
    accounted for. ``observer_wn = 0`` disables the observer (the PD law alone). Updating twice at
    the same time stamp is a no-op for that row, so a controller and its fallback may share one
    law. In set-point mode the vehicle's autopilot holds the heading: nothing is estimated and the
    command is the normalised set-point."""

    def __init__(self, model: NominalModel, rows: int, wn, zeta=1.0, observer_wn=3.0):
        self.model, self.rows = model, rows
        self.wn = np.broadcast_to(np.asarray(wn, float), (rows,)).copy()
        self.zeta = np.broadcast_to(np.asarray(zeta, float), (rows,)).copy()
        self.L = np.broadcast_to(np.asarray(observer_wn, float), (rows,)).copy()
        if np.any(self.wn <= 0) or np.any(self.zeta <= 0) or np.any(self.L < 0):
            raise ValueError("HeadingLaws: need wn, zeta > 0 and observer_wn >= 0 in every row")
        self.z = np.zeros(rows)
        self.t = np.full(rows, np.nan)
        self.r = np.zeros(rows)
        self.n = np.zeros(rows)
        self.estimate = np.zeros(rows)

    def reset(self, rows: np.ndarray) -> None:
        self.z[rows] = 0.0
        self.t[rows] = np.nan
        self.r[rows] = 0.0
        self.n[rows] = 0.0
        self.estimate[rows] = 0.0

    def observe(self, F, dt: float) -> np.ndarray:
        """Update every row's estimate (M,) with its measured yaw rate now (the moment of the last
        step acted); delta_hat, rad/s^2."""
        if self.model.heading_setpoint:
            return np.zeros(self.rows)
        t, r = F["time"], F["nu"][:, 5]
        new = ~(t == self.t)  # (NaN: never updated)
        fresh = new & np.isnan(self.t)
        step = new & ~fresh & (self.L > 0)
        L, m = self.L, self.model
        if step.any():
            rp, n = self.r, self.n
            known = (n - m.dq[5] * np.abs(rp) * rp - m.dl[5] * rp) / m.jz
            z = self.z + dt * (-L * self.z - L * (L * rp + known))
            self.z = np.where(step, z, self.z)
        self.z = np.where(fresh & (L > 0), -L * r, self.z)
        upd = new & (L > 0)
        self.estimate = np.where(upd, self.z + L * r, self.estimate)
        self.t = np.where(new, t, self.t)
        self.r = np.where(new, r, self.r)
        return self.estimate.copy()

    def command(self, psi, r, psi_d, r_d) -> np.ndarray:
        """Yaw moments N (M,) for the current estimates; in set-point mode the normalised heading
        set-points psi_d / pi (wrapped) that the vehicles' autopilots are to hold (the env latches
        the rate feed-forward from each agent's observed ref_r)."""
        m = self.model
        if m.heading_setpoint:
            return dynamics.wrap_angle(psi_d) / math.pi
        e = dynamics.wrap_angle(psi_d - psi)
        wn, zeta = self.wn, self.zeta
        n = m.jz * (wn * wn * e + 2 * zeta * wn * (r_d - r)) + m.dq[5] * np.abs(r) * r + m.dl[5] * r
        return n - m.jz * self.estimate

    def commit(self, command: np.ndarray) -> None:
        """The normalised commands (M, 4) the actuators hold over the coming step."""
        if self.model.heading_setpoint:
            return
        self.n = np.clip(command[:, 3], -1.0, 1.0) * float(self.model.cmd_scale[3])


class CommandFilters:
    """Second-order command filters (Farrell et al. 2009, "Command filtered backstepping", IEEE
    TAC 54(6)), the paper's Eq. (8) read with t -> omega_n and kappa -> zeta, for M rows of
    3-vectors (``wn`` and ``zeta`` per row): phi1_dot = wn phi2, phi2_dot = -2 zeta wn phi2 - wn
    (phi1 - mu); x_c = phi1, x_c_dot = wn phi2. Integrated exactly for a mu held over the step
    (:func:`filter_discretisation`, once per distinct (wn, zeta, dt))."""

    def __init__(self, rows: int, wn, zeta=1.0):
        self.rows = rows
        self.wn = np.broadcast_to(np.asarray(wn, float), (rows,)).copy()
        self.zeta = np.broadcast_to(np.asarray(zeta, float), (rows,)).copy()
        if np.any(self.wn <= 0) or np.any(self.zeta <= 0):
            raise ValueError("CommandFilters: wn and zeta must be > 0 in every row")
        self.phi1 = np.zeros((rows, 3))
        self.phi2 = np.zeros((rows, 3))
        self._dt: float | None = None

    def reset(self, rows, x0) -> None:
        self.phi1[rows] = x0[rows]
        self.phi2[rows] = 0.0

    def _discrete(self, dt: float) -> None:
        if self._dt == dt:
            return
        self._Ad = np.empty((self.rows, 2, 2))
        self._Bd = np.empty((self.rows, 2))
        for wn, zeta in set(zip(self.wn.tolist(), self.zeta.tolist())):
            Ad, Bd = filter_discretisation(wn, zeta, dt)
            rows = (self.wn == wn) & (self.zeta == zeta)
            self._Ad[rows], self._Bd[rows] = Ad, Bd
        self._dt = dt

    def step(self, mu: np.ndarray, dt: float, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the ``rows`` by dt with their input mu held; returns (x_c, x_c_dot) of every row."""
        self._discrete(float(dt))
        Ad, Bd = self._Ad, self._Bd
        p1 = Ad[:, 0, 0, None] * self.phi1 + Ad[:, 0, 1, None] * self.phi2 + Bd[:, 0, None] * mu
        p2 = Ad[:, 1, 0, None] * self.phi1 + Ad[:, 1, 1, None] * self.phi2 + Bd[:, 1, None] * mu
        r = rows[:, None]
        self.phi1, self.phi2 = np.where(r, p1, self.phi1), np.where(r, p2, self.phi2)
        return self.phi1.copy(), self.wn[:, None] * self.phi2


def filter_discretisation(wn: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact discretisation of the command filter (:class:`CommandFilters`) over a step dt
    with its input mu held: (Ad (2, 2), Bd (2,)), (phi1, phi2)+ = Ad (phi1, phi2) + Bd mu."""
    from scipy.linalg import expm

    A = np.array([[0.0, wn], [-wn, -2 * zeta * wn]])
    Ad = expm(A * dt)
    # input response to a held mu: integral of e^{A s} ds * [0, wn]^T
    M = np.zeros((3, 3))
    M[:2, :2] = A * dt
    M[:2, 2] = np.array([0.0, wn]) * dt
    return Ad, expm(M)[:2, 2]


def saturate_rows(model: NominalModel, raw: np.ndarray) -> np.ndarray:
    """Smooth saturation tanh of raw normalised commands (M, 4) (tau_max tanh(tau / tau_max)); a
    heading set-point is an angle, not a force, and passes as it is."""
    out = np.tanh(raw)
    if model.heading_setpoint:
        out[:, 3] = raw[:, 3]
    return out


def tau6_rows(model: NominalModel, command: np.ndarray) -> np.ndarray:
    """The body commands (X, Y, Z, 0, 0, N) (M, 6) the actuators hold for normalised commands
    (M, 4); K and M come from the vehicle's stabiliser (and N from its autopilot in set-point
    mode)."""
    s = model.cmd_scale
    out = np.zeros((command.shape[0], 6))
    out[:, 0], out[:, 1], out[:, 2] = command[:, 0] * s[0], command[:, 1] * s[1], command[:, 2] * s[2]
    if not model.heading_setpoint:
        out[:, 5] = command[:, 3] * s[3]
    return out


def setpoint_inputs(model: NominalModel, command: np.ndarray, F, since=0.0) -> np.ndarray | None:
    """The autopilot's input (set-point, rate) (M, 2) for held commands latched ``since`` s ago
    with the rate feed-forward the env takes from each agent's observed ``ref_r``; None in the
    moment mode."""
    if not model.heading_setpoint:
        return None
    r_ff = F["ref_r"]
    sp = math.pi * command[:, 3] + r_ff * since
    return np.stack([dynamics.wrap_angle(sp), r_ff], axis=1)


def nominal_intent(model: NominalModel, F, command: np.ndarray, estimate=None) -> np.ndarray:
    """(M, 3) the NED acceleration a controller without a plan intends (the ``commanded`` packet
    option): its nominal model's under the commands (M, 4) its actuators hold, at the measured
    state, plus its ``estimate`` (M, 3) of the unknown acceleration where it keeps one (finite)."""
    acc = ned_accelerations(model, F, tau6_rows(model, command), setpoint_inputs(model, command, F))
    if estimate is not None and np.shape(estimate) == acc.shape:
        acc = acc + np.where(np.isfinite(estimate), estimate, 0.0)
    return acc


def ned_accelerations(model: NominalModel, F, tau6: np.ndarray, hs: np.ndarray | None) -> np.ndarray:
    """The nominal NED acceleration (M, 3) at every row's measured state under the body commands
    ``tau6`` (M, 6), no disturbance; ``hs`` (M, 2) (set-point, rate) for the heading autopilot in
    set-point mode."""
    M = tau6.shape[0]
    x = np.concatenate([F["pos"], F["euler"], F["nu"]], axis=1)
    acc = np.empty((M, 3))
    hs = np.zeros((M, 2)) if hs is None else np.ascontiguousarray(hs, dtype=float)
    params = np.ascontiguousarray(model.params, dtype=float)
    dynamics.nominal_acceleration_batch(x, np.ascontiguousarray(tau6, dtype=float), hs, params, acc)
    return acc
