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
