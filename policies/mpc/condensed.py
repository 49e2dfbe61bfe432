"""The condensed QP in (s, u), solved by DAQP's dual active-set method.

The states are eliminated (p = p_free + S_p u, v = v_free + S_v u per axis), so the variables are
the slacks and the inputs alone and the Hessian never changes; DAQP (Arnstrom, Bemporad & Axehill
2022, "A dual active-set solver for embedded quadratic programming using recursive LDL'
updates", IEEE TAC 67(8)) solves it in the force coordinates with the avoidance rows screened
(:meth:`CondensedQP._solve_forces`), warm started from the row's previous solve. The same
condensed matrices give the exact unconstrained minimiser (one Cholesky factor for the three
axes), which is the QP's optimum whenever it satisfies every inequality."""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg

from .config import DAQP_STATUS, MPCConfig
from .index import QPData, Solution, VariableIndex

__all__ = ["CondensedQP"]


class CondensedQP:
    """0.5 w' Hc w + fc' w over w = [s (ns), u (3N)], with Hc = 2 H (x) I3 on u and rho_q on s;
    rows: force limits (3N, two-sided), avoidance (ns N: n_jk' p_k + s_j >= d_j + n_jk' c_jk)."""

    def __init__(self, cfg: MPCConfig, index: VariableIndex, Pf: np.ndarray, rho: float, rho_q: float):
        self.cfg, self.ix = cfg, index
        self.Pf, self.rho = Pf, rho
        N, h, ns, nu = index.N, cfg.step, index.ns, index.nu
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
            Pf[0, 0] * np.outer(sp_N, sp_N)
            + Pf[1, 1] * np.outer(sv_N, sv_N)
            + Pf[0, 1] * (np.outer(sp_N, sv_N) + np.outer(sv_N, sp_N))
        )
        self._Qp, self._Qv = Qp, Qv
        self._H_cho = scipy.linalg.cho_factor(H)
        self._H2 = 2 * H
        Hc = np.zeros((ns + nu, ns + nu))
        Hc[ns:, ns:] = 2 * np.kron(H, np.eye(3))
        Hc[:ns, :ns] = rho_q * np.eye(ns)
        self._Hc = Hc
        self._Ac = np.zeros((nu + ns * N, ns + nu))
        for j in range(ns):
            self._Ac[nu + j * N : nu + (j + 1) * N, index.cs(j)] = 1.0
        self._bu = np.full(ns + nu + ns * N, 1e30)
        self._bl = np.full(ns + nu + ns * N, -1e30)
        self._bl[:ns] = 0.0  # simple bounds s >= 0
        self._daqp = None
        self.force_metric: np.ndarray | None = None
        """diag(1/m^2) of the vehicle the rows' force maps A_f = diag(m) R' come from (the
        force-coordinate Hessian's, set by the batched MPC from its nominal model); None: each
        solve uses its own row's A_f^-T A_f^-1 and sets up afresh."""
        self._kh = h * np.arange(1, N + 1)

    # ------------------------------------------------------------------ one problem
    def unconstrained(self, p0, v0, pr, vr, ar):
        """The minimiser without inequality constraints of one problem: u (N,3), p (N,3), v (N,3)
        (:meth:`unconstrained_rows` of one row)."""
        u, p, v, _, _ = self.unconstrained_rows(*(np.asarray(a, float)[None] for a in (p0, v0, pr, vr, ar)))
        return u[0], p[0], v[0]

    @classmethod
    def feasible(cls, u, p, qp: QPData, tol=1e-9) -> bool:
        """Whether (u, p, s = 0) satisfies every inequality of one problem (:meth:`feasible_rows`
        of one row)."""
        one = (u, p, qp.A_f, qp.b_f)
        rows = [np.asarray(a, float)[None] for a in (*one, qp.normals, qp.centres, qp.dists)]
        return bool(cls.feasible_rows(*rows[:4], np.asarray(qp.tau_hi, float), *rows[4:], tol=tol)[0])

    def solve(self, qp: QPData) -> Solution:
        """One problem by DAQP (warm started from the last solve): :meth:`qp_rows` and
        :meth:`solve_prepared` of one row; the time covers building the condensed data and the
        solve."""
        t0 = time.perf_counter()
        p0, v0 = (np.asarray(a, float)[None] for a in (qp.p0, qp.v0))
        _, _, _, _, g = self.unconstrained_rows(
            p0, v0, *(np.asarray(a, float)[None] for a in (qp.pr, qp.vr, qp.ar))
        )
        rows = [np.asarray(a, float)[None] for a in (qp.A_f, qp.b_f)]
        slots = [np.asarray(a, float)[None] for a in (qp.normals, qp.centres, qp.dists)]
        data = self.qp_rows(g, p0, v0, *rows, np.asarray(qp.tau_hi, float), *slots)
        build = time.perf_counter() - t0
        sol = self.solve_prepared(*(a[0] for a in data))
        return sol._replace(seconds=sol.seconds + build)

    # ------------------------------------------------------------------ many rows at once
    def unconstrained_rows(self, p0, v0, pr, vr, ar):
        """The minimisers without inequality constraints of R rows of this config at once (p0, v0
        (R, 3); pr, vr, ar (R, N, 3)): one Cholesky factor, the 3R right-hand sides solved together.
        Returns u, p, v (R, N, 3), which rows' data were finite (a non-finite row's result is NaN)
        and the gradients g (R, N, 3) of the condensed cost u' H u + 2 g' u per axis
        (:meth:`qp_rows` takes them)."""
        N, R = self.ix.N, p0.shape[0]
        kh = self._kh[None, :, None]
        p_free = p0[:, None, :] + kh * v0[:, None, :]
        v_free = np.broadcast_to(v0[:, None, :], (R, N, 3))
        ep, ev = p_free - pr, v_free - vr
        g = (
            _left(self.Sp.T, self._Qp[None, :, None] * ep)
            + _left(self.Sv.T, self._Qv[None, :, None] * ev)
            - self.cfg.r_acc * ar
        )
        Pf = self.Pf
        t0 = Pf[0, 0] * ep[:, -1] + Pf[0, 1] * ev[:, -1]
        t1 = Pf[1, 0] * ep[:, -1] + Pf[1, 1] * ev[:, -1]
        g += self.Sp[-1][None, :, None] * t0[:, None, :] + self.Sv[-1][None, :, None] * t1[:, None, :]
        finite = np.isfinite(g).all(axis=(1, 2))
        if not finite.all():
            g = np.where(finite[:, None, None], g, 0.0)
        rhs = g.transpose(1, 0, 2).reshape(N, 3 * R)
        u = -scipy.linalg.cho_solve(self._H_cho, rhs, check_finite=False).reshape(N, R, 3).transpose(1, 0, 2)
        if not finite.all():
            u = np.where(finite[:, None, None], u, np.nan)
        return u, p_free + _left(self.Sp, u), v_free + _left(self.Sv, u), finite, g

    def predict_rows(self, p0, v0, u):
        """The positions and velocities p, v (R, N, 3) of R rows under the input sequences u
        (R, N, 3) from p0, v0 (R, 3)."""
        p_free = p0[:, None, :] + self._kh[None, :, None] * v0[:, None, :]
        return p_free + _left(self.Sp, u), v0[:, None, :] + _left(self.Sv, u)

    def box_rows(self, g, A_f, b_f, tau_hi, max_iter: int = 30):
        """The QP of R rows without the avoidance half-spaces, all at once: (u (R, N, 3), solved
        (R,), iterations (R,)). In the force coordinates w_k = A_f u_k (:meth:`_solve_forces`) the
        force limits are bounds on w and, with A_f = diag(m) R', the cost separates by body axis:
        3R box-constrained QPs of N variables whose Hessians are (1/m_i^2) 2H, solved together by
        the primal-dual active-set method (Hintermüller, Ito & Kunisch 2002, "The primal-dual
        active set strategy as a semismooth Newton method", SIAM J. Optim. 13(3)): from the
        unconstrained minimiser's violated bounds, each iteration solves every problem's equations
        with its active variables at their bounds and moves a bound in or out by the signs of the
        solution and its multipliers, until no set changes (the KKT conditions hold: the QP's
        optimum). A row is not solved where its A_f is not of that form (within 1e-9) or the sets
        still change after ``max_iter`` iterations."""
        N, R = self.ix.N, g.shape[0]
        metric = self.force_metric
        Ti = np.linalg.inv(A_f)  # (R, 3, 3), u_k = Ti w_k
        solved = np.ones(R, bool)
        if metric is None:
            return np.full((R, N, 3), np.nan), ~solved, np.zeros(R, np.int64)
        G = np.einsum("rji,rjk->rik", Ti, Ti)
        solved &= np.abs(G - np.diag(metric)).max(axis=(1, 2)) <= 1e-9 * metric.max()
        fw = np.einsum("rkj,rji->rki", 2 * g, Ti)  # (R, N, 3): the linear term in w
        lo = -tau_hi - b_f  # (R, 3): the same bounds at every step
        hi = tau_hi - b_f
        # 3R problems over N variables: problem (r, i) has Hessian c_i H2, c_i = metric_i
        P = 3 * R
        c = np.tile(metric, R)
        f = fw.transpose(0, 2, 1).reshape(P, N)
        lo_p = np.repeat(lo.reshape(P, 1), N, axis=1)
        hi_p = np.repeat(hi.reshape(P, 1), N, axis=1)
        H2 = self._H2
        x = -(scipy.linalg.cho_solve(self._H_cho, f.T, check_finite=False).T) / (2 * c[:, None])
        at_lo, at_hi = x < lo_p, x > hi_p
        iters = np.zeros(P, np.int64)
        done = ~(at_lo | at_hi).any(axis=1)  # the unconstrained minimiser within its bounds
        eye = np.eye(N, dtype=bool)
        todo = np.flatnonzero(~done)
        for _ in range(max_iter):
            if not todo.size:
                break
            lo_t, hi_t, f_t, c_t = lo_p[todo], hi_p[todo], f[todo], c[todo]
            a_lo, a_hi = at_lo[todo], at_hi[todo]
            act = a_lo | a_hi
            M = np.where(act[:, :, None], eye[None], c_t[:, None, None] * H2[None])
            rhs = np.where(a_lo, lo_t, np.where(a_hi, hi_t, -f_t))
            xt = np.linalg.solve(M, rhs[..., None])[..., 0]
            grad = c_t[:, None] * (xt @ H2) + f_t  # H2 is symmetric; the multipliers on the bounds
            new_lo = (~act & (xt < lo_t)) | (a_lo & (grad > 0))
            new_hi = (~act & (xt > hi_t)) | (a_hi & (grad < 0))
            x[todo] = xt
            iters[todo] += 1
            same = (new_lo == a_lo).all(axis=1) & (new_hi == a_hi).all(axis=1)
            done[todo[same]] = True
            at_lo[todo], at_hi[todo] = new_lo, new_hi
            todo = todo[~same]
        solved &= done.reshape(R, 3).all(axis=1)
        w = x.reshape(R, 3, N).transpose(0, 2, 1)
        u = np.einsum("rki,rji->rkj", w, Ti)  # u_k = Ti w_k
        return u, solved, iters.reshape(R, 3).max(axis=1)

    def qp_rows(self, g, p0, v0, A_f, b_f, tau_hi, normals, centres, dists):
        """The condensed QP data of R rows at once: (f (R, n),
        A (R, mA, n), bupper, blower (R, m), p_free, v_free (R, N, 3)), from the rows' gradients
        (:meth:`unconstrained_rows`) and their force maps and half-spaces."""
        N, ns, nu, R = self.ix.N, self.ix.ns, self.ix.nu, p0.shape[0]
        p_free = p0[:, None, :] + self._kh[None, :, None] * v0[:, None, :]
        v_free = np.broadcast_to(v0[:, None, :], (R, N, 3))
        f = np.empty((R, ns + nu))
        f[:, :ns] = self.rho
        f[:, ns:] = 2 * g.reshape(R, -1)
        A = np.repeat(self._Ac[None], R, axis=0)
        for k in range(N):
            A[:, 3 * k : 3 * k + 3, ns + 3 * k : ns + 3 * k + 3] = A_f
        bu = np.repeat(self._bu[None], R, axis=0)
        bl = np.repeat(self._bl[None], R, axis=0)
        bu[:, ns : ns + nu] = np.tile(tau_hi - b_f, (1, N))
        bl[:, ns : ns + nu] = np.tile(-tau_hi - b_f, (1, N))
        if ns:
            A[:, nu:, ns:] = np.einsum("rjki,kl->rjkli", normals, self.Sp).reshape(R, ns * N, nu)
            lo = dists[:, :, None] + np.einsum("rjki,rjki->rjk", normals, centres - p_free[:, None])
            bl[:, ns + nu :] = lo.reshape(R, -1)
        return f, A, bu, bl, p_free, v_free

    def solve_prepared(self, f, A, bu, bl, p_free, v_free) -> Solution:
        """One row's QP by DAQP from its prepared data (:meth:`qp_rows`), exactly, in the force
        coordinates with the avoidance half-spaces screened (:meth:`_solve_forces`); the time covers
        the solves and their set-up."""
        t0 = time.perf_counter()
        N, ns = self.ix.N, self.ix.ns
        x, flag, iters = self._solve_forces(f, A, bu, bl)
        secs = time.perf_counter() - t0
        u = x[ns:].reshape(N, 3)
        status = DAQP_STATUS.get(int(flag), f"DAQP exit flag {int(flag)}")
        return Solution(u, p_free + self.Sp @ u, v_free + self.Sv @ u, x[:ns], status, iters, secs)

    def _solve_forces(self, f, A, bu, bl):
        """(x = [s (ns), u (3N)], DAQP's exit flag, iterations summed over the solves) of one row.

        In the force coordinates w_k = A_f u_k the force limits are simple bounds on w and the
        Hessian 2 H (x) I3 becomes 2 H (x) A_f^-T A_f^-1 = 2 H (x) diag(1/m^2) (A_f = diag(m) R',
        :func:`~auv_marl.policies.common.force_maps`): the same for every row and step, so a row's
        DAQP model (:attr:`workspace`) is set up once and each solve only updates its linear term
        and bounds (warm started from the row's last working set). The avoidance half-spaces are
        screened: the QP is solved with the slots that bound at the row's last solve (none: that
        model), and every other slot whose half-space the solution violates (its N rows and its
        slack) is added and the QP solved again (set up afresh) until none is; a convex QP's
        optimum is unchanged by constraints it satisfies, so the result is the full QP's."""
        import daqp

        N, ns = self.ix.N, self.ix.ns
        nu = 3 * N
        A_f = A[:3, ns : ns + 3]
        Ti = np.linalg.inv(A_f)  # u_k = Ti w_k
        metric = self.force_metric
        G = Ti.T @ Ti
        if metric is not None and np.abs(G - np.diag(metric)).max() > 1e-9 * metric.max():
            metric, self._daqp = None, None  # another vehicle's rows: this row's own metric, set up afresh
        Gm = np.diag(metric) if metric is not None else G
        fw = (f[ns:].reshape(N, 3) @ Ti).reshape(-1)
        lo_w, hi_w = bl[ns : ns + nu], bu[ns : ns + nu]
        x = np.zeros(ns + nu)
        warm = self._daqp if self._daqp is not None else _Warm()
        self._daqp = None  # set again below when the row's model and slots may warm the next solve
        G_u = A[nu:, ns:]  # slot j's N avoidance rows at j N .. j N + N - 1, over u
        g_lo = bl[ns + nu :]
        keep = [j for j in warm.keep if j < ns]
        iters = 0
        if not keep:  # no slot bound last time: the QP without the avoidance rows first
            if warm.model is None:
                warm.model = daqp.Model()
                flag, _ = warm.model.setup(np.kron(self._H2, Gm), fw, np.zeros((0, nu)), hi_w, lo_w)
                if flag < 0:
                    raise RuntimeError(f"DAQP setup failed (exit flag {flag})")
            else:
                warm.model.update(f=fw, bupper=hi_w, blower=lo_w)
            w, _, flag, info = warm.model.solve()
            iters = int(info["iterations"])
            u = (np.asarray(w).reshape(N, 3) @ Ti.T).reshape(-1)
            if flag < 1:
                x[ns:] = u
                return x, flag, iters  # a failed solve starts the next one cold
        while True:
            if keep:
                k = len(keep)
                rows = np.concatenate([np.arange(j * N, (j + 1) * N) for j in keep])
                H = np.zeros((k + nu, k + nu))
                H[:k, :k] = self._Hc[0, 0] * np.eye(k)
                H[k:, k:] = np.kron(self._H2, Gm)
                Ar = np.zeros((rows.size, k + nu))
                for a in range(k):
                    Ar[a * N : (a + 1) * N, a] = 1.0
                Ar[:, k:] = (G_u[rows].reshape(rows.size, N, 3) @ Ti).reshape(rows.size, nu)
                hi = np.concatenate([np.full(k, 1e30), hi_w, np.full(rows.size, 1e30)])
                lo = np.concatenate([np.zeros(k), lo_w, g_lo[rows]])
                general = daqp.Model()
                flag, _ = general.setup(H, np.concatenate([f[keep], fw]), Ar, hi, lo)
                if flag < 0:
                    raise RuntimeError(f"DAQP setup failed (exit flag {flag})")
                xr, _, flag, info = general.solve()
                iters += int(info["iterations"])
                xr = np.asarray(xr)
                x[:] = 0.0
                x[keep] = xr[:k]
                u = (xr[k:].reshape(N, 3) @ Ti.T).reshape(-1)
                if flag < 1:
                    x[ns:] = u
                    return x, flag, iters
            short = (G_u @ u - g_lo).reshape(ns, N).min(axis=1) if ns else np.zeros(0)
            add = [j for j in range(ns) if j not in keep and short[j] < 0]  # violated at s = 0
            if not add:
                x[ns:] = u
                if metric is not None:
                    warm.keep = keep
                    self._daqp = warm
                return x, flag, iters
            keep = sorted(keep + add)

    @property
    def workspace(self):
        """What warms the row's next solve (:class:`_Warm`: its DAQP model of the QP without the
        avoidance rows, and the slots that bound last time, with which the next solve starts;
        None: the next one starts cold); a batch of rows swaps in each row's own."""
        return self._daqp

    @workspace.setter
    def workspace(self, model) -> None:
        self._daqp = model

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_daqp"] = None  # the solver's workspace is rebuilt on the next solve
        return state

    @staticmethod
    def feasible_rows(u, p, A_f, b_f, tau_hi, normals, centres, dists, tol=1e-9) -> np.ndarray:
        """Whether (u, p, s = 0) satisfies every inequality, for R rows: u, p (R, N, 3), A_f
        (R, 3, 3), b_f (R, 3), tau_hi (3,), normals and centres (R, ns, N, 3), dists (R, ns); (R,)
        bool."""
        force = np.einsum("rkj,rij->rki", u, A_f) + b_f[:, None, :]
        ok = ~np.any(np.abs(force) > tau_hi + tol, axis=(1, 2))
        if normals.shape[1]:
            lhs = np.einsum("rjki,rki->rjk", normals, p) - np.einsum("rjki,rjki->rjk", normals, centres)
            ok &= np.all(lhs >= dists[:, :, None] - tol, axis=(1, 2))
        return ok


class _Warm:
    """One row's warm start of :meth:`CondensedQP._solve_forces`."""

    def __init__(self):
        self.model = None
        self.keep: list[int] = []


def _left(S: np.ndarray, X: np.ndarray) -> np.ndarray:
    """S @ X[r] for every row r of X (R, n, 3), as one product (S (m, n))."""
    R, n, _ = X.shape
    out = S @ X.transpose(1, 0, 2).reshape(n, 3 * R)
    return out.reshape(S.shape[0], R, 3).transpose(1, 0, 2)
