"""The paper's evaluation measures, as pure functions of a recorded trajectory.

Arrays follow the runner's record: time on axis 0, agent on axis 1 (``z1`` (T, N, 3), ``trig``
(T, N) bool, ...). Nothing here reads an environment.
"""

from __future__ import annotations

import numpy as np

from .dynamics import wrap_angle

__all__ = [
    "mse_components",
    "table2_row",
    "trigger_counts",
    "max_errors",
    "convergence_time",
    "inter_event_times",
    "control_energy",
    "clearance_stats",
    "transient_ise",
    "steady_rms",
    "wrap",
    "one_sample_share",
    "summary",
    "TRANSIENT_END",
]

TRANSIENT_END = 10.0
"""s: the start-up transient is t < TRANSIENT_END, the steady state t >= TRANSIENT_END. The paper's
MSE over the whole run is dominated by the start-up (> 99.9 % of etm_mpc's wc1 z1_x MSE comes from
the first 10 s), so the two are measured apart, each in its own units."""

Z1_NAMES = ("z1_x", "z1_y", "z1_z")
Z2_NAMES = ("z2_u", "z2_v", "z2_w")


def mse_components(z) -> np.ndarray:
    """Mean over time of the squared error, per agent and component: (T, N, 3) -> (N, 3)."""
    z = np.asarray(z, dtype=float)
    return np.mean(np.square(z), axis=0)


def table2_row(z1, z2) -> dict[str, dict[str, float]]:
    """The paper's Table 2 measures: per component, the MSE's maximum over agents ("MSE") and its
    mean over agents ("Average MSE")."""
    m = np.concatenate([mse_components(z1), mse_components(z2)], axis=1)  # (N, 6)
    names = Z1_NAMES + Z2_NAMES
    return {
        "max": {n: float(v) for n, v in zip(names, m.max(axis=0))},
        "mean": {n: float(v) for n, v in zip(names, m.mean(axis=0))},
    }


def trigger_counts(trig) -> np.ndarray:
    """Triggers per agent (the paper's Table 3), (T, N) -> (N,)."""
    return np.asarray(trig, dtype=bool).sum(axis=0)


def max_errors(z1, z2) -> tuple[float, float]:
    """Largest position error norm ‖z1‖ (m) and velocity error norm ‖z2‖ (m/s) over agents and time."""
    return float(np.linalg.norm(z1, axis=-1).max()), float(np.linalg.norm(z2, axis=-1).max())


def convergence_time(t, z1, tol: float) -> np.ndarray:
    """Per agent, the first time after which ‖z1‖ stays below ``tol`` to the end (inf if never;
    t[0] if always). t (T,), z1 (T, N, 3) -> (N,)."""
    t = np.asarray(t, dtype=float)
    e = np.linalg.norm(np.asarray(z1, dtype=float), axis=-1)
    above = e >= tol
    out = np.empty(e.shape[1])
    for i in range(e.shape[1]):
        idx = np.flatnonzero(above[:, i])
        if idx.size == 0:
            out[i] = t[0]
        elif idx[-1] == len(t) - 1:
            out[i] = np.inf
        else:
            out[i] = t[idx[-1] + 1]
    return out


def inter_event_times(t, trig) -> dict[str, np.ndarray]:
    """Per agent, the min, mean, median, 10th and 90th percentile of the time between consecutive
    events (``trig`` (T, N) bool at the times ``t``; nan with fewer than 2 events)."""
    t = np.asarray(t, dtype=float)
    trig = np.asarray(trig, dtype=bool)
    out = {k: np.full(trig.shape[1], np.nan) for k in ("min", "mean", "p10", "median", "p90")}
    for i in range(trig.shape[1]):
        ti = t[trig[:, i]]
        if ti.size >= 2:
            d = np.diff(ti)
            out["min"][i], out["mean"][i] = d.min(), d.mean()
            out["p10"][i], out["median"][i], out["p90"][i] = np.percentile(d, [10, 50, 90])
    return out


def wrap(a) -> np.ndarray:
    """Angles wrapped to [-pi, pi), as float64: :func:`auv_marl.dynamics.wrap_angle` of ``a`` cast
    to float."""
    return wrap_angle(np.asarray(a, dtype=float))


def transient_ise(t, z, dt: float, end: float = TRANSIENT_END) -> np.ndarray:
    """Per agent and component, the integral of the squared error over t < ``end`` (left Riemann
    sum on the samples): z (T, N, C) -> (N, C), in the error's unit squared times s."""
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    return np.sum(np.square(z[t < end - 1e-9]), axis=0) * dt


def steady_rms(t, z, start: float = TRANSIENT_END) -> np.ndarray:
    """Per agent and component, the RMS of the error over t >= ``start`` (nan if the episode ended
    before): z (T, N, ...) -> (N, ...), in the error's unit."""
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    tail = z[t >= start - 1e-9]
    if tail.shape[0] == 0:
        return np.full(z.shape[1:], np.nan)
    return np.sqrt(np.mean(np.square(tail), axis=0))


def one_sample_share(trig) -> np.ndarray:
    """Per agent, the share of inter-event intervals that are one sample long (a rule chattering
    at the sampling rate; nan with fewer than 2 triggers). trig (T, N) bool."""
    trig = np.asarray(trig, dtype=bool)
    out = np.full(trig.shape[1], np.nan)
    for i in range(trig.shape[1]):
        k = np.flatnonzero(trig[:, i])
        if k.size >= 2:
            out[i] = float(np.mean(np.diff(k) == 1))
    return out


def control_energy(tau, dt: float, tau_max=None) -> np.ndarray:
    """Per agent, integral of ‖tau‖^2 dt (normalised by tau_max per DOF when given). tau (T, N, m)."""
    tau = np.asarray(tau, dtype=float)
    if tau_max is not None:
        tau = tau / np.asarray(tau_max, dtype=float)
    return np.sum(np.square(tau), axis=(0, 2)) * dt


def clearance_stats(clearance, collided) -> dict[str, np.ndarray]:
    """Per agent: minimum clearance (m) and the number of steps spent in collision."""
    return {
        "min_clearance": np.min(np.asarray(clearance, dtype=float), axis=0),
        "collision_steps": np.asarray(collided, dtype=bool).sum(axis=0),
    }


def summary(
    t, z1, z2, trig, tau, clearance, collided, dt, tau_max=None, tol: float = 0.2, heading_error=None
) -> dict:
    """Every scalar measure of one episode in a JSON-friendly dict. ``heading_error`` (T, N), rad,
    wrapped: the agents' heading against the reference's (a quantity every rule is judged on, so
    that none wins by ignoring heading); without it the heading measures are nan."""
    t2 = table2_row(z1, z2)
    emax, vmax = max_errors(z1, z2)
    conv = convergence_time(t, z1, tol)
    iet = inter_event_times(t[: np.asarray(trig).shape[0]], trig)
    cs = clearance_stats(clearance, collided)
    counts = trigger_counts(trig)
    return {
        "mse_max": t2["max"],
        "mse_mean": t2["mean"],
        "mse_z1_per_agent": mse_components(z1).sum(axis=1).tolist(),
        "triggers": counts.tolist(),
        "trigger_fraction": (counts / max(np.asarray(trig).shape[0], 1)).tolist(),
        "max_position_error": emax,
        "max_velocity_error": vmax,
        "convergence_time": conv.tolist(),
        "convergence_tol": tol,
        "inter_event_min": iet["min"].tolist(),
        "inter_event_mean": iet["mean"].tolist(),
        "inter_event_p10": iet["p10"].tolist(),
        "inter_event_median": iet["median"].tolist(),
        "inter_event_p90": iet["p90"].tolist(),
        "control_energy": control_energy(tau, dt, tau_max).tolist(),
        "min_clearance": cs["min_clearance"].tolist(),
        "collision_steps": cs["collision_steps"].tolist(),
        "final_position_error": np.linalg.norm(np.asarray(z1)[-1], axis=-1).tolist(),
        "transient_end": TRANSIENT_END,
        "transient_ise_z1": transient_ise(t, z1, dt).tolist(),
        "transient_ise_z2": transient_ise(t, z2, dt).tolist(),
        "steady_rms_z1": steady_rms(t, z1).tolist(),
        "steady_rms_z2": steady_rms(t, z2).tolist(),
        "steady_rms_z1_norm": steady_rms(t, np.linalg.norm(z1, axis=-1)).tolist(),
        "steady_rms_z2_norm": steady_rms(t, np.linalg.norm(z2, axis=-1)).tolist(),
        "steady_rms_heading": (
            steady_rms(t, wrap(heading_error)) if heading_error is not None else np.full(len(counts), np.nan)
        ).tolist(),
        "transient_ise_heading": (
            transient_ise(t, wrap(heading_error)[..., None], dt)[:, 0]
            if heading_error is not None
            else np.full(len(counts), np.nan)
        ).tolist(),
        "inter_event_one_sample_share": one_sample_share(trig).tolist(),
    }


def minimum_time(
    distance: float, force: float, mass: float, d_lin: float, d_quad: float, dt: float = 1e-3
) -> float:
    """Least time to move ``distance`` (m) from rest to rest along one body axis under
    m v_dot = u - d_lin v - d_quad |v| v with |u| <= force: bang-bang (full thrust, then full
    reverse thrust), the switch found by bisection. The bound a convergence claim is judged against."""
    distance = abs(float(distance))
    if distance == 0:
        return 0.0

    def run(t_switch):
        x = v = t = 0.0
        while True:
            u = force if t < t_switch else -force
            a = (u - d_lin * v - d_quad * abs(v) * v) / mass
            v_new = v + a * dt
            if t >= t_switch and v_new <= 0:
                return x + v * dt * 0.5, t + dt
            x += 0.5 * (v + v_new) * dt
            v, t = v_new, t + dt
            if t > 1e4:
                return x, t

    lo, hi = 0.0, 1.0
    while run(hi)[0] < distance:
        hi *= 2
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if run(mid)[0] < distance:
            lo = mid
        else:
            hi = mid
    return run(hi)[1]
