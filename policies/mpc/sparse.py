"""The sparse QP in (u, x, s), solved by Clarabel's interior-point method with data updates.

The matrices are built once with a fixed sparsity pattern; a solve updates only q, b and the
values of A (the force map's and the half-spaces' entries), which Clarabel allows with presolve
off. Clarabel takes no primal warm start. This is the reference formulation and the retry when
DAQP fails (:mod:`.condensed`)."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from .config import MPCConfig
from .index import QPData, VariableIndex

__all__ = ["SparseQP"]


class SparseQP:
    """min 0.5 z' P z + q' z  s.t.  A z + s = b, s in {0}^n_eq x R+^(m - n_eq), with z ordered by
    :class:`~.index.VariableIndex`. Rows: dynamics (6N equalities), force limits (6N), avoidance
    (ns N), slack signs (ns)."""

    def __init__(self, cfg: MPCConfig, index: VariableIndex, Pf: np.ndarray, rho: float, rho_q: float):
        self.cfg, self.ix = cfg, index
        self.Pf, self.rho = Pf, rho
        N, h, ns = index.N, cfg.step, index.ns
        ix = index
        nu, nx, nz = ix.nu, ix.nx, ix.nz
        # ---- cost P (constant)
        P = sp.lil_matrix((nz, nz))
        for k in range(N):
            for i in range(3):
                P[ix.iu(k) + i, ix.iu(k) + i] = 2 * cfg.r_acc
        for k in range(1, N):
            for i in range(3):
                P[ix.ip(k) + i, ix.ip(k) + i] = 2 * cfg.q_pos
                P[ix.iv(k) + i, ix.iv(k) + i] = 2 * cfg.q_vel
        for j in range(ns if cfg.slack_penalty > 0 else 0):  # hard: s = 0 at the optimum anyway, and
            P[nu + nx + j, nu + nx + j] = rho_q  # Clarabel is more accurate without it
        for i in range(3):
            a, b = ix.ip(N) + i, ix.iv(N) + i
            P[a, a] = 2 * Pf[0, 0]
            P[b, b] = 2 * Pf[1, 1]
            P[a, b] = 2 * Pf[0, 1]
        self.P = sp.triu(P.tocsc()).tocsc()

        # ---- constraints A z + s = b
        rows, cols, vals = [], [], []

        def add(r, c, v):
            rows.append(r)
            cols.append(c)
            vals.append(v)

        r = 0
        for k in range(N):  # dynamics
            for i in range(3):
                add(r, ix.ip(k + 1) + i, 1.0)
                add(r, ix.iu(k) + i, -h * h / 2)
                if k > 0:
                    add(r, ix.ip(k) + i, -1.0)
                    add(r, ix.iv(k) + i, -h)
                r += 1
            for i in range(3):
                add(r, ix.iv(k + 1) + i, 1.0)
                add(r, ix.iu(k) + i, -h)
                if k > 0:
                    add(r, ix.iv(k) + i, -1.0)
                r += 1
        self.n_eq = r
        force_pos = []  # positions in vals of the force-map entries, to update
        for sign in (1.0, -1.0):
            for k in range(N):
                for i in range(3):
                    for j in range(3):
                        force_pos.append((len(vals), sign, i, j))
                        add(r, ix.iu(k) + j, sign)
                    r += 1
        self.row_force = self.n_eq
        self.row_avoid = r
        avoid_pos = []
        for j in range(ns):
            for k in range(1, N + 1):
                for i in range(3):
                    avoid_pos.append(len(vals))
                    add(r, ix.ip(k) + i, -1.0)
                add(r, ix.islack(j), -1.0)
                r += 1
        for j in range(ns):
            add(r, ix.islack(j), -1.0)
            r += 1
        self.m = r
        A = sp.csc_matrix((vals, (rows, cols)), shape=(self.m, nz))
        # map from our (row, col) triplet order to CSC data order, so values can be updated
        order = sp.csc_matrix((np.arange(1, len(vals) + 1, dtype=float), (rows, cols)), shape=(self.m, nz))
        A.sort_indices()
        order.sort_indices()
        assert np.array_equal(A.indices, order.indices) and np.array_equal(A.indptr, order.indptr)
        self._csc_of_triplet = order.data.astype(np.int64) - 1  # CSC slot m holds triplet number [m]
        self._triplet_vals = np.asarray(vals, dtype=float)
        self.A = A
        self._fpos = np.array([p for p, _, _, _ in force_pos])
        self._fsign = np.array([s for _, s, _, _ in force_pos])
        self._fi = np.array([i for _, _, i, _ in force_pos])
        self._fj = np.array([j for _, _, _, j in force_pos])
        self._apos = np.array(avoid_pos, dtype=np.int64)
        self._ip = np.array([ix.ip(k) for k in range(1, N)])
        self._iv = np.array([ix.iv(k) for k in range(1, N)])
        self._setup()

    def _setup(self):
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

    def data(self, qp: QPData):
        """q, b and A's values (in CSC order) for one solve."""
        cfg, ix = self.cfg, self.ix
        N, h, ns = ix.N, cfg.step, ix.ns
        q = np.zeros(ix.nz)
        q[: 3 * N] = -2 * cfg.r_acc * qp.ar.reshape(-1)
        q[self._ip[:, None] + np.arange(3)] = -2 * cfg.q_pos * qp.pr[:-1]
        q[self._iv[:, None] + np.arange(3)] = -2 * cfg.q_vel * qp.vr[:-1]
        t = -2 * self.Pf @ np.stack([qp.pr[N - 1], qp.vr[N - 1]])
        q[ix.ip(N) : ix.ip(N) + 3] = t[0]
        q[ix.iv(N) : ix.iv(N) + 3] = t[1]
        q[3 * N + 6 * N :] = self.rho
        b = np.zeros(self.m)
        b[0:3] = qp.p0 + h * np.asarray(qp.v0)
        b[3:6] = qp.v0
        b[self.row_force : self.row_force + 3 * N] = np.tile(qp.tau_hi - qp.b_f, N)
        b[self.row_force + 3 * N : self.row_avoid] = np.tile(qp.tau_hi + qp.b_f, N)
        b[self.row_avoid : self.row_avoid + ns * N] = (
            -(qp.dists[:, None] + np.einsum("jki,jki->jk", qp.normals, qp.centres))
        ).reshape(-1)
        vals = self._triplet_vals.copy()
        vals[self._fpos] = self._fsign * qp.A_f[self._fi, self._fj]
        vals[self._apos] = -qp.normals.reshape(-1)
        return q, b, vals[self._csc_of_triplet]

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

    @property
    def workspace(self):
        """The Clarabel solver the next :meth:`solve` updates (None: the next one sets up afresh,
        with that problem's equilibration); a batch of rows swaps in each row's own."""
        return self._solver

    @workspace.setter
    def workspace(self, solver) -> None:
        self._solver = solver

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_solver"] = state["cones"] = state["settings"] = state["_clarabel"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._setup()
