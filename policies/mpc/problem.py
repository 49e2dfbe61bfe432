"""The MPC's QP, stated once per solver: the readable cvxpy statement
(:meth:`MPCProblem.cvxpy_problem`), the sparse QP for Clarabel (:class:`~.sparse.SparseQP`) and the
condensed QP for DAQP (:class:`~.condensed.CondensedQP`), over one variable index
(:class:`~.index.VariableIndex`); the tests hold the three solutions equal."""

from __future__ import annotations

import numpy as np

from .condensed import CondensedQP
from .config import HARD_PENALTY, MPCConfig, terminal_weight
from .index import QPData, Solution, VariableIndex
from .sparse import SparseQP

__all__ = ["MPCProblem"]


class MPCProblem:
    """One config's QP: cost weights, the DARE terminal weight and the slack penalty shared by
    both formulations; :meth:`solve_daqp_prepared` (the default solver, on a row's data the
    condensed QP prepares for many rows at once), :meth:`data` + :meth:`solve` (Clarabel) and the
    condensed QP's ``unconstrained_rows`` / ``feasible_rows`` (the shortcut). :meth:`solve_daqp`,
    :meth:`unconstrained` and :meth:`feasible` are the same for one problem's :class:`QPData`."""

    def __init__(self, cfg: MPCConfig):
        self.cfg = cfg
        self.N, self.h = cfg.horizon, cfg.step
        self.ns = cfg.n_obstacles + cfg.n_neighbours
        self.index = VariableIndex(self.N, self.ns)
        self.nz = self.index.nz
        self.Pf = terminal_weight(self.h, cfg.q_pos, cfg.q_vel, cfg.r_acc)
        wmax = max(cfg.q_pos, cfg.q_vel, cfg.r_acc)
        self.rho = cfg.slack_penalty * wmax if cfg.slack_penalty > 0 else HARD_PENALTY * wmax
        self.rho_q = wmax
        """Quadratic weight on the slacks (cost 0.5 rho_q s^2): it makes the QP strictly convex, as
        an active-set method needs; the penalty stays exact (a slack is zero whenever the
        constraint's multiplier is below rho)."""
        self.sparse = SparseQP(cfg, self.index, self.Pf, self.rho, self.rho_q)
        self.condensed = CondensedQP(cfg, self.index, self.Pf, self.rho, self.rho_q)

    def data(self, qp: QPData):
        """q, b and A's values of the sparse QP for one solve (:meth:`SparseQP.data`)."""
        return self.sparse.data(qp)

    def solve(self, q, b, Avals):
        """The sparse QP by Clarabel: (z, status string, iterations, solve seconds)."""
        return self.sparse.solve(q, b, Avals)

    def solve_daqp(self, qp: QPData) -> Solution:
        """The condensed QP by DAQP (:meth:`CondensedQP.solve`)."""
        return self.condensed.solve(qp)

    def solve_daqp_prepared(self, f, A, bu, bl, p_free, v_free) -> Solution:
        """The condensed QP by DAQP from one row's prepared data (:meth:`CondensedQP.qp_rows`,
        :meth:`CondensedQP.solve_prepared`): the batched MPC's per-row solve."""
        return self.condensed.solve_prepared(f, A, bu, bl, p_free, v_free)

    def unconstrained(self, p0, v0, pr, vr, ar):
        """The minimiser without inequality constraints: u (N,3), p (N,3), v (N,3)."""
        return self.condensed.unconstrained(p0, v0, pr, vr, ar)

    def feasible(self, u, p, qp: QPData, tol=1e-9) -> bool:
        """Whether (u, p, s = 0) satisfies every inequality."""
        return self.condensed.feasible(u, p, qp, tol)

    def hard_constraints(self) -> bool:
        return self.cfg.slack_penalty <= 0

    # ------------------------------------------------------------------ readable statement
    def cvxpy_problem(self):
        """The same QP in cvxpy with Parameters; returns (problem, parameters dict, variables dict)."""
        import cvxpy as cp

        cfg, N, h, ns = self.cfg, self.N, self.h, self.ns
        par = {
            "p0": cp.Parameter(3),
            "v0": cp.Parameter(3),
            "pr": cp.Parameter((N, 3)),
            "vr": cp.Parameter((N, 3)),
            "ar": cp.Parameter((N, 3)),
            "A_f": cp.Parameter((3, 3)),
            "b_f": cp.Parameter(3),
            "tau_hi": cp.Parameter(3),
            "normals": [cp.Parameter((N, 3)) for _ in range(ns)],
            "rhs": [cp.Parameter(N) for _ in range(ns)],
        }
        u, p, v = cp.Variable((N, 3)), cp.Variable((N, 3)), cp.Variable((N, 3))
        s = cp.Variable(ns, nonneg=True) if ns else None
        cons = [p[0] == par["p0"] + h * par["v0"] + h * h / 2 * u[0], v[0] == par["v0"] + h * u[0]]
        for k in range(N - 1):
            cons += [p[k + 1] == p[k] + h * v[k] + h * h / 2 * u[k + 1], v[k + 1] == v[k] + h * u[k + 1]]
        force = u @ par["A_f"].T + np.ones((N, 1)) @ cp.reshape(par["b_f"], (1, 3), order="C")
        hi = np.ones((N, 1)) @ cp.reshape(par["tau_hi"], (1, 3), order="C")
        cons += [force <= hi, force >= -hi]
        for j in range(ns):
            cons += [cp.sum(cp.multiply(par["normals"][j], p), axis=1) + s[j] >= par["rhs"][j]]
        cost = (
            cfg.q_pos * cp.sum_squares(p[:-1] - par["pr"][:-1])
            + cfg.q_vel * cp.sum_squares(v[:-1] - par["vr"][:-1])
            + cfg.r_acc * cp.sum_squares(u - par["ar"])
        )
        Lf = np.linalg.cholesky(self.Pf)  # P_f = L L^T: x^T P_f x = |L^T x|^2, DPP on cvxpy's QP path too
        for i in range(3):
            cost += cp.sum_squares(
                Lf.T @ cp.hstack([p[-1, i] - par["pr"][-1, i], v[-1, i] - par["vr"][-1, i]])
            )
        if ns:
            cost += (self.rho if cfg.slack_penalty > 0 else 0.0) * cp.sum(
                s
            ) + 0.5 * self.rho_q * cp.sum_squares(s)
            if cfg.slack_penalty <= 0:
                cons += [s == 0]
        return cp.Problem(cp.Minimize(cost), cons), par, {"u": u, "p": p, "v": v, "s": s}
