"""The plain reference: a PD formation controller with nominal-model feedforward, triggered every
step.

Desired motion: the leader tracks its reference; a follower tracks the leader's last packet,
extrapolated over its age, plus its formation offset (:func:`auv_marl.policies.common.desired_motion`).
The desired NED acceleration a* = a_d + kp (p_d - p) + kd (v_d - v) is mapped to a body-frame force
through the *nominal* model, the heading follows the shared heading law, and the command is
normalised by the force limits.
"""

from __future__ import annotations

import numpy as np

from auv_marl.scenarios import Scenario

from .base import Controller, EventTriggered, Team
from .common import HeadingLaw, NominalModel, desired_motion
from .triggers import Periodic

__all__ = ["PDController", "pd_team"]


class PDController(Controller):
    """PD on position/velocity with nominal-model feedforward; natural frequency ``wn`` (rad/s)."""

    def __init__(
        self,
        model: NominalModel,
        wn: float = 0.8,
        zeta: float = 1.0,
        heading_wn: float = 4.0,
        heading_observer_wn: float = 3.0,
    ):
        self.model, self.wn, self.zeta, self.heading_wn = model, wn, zeta, heading_wn
        self.heading = HeadingLaw(model, heading_wn, 1.0, heading_observer_wn)

    def reset(self, rng) -> None:
        self.heading.reset()

    def observe(self, f, dt):
        return {"yaw_estimate": self.heading.observe(f, dt)}

    def compute(self, f):
        d = desired_motion(f)
        kp, kd = self.wn**2, 2 * self.zeta * self.wn
        a_star = d.a + kp * (d.p - f["pos"]) + kd * (d.v - f["vel_ned"])
        tau = self.model.body_force(f, a_star)
        n_yaw = self.heading.command(float(f["euler"][2]), float(f["nu"][5]), d.psi, d.r)
        cmd = self.model.command(tau, n_yaw)
        return cmd, {"valid_reference": d.valid, "saturated": bool(np.any(np.abs(cmd) > 1))}

    def commit(self, f, command, triggered) -> None:
        self.heading.commit(command)


def pd_team(scenario: Scenario, layout, wn: float = 0.8) -> Team:
    """Every agent a PD controller on the nominal vehicle, triggered every step."""
    model = NominalModel(scenario.vehicle)
    names = [f"auv_{i}" for i in range(scenario.n_agents)]
    return Team({a: EventTriggered(PDController(model, wn), Periodic(1), layout, scenario.dt) for a in names})
