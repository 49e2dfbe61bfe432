"""The MPC's configuration (:class:`MPCConfig`), its DARE terminal weight and the solvers'
shared constants."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

__all__ = ["MPCConfig", "terminal_weight", "HARD_PENALTY", "DAQP_STATUS"]

#: With ``slack_penalty <= 0`` the avoidance constraints are hard: the slacks get this penalty and
#: any slack left above 1e-6 in the solution is reported as infeasible.
HARD_PENALTY = 1e6

#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters), in Clarabel's words where they match.
DAQP_STATUS = {
    1: "Solved",
    2: "Solved (soft)",
    -1: "PrimalInfeasible",
    -2: "Cycling",
    -3: "DualInfeasible",
    -4: "MaxIterations",
    -5: "NonConvex",
    -6: "OverdeterminedInitialSet",
}


@dataclass(frozen=True)
class MPCConfig:
    horizon: int = 20
    """N, steps."""
    step: float = 0.2
    """h, s (20 x 0.2 s: the env's 4 s preview)."""
    q_pos: float = 4.0
    """Stage weight on position error, per m^2."""
    q_vel: float = 1.0
    """Stage weight on velocity error, per (m/s)^2."""
    r_acc: float = 1.0
    """Weight on the deviation of u from the reference acceleration, per (m/s^2)^2."""
    n_obstacles: int = 3
    """Obstacle slots in the QP (the nearest in the observation)."""
    n_neighbours: int = 2
    """Neighbour-separation slots."""
    obstacle_margin: float = 0.4
    """Clearance kept beyond obstacle radius + vehicle radius, m."""
    separation_margin: float = 0.6
    """Clearance kept between vehicle spheres, m."""
    slack_penalty: float = 500.0
    """Exact L1 penalty on the avoidance slacks, relative to the largest cost weight (rho =
    slack_penalty * max(q_pos, q_vel, r_acc): an exact penalty must exceed the constraint's
    multiplier, which grows with the weights); <= 0 makes those constraints hard."""
    force_fraction: float = 0.95
    """f: the QP keeps X, Y, Z within this fraction of the limits."""
    filter_wn: float = 1.5
    """Natural frequency of the critically damped command filter that smooths the desired point
    into the MPC's reference (0: no filter), rad/s."""
    qp_solver: str = "daqp"
    """``"daqp"``: the condensed QP (inputs and slacks only) by DAQP's dual active-set method, warm
    started from the previous solve's working set; ``"clarabel"``: the sparse QP by Clarabel's
    interior-point method with data updates. The two solve the same problem (tests hold both equal
    to the cvxpy statement); when DAQP fails the controller tries Clarabel before falling back."""
    use_estimator: bool = True
    """Compensate the RBFNN estimate of the unknown term."""
    heading_wn: float = 4.0
    """Shared heading law, rad/s."""
    heading_observer_wn: float = 3.0
    """Bandwidth of the heading law's yaw disturbance observer, rad/s (0: none)."""

    def __post_init__(self):
        if self.horizon < 1 or self.step <= 0:
            raise ValueError(
                f"MPCConfig: horizon >= 1 and step > 0 required, got {self.horizon}, {self.step}"
            )
        if min(self.q_pos, self.q_vel, self.r_acc) <= 0:
            raise ValueError("MPCConfig: q_pos, q_vel, r_acc must be > 0")
        if self.qp_solver not in ("daqp", "clarabel"):
            raise ValueError(f"MPCConfig.qp_solver: 'daqp' or 'clarabel', got {self.qp_solver!r}")
        if not 0 < self.force_fraction <= 1:
            raise ValueError(f"MPCConfig.force_fraction: must be in (0, 1], got {self.force_fraction}")


def terminal_weight(h: float, q_pos: float, q_vel: float, r: float) -> np.ndarray:
    """DARE solution for one axis of the discretised double integrator (2x2)."""
    A = np.array([[1.0, h], [0.0, 1.0]])
    B = np.array([[h * h / 2], [h]])
    return scipy.linalg.solve_discrete_are(A, B, np.diag([q_pos, q_vel]), np.array([[r]]))
