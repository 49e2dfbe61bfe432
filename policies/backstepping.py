"""Command-filtered fixed-time backstepping (the paper's Eqs. 7-15) and its dynamic-surface variant.

Translation, per the paper's Eq. (6), as a double integrator x1 = p, x2 = p_dot, x2_dot = u + f
(through the nominal inverse dynamics; f the lumped unknown term, 0 for a nominal design, the RBFNN
estimate for the adaptive one). With our readings of the printed equations (each checked against
the source it follows):

- Eq. (7)  z1 = x1 - x_d - x_a : x_d + x_a is the desired formation point p_d (leader: the
  reference; follower: the leader's extrapolated packet plus the offset), optionally blended with a
  neighbour-consensus term (``consensus``) for the distributed variant.
- Eq. (14) mu1 = -k1 z1 - alpha1 sig^p(z1) - beta1 sig^q(z1) + x_d_dot (+ the APF push), with
  ``sig^p(z) = |z|^p sign(z)``, 0 < p < 1 < q (the printed z^p, z^q, and its stray lambda1 z1_dot term,
  dropped: it makes Eq. 14 implicit). Eq. (11) read as z1_dot = x2 - x_d_dot.
- Eq. (8)  the second-order command filter of Farrell et al. 2009 (IEEE TAC 54(6)), t -> omega_n,
  kappa -> zeta: x_c = phi1 filters mu1, x_c_dot = wn phi2.
- Eq. (15) the compensation system xi_dot = -k1 xi - alpha2 sig^p(xi) - beta2 sig^q(xi) + (x_c - mu1)
  (Farrell's compensated tracking error v1 = z1 - xi), switched off (xi_dot = 0) inside a dead zone
  both ||xi|| and the filter error ||x_c - mu1|| are below varpi (read literally, ||xi|| < varpi
  alone would keep xi at its initial 0 for ever); the printed chi term has no definition in the
  paper and is omitted.
- Eq. (9)  z2 = x2 - x_c, and the second stage
  u = -k2 z2 - alpha1 sig^p(z2) - beta1 sig^q(z2) - v1 + x_c_dot - f_hat,
  mapped to body forces through the nominal model and smoothly saturated, tau = tau_max tanh(tau* / tau_max)
  (the paper's tanh input saturation).
- Eq. (2)  the fixed-time bound of Polyakov 2012 (IEEE TAC 57(8)): for V_dot <= -g1 V^a - g2 V^b,
  T <= 1/(g1 (1 - a)) + 1/(g2 (b - 1)). For each component of z1_dot = -k1 z1 - alpha1 sig^p(z1)
  - beta1 sig^q(z1) with V = z^2/2: a = (p+1)/2, g1 = alpha1 2^a, b = (q+1)/2, g2 = beta1 2^b
  (:func:`fixed_time_bound`; the k1 term only helps).

The dynamic-surface variant (``filter="first_order"``; Swaroop et al. 2000, IEEE TAC 45(10)) replaces
the command filter by the first-order low-pass tau_f x_c_dot = mu1 - x_c, with no compensation
system and no fixed-time terms unless given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .avoidance import apf_velocities, safety_filters, safety_filters_acceleration
from .common import (
    CommandFilters,
    HeadingLaws,
    NominalModel,
    body_forces,
    commands,
    ned_accelerations,
    nominal_intent,
    saturate_rows,
    setpoint_inputs,
    tau6_rows,
)
from .rbfnn import RBFNNEstimators

__all__ = ["BacksteppingGains", "BacksteppingBatch", "fixed_time_bound", "sig_rows"]


def fixed_time_bound(alpha1: float, beta1: float, p: float, q: float) -> dict[str, float]:
    """Polyakov's settling-time bound for z_dot = -alpha1 sig^p(z) - beta1 sig^q(z) (per
    component, V = z^2/2): returns gamma1, gamma2, alpha, beta and T_max (Eq. 2)."""
    if not (0 < p < 1 < q) or alpha1 <= 0 or beta1 <= 0:
        raise ValueError(
            f"fixed_time_bound: need 0 < p < 1 < q and alpha1, beta1 > 0; got p={p}, q={q}, "
            f"alpha1={alpha1}, beta1={beta1}"
        )
    a, b = (p + 1) / 2, (q + 1) / 2
    g1, g2 = alpha1 * 2**a, beta1 * 2**b
    return {
        "gamma1": g1,
        "gamma2": g2,
        "alpha": a,
        "beta": b,
        "T_max": 1 / (g1 * (1 - a)) + 1 / (g2 * (b - 1)),
    }


@dataclass(frozen=True)
class BacksteppingGains:
    k1: float = 0.8
    """Linear gain of the first stage, 1/s."""
    k2: float = 2.0
    """Linear gain of the second stage, 1/s."""
    alpha1: float = 0.1
    """Fixed-time gain on sig^p (0 disables the fixed-time terms)."""
    beta1: float = 0.05
    """Fixed-time gain on sig^q."""
    p: float = 0.7
    q: float = 1.5
    alpha2: float = 0.1
    """Compensation-system gain on sig^p(xi)."""
    beta2: float = 0.05
    filter: str = "second_order"
    """"second_order" (command filter, Eq. 8) or "first_order" (dynamic surface)."""
    filter_wn: float = 6.0
    """Command-filter natural frequency, rad/s (first order: 1/tau_f)."""
    filter_zeta: float = 0.9
    deadzone: float = 1e-4
    """varpi of Eq. (15), m."""
    consensus: float = 0.0
    """Weight of the neighbour-consensus error in z1 (distributed formation), 0..1."""
    heading_wn: float = 4.0
    """Natural frequency of the shared heading law, rad/s."""
    heading_observer_wn: float = 3.0
    """Bandwidth of the heading law's yaw disturbance observer, rad/s (0: none)."""

    def __post_init__(self):
        if self.filter not in ("second_order", "first_order"):
            raise ValueError(
                f"BacksteppingGains.filter: 'second_order' or 'first_order', got {self.filter!r}"
            )
        if min(self.k1, self.k2, self.filter_wn) <= 0:
            raise ValueError("BacksteppingGains: k1, k2 and filter_wn must be > 0")
        if self.alpha1 > 0 and not (0 < self.p < 1 < self.q):
            raise ValueError(f"BacksteppingGains: need 0 < p < 1 < q, got p={self.p}, q={self.q}")


def sig_rows(z: np.ndarray, p) -> np.ndarray:
    """``sig^p(z) = |z|^p sign(z)`` elementwise (the paper's z^p in Eq. 14), the exponent per row
    (z (M, 3), p (M,)) or one for all (a scalar)."""
    p = np.asarray(p, float)
    return np.abs(z) ** (p[:, None] if p.ndim else p) * np.sign(z)


class BacksteppingBatch:
    """Backstepping on the NED double integrator (the module docstring) for M rows: its gains per
    row (``gains``, a stacked :class:`BacksteppingGains`, :func:`~auv_marl.policies.batch.stack_params`;
    ``filter`` one kind for the batch), the RBFNN estimator (a stacked
    :class:`~auv_marl.policies.rbfnn.RBFConfig`, or None: the nominal design) and the potential
    field with its safety filters (a stacked :class:`~auv_marl.policies.avoidance.APF`, or None)
    per row. :meth:`law` is the command from the current internal state (also the MPC's
    fallback)."""

    def __init__(self, model: NominalModel, rows: int, gains, estimator=None, avoidance=None):
        self.model, self.rows, self.g, self.avoidance = model, rows, gains, avoidance
        self.estimator = RBFNNEstimators(estimator, rows) if estimator is not None else None
        self.second_order = gains.filter == "second_order"
        self.filter = CommandFilters(rows, gains.filter_wn, gains.filter_zeta) if self.second_order else None
        self.heading = self._own_heading = HeadingLaws(
            model, rows, gains.heading_wn, 1.0, gains.heading_observer_wn
        )
        self.started = np.zeros(rows, bool)
        self.xi = np.zeros((rows, 3))
        self.x_c = np.zeros((rows, 3))
        self.x_c_dot = np.zeros((rows, 3))

    def _col(self, v) -> np.ndarray:
        """A gain per row as a column (M, 1) (a method, not a lambda: the batch pickles)."""
        if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (self.rows,):
            return v[:, None]  # a stacked gain's column already
        return np.broadcast_to(np.asarray(v, float), (self.rows,))[:, None]

    def reset(self, rows) -> None:
        if self.heading is self._own_heading:  # an MPC that uses this law as its fallback shares its own
            self.heading.reset(rows)
        self.started[rows] = False
        self.xi[rows] = 0.0
        self.x_c[rows] = 0.0
        self.x_c_dot[rows] = 0.0
        if self.estimator is not None:
            self.estimator.reset(rows)

    def _z1(self, F, d) -> np.ndarray:
        z1 = F["pos"] - d.p
        c = np.broadcast_to(np.asarray(self.g.consensus, float), (self.rows,))
        use = (c > 0) & (F["role"] < 0.5)
        if use.any():
            nv = F["nb_valid"] > 0.5
            count = nv.sum(axis=1)
            use = use & (count > 0)
            pj = F["nb_pos"] + F["nb_vel"] * F["nb_age"][..., None]
            terms = F["pos"][:, None, :] - pj - (F["offset"][:, None, :] - F["nb_offset"])
            total = np.zeros((self.rows, 3))
            for k in range(nv.shape[1]):
                total = total + np.where(nv[:, k, None], terms[:, k], 0.0)
            cons = total / np.maximum(count, 1)[:, None]
            cc = c[:, None]
            z1 = np.where(use[:, None], (1 - cc) * z1 + cc * cons, z1)
        return z1

    def _mu1(self, z1, d, F) -> np.ndarray:
        g, col = self.g, self._col
        mu = -col(g.k1) * z1 + d.v
        ft = col(g.alpha1)[:, 0] > 0
        if ft.any():
            mu = np.where(
                ft[:, None], mu - col(g.alpha1) * sig_rows(z1, g.p) - col(g.beta1) * sig_rows(z1, g.q), mu
            )
        if self.avoidance is not None:
            mu = safety_filters(mu + apf_velocities(F, self.avoidance), F, self.avoidance)
        return mu

    def observe(self, F, dt):
        d = F.desired()
        z1 = self._z1(F, d)
        mu1 = self._mu1(z1, d, F)
        g, col = self.g, self._col
        first = ~self.started
        later = self.started.copy()
        self.started[:] = True
        if self.second_order:
            x_c, x_c_dot = self.filter.step(mu1, dt, later)
            self.filter.reset(first, mu1)
            self.x_c = np.where(first[:, None], mu1, x_c)
            self.x_c_dot = np.where(first[:, None], 0.0, x_c_dot)
            filt_err = self.x_c - mu1
            dz2 = np.broadcast_to(np.asarray(g.deadzone, float) ** 2, (self.rows,))
            busy = (np.einsum("mi,mi->m", self.xi, self.xi) > dz2) | (
                np.einsum("mi,mi->m", filt_err, filt_err) > dz2
            )
            xi_dot = -col(g.k1) * self.xi + filt_err
            comp = col(g.alpha2)[:, 0] > 0
            xi_dot = np.where(
                comp[:, None],
                xi_dot - (col(g.alpha2) * sig_rows(self.xi, g.p) + col(g.beta2) * sig_rows(self.xi, g.q)),
                xi_dot,
            )
            self.xi = np.where(busy[:, None], self.xi + dt * xi_dot, 0.0)
        else:
            x_c_dot = col(g.filter_wn) * (mu1 - self.x_c)
            self.x_c_dot = np.where(first[:, None], 0.0, x_c_dot)
            self.x_c = np.where(first[:, None], mu1, self.x_c + dt * x_c_dot)
        self._dt = dt
        self._d, self._z1v = d, z1
        info = {"V": 0.5 * np.einsum("mi,mi->m", z1, z1), "yaw_estimate": self.heading.observe(F, dt)}
        if self.estimator is not None:
            info["estimate"] = self.estimator.correct(F["vel_ned"], dt).copy()
        return info

    def law(self, F) -> tuple[np.ndarray, dict]:
        g, col = self.g, self._col
        z1 = self._z1v
        z2 = F["vel_ned"] - self.x_c
        v1 = z1 - self.xi if self.second_order else z1
        u = -col(g.k2) * z2 - v1 + self.x_c_dot
        ft = col(g.alpha1)[:, 0] > 0
        if ft.any():
            u = np.where(
                ft[:, None], u - col(g.alpha1) * sig_rows(z2, g.p) - col(g.beta1) * sig_rows(z2, g.q), u
            )
        if self.avoidance is not None:
            u = safety_filters_acceleration(u, F, self.avoidance)
        f_hat = self.estimator.estimate if self.estimator is not None else None
        tau = body_forces(self.model, F, u, f_hat)
        n_yaw = self.heading.command(F["euler"][:, 2], F["nu"][:, 5], self._d.psi, self._d.r)
        raw = commands(self.model, tau, n_yaw)
        cmd = saturate_rows(self.model, raw)
        V = 0.5 * (np.einsum("mi,mi->m", z1, z1) + np.einsum("mi,mi->m", z2, z2))
        return cmd, {"V": V, "saturated": np.any(np.abs(raw) > 1, axis=1), "z2_internal": z2}

    def compute(self, F, rows):
        return self.law(F)

    def intent(self, F, command, info) -> np.ndarray:
        """(M, 3) what the law intends (the ``commanded`` packet option): the nominal model's
        acceleration under the held command, plus the RBFNN's estimate where it runs one."""
        return nominal_intent(self.model, F, command, info.get("estimate"))

    def commit(self, F, command, triggered) -> None:
        self.heading.commit(command)
        if self.estimator is not None:
            a_nom = ned_accelerations(
                self.model, F, tau6_rows(self.model, command), setpoint_inputs(self.model, command, F)
            )
            self.estimator.predict(F["vel_ned"], a_nom, F["vel_ned"], self._dt)
