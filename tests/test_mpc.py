"""Tests of the MPC (policies/mpc/): the cvxpy statement is DPP, the direct Clarabel path solves
the same QP, the unconstrained problem is the finite-horizon LQ of a Riccati recursion, the command
stays within the force limits, infeasibility and solver failures fall back without raising, no
collision among the obstacles, solver diagnostics on trigger steps; and the batched MPC's rows
(:class:`~auv_marl.policies.mpc.MPCBatch`): a row computes what it computes alone, whatever the
configs, solvers and failures of the rows beside it.

Closed-loop episodes come from the session-wide run cache of ``tests/test_policies.py`` (the
paper_wc1 mpc episode is shared with the formation tests there).
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from auv_marl.formation import FormationEnv
from auv_marl.obstacles import Sphere
from auv_marl.policies.batch import BatchPolicy, Fields
from auv_marl.policies.common import NominalModel, extrapolate_packet, force_maps
from auv_marl.policies.mpc import SOLVER_STATUS, MPCBatch, MPCConfig, MPCProblem, QPData, terminal_weight
from auv_marl.policies.registry import build, build_batch, make_team, period_params
from auv_marl.policies.triggers import PeriodicBatch
from auv_marl.reference import Line
from auv_marl.scenarios import load_scenario
from auv_marl.vehicles import Vehicle

from .test_policies import LINE, SEED, runs, single  # noqa: F401  (runs: the session-wide run cache fixture)

#: the MPC sampled every step, with the gains tuned for period 1
MPC_EVERY_STEP = period_params("mpc", 1, "heading")


# ============================================================================ the QP itself
@pytest.mark.parametrize(
    "cfg",
    [
        MPCConfig(),
        MPCConfig(slack_penalty=0.0),
        MPCConfig(n_obstacles=0, n_neighbours=0),
        MPCConfig(horizon=5, step=0.5),
    ],
    ids=["default", "hard", "no-slots", "short"],
)
def test_cvxpy_statement_is_dpp(cfg):
    prob, par, var = MPCProblem(cfg).cvxpy_problem()
    assert prob.is_dpp()
    assert prob.is_dcp()
    assert var["u"].shape == (cfg.horizon, 3)


def test_cvxpy_statement_is_dpp_on_the_clarabel_path():
    """``is_dpp()`` checks the conic path; Clarabel takes quadratic objectives, and on that path
    cvxpy (1.9) wants quad_form's argument parameter-free (a parameter-affine one made the solve
    warn 'not DPP' and re-canonicalise every time). ``enforce_dpp=True`` raises instead of warning."""
    cfg = MPCConfig()
    prob, par, _ = MPCProblem(cfg).cvxpy_problem()
    data = _case(np.random.default_rng(0), "free", cfg)
    _set_parameters(par, data)
    prob.solve(solver=cp.CLARABEL, enforce_dpp=True)
    assert prob.status == cp.OPTIMAL


def _case(rng, kind: str, cfg: MPCConfig):
    """Random data of one solve: (p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists).

    A_f, b_f come from the nominal force map at a random attitude (roll, pitch small, any yaw) and
    body velocity, with a random estimate of the unknown term. ``kind``:
    free      reference close by, no avoidance slot active: the unconstrained optimum is feasible
    force     reference 6-12 m away: the force limits bind
    obstacle  an obstacle (and a moving neighbour) across the straight path to the reference
    random    a bit of everything
    """
    N, h = cfg.horizon, cfg.step
    ns = cfg.n_obstacles + cfg.n_neighbours
    model = NominalModel(Vehicle())
    euler = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi)])
    nu = np.r_[rng.normal(scale=0.2, size=3), rng.normal(scale=0.05, size=3)]
    A, b = force_maps(model, {"euler": euler[None], "nu": nu[None]}, rng.normal(scale=0.2, size=(1, 3)))
    A_f, b_f = A[0], b[0]
    tau_hi = cfg.force_fraction * model.tau_max[:3]
    t = h * np.arange(1, N + 1)[:, None]
    p0 = rng.normal(scale=3.0, size=3)
    v0 = rng.normal(scale=0.15, size=3)
    vref = rng.normal(scale=0.15, size=3)
    if kind == "free":
        target = p0 + rng.normal(scale=0.1, size=3)
    elif kind == "force":
        d = rng.normal(size=3)
        target = p0 + d / np.linalg.norm(d) * rng.uniform(6.0, 12.0)
    else:
        d = rng.normal(size=3)
        target = p0 + d / np.linalg.norm(d) * rng.uniform(3.0, 5.0)
    pr = target + t * vref
    vr = np.broadcast_to(vref, (N, 3)).copy()
    ar = rng.normal(scale=0.02, size=(N, 3))
    normals, centres, dists = np.zeros((ns, N, 3)), np.zeros((ns, N, 3)), np.full(ns, -1e3)
    if kind in ("obstacle", "random") and ns:
        lin = p0 + (pr - p0) * np.linspace(0.0, 1.0, N)[:, None]  # a straight-line "previous plan"
        mid = p0 + 0.5 * (target - p0)
        side = np.cross(target - p0, rng.normal(size=3))
        c = mid + 0.1 * side / np.linalg.norm(side)  # almost on the path
        n = lin - c
        normals[0] = n / np.linalg.norm(n, axis=1, keepdims=True)
        centres[0] = c
        dists[0] = 1.0
        if cfg.n_neighbours:  # a neighbour moving across
            j = cfg.n_obstacles
            cj = mid + np.outer(t[:, 0] - t[-1, 0] / 2, np.cross(target - p0, [0, 0, 1.0]) / 10)
            n = lin - cj
            normals[j] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
            centres[j] = cj
            dists[j] = 0.8
    if kind == "random":
        pr += rng.normal(scale=2.0, size=3)
        if cfg.n_obstacles > 1:  # an active slot far away (satisfied) next to the binding one
            normals[1] = np.broadcast_to([1.0, 0.0, 0.0], (N, 3))
            centres[1] = p0 - [30.0, 0.0, 0.0]
            dists[1] = 1.0
    return QPData(p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists)


def _set_parameters(par, data):
    p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists = data
    par["p0"].value, par["v0"].value = p0, v0
    par["pr"].value, par["vr"].value, par["ar"].value = pr, vr, ar
    par["A_f"].value, par["b_f"].value, par["tau_hi"].value = A_f, b_f, tau_hi
    for j in range(len(dists)):
        par["normals"][j].value = normals[j]
        par["rhs"][j].value = dists[j] + np.einsum("ki,ki->k", normals[j], centres[j])


def _cvxpy_solve(cvx, data, cfg):
    prob, par, var = cvx
    _set_parameters(par, data)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL, prob.status
    return var["u"].value, var["p"].value, var["v"].value


def _direct_solve(prob: MPCProblem, data):
    q, b, Av = prob.data(data)
    z, status, iters, secs = prob.solve(q, b, Av)
    assert status.startswith("Solved"), status
    N = prob.N
    x = z[3 * N : 9 * N].reshape(N, 6)
    return z[: 3 * N].reshape(N, 3), x[:, :3], x[:, 3:], z[9 * N :]


@pytest.mark.parametrize("cfg", [MPCConfig(), MPCConfig(slack_penalty=0.0)], ids=["soft", "hard"])
def test_direct_clarabel_path_equals_the_cvxpy_formulation(cfg):
    """Same u and states to ~1e-4 (relative to the values' size, which reach ~6 m/s^2 and ~10 m):
    Clarabel's own tolerance is 1e-8 on a problem whose hard-constraint variant carries a 1e6
    slack penalty, which costs a few digits."""
    prob = MPCProblem(cfg)  # one instance for every data set: the first solve builds, the rest update
    cvx = prob.cvxpy_problem()
    rng = np.random.default_rng(42)
    seen = {"feasible": 0, "binding": 0}
    for kind in ["free", "force", "obstacle", "random", "free", "force", "obstacle", "random"]:
        data = _case(rng, kind, cfg)
        u1, p1, v1, s1 = _direct_solve(prob, data)
        u2, p2, v2 = _cvxpy_solve(cvx, data, cfg)
        np.testing.assert_allclose(u1, u2, rtol=1e-4, atol=1e-4, err_msg=kind)
        np.testing.assert_allclose(p1, p2, rtol=1e-4, atol=1e-4, err_msg=kind)
        np.testing.assert_allclose(v1, v2, rtol=1e-4, atol=1e-4, err_msg=kind)
        if cfg.slack_penalty <= 0:
            assert np.all(s1 < 1e-6)
        p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists = data
        uu, pu, vu = prob.unconstrained(p0, v0, pr, vr, ar)
        if prob.feasible(uu, pu, data):
            seen["feasible"] += 1
            np.testing.assert_allclose(uu, u1, atol=1e-5)
            np.testing.assert_allclose(uu, u2, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(pu, p2, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(vu, v2, rtol=1e-4, atol=1e-4)
        else:
            assert kind != "free"
            seen["binding"] += 1
            assert np.abs(uu - u1).max() > 1e-3  # a constraint really binds in this case
        # and the optimum respects what it must (up to the solver's tolerance)
        force = u1 @ A_f.T + b_f
        assert np.all(np.abs(force) <= tau_hi + 1e-5)
    assert seen["feasible"] >= 2 and seen["binding"] >= 4, seen


def _daqp_solve(prob: MPCProblem, data):
    u, p, v, s, status, iters, secs = prob.solve_daqp(data)
    assert status.startswith("Solved"), status
    return u, p, v, s


@pytest.mark.parametrize(
    "cfg",
    [
        MPCConfig(),
        MPCConfig(slack_penalty=0.0),
        MPCConfig(n_obstacles=0, n_neighbours=0),
        MPCConfig(horizon=5, step=0.5),
    ],
    ids=["soft", "hard", "no-slots", "short"],
)
def test_condensed_daqp_path_equals_the_cvxpy_formulation(cfg):
    """The condensed QP (states eliminated) solved by DAQP, warm started across the data sets of one
    instance, gives the cvxpy statement's u, p, v, and the slacks (which bind in the obstacle cases
    of the soft problem only if the penalty is not exact)."""
    prob = MPCProblem(cfg)
    cvx = prob.cvxpy_problem()
    rng = np.random.default_rng(42)
    binding = 0
    for kind in ["free", "force", "obstacle", "random", "free", "force", "obstacle", "random"]:
        data = _case(rng, kind, cfg)
        u1, p1, v1, s1 = _daqp_solve(prob, data)
        u2, p2, v2 = _cvxpy_solve(cvx, data, cfg)
        np.testing.assert_allclose(u1, u2, rtol=1e-4, atol=1e-4, err_msg=kind)
        np.testing.assert_allclose(p1, p2, rtol=1e-4, atol=1e-4, err_msg=kind)
        np.testing.assert_allclose(v1, v2, rtol=1e-4, atol=1e-4, err_msg=kind)
        assert np.all(s1 >= -1e-9) and (cfg.slack_penalty > 0 or np.all(s1 < 1e-6))
        p0, v0, pr, vr, ar, A_f, b_f, tau_hi, normals, centres, dists = data
        assert np.all(np.abs(u1 @ A_f.T + b_f) <= tau_hi + 1e-6)
        lhs = np.einsum("jki,ki->jk", normals, p1) - np.einsum("jki,jki->jk", normals, centres)
        assert np.all(lhs + s1[:, None] >= dists[:, None] - 1e-6)
        uu, pu, _ = prob.unconstrained(p0, v0, pr, vr, ar)
        binding += not prob.feasible(uu, pu, data)
    assert binding >= 4


def test_daqp_failure_is_retried_by_clarabel():
    """A DAQP failure is not a fallback: the same QP goes to Clarabel, and the step keeps the MPC's
    command (counted in solver_retries)."""
    sc = _inside_obstacle_scenario()
    env = FormationEnv(sc)
    team = build("mpc", sc, env.layout, MPC_EVERY_STEP)
    ctrl = team.policy.controller
    ctrl.shortcut = False
    assert ctrl.cfgs[0].qp_solver == "daqp"
    (group,) = ctrl.groups
    prob = group.problem

    def failing(*data):
        u = np.zeros((prob.N, 3))
        return u, u, u, np.zeros(prob.ns), "MaxIterations", 1000, 0.01

    prob.solve_daqp_prepared = failing
    obs, _ = env.reset(seed=SEED)
    team.reset(SEED)
    for _ in range(3):
        actions = team.act(obs)
        info = team.infos["auv_0"]
        status = SOLVER_STATUS[info["solver_status"]]
        assert info["fallback"] is False and status.startswith("Solved"), status
        assert ctrl.status_text[0] == status  # Clarabel's words
        obs, *_ = env.step(actions)
    assert ctrl.solver_retries[0] >= 3 and ctrl.fallbacks[0] == 0


def test_a_used_problem_pickles_and_solves_the_same_after():
    """Solver workspaces (Clarabel's, DAQP's) are dropped on pickling and rebuilt at the next solve:
    a team can be sent to a worker process mid-run."""
    import pickle

    cfg = MPCConfig()
    prob = MPCProblem(cfg)
    rng = np.random.default_rng(9)
    first, second = _case(rng, "obstacle", cfg), _case(rng, "random", cfg)
    _daqp_solve(prob, first), _direct_solve(prob, first)
    copy = pickle.loads(pickle.dumps(prob))
    for solve in (_daqp_solve, _direct_solve):
        np.testing.assert_allclose(solve(copy, second)[0], solve(prob, second)[0], atol=1e-6)


def test_a_fresh_problem_and_an_updated_one_agree():
    """The data-update path (values of A under the fixed pattern, q, b) solves the new problem,
    not a mix with the old one (agreement to the solver's tolerance; the update keeps the first
    set-up's equilibration, so the iterates are not bit-identical)."""
    cfg = MPCConfig()
    reused = MPCProblem(cfg)
    rng = np.random.default_rng(5)
    for kind in ["obstacle", "force", "random"]:
        data = _case(rng, kind, cfg)
        a = _direct_solve(reused, data)[0]
        b = _direct_solve(MPCProblem(cfg), data)[0]
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _riccati_gains(h, q_pos, q_vel, r, N, Pf):
    """Backward recursion of  min sum_{k=0}^{N-1} r u_k^2 + sum_{k=1}^{N-1} x_k' Q x_k + x_N' Pf x_N
    for one axis x = (p, v), x_{k+1} = A x_k + B u_k; gains K_0..K_{N-1} with u_k = -K_k x_k."""
    A = np.array([[1.0, h], [0.0, 1.0]])
    B = np.array([[h * h / 2], [h]])
    Q = np.diag([q_pos, q_vel])
    P = Pf
    K = [None] * N
    for k in range(N - 1, -1, -1):
        K[k] = np.linalg.solve(r + B.T @ P @ B, B.T @ P @ A)
        P = (Q if k >= 1 else np.zeros((2, 2))) + A.T @ P @ (A - B @ K[k])
    return A, B, K


@pytest.mark.parametrize(
    "cfg",
    [MPCConfig(), MPCConfig(horizon=8, step=0.3, q_pos=2.0, q_vel=0.5, r_acc=3.0)],
    ids=["default", "other"],
)
def test_unconstrained_mpc_is_the_finite_horizon_lq_solution(cfg):
    N, h = cfg.horizon, cfg.step
    Pf = terminal_weight(h, cfg.q_pos, cfg.q_vel, cfg.r_acc)
    A, B, K = _riccati_gains(h, cfg.q_pos, cfg.q_vel, cfg.r_acc, N, Pf)
    rng = np.random.default_rng(3)
    prob = MPCProblem(cfg)
    ns = prob.ns
    zero = np.zeros((N, 3))
    for _ in range(3):
        p0, v0 = rng.normal(scale=0.5, size=3), rng.normal(scale=0.2, size=3)
        # expected: roll the time-varying LQ law forward, per axis
        u_lq = np.zeros((N, 3))
        for i in range(3):
            x = np.array([p0[i], v0[i]])
            for k in range(N):
                u_lq[k, i] = float(-(K[k] @ x)[0])
                x = A @ x + B[:, 0] * u_lq[k, i]
        u_unc = prob.unconstrained(p0, v0, zero, zero, zero)[0]
        data = QPData(
            p0,
            v0,
            zero,
            zero,
            zero,
            np.eye(3),
            np.zeros(3),
            np.full(3, 1e6),
            np.zeros((ns, N, 3)),
            np.zeros((ns, N, 3)),
            np.full(ns, -1e3),
        )
        u_qp = _direct_solve(prob, data)[0]
        np.testing.assert_allclose(u_unc[0], u_lq[0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(u_qp[0], u_lq[0], atol=1e-6)
        np.testing.assert_allclose(u_unc, u_lq, rtol=1e-8, atol=1e-12)
    # with the DARE terminal weight the recursion stays at P_f: the first gain is the LQR gain
    K_inf = np.linalg.solve(cfg.r_acc + B.T @ Pf @ B, B.T @ Pf @ A)
    np.testing.assert_allclose(K[0], K_inf, rtol=1e-8)


def test_terminal_weight_solves_the_dare():
    h, qp, qv, r = 0.2, 4.0, 1.0, 1.0
    P = terminal_weight(h, qp, qv, r)
    A = np.array([[1.0, h], [0.0, 1.0]])
    B = np.array([[h * h / 2], [h]])
    rhs = A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(r + B.T @ P @ B, B.T @ P @ A) + np.diag([qp, qv])
    np.testing.assert_allclose(P, rhs, rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(P) > 0)


# ============================================================================ closed loop
CLOSED = [("wc1", "mpc"), ("obstacles", "mpc"), ("obstacles", "etm_mpc")]


def _force_fraction(method, scenario_key):
    from .test_policies import SCENARIOS

    sc = SCENARIOS[scenario_key]()
    return make_team(method, sc, FormationEnv(sc).layout).policy.controller.cfgs[0].force_fraction


@pytest.mark.parametrize("scenario_key,method", CLOSED, ids=[f"{s}-{m}" for s, m in CLOSED])
def test_mpc_own_command_never_leaves_the_force_limits(runs, scenario_key, method):
    traj = runs.get(scenario_key, method)
    raw = traj.extra["command_raw"][: traj.trig.shape[0]]
    trig = traj.extra["policy_trig"][: traj.trig.shape[0]]
    fb = traj.extra["fallback"][: traj.trig.shape[0]]
    have = np.isfinite(raw).all(-1)
    np.testing.assert_array_equal(have, trig & ~fb)  # a raw command on every MPC solve
    xyz = np.abs(raw[have][:, :3])
    ff = _force_fraction(method, scenario_key)
    assert xyz.max() <= 1.0 + 1e-6, f"|X, Y, Z| / tau_max up to {xyz.max():.6f}"
    assert xyz.max() <= ff + 1e-5, "the QP keeps the force within force_fraction of the limits"
    assert xyz.max() > 0.9 * ff, "the limits were reached at some point (the test is not vacuous)"


@pytest.mark.parametrize("method", ["mpc", "etm_mpc"])
def test_no_collision_among_obstacles(runs, method):
    traj = runs.get("obstacles", method)
    assert traj.trig.shape[0] == 2500, "the full episode"
    assert not traj.collided.any(), f"collided at steps {np.flatnonzero(traj.collided.any(1))[:10]}"
    assert traj.clearance.min() > 0.0


@pytest.mark.parametrize("method", ["mpc", "etm_mpc"])
def test_solver_diagnostics_on_trigger_steps(runs, method):
    traj = runs.get("obstacles", method)
    ex = traj.extra
    trig = ex["policy_trig"]
    np.testing.assert_array_equal(trig, traj.trig)  # the policy's decision is what the env did
    assert ex["has_diag"][trig].all(), "solve_time, solver_status, iterations on every trigger step"
    assert np.all(ex["solve_time"][trig] >= 0) and np.all(np.isfinite(ex["solve_time"][trig]))
    assert np.all(ex["iterations"][trig] >= 0)
    status = ex["status"][trig]
    assert np.all(status != "")
    clarabel = ex["iterations"][trig] > 0
    assert clarabel.any(), "the obstacles make Clarabel run (not only the unconstrained shortcut)"
    assert np.all(np.char.startswith(status[clarabel], "Solved") | (status[clarabel] == "AlmostSolved"))


def _inside_obstacle_scenario():
    """One AUV started 0.2 m from the centre of a 1.5 m sphere (clearance -1.7 m), reference a
    slow line: the hard-constrained QP cannot keep 1.5 + 0.4 + margin from the centre at step 1."""
    return single(
        Line(start=(0.0, 0.0, 5.0), velocity=(0.1, 0.0, 0.0)),
        duration=1.0,
        obstacles=(Sphere(center=(0.2, 0.0, 5.0), radius=1.5),),
    )


@pytest.mark.parametrize("hard", [True, False], ids=["hard", "soft"])
def test_infeasible_start_falls_back_without_raising(hard):
    sc = _inside_obstacle_scenario()
    env = FormationEnv(sc)
    params = dict(MPC_EVERY_STEP)
    if hard:
        params["mpc.slack_penalty"] = 0.0
    team = build("mpc", sc, env.layout, params)
    ctrl = team.policy.controller
    assert ctrl.groups[0].problem.hard_constraints() == hard
    obs, infos = env.reset(seed=SEED)
    assert infos["auv_0"]["clearance"] < -1.5
    team.reset(SEED)
    fallback_steps, steps = 0, 0
    while env.agents:
        act = team.act(obs)["auv_0"]
        info = team.infos["auv_0"]
        assert np.all(np.isfinite(act)) and act.shape == (5,)
        assert info["triggered"] and "fallback" in info
        fallback_steps += bool(info["fallback"])
        assert info["fallbacks"] == fallback_steps
        obs, _, _, _, infos = env.step({"auv_0": act})
        steps += 1
        assert not infos["auv_0"]["diverged"]
    assert steps == sc.steps, "the env kept running"
    assert ctrl.fallbacks[0] == fallback_steps
    if hard:
        assert fallback_steps >= 1
        assert ctrl.fallbacks >= 1
    else:
        assert fallback_steps == 0, "soft constraints: always feasible, the slack takes the violation"


@pytest.mark.parametrize("failure", ["raise", "status", "nan"])
@pytest.mark.parametrize("with_fallback", [True, False], ids=["backstepping", "none"])
def test_solver_failure_falls_back_without_raising(failure, with_fallback):
    sc = _inside_obstacle_scenario()
    env = FormationEnv(sc)
    team = build("mpc", sc, env.layout, MPC_EVERY_STEP)
    ctrl = team.policy.controller
    if not with_fallback:
        ctrl.fallback = None
    ctrl.shortcut = False  # force the QP path (DAQP, then Clarabel: both broken here)
    prob = ctrl.groups[0].problem

    def broken(q, b, A):
        if failure == "raise":
            raise RuntimeError("solver exploded")
        z = np.full(prob.nz, np.nan if failure == "nan" else 0.0)
        return z, ("Solved" if failure == "nan" else "MaxIterations"), 100, 0.01

    def broken_daqp(*data):
        if failure == "raise":
            raise RuntimeError("solver exploded")
        u = np.full((prob.N, 3), np.nan if failure == "nan" else 0.0)
        status = "Solved" if failure == "nan" else "MaxIterations"
        return u, u, u, np.zeros(prob.ns), status, 100, 0.01

    prob.solve = broken
    prob.solve_daqp_prepared = broken_daqp
    obs, _ = env.reset(seed=SEED)
    team.reset(SEED)
    for k in range(3):
        act = team.act(obs)["auv_0"]
        info = team.infos["auv_0"]
        assert np.all(np.isfinite(act))
        assert info["fallback"] is True and info["fallbacks"] == k + 1
        assert "solver_status" in info and "solve_time" in info and "iterations" in info
        if failure == "raise":
            assert SOLVER_STATUS[info["solver_status"]] == "error"
            assert "solver exploded" in ctrl.status_text[0]
        if not with_fallback:
            np.testing.assert_array_equal(act[:4], 0.0)
        obs, *_ = env.step({"auv_0": act})
    assert ctrl.fallbacks[0] == 3


@pytest.mark.parametrize("filter_wn", [1.5, 4.0, 0.0])
def test_mpc_commands_nothing_to_an_auv_exactly_on_a_steady_line(filter_wn):
    """A leader moving exactly along a 0.25 m/s line (position, velocity and the preview all on
    the reference, nominal model, no estimator): after the reference filter has settled, the
    MPC's first input must be ~0 -- there is nothing to correct. (A filter that propagated its
    error as if the desired point were held, then re-added the moved point, settled 2 v / wn
    behind the reference while reporting a velocity of 2 v: u0 = -0.149 m/s^2 at wn = 1.5.)"""
    sc = single(Line(start=(0.0, 0.0, 5.0), velocity=(0.25, 0.0, 0.0)), duration=30.0)
    layout = FormationEnv(sc).layout
    model = NominalModel(sc.vehicle)
    ctrl = MPCBatch(model, MPCConfig(filter_wn=filter_wn), sc, 1, None)
    pol = BatchPolicy(ctrl, PeriodicBatch(1, 1), layout, sc.dt, 1)
    pol.reset()
    o = sc.observation
    for k in range(750):  # 15 s: ten filter time constants at 1.5 rad/s
        t = k * sc.dt
        p, v, _ = sc.reference.evaluate(t)
        pp, pv, _ = sc.reference.evaluate(t + o.preview_dt * np.arange(1, o.preview_points + 1))
        obs = layout.pack(
            pos=p,
            vel_ned=v,
            nu=np.r_[v, 0, 0, 0],
            role=1.0,
            ref_valid=1.0,
            ref_pos=p,
            ref_vel=v,
            ref_psi=0.0,
            time=t,
            preview_pos=pp,
            preview_vel=pv,
        )
        pol.act(obs[None])
    u0 = pol.info["u0"][0]
    assert np.linalg.norm(u0) < 1e-3, f"u0 = {u0} m/s^2 for an AUV exactly on its reference"


# ============================================================================ the batched MPC
def _lockstep(sc, method, episode_params, steps, seeds=None, patch=None, tol=1e-9):
    """One batch over every row (B episodes x N agents, the episodes' parameters per row) and each
    episode's own batch (its N rows, as ``make_team`` builds it), fed the same observations (the
    joint batch's actions step the core): every step, each row's decision, command, solver status,
    fallback flag, iterations, counters, plan and first input are what the row computes alone, so
    rows of other configs, solvers or failures beside it change nothing. ``patch(controller)`` may
    replace solvers (on every batch); ``tol`` the agreement (relative, or absolute below 1).
    Returns (joint batch, episode batches)."""
    from auv_marl.core import FormationCore

    B = len(episode_params)
    seeds = [SEED + b for b in range(B)] if seeds is None else seeds
    core = FormationCore([sc] * B, max_cycles=steps)
    res = core.reset(seeds=seeds)
    N = core.n
    alone = [build_batch(method, sc, core.layout, N, p) for p in episode_params]
    pol = build_batch(method, sc, core.layout, B * N, [p for p in episode_params for _ in range(N)])
    for one in (pol, *alone):
        one.reset()
        if patch is not None:
            patch(one.controller)
    batch = pol.controller
    for _ in range(steps):
        if not core.alive.any(axis=1).all():
            break
        live = core.alive.copy()
        obs = np.array(res.obs).reshape(B * N, -1)
        acts = pol.act(obs, live.reshape(-1))
        for b, one in enumerate(alone):
            one.act(obs[b * N : (b + 1) * N], live[b])
            ctrl, info, got = one.controller, one.info, pol.info
            for i in np.flatnonzero(live[b]):
                m = b * N + i
                assert bool(got["triggered"][m]) == bool(info["triggered"][i]), m
                np.testing.assert_allclose(
                    pol.command[m], one.command[i], rtol=tol, atol=tol, err_msg=f"row {m}"
                )
                for name in ("qp_solves", "shortcuts", "fallbacks", "solver_retries"):
                    assert getattr(batch, name)[m] == getattr(ctrl, name)[i], (m, name)
                if not info["triggered"][i]:
                    continue
                assert batch.status_text[m] == ctrl.status_text[i], m
                for key in ("solver_status", "fallback", "iterations", "fallbacks", "solver_retries"):
                    assert got[key][m] == info[key][i], (m, key)
                if info["fallback"][i]:
                    assert np.isnan(got["plan_pos"][m]).all() and np.isnan(got["u0"][m]).all()
                    continue
                n1 = info["plan_pos"].shape[1]
                plan = got["plan_pos"][m]
                np.testing.assert_allclose(plan[:n1], info["plan_pos"][i], rtol=tol, atol=tol)
                assert np.isnan(plan[n1:]).all(), "a shorter horizon's tail is NaN"
                for key in ("u0", "command_raw"):
                    np.testing.assert_allclose(got[key][m], info[key][i], rtol=tol, atol=tol, err_msg=key)
        res = core.step(acts.reshape(B, N, 5))
    return pol, alone


def test_batched_mpc_groups_rows_of_different_configs():
    """Two episodes of the cluttered preset in one batch, the MPC sampled every step (horizon 20)
    in one and every 16 steps (re-blocked: horizon 12, its own gains) in the other: one problem per
    config, each row as alone, QPs (DAQP) and shortcuts both taken."""
    sc = load_scenario("cluttered")
    every16 = period_params("mpc", 16, "heading")
    pol, _ = _lockstep(sc, "mpc", [MPC_EVERY_STEP, every16], steps=120)
    batch = pol.controller
    assert len(batch.groups) == 2 and sorted(g.N for g in batch.groups) == [12, 20]
    assert batch.horizon == 20 and pol.info["plan_pos"].shape[1] == 21
    assert batch.qp_solves.sum() > 0 and batch.shortcuts.sum() > 0


def test_batched_mpc_falls_back_per_row():
    """Hard constraints started inside an obstacle fall back to the backstepping law (cold-started
    at the first failure) in that row only; the soft row beside it keeps the MPC."""
    sc = _inside_obstacle_scenario()
    hard = {**MPC_EVERY_STEP, "mpc.slack_penalty": 0.0}
    pol, _ = _lockstep(sc, "mpc", [hard, MPC_EVERY_STEP, hard], steps=sc.steps)
    fb = pol.controller.fallbacks
    assert fb[0] >= 1 and fb[2] >= 1 and fb[1] == 0


def test_batched_mpc_rows_of_either_solver():
    """Rows whose config solves by Clarabel (each row its own solver) beside rows by DAQP. An
    interior-point solve is exact to its tolerance only (~1e-8 on the plan): the data a batch
    forms for some rows and for all differ in the last bits."""
    sc = _inside_obstacle_scenario()
    clarabel = {**MPC_EVERY_STEP, "mpc.qp_solver": "clarabel"}
    pol, _ = _lockstep(sc, "mpc", [clarabel, MPC_EVERY_STEP], steps=sc.steps, tol=1e-6)
    assert {g.cfg.qp_solver for g in pol.controller.groups} == {"daqp", "clarabel"}
    assert pol.controller.qp_solves.min() > 0


def test_batched_mpc_retries_a_daqp_failure_with_clarabel():
    """DAQP failing on every QP: each row's QP goes to its own Clarabel solver, the command kept
    (solver_retries counted), in every row of the batch."""
    sc = _inside_obstacle_scenario()

    def failing(prob):
        def solve(*data):
            u = np.zeros((prob.N, 3))
            return u, u, u, np.zeros(prob.ns), "MaxIterations", 1000, 0.01

        return solve

    def patch(ctrl):
        ctrl.shortcut = False
        for g in ctrl.groups:
            g.problem.solve_daqp_prepared = failing(g.problem)

    pol, _ = _lockstep(
        sc, "mpc", [MPC_EVERY_STEP, MPC_EVERY_STEP], steps=10, seeds=[SEED, SEED + 1], patch=patch
    )
    batch = pol.controller
    assert np.all(batch.solver_retries == 10) and np.all(batch.fallbacks == 0)
    assert all(str(t).startswith("Solved") for t in batch.status_text)


@pytest.mark.parametrize("with_fallback", [True, False], ids=["backstepping", "none"])
def test_batched_mpc_solver_crash_falls_back(with_fallback):
    sc = _inside_obstacle_scenario()

    def patch(ctrl):
        def broken(*data):
            raise RuntimeError("solver exploded")

        ctrl.shortcut = False
        for g in ctrl.groups:
            g.problem.solve_daqp_prepared = g.problem.solve = broken
        if not with_fallback:
            ctrl.fallback = None

    pol, _ = _lockstep(sc, "mpc", [MPC_EVERY_STEP, MPC_EVERY_STEP], steps=3, patch=patch)
    batch = pol.controller
    assert np.all(batch.fallbacks == 3)
    assert all("solver exploded" in t for t in batch.status_text)
    assert np.all(pol.info["solver_status"] == SOLVER_STATUS.index("error"))
    if not with_fallback:
        np.testing.assert_array_equal(pol.command, 0.0)
    else:
        assert np.all(np.abs(pol.command[:, :3]).max(axis=1) > 0), "the backstepping law commands"


def test_batched_mpc_refuses_inconsistent_rows():
    sc = load_scenario("paper_wc1")
    layout = FormationEnv(sc).layout
    rows = [dict(MPC_EVERY_STEP) for _ in range(4)]
    rows[2]["nn.span"] = 3.0
    with pytest.raises(ValueError, match=r"mpc: nn.span .* rows \[2\]"):
        build_batch("mpc", sc, layout, 4, rows)
    rows = [dict(MPC_EVERY_STEP) for _ in range(4)]
    rows[1]["bs.filter"] = rows[3]["bs.filter"] = "first_order"
    with pytest.raises(ValueError, match=r"mpc: bs.filter .* rows \[1, 3\]"):
        build_batch("mpc", sc, layout, 4, rows)
    with pytest.raises(ValueError, match="6 parameter sets for 5 rows"):
        build_batch("mpc", sc, layout, 5, [dict(MPC_EVERY_STEP)] * 6)
    with pytest.raises(ValueError, match="all periodic or all event-triggered"):
        build_batch("etm_mpc", sc, layout, 2, [{}, {"trig.every": 4}])


@pytest.mark.parametrize("mode", ["moment", "heading"])
def test_batched_mpc_without_a_preview(mode):
    """A leader without a preview plans on its packet extrapolated, in either action mode (the
    moment mode's yaw observer running), the estimator on in one episode and off in the other
    (each row as alone)."""
    from auv_marl.scenarios import ObservationConfig

    sc = single(LINE, duration=1.0, action_mode=mode, observation=ObservationConfig(preview_points=0))
    _lockstep(sc, "mpc", [MPC_EVERY_STEP, {**MPC_EVERY_STEP, "mpc.use_estimator": False}], steps=sc.steps)
    # the reference over the horizon (reference filter off) is the packet extrapolated
    layout = FormationEnv(sc).layout
    rp, rv, ra = np.array([1.0, 2.0, 5.0]), np.array([0.25, 0.1, 0.0]), np.array([0.02, -0.03, 0.01])
    obs = layout.pack(role=1.0, ref_valid=1.0, ref_pos=rp, ref_vel=rv, ref_acc=ra, pos=rp, vel_ned=rv)
    F = Fields(layout, obs[None])
    ctrl = MPCBatch(NominalModel(sc.vehicle), MPCConfig(filter_wn=0.0), sc, 1, None)
    g = ctrl.groups[0]
    pr, vr, ar = ctrl._reference(g, F, F.desired(), np.array([0]))
    rp, rv, ra = (F[k][0] for k in ("ref_pos", "ref_vel", "ref_acc"))  # as packed (float32)
    want = extrapolate_packet(rp, rv, ra, g.times)
    for got, w in zip((pr[0], vr[0], ar[0]), want):
        np.testing.assert_allclose(got, w, rtol=1e-12, atol=1e-12)


def test_a_used_batched_mpc_pickles_and_computes_the_same_after():
    """The rows' DAQP models and Clarabel solvers are dropped on pickling (rebuilt at the next
    solve), as a problem's are: a batch can be sent to a worker process mid-run."""
    import pickle

    from auv_marl.core import FormationCore

    sc = _inside_obstacle_scenario()
    core = FormationCore([sc, sc], max_cycles=10)
    res = core.reset(seeds=[SEED, SEED + 1])
    pol = build_batch("mpc", sc, core.layout, 2, MPC_EVERY_STEP)
    pol.reset()
    for _ in range(5):
        act = pol.act(np.array(res.obs).reshape(2, -1))
        res = core.step(act.reshape(2, 1, 5))
    assert pol.controller.qp_solves.min() > 0
    copy = pickle.loads(pickle.dumps(pol))
    obs = np.array(res.obs).reshape(2, -1)
    pol.act(obs), copy.act(obs)
    np.testing.assert_allclose(copy.command, pol.command, atol=1e-6)
    np.testing.assert_array_equal(copy.controller.qp_solves, pol.controller.qp_solves)


def test_the_force_coordinate_screened_solve_is_the_full_qp():
    """The batched MPC's DAQP solve (force coordinates, a row's model warm started, the avoidance
    half-spaces screened) returns the full condensed QP's optimum: each solve of a run towards an
    obstacle, where its half-spaces bind, against DAQP on the whole QP in u set up afresh."""
    import daqp

    from auv_marl.policies.mpc import condensed as C

    seen = []
    solve = C.CondensedQP.solve_prepared

    def spy(self, f, A, bu, bl, p_free, v_free):
        sol = solve(self, f, A, bu, bl, p_free, v_free)
        if len(seen) < 250:
            seen.append((self, (f, A, bu, bl), sol))
        return sol

    # a slow line straight through a sphere: the avoidance rows bind as the AUV nears it
    sc = single(
        Line(start=(0.0, 0.0, 5.0), velocity=(0.4, 0.0, 0.0)),
        duration=6.0,
        obstacles=(Sphere(center=(2.5, 0.0, 5.0), radius=1.0),),
    )
    env = FormationEnv(sc)
    team = build("mpc", sc, env.layout, MPC_EVERY_STEP)
    obs, _ = env.reset(seed=SEED)
    team.reset(SEED)
    C.CondensedQP.solve_prepared = spy
    try:
        for _ in range(250):
            obs, *_ = env.step(team.act(obs, env.agents))
    finally:
        C.CondensedQP.solve_prepared = solve
    assert len(seen) >= 50
    bound = 0
    for cq, (f, A, bu, bl), sol in seen:
        x, _, flag, _ = daqp.solve(cq._Hc, f, A, bu, bl)
        assert flag == 1
        ns = cq.ix.ns
        np.testing.assert_allclose(sol.u.reshape(-1), x[ns:], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(sol.s, x[:ns], atol=1e-8)
        short = (A[3 * cq.ix.N :, ns:] @ x[ns:] - bl[ns + 3 * cq.ix.N :]).min()
        bound += short < 1e-9  # an avoidance half-space is active at the optimum
    assert bound >= 5, "the run must exercise binding avoidance rows"


def test_batched_active_set_rows_are_daqps_optimum():
    """CondensedQP.box_rows (the force-limited QP of many rows at once, by the primal-dual active
    set in force coordinates) returns, row for row, the optimum DAQP finds on the condensed QP in
    u; rows with many bounds active included. (On the MPC's own data every row converged, in at
    most 11 iterations, on paper_wc1 and cluttered.)"""
    import daqp

    from auv_marl.policies.common import rotations

    cfg = MPCConfig(n_obstacles=0, n_neighbours=0)
    cq = MPCProblem(cfg).condensed
    model = NominalModel(load_scenario("paper_wc1").vehicle)
    cq.force_metric = 1.0 / model.m**2
    rng = np.random.default_rng(7)
    R, N = 40, cq.ix.N
    euler = rng.uniform(-0.3, 0.3, (R, 3))
    euler[:, 2] = rng.uniform(-np.pi, np.pi, R)
    A_f = model.m[None, :, None] * rotations(euler).transpose(0, 2, 1)
    b_f = rng.normal(0, 20, (R, 3))
    tau_hi = 0.5 * model.tau_max[:3]
    g = rng.normal(0, 1, (R, N, 3)) * np.logspace(-1, 3, R)[:, None, None]  # from slack to saturated
    u, solved, iters = cq.box_rows(g, A_f, b_f, tau_hi)
    # random gradients are harder than an MPC's: a row whose sets still change after 30
    # iterations is left to DAQP (not solved here), never returned wrong
    assert solved.sum() >= 0.75 * R
    active = 0
    for r in np.flatnonzero(solved):
        lo, hi = np.tile(-tau_hi - b_f[r], N), np.tile(tau_hi - b_f[r], N)
        A = np.kron(np.eye(N), A_f[r])
        x, _, flag, _ = daqp.solve(cq._Hc, 2 * g[r].reshape(-1), A, hi, lo)
        assert flag == 1
        np.testing.assert_allclose(u[r].reshape(-1), x, rtol=1e-9, atol=1e-9 * np.abs(x).max())
        force = A @ x
        active += int(np.sum(np.isclose(force, hi) | np.isclose(force, lo)))
    assert active > 10 * N, "many force limits must be active"
