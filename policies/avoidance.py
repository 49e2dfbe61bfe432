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

from auv_marl.jit import kernel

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


def _rows(v, rows: int) -> np.ndarray:
    """A config value as (M,) float64 (one value for every row, or each row's)."""
    if isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (rows,) and v.flags.c_contiguous:
        return v  # a stacked config's column already (the common case: no copy per call)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(v, float), (rows,)))


def _slot_fields(F) -> tuple:
    """The observation fields the slot kernels read, in their argument order: the obstacle slots
    (relative centre, surface distance, valid), the neighbours' packets (position, velocity, age,
    valid) and the own position."""
    names = ("obs_rel", "obs_distance", "obs_valid", "nb_pos", "nb_vel", "nb_age", "nb_valid", "pos")
    return tuple(F[n] for n in names)


@kernel
def _apf_kernel(obs_rel, obs_dist, obs_valid, nb_pos, nb_vel, nb_age, nb_valid, pos, R, inf, gain, vmax, nb):
    """:func:`apf_velocities` row by row, each slot's arithmetic as the array form wrote it."""
    M, Ko = obs_dist.shape
    K = nb_age.shape[1]
    out = np.empty((M, 3))
    for m in range(M):
        v0 = v1 = v2 = 0.0
        for k in range(Ko):
            d = obs_dist[m, k] - R[m]
            if not (obs_valid[m, k] > 0.5 and d < inf[m]):
                continue
            r0, r1, r2 = obs_rel[m, k, 0], obs_rel[m, k, 1], obs_rel[m, k, 2]
            dist = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), 1e-9)
            d = max(d, 0.05)
            if d < inf[m]:
                mag = gain[m] * (1.0 / d - 1.0 / inf[m]) / (d * d)
                v0 += mag * (-r0 / dist)
                v1 += mag * (-r1 / dist)
                v2 += mag * (-r2 / dist)
        if nb:
            for k in range(K):
                if not nb_valid[m, k] > 0.5:
                    continue
                a = nb_age[m, k]
                r0 = pos[m, 0] - (nb_pos[m, k, 0] + nb_vel[m, k, 0] * a)
                r1 = pos[m, 1] - (nb_pos[m, k, 1] + nb_vel[m, k, 1] * a)
                r2 = pos[m, 2] - (nb_pos[m, k, 2] + nb_vel[m, k, 2] * a)
                dist = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
                d = max(dist - 2 * R[m], 0.05)
                if d < inf[m]:
                    den = max(dist, 1e-9)
                    mag = gain[m] * (1.0 / d - 1.0 / inf[m]) / (d * d)
                    v0 += mag * (r0 / den)
                    v1 += mag * (r1 / den)
                    v2 += mag * (r2 / den)
        norm = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if norm > vmax[m]:
            scale = vmax[m] / max(norm, 1e-300)
            v0, v1, v2 = v0 * scale, v1 * scale, v2 * scale
        out[m, 0], out[m, 1], out[m, 2] = v0, v1, v2
    return out


def apf_velocities(F, cfg) -> np.ndarray:
    """The total push (NED, m/s) (M, 3) from the obstacles and neighbours in each row's
    observation, capped at ``v_max``: each slot within the influence pushes k (1/d - 1/d0) / d^2
    along its outward normal (d the surface distance, at least 5 cm; a neighbour's from its last
    packet extrapolated over its age, its surface two radii from its centre)."""
    M = F.rows
    return _apf_kernel(
        *_slot_fields(F),
        _rows(cfg.vehicle_radius, M),
        _rows(cfg.influence, M),
        _rows(cfg.gain, M),
        _rows(cfg.v_max, M),
        bool(cfg.neighbours),
    )


@kernel
def _slots_kernel(obs_rel, obs_dist, obs_valid, nb_pos, nb_vel, nb_age, nb_valid, pos, R, margin, inf, nb):
    """:func:`_barrier_slots` row by row."""
    M, Ko = obs_dist.shape
    K = nb_age.shape[1] if nb else 0
    S = Ko + K
    n, h = np.zeros((M, S, 3)), np.zeros((M, S))
    vo, act = np.zeros((M, S, 3)), np.zeros((M, S), np.bool_)
    for m in range(M):
        for k in range(Ko):
            r0, r1, r2 = obs_rel[m, k, 0], obs_rel[m, k, 1], obs_rel[m, k, 2]
            dist = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            keep = obs_valid[m, k] > 0.5 and obs_dist[m, k] - R[m] < inf[m] and dist > 1e-9
            den = dist if keep else 1.0
            n[m, k, 0], n[m, k, 1], n[m, k, 2] = -r0 / den, -r1 / den, -r2 / den
            h[m, k] = obs_dist[m, k] - R[m] - margin[m]
            act[m, k] = keep
        for k in range(K):
            a = nb_age[m, k]
            v0, v1, v2 = nb_vel[m, k, 0], nb_vel[m, k, 1], nb_vel[m, k, 2]
            r0 = pos[m, 0] - (nb_pos[m, k, 0] + v0 * a)
            r1 = pos[m, 1] - (nb_pos[m, k, 1] + v1 * a)
            r2 = pos[m, 2] - (nb_pos[m, k, 2] + v2 * a)
            dist = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            hj = dist - 2 * R[m] - margin[m]
            on = nb_valid[m, k] > 0.5 and dist > 1e-9 and hj < inf[m]
            den = dist if on else 1.0
            s = Ko + k
            n[m, s, 0], n[m, s, 1], n[m, s, 2] = r0 / den, r1 / den, r2 / den
            vo[m, s, 0], vo[m, s, 1], vo[m, s, 2] = v0, v1, v2
            h[m, s] = hj
            act[m, s] = on
    return n, h, vo, act


def _barrier_slots(F, cfg):
    """Every slot's (outward normal (M, S, 3), barrier h (M, S) = clearance - margin, other body's
    velocity (M, S, 3), active (M, S): clearance below the influence), the obstacles then the
    neighbours (S = Ko + K; the neighbours' last packets extrapolated over their age); computed
    once per step for a config (memoised in ``F.cache``)."""
    key = ("barrier_slots", id(cfg))
    if key not in F.cache:
        M = F.rows
        F.cache[key] = _slots_kernel(
            *_slot_fields(F),
            _rows(cfg.vehicle_radius, M),
            _rows(cfg.barrier_margin, M),
            _rows(cfg.influence, M),
            bool(cfg.neighbours),
        )
    return F.cache[key]


@kernel
def _project_kernel(x, n, h, vo, act, rate, vel, second_order):
    """``x`` (M, 3) moved slot by slot onto each active slot's half-space (a sequential
    projection): first order n' (x - v_other) >= -alpha h, or second order (x an acceleration)
    n' x >= -2 alpha n' (v - v_other) - alpha^2 h."""
    M, S = h.shape
    out = x.copy()
    for m in range(M):
        a = rate[m]
        if not a > 0:
            continue
        x0, x1, x2 = out[m, 0], out[m, 1], out[m, 2]
        for k in range(S):
            if not act[m, k]:
                continue
            n0, n1, n2 = n[m, k, 0], n[m, k, 1], n[m, k, 2]
            if second_order:
                hd = (
                    n0 * (vel[m, 0] - vo[m, k, 0])
                    + n1 * (vel[m, 1] - vo[m, k, 1])
                    + n2 * (vel[m, 2] - vo[m, k, 2])
                )
                short = -2 * a * hd - a * a * h[m, k] - (n0 * x0 + n1 * x1 + n2 * x2)
            else:
                short = -a * h[m, k] - (
                    n0 * (x0 - vo[m, k, 0]) + n1 * (x1 - vo[m, k, 1]) + n2 * (x2 - vo[m, k, 2])
                )
            if short > 0:
                x0, x1, x2 = x0 + short * n0, x1 + short * n1, x2 + short * n2
        out[m, 0], out[m, 1], out[m, 2] = x0, x1, x2
    return out


def safety_filters(mu: np.ndarray, F, cfg) -> np.ndarray:
    """The virtual velocities ``mu`` (NED, (M, 3)) changed least, slot by slot, so that none closes
    on an obstacle or neighbour faster than alpha (``barrier_rate``) times the remaining
    clearance: n' (mu - v_other) >= -alpha h."""
    n, h, vo, act = _barrier_slots(F, cfg)
    x = np.ascontiguousarray(mu, dtype=float)
    return _project_kernel(x, n, h, vo, act, _rows(cfg.barrier_rate, F.rows), x, False)


def safety_filters_acceleration(u: np.ndarray, F, cfg) -> np.ndarray:
    """The NED accelerations ``u`` (M, 3) changed least, slot by slot, so that n' u >= -2 alpha
    h_dot - alpha^2 h for each obstacle and neighbour in range (h_dot from the measured velocity
    relative to the other body)."""
    n, h, vo, act = _barrier_slots(F, cfg)
    x = np.ascontiguousarray(u, dtype=float)
    return _project_kernel(x, n, h, vo, act, _rows(cfg.barrier_rate, F.rows), F["vel_ned"], True)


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
