"""Trigger rules: when an agent recomputes its command, updates its actuator and broadcasts.

Every rule triggers on the first step of an episode, never sooner than ``min_interval`` after its
last trigger (no Zeno behaviour: the inter-event time is bounded below by construction) and always
once ``max_interval`` has passed (a heartbeat, so neighbours keep hearing from it).

The event-triggered rules watch the agent's *error-system state* x~ = (p - p_d, v - v_d, psi - psi_d,
r - r_d), the state the controllers drive to the origin (:func:`auv_marl.policies.common.desired_motion`),
with e = x~(t_k) - x~(t) the change since the last trigger t_k and z = x~(t).

Every event-triggered rule also carries a safety event (:class:`_Timed`): it fires when the held
command lets the vehicle close on an obstacle faster than the barrier condition allows, since a
rule that watches tracking errors alone cannot see an obstacle coming.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .avoidance import obstacle_barriers
from .base import TriggerRule
from .common import NominalModel, desired_motion, rotation

__all__ = [
    "Periodic",
    "StaticETM",
    "DynamicETM",
    "PredictionErrorETM",
    "error_state",
    "barrier_violated",
    "CAUSES",
]

CAUSES = (
    "first",  # the first step of an episode
    "heartbeat",  # max_interval passed (or the prediction's horizon used up)
    "safety",  # the barrier condition on an obstacle
    "periodic",  # a time-triggered rule's schedule
    "prediction_error",  # measured state left the held-command prediction
    "plan_position",  # the prediction left the plan, by its position part
    "plan_heading",  # ... by its heading part
    "error_translation",  # an error-state event, the change in (p, v) the larger part of ||e||^2
    "error_heading",  # ... the change in (psi, r) the larger part
    "unspecified",  # a rule that does not say
    "learned",  # a learned trigger policy's decision (auv_marl.policies.rl)
)
"""Why a rule fired (``TriggerRule.cause``), as the runner records it per trigger."""


def error_state(f: Mapping[str, np.ndarray]) -> np.ndarray:
    """(p - p_d, v - v_d, psi - psi_d (wrapped), r - r_d): the error state of translation and heading
    (m, m/s, rad, rad/s weighted alike)."""
    d = desired_motion(f)
    e_psi = (float(f["euler"][2]) - d.psi + math.pi) % (2 * math.pi) - math.pi
    return np.concatenate(
        [
            np.asarray(f["pos"], float) - d.p,
            np.asarray(f["vel_ned"], float) - d.v,
            [e_psi, float(f["nu"][5]) - d.r],
        ]
    )


class _NoiseGate:
    """The noise-aware part of a rule: given the *nominal* sensor specification the controller is
    given (standard deviations of position, attitude, linear and angular velocity: like its nominal
    vehicle model, never the scenario's true noise, which a vehicle does not know), an event only
    counts when the watched vector is statistically inconsistent with that noise: r^T S^-1 r above
    the chi-square quantile at ``false_alarm`` (Gertler 1998, ch. 2: residual evaluation by a chi^2
    test). With a zero specification the gate is open and the rule's own threshold is the floor."""

    def __init__(self, sigmas: np.ndarray, false_alarm: float):
        from scipy.stats import chi2

        if not 0 < false_alarm < 1:
            raise ValueError(f"false_alarm: must be in (0, 1), got {false_alarm!r}")
        if np.any(np.asarray(sigmas) < 0):
            raise ValueError(f"nominal sensor standard deviations must be >= 0, got {sigmas}")
        sig = np.asarray(sigmas, float)
        self.active = bool(np.all(sig > 0))
        self.inv_var = 1.0 / np.where(sig > 0, sig, 1.0) ** 2
        self.quantile = float(chi2.ppf(1.0 - false_alarm, sig.size))

    def inconsistent(self, r: np.ndarray) -> bool:
        return (not self.active) or float(r * r @ self.inv_var) > self.quantile


def _weights(heading_weight: float) -> np.ndarray:
    """Weights of the error state's components: (p, v) 1, (psi, r) ``heading_weight`` (0 in heading
    set-point mode, where the vehicle's autopilot holds the heading onboard)."""
    if not (math.isfinite(heading_weight) and heading_weight >= 0):
        raise ValueError(f"heading_weight: must be a finite number >= 0, got {heading_weight!r}")
    return np.r_[np.ones(6), heading_weight, heading_weight]


def _error_gate(position, attitude, velocity, rate, false_alarm) -> _NoiseGate:
    """The gate of an error-state rule: e = x~(t_k) - x~(t) holds two measurements' noise."""
    sig = np.array([position] * 3 + [velocity] * 3 + [attitude, rate], float) * math.sqrt(2.0)
    return _NoiseGate(sig, false_alarm)


def _error_cause(e: np.ndarray) -> str:
    """An error-state event's cause: which part of ||e||^2 is the larger, (p, v) or (psi, r)."""
    return "error_heading" if float(e[6:] @ e[6:]) > float(e[:6] @ e[:6]) else "error_translation"


def barrier_violated(f: Mapping[str, np.ndarray], radius: float, rate: float, margin: float) -> bool:
    """Whether the agent closes on an obstacle in its observation faster than the first-order
    barrier condition allows: h_dot < -rate h, with h the surface clearance minus ``margin`` and
    h_dot the measured velocity along the obstacle's outward normal."""
    n, h = obstacle_barriers(f, radius, margin)
    return bool(np.any(n @ np.asarray(f["vel_ned"], float) < -rate * h))


class _Timed(TriggerRule):
    """Shared bookkeeping: first-step trigger, minimum and maximum inter-event times, and the
    safety event.

    The safety event (``safety_rate > 0``) fires whenever the held command lets the vehicle close on
    an obstacle faster than the barrier condition h_dot >= -safety_rate h allows
    (:func:`barrier_violated`): a rule that watches the tracking error alone holds a command while
    the vehicle drifts into an obstacle (measured: detm on ``obstacles`` held one for 1.2 s up to the
    collision). Every rule of the registry's methods has it, with the same rate and margin."""

    def __init__(
        self,
        min_interval: float = 0.0,
        max_interval: float = math.inf,
        safety_rate: float = 0.0,
        safety_margin: float = 0.2,
        radius: float = 0.4,
    ):
        if not (min_interval >= 0 and max_interval > 0 and max_interval >= min_interval):
            raise ValueError(
                f"{type(self).__name__}: need 0 <= min_interval <= max_interval, "
                f"got {min_interval}, {max_interval}"
            )
        if safety_rate < 0 or safety_margin < 0 or radius < 0:
            raise ValueError(f"{type(self).__name__}: need safety_rate, safety_margin, radius >= 0")
        self.min_interval, self.max_interval = float(min_interval), float(max_interval)
        self.safety_rate, self.safety_margin, self.radius = (
            float(safety_rate),
            float(safety_margin),
            float(radius),
        )

    def reset(self) -> None:
        self._since = math.inf

    def should_trigger(self, f, dt, info) -> bool:
        first = math.isinf(self._since)
        self._since = 0.0 if first else self._since + dt
        self.cause = None
        if first:
            self.cause = "first"
            return True
        if self._since + 1e-9 < self.min_interval:
            self._tick(f, dt, info)
            return False
        if self._since + 1e-9 >= self.max_interval:
            self._tick(f, dt, info)  # the prediction (and eta) must reach this step before a restart
            self.cause = "heartbeat"
            return True
        if self.safety_rate > 0 and barrier_violated(f, self.radius, self.safety_rate, self.safety_margin):
            self._tick(f, dt, info)
            self.cause = "safety"
            return True
        return self._event(f, dt, info)

    def triggered(self, f, command, info) -> None:
        self._since = 0.0
        self._on_trigger(f, command, info)

    def _tick(self, f, dt, info) -> None:
        """Keep internal variables running while the minimum interval blocks triggers."""

    def _event(self, f, dt, info) -> bool:
        raise NotImplementedError

    def _on_trigger(self, f, command, info) -> None:
        pass


class Periodic(TriggerRule):
    """Trigger every ``every`` control steps (``every=1``: time-triggered control)."""

    def __init__(self, every: int = 1):
        if int(every) != every or every < 1:
            raise ValueError(f"Periodic.every: must be a positive integer, got {every!r}")
        self.every = int(every)

    def reset(self) -> None:
        self._k = 0

    def should_trigger(self, f, dt, info) -> bool:
        trig = self._k % self.every == 0
        self.cause = ("first" if self._k == 0 else "periodic") if trig else None
        self._k += 1
        return trig


class _ErrorStateRule(_Timed):
    """What the error-state rules share: the weighted error state x~ (:func:`_weights`), its value
    at the last trigger, and the noise gate on e = x~(t_k) - x~(t) (:func:`_error_gate`)."""

    def __init__(
        self,
        min_interval: float,
        max_interval: float,
        noise_position: float = 0.0,
        noise_attitude: float = 0.0,
        noise_velocity: float = 0.0,
        noise_rate: float = 0.0,
        false_alarm: float = 1e-3,
        heading_weight: float = 1.0,
        **safety,
    ):
        super().__init__(min_interval, max_interval, **safety)
        self.gate = _error_gate(noise_position, noise_attitude, noise_velocity, noise_rate, false_alarm)
        self._w = _weights(heading_weight)

    def reset(self) -> None:
        super().reset()
        self._x_k = None

    def _state(self, f) -> tuple[np.ndarray, np.ndarray]:
        """(x~(t), e = x~(t_k) - x~(t)), weighted."""
        x = error_state(f) * self._w
        return x, self._x_k - x

    def _on_trigger(self, f, command, info) -> None:
        self._x_k = error_state(f) * self._w


class StaticETM(_ErrorStateRule):
    """Relative-threshold static rule: trigger when ||e|| >= sigma ||z|| + eps (sigma = 0: a
    fixed-threshold rule). Distributed: each agent decides from its own observation only. The
    noise and heading keywords: :class:`_ErrorStateRule`."""

    def __init__(
        self,
        sigma: float = 0.1,
        eps: float = 0.02,
        min_interval: float = 0.0,
        max_interval: float = 1.0,
        **kw,
    ):
        super().__init__(min_interval, max_interval, **kw)
        if sigma < 0 or eps < 0 or (sigma == 0 and eps == 0):
            raise ValueError(f"StaticETM: need sigma, eps >= 0, not both 0; got {sigma}, {eps}")
        self.sigma, self.eps = float(sigma), float(eps)

    def _event(self, f, dt, info) -> bool:
        x, e = self._state(f)
        fire = bool(math.sqrt(float(e @ e)) >= self.sigma * math.sqrt(float(x @ x)) + self.eps)
        fire = fire and self.gate.inconsistent(e)
        if fire:
            self.cause = _error_cause(e)
        return fire


class DynamicETM(_ErrorStateRule):
    """Girard (2015), "Dynamic triggering mechanisms for event-triggered control", IEEE TAC 60(7):
    an internal variable eta_dot = -lam eta + sigma ||z||^2 - ||e||^2 (integrated with the control
    period), trigger when eta + theta (sigma ||z||^2 - ||e||^2) <= 0. theta -> inf recovers the
    static rule ||e||^2 >= sigma ||z||^2; eta lets the agent wait longer while it has slack. A small
    absolute floor eps^2 keeps the rule from firing on measurement noise at the origin. The noise and
    heading keywords: :class:`_ErrorStateRule`."""

    def __init__(
        self,
        sigma: float = 0.1,
        lam: float = 1.0,
        theta: float = 1.0,
        eta0: float = 0.01,
        eps: float = 0.01,
        min_interval: float = 0.0,
        max_interval: float = 1.0,
        **kw,
    ):
        super().__init__(min_interval, max_interval, **kw)
        if sigma <= 0 or lam <= 0 or theta <= 0 or eta0 < 0 or eps < 0:
            raise ValueError(
                f"DynamicETM: need sigma, lam, theta > 0 and eta0, eps >= 0; got {sigma}, {lam}, "
                f"{theta}, {eta0}, {eps}"
            )
        self.sigma, self.lam, self.theta, self.eta0, self.eps = map(float, (sigma, lam, theta, eta0, eps))

    def reset(self) -> None:
        super().reset()
        self.eta = self.eta0

    def _margin(self, x, e) -> float:
        return self.sigma * float(x @ x) + self.eps**2 - float(e @ e)

    def _tick(self, f, dt, info) -> None:
        if self._x_k is not None:
            self.eta = max(self.eta + dt * (-self.lam * self.eta + self._margin(*self._state(f))), 0.0)

    def _event(self, f, dt, info) -> bool:
        x, e = self._state(f)  # once per step
        m = self._margin(x, e)
        fire = self.eta + self.theta * m <= 0.0 and self.gate.inconsistent(e)
        if not fire:
            self.eta = max(self.eta + dt * (-self.lam * self.eta + m), 0.0)
        else:
            self.cause = _error_cause(e)
        return bool(fire)


class PredictionErrorETM(_Timed):
    """For MPC: trigger when the measured state leaves the one predicted by the nominal model
    under the held command since the last trigger by more than ``delta`` (a disturbance or model
    error acts), when that prediction leaves the MPC's own plan by more than ``delta`` (the plan no
    longer wants the held command: the MPC does not model the hold, so this is what re-solves on
    schedule; the plan's heading is the desired heading at the trigger advanced at the desired
    rate, so a held yaw moment that turns the vehicle away re-solves), or when the plan's horizon is
    used up. The prediction runs the nominal 6-DOF model (the controller's estimate of the unknown
    translational term added as a body-frame force; not the heading law's yaw estimate, which is
    taken against the yaw axis alone and holds the 6-DOF coupling this model already has) with the
    same RK4 kernel as the env. Distances: ``sqrt(‖dp‖^2 + w_v ‖dv‖^2 + w_psi dpsi^2)``."""

    def __init__(
        self,
        model: NominalModel,
        delta: float = 0.05,
        horizon: float = 4.0,
        min_interval: float = 0.0,
        max_interval: float = math.inf,
        velocity_weight: float = 0.5,
        heading_weight: float = 1.0,
        heading_wn: float = 4.0,
        residual_filter: float = 0.1,
        noise_position: float = 0.0,
        noise_attitude: float = 0.0,
        noise_velocity: float = 0.0,
        noise_rate: float = 0.0,
        false_alarm: float = 1e-3,
        dt: float = 0.02,
        **safety,
    ):
        super().__init__(min_interval, min(max_interval, horizon), **safety)
        # the filtered residual's noise: an EWMA with weight a = dt / tau passes a / (2 - a) of a
        # white noise's variance; (dp, dv, dpsi) against (position, velocity, attitude) noise
        a = 1.0 if residual_filter <= 0 else min(1.0, dt / residual_filter)
        shrink = math.sqrt(a / (2.0 - a))
        sig = np.array([noise_position] * 3 + [noise_velocity] * 3 + [noise_attitude], float) * shrink
        self.gate = _NoiseGate(sig, false_alarm)
        del noise_rate  # the residual holds no rate component
        if delta <= 0 or horizon <= 0 or residual_filter < 0:
            raise ValueError(
                f"PredictionErrorETM: need delta > 0, horizon > 0, residual_filter >= 0; "
                f"got {delta}, {horizon}, {residual_filter}"
            )
        self.model, self.delta, self.horizon = model, float(delta), float(horizon)
        self.residual_filter = float(residual_filter)
        self.vw, self.hw, self.heading_wn = float(velocity_weight), float(heading_weight), float(heading_wn)

    def reset(self) -> None:
        super().reset()
        self._x_pred = None
        self._res = np.zeros(7)
        self._tau = np.zeros(6)
        self._td = np.zeros(6)
        self._plan = None
        self._hs0 = None

    def _advance(self, dt) -> None:
        if self._x_pred is not None:
            hs = None
            if self._hs0 is not None:  # set-point mode: the autopilot's set-point advances at its rate
                sp0, r_ff = self._hs0
                sp = sp0 + r_ff * max(self._since - dt, 0.0)
                hs = ((sp + math.pi) % (2 * math.pi) - math.pi, r_ff)
            self._x_pred = self.model.propagate(self._x_pred, self._tau, dt, self._td, hs)

    def _tick(self, f, dt, info) -> None:
        self._advance(dt)
        if self._x_pred is not None:
            self._filter(f, dt)

    def _residual(self, f) -> np.ndarray:
        """Measured minus predicted (dp, dv, dpsi), (7,)."""
        xp = self._x_pred
        dp = np.asarray(f["pos"], float) - xp[:3]
        dv = np.asarray(f["vel_ned"], float) - rotation(xp[3], xp[4], xp[5]) @ xp[6:9]
        dpsi = (float(f["euler"][2]) - xp[5] + math.pi) % (2 * math.pi) - math.pi
        return np.concatenate([dp, dv, [dpsi]])

    def _norm(self, res) -> float:
        dp, dv, dpsi = res[:3], res[3:6], res[6]
        return math.sqrt(float(dp @ dp) + self.vw * float(dv @ dv) + self.hw * dpsi * dpsi)

    def _filter(self, f, dt) -> None:
        """Exponentially weighted residual (time constant ``residual_filter``): white sensor noise
        is averaged over ~2 tau / dt samples (tau = 0.1 s, dt = 0.02 s: its std falls 3x) while a
        drift passes with a lag tau, so the rule fires on disturbances and model error rather than
        on measurement noise (residual evaluation as in fault detection: Gertler 1998, "Fault
        Detection and Diagnosis in Engineering Systems", ch. 2)."""
        res = self._residual(f)
        if self.residual_filter <= 0:
            self._res = res
        else:
            a = min(1.0, dt / self.residual_filter)
            self._res = self._res + a * (res - self._res)

    def prediction_error(self, f=None) -> float:
        """Measured state against the held-command prediction (the filtered residual)."""
        return self._norm(self._res)

    def plan_deviation(self) -> float:
        """Held-command prediction against the plan: the MPC's planned positions (when it made
        one) and the heading the heading law plans, psi_d(t_k) + r_d (t - t_k) plus the heading
        error decaying as the law's critically damped response at ``heading_wn``."""
        d2_heading, d2_position = self._plan_parts()
        return math.sqrt(d2_heading + d2_position)

    def _plan_parts(self) -> tuple[float, float]:
        """(weighted squared heading part, squared position part) of the plan deviation."""
        if self._x_pred is None:
            return 0.0, 0.0
        tau = self._since
        e0, ed0, wn = self._e_psi0, self._ed_psi0, self.heading_wn
        e_plan = (e0 + (ed0 + wn * e0) * tau) * math.exp(-wn * tau)  # the heading law's own response
        psi_plan = self._psi_plan + self._r_plan * tau + e_plan
        dpsi = (self._x_pred[5] - psi_plan + math.pi) % (2 * math.pi) - math.pi
        d2_heading, d2_position = self.hw * dpsi * dpsi, 0.0
        if self._plan is not None:
            times, pos = self._plan
            p = np.array([np.interp(self._since, times, pos[:, i]) for i in range(3)])
            d = self._x_pred[:3] - p
            d2_position = float(d @ d)
        return d2_heading, d2_position

    def _event(self, f, dt, info) -> bool:
        self._advance(dt)
        self._filter(f, dt)
        if self.prediction_error() > self.delta and self.gate.inconsistent(self._res):
            self.cause = "prediction_error"
            return True
        d2_heading, d2_position = self._plan_parts()
        if math.sqrt(d2_heading + d2_position) > self.delta:
            self.cause = "plan_heading" if d2_heading > d2_position else "plan_position"
            return True
        return False

    def _on_trigger(self, f, command, info) -> None:
        x = NominalModel.state(f)
        if self._x_pred is not None and self.residual_filter > 0:
            # restart the prediction from the old one moved by the filtered residual, not from the
            # raw measurement: a noisy start would stay in every later residual as an offset
            xp, res = self._x_pred, self._res
            x[:3] = xp[:3] + res[:3]
            x[5] = xp[5] + res[6]
            v_ned = rotation(xp[3], xp[4], xp[5]) @ xp[6:9] + res[3:6]
            x[6:9] = rotation(x[3], x[4], x[5]).T @ v_ned
        self._x_pred = x
        self._res = np.zeros(7)
        self._tau = self.model.tau6(command)
        self._hs0 = self.model.setpoint_input(command, f)
        est = info.get("estimate")
        self._td = np.zeros(6)
        if est is not None:
            R = rotation(*[float(a) for a in f["euler"]])
            self._td[:3] = self.model.m * (R.T @ np.asarray(est, float))
        d = desired_motion(f)
        self._psi_plan, self._r_plan = d.psi, d.r
        self._e_psi0 = (float(f["euler"][2]) - d.psi + math.pi) % (2 * math.pi) - math.pi
        self._ed_psi0 = float(f["nu"][5]) - d.r
        plan = info.get("plan_pos")
        if plan is not None:
            times = np.linspace(0.0, self.horizon, np.shape(plan)[0])
            # The MPC planned from the raw measurement; the prediction restarts from the filtered
            # anchor x. Compared as they are, the two differ by the sensor noise from the first
            # step on and the rule re-fires at once (94.9 % one-sample intervals on paper_wc2).
            # Moved to the anchor: under the MPC's own model (a double integrator per axis under
            # the same inputs) a start offset (dp, dv) shifts the plan by exactly dp + dv t.
            dp = x[:3] - np.asarray(f["pos"], float)
            dv = rotation(x[3], x[4], x[5]) @ x[6:9] - np.asarray(f["vel_ned"], float)
            self._plan = (times, np.asarray(plan, float) + dp + times[:, None] * dv)
        else:
            self._plan = None
