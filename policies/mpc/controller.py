"""The per-agent MPC controller: reference (command-filtered), avoidance half-spaces, the QP
(DAQP by default, Clarabel as the retry), the backstepping fallback."""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import numpy as np

from ..base import Controller
from ..common import HeadingLaw, NominalModel, desired_motion, leader_preview
from ..rbfnn import RBFConfig, RBFNNEstimator
from .config import MPCConfig
from .index import QPData, Solution
from .problem import MPCProblem

__all__ = ["MPCController", "Plan"]


class Plan(NamedTuple):
    """What :meth:`MPCController.plan` returns."""

    u: np.ndarray
    """Inputs (N, 3); the first becomes the held command."""
    p: np.ndarray
    """Planned positions p_0..p_N (N+1, 3), p_0 measured."""
    v: np.ndarray
    """Planned velocities (N+1, 3)."""
    status: str
    iterations: int
    seconds: float
    A_f: np.ndarray
    """The force map used (tau_xyz = A_f u + b_f)."""
    b_f: np.ndarray
    slack: np.ndarray
    """Avoidance slacks (ns,)."""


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

    def plan(self, f) -> Plan:
        """Solve the QP for observation fields ``f``."""
        f_hat = self.estimator.estimate if self.estimator is not None else None
        A_f, b_f = self.model.force_map(f, f_hat)
        pr, vr, ar = self._reference(f)
        normals, centres, dists = self._avoidance(f, pr)
        p0, v0 = np.asarray(f["pos"], float), np.asarray(f["vel_ned"], float)
        N = self.cfg.horizon
        prob = self.problem
        qp = QPData(p0, v0, pr, vr, ar, A_f, b_f, self.tau_hi, normals, centres, dists)
        if self.shortcut:
            t0 = time.perf_counter()
            u, p, v = prob.unconstrained(p0, v0, pr, vr, ar)
            if prob.feasible(u, p, qp):
                secs = time.perf_counter() - t0
                self.shortcuts += 1
                return Plan(
                    u,
                    np.vstack([p0, p]),
                    np.vstack([v0, v]),
                    "Solved (unconstrained optimum feasible)",
                    0,
                    secs,
                    A_f,
                    b_f,
                    np.zeros(prob.ns),
                )
        self.qp_solves = getattr(self, "qp_solves", 0) + 1  # a real QP (the shortcut solves none)
        secs = 0.0
        if self.cfg.qp_solver == "daqp":
            sol = Solution(*prob.solve_daqp(qp))
            if sol.status.startswith("Solved") and np.all(np.isfinite(sol.u)):
                return Plan(
                    sol.u,
                    np.vstack([p0, sol.p]),
                    np.vstack([v0, sol.v]),
                    sol.status,
                    sol.iterations,
                    sol.seconds,
                    A_f,
                    b_f,
                    sol.s,
                )
            secs = sol.seconds
            self.solver_retries += 1  # DAQP failed: the same QP by Clarabel
        q, b, Av = prob.data(qp)
        z, status, iters, secs2 = prob.solve(q, b, Av)
        ix = prob.index
        u = z[: ix.nu].reshape(N, 3)
        x = z[ix.nu : ix.nu + ix.nx].reshape(N, 6)
        pp = np.vstack([p0, x[:, :3]])
        pv = np.vstack([v0, x[:, 3:]])
        return Plan(u, pp, pv, status, iters, secs + secs2, A_f, b_f, z[ix.nu + ix.nx :])

    def compute(self, f):
        try:
            u, pp, pv, status, iters, secs, A_f, b_f, slack = self.plan(f)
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
