"""Trigger rules over M rows (episodes x agents): when each agent recomputes its command, updates its
actuator and broadcasts (the :class:`~auv_marl.policies.batch.BatchRule` interface).

Every event-triggered rule triggers on the first step of an episode, never sooner than
``min_interval`` after its last trigger (no Zeno behaviour: the inter-event time is bounded below
by construction) and always once ``max_interval`` has passed (a heartbeat, so neighbours keep
hearing from it).

The error-state rules watch the agent's *error-system state* x~ = (p - p_d, v - v_d, psi - psi_d,
r - r_d), the state the controllers drive to the origin (:func:`error_states`, from
:meth:`~auv_marl.policies.batch.Fields.desired`), with e = x~(t_k) - x~(t) the change since the
last trigger t_k and z = x~(t).

Every event-triggered rule also carries a safety event (:class:`TimedBatch`): it fires when the
held command lets the vehicle close on an obstacle faster than the barrier condition allows, since
a rule that watches tracking errors alone cannot see an obstacle coming.

Every parameter is per row (one value, or one per row). A user's own per-agent
:class:`~auv_marl.policies.base.TriggerRule` runs in a batch through
:class:`~auv_marl.policies.batch.PerAgentRule`.
"""

from __future__ import annotations

import math

import numpy as np

from auv_marl import dynamics

from .avoidance import obstacle_barrier_rows
from .batch import CAUSE_CODES, CAUSES, Decision
from .common import NominalModel, rotations, setpoint_inputs, tau6_rows

__all__ = [
    "PeriodicBatch",
    "StaticETMBatch",
    "DynamicETMBatch",
    "PredictionErrorETMBatch",
    "TimedBatch",
    "ErrorStateBatch",
    "NoiseGates",
    "error_states",
    "CAUSES",
]
# CAUSES lives in auv_marl.policies.batch; it is also imported from here (experiments/runner.py)


def _rowcol(v, rows: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (rows,)).copy()


class PeriodicBatch:
    """Time-triggered: trigger every ``every`` control steps (``every = 1``: every step), the
    period per row; the first step of an episode is cause "first", the others "periodic"."""

    def __init__(self, rows: int, every=1):
        every = np.broadcast_to(np.asarray(every), (rows,))
        if np.any(every < 1) or np.any(np.asarray(every, float) != np.round(every)):
            raise ValueError(f"Periodic.every: positive integers, got {np.unique(every)}")
        self.rows, self.every = rows, every.astype(np.int64)
        self.k = np.zeros(rows, np.int64)

    def reset(self, rows) -> None:
        self.k[rows] = 0

    def decide(self, F, dt, info):
        trig = self.k % self.every == 0
        cause = np.where(self.k == 0, CAUSE_CODES["first"], CAUSE_CODES["periodic"]).astype(np.int8)
        self.k += 1
        return Decision(trig, np.where(trig, cause, -1).astype(np.int8), np.full(self.rows, math.inf))

    def triggered(self, F, command, info, rows) -> None:
        pass


class NoiseGates:
    """The noise-aware part of a rule, for M rows: given the *nominal* sensor specification the
    controller is given (standard deviations ``sigmas`` (M, k) of the watched vector's components:
    like its nominal vehicle model, never the scenario's true noise, which a vehicle does not know),
    an event only counts when the watched vector r (M, k) is statistically inconsistent with that
    noise: r^T S^-1 r above the chi-square quantile at ``false_alarm`` (Gertler 1998, "Fault
    Detection and Diagnosis in Engineering Systems", ch. 2: residual evaluation by a chi^2 test). A
    row with a zero specification has its gate open and the rule's own threshold is the floor."""

    def __init__(self, sigmas: np.ndarray, false_alarm):
        from scipy.stats import chi2

        sig = np.asarray(sigmas, float)
        fa = np.broadcast_to(np.asarray(false_alarm, float), sig.shape[:1])
        if np.any((fa <= 0) | (fa >= 1)):
            raise ValueError(f"false_alarm: must be in (0, 1), got {np.unique(fa)}")
        if np.any(sig < 0):
            raise ValueError("nominal sensor standard deviations must be >= 0")
        self.active = np.all(sig > 0, axis=1)
        self.inv_var = 1.0 / np.where(sig > 0, sig, 1.0) ** 2
        self.quantile = chi2.ppf(1.0 - fa, sig.shape[1])

    def test(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(inconsistent (M,), margin ``|statistic - quantile|`` (M,), inf where the gate is open)."""
        stat = np.einsum("mi,mi->m", r * r, self.inv_var)
        return ~self.active | (stat > self.quantile), np.where(
            self.active, np.abs(stat - self.quantile), math.inf
        )


def error_states(F) -> np.ndarray:
    """(p - p_d, v - v_d, psi - psi_d (wrapped), r - r_d) of every row (M, 8): the error state of
    translation and heading (m, m/s, rad, rad/s weighted alike), against
    :meth:`~auv_marl.policies.batch.Fields.desired`."""
    d = F.desired()
    e_psi = dynamics.wrap_angle(F["euler"][:, 2] - d.psi)
    return np.concatenate(
        [F["pos"] - d.p, F["vel_ned"] - d.v, e_psi[:, None], (F["nu"][:, 5] - d.r)[:, None]], axis=1
    )


class TimedBatch:
    """What the event-triggered rules share, per row: the first-step trigger, the minimum and
    maximum inter-event times (``min_interval``, ``max_interval``, s), and the safety event; a
    subclass decides the event (:meth:`_event`) for the rows these leave open, and keeps its
    internal variables running (:meth:`_tick`) where they block or fire.

    The safety event (``safety_rate > 0``) fires whenever the held command lets the vehicle close
    on an obstacle faster than the first-order barrier condition h_dot >= -safety_rate h allows,
    with h the surface clearance minus ``radius`` (the vehicle's) and ``safety_margin``, and h_dot
    the measured velocity along the obstacle's outward normal: a rule that watches the tracking
    error alone holds a command while the vehicle drifts into an obstacle (measured: detm on
    ``obstacles`` held one for 1.2 s up to the collision). Every rule of the registry's methods has
    it, with the same rate and margin."""

    def __init__(
        self,
        rows: int,
        min_interval=0.0,
        max_interval=math.inf,
        safety_rate=0.0,
        safety_margin=0.2,
        radius=0.4,
    ):
        self.rows = rows
        self.min_interval, self.max_interval = _rowcol(min_interval, rows), _rowcol(max_interval, rows)
        if (
            np.any(self.min_interval < 0)
            or np.any(self.max_interval <= 0)
            or np.any(self.max_interval < self.min_interval)
        ):
            raise ValueError(f"{type(self).__name__}: need 0 <= min_interval <= max_interval in every row")
        self.safety_rate, self.safety_margin = _rowcol(safety_rate, rows), _rowcol(safety_margin, rows)
        self.radius = _rowcol(radius, rows)
        if np.any(self.safety_rate < 0) or np.any(self.safety_margin < 0) or np.any(self.radius < 0):
            raise ValueError(f"{type(self).__name__}: need safety_rate, safety_margin, radius >= 0")
        self.since = np.full(rows, math.inf)

    def reset(self, rows) -> None:
        self.since[rows] = math.inf

    def decide(self, F, dt, info):
        first = np.isinf(self.since)
        self.since = np.where(first, 0.0, self.since + dt)
        margin = np.full(self.rows, math.inf)
        cause = np.full(self.rows, -1, np.int8)
        trig = first.copy()
        cause[first] = CAUSE_CODES["first"]
        blocked = ~first & (self.since + 1e-9 < self.min_interval)
        beat = ~first & ~blocked & (self.since + 1e-9 >= self.max_interval)
        trig |= beat
        cause[beat] = CAUSE_CODES["heartbeat"]
        open_ = ~first & ~blocked & ~beat
        safe = open_ & (self.safety_rate > 0)
        safety = np.zeros(self.rows, bool)
        if safe.any() and (F["obs_valid"] > 0.5).any():  # (no obstacle in view: no safety event)
            # one radius and margin per batch row (the registry gives every row the same)
            n, h, keep = obstacle_barrier_rows(F, self.radius[:, None], self.safety_margin[:, None])
            h_dot = np.einsum("mki,mi->mk", n, F["vel_ned"])
            floor = -self.safety_rate[:, None] * h
            viol = keep & (h_dot < floor)
            gap = np.where(keep, np.abs(h_dot - floor), math.inf).min(axis=1, initial=math.inf)
            safety = safe & viol.any(axis=1)
            margin = np.where(safe, gap, margin)
            trig |= safety
            cause[safety] = CAUSE_CODES["safety"]
        self._tick(F, dt, info, blocked | beat | safety)
        event = open_ & ~safety
        fire, ecause, emargin = self._event(F, dt, info, event)
        trig |= event & fire
        cause = np.where(event & fire, ecause, cause).astype(np.int8)
        margin = np.where(event, np.minimum(margin, emargin), margin)
        return Decision(trig, cause, margin)

    def triggered(self, F, command, info, rows) -> None:
        self.since = np.where(rows, 0.0, self.since)
        self._on_trigger(F, command, info, rows)

    def _tick(self, F, dt, info, rows) -> None:
        """Keep internal variables running in ``rows`` (blocked, heartbeat, safety)."""

    def _event(self, F, dt, info, rows):
        """(fire, cause, margin) per row, for ``rows``."""
        raise NotImplementedError

    def _on_trigger(self, F, command, info, rows) -> None:
        pass


class ErrorStateBatch(TimedBatch):
    """What the error-state rules share: the weighted error state x~ (:func:`error_states`; (p, v)
    weighted 1, (psi, r) ``heading_weight``, 0 in heading set-point mode, where the vehicle's
    autopilot holds the heading onboard), its value at the last trigger, and the noise gate
    (:class:`NoiseGates`) on e = x~(t_k) - x~(t), which holds two measurements' noise (the nominal
    standard deviations ``noise_position``, ``noise_attitude``, ``noise_velocity``, ``noise_rate``
    times sqrt 2). An event's cause is "error_heading" when the (psi, r) part of ||e||^2 is the
    larger, else "error_translation"."""

    def __init__(
        self,
        rows: int,
        min_interval,
        max_interval,
        noise_position=0.0,
        noise_attitude=0.0,
        noise_velocity=0.0,
        noise_rate=0.0,
        false_alarm=1e-3,
        heading_weight=1.0,
        **safety,
    ):
        super().__init__(rows, min_interval, max_interval, **safety)
        cols = [_rowcol(v, rows) for v in (noise_position, noise_velocity, noise_attitude, noise_rate)]
        pos, vel, att, rate = cols
        self.gate = NoiseGates(
            np.stack([pos, pos, pos, vel, vel, vel, att, rate], 1) * math.sqrt(2.0), false_alarm
        )
        hw = _rowcol(heading_weight, rows)
        if np.any(~np.isfinite(hw)) or np.any(hw < 0):
            raise ValueError("heading_weight: must be a finite number >= 0 in every row")
        self.w = np.concatenate([np.ones((rows, 6)), hw[:, None], hw[:, None]], axis=1)
        self.x_k = np.zeros((rows, 8))
        self.has_x_k = np.zeros(rows, bool)

    def reset(self, rows) -> None:
        super().reset(rows)
        self.x_k[rows] = 0.0
        self.has_x_k[rows] = False

    def _state(self, F) -> tuple[np.ndarray, np.ndarray]:
        x = error_states(F) * self.w
        return x, self.x_k - x

    @staticmethod
    def _cause(e) -> tuple[np.ndarray, np.ndarray]:
        heading = np.einsum("mi,mi->m", e[:, 6:], e[:, 6:])
        translation = np.einsum("mi,mi->m", e[:, :6], e[:, :6])
        code = np.where(heading > translation, CAUSE_CODES["error_heading"], CAUSE_CODES["error_translation"])
        return code.astype(np.int8), np.abs(heading - translation)

    def _on_trigger(self, F, command, info, rows) -> None:
        x = error_states(F) * self.w
        self.x_k = np.where(rows[:, None], x, self.x_k)
        self.has_x_k |= rows


class StaticETMBatch(ErrorStateBatch):
    """Relative-threshold static rule: trigger when ||e|| >= sigma ||z|| + eps (sigma = 0: a
    fixed-threshold rule), sigma and eps per row. Distributed: each agent decides from its own
    observation only. The noise and heading keywords: :class:`ErrorStateBatch`."""

    def __init__(self, rows: int, sigma=0.1, eps=0.02, min_interval=0.0, max_interval=1.0, **kw):
        super().__init__(rows, min_interval, max_interval, **kw)
        self.sigma, self.eps = _rowcol(sigma, rows), _rowcol(eps, rows)
        if np.any(self.sigma < 0) or np.any(self.eps < 0) or np.any((self.sigma == 0) & (self.eps == 0)):
            raise ValueError("StaticETM: need sigma, eps >= 0, not both 0, in every row")

    def _event(self, F, dt, info, rows):
        x, e = self._state(F)
        lhs = np.sqrt(np.einsum("mi,mi->m", e, e))
        rhs = self.sigma * np.sqrt(np.einsum("mi,mi->m", x, x)) + self.eps
        margin = np.abs(lhs - rhs)
        fire = lhs >= rhs
        inc, gm = self.gate.test(e)
        margin = np.where(fire, np.minimum(margin, gm), margin)
        fire = fire & inc
        code, cm = self._cause(e)
        margin = np.where(fire, np.minimum(margin, cm), margin)
        return fire, code, margin


class DynamicETMBatch(ErrorStateBatch):
    """Girard (2015), "Dynamic triggering mechanisms for event-triggered control", IEEE TAC 60(7):
    an internal variable eta_dot = -lam eta + sigma ||z||^2 - ||e||^2 (integrated with the control
    period, from eta0), trigger when eta + theta (sigma ||z||^2 - ||e||^2) <= 0. theta -> inf
    recovers the static rule ||e||^2 >= sigma ||z||^2; eta lets the agent wait longer while it has
    slack. A small absolute floor eps^2 keeps the rule from firing on measurement noise at the
    origin. sigma, lam, theta, eta0, eps per row; the noise and heading keywords:
    :class:`ErrorStateBatch`."""

    def __init__(
        self,
        rows: int,
        sigma=0.1,
        lam=1.0,
        theta=1.0,
        eta0=0.01,
        eps=0.01,
        min_interval=0.0,
        max_interval=1.0,
        **kw,
    ):
        super().__init__(rows, min_interval, max_interval, **kw)
        self.sigma, self.lam, self.theta = _rowcol(sigma, rows), _rowcol(lam, rows), _rowcol(theta, rows)
        self.eta0, self.eps = _rowcol(eta0, rows), _rowcol(eps, rows)
        if (
            np.any(self.sigma <= 0)
            or np.any(self.lam <= 0)
            or np.any(self.theta <= 0)
            or np.any(self.eta0 < 0)
            or np.any(self.eps < 0)
        ):
            raise ValueError("DynamicETM: need sigma, lam, theta > 0 and eta0, eps >= 0 in every row")
        self.eta = self.eta0.copy()

    def reset(self, rows) -> None:
        super().reset(rows)
        self.eta = np.where(rows, self.eta0, self.eta)

    def _margin(self, x, e) -> np.ndarray:
        return self.sigma * np.einsum("mi,mi->m", x, x) + self.eps**2 - np.einsum("mi,mi->m", e, e)

    def _tick(self, F, dt, info, rows) -> None:
        rows = rows & self.has_x_k
        if rows.any():
            m = self._margin(*self._state(F))
            eta = np.maximum(self.eta + dt * (-self.lam * self.eta + m), 0.0)
            self.eta = np.where(rows, eta, self.eta)

    def _event(self, F, dt, info, rows):
        x, e = self._state(F)
        m = self._margin(x, e)
        test = self.eta + self.theta * m
        margin = np.abs(test)
        fire = test <= 0.0
        inc, gm = self.gate.test(e)
        margin = np.where(fire, np.minimum(margin, gm), margin)
        fire = fire & inc
        eta = np.maximum(self.eta + dt * (-self.lam * self.eta + m), 0.0)
        self.eta = np.where(rows & ~fire, eta, self.eta)
        code, cm = self._cause(e)
        margin = np.where(fire, np.minimum(margin, cm), margin)
        return fire, code, margin


def _require(rule: str, name: str, values: np.ndarray, ok: np.ndarray, need: str) -> None:
    """A ValueError naming the parameter, what it must be, and the rows (and values) where not."""
    bad = np.flatnonzero(~np.asarray(ok, bool))
    if bad.size:
        more = f" (and {bad.size - 8} more)" if bad.size > 8 else ""
        raise ValueError(
            f"{rule}: {name} must be {need}; rows {bad[:8].tolist()}{more} have "
            f"{np.asarray(values)[bad[:8]].tolist()}"
        )


class PredictionErrorETMBatch(TimedBatch):
    """For MPC: trigger when the measured state leaves the one predicted by the nominal model
    under the held command since the last trigger by more than ``delta`` (a disturbance or model
    error acts: cause "prediction_error"), when that prediction leaves the MPC's own plan by more
    than ``delta`` (the plan no longer wants the held command: the MPC does not model the hold, so
    this is what re-solves on schedule; the plan's heading is the desired heading at the trigger
    advanced at the desired rate plus the heading law's critically damped response at
    ``heading_wn``, so a held yaw moment that turns the vehicle away re-solves: "plan_position" or
    "plan_heading", whichever part is the larger), or when the plan's horizon is used up
    (``horizon`` caps ``max_interval``). Distances: ``sqrt(|dp|^2 + w_v |dv|^2 + w_psi dpsi^2)``
    (``velocity_weight``, ``heading_weight``). Every parameter per row.

    The prediction runs the nominal 6-DOF model (one :func:`~auv_marl.dynamics.rk4_batch` call per
    step for every row that has one, the env's kernel; the controller's estimate of the unknown
    translational term added as a body-frame force; not the heading law's yaw estimate, which is
    taken against the yaw axis alone and holds the 6-DOF coupling this model already has). The
    residual, measured minus predicted (dp, dv, dpsi), is exponentially weighted with time constant
    ``residual_filter`` (0: raw): white sensor noise is averaged over ~2 tau / dt samples (tau =
    0.1 s, dt = 0.02 s: its std falls 3x) while a drift passes with a lag tau, so the rule fires on
    disturbances and model error rather than on measurement noise (residual evaluation as in fault
    detection: Gertler 1998, ch. 2); its noise gate (:class:`NoiseGates`) takes the filter's
    shrinking of the noise into account. At a trigger the prediction restarts from the old one
    moved by the filtered residual (the anchor), not from the raw measurement: a noisy start would
    stay in every later residual as an offset. The MPC planned from the raw measurement, so its
    plan is moved to the anchor as its double integrator moves under a start offset (dp, dv): by
    dp + dv t (compared as they were, the two differed by the sensor noise from the first step on
    and the rule re-fired at once: 94.9 % one-sample intervals on paper_wc2).

    The controller's diagnostics it reads (``info``) are per row, NaN where a row has none (a
    :class:`~auv_marl.policies.batch.PerAgentController`'s stacking): ``estimate`` (M, 3), the
    translational estimate taken as a body force, and ``plan_pos`` (M, K, 3), the plan's positions
    over ``horizon`` (a row without it, e.g. one on the MPC's fallback, compares its heading only)."""

    def __init__(
        self,
        rows: int,
        model: NominalModel,
        delta=0.05,
        horizon=4.0,
        min_interval=0.0,
        max_interval=math.inf,
        velocity_weight=0.5,
        heading_weight=1.0,
        heading_wn=4.0,
        residual_filter=0.1,
        noise_position=0.0,
        noise_attitude=0.0,
        noise_velocity=0.0,
        noise_rate=0.0,
        false_alarm=1e-3,
        dt=0.02,
        **safety,
    ):
        name = "PredictionErrorETM"

        def _col(k, v):
            try:
                return _rowcol(v, rows)
            except ValueError:
                raise ValueError(
                    f"{name}: {k} must be one value or one per row ({rows}), got shape {np.shape(v)}"
                ) from None

        col = {
            k: _col(k, v)
            for k, v in (
                ("delta", delta),
                ("horizon", horizon),
                ("min_interval", min_interval),
                ("max_interval", max_interval),
                ("velocity_weight", velocity_weight),
                ("heading_weight", heading_weight),
                ("heading_wn", heading_wn),
                ("residual_filter", residual_filter),
                ("noise_position", noise_position),
                ("noise_attitude", noise_attitude),
                ("noise_velocity", noise_velocity),
                ("noise_rate", noise_rate),
                ("false_alarm", false_alarm),
                ("dt", dt),
            )
        }
        fin = {k: np.isfinite(v) for k, v in col.items()}
        for k in ("delta", "horizon", "heading_wn", "dt"):
            _require(name, k, col[k], fin[k] & (col[k] > 0), "a finite number > 0")
        for k in ("velocity_weight", "heading_weight", "residual_filter", "min_interval"):
            _require(name, k, col[k], fin[k] & (col[k] >= 0), "a finite number >= 0")
        for k in ("noise_position", "noise_attitude", "noise_velocity", "noise_rate"):
            _require(name, k, col[k], fin[k] & (col[k] >= 0), "a finite standard deviation >= 0")
        fa = col["false_alarm"]
        _require(name, "false_alarm", fa, (fa > 0) & (fa < 1), "in (0, 1)")
        cap = np.minimum(col["max_interval"], col["horizon"])  # the horizon caps the heartbeat
        _require(name, "max_interval", col["max_interval"], col["max_interval"] > 0, "> 0")
        _require(
            name,
            "min_interval",
            col["min_interval"],
            col["min_interval"] <= cap,
            "<= max_interval and <= the horizon",
        )
        super().__init__(rows, col["min_interval"], cap, **safety)
        self.model = model
        self.delta, self.horizon, self.rf = col["delta"], col["horizon"], col["residual_filter"]
        self.vw, self.hw, self.heading_wn = col["velocity_weight"], col["heading_weight"], col["heading_wn"]
        # the filtered residual's noise: an EWMA of weight a = dt / tau passes a / (2 - a)
        # of a white noise's variance; (dp, dv, dpsi) against (position, velocity, attitude)
        a = np.where(self.rf > 0, np.minimum(1.0, col["dt"] / np.where(self.rf > 0, self.rf, 1.0)), 1.0)
        shrink = np.sqrt(a / (2.0 - a))
        pos, vel, att = col["noise_position"], col["noise_velocity"], col["noise_attitude"]
        sig = np.stack([pos, pos, pos, vel, vel, vel, att], axis=1) * shrink[:, None]
        self.gate = NoiseGates(sig, fa)  # the residual holds no rate component
        self._p = np.ascontiguousarray(np.broadcast_to(model.params, (rows, model.params.size)))
        self.x_pred = np.zeros((rows, 12))
        self.has_pred = np.zeros(rows, bool)
        self.res = np.zeros((rows, 7))
        self.tau = np.zeros((rows, 6))
        self.td = np.zeros((rows, 6))
        self.hs0 = np.zeros((rows, 2))
        self.psi_plan, self.r_plan = np.zeros(rows), np.zeros(rows)
        self.e_psi0, self.ed_psi0 = np.zeros(rows), np.zeros(rows)
        self.plan_t: np.ndarray | None = None  # (M, K) the plan's times, s since the trigger
        self.plan_p: np.ndarray | None = None  # (M, K, 3) its positions, moved to the anchor
        self.has_plan = np.zeros(rows, bool)

    def reset(self, rows) -> None:
        super().reset(rows)
        self.has_pred[rows] = False
        self.has_plan[rows] = False
        for a in (self.x_pred, self.res, self.tau, self.td):
            a[rows] = 0.0

    # ------------------------------------------------------------------ every step
    def decide(self, F, dt, info):
        # Every row with a prediction is past its first step, so TimedBatch gives it either _tick
        # (blocked, heartbeat, safety) or _event, and both begin by advancing the prediction and
        # filtering the residual: done here for all of them at once, with the
        # time since the trigger that TimedBatch.decide is about to set.
        idx = np.flatnonzero(self.has_pred)
        if idx.size:
            sel = slice(None) if idx.size == self.rows else idx  # (no copies when every row has one)
            self._advance(sel, idx.size, self.since[sel] + dt, dt)
            self._filter(F, sel, dt)
        return super().decide(F, dt, info)

    def _advance(self, idx, n, since, dt) -> None:
        """One nominal RK4 step of the predictions of the ``n`` rows ``idx`` under their held
        commands."""
        hs = np.zeros((n, 2))
        if self.model.heading_setpoint:  # the autopilot's set-point advances at its rate
            sp0, r_ff = self.hs0[idx, 0], self.hs0[idx, 1]
            hs[:, 0], hs[:, 1] = dynamics.wrap_angle(sp0 + r_ff * np.maximum(since - dt, 0.0)), r_ff
        out = np.empty((n, 12))
        p = self._p if n == self.rows else self._p[:n]  # every row holds the same nominal params
        dynamics.rk4_batch(self.x_pred[idx], self.tau[idx], hs, self.td[idx], np.zeros((n, 3)), p, dt, 1, out)
        self.x_pred[idx] = out

    def _filter(self, F, idx, dt) -> None:
        """The exponentially weighted residual, measured minus predicted (dp, dv, dpsi), of rows
        ``idx`` (the class docstring)."""
        xp = self.x_pred[idx]
        v_pred = np.einsum("mij,mj->mi", rotations(xp[:, 3:6]), xp[:, 6:9])
        raw = np.concatenate(
            [
                F["pos"][idx] - xp[:, :3],
                F["vel_ned"][idx] - v_pred,
                dynamics.wrap_angle(F["euler"][idx, 2] - xp[:, 5])[:, None],
            ],
            axis=1,
        )
        rf, old = self.rf[idx], self.res[idx]
        a = np.minimum(1.0, dt / np.where(rf > 0, rf, 1.0))
        self.res[idx] = np.where((rf > 0)[:, None], old + a[:, None] * (raw - old), raw)

    def prediction_error(self) -> np.ndarray:
        """(M,) measured state against the held-command prediction (the filtered residual)."""
        r = self.res
        dpsi = r[:, 6]
        return np.sqrt(
            np.einsum("mi,mi->m", r[:, :3], r[:, :3])
            + self.vw * np.einsum("mi,mi->m", r[:, 3:6], r[:, 3:6])
            + self.hw * dpsi * dpsi
        )

    def _plan_parts(self) -> tuple[np.ndarray, np.ndarray]:
        """(weighted squared heading part, squared position part) (M,) of the plan deviation."""
        tau = np.where(self.has_pred, self.since, 0.0)
        e0, ed0, wn = self.e_psi0, self.ed_psi0, self.heading_wn
        e_plan = (e0 + (ed0 + wn * e0) * tau) * np.exp(-wn * tau)  # the heading law's own response
        psi_plan = self.psi_plan + self.r_plan * tau + e_plan
        dpsi = dynamics.wrap_angle(self.x_pred[:, 5] - psi_plan)
        d2_heading = np.where(self.has_pred, self.hw * dpsi * dpsi, 0.0)
        d2_position = np.zeros(self.rows)
        use = self.has_pred & self.has_plan
        if use.any():
            i = np.flatnonzero(use)
            d = self.x_pred[i, :3] - _interp_rows(tau[i], self.plan_t[i], self.plan_p[i])
            d2_position[i] = np.einsum("mi,mi->m", d, d)
        return d2_heading, d2_position

    def _event(self, F, dt, info, rows):
        pe = self.prediction_error()
        margin = np.abs(pe - self.delta)
        over = pe > self.delta
        inconsistent, gm = self.gate.test(self.res)
        margin = np.where(over, np.minimum(margin, gm), margin)
        pred = over & inconsistent
        d2_heading, d2_position = self._plan_parts()
        plan = np.sqrt(d2_heading + d2_position)
        margin = np.where(pred, margin, np.minimum(margin, np.abs(plan - self.delta)))
        off = ~pred & (plan > self.delta)
        margin = np.where(off, np.minimum(margin, np.abs(d2_heading - d2_position)), margin)
        cause = np.where(
            pred,
            CAUSE_CODES["prediction_error"],
            np.where(d2_heading > d2_position, CAUSE_CODES["plan_heading"], CAUSE_CODES["plan_position"]),
        )
        return pred | off, cause.astype(np.int8), margin

    # ------------------------------------------------------------------ at a trigger
    def _on_trigger(self, F, command, info, rows) -> None:
        idx = np.flatnonzero(rows)
        if not idx.size:
            return
        x = np.concatenate([F["pos"], F["euler"], F["nu"]], axis=1)[idx]
        # restart the prediction from the old one moved by the filtered residual, not from the raw
        # measurement (the anchor: the class docstring)
        anchor = self.has_pred[idx] & (self.rf[idx] > 0)
        if anchor.any():
            j = idx[anchor]
            xp, res = self.x_pred[j], self.res[j]
            xa = x[anchor]
            xa[:, :3] = xp[:, :3] + res[:, :3]
            xa[:, 5] = xp[:, 5] + res[:, 6]
            v_ned = np.einsum("mij,mj->mi", rotations(xp[:, 3:6]), xp[:, 6:9]) + res[:, 3:6]
            xa[:, 6:9] = np.einsum("mji,mj->mi", rotations(xa[:, 3:6]), v_ned)
            x[anchor] = xa
        self.x_pred[idx] = x
        self.has_pred[idx] = True
        self.res[idx] = 0.0
        self.tau[idx] = tau6_rows(self.model, command[idx])
        hs0 = setpoint_inputs(self.model, command, F)
        if hs0 is not None:
            self.hs0[idx] = hs0[idx]
        self.td[idx] = 0.0
        est = info.get("estimate")
        if est is not None:
            est = np.asarray(est, float)[idx]
            has = np.all(np.isfinite(est), axis=1)
            if has.any():
                R = rotations(F["euler"][idx[has]])
                self.td[idx[has], :3] = self.model.m * np.einsum("mji,mj->mi", R, est[has])
        d = F.desired()
        self.psi_plan[idx], self.r_plan[idx] = d.psi[idx], d.r[idx]
        self.e_psi0[idx] = dynamics.wrap_angle(F["euler"][idx, 2] - d.psi[idx])
        self.ed_psi0[idx] = F["nu"][idx, 5] - d.r[idx]
        self.has_plan[idx] = False
        plan = info.get("plan_pos")
        if plan is None:
            return
        plan = np.asarray(plan, float)
        if plan.ndim != 3 or plan.shape[0] != self.rows or plan.shape[2] != 3:
            raise ValueError(f"PredictionErrorETM: plan_pos must be (rows, K, 3), got {plan.shape}")
        has = np.all(np.isfinite(plan[idx]), axis=(1, 2))
        if not has.any():
            return
        K = plan.shape[1]
        if self.plan_t is None or self.plan_t.shape[1] != K:
            held = self.has_plan & ~rows
            if held.any():
                raise ValueError(
                    f"PredictionErrorETM: plan_pos has {K} points, the plans held in rows "
                    f"{np.flatnonzero(held)[:8].tolist()} have {self.plan_t.shape[1]}"
                )
            self.plan_t, self.plan_p = np.zeros((self.rows, K)), np.zeros((self.rows, K, 3))
        j, xj = idx[has], x[has]
        # np.linspace(0, horizon, K) per row, as its arithmetic: k * (horizon / (K - 1)), the last
        # point the horizon itself
        times = np.arange(K, dtype=float)[None, :] * (self.horizon[j] / max(K - 1, 1))[:, None] + 0.0
        times[:, -1] = self.horizon[j]
        if K == 1:
            times[:, 0] = 0.0
        # the MPC planned from the raw measurement; moved to the anchor xj, as the double
        # integrator it plans on moves under a start offset (dp, dv): by dp + dv t
        dp = xj[:, :3] - F["pos"][j]
        dv = np.einsum("mij,mj->mi", rotations(xj[:, 3:6]), xj[:, 6:9]) - F["vel_ned"][j]
        self.plan_t[j] = times
        self.plan_p[j] = plan[j] + dp[:, None, :] + times[:, :, None] * dv[:, None, :]
        self.has_plan[j] = True


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp(x[m], xp[m], fp[m, :, i])`` for every row m and component i, by its arithmetic:
    x (M,), increasing xp (M, K), fp (M, K, 3) -> (M, 3) (the end values outside [xp_0, xp_K-1])."""
    M, K = xp.shape
    rows = np.arange(M)
    if K == 1:
        return fp[:, 0].copy()
    j = np.count_nonzero(xp <= x[:, None], axis=1) - 1  # xp[j] <= x < xp[j + 1]
    lo = np.clip(j, 0, K - 2)
    x0, x1 = xp[rows, lo], xp[rows, lo + 1]
    f0, f1 = fp[rows, lo], fp[rows, lo + 1]
    slope = (f1 - f0) / (x1 - x0)[:, None]
    out = slope * (x - x0)[:, None] + f0
    edge = np.clip(j, 0, K - 1)
    exact = (j < 0) | (j >= K - 1) | (x0 == x)
    return np.where(exact[:, None], fp[rows, edge], out)
