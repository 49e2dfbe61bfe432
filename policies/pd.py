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


class PDBatch:
    """:class:`PDController` for M rows, gains per row (``wn``, ``zeta``, the heading law's)."""

    def __init__(
        self, model: NominalModel, rows: int, wn=0.8, zeta=1.0, heading_wn=4.0, heading_observer_wn=3.0
    ):
        from .common import HeadingLaws

        self.model, self.rows = model, rows
        self.wn = np.broadcast_to(np.asarray(wn, float), (rows,)).copy()
        self.zeta = np.broadcast_to(np.asarray(zeta, float), (rows,)).copy()
        self.heading = HeadingLaws(model, rows, heading_wn, 1.0, heading_observer_wn)

    def reset(self, rows) -> None:
        self.heading.reset(rows)

    def observe(self, F, dt):
        return {"yaw_estimate": self.heading.observe(F, dt)}

    def compute(self, F, rows):
        from .common import body_forces, commands

        d = F.desired()
        kp, kd = (self.wn**2)[:, None], (2 * self.zeta * self.wn)[:, None]
        a_star = d.a + kp * (d.p - F["pos"]) + kd * (d.v - F["vel_ned"])
        tau = body_forces(self.model, F, a_star)
        n_yaw = self.heading.command(F["euler"][:, 2], F["nu"][:, 5], d.psi, d.r)
        cmd = commands(self.model, tau, n_yaw)
        return cmd, {"valid_reference": d.valid, "saturated": np.any(np.abs(cmd) > 1, axis=1)}

    def commit(self, F, command, triggered) -> None:
        self.heading.commit(command)
