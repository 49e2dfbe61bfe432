"""Artificial potential field for obstacles and neighbours, from an agent's own observation.

Each obstacle (or neighbour) at surface distance d < d0 contributes the negative gradient of
U = k/2 (1/d - 1/d0)^2 (Khatib 1986), a velocity-like push along the outward normal of magnitude
k (1/d - 1/d0) / d^2, capped at ``v_max``. The backstepping laws add it to their virtual velocity
(the paper's obstacle-avoiding formation, after Wang et al. 2023 [17]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

__all__ = ["APF", "apf_velocity"]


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
