"""Artificial potential field for obstacles and neighbours, from each agent's own observation (M
rows at once: each function takes a :class:`~auv_marl.policies.batch.Fields` and an :class:`APF`
whose numeric fields are one value or one per row, :func:`~auv_marl.policies.batch.stack_params`).

Each obstacle (or neighbour) at surface distance d < d0 contributes the negative gradient of
U = k/2 (1/d - 1/d0)^2 (Khatib 1986), a velocity-like push along the outward normal of magnitude
k (1/d - 1/d0) / d^2, capped at ``v_max``. The backstepping laws add it to their virtual velocity
(the paper's obstacle-avoiding formation, after Wang et al. 2023 [17]).

A potential field alone is not enough when a formation slot lies inside an obstacle: the tracking
term grows with the error while the push is capped, and the vehicle is pulled in. So the virtual
velocity then passes a safety filter: for each obstacle (and neighbour) with barrier
h = surface distance - margin, the first-order control-barrier condition n' (mu - v_other) >= -alpha h
(Ames et al. 2017, "Control barrier function based quadratic programs for safety critical
systems", IEEE TAC 62(8)) is enforced by the least change of mu, one constraint at a time (exact for
one active constraint, a close approximation when a few are). The velocity filter alone does not
hold: the backstepping law's acceleration also carries -z1 (the first stage's error, metres when the
slot is inside an obstacle) and the second-stage error, so the final NED acceleration u passes the
second-order (exponential) barrier condition n' u >= -2 alpha h_dot - alpha^2 h (Nguyen & Sreenath
2016, "Exponential control barrier functions for enforcing high relative-degree safety-critical
constraints", ACC), with h_dot the measured closing velocity: critically damped approach to the
margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "APF",
    "apf_velocities",
    "obstacle_barrier_rows",
    "safety_filters",
    "safety_filters_acceleration",
]


@dataclass(frozen=True)
class APF:
    gain: float = 0.3
    """k, m^3/s."""
    influence: float = 2.0
    """d0, surface distance at which the field starts, m."""
    v_max: float = 0.6
    """Cap on the push, m/s."""
    vehicle_radius: float = 0.4
    """Own collision radius, m (neighbours count twice)."""
    neighbours: bool = True
    """Also repel from neighbours' last packets."""
    barrier_rate: float = 1.0
    """alpha of the safety filter, 1/s (0 disables the filter)."""
    barrier_margin: float = 0.2
    """Surface clearance the filter keeps, m."""


def _slot(v) -> np.ndarray | float:
    """A config value against (M, K) slot arrays: a per-row array as (M, 1), a scalar as it is."""
    v = np.asarray(v, float)
    return v[:, None] if v.ndim else float(v)


def _push_rows(d: np.ndarray, n: np.ndarray, mask: np.ndarray, cfg) -> np.ndarray:
    """The push of the slots of every row, summed: magnitude k (1/d - 1/d0) / d^2 within the
    influence d0 along the normal; d (M, K), n (M, K, 3), mask (M, K) of the slots that count."""
    d = np.maximum(d, 0.05)
    inf, gain = _slot(cfg.influence), _slot(cfg.gain)
    mag = np.where(mask & (d < inf), gain * (1.0 / d - 1.0 / inf) / d**2, 0.0)
    out = np.zeros((d.shape[0], 3))
    for k in range(d.shape[1]):  # slot by slot, over the valid ones
        out = out + np.where(mask[:, k, None], mag[:, k, None] * n[:, k], 0.0)
    return out


def _neighbour_rows(F, cfg):
    """(outward unit normal (M, K, 3), distance (M, K), velocity (M, K, 3), valid (M, K)) of the
    neighbours' extrapolated packets."""
    vj = F["nb_vel"]
    rel = F["pos"][:, None, :] - (F["nb_pos"] + vj * F["nb_age"][..., None])
    dist = np.linalg.norm(rel, axis=-1)
    n = rel / np.maximum(dist, 1e-9)[..., None]
    return n, dist, vj, F["nb_valid"] > 0.5


def apf_velocities(F, cfg) -> np.ndarray:
    """The total push (NED, m/s) (M, 3) from the obstacles and neighbours in each row's
    observation, capped at ``v_max``."""
    R = _slot(cfg.vehicle_radius)
    valid = (F["obs_valid"] > 0.5) & (F["obs_distance"] - R < _slot(cfg.influence))
    rel = F["obs_rel"]
    dist = np.linalg.norm(rel, axis=-1)
    n = -rel / np.maximum(dist, 1e-9)[..., None]
    v = np.zeros((F.rows, 3)) + _push_rows(F["obs_distance"] - R, n, valid, cfg)
    if cfg.neighbours:
        nn, nd, _, nv = _neighbour_rows(F, cfg)
        v = v + _push_rows(nd - 2 * R, nn, nv, cfg)
    norm = np.sqrt(np.einsum("mi,mi->m", v, v))
    v_max = np.asarray(cfg.v_max, float)
    scale = np.where(norm <= v_max, 1.0, v_max / np.maximum(norm, 1e-300))
    return np.where((norm <= v_max)[:, None], v, v * scale[:, None])


def _barrier_slots(F, cfg):
    """Every slot's (outward normal (M, S, 3), barrier h (M, S) = clearance - margin, other body's
    velocity (M, S, 3), active (M, S): clearance below the influence), the obstacles then the
    neighbours (S = Ko + K; the neighbours' last packets extrapolated over their age); computed
    once per step for a config (memoised in ``F.cache``)."""
    key = ("barrier_slots", id(cfg))
    if key in F.cache:
        return F.cache[key]
    R, margin, inf = _slot(cfg.vehicle_radius), _slot(cfg.barrier_margin), _slot(cfg.influence)
    valid = (F["obs_valid"] > 0.5) & (F["obs_distance"] - R < inf)
    rel = F["obs_rel"]
    dist = np.linalg.norm(rel, axis=-1)
    keep = valid & (dist > 1e-9)
    n = -rel / np.where(keep, dist, 1.0)[..., None]
    h = F["obs_distance"] - R - margin
    parts = [(n, h, np.zeros_like(n), keep)]
    if cfg.neighbours:
        vj = F["nb_vel"]
        relj = F["pos"][:, None, :] - (F["nb_pos"] + vj * F["nb_age"][..., None])
        dj = np.linalg.norm(relj, axis=-1)
        hj = dj - 2 * R - margin
        act = (F["nb_valid"] > 0.5) & (dj > 1e-9) & (hj < inf)
        nj = relj / np.where(act, dj, 1.0)[..., None]
        parts.append((nj, hj, vj, act))
    out = tuple(np.concatenate([p[i] for p in parts], axis=1) for i in range(4))
    F.cache[key] = out
    return out


def _dot(a, b):
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _project(x: np.ndarray, F, cfg, short_of) -> np.ndarray:
    """``x`` (M, 3) moved slot by slot onto each active slot's half-space, ``short_of(rows, n, h,
    v_other, x)`` the shortfall of rows ``rows`` (a sequential projection);
    only the rows with an active slot are worked on."""
    rate = np.broadcast_to(np.asarray(cfg.barrier_rate, float), (F.rows,))
    n, h, v_other, act = _barrier_slots(F, cfg)
    rows = np.flatnonzero(act.any(axis=1) & (rate > 0))
    x = np.array(x, dtype=float)
    if rows.size == 0:
        return x
    xs, ns, hs, vs, acts = x[rows], n[rows], h[rows], v_other[rows], act[rows]
    for k in range(ns.shape[1]):
        short = short_of(rows, ns[:, k], hs[:, k], vs[:, k], xs)
        fix = acts[:, k] & (short > 0)
        xs = np.where(fix[:, None], xs + short[:, None] * ns[:, k], xs)
    x[rows] = xs
    return x


def safety_filters(mu: np.ndarray, F, cfg) -> np.ndarray:
    """The virtual velocities ``mu`` (NED, (M, 3)) changed least, slot by slot, so that none closes
    on an obstacle or neighbour faster than alpha (``barrier_rate``) times the remaining
    clearance: n' (mu - v_other) >= -alpha h."""
    rate = np.broadcast_to(np.asarray(cfg.barrier_rate, float), (F.rows,))

    def short(rows, n, h, v_other, mu):
        return -rate[rows] * h - _dot(n, mu - v_other)

    return _project(mu, F, cfg, short)


def safety_filters_acceleration(u: np.ndarray, F, cfg) -> np.ndarray:
    """The NED accelerations ``u`` (M, 3) changed least, slot by slot, so that n' u >= -2 alpha
    h_dot - alpha^2 h for each obstacle and neighbour in range (h_dot from the measured velocity
    relative to the other body)."""
    a = np.broadcast_to(np.asarray(cfg.barrier_rate, float), (F.rows,))
    v = F["vel_ned"]

    def short(rows, n, h, v_other, u):
        ar = a[rows]
        return -2 * ar * _dot(n, v[rows] - v_other) - ar * ar * h - _dot(n, u)

    return _project(u, F, cfg, short)


def obstacle_barrier_rows(F, radius, margin, influence=math.inf):
    """Outward unit normals (M, Ko, 3) and barriers h = surface clearance - radius - margin (M, Ko)
    of the obstacle slots, and which count (M, Ko): valid, clearance below ``influence``, and a
    centre apart from the vehicle's (one that coincides has no normal)."""
    valid = (F["obs_valid"] > 0.5) & (F["obs_distance"] - radius < influence)
    rel = F["obs_rel"]
    dist = np.linalg.norm(rel, axis=-1)
    keep = valid & (dist > 1e-9)
    n = -rel / np.where(keep, dist, 1.0)[..., None]
    return n, F["obs_distance"] - radius - margin, keep
