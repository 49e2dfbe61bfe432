"""The plain reference: a PD formation controller with model feedforward, triggered every step.

Desired motion: the leader tracks its reference; a follower tracks the leader's last packet,
extrapolated over its age with constant acceleration, plus its formation offset. The desired NED
acceleration a* = a_d + kp (p_d - p) + kd (v_d - v) is mapped to a body-frame force through the
*nominal* model (translational inertia, damping and restoring forces), the heading is held toward
the reference heading by a PD on psi, and the command is normalised by the force limits.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from auv_marl.dynamics import Rzyx, gvect, wrap_angle
from auv_marl.scenarios import Scenario
from auv_marl.vehicles import Vehicle

from .base import Controller, EventTriggered, Team
from .triggers import Periodic

__all__ = ["PDController", "desired_motion", "heading_command", "pd_team"]


def desired_motion(f: Mapping[str, np.ndarray]):
    """(p_d, v_d, a_d, psi_d, valid) for one agent from its observation fields: the reference for
    the leader, the leader's extrapolated packet plus the offset for a follower."""
    age = float(f["ref_age"]) if f["role"] < 0.5 else 0.0
    if f["ref_valid"] < 0.5:
        return f["pos"].astype(float), np.zeros(3), np.zeros(3), float(f["euler"][2]), False
    p0 = f["ref_pos"] + f["ref_vel"] * age + 0.5 * f["ref_acc"] * age * age
    v0 = f["ref_vel"] + f["ref_acc"] * age
    return (p0 + f["offset"]).astype(float), v0.astype(float), f["ref_acc"].astype(float), float(f["ref_psi"]), True


def heading_command(vehicle: Vehicle, psi, r, psi_d, wn: float = 1.0, zeta: float = 1.0) -> float:
    """Yaw moment N of the PD heading law every method shares: inertia-scaled PD on the wrapped
    heading error plus quadratic yaw-damping compensation."""
    jz = vehicle.M[5, 5]
    e = float(wrap_angle(psi_d - psi))
    return jz * (wn * wn * e - 2 * zeta * wn * r) + vehicle.quadratic_damping[5] * abs(r) * r + vehicle.linear_damping[5] * r


def body_force(vehicle: Vehicle, f: Mapping[str, np.ndarray], a_ned: np.ndarray) -> np.ndarray:
    """Body-frame X, Y, Z that give NED acceleration ``a_ned`` under the nominal model (translational
    inertia, Coriolis, damping, restoring forces)."""
    phi, theta, psi = (float(a) for a in f["euler"])
    nu = f["nu"].astype(float)
    v, w = nu[:3], nu[3:]
    R = Rzyx(phi, theta, psi)
    m = np.diag(vehicle.M)[:3]
    acc_b = R.T @ a_ned - np.cross(w, v)
    damping = np.asarray(vehicle.linear_damping[:3]) * v + np.asarray(vehicle.quadratic_damping[:3]) * np.abs(v) * v
    coriolis = np.cross(w, m * v)
    g = gvect(vehicle.weight, vehicle.buoyancy, theta, phi, vehicle.r_g, vehicle.r_b)[:3]
    return m * acc_b + coriolis + damping + g


class PDController(Controller):
    """PD on position/velocity with nominal-model feedforward; natural frequency ``wn`` (rad/s)."""

    def __init__(self, vehicle: Vehicle, wn: float = 0.8, zeta: float = 1.0, heading_wn: float = 1.0):
        self.vehicle, self.wn, self.zeta, self.heading_wn = vehicle, wn, zeta, heading_wn
        self.scale = np.asarray(vehicle.tau_max)[[0, 1, 2, 5]]

    def compute(self, f):
        p_d, v_d, a_d, psi_d, valid = desired_motion(f)
        kp, kd = self.wn**2, 2 * self.zeta * self.wn
        a_star = a_d + kp * (p_d - f["pos"]) + kd * (v_d - f["vel_ned"])
        X, Y, Z = body_force(self.vehicle, f, a_star)
        N = heading_command(self.vehicle, float(f["euler"][2]), float(f["nu"][5]), psi_d, self.heading_wn)
        cmd = np.array([X, Y, Z, N]) / self.scale
        return cmd, {"valid_reference": valid, "saturated": bool(np.any(np.abs(cmd) > 1))}


def pd_team(scenario: Scenario, layout, wn: float = 0.8) -> Team:
    """Every agent a PD controller on the nominal vehicle, triggered every step."""
    names = [f"auv_{i}" for i in range(scenario.n_agents)]
    return Team({a: EventTriggered(PDController(scenario.vehicle, wn), Periodic(1), layout, scenario.dt) for a in names})
