"""The plain reference: a PD formation controller with nominal-model feedforward, triggered every
step.

Desired motion: the leader tracks its reference; a follower tracks the leader's last packet,
extrapolated over its age, plus its formation offset (:meth:`auv_marl.policies.batch.Fields.desired`).
The desired NED acceleration a* = a_d + kp (p_d - p) + kd (v_d - v) is mapped to a body-frame force
through the *nominal* model, the heading follows the shared heading law, and the command is
normalised by the force limits.
"""

from __future__ import annotations

import numpy as np

from .common import HeadingLaws, NominalModel, body_forces, commands, nominal_intent

__all__ = ["PDBatch"]


class PDBatch:
    """PD on position/velocity with nominal-model feedforward, for M rows: natural frequency ``wn``
    (rad/s) and damping ``zeta`` per row, and the shared heading law's (``heading_wn``,
    ``heading_observer_wn``; :class:`~auv_marl.policies.common.HeadingLaws`)."""

    def __init__(
        self, model: NominalModel, rows: int, wn=0.8, zeta=1.0, heading_wn=4.0, heading_observer_wn=3.0
    ):
        self.model, self.rows = model, rows
        self.wn = np.broadcast_to(np.asarray(wn, float), (rows,)).copy()
        self.zeta = np.broadcast_to(np.asarray(zeta, float), (rows,)).copy()
        self.heading = HeadingLaws(model, rows, heading_wn, 1.0, heading_observer_wn)

    def reset(self, rows) -> None:
        self.heading.reset(rows)

    def observe(self, F, dt):
        return {"yaw_estimate": self.heading.observe(F, dt)}

    def compute(self, F, rows):
        d = F.desired()
        kp, kd = (self.wn**2)[:, None], (2 * self.zeta * self.wn)[:, None]
        a_star = d.a + kp * (d.p - F["pos"]) + kd * (d.v - F["vel_ned"])
        tau = body_forces(self.model, F, a_star)
        n_yaw = self.heading.command(F["euler"][:, 2], F["nu"][:, 5], d.psi, d.r)
        cmd = commands(self.model, tau, n_yaw)
        return cmd, {"valid_reference": d.valid, "saturated": np.any(np.abs(cmd) > 1, axis=1)}

    def intent(self, F, command, info) -> np.ndarray:
        """(M, 3) what the law intends (the ``commanded`` packet option): the nominal model's
        acceleration under the held command."""
        return nominal_intent(self.model, F, command)

    def commit(self, F, command, triggered) -> None:
        self.heading.commit(command)
