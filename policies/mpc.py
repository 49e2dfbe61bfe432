"""Model predictive control of each vehicle's translation, solved as a QP (DAQP or Clarabel).

The model is the paper's Eq. (6): through the nominal inverse dynamics (plus the RBFNN estimate f_hat
of the unknown term) each vehicle's NED translation is a double integrator p_ddot = u. Over a
horizon of N steps of length h, with u held over each step (exact discretisation):

    minimise   sum_{k=1}^{N-1} q_p |p_k - p_ref,k|^2 + q_v |v_k - v_ref,k|^2      (stage)
             + sum_axes [p_N - p_ref,N; v_N - v_ref,N]^T P_f [.]                    (terminal, DARE)
             + sum_{k=0}^{N-1} r |u_k - a_ref,k|^2                                  (effort)
             + rho sum_j s_j + rho_q/2 sum_j s_j^2                                   (exact penalty)
    subject to p_{k+1} = p_k + h v_k + h^2/2 u_k,  v_{k+1} = v_k + h u_k,  (p_0, v_0) measured
               -f tau_max <= A u_k + b <= f tau_max                    (body-frame force limits)
               n_jk^T (p_k - c_jk) >= d_j - s_j,  s_j >= 0               (obstacles, neighbours)

where tau_xyz = A u + b is the nominal force map at the current attitude and velocity
(:meth:`auv_marl.policies.common.NominalModel.force_map`), and each obstacle (or neighbour) j is a
half-space linearised about the previous plan shifted by the time since it was made (that is the
warm start: Clarabel is an interior-point solver and takes no primal warm start); its normal n_jk is
the outward normal of the obstacle at the shifted plan's point. P_f is the solution of the discrete
algebraic Riccati equation of one axis (so the unconstrained problem is the infinite-horizon LQR
beyond N).

Three statements of the one problem: :meth:`MPCProblem.cvxpy_problem` is the readable one, with
cvxpy ``Parameter`` s (DPP, checked in the tests); :meth:`MPCProblem.solve` gives Clarabel the sparse
matrices once and updates only what changes (q, b, and the values of A under a fixed sparsity
pattern, which Clarabel allows with presolve off); :meth:`MPCProblem.solve_daqp` eliminates the states
(p = p_free + S_p u, the condensed QP in u and s alone, whose Hessian never changes) and solves it with
DAQP's dual active-set method (Arnstrom, Bemporad & Axehill 2022, "A dual active-set solver for
embedded quadratic programming using recursive LDL' updates", IEEE TAC 67(8)), warm started from the
previous solve's working set. Tests hold all three solutions equal. DAQP is the default: on this
problem (5 avoidance slots, 20 steps) it needs a few active-set changes a solve where Clarabel needs
~10 interior-point iterations on a 530-row KKT system (``auv-marl bench mpc``); Clarabel stays the
reference and the retry when DAQP fails. A small quadratic weight on the slacks keeps the condensed
Hessian positive definite; the L1 penalty stays exact.

Design choices: the first input becomes the held command until the next trigger; the QP does not
model the hold (no move blocking): the prediction-error trigger rule re-solves when the held command
makes the state leave the nominal prediction. Heading is held toward the reference heading by the
shared heading law. On a solver failure or infeasibility the controller falls back, for that step,
to the backstepping law and counts it; it never raises.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from .base import Controller
from .common import HeadingLaw, NominalModel, desired_motion, leader_preview
from .rbfnn import RBFConfig, RBFNNEstimator

__all__ = ["MPCConfig", "MPCProblem", "MPCController", "terminal_weight"]

#: With ``slack_penalty <= 0`` the avoidance constraints are hard: the slacks get this penalty and
#: any slack left above 1e-6 in the solution is reported as infeasible.
_HARD_PENALTY = 1e6

#: DAQP exit flags (https://darnstrom.github.io/daqp/parameters), in Clarabel's words where they match.
_DAQP_STATUS = {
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


class MPCProblem:
    """The QP with a fixed sparsity pattern, solved by Clarabel with data updates.

    Variable order: z = [u_0..u_{N-1} (3N), x_1..x_N with x_k = (p_k, v_k) (6N), s (n_s)]."""

    def __init__(self, cfg: MPCConfig):
        self.cfg = cfg
        N, h = cfg.horizon, cfg.step
        self.N, self.h = N, h
        self.ns = cfg.n_obstacles + cfg.n_neighbours
        nu, nx = 3 * N, 6 * N
        self.nz = nu + nx + self.ns
        self.Pf = terminal_weight(h, cfg.q_pos, cfg.q_vel, cfg.r_acc)
        wmax = max(cfg.q_pos, cfg.q_vel, cfg.r_acc)
        self.rho = cfg.slack_penalty * wmax if cfg.slack_penalty > 0 else _HARD_PENALTY * wmax
        self.rho_q = wmax
        """Quadratic weight on the slacks (cost 0.5 rho_q s^2): it makes the QP strictly convex, as
        an active-set method needs; the penalty stays exact (a slack is zero whenever the
        constraint's multiplier is below rho)."""

        # ---- cost P (constant)
        P = sp.lil_matrix((self.nz, self.nz))
        for k in range(N):
            for i in range(3):
                P[self.iu(k) + i, self.iu(k) + i] = 2 * cfg.r_acc
        for k in range(1, N):
            for i in range(3):
                P[self.ip(k) + i, self.ip(k) + i] = 2 * cfg.q_pos
                P[self.iv(k) + i, self.iv(k) + i] = 2 * cfg.q_vel
        for j in range(self.ns if cfg.slack_penalty > 0 else 0):  # hard: s = 0 at the optimum anyway, and
            P[nu + nx + j, nu + nx + j] = self.rho_q  # Clarabel is more accurate without it
        for i in range(3):
            a, b = self.ip(N) + i, self.iv(N) + i
            P[a, a] = 2 * self.Pf[0, 0]
            P[b, b] = 2 * self.Pf[1, 1]
            P[a, b] = 2 * self.Pf[0, 1]
        self.P = sp.triu(P.tocsc()).tocsc()

        # ---- constraints A z + s = b; rows: equalities (6N), force (6N), avoidance (ns N), slack (ns)
        rows, cols, vals = [], [], []

        def add(r, c, v):
            rows.append(r)
            cols.append(c)
            vals.append(v)

        r = 0
        for k in range(N):  # dynamics
            for i in range(3):
                add(r, self.ip(k + 1) + i, 1.0)
                add(r, self.iu(k) + i, -h * h / 2)
                if k > 0:
                    add(r, self.ip(k) + i, -1.0)
                    add(r, self.iv(k) + i, -h)
                r += 1
            for i in range(3):
                add(r, self.iv(k + 1) + i, 1.0)
                add(r, self.iu(k) + i, -h)
                if k > 0:
                    add(r, self.iv(k) + i, -1.0)
                r += 1
        self.n_eq = r
        self.force_pos = []  # positions in vals of the force-map entries, to update
        for sign in (1.0, -1.0):
            for k in range(N):
                for i in range(3):
                    for j in range(3):
                        self.force_pos.append((len(vals), sign, i, j))
                        add(r, self.iu(k) + j, sign)
                    r += 1
        self.row_force = self.n_eq
        self.row_avoid = r
        self.avoid_pos = []
        for j in range(self.ns):
            for k in range(1, N + 1):
                for i in range(3):
                    self.avoid_pos.append(len(vals))
                    add(r, self.ip(k) + i, -1.0)
                add(r, 3 * N + 6 * N + j, -1.0)
                r += 1
        for j in range(self.ns):
            add(r, 3 * N + 6 * N + j, -1.0)
            r += 1
        self.m = r
        A = sp.csc_matrix((vals, (rows, cols)), shape=(self.m, self.nz))
        # map from our (row, col) triplet order to CSC data order, so values can be updated
        order = sp.csc_matrix(
            (np.arange(1, len(vals) + 1, dtype=float), (rows, cols)), shape=(self.m, self.nz)
        )
        A.sort_indices()
        order.sort_indices()
        assert np.array_equal(A.indices, order.indices) and np.array_equal(A.indptr, order.indptr)
        self._csc_of_triplet = order.data.astype(np.int64) - 1  # CSC slot m holds triplet number [m]
        self._triplet_vals = np.asarray(vals, dtype=float)
        self.A = A
        self._clarabel_setup()
        self._fpos = np.array([p for p, _, _, _ in self.force_pos])
        self._fsign = np.array([s for _, s, _, _ in self.force_pos])
        self._fi = np.array([i for _, _, i, _ in self.force_pos])
        self._fj = np.array([j for _, _, _, j in self.force_pos])
        self._apos = np.array(self.avoid_pos, dtype=np.int64)

        # condensed per-axis matrices for the exact unconstrained shortcut: p = p0 + h k v0 + Sp u
        k = np.arange(1, N + 1)[:, None]
        j = np.arange(N)[None, :]
        self.Sp = np.where(j < k, h * h * (k - j - 0.5), 0.0)
        self.Sv = np.where(j < k, h, 0.0)
        Qp = np.full(N, cfg.q_pos)
        Qv = np.full(N, cfg.q_vel)
        Qp[-1], Qv[-1] = 0.0, 0.0
        H = (self.Sp.T * Qp) @ self.Sp + (self.Sv.T * Qv) @ self.Sv + cfg.r_acc * np.eye(N)
        sp_N, sv_N = self.Sp[-1], self.Sv[-1]
        H += (
            self.Pf[0, 0] * np.outer(sp_N, sp_N)
            + self.Pf[1, 1] * np.outer(sv_N, sv_N)
            + self.Pf[0, 1] * (np.outer(sp_N, sv_N) + np.outer(sv_N, sp_N))
        )
        self._Qp, self._Qv = Qp, Qv
        self._H_cho = scipy.linalg.cho_factor(H)
        # condensed QP for DAQP, variables w = [s (ns), u_0..u_{N-1} (3N, u_k at ns + 3k)]:
        # 0.5 w' Hc w + fc' w with Hc = 2 H (x) I3 on u and rho_q on s
        Hc = np.zeros((self.ns + nu, self.ns + nu))
        Hc[self.ns :, self.ns :] = 2 * np.kron(H, np.eye(3))
        Hc[: self.ns, : self.ns] = self.rho_q * np.eye(self.ns)
        self._Hc = Hc
        # constraint rows: force (3N: A_f u_k, two-sided), then avoidance (ns N: n_jk' p_k + s_j >= ...)
        self._Ac = np.zeros((nu + self.ns * N, self.ns + nu))
        for j in range(self.ns):
            self._Ac[nu + j * N : nu + (j + 1) * N, j] = 1.0
        self._bu = np.full(self.ns + nu + self.ns * N, 1e30)
        self._bl = np.full(self.ns + nu + self.ns * N, -1e30)
        self._bl[: self.ns] = 0.0  # simple bounds s >= 0
        self._daqp = None
        self._kh = h * np.arange(1, N + 1)
        # index arrays for the vectorised q and b
        self._ip = np.array([self.ip(k) for k in range(1, N)])
        self._iv = np.array([self.iv(k) for k in range(1, N)])

    def iu(self, k):
        """Index of u_k (k = 0..N-1) in the sparse variable vector."""
        return 3 * k

    def ip(self, k):
        """Index of p_k (k = 1..N)."""
        return 3 * self.N + 6 * (k - 1)

    def iv(self, k):
        """Index of v_k (k = 1..N)."""
        return 3 * self.N + 6 * (k - 1) + 3

    def _clarabel_setup(self):
        import clarabel

        self.cones = [clarabel.ZeroConeT(self.n_eq), clarabel.NonnegativeConeT(self.m - self.n_eq)]
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        st.input_sparse_dropzeros = False
        st.max_iter = 100
        self.settings = st
        self._clarabel = clarabel
        self._solver = None

    # ------------------------------------------------------------------ data
    def data(self, p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists):
        """q, b and A's values for one solve. pr, vr, ar (N,3); A_f (3,3), b_f (3,); tau_hi (3,);
        normals, centres (ns, N, 3); dists (ns,) (inactive slots: normal 0, dist -1e3)."""
        cfg, N, h = self.cfg, self.N, self.h
        q = np.zeros(self.nz)
        q[: 3 * N] = -2 * cfg.r_acc * ar.reshape(-1)
        q[self._ip[:, None] + np.arange(3)] = -2 * cfg.q_pos * pr[:-1]
        q[self._iv[:, None] + np.arange(3)] = -2 * cfg.q_vel * vr[:-1]
        t = -2 * self.Pf @ np.stack([pr[N - 1], vr[N - 1]])
        q[self.ip(N) : self.ip(N) + 3] = t[0]
        q[self.iv(N) : self.iv(N) + 3] = t[1]
        q[3 * N + 6 * N :] = self.rho
        b = np.zeros(self.m)
        b[0:3] = p0 + h * np.asarray(v0)
        b[3:6] = v0
        b[self.row_force : self.row_force + 3 * N] = np.tile(tau_hi - b_f, N)
        b[self.row_force + 3 * N : self.row_avoid] = np.tile(tau_hi + b_f, N)
        b[self.row_avoid : self.row_avoid + self.ns * N] = (
            -(dists[:, None] + np.einsum("jki,jki->jk", normals, centres))
        ).reshape(-1)
        vals = self._triplet_vals.copy()
        vals[self._fpos] = self._fsign * A_f[self._fi, self._fj]
        vals[self._apos] = -normals.reshape(-1)
        return q, b, vals[self._csc_of_triplet]

    def unconstrained(self, p0, v0, pr, vr, ar):
        """The minimiser without inequality constraints (3 axes share one Cholesky factor):
        returns u (N,3), p (N,3), v (N,3)."""
        N = self.N
        p_free = p0 + np.outer(self._kh, v0)  # positions with u = 0
        v_free = np.broadcast_to(v0, (N, 3))
        g = self._gradient(p_free - pr, v_free - vr, ar)
        u = -scipy.linalg.cho_solve(self._H_cho, g)
        return u, p_free + self.Sp @ u, v_free + self.Sv @ u

    def _gradient(self, ep, ev, ar):
        """g (N, 3) of the condensed cost u' H u + 2 g' u (per axis), from the errors with u = 0."""
        g = self.Sp.T @ (self._Qp[:, None] * ep) + self.Sv.T @ (self._Qv[:, None] * ev) - self.cfg.r_acc * ar
        tN = self.Pf @ np.stack([ep[-1], ev[-1]])  # (2, 3): terminal weight times the terminal error
        g += np.outer(self.Sp[-1], tN[0]) + np.outer(self.Sv[-1], tN[1])
        return g

    def feasible(self, u, p, A_f, b_f, tau_hi, normals, centres, dists, tol=1e-9) -> bool:
        """Whether (u, p, s = 0) satisfies every inequality."""
        force = u @ A_f.T + b_f
        if np.any(np.abs(force) > tau_hi + tol):
            return False
        lhs = np.einsum("jki,ki->jk", normals, p) - np.einsum("jki,jki->jk", normals, centres)
        return bool(np.all(lhs >= dists[:, None] - tol))

    def solve(self, q, b, Avals):
        """Returns (z, status string, iterations, solve seconds)."""
        t0 = time.perf_counter()
        if self._solver is None:
            A = self.A.copy()
            A.data = Avals
            self._solver = self._clarabel.DefaultSolver(self.P, q, A, b, self.cones, self.settings)
        else:
            self._solver.update(q=q, b=b, A=Avals)
        sol = self._solver.solve()
        dt = time.perf_counter() - t0
        return np.asarray(sol.x), str(sol.status), int(sol.iterations), dt

    def solve_daqp(self, p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists):
        """The condensed QP by DAQP (warm started from the last working set). Returns
        (u (N,3), p (N,3), v (N,3), s (ns,), status string, iterations, solve seconds); the time
        covers building the condensed data and the solve."""
        import daqp

        t0 = time.perf_counter()
        N, ns, nu = self.N, self.ns, 3 * self.N
        p0, v0 = np.asarray(p0, float), np.asarray(v0, float)
        p_free = p0 + np.outer(self._kh, v0)
        v_free = np.broadcast_to(v0, (N, 3))
        g = self._gradient(p_free - pr, v_free - vr, ar)
        f = np.empty(ns + nu)
        f[:ns] = self.rho
        f[ns:] = 2 * g.reshape(-1)
        A = self._Ac
        for k in range(N):
            A[3 * k : 3 * k + 3, ns + 3 * k : ns + 3 * k + 3] = A_f
        if ns:
            # n_jk' p_k = n_jk' p_free_k + sum_l Sp[k, l] n_jk' u_l
            A[nu:, ns:] = np.einsum("jki,kl->jkli", normals, self.Sp).reshape(ns * N, nu)
            lo = dists[:, None] + np.einsum("jki,jki->jk", normals, centres - p_free)
        bu, bl = self._bu, self._bl
        bu[ns : ns + nu] = np.tile(tau_hi - b_f, N)
        bl[ns : ns + nu] = np.tile(-tau_hi - b_f, N)
        if ns:
            bl[ns + nu :] = lo.reshape(-1)
        if self._daqp is None:
            self._daqp = daqp.Model()
            flag, _ = self._daqp.setup(self._Hc, f, A, bu, bl)
            if flag < 0:
                raise RuntimeError(f"DAQP setup failed (exit flag {flag})")
        else:
            self._daqp.update(f=f, A=A, bupper=bu, blower=bl)
        x, _, flag, info = self._daqp.solve()
        secs = time.perf_counter() - t0
        x = np.asarray(x)
        u = x[ns:].reshape(N, 3)
        status = _DAQP_STATUS.get(int(flag), f"DAQP exit flag {int(flag)}")
        if flag < 1:
            self._daqp = None  # start the next solve from an empty working set
        return u, p_free + self.Sp @ u, v_free + self.Sv @ u, x[:ns], status, int(info["iterations"]), secs

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_solver"] = state["_daqp"] = None  # solver workspaces are rebuilt on the next solve
        state["cones"] = state["settings"] = state["_clarabel"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._clarabel_setup()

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


class MPCController(Controller):
    """Per-agent MPC on the nominal double integrator with the RBFNN estimate and a reference
    command filter; falls back to ``fallback`` (a backstepping controller) when the QP fails. The
    fallback's internal filter runs only while it is in use (cold-started at the first failure),
    so the MPC's per-step cost does not carry a second controller."""

    def __init__(
        self,
        model: NominalModel,
        cfg: MPCConfig,
        scenario,
        estimator: RBFConfig | None = RBFConfig(),
        fallback=None,
    ):
        self.model, self.cfg = model, cfg
        self.problem = MPCProblem(cfg)
        self.estimator = RBFNNEstimator(estimator) if (estimator is not None and cfg.use_estimator) else None
        self.fallback = fallback
        self.heading = HeadingLaw(model, cfg.heading_wn, 1.0, cfg.heading_observer_wn)
        if fallback is not None:
            fallback.heading = self.heading  # one yaw observer, fed every step by whichever computes
        self.preview_dt = scenario.observation.preview_dt
        self.radius = scenario.vehicle.radius
        self.times = cfg.step * np.arange(1, cfg.horizon + 1)
        self.tau_hi = cfg.force_fraction * model.tau_max[:3]
        self.shortcut = True
        """Skip Clarabel when the unconstrained minimiser satisfies every inequality (then it is the
        QP's optimum exactly: a convex QP whose unconstrained minimiser is feasible)."""

    def reset(self, rng) -> None:
        if self.estimator is not None:
            self.estimator.reset()
        if self.fallback is not None:
            self.fallback.reset(rng)
        self.heading.reset()
        self._t = 0.0
        self._plan = None  # (time made, positions (N+1, 3), velocities)
        self._xc = None
        self.fallbacks = 0
        self.shortcuts = 0
        self.solver_retries = 0
        self.qp_solves = 0
        self._fallback_active = False

    def observe(self, f, dt):
        self._dt = dt
        self._t = float(f["time"])
        d = desired_motion(f)
        wn = self.cfg.filter_wn
        if wn > 0:
            if self._xc is None:
                self._xc, self._xcd = (
                    np.asarray(f["pos"], float).copy(),
                    np.asarray(f["vel_ned"], float).copy(),
                )
            else:
                # critically damped 2nd-order filter x_c of the desired point r, exact over the step
                # for r moving as the ramp r_prev + v_prev t that the last observation predicted: the
                # filter error e = x_c - r then obeys e_ddot = -2 wn e_dot - wn^2 e; a jump of r
                # (a new leader packet) is absorbed by e instead of passing through.
                e, ed = self._xc - self._r, self._xcd - self._rv
                ex = math.exp(-wn * dt)
                e_new = (e + (ed + wn * e) * dt) * ex
                ed_new = (ed - wn * (ed + wn * e) * dt) * ex
                self._xc = self._r + self._rv * dt + e_new
                self._xcd = self._rv + ed_new
            self._r, self._rv = d.p.copy(), d.v.copy()
        info = {"yaw_estimate": self.heading.observe(f, dt)}
        if self._fallback_active and self.fallback is not None:
            self.fallback.observe(f, dt)
        if self.estimator is not None:
            info["estimate"] = self.estimator.correct(f["vel_ned"], dt).copy()
        return info

    def _reference(self, f):
        cfg = self.cfg
        pr, vr, ar = leader_preview(f, self.times, self.preview_dt)
        if cfg.filter_wn > 0 and self._xc is not None:
            d = desired_motion(f)
            e0, ed0 = self._xc - d.p, self._xcd - d.v
            wn, t = cfg.filter_wn, self.times[:, None]
            ex = np.exp(-wn * t)
            pr = pr + (e0 + (ed0 + wn * e0) * t) * ex
            vr = vr + (ed0 - wn * (ed0 + wn * e0) * t) * ex
        return pr, vr, ar

    def _avoidance(self, f, pr):
        """Normals, centres (ns, N, 3) and distances (ns,) of the linearised half-spaces."""
        cfg, N = self.cfg, self.cfg.horizon
        ns = cfg.n_obstacles + cfg.n_neighbours
        normals = np.zeros((ns, N, 3))
        centres = np.zeros((ns, N, 3))
        dists = np.full(ns, -1e3)
        if self._plan is not None:  # previous plan shifted by the elapsed time
            t0, pp, pv = self._plan
            tk = np.concatenate([[0.0], self.times])
            tq = self._t - t0 + self.times
            lin = np.stack([np.interp(tq, tk, pp[:, i]) for i in range(3)], -1)
            beyond = tq > tk[-1]
            if beyond.any():
                lin[beyond] = pp[-1] + np.outer(tq[beyond] - tk[-1], pv[-1])
        else:
            lin = pr
        pos = np.asarray(f["pos"], float)
        slot = 0
        ov = np.flatnonzero(f["obs_valid"] > 0.5)[: cfg.n_obstacles]
        for j in ov:
            c = pos + f["obs_rel"][j]
            cyl = f["obs_kind"][j] > 0.5
            diff = lin - c
            if cyl:
                diff[:, 2] = 0.0
            nrm = np.linalg.norm(diff, axis=1, keepdims=True)
            fallback_dir = pos - c
            if cyl:
                fallback_dir[2] = 0.0
            fallback_dir = fallback_dir / max(np.linalg.norm(fallback_dir), 1e-9)
            n = np.where(nrm > 1e-6, diff / np.maximum(nrm, 1e-9), fallback_dir)
            normals[slot], centres[slot] = n, c
            dists[slot] = f["obs_radius"][j] + self.radius + cfg.obstacle_margin
            slot += 1
        slot = cfg.n_obstacles
        nv = np.flatnonzero(f["nb_valid"] > 0.5)[: cfg.n_neighbours]
        for j in nv:
            cj = f["nb_pos"][j] + np.outer(f["nb_age"][j] + self.times, f["nb_vel"][j])
            diff = lin - cj
            nrm = np.linalg.norm(diff, axis=1, keepdims=True)
            n = np.where(nrm > 1e-6, diff / np.maximum(nrm, 1e-9), np.array([1.0, 0.0, 0.0]))
            normals[slot], centres[slot] = n, cj
            dists[slot] = 2 * self.radius + cfg.separation_margin
            slot += 1
        return normals, centres, dists

    def plan(self, f):
        """Solve the QP for observation fields ``f``; returns (u (N,3), p plan (N+1,3), v plan,
        status, iterations, seconds, (A, b))."""
        f_hat = self.estimator.estimate if self.estimator is not None else None
        A_f, b_f = self.model.force_map(f, f_hat)
        pr, vr, ar = self._reference(f)
        normals, centres, dists = self._avoidance(f, pr)
        p0, v0 = np.asarray(f["pos"], float), np.asarray(f["vel_ned"], float)
        N = self.cfg.horizon
        prob = self.problem
        if self.shortcut:
            t0 = time.perf_counter()
            u, p, v = prob.unconstrained(p0, v0, pr, vr, ar)
            if prob.feasible(u, p, A_f, b_f, self.tau_hi, normals, centres, dists):
                secs = time.perf_counter() - t0
                self.shortcuts += 1
                return (
                    u,
                    np.vstack([p0, p]),
                    np.vstack([v0, v]),
                    "Solved (unconstrained optimum feasible)",
                    0,
                    secs,
                    (A_f, b_f),
                    np.zeros(prob.ns),
                )
        data = (p0, v0, pr, vr, ar, A_f, b_f, self.tau_hi, normals, centres, dists)
        self.qp_solves = getattr(self, "qp_solves", 0) + 1  # a real QP (the shortcut solves none)
        secs = 0.0
        if self.cfg.qp_solver == "daqp":
            u, p, v, s, status, iters, secs = prob.solve_daqp(*data)
            if status.startswith("Solved") and np.all(np.isfinite(u)):
                return u, np.vstack([p0, p]), np.vstack([v0, v]), status, iters, secs, (A_f, b_f), s
            self.solver_retries += 1  # DAQP failed: the same QP by Clarabel
        q, b, Av = prob.data(*data)
        z, status, iters, secs2 = prob.solve(q, b, Av)
        u = z[: 3 * N].reshape(N, 3)
        x = z[3 * N : 9 * N].reshape(N, 6)
        pp = np.vstack([p0, x[:, :3]])
        pv = np.vstack([v0, x[:, 3:]])
        return u, pp, pv, status, iters, secs + secs2, (A_f, b_f), z[9 * N :]

    def compute(self, f):
        try:
            u, pp, pv, status, iters, secs, (A_f, b_f), slack = self.plan(f)
            ok = status.startswith("Solved") or status == "AlmostSolved"
            ok = ok and bool(np.all(np.isfinite(u)))
            if ok and self.problem.hard_constraints():
                ok = bool(np.all(slack <= 1e-6)) if slack.size else True
        except Exception as e:  # a solver crash must not crash the agent
            status, iters, secs, ok = f"error: {type(e).__name__}: {e}", 0, 0.0, False
        d = desired_motion(f)
        V = 0.5 * float(
            np.sum((np.asarray(f["pos"], float) - d.p) ** 2)
            + np.sum((np.asarray(f["vel_ned"], float) - d.v) ** 2)
        )
        info = {
            "solver_status": status,
            "solve_time": secs,
            "iterations": iters,
            "V": V,
            "solver_retries": self.solver_retries,
        }
        if not ok:
            self.fallbacks += 1
            if self.fallback is not None:
                if not self._fallback_active:  # cold start: its filter begins at the current virtual control
                    self.fallback.reset(None)
                    self.fallback.observe(f, self._dt)
                    self._fallback_active = True
                cmd, finfo = self.fallback.law(f)
            else:
                cmd = np.zeros(4)
            info.update({"fallback": True, "fallbacks": self.fallbacks})
            self._plan = None
            return cmd, info
        self._fallback_active = False  # the backstepping law runs only while the MPC is failing
        tau = A_f @ u[0] + b_f
        n_yaw = self.heading.command(float(f["euler"][2]), float(f["nu"][5]), d.psi, d.r)
        cmd = self.model.command(tau, n_yaw)
        self._plan = (self._t, pp, pv)
        info.update(
            {
                "fallback": False,
                "fallbacks": self.fallbacks,
                "command_raw": cmd.copy(),
                "plan_pos": pp,
                "u0": u[0].copy(),
            }
        )
        return cmd, info

    def commit(self, f, command, triggered) -> None:
        self.heading.commit(command)
        if self.estimator is not None:
            self.model.track_estimate(self.estimator, f, command, self._dt)
