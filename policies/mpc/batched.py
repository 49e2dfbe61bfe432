"""The MPC over M rows (episodes x agents) at once: :class:`MPCBatch`, each vehicle's MPC (the
package docstring) on the nominal double integrator with the RBFNN estimate and a reference
command filter, and its backstepping fallback.

Rows are grouped by their :class:`~.config.MPCConfig` (one :class:`~.problem.MPCProblem` per
distinct config: tuning trials or periods of different blocking can share a batch). For the rows
of one config that trigger, the reference (the leader's preview interpolated, or the follower's
packet extrapolated, plus the critically damped reference filter), the avoidance half-spaces
(about the previous plan shifted) and the exact unconstrained minimiser are computed for all of
them at once (one Cholesky factor of the condensed Hessian, 3R right-hand sides), feasibility is
checked for all of them, and only the rows whose constraints bind go to a QP: DAQP with each
row's own warm-started model (each row keeps its own across solves), Clarabel as the
retry with each row's own solver. A failed row falls back to the backstepping law (a
:class:`~auv_marl.policies.backstepping.BacksteppingBatch` sharing the MPC's heading laws),
cold-started at its first failure and run only while that row's MPC is failing.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from auv_marl import dynamics

from ..batch import BatchController
from ..common import (
    HeadingLaws,
    commands,
    extrapolate_packet,
    force_maps,
    ned_accelerations,
    nominal_intent,
    setpoint_inputs,
    tau6_rows,
)
from .config import MPCConfig
from .index import QPData, Solution
from .problem import MPCProblem

__all__ = ["MPCBatch", "SOLVER_STATUS", "SHORTCUT_STATUS", "ACTIVE_SET_STATUS"]

SHORTCUT_STATUS = "Solved (unconstrained optimum feasible)"
ACTIVE_SET_STATUS = "Solved (batched active set)"
"""A row solved with its group's rows at once (:meth:`~auv_marl.policies.mpc.condensed.CondensedQP.box_rows`):
no avoidance half-space binds at its optimum."""

#: What ``info["solver_status"]`` codes index (-1: the row did not compute). DAQP's and
#: Clarabel's statuses by name; "error" a solver exception (its message in
#: :attr:`MPCBatch.status_text`), "other" any other status string.
SOLVER_STATUS: tuple[str, ...] = (
    SHORTCUT_STATUS,
    "Solved",
    "Solved (soft)",
    "AlmostSolved",
    "PrimalInfeasible",
    "DualInfeasible",
    "AlmostPrimalInfeasible",
    "AlmostDualInfeasible",
    "Cycling",
    "MaxIterations",
    "MaxTime",
    "NumericalError",
    "InsufficientProgress",
    "NonConvex",
    "OverdeterminedInitialSet",
    "Unsolved",
    "error",
    "other",
    ACTIVE_SET_STATUS,
)
_CODE = {s: i for i, s in enumerate(SOLVER_STATUS)}


def _status_code(status: str) -> int:
    if status.startswith("error"):
        return _CODE["error"]
    return _CODE.get(status, _CODE["other"])


def _nth_valid(valid: np.ndarray, count: int):
    """For s = 0 .. count - 1: (s, the rows that have an s-th valid slot (R,), that slot's index in
    each row (R,)) of the slots ``valid`` (R, K), in slot order; stops at the first s no row has."""
    rank = np.cumsum(valid, axis=1) - 1
    for s in range(min(count, valid.shape[1])):
        sel = valid & (rank == s)
        has = sel.any(axis=1)
        if not has.any():
            return
        yield s, has, sel.argmax(axis=1)


def _interp(xq: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp`` of every row's 3 columns, numpy's arithmetic: xp (K,) increasing, fp (R, K, 3),
    xq (Q,) for every row or (R, Q) per row; returns (R, Q, 3)."""
    K = xp.size
    j = np.searchsorted(xp, xq, side="right") - 1  # xp[j] <= x < xp[j + 1]
    jc = np.clip(j, 0, K - 2)
    jj = np.clip(j, 0, K - 1)
    if xq.ndim == 1:
        f0, f1, fj = fp[:, jc], fp[:, jc + 1], fp[:, jj]
    else:
        r = np.arange(fp.shape[0])[:, None]
        f0, f1, fj = fp[r, jc], fp[r, jc + 1], fp[r, jj]
    x0 = xp[jc]
    slope = (f1 - f0) / (xp[jc + 1] - x0)[..., None]
    out = slope * (xq - x0)[..., None] + f0
    take = (j < 0) | (j >= K - 1) | (xp[jj] == xq)  # left, right, or on a knot: the knot's value
    return np.where(take[..., None], fj, out)


class _Group:
    """The rows of one config: its problem, horizon times and force limits."""

    def __init__(self, cfg: MPCConfig, rows: np.ndarray, model):
        self.cfg, self.rows = cfg, rows
        self.problem = MPCProblem(cfg)
        # the force maps' A_f = diag(m) R': the force-coordinate QP's metric diag(1/m^2)
        self.problem.condensed.force_metric = 1.0 / np.asarray(model.m, float) ** 2
        self.N, self.ns = cfg.horizon, cfg.n_obstacles + cfg.n_neighbours
        self.times = cfg.step * np.arange(1, cfg.horizon + 1)
        self.tk = np.concatenate([[0.0], self.times])
        self.tau_hi = cfg.force_fraction * model.tau_max[:3]
        self.hard = self.problem.hard_constraints()


class MPCBatch(BatchController):
    """The MPC for M rows (see the module docstring).

    ``cfg``: one :class:`MPCConfig` for every row or one per row. ``estimator``: a stacked
    :class:`~auv_marl.policies.rbfnn.RBFConfig` (rows whose config has ``use_estimator`` off
    ignore it), or None. ``fallback``: a ``BacksteppingBatch`` over the same rows, or None (a failed
    row then commands zero). Counters per row, (M,) integer arrays: :attr:`qp_solves`,
    :attr:`shortcuts`, :attr:`fallbacks`, :attr:`solver_retries`. ``compute``'s info per row:
    ``solver_status`` (a code into :data:`SOLVER_STATUS`, -1 where the row did not compute; the
    text in :attr:`status_text`), ``solve_time`` (a shortcut row's share of its group's batched
    solve), ``iterations``, ``V``, ``fallback``, ``fallbacks``, ``solver_retries``,
    ``command_raw`` (M, 4), ``plan_pos`` (M, N+1, 3) and ``u0`` (M, 3), NaN where none (N the
    longest horizon of the batch)."""

    def __init__(
        self,
        model,
        cfg: MPCConfig | Sequence[MPCConfig],
        scenario,
        rows: int,
        estimator=None,
        fallback=None,
    ):
        cfgs = [cfg] * rows if isinstance(cfg, MPCConfig) else list(cfg)
        if len(cfgs) != rows:
            raise ValueError(f"MPCBatch: {len(cfgs)} configs for {rows} rows")
        bad = [i for i, c in enumerate(cfgs) if not isinstance(c, MPCConfig)]
        if bad:
            raise ValueError(f"MPCBatch: rows {bad[:10]} have no MPCConfig ({type(cfgs[bad[0]]).__name__})")
        if fallback is not None and getattr(fallback, "rows", rows) != rows:
            raise ValueError(f"MPCBatch: the fallback has {fallback.rows} rows, the MPC {rows}")
        self.model, self.rows, self.cfgs = model, rows, cfgs
        self.preview_dt = scenario.observation.preview_dt
        self.radius = scenario.vehicle.radius
        order: dict[MPCConfig, list[int]] = {}
        for i, c in enumerate(cfgs):
            order.setdefault(c, []).append(i)
        self.groups = [_Group(c, np.array(r), model) for c, r in order.items()]
        self.group_of = np.empty(rows, np.int64)
        for k, g in enumerate(self.groups):
            self.group_of[g.rows] = k
        self.horizon = max(g.N for g in self.groups)
        """The longest horizon of the batch: ``plan_pos`` is (M, horizon + 1, 3)."""

        def col(name):
            return np.array([getattr(c, name) for c in cfgs], dtype=float)

        self.filter_wn = col("filter_wn")
        self.heading = HeadingLaws(model, rows, col("heading_wn"), 1.0, col("heading_observer_wn"))
        self.use_estimator = np.array([c.use_estimator for c in cfgs]) & (estimator is not None)
        self.estimator = None
        if self.use_estimator.any():
            from ..rbfnn import RBFNNEstimators

            self.estimator = RBFNNEstimators(estimator, rows)
        self.fallback = fallback
        if fallback is not None:
            fallback.heading = self.heading  # one yaw observer, fed every step by whichever computes
        self.shortcut = True
        """Skip the QP for the rows whose unconstrained minimiser satisfies every inequality (then
        it is the QP's optimum exactly)."""
        self._daqp: list = [None] * rows
        self._clarabel: list = [None] * rows
        Np = self.horizon + 1
        self.t = np.zeros(rows)
        self._dt = 0.0
        self.xc, self.xcd = np.zeros((rows, 3)), np.zeros((rows, 3))
        self.r, self.rv = np.zeros((rows, 3)), np.zeros((rows, 3))
        self.has_xc = np.zeros(rows, bool)
        self.plan_t = np.zeros(rows)
        self.plan_p = np.full((rows, Np, 3), np.nan)
        self.plan_v = np.full((rows, Np, 3), np.nan)
        self.has_plan = np.zeros(rows, bool)
        # the last plan's moves (accelerations per MPC step), the force map they were computed
        # with, and the path's heading rate then: what a plan-playing actuator plays (plan())
        self.u_plan = np.full((rows, self.horizon, 3), np.nan)
        self.u_n = np.array([self.groups[k].N for k in self.group_of], dtype=np.int64)
        self.u_step = col("step")
        self.plan_Af, self.plan_bf = np.zeros((rows, 3, 3)), np.zeros((rows, 3))
        self.plan_r = np.zeros(rows)
        self.fallback_active = np.zeros(rows, bool)
        self.fallbacks = np.zeros(rows, np.int64)
        self.shortcuts = np.zeros(rows, np.int64)
        self.solver_retries = np.zeros(rows, np.int64)
        self.qp_solves = np.zeros(rows, np.int64)
        self.status_text = np.full(rows, "", dtype=object)
        """The last solve's status of every row, in words (DAQP's or Clarabel's, the shortcut's,
        or ``"error: <exception>"``)."""

    # ------------------------------------------------------------------ the step
    def reset(self, rows) -> None:
        rows = np.asarray(rows, bool)
        if self.estimator is not None:
            self.estimator.reset(rows)
        if self.fallback is not None:
            self.fallback.reset(rows)
        self.heading.reset(rows)
        self.has_plan[rows] = False
        self.has_xc[rows] = False
        self.fallback_active[rows] = False
        for c in (self.fallbacks, self.shortcuts, self.solver_retries, self.qp_solves):
            c[rows] = 0
        self.status_text[rows] = ""
        # the solvers' workspaces stay (a row keeps its problem's warm start across episodes)

    def observe(self, F, dt):
        self._dt = dt
        self.t = np.array(F["time"], dtype=float)
        d = F.desired()
        wn = self.filter_wn
        on = wn > 0
        if on.any():
            # the critically damped filter x_c of the desired point, exact over the step for the
            # ramp the last observation predicted: the filter error e = x_c - r then obeys
            # e_ddot = -2 wn e_dot - wn^2 e; a jump of r (a new leader packet) is absorbed by e
            # instead of passing through
            step = on & self.has_xc
            if step.any():
                w = wn[:, None]
                e, ed = self.xc - self.r, self.xcd - self.rv
                ex = np.exp(-w * dt)
                e_new = (e + (ed + w * e) * dt) * ex
                ed_new = (ed - w * (ed + w * e) * dt) * ex
                s = step[:, None]
                self.xc = np.where(s, self.r + self.rv * dt + e_new, self.xc)
                self.xcd = np.where(s, self.rv + ed_new, self.xcd)
            init = on & ~self.has_xc
            if init.any():
                self.xc[init], self.xcd[init] = F["pos"][init], F["vel_ned"][init]
                self.has_xc |= init
            self.r = np.where(on[:, None], d.p, self.r)
            self.rv = np.where(on[:, None], d.v, self.rv)
        info = {"yaw_estimate": self.heading.observe(F, dt)}
        if self.fallback is not None and self.fallback_active.any():
            self.fallback.observe(F, dt)  # every row's; only the active rows' state is ever used
        if self.estimator is not None:
            est = self.estimator.correct(F["vel_ned"], dt)
            info["estimate"] = np.where(self.use_estimator[:, None], est, np.nan)
        return info

    def compute(self, F, rows):
        M, Np = self.rows, self.horizon + 1
        rows = np.asarray(rows, bool)
        d = F.desired()
        status = np.full(M, -1, np.int16)
        secs = np.full(M, np.nan)
        iters = np.full(M, -1, np.int64)
        ok = np.zeros(M, bool)
        u0 = np.full((M, 3), np.nan)
        u_seq = np.full((M, self.horizon, 3), np.nan)
        plan_p = np.full((M, Np, 3), np.nan)
        plan_v = np.full((M, Np, 3), np.nan)
        idx = np.flatnonzero(rows)
        A_f = np.zeros((M, 3, 3))
        b_f = np.zeros((M, 3))
        if idx.size:
            f_hat = None
            if self.estimator is not None:
                f_hat = np.where(self.use_estimator[idx, None], self.estimator.estimate[idx], 0.0)
            A_f[idx], b_f[idx] = force_maps(self.model, _Rows(F, idx), f_hat)
        for k, g in enumerate(self.groups):
            gi = idx[self.group_of[idx] == k]
            if gi.size:
                self._plan(g, F, d, gi, A_f, b_f, status, secs, iters, ok, u0, plan_p, plan_v, u_seq)
        pos, vel = F["pos"], F["vel_ned"]
        V = 0.5 * (np.sum((pos - d.p) ** 2, axis=1) + np.sum((vel - d.v) ** 2, axis=1))
        fail = rows & ~ok
        good = rows & ok
        out = np.zeros((M, 4))
        if fail.any():
            self.fallbacks[fail] += 1
            if self.fallback is not None:
                new = fail & ~self.fallback_active
                if new.any():  # cold start: its filter begins at the current virtual control
                    self._cold_start(F, new)
                self.fallback_active |= fail
                cmd, _ = self.fallback.law(F)
                out[fail] = cmd[fail]
            self.has_plan[fail] = False
        raw = np.full((M, 4), np.nan)
        if good.any():
            self.fallback_active[good] = False  # the backstepping law runs only while the MPC fails
            tau = np.einsum("mij,mj->mi", A_f[good], u0[good]) + b_f[good]
            n_yaw = self.heading.command(F["euler"][:, 2], F["nu"][:, 5], d.psi, d.r)[good]
            cmd = commands(self.model, tau, n_yaw)
            out[good] = cmd
            raw[good] = cmd
            self.plan_t[good] = self.t[good]
            self.plan_p[good], self.plan_v[good] = plan_p[good], plan_v[good]
            self.u_plan[good], self.plan_Af[good], self.plan_bf[good] = u_seq[good], A_f[good], b_f[good]
            self.plan_r[good] = d.r[good]
            self.has_plan[good] = True
        info = {
            "solver_status": status,
            "solve_time": secs,
            "iterations": iters,
            "V": np.where(rows, V, np.nan),
            "solver_retries": self.solver_retries.copy(),
            "fallback": fail,
            "fallbacks": self.fallbacks.copy(),
            "command_raw": raw,
            "plan_pos": np.where(good[:, None, None], plan_p, np.nan),
            "u0": np.where(good[:, None], u0, np.nan),
        }
        return out, info

    def plan(self, F, command, trig, moves: int, dt: float) -> np.ndarray:
        """(M, moves, 4) the plans a plan-playing actuator plays from this step (the rows ``trig``
        that have just planned; the others hold ``command``): move j is the planned acceleration of
        the MPC step that holds t + j dt, mapped to forces by the force map of the solve (the
        trigger's state; the damping along the plan is not re-linearised), with the heading law's
        set-point advanced at the path's heading rate (set-point mode) or its moment held."""
        plans = np.repeat(np.asarray(command, float)[:, None], moves, axis=1)
        rows = np.asarray(trig, bool) & self.has_plan & (self.plan_t == self.t)
        if not rows.any():
            return plans
        idx = np.flatnonzero(rows)
        for j in range(1, moves):
            blk = np.minimum((j * dt / self.u_step[idx] + 1e-9).astype(np.int64), self.u_n[idx] - 1)
            u = self.u_plan[idx, blk]
            tau = np.einsum("mij,mj->mi", self.plan_Af[idx], u) + self.plan_bf[idx]
            if self.model.heading_setpoint:
                n_yaw = dynamics.wrap_angle(np.pi * plans[idx, 0, 3] + self.plan_r[idx] * j * dt) / np.pi
            else:
                n_yaw = plans[idx, 0, 3] * self.model.cmd_scale[3]
            plans[idx, j] = commands(self.model, tau, n_yaw)
        return plans

    def intent(self, F, command, info=None) -> np.ndarray:
        """(M, 3) the NED acceleration each row intends now: its plan's, in the MPC step that holds
        the time since the plan (the plan's acceleration model includes the estimate of the unknown
        term where the MPC uses one); without a plan (a fallback row), the nominal model's under the
        held command."""
        acc = nominal_intent(self.model, F, command)
        rows = np.flatnonzero(self.has_plan & ~self.fallback_active)
        if rows.size:
            blk = np.minimum(
                ((self.t[rows] - self.plan_t[rows]) / self.u_step[rows] + 1e-9).astype(np.int64),
                self.u_n[rows] - 1,
            )
            acc[rows] = self.u_plan[rows, blk]
        return acc

    def commit(self, F, command, triggered) -> None:
        self.heading.commit(command)
        if self.estimator is not None:
            m = self.model
            a_nom = ned_accelerations(m, F, tau6_rows(m, command), setpoint_inputs(m, command, F))
            self.estimator.predict(F["vel_ned"], a_nom, F["vel_ned"], self._dt)

    # ------------------------------------------------------------------ internals
    def _cold_start(self, F, new: np.ndarray) -> None:
        """Reset and observe the fallback in the rows ``new`` only (the others, active or not,
        keep their state: the batched law observes every row at once)."""
        fb = self.fallback
        parts = [(fb, n) for n in ("started", "xi", "x_c", "x_c_dot")]
        if getattr(fb, "filter", None) is not None:
            parts += [(fb.filter, "phi1"), (fb.filter, "phi2")]
        saved = [(obj, n, getattr(obj, n).copy()) for obj, n in parts]
        fb.reset(new)
        fb.observe(F, self._dt)
        keep = ~new
        for obj, n, old in saved:
            cur = np.array(getattr(obj, n))
            cur[keep] = old[keep]
            setattr(obj, n, cur)

    def _reference(self, g: _Group, F, d, gi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired (p, v, a) (R, N, 3) over the horizon: the leader's reference preview
        (interpolated, acceleration by finite differences; its packet extrapolated without a
        preview), or the extrapolated leader packet plus the offset for a follower, through the
        reference filter's decaying error."""
        R, N, times = gi.size, g.N, g.times
        valid = ~(F["ref_valid"][gi] < 0.5)
        leader = F["role"][gi] > 0.5
        rp, rv, ra = F["ref_pos"][gi], F["ref_vel"][gi], F["ref_acc"][gi]
        pr, vr, ar = np.zeros((R, N, 3)), np.zeros((R, N, 3)), np.zeros((R, N, 3))
        fol = valid & ~leader
        if fol.any():
            tau = F["ref_age"][gi][fol][:, None] + times
            p, v, a = extrapolate_packet(rp[fol][:, None], rv[fol][:, None], ra[fol][:, None], tau)
            pr[fol], vr[fol], ar[fol] = p + F["offset"][gi][fol][:, None], v, a
        lead = valid & leader
        if lead.any():
            prev_p, prev_v = F["preview_pos"][gi][lead], F["preview_vel"][gi][lead]
            P = prev_p.shape[1]
            if P == 0:
                sel = (rp[lead][:, None], rv[lead][:, None], ra[lead][:, None])
                pr[lead], vr[lead], ar[lead] = extrapolate_packet(*sel, times)
            else:
                tk = self.preview_dt * np.arange(0, P + 1)
                pp = np.concatenate([rp[lead][:, None], prev_p], axis=1)
                pv = np.concatenate([rv[lead][:, None], prev_v], axis=1)
                acc = np.gradient(pv, tk, axis=1)
                acc[:, 0] = ra[lead]
                pr[lead], vr[lead], ar[lead] = (
                    _interp(times, tk, pp),
                    _interp(times, tk, pv),
                    _interp(times, tk, acc),
                )
        inv = ~valid
        if inv.any():
            pr[inv] = F["pos"][gi][inv][:, None]
        wn = g.cfg.filter_wn
        filt = self.has_xc[gi] if wn > 0 else np.zeros(R, bool)
        if filt.any():
            e0 = (self.xc[gi] - d.p[gi])[:, None]
            ed0 = (self.xcd[gi] - d.v[gi])[:, None]
            t = times[None, :, None]
            ex = np.exp(-wn * t)
            f = filt[:, None, None]
            pr = np.where(f, pr + (e0 + (ed0 + wn * e0) * t) * ex, pr)
            vr = np.where(f, vr + (ed0 - wn * (ed0 + wn * e0) * t) * ex, vr)
        return pr, vr, ar

    def _avoidance(self, g: _Group, F, gi, pr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normals, centres (R, ns, N, 3) and distances (R, ns) of the linearised half-spaces
        (the package docstring): the first ``n_obstacles`` valid obstacle slots, then the first
        ``n_neighbours`` valid neighbours, about the previous plan shifted by the elapsed time."""
        cfg, R, N, ns = g.cfg, gi.size, g.N, g.ns
        normals, centres = np.zeros((R, ns, N, 3)), np.zeros((R, ns, N, 3))
        dists = np.full((R, ns), -1e3)
        if ns == 0:
            return normals, centres, dists
        lin = pr
        hp = self.has_plan[gi]
        if hp.any():
            k = gi[hp]
            tq = (self.t[k] - self.plan_t[k])[:, None] + g.times
            pp, pv = self.plan_p[k, : N + 1], self.plan_v[k, : N + 1]
            shifted = _interp(tq, g.tk, pp)
            beyond = tq > g.tk[-1]
            if beyond.any():
                ext = pp[:, -1, None, :] + (tq - g.tk[-1])[..., None] * pv[:, -1, None, :]
                shifted = np.where(beyond[..., None], ext, shifted)
            lin = pr.copy()
            lin[hp] = shifted
        pos = F["pos"][gi]
        for s, has, j in _nth_valid(F["obs_valid"][gi] > 0.5, cfg.n_obstacles):
            c = pos + F["obs_rel"][gi, j]
            cyl = F["obs_kind"][gi, j] > 0.5
            diff = lin - c[:, None]
            diff[..., 2] = np.where(cyl[:, None], 0.0, diff[..., 2])
            nrm = np.linalg.norm(diff, axis=-1, keepdims=True)
            away = pos - c
            away[:, 2] = np.where(cyl, 0.0, away[:, 2])
            away = away / np.maximum(np.linalg.norm(away, axis=-1), 1e-9)[:, None]
            n = np.where(nrm > 1e-6, diff / np.maximum(nrm, 1e-9), away[:, None])
            normals[has, s], centres[has, s] = n[has], c[has][:, None]
            dists[has, s] = F["obs_radius"][gi, j][has] + self.radius + cfg.obstacle_margin
        for s, has, j in _nth_valid(F["nb_valid"][gi] > 0.5, cfg.n_neighbours):
            age = F["nb_age"][gi, j]
            cj = (
                F["nb_pos"][gi, j][:, None]
                + (age[:, None] + g.times)[..., None] * F["nb_vel"][gi, j][:, None]
            )
            diff = lin - cj
            nrm = np.linalg.norm(diff, axis=-1, keepdims=True)
            n = np.where(nrm > 1e-6, diff / np.maximum(nrm, 1e-9), np.array([1.0, 0.0, 0.0]))
            slot = cfg.n_obstacles + s
            normals[has, slot], centres[has, slot] = n[has], cj[has]
            dists[has, slot] = 2 * self.radius + cfg.separation_margin
        return normals, centres, dists

    def _plan(
        self, g: _Group, F, d, gi, A_f, b_f, status, secs, iters, ok, u0, plan_p, plan_v, u_seq
    ) -> None:
        """Plan the rows ``gi`` of group ``g``: the batched unconstrained minimiser where it is
        feasible, a QP per row elsewhere; fills the per-row outputs (``u_seq``: the planned moves)."""
        N, R = g.N, gi.size
        p0, v0 = F["pos"][gi], F["vel_ned"][gi]
        pr, vr, ar = self._reference(g, F, d, gi)
        normals, centres, dists = self._avoidance(g, F, gi, pr)
        cq = g.problem.condensed
        todo = np.ones(R, bool)
        t0 = time.perf_counter()
        u, p, v, finite, grad = cq.unconstrained_rows(p0, v0, pr, vr, ar)
        if not finite.all():  # the per-row solve raises on non-finite data: those rows fall back
            bad = gi[~finite]
            self.status_text[bad] = "error: ValueError: array must not contain infs or NaNs"
            status[bad] = _CODE["error"]
            secs[bad], iters[bad] = 0.0, 0
            todo &= finite
        if self.shortcut:
            feas = finite & cq.feasible_rows(u, p, A_f[gi], b_f[gi], g.tau_hi, normals, centres, dists)
            if feas.any():
                fi = gi[feas]
                self.shortcuts[fi] += 1
                self.status_text[fi] = SHORTCUT_STATUS
                status[fi] = _CODE[SHORTCUT_STATUS]
                secs[fi] = (time.perf_counter() - t0) / R
                iters[fi] = 0
                ok[fi] = True
                u0[fi] = u[feas, 0]
                u_seq[fi, :N] = u[feas]
                plan_p[fi, 0], plan_p[fi, 1 : N + 1] = p0[feas], p[feas]
                plan_v[fi, 0], plan_v[fi, 1 : N + 1] = v0[feas], v[feas]
                todo &= ~feas
        qi = np.flatnonzero(todo)  # the rows whose constraints bind: a QP each
        if qi.size and g.cfg.qp_solver == "daqp":  # first all at once, without the avoidance rows
            tb = time.perf_counter()
            qg = gi[qi]
            ub, solved, it = cq.box_rows(grad[qi], A_f[qg], b_f[qg], g.tau_hi)
            pb, vb = cq.predict_rows(p0[qi], v0[qi], ub)
            solved &= np.isfinite(ub).all(axis=(1, 2))
            # the optimum without the avoidance rows is the QP's where it satisfies them (at s = 0;
            # within the shortcut's 1e-9)
            solved &= cq.feasible_rows(
                ub, pb, A_f[qg], b_f[qg], g.tau_hi, normals[qi], centres[qi], dists[qi]
            )
            if solved.any():
                si, rows = gi[qi[solved]], qi[solved]
                self.qp_solves[si] += 1
                self.status_text[si] = ACTIVE_SET_STATUS
                status[si] = _CODE[ACTIVE_SET_STATUS]
                secs[si] = (time.perf_counter() - tb) / qi.size
                iters[si] = it[solved]
                ok[si] = True
                u0[si] = ub[solved, 0]
                u_seq[si, :N] = ub[solved]
                plan_p[si, 0], plan_p[si, 1 : N + 1] = p0[rows], pb[solved]
                plan_v[si, 0], plan_v[si, 1 : N + 1] = v0[rows], vb[solved]
                qi = qi[~solved]
        if not qi.size:
            return
        prepared, build = None, 0.0
        if g.cfg.qp_solver == "daqp":  # their condensed data at once; the loop only solves
            tb = time.perf_counter()
            qg = gi[qi]
            prepared = cq.qp_rows(
                grad[qi], p0[qi], v0[qi], A_f[qg], b_f[qg], g.tau_hi, normals[qi], centres[qi], dists[qi]
            )
            build = (time.perf_counter() - tb) / qi.size
        for n, k in enumerate(qi):
            i = gi[k]
            qp = QPData(
                p0[k], v0[k], pr[k], vr[k], ar[k], A_f[i], b_f[i], g.tau_hi, normals[k], centres[k], dists[k]
            )
            self.qp_solves[i] += 1
            try:
                row = None if prepared is None else tuple(a[n] for a in prepared)
                uu, pp, pv, st, it, sec, slack = self._solve(g, i, qp, row, build)
                good = (st.startswith("Solved") or st == "AlmostSolved") and bool(np.all(np.isfinite(uu)))
                if good and g.hard:
                    good = bool(np.all(slack <= 1e-6)) if slack.size else True
            except Exception as e:  # a solver crash must not crash the batch
                st, it, sec, good = f"error: {type(e).__name__}: {e}", 0, 0.0, False
            self.status_text[i] = st
            status[i], iters[i], secs[i], ok[i] = _status_code(st), it, sec, good
            if good:
                u0[i] = uu[0]
                u_seq[i, :N] = uu
                plan_p[i, : N + 1], plan_v[i, : N + 1] = pp, pv

    def _solve(self, g: _Group, i: int, qp: QPData, prepared, build: float):
        """One row's QP: DAQP on the row's ``prepared`` condensed data with its own warm-started
        model (in the force coordinates, the avoidance half-spaces screened; ``build``: its share
        of the batched data's time),
        Clarabel (the row's own solver) when DAQP fails. Returns (u, p_0..p_N, v_0..v_N, status,
        iterations, seconds, slacks)."""
        prob, N = g.problem, g.N
        p0, v0 = np.asarray(qp.p0, float), np.asarray(qp.v0, float)
        secs = 0.0
        if g.cfg.qp_solver == "daqp":
            cq = prob.condensed
            cq.workspace = self._daqp[i]
            try:
                sol = Solution(*prob.solve_daqp_prepared(*prepared))
            finally:
                self._daqp[i], cq.workspace = cq.workspace, None
            sol = sol._replace(seconds=sol.seconds + build)
            if sol.status.startswith("Solved") and np.all(np.isfinite(sol.u)):
                return (
                    sol.u,
                    np.vstack([p0, sol.p]),
                    np.vstack([v0, sol.v]),
                    sol.status,
                    sol.iterations,
                    sol.seconds,
                    sol.s,
                )
            secs = sol.seconds
            self.solver_retries[i] += 1  # DAQP failed: the same QP by Clarabel
        q, b, Av = prob.data(qp)
        sq = prob.sparse
        sq.workspace = self._clarabel[i]
        try:
            z, status, iters, secs2 = prob.solve(q, b, Av)
        finally:
            self._clarabel[i], sq.workspace = sq.workspace, None
        ix = prob.index
        u = z[: ix.nu].reshape(N, 3)
        x = z[ix.nu : ix.nu + ix.nx].reshape(N, 6)
        return (
            u,
            np.vstack([p0, x[:, :3]]),
            np.vstack([v0, x[:, 3:]]),
            status,
            iters,
            secs + secs2,
            z[ix.nu + ix.nx :],
        )

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_daqp"] = [None] * self.rows  # the solvers' workspaces are rebuilt at the next solve
        state["_clarabel"] = [None] * self.rows
        return state


class _Rows:
    """Some rows of a :class:`~auv_marl.policies.batch.Fields` (what ``force_maps`` reads)."""

    def __init__(self, F, idx: np.ndarray):
        self.F, self.idx, self.rows = F, idx, idx.size

    def __getitem__(self, name: str) -> np.ndarray:
        return self.F[name][self.idx]
