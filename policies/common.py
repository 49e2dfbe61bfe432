"""What every scripted controller shares: the nominal model's force map, the desired motion an
agent can form from its own observation, the heading law, and the command filter.

Translation is handled as the paper's Eq. (6): through the nominal inverse dynamics each vehicle's
NED translation is a double integrator p_ddot = u (+ the lumped unknown term, which an estimator may
supply as f_hat). :meth:`NominalModel.force_map` gives the affine map tau_xyz = A u + b that
realises a NED acceleration u at the current state, so a constraint on the body-frame force limits
is linear in u.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from auv_marl import dynamics
from auv_marl.vehicles import Vehicle

__all__ = [
    "NominalModel",
    "DesiredMotion",
    "desired_motion",
    "leader_preview",
    "extrapolate_packet",
    "heading_command",
    "HeadingLaw",
    "CommandFilter",
    "sig",
]


def rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """Rzyx for scalars (the same matrix as :func:`auv_marl.dynamics.Rzyx`, without its
    broadcasting overhead)."""
    cphi, sphi = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cpsi, spsi = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth],
            [spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi],
            [-sth, cth * sphi, cth * cphi],
        ]
    )


def _cross(a, b) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~10x more on tiny arrays)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def sig(z, p):
    """``sig^p(z) = |z|^p sign(z)``, elementwise (the paper's z^p in Eq. 14)."""
    z = np.asarray(z, dtype=float)
    return np.abs(z) ** p * np.sign(z)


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
        self._x = np.zeros((1, 12))
        self._tau = np.zeros((1, 6))
        self._z6, self._z3, self._z2 = np.zeros((1, 6)), np.zeros((1, 3)), np.zeros((1, 2))
        self._out = np.zeros((1, 12))
        self._p = self.params[None, :].copy()
        self.W_minus_B = vehicle.weight - vehicle.buoyancy
        self.jz = float(vehicle.M[5, 5])
        if any(vehicle.r_g) or np.count_nonzero(vehicle.M - np.diag(np.diag(vehicle.M))):
            raise ValueError(
                "NominalModel.force_map assumes r_g = 0 and a diagonal M (the BlueROV2's); "
                f"got r_g={vehicle.r_g}"
            )

    @staticmethod
    def state(f: Mapping[str, np.ndarray]) -> np.ndarray:
        """The 12-state (eta, nu) from an agent's observation fields."""
        return np.concatenate([f["pos"], f["euler"], f["nu"]]).astype(float)

    def force_map(self, f: Mapping[str, np.ndarray], f_hat=None) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) with tau_xyz = A u + b giving NED acceleration u under the nominal model plus the
        estimate f_hat of the unknown term (translational inertia, Coriolis, damping, restoring:
        the translational rows of Fossen's model with M, D diagonal and r_g = 0, as the BlueROV2's)."""
        phi, theta, psi = (float(a) for a in f["euler"])
        nu = f["nu"]
        v = np.array(nu[:3], dtype=float)
        w = np.array(nu[3:6], dtype=float)
        R = rotation(phi, theta, psi)
        A = self.m[:, None] * R.T
        m = self.m
        acc_b = _cross(w, v) if f_hat is None else R.T @ np.asarray(f_hat, dtype=float) + _cross(w, v)
        wb = self.W_minus_B
        cth = math.cos(theta)
        g = np.array([wb * math.sin(theta), -wb * cth * math.sin(phi), -wb * cth * math.cos(phi)])
        b = -m * acc_b + _cross(w, m * v) + self.dl[:3] * v + self.dq[:3] * np.abs(v) * v + g
        return A, b

    def body_force(self, f, u, f_hat=None) -> np.ndarray:
        A, b = self.force_map(f, f_hat)
        return A @ np.asarray(u, dtype=float) + b

    def _hs(self, hs) -> np.ndarray:
        return self._z2 if hs is None else np.asarray(hs, dtype=float).reshape(1, 2)

    def ned_acceleration(self, x12: np.ndarray, tau6: np.ndarray, hs=None) -> np.ndarray:
        """Nominal NED acceleration at state x12 under the body command tau6 (no disturbance);
        ``hs`` (set-point, rate) for the heading autopilot in set-point mode."""
        self._x[0] = x12
        self._tau[0] = tau6
        acc, lumped = np.empty((1, 3)), np.empty((1, 3))
        dynamics.diagnostics_batch(
            self._x, self._tau, self._hs(hs), self._z6, self._z3, self._p, self._p, acc, lumped
        )
        return acc[0]

    def propagate(self, x12: np.ndarray, tau6: np.ndarray, dt: float, tau_d6=None, hs=None) -> np.ndarray:
        """One nominal RK4 step of the 12-state under a held body command (and a body-frame force
        tau_d6 standing for an estimated disturbance; ``hs`` (set-point, rate) for the heading
        autopilot in set-point mode)."""
        self._x[0] = x12
        self._tau[0] = tau6
        td = self._z6 if tau_d6 is None else np.asarray(tau_d6, dtype=float)[None, :]
        dynamics.rk4_batch(self._x, self._tau, self._hs(hs), td, self._z3, self._p, float(dt), 1, self._out)
        return self._out[0].copy()

    def tau6(self, command) -> np.ndarray:
        """The body command (X, Y, Z, 0, 0, N) the actuator holds for a normalised command (4,);
        K and M come from the vehicle's stabiliser (and N from its autopilot in set-point mode)."""
        s = self.cmd_scale
        n = 0.0 if self.heading_setpoint else command[3] * s[3]
        return np.array([command[0] * s[0], command[1] * s[1], command[2] * s[2], 0.0, 0.0, n])

    def saturate(self, raw) -> np.ndarray:
        """Smooth saturation tanh of a raw normalised command (tau_max tanh(tau / tau_max)); a
        heading set-point is an angle, not a force, and passes as it is."""
        out = np.tanh(np.asarray(raw, dtype=float))
        if self.heading_setpoint:
            out[3] = raw[3]
        return out

    def setpoint_input(self, command, f, since: float = 0.0):
        """The autopilot's input (set-point, rate) for a held command latched ``since`` s ago with
        the rate feed-forward the env takes from the agent's observed ``ref_r`` (None in moment
        mode)."""
        if not self.heading_setpoint:
            return None
        r_ff = float(f["ref_r"][0]) if np.ndim(f["ref_r"]) else float(f["ref_r"])
        sp = math.pi * float(command[3]) + r_ff * since
        return ((sp + math.pi) % (2 * math.pi) - math.pi, r_ff)

    def track_estimate(self, estimator, f, command, dt) -> None:
        """Propagate an RBFNN identifier over the coming step under the held command."""
        a_nom = self.ned_acceleration(self.state(f), self.tau6(command), self.setpoint_input(command, f))
        estimator.predict(f["vel_ned"], a_nom, f["vel_ned"], dt)

    def command(self, tau_xyz, n_yaw) -> np.ndarray:
        """Normalised (X, Y, Z, N) command, not yet clipped; in set-point mode ``n_yaw`` is already
        the normalised set-point (:meth:`HeadingLaw.command`)."""
        out = np.array([tau_xyz[0], tau_xyz[1], tau_xyz[2], n_yaw]) / self.cmd_scale
        if self.heading_setpoint:
            out[3] = n_yaw
        return out


@dataclass
class DesiredMotion:
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    psi: float
    valid: bool
    r: float = 0.0
    """Desired yaw rate, rad/s (the heading rate of the reference path)."""


_R_MAX = 0.5
"""Bound on the desired heading rate, rad/s."""


def _heading_rate(v, a, v_min: float = 0.1, r_max: float = _R_MAX) -> float:
    """psi_dot of a path with NED velocity v and acceleration a, (v_x a_y - v_y a_x) / |v_h|^2,
    regularised below the horizontal speed v_min (m/s) and clipped to +-r_max (rad/s): at rest the
    heading rate of a path is undefined, and noisy packets of a slow leader would otherwise ask for
    wild yaw rates."""
    h2 = max(float(v[0] * v[0] + v[1] * v[1]), v_min * v_min)
    r = float(v[0] * a[1] - v[1] * a[0]) / h2
    return max(-r_max, min(r_max, r))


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


def desired_motion(f: Mapping[str, np.ndarray]) -> DesiredMotion:
    """What the agent should do now: the reference (leader) or the leader's last packet
    extrapolated over its age plus the formation offset (follower); hold position without any.
    Memoised in ``f`` (a fresh dict every step), since controller and trigger rule both ask."""
    cached = f.get("_desired") if isinstance(f, dict) else None
    if cached is not None:
        return cached
    d = _desired_motion(f)
    if isinstance(f, dict):
        f["_desired"] = d
    return d


def _desired_motion(f) -> DesiredMotion:
    if f["ref_valid"] < 0.5:
        return DesiredMotion(
            np.asarray(f["pos"], float), np.zeros(3), np.zeros(3), float(f["euler"][2]), False
        )
    if f["role"] > 0.5:
        v, a = np.asarray(f["ref_vel"], float), np.asarray(f["ref_acc"], float)
        return DesiredMotion(
            np.asarray(f["ref_pos"], float), v, a, float(f["ref_psi"]), True, _heading_rate(v, a)
        )
    p, v, a = extrapolate_packet(f["ref_pos"], f["ref_vel"], f["ref_acc"], float(f["ref_age"]))
    psi, r = _follower_heading(f, v)
    return DesiredMotion(p + f["offset"], v, a, psi, True, r)


def _follower_heading(f, v) -> tuple[float, float]:
    """A follower's desired heading and rate: the leader's heading and yaw rate as it measured and
    sent them, the heading advanced over the packet's age. (A rate taken from the packet's
    acceleration, the leader's instantaneous one and jerky under held commands, swung by +-0.5
    rad/s and cost followers 20 deg; the course of the leader's velocity strays from the path
    heading whenever the leader corrects a position error.)"""
    r = max(-_R_MAX, min(_R_MAX, float(f["ref_r"])))
    return float(f["ref_psi"]) + r * float(f["ref_age"]), r


def leader_preview(
    f: Mapping[str, np.ndarray], times: np.ndarray, preview_dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Desired (p, v, a) at ``times`` seconds ahead (shape (H,)): the leader's reference preview
    (interpolated, acceleration by finite differences; ``preview_dt`` is the scenario's preview
    spacing), or the extrapolated leader packet plus the offset for a follower."""
    times = np.asarray(times, dtype=float)
    if f["ref_valid"] < 0.5:
        p = np.repeat(np.asarray(f["pos"], float)[None], len(times), 0)
        return p, np.zeros_like(p), np.zeros_like(p)
    if f["role"] > 0.5:
        P = f["preview_pos"].shape[0]
        if P == 0:
            return extrapolate_packet(f["ref_pos"], f["ref_vel"], f["ref_acc"], times)
        tk = preview_dt * np.arange(0, P + 1)
        pp = np.vstack([f["ref_pos"], f["preview_pos"]])
        pv = np.vstack([f["ref_vel"], f["preview_vel"]])
        p = np.stack([np.interp(times, tk, pp[:, i]) for i in range(3)], -1)
        v = np.stack([np.interp(times, tk, pv[:, i]) for i in range(3)], -1)
        acc = np.gradient(pv, tk, axis=0)
        acc[0] = f["ref_acc"]
        a = np.stack([np.interp(times, tk, acc[:, i]) for i in range(3)], -1)
        return p, v, a
    p, v, a = extrapolate_packet(f["ref_pos"], f["ref_vel"], f["ref_acc"], float(f["ref_age"]) + times)
    return p + f["offset"], v, a


def heading_command(
    model: NominalModel,
    psi: float,
    r: float,
    psi_d: float,
    r_d: float = 0.0,
    wn: float = 4.0,
    zeta: float = 1.0,
) -> float:
    """Yaw moment N of the heading law every method shares: inertia-scaled PD on the wrapped
    heading error and on the yaw-rate error against the path's heading rate r_d, with yaw-damping
    compensation (computed-torque on the nominal yaw axis, closed-loop poles at wn, zeta)."""
    e = (psi_d - psi + math.pi) % (2 * math.pi) - math.pi
    return model.jz * (wn * wn * e + 2 * zeta * wn * (r_d - r)) + model.dq[5] * abs(r) * r + model.dl[5] * r


class HeadingLaw:
    """The heading law every method shares, with a yaw disturbance observer.

    The nominal yaw axis is ``J_z r_dot = N - d_l r - d_q |r| r + J_z delta``, with delta the unknown yaw
    acceleration (external moment, model mismatch, coupling). A nonlinear disturbance observer
    (Chen 2000, "A nonlinear disturbance observer for robotic manipulators", IEEE TIE 47(4)):
    ``delta_hat = z + L r, z_dot = -L z - L (L r + (N - d_l r - d_q |r| r) / J_z)``, so that
    delta_hat_dot = L (delta - delta_hat) without differentiating the measured rate. The moment is
    :func:`heading_command` minus J_z delta_hat. N is the moment actually held over the last step
    (:meth:`commit`), so event-triggered holds are accounted for. ``observer_wn = 0`` disables the
    observer (the PD law alone). Updating twice at the same time stamp is a no-op, so a controller
    and its fallback may share one law."""

    def __init__(self, model: NominalModel, wn: float = 4.0, zeta: float = 1.0, observer_wn: float = 3.0):
        if wn <= 0 or zeta <= 0 or observer_wn < 0:
            raise ValueError(
                f"HeadingLaw: need wn, zeta > 0 and observer_wn >= 0, got {wn}, {zeta}, {observer_wn}"
            )
        self.model, self.wn, self.zeta, self.L = model, float(wn), float(zeta), float(observer_wn)
        self.reset()

    def reset(self) -> None:
        self._z = None
        self._t = None
        self._n = 0.0
        self.estimate = 0.0
        """delta_hat, rad/s^2."""

    def _known(self, r: float, n: float) -> float:
        m = self.model
        return (n - m.dq[5] * abs(r) * r - m.dl[5] * r) / m.jz

    def observe(self, f: Mapping[str, np.ndarray], dt: float) -> float:
        """Update the estimate with the measured yaw rate now (the moment of the last step acted).
        In set-point mode the vehicle's autopilot holds the heading and nothing is estimated."""
        if self.model.heading_setpoint:
            return 0.0
        t = float(f["time"])
        if self._t is not None and t == self._t:
            return self.estimate
        r = float(f["nu"][5])
        if self.L > 0:
            if self._z is None or self._t is None:
                self._z = -self.L * r  # delta_hat = 0 at the start
            else:
                L = self.L
                self._z += dt * (-L * self._z - L * (L * self._r + self._known(self._r, self._n)))
            self.estimate = self._z + self.L * r
        self._t, self._r = t, r
        return self.estimate

    def command(self, psi: float, r: float, psi_d: float, r_d: float = 0.0) -> float:
        """Yaw moment N for the current estimate; in set-point mode the normalised heading
        set-point psi_d / pi (wrapped) that the vehicle's autopilot is to hold (the env latches
        the rate feed-forward from the agent's observed ref_r)."""
        if self.model.heading_setpoint:
            return ((float(psi_d) + math.pi) % (2 * math.pi) - math.pi) / math.pi
        return (
            heading_command(self.model, psi, r, psi_d, r_d, self.wn, self.zeta)
            - self.model.jz * self.estimate
        )

    def commit(self, command) -> None:
        """The normalised command the actuator holds over the coming step."""
        if self.model.heading_setpoint:
            return
        self._n = max(-1.0, min(1.0, float(command[3]))) * float(self.model.cmd_scale[3])


class CommandFilter:
    """Second-order command filter (Farrell et al. 2009, "Command filtered backstepping", IEEE TAC
    54(6)), the paper's Eq. (8) read with t -> omega_n and kappa -> zeta:
    phi1_dot = wn phi2, phi2_dot = -2 zeta wn phi2 - wn (phi1 - mu); x_c = phi1, x_c_dot = wn phi2.
    Vector-valued; integrated exactly for a mu held over the step (matrix exponential)."""

    def __init__(self, wn: float, zeta: float = 1.0, dim: int = 3):
        if wn <= 0 or zeta <= 0:
            raise ValueError(f"CommandFilter: wn and zeta must be > 0, got {wn}, {zeta}")
        from scipy.linalg import expm

        self.wn, self.zeta, self.dim = float(wn), float(zeta), dim
        A = np.array([[0.0, wn], [-wn, -2 * zeta * wn]])
        self._A = A
        self._expm = expm
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.reset(np.zeros(dim))

    def reset(self, x0, xdot0=None) -> None:
        self.phi1 = np.array(x0, dtype=float)
        self.phi2 = np.zeros(self.dim) if xdot0 is None else np.asarray(xdot0, float) / self.wn

    def _discrete(self, dt):
        if dt not in self._cache:
            Ad = self._expm(self._A * dt)
            # input response to a held mu: integral of e^{A s} ds * [0, wn]^T
            M = np.zeros((3, 3))
            M[:2, :2] = self._A * dt
            M[:2, 2] = np.array([0.0, self.wn]) * dt
            Bd = self._expm(M)[:2, 2]
            self._cache[dt] = (Ad, Bd)
        return self._cache[dt]

    def step(self, mu, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance by dt with input mu held; returns (x_c, x_c_dot)."""
        Ad, Bd = self._discrete(float(dt))
        mu = np.asarray(mu, dtype=float)
        p1 = Ad[0, 0] * self.phi1 + Ad[0, 1] * self.phi2 + Bd[0] * mu
        p2 = Ad[1, 0] * self.phi1 + Ad[1, 1] * self.phi2 + Bd[1] * mu
        self.phi1, self.phi2 = p1, p2
        return self.phi1.copy(), self.wn * self.phi2

    @property
    def output(self) -> tuple[np.ndarray, np.ndarray]:
        return self.phi1.copy(), self.wn * self.phi2


# ====================================================================== batched (M rows at once)
def rotations(euler: np.ndarray) -> np.ndarray:
    """Rzyx for every row of ``euler`` (M, 3) -> (M, 3, 3) (:func:`rotation`, row-wise)."""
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
    """a x b for every row (M, 3) (:func:`_cross`, row-wise)."""
    out = np.empty_like(a, dtype=float)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def force_maps(model: NominalModel, F, f_hat: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(A (M, 3, 3), b (M, 3)) with tau_xyz = A u + b for every row (:meth:`NominalModel.force_map`)."""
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
    """The body force (M, 3) realising NED acceleration ``u`` (M, 3) (:meth:`NominalModel.body_force`)."""
    A, b = force_maps(model, F, f_hat)
    return np.einsum("mij,mj->mi", A, u) + b


def commands(model: NominalModel, tau_xyz: np.ndarray, n_yaw: np.ndarray) -> np.ndarray:
    """Normalised (X, Y, Z, N) commands (M, 4), not yet clipped (:meth:`NominalModel.command`)."""
    out = np.concatenate([tau_xyz, n_yaw[:, None]], axis=1) / model.cmd_scale
    if model.heading_setpoint:
        out[:, 3] = n_yaw
    return out


class HeadingLaws:
    """:class:`HeadingLaw` for M rows, its gains per row: the shared heading law with its yaw
    disturbance observer, state in arrays. Updating twice at one time stamp is a no-op for that
    row (a controller and its fallback share one)."""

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
        m = self.model
        if m.heading_setpoint:
            return ((psi_d + math.pi) % (2 * math.pi) - math.pi) / math.pi
        e = (psi_d - psi + math.pi) % (2 * math.pi) - math.pi
        wn, zeta = self.wn, self.zeta
        n = m.jz * (wn * wn * e + 2 * zeta * wn * (r_d - r)) + m.dq[5] * np.abs(r) * r + m.dl[5] * r
        return n - m.jz * self.estimate

    def commit(self, command: np.ndarray) -> None:
        if self.model.heading_setpoint:
            return
        self.n = np.clip(command[:, 3], -1.0, 1.0) * float(self.model.cmd_scale[3])


class CommandFilters:
    """:class:`CommandFilter` for M rows (3-vectors each), ``wn`` and ``zeta`` per row; the exact
    discretisation per distinct (wn, zeta, dt)."""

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
            one = CommandFilter(wn, zeta)
            Ad, Bd = one._discrete(dt)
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


def saturate_rows(model: NominalModel, raw: np.ndarray) -> np.ndarray:
    """:meth:`NominalModel.saturate` for every row (M, 4)."""
    out = np.tanh(raw)
    if model.heading_setpoint:
        out[:, 3] = raw[:, 3]
    return out


def tau6_rows(model: NominalModel, command: np.ndarray) -> np.ndarray:
    """:meth:`NominalModel.tau6` for every row: (M, 4) normalised -> (M, 6) body command."""
    s = model.cmd_scale
    out = np.zeros((command.shape[0], 6))
    out[:, 0], out[:, 1], out[:, 2] = command[:, 0] * s[0], command[:, 1] * s[1], command[:, 2] * s[2]
    if not model.heading_setpoint:
        out[:, 5] = command[:, 3] * s[3]
    return out


def setpoint_inputs(model: NominalModel, command: np.ndarray, F, since=0.0) -> np.ndarray | None:
    """:meth:`NominalModel.setpoint_input` for every row: (M, 2) (set-point, rate), or None in the
    moment mode."""
    if not model.heading_setpoint:
        return None
    r_ff = F["ref_r"]
    sp = math.pi * command[:, 3] + r_ff * since
    return np.stack([(sp + math.pi) % (2 * math.pi) - math.pi, r_ff], axis=1)


def ned_accelerations(model: NominalModel, F, tau6: np.ndarray, hs: np.ndarray | None) -> np.ndarray:
    """:meth:`NominalModel.ned_acceleration` at every row's measured state (M, 3)."""
    M = tau6.shape[0]
    x = np.concatenate([F["pos"], F["euler"], F["nu"]], axis=1)
    p = np.broadcast_to(model.params, (M, model.params.size)).copy()
    acc, lumped = np.empty((M, 3)), np.empty((M, 3))
    z6, z3 = np.zeros((M, 6)), np.zeros((M, 3))
    hs = np.zeros((M, 2)) if hs is None else np.ascontiguousarray(hs, dtype=float)
    dynamics.diagnostics_batch(x, np.ascontiguousarray(tau6), hs, z6, z3, p, p, acc, lumped)
    return acc
