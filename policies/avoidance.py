"""Artificial potential field for obstacles and neighbours, from an agent's own observation.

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
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["APF", "apf_velocity", "obstacle_barriers", "safety_filter", "safety_filter_acceleration"]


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


def _push(d, n, cfg: APF):
    d = np.maximum(d, 0.05)
    mag = np.where(d < cfg.influence, cfg.gain * (1.0 / d - 1.0 / cfg.influence) / d**2, 0.0)
    return (mag[:, None] * n).sum(0)


def apf_velocity(f: Mapping[str, np.ndarray], cfg: APF) -> np.ndarray:
    """The total push (NED, m/s) from the obstacles and neighbours in the observation."""
    v = np.zeros(3)
    valid = (f["obs_valid"] > 0.5) & (f["obs_distance"] - cfg.vehicle_radius < cfg.influence)
    if valid.any():
        rel = f["obs_rel"][valid]  # centre - own (cylinders: horizontal)
        dist = np.linalg.norm(rel, axis=-1)
        n = -rel / np.maximum(dist, 1e-9)[:, None]
        d = f["obs_distance"][valid] - cfg.vehicle_radius
        v += _push(d, n, cfg)
    if cfg.neighbours:
        nv = f["nb_valid"] > 0.5
        if nv.any():
            p = f["nb_pos"][nv] + f["nb_vel"][nv] * f["nb_age"][nv][:, None]
            rel = np.asarray(f["pos"], float) - p
            dist = np.linalg.norm(rel, axis=-1)
            n = rel / np.maximum(dist, 1e-9)[:, None]
            v += _push(dist - 2 * cfg.vehicle_radius, n, cfg)
    norm = math.sqrt(float(v @ v))
    return v if norm <= cfg.v_max else v * (cfg.v_max / norm)


def safety_filter(mu: np.ndarray, f: Mapping[str, np.ndarray], cfg: APF) -> np.ndarray:
    """The virtual velocity ``mu`` (NED) changed least so that it closes on no obstacle or
    neighbour faster than alpha times the remaining clearance."""
    if cfg.barrier_rate <= 0:
        return mu
    mu = np.array(mu, dtype=float)
    rows = _barrier_rows(f, cfg)
    for n, h, v_other in rows:
        short = -cfg.barrier_rate * h - float(n @ (mu - v_other))
        if short > 0:
            mu = mu + short * n
    return mu


def obstacle_barriers(
    f: Mapping[str, np.ndarray], radius: float, margin: float, influence: float = math.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normals (k, 3) and barriers h = surface clearance - radius - margin (k,) of the
    valid obstacles in the observation whose clearance is below ``influence`` (an obstacle whose
    centre coincides with the vehicle's has no normal and is left out)."""
    valid = (f["obs_valid"] > 0.5) & (f["obs_distance"] - radius < influence)
    rel = np.asarray(f["obs_rel"], float)[valid]  # centre - own (cylinders: horizontal)
    dist = np.linalg.norm(rel, axis=-1)
    keep = dist > 1e-9
    n = -rel[keep] / dist[keep, None]
    h = np.asarray(f["obs_distance"], float)[valid][keep] - radius - margin
    return n, h


def _barrier_rows(f, cfg: APF):
    """(outward normal, h, velocity of the other body) for the obstacles and neighbours in range."""
    normals, hs = obstacle_barriers(f, cfg.vehicle_radius, cfg.barrier_margin, cfg.influence)
    rows = [(n, float(h), np.zeros(3)) for n, h in zip(normals, hs)]
    if cfg.neighbours:
        for j in np.flatnonzero(f["nb_valid"] > 0.5):
            vj = np.asarray(f["nb_vel"][j], float)
            rel = np.asarray(f["pos"], float) - (f["nb_pos"][j] + vj * f["nb_age"][j])
            dist = float(np.linalg.norm(rel))
            h = dist - 2 * cfg.vehicle_radius - cfg.barrier_margin
            if dist > 1e-9 and h < cfg.influence:
                rows.append((rel / dist, h, vj))
    return rows


def safety_filter_acceleration(u: np.ndarray, f: Mapping[str, np.ndarray], cfg: APF) -> np.ndarray:
    """The NED acceleration ``u`` changed least so that n' u >= -2 alpha h_dot - alpha^2 h for each
    obstacle and neighbour in range (h_dot from the measured velocity relative to the other body)."""
    if cfg.barrier_rate <= 0:
        return u
    a = cfg.barrier_rate
    u = np.array(u, dtype=float)
    v = np.asarray(f["vel_ned"], float)
    for n, h, v_other in _barrier_rows(f, cfg):
        h_dot = float(n @ (v - v_other))
        short = -2 * a * h_dot - a * a * h - float(n @ u)
        if short > 0:
            u = u + short * n
    return u


# ====================================================================== batched (M rows at once)
def _slot(v) -> np.ndarray | float:
    """A config value against (M, K) slot arrays: a per-row array as (M, 1), a scalar as it is."""
    v = np.asarray(v, float)
    return v[:, None] if v.ndim else float(v)


def _push_rows(d: np.ndarray, n: np.ndarray, mask: np.ndarray, cfg) -> np.ndarray:
    """:func:`_push` for every row: d (M, K), n (M, K, 3), mask (M, K) of the slots that count."""
    d = np.maximum(d, 0.05)
    inf, gain = _slot(cfg.influence), _slot(cfg.gain)
    mag = np.where(mask & (d < inf), gain * (1.0 / d - 1.0 / inf) / d**2, 0.0)
    out = np.zeros((d.shape[0], 3))
    for k in range(d.shape[1]):  # slot by slot, as the per-agent sum over the valid ones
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
    """:func:`apf_velocity` for every row (M, 3); ``cfg`` an :class:`APF` (per-row arrays where
    stacked)."""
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
    """Every slot's (outward normal (M, S, 3), h (M, S), other body's velocity (M, S, 3), active
    (M, S)) in :func:`_barrier_rows`'s order, the obstacles then the neighbours (S = Ko + K);
    computed once per step for a config (memoised in ``F.cache``)."""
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
    v_other, x)`` the shortfall of rows ``rows`` (the per-agent filters' sequential projection);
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
    """:func:`safety_filter` for every row: ``mu`` (M, 3) changed least, slot by slot."""
    rate = np.broadcast_to(np.asarray(cfg.barrier_rate, float), (F.rows,))

    def short(rows, n, h, v_other, mu):
        return -rate[rows] * h - _dot(n, mu - v_other)

    return _project(mu, F, cfg, short)


def safety_filters_acceleration(u: np.ndarray, F, cfg) -> np.ndarray:
    """:func:`safety_filter_acceleration` for every row: ``u`` (M, 3) changed least, slot by slot."""
    a = np.broadcast_to(np.asarray(cfg.barrier_rate, float), (F.rows,))
    v = F["vel_ned"]

    def short(rows, n, h, v_other, u):
        ar = a[rows]
        return -2 * ar * _dot(n, v[rows] - v_other) - ar * ar * h - _dot(n, u)

    return _project(u, F, cfg, short)


def obstacle_barrier_rows(F, radius, margin, influence=math.inf):
    """:func:`obstacle_barriers` for every row: outward normals (M, Ko, 3), barriers (M, Ko) and
    which slots count (M, Ko)."""
    valid = (F["obs_valid"] > 0.5) & (F["obs_distance"] - radius < influence)
    rel = F["obs_rel"]
    dist = np.linalg.norm(rel, axis=-1)
    keep = valid & (dist > 1e-9)
    n = -rel / np.where(keep, dist, 1.0)[..., None]
    return n, F["obs_distance"] - radius - margin, keep
