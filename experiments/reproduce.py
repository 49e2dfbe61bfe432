"""The paper's whole evaluation from our own runs: sweep, figures, tables, claims, report.

``auv-marl reproduce [-o DIR] [--quick]`` runs one resumable sweep (:func:`plan`) and writes
``DIR/REPORT.md`` and a self-contained ``DIR/report.html``:

- **fronts**: every method's front (:mod:`~auv_marl.experiments.fronts`: threshold sweeps, period
  sweeps) on ``paper_wc1`` and ``paper_wc2`` with paired seeds, in both action modes (the heading
  set-point mode, the paper scenarios' own, and the moment mode with the same gains), read at
  matched trigger rates, and the paper's trigger claim judged on them with paired tests;
- **the tables** at each method's tuned point (the front's point at factor 1 / its chosen period):
  steady state and transient apart, Table 2 and 3 analogues, trigger causes, inter-event times;
- **the paths** among obstacles (``obstacles``, ``cluttered``: Figs 5 and 12);
- **robustness**: packet loss x delay on ``paper_wc1`` (:data:`ROBUSTNESS`);
- **a randomised layout**: the tuned points again with the start layout and the reference's phase
  drawn per seed, so that the CIs describe the method and not one configuration;
- **the noise check**: the tuned points on ``paper_wc2`` without sensor noise.

``--quick`` runs a small version of the same plan (:data:`QUICK`).
"""

from __future__ import annotations

import base64
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from auv_marl import metrics
from auv_marl.render import agent_label
from auv_marl.scenarios import load_scenario

from . import figures, fronts, learned, stats, tables
from .runner import load_run
from .sweep import Job, sweep

__all__ = [
    "EVAL_SCENARIOS",
    "Plan",
    "FULL",
    "QUICK",
    "plan",
    "all_jobs",
    "plan_jobs",
    "reproduce",
    "claims",
    "report_html",
]

EVAL_SCENARIOS = ("paper_wc1", "paper_wc2", "obstacles", "cluttered")
PAPER_ORDER = tuple(tables.PAPER_METHODS)  # the paper's methods, in the registry's order
FRONT_SCENARIOS = ("paper_wc1", "paper_wc2")
PATH_SCENARIOS = ("obstacles", "cluttered")
MODES = ("heading", "moment")
"""Action modes: the heading set-point mode (the presets', and the tuning's) first."""
#: the env contract's variants run beside the default on paper_wc1 (label, Job.env): what a
#: packet's feed-forward carries (auv_marl.packets), a plan-playing actuator, an acoustic modem
CONTRACT_VARIANTS = (
    ("zero", {"packet": "zero"}),
    ("commanded", {"packet": "commanded"}),
    ("imu", {"packet": "imu"}),
    ("nominal (v2)", {"packet": "nominal"}),
    ("true (oracle)", {"packet": "true"}),
    ("plan of 25 moves", {"plan": 25}),
    ("modem 0.5/s", {"packet_rate": 0.5}),
)
#: (packet loss, delay in s) of the robustness grid on paper_wc1
ROBUSTNESS = tuple((loss, delay) for loss in (0.0, 0.1, 0.3) for delay in (0.0, 0.1, 0.5))


@dataclass(frozen=True)
class Plan:
    """What a reproduce run covers (seeds, durations, front points)."""

    seeds: int = 10
    """Paired seeds of the fronts and tables (both scenarios, the primary mode)."""
    moment_seeds: int = 10
    """Seeds of the moment-mode fronts."""
    moment_scenarios: tuple[str, ...] = FRONT_SCENARIOS
    robustness_seeds: int = 5
    duration: float | None = None
    """Episode length of the fronts, s (None: the scenario's 50 s)."""
    path_duration: float | None = None
    factors: tuple[float, ...] = fronts.FACTORS
    periods: tuple[int, ...] = fronts.PERIODS
    robustness: tuple[tuple[float, float], ...] = ROBUSTNESS
    randomised: bool = True
    randomised_seeds: int = 10
    path_seeds: int | None = None
    """Seeds of the obstacle scenarios (the paths, collisions and clearances); None: ``seeds``."""
    noise_seeds: int | None = None
    """Seeds of the noise-free check of paper_wc2; None: ``seeds``."""
    contract_seeds: int = 3
    """Seeds of the env contract's variants (:data:`CONTRACT_VARIANTS`) on paper_wc1."""
    contract_methods: tuple[str, ...] | None = None
    """The methods the contract's variants run (None: every scripted method of the run)."""

    @property
    def n_path(self) -> int:
        return self.seeds if self.path_seeds is None else self.path_seeds

    @property
    def n_noise(self) -> int:
        return self.seeds if self.noise_seeds is None else self.noise_seeds

    def with_seeds(self, seeds: int | None) -> Plan:
        """The plan with ``seeds`` paired seeds (``--seeds``); the smaller parts never get more."""
        if seeds is None:
            return self
        return dataclasses.replace(
            self,
            seeds=seeds,
            moment_seeds=min(seeds, self.moment_seeds),
            robustness_seeds=min(seeds, self.robustness_seeds),
            randomised_seeds=min(seeds, self.randomised_seeds),
            path_seeds=None if self.path_seeds is None else min(seeds, self.path_seeds),
            noise_seeds=None if self.noise_seeds is None else min(seeds, self.noise_seeds),
            contract_seeds=min(seeds, self.contract_seeds),
        )


#: the fronts and their paired tests at 10 seeds; the moment-mode panel, the randomised layout and
#: the channel grid at 3, 3 and 2, the obstacle runs and the noise check at 5: what the 2-hour
#: budget on 2 cores comes closest to (measured: the plan's episodes take 2.5-3 h all the same)
FULL = Plan(moment_seeds=3, randomised_seeds=3, robustness_seeds=2, path_seeds=5, noise_seeds=5)
QUICK = Plan(
    seeds=1,
    contract_seeds=1,
    contract_methods=("etm_mpc", "mpc", "backstepping"),
    moment_seeds=1,
    moment_scenarios=("paper_wc1",),
    robustness_seeds=1,
    duration=20.0,
    path_duration=40.0,  # long enough for the formation to reach the obstacles
    factors=(0.5, 1.0, 2.0),
    periods=(1, 8, 64),
    robustness=((0.0, 0.0), (0.3, 0.5)),
    randomised=False,
)


def plan_jobs(methods, scenarios=EVAL_SCENARIOS, seeds=10, duration=None, env=None) -> list[Job]:
    """Every method's tuned point on ``scenarios``, ``seeds`` paired seeds each."""
    return [
        Job(s, m, seed, duration, env=env or {}) for s in scenarios for seed in range(seeds) for m in methods
    ]


def _mode_env(mode: str) -> dict:
    from auv_marl.scenarios import load_scenario as _load

    return {} if _load("paper_wc1").action_mode == mode else {"action_mode": mode}


def _channel_env(loss: float, delay: float) -> dict:
    return {k: v for k, v in (("loss", loss), ("delay", delay)) if v}


def plan(methods, p: Plan = FULL) -> dict[str, list]:
    """The jobs of every part, by part (a job may be in several parts: it runs once).

    ``fronts``: [(scenario, mode, method, label, [jobs over seeds])]; ``paths``, ``robustness``
    ([(condition, method, jobs)]), ``randomised``, ``noise_free``: job lists. A learned policy is
    trained in one action mode (the scenarios'), so the other mode's panel has no learned rows."""
    from auv_marl.policies.registry import SPECS

    out: dict[str, list] = {
        "fronts": [],
        "paths": [],
        "robustness": [],
        "randomised": [],
        "noise_free": [],
        "base": [],
        "contract": [],
    }
    for mode in MODES:
        env = _mode_env(mode)
        scen = FRONT_SCENARIOS if mode == MODES[0] else p.moment_scenarios
        n = p.seeds if mode == MODES[0] else p.moment_seeds
        for s in scen:
            for m in methods:
                if SPECS[m].learned and mode != MODES[0]:
                    continue
                for label, over in fronts.front_points(m, mode, p.factors, p.periods):
                    jobs = [Job(s, m, k, p.duration, params=over, env=env) for k in range(n)]
                    out["fronts"].append((s, mode, m, label, jobs))
    out["paths"] = plan_jobs(methods, PATH_SCENARIOS, p.n_path, p.path_duration)
    for loss, delay in p.robustness:
        for m in methods:
            jobs = [
                Job("paper_wc1", m, k, p.duration, env=_channel_env(loss, delay))
                for k in range(p.robustness_seeds)
            ]
            out["robustness"].append(((loss, delay), m, jobs))
    if p.randomised:
        out["randomised"] = plan_jobs(
            methods, FRONT_SCENARIOS, p.randomised_seeds, p.duration, {"randomise": True}
        )
    out["noise_free"] = plan_jobs(methods, ("paper_wc2",), p.n_noise, p.duration, {"noise_free": True})
    scripted = [
        m for m in methods if not SPECS[m].learned and (p.contract_methods is None or m in p.contract_methods)
    ]
    for label, env in (("default", {}),) + CONTRACT_VARIANTS:
        for m in scripted:
            jobs = [Job("paper_wc1", m, k, p.duration, env=env) for k in range(p.contract_seeds)]
            out["contract"].append((label, m, jobs))
    if "rl_trigger" in methods:  # the learned rule's base controller sending every step (its target)
        out["base"] = [
            Job(s, learned.BASE, k, p.duration, params=learned.BASE_EVERY_STEP, env=_mode_env(MODES[0]))
            for s in FRONT_SCENARIOS
            for k in range(p.seeds)
        ]
    return out


def all_jobs(parts: dict) -> list[Job]:
    jobs: list[Job] = []
    for *_, js in parts["fronts"]:
        jobs += js
    jobs += parts["paths"] + parts["noise_free"]
    for *_, js in parts["robustness"] + parts.get("contract", []):
        jobs += js
    jobs += parts["randomised"] + parts.get("base", [])
    return list(dict.fromkeys(jobs))


def _strip_rows(t: dict | None) -> dict | None:
    return None if t is None else {k: v for k, v in t.items() if k != "rows"}


def _values(rec) -> dict:
    return fronts.point_values(rec, rec["config"]["dt"] if "config" in rec else 0.02)


def _initial_error_bound(scenario) -> float:
    """Time one vehicle alone needs to remove its initial formation error at full thrust (max over
    agents and axes of the bang-bang rest-to-rest minimum time along that body axis, heading north).
    Context for the convergence claim, not a lower bound on it: a follower's error also closes by the
    leader's motion, and converging means reaching a tolerance, not zero."""
    v = scenario.vehicle
    m = np.diag(v.M)[:3]
    start = np.asarray(scenario.initial.positions, float)
    offsets = np.vstack([np.zeros((1, 3)), np.asarray(scenario.formation.offsets, float)])
    ref0 = np.asarray(scenario.reference.evaluate(0.0)[0])
    err = start - start[0] - offsets
    err[0] = start[0] - ref0
    worst = 0.0
    for e in err:
        for ax in range(3):
            worst = max(
                worst,
                metrics.minimum_time(
                    e[ax], v.tau_max[ax], m[ax], v.linear_damping[ax], v.quadratic_damping[ax]
                ),
            )
    return worst


def _claim(claim: str, verdict: str, detail: str) -> dict:
    """A report row: the claim, its verdict (:data:`~auv_marl.experiments.stats.VERDICTS`) and the
    numbers; ``holds`` is True / False where it holds / fails, None where undecided or not a test."""
    return {
        "claim": claim,
        "verdict": verdict,
        "holds": {"holds": True, "fails": False}.get(verdict),
        "detail": detail,
    }


def _yes_no(ok: bool) -> str:
    """A claim decided without a test (a count, a deterministic measure): holds or fails."""
    return "holds" if ok else "fails"


def claims(records, methods) -> list[dict]:
    """Each of the paper's claims, judged on our runs, with the numbers: a paired claim holds or
    fails only where its test could decide (:func:`~auv_marl.experiments.stats.verdict`)."""
    out = []
    paper = [m for m in PAPER_ORDER if m in methods]

    def by(s, m):
        return [r for r in records if r["scenario"] == s and r["method"] == m]

    for s in ("paper_wc1", "paper_wc2"):
        # at the tuned points, paired by seed: the paper's method against each compared method
        # (one family of at most three tests per claim, Holm-corrected within it). The paper's
        # "fewest triggers" is judged on the fronts only (fewer triggers at each baseline's
        # accuracy): at the tuned points every method's rate is what the tuning's rule chose, so a
        # comparison of rates there compares that rule with itself (the verdict issue)
        for key, what, unit, scale in (("steady", "the lowest steady-state ‖z1‖ RMS", "cm", 100.0),):
            mine = {v["seed"]: v for v in (_values(r) for r in by(s, "etm_mpc"))}
            if not mine:
                continue
            rows, ps = [], []
            for m in paper:
                if m == "etm_mpc" or not by(s, m):
                    continue
                other = {v["seed"]: v for v in (_values(r) for r in by(s, m))}
                seeds = sorted(set(mine) & set(other))
                t = stats.paired_test([mine[k][key] for k in seeds], [other[k][key] for k in seeds])
                rows.append((m, t, tables.mean_ci([scale * other[k][key] for k in seeds])))
                ps.append(t["p"])
            adj = stats.holm(ps)
            each = [
                stats.verdict(q, t["median_difference"], t["n"], len(rows), fronts.ALPHA)
                for (_, t, _), q in zip(rows, adj)
            ]
            own = tables.mean_ci([scale * v[key] for v in mine.values()])
            out.append(
                _claim(
                    f"ETM-MPC has {what} at the tuned points ({s}; paired by seed, Wilcoxon, "
                    "Holm within the claim)",
                    stats.combine(each),
                    f"etm_mpc {tables.pm(own, 2)} {unit}; "
                    + "; ".join(
                        f"{m} {tables.pm(mc, 2)} (median diff {scale * t['median_difference']:+.2f}, "
                        f"r = {t['rank_biserial']:+.2f}, p_Holm = {q:.3g}: {v})"
                        for (m, t, mc), q, v in zip(rows, adj, each)
                    ),
                )
            )
        em = by(s, "etm_mpc")
        if em:
            per = np.mean([r["metrics"]["triggers"] for r in em], axis=0)
            out.append(
                _claim(
                    f"the leader {agent_label(0, role=False)} triggers least ({s}, ETM-MPC)",
                    _yes_no(bool(np.argmin(per) == 0)),
                    "mean triggers per AUV: "
                    + ", ".join(f"{agent_label(i)} {c:.0f}" for i, c in enumerate(per)),
                )
            )
    for s in ("obstacles", "cluttered"):
        rs = by(s, "etm_mpc")
        if rs:
            coll = sum(int(np.sum(r["metrics"]["collision_steps"])) for r in rs)
            clr = min(min(r["metrics"]["min_clearance"]) for r in rs)
            others = {
                m: sum(int(np.sum(r["metrics"]["collision_steps"])) for r in by(s, m))
                for m in methods
                if m != "etm_mpc" and by(s, m)
            }
            out.append(
                _claim(
                    f"the formation avoids the obstacles ({s})",
                    _yes_no(coll == 0),
                    f"ETM-MPC: {coll} collision steps over {len(rs)} seeds, least "
                    f"clearance {clr:.2f} m; "
                    + "others' collision steps: "
                    + ", ".join(f"{m} {c}" for m, c in others.items()),
                )
            )
    rs = by("paper_wc1", "etm_mpc")
    if rs:
        sc = load_scenario("paper_wc1")
        bound = _initial_error_bound(sc)
        conv = [
            max(math.inf if c is None else float(c) for c in r["metrics"]["convergence_time"]) for r in rs
        ]
        never = sum(not math.isfinite(c) for c in conv)
        conv_m = tables.mean_ci(conv)
        tol = rs[0]["metrics"]["convergence_tol"]
        when = f"after {tables.pm(conv_m, 1)} s" if math.isfinite(conv_m[0]) else "never"
        if never:
            when += f" ({never} of {len(conv)} runs never settle below it)"
        out.append(
            {
                "claim": "errors converge within about 3 s (paper: position errors only in the first 3 s)",
                "verdict": _yes_no(bool(never == 0 and conv_m[0] <= 3.0)),
                "holds": bool(never == 0 and conv_m[0] <= 3.0),
                "detail": f"ETM-MPC, paper_wc1: |z1| stays below {tol} m for every AUV {when}; for "
                "scale, one vehicle "
                f"alone needs {bound:.1f} s at full thrust (bang-bang along its worst axis, with "
                "drag, rest to rest) to "
                "remove its whole initial error, which is not a bound on the formation error: a "
                "follower's error also "
                "closes by the leader's motion, and need only fall to the tolerance",
            }
        )
        emax = tables.mean_ci([r["metrics"]["max_position_error"] for r in rs])
        vmax = tables.mean_ci([r["metrics"]["max_velocity_error"] for r in rs])
        out.append(
            {
                "claim": "maximum position error 3.8 m and maximum velocity error 3.7 m/s (paper_wc1)",
                "verdict": "n/a",
                "holds": None,
                "detail": f"measured: {tables.pm(emax, 2)} m and {tables.pm(vmax, 2)} m/s "
                "(a 3.7 m/s velocity error is five times the BlueROV2's top speed; the paper's "
                "vehicle is not stated)",
            }
        )
    return out


def _load_traj(run_dir, job):
    return load_run(run_dir, job.stem)[0]


def _records(run_dir: Path, jobs) -> dict:
    from .sweep import load_record

    return {j: r for j in jobs if (r := load_record(run_dir, j)) is not None}


def reproduce(
    out_dir,
    quick: bool = False,
    seeds: int | None = None,
    workers: int = 2,
    methods=None,
    progress=None,
    log=print,
    plan_: Plan | None = None,
    backend: str = "local",
    address: str | None = None,
    allow_network: bool = False,
) -> dict:
    """Run (or resume) the plan's sweep (on ``backend``: the local pool or Ray, see
    :func:`~auv_marl.experiments.sweep.sweep`, which also takes ``address`` and ``allow_network``)
    and write the report; returns its summary and claims."""
    from auv_marl.policies.registry import METHODS

    out = Path(out_dir)
    run_dir = out / "runs"
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    methods = list(methods or METHODS)
    p = (plan_ or (QUICK if quick else FULL)).with_seeds(seeds)
    parts = plan(methods, p)
    jobs = all_jobs(parts)
    t0 = time.perf_counter()
    _, ran = sweep(
        jobs, run_dir, workers, progress, backend=backend, address=address, allow_network=allow_network
    )
    sweep_s = time.perf_counter() - t0
    R = _records(run_dir, jobs)
    primary = MODES[0]

    def vals(js):
        return [_values(R[j]) for j in js if j in R]

    # ------------------------------------------------------------------ fronts, per scenario and mode
    front_vals: dict = {}  # (scenario, mode) -> method -> [per-seed values of each point]
    front_labels: dict = {}  # (scenario, mode) -> method -> the points' labels
    tuned_jobs: dict = {}  # (scenario, mode) -> method -> jobs of its tuned point
    for s, mode, m, label, js in parts["fronts"]:
        front_vals.setdefault((s, mode), {}).setdefault(m, []).append(vals(js))
        front_labels.setdefault((s, mode), {}).setdefault(m, []).append(label)
        if js[0].params:  # the tuned point is the front's point without overrides
            continue
        tuned_jobs.setdefault((s, mode), {})[m] = js
    # an event-triggered method's point whose triggers are mostly its heartbeat is no front point
    from auv_marl.policies.registry import SPECS

    refused: dict = {}  # (scenario, mode) -> method -> {label: event share}
    for key, fv in front_vals.items():
        for m in list(fv):
            if SPECS[m].thresholds and not SPECS[m].periodic and not SPECS[m].learned:
                fv[m], out_ = fronts.admit(fv[m], front_labels[key][m])
                if out_:
                    refused.setdefault(key, {})[m] = out_
    figs: dict = {}
    matched_md, front_claims, front_ranges, front_cv = [], [], {}, {}
    baselines = [m for m in PAPER_ORDER if m != "etm_mpc" and m in methods]
    for (s, mode), fv in front_vals.items():
        dt = load_scenario(s).dt
        name = f"front_{s}_{mode}"
        figs[name] = fig_dir / f"{name}.png"
        figures.plt.close(
            figures.fig_front(
                fv,
                dt,
                figs[name],
                title=f"{s}, {mode} mode: error against trigger rate "
                f"({p.seeds if mode == primary else p.moment_seeds} seeds)",
            )
        )
        cv = fronts.curves(fv)
        front_cv[(s, mode)] = cv
        front_ranges[(s, mode)] = {
            m: (
                min(float(np.mean([v["rate"] for v in seeds])) for seeds in pts if seeds),
                max(float(np.mean([v["rate"] for v in seeds])) for seeds in pts if seeds),
            )
            for m, pts in fv.items()
            if any(pts)
        }
        matched_md.append(fronts.matched_markdown(fronts.matched(cv), s, mode, dt))
        tv = {m: vals(js) for m, js in tuned_jobs.get((s, mode), {}).items()}
        for c in fronts.trigger_claims(cv, tv, "etm_mpc", baselines, "mpc" if "mpc" in methods else None):
            front_claims.append({**c, "scenario": s, "mode": mode})

    # ------------------------------------------------------------------ the tuned points' tables
    def tuned_records(mode, scen=FRONT_SCENARIOS):
        return [R[j] for s in scen for js in tuned_jobs.get((s, mode), {}).values() for j in js if j in R]

    prim = tuned_records(primary)
    path_recs = [R[j] for j in parts["paths"] if j in R]
    records = prim + path_recs
    first = {s: {m: js[0] for m, js in tuned_jobs.get((s, primary), {}).items()} for s in FRONT_SCENARIOS}
    for s in PATH_SCENARIOS:
        first[s] = {j.method: j for j in parts["paths"] if j.scenario == s and j.seed == 0}
    main = "etm_mpc" if "etm_mpc" in methods else methods[0]
    tr = _load_traj(run_dir, first["paper_wc1"][main])
    for name, kind in (
        ("fig6_positions", "position"),
        ("fig7_position_errors", "position_error"),
        ("fig8_velocities", "velocity"),
        ("fig9_velocity_errors", "velocity_error"),
    ):
        figs[name] = fig_dir / f"{name}.png"
        figures.plt.close(figures.fig_states(tr, kind, figs[name], title=f"paper_wc1, {main}, seed 0"))
    figs["fig10_disturbance"] = fig_dir / "fig10_disturbance.png"
    figures.plt.close(
        figures.fig_disturbance(
            tr,
            figs["fig10_disturbance"],
            title=f"paper_wc1, {main}, seed 0: lumped unknown term and RBFNN estimate",
        )
    )
    figs["fig11_triggers"] = fig_dir / "fig11_triggers.png"
    figures.plt.close(
        figures.fig_triggers(
            {m: _load_traj(run_dir, j) for m, j in first["paper_wc1"].items()},
            figs["fig11_triggers"],
            title="paper_wc1, seed 0: trigger instants",
        )
    )
    for s in FRONT_SCENARIOS:  # inter-event times: the chattering a minimum interval would hide
        name = f"inter_event_{s}"
        figs[name] = fig_dir / f"{name}.png"
        figures.plt.close(
            figures.fig_inter_event(
                {m: _load_traj(run_dir, j) for m, j in first[s].items()},
                load_scenario(s).dt,
                figs[name],
                title=f"{s}, seed 0: inter-event times",
            )
        )
    for s, name in (("obstacles", "fig5_obstacles"), ("cluttered", "fig12_cluttered")):
        sc = load_scenario(s)
        figs[name] = fig_dir / f"{name}.png"
        figures.plt.close(
            figures.fig_paths(
                {m: _load_traj(run_dir, j) for m, j in first[s].items()},
                sc,
                sc.obstacle_set(),
                figs[name],
                title=f"{s}, seed 0",
            )
        )

    # ------------------------------------------------------------------ robustness
    conds = list(dict.fromkeys(c for c, _, _ in parts["robustness"]))
    grid = {m: [vals(js) for c, mm, js in parts["robustness"] if mm == m] for m in methods}
    labels = [f"loss {loss:g}, delay {delay:g} s" for loss, delay in conds]
    figs["robustness"] = fig_dir / "robustness.png"
    figures.plt.close(
        figures.fig_robustness(
            grid,
            labels,
            figs["robustness"],
            title=f"paper_wc1, {p.robustness_seeds} seeds: packet loss × delay",
        )
    )

    # ------------------------------------------------------------------ the learned methods
    from auv_marl.policies.registry import SPECS

    learned_names = [m for m in methods if SPECS[m].learned]
    trained = learned.training_records(learned_names)
    if trained:
        figs["learning_curves"] = fig_dir / "learning_curves.png"
        figures.plt.close(
            figures.fig_learning(trained, figs["learning_curves"], title="training on the train distribution")
        )
    base = {s: {} for s in FRONT_SCENARIOS}
    for j in parts["base"]:
        if j in R:
            base[j.scenario][j.seed] = _values(R[j])["steady"]
    trig = {s: learned.rl_trigger_target(front_cv.get((s, primary), {}), base[s]) for s in FRONT_SCENARIOS}
    ppo = learned.rl_ppo_target(
        {m: vals(js) for m, js in tuned_jobs.get(("paper_wc1", primary), {}).items()}, path_recs
    )
    learned_md = learned.section(trained, trig, ppo, figs.get("learning_curves"), out)

    t2 = {s: tables.table2(prim, s, methods) for s in FRONT_SCENARIOS}
    t3 = {s: tables.table3(prim, s, methods) for s in FRONT_SCENARIOS}
    cl = _front_claim_rows(front_claims) + claims(records, methods)
    walls: dict = {}
    for r in R.values():
        walls.setdefault((r["scenario"], r["method"]), []).append(r["wall_time_s"])
    summary = {
        "episodes": len(jobs),
        "episodes_run_now": ran,
        "sweep_wall_s": sweep_s,
        **_log_span(run_dir, jobs),
        "seeds": p.seeds,
        "moment_seeds": p.moment_seeds,
        "path_seeds": p.n_path,
        "noise_seeds": p.n_noise,
        "robustness_seeds": p.robustness_seeds,
        "quick": quick,
        "plan": dataclasses.asdict(p),
        "duration": p.duration or load_scenario("paper_wc1").duration,
        "wall_by_scenario_method": {f"{s}/{m}": float(np.mean(v)) for (s, m), v in walls.items()},
    }
    extra = {
        "matched": matched_md,
        "front_claims": front_claims,
        "ranges": front_ranges,
        "refused": refused,
        "moment": tuned_records("moment", p.moment_scenarios),
        "randomised": [R[j] for j in parts["randomised"] if j in R],
        "noise_free": [R[j] for j in parts["noise_free"] if j in R],
        "contract": [(label, m, [R[j] for j in js if j in R]) for label, m, js in parts["contract"]],
        "grid": grid,
        "conditions": labels,
        "learned": learned_md if learned_names else [],
        "durations": {s: tables.run_length(prim, s) for s in FRONT_SCENARIOS},
    }
    md = _report_md(summary, methods, t2, t3, cl, figs, out, records, extra)
    (out / "REPORT.md").write_text(md)
    (out / "report.html").write_text(report_html(md, out))
    from .output import reproduce_doc
    from .runner import dumps

    targets = {"rl_trigger": {s: _strip_rows(t) for s, t in trig.items()}, "rl_ppo": ppo}
    (out / "summary.json").write_text(
        dumps({**reproduce_doc(summary, cl), "learned_targets": targets}, indent=1)
    )
    return {
        "summary": summary,
        "claims": cl,
        "tables": {"table2": t2, "table3": t3},
        "figures": {k: str(v) for k, v in figs.items()},
    }


def _front_claim_rows(front_claims) -> list[dict]:
    """The front-based trigger claims as report rows (the paper's claim needs both, per scenario)."""
    out = []
    for c in front_claims:
        if c["claim"].startswith("fewer"):
            detail = "; ".join(
                f"vs {r['baseline']}: median rate "
                + (
                    "never reached"
                    if not math.isfinite(r["paper_rate_median"])
                    else f"{100 * r['paper_rate_median']:.2f} %"
                )
                + f" against {100 * r['baseline_rate_median']:.2f} % of steps"
                + (f", never reached on {r['never_reached']} of {r['n']} seeds" if r["never_reached"] else "")
                + f" (r = {r['rank_biserial']:+.2f}, p_Holm = {r['p_holm']:.3g})"
                + f": {r['verdict']}"
                for r in c["rows"]
            )
            rates = [r["baseline_rate_median"] for r in c["rows"]]
            if rates:  # the rates the comparison was measured at: the baselines' tuned points
                detail += (
                    f" (measured at the baselines' {100 * min(rates):.1f}–{100 * max(rates):.1f} % of steps)"
                )
        else:
            detail = "; ".join(
                f"at {r['rate']:.0%}: "
                + (
                    f"not measured ({r['n']} seed(s) with both curves at this rate)"
                    if r["n"] < 2
                    else f"median diff {100 * r['median_difference']:+.2f} cm over {r['n']} seeds "
                    f"(r = {r['rank_biserial']:+.2f}, p_Holm = {r['p_holm']:.3g}: {r['verdict']})"
                )
                for r in c["rows"]
            )
            reached = [f"{r['rate']:.0%}" for r in c["rows"] if r["n"] >= 2]
            detail += f" (decided over the rates both fronts reach: {', '.join(reached) or 'none'})"
        out.append(
            _claim(
                f"ETM-MPC: {c['claim']} ({c['scenario']}, {c['mode']} mode; fronts, paired Wilcoxon, "
                "Holm within the claim)",
                c["verdict"],
                detail or "no comparison possible",
            )
        )
    pairs: dict = {}
    for c in front_claims:
        pairs.setdefault((c["scenario"], c["mode"]), []).append(c["verdict"])
    for (s, mode), vs in pairs.items():
        out.append(
            _claim(
                f"the paper's trigger claim: comparable accuracy with fewer triggers ({s}, {mode} "
                "mode; both of the two claims above must hold)",
                stats.combine(vs) if len(vs) == 2 else "undecided",
                "fewer triggers at each baseline's accuracy: "
                + vs[0]
                + (f"; better than periodic MPC at most matched rates: {vs[1]}" if len(vs) > 1 else ""),
            )
        )
    return out


def _log_span(run_dir: Path, jobs) -> dict:
    """What the run log says about the plan's episodes: the seconds from the first to the last
    landing and the sum of the episodes' own wall times (over every session of a resumed run)."""
    import json

    from .sweep import RUN_LOG

    stems = {j.stem for j in jobs}
    times, walls = [], 0.0
    path = run_dir / RUN_LOG
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if e.get("stem") in stems:
                times.append(float(e["time"]))
                walls += float(e.get("wall_time_s") or 0.0)
    return {"log_span_s": (max(times) - min(times)) if times else 0.0, "episode_seconds": walls}


def _finite_mean(values) -> float:
    """Mean over the agents that have a value (a stored nan is null: an agent without intervals)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else math.nan


def _share(rec, causes) -> float:
    c = rec["metrics"].get("trigger_causes", {})
    total = sum(c.values())
    return sum(c.get(k, 0) for k in causes) / total if total else 0.0


def _rate_without_heartbeats(rec) -> float:
    m = rec["metrics"]
    n = len(m["triggers"]) * rec["steps"]
    return (sum(m["triggers"]) - m.get("trigger_causes", {}).get("heartbeat", 0)) / n if n else math.nan


def _acceptance(prim, moment, noise_free, methods) -> list[str]:
    """The evaluation issue's acceptance measures, per method, from the tuned points."""
    from auv_marl.policies.registry import SPECS

    def by(recs, s, m):
        return [r for r in recs if r["scenario"] == s and r["method"] == m]

    L = [
        "| method | one-sample intervals, wc2 | least interval, wc2 [s] | rate wc2 / noise-free wc2 "
        "(no heartbeats) | yaw-driven share, heading mode (wc1, wc2) | "
        "heading RMS heading / moment mode, wc1 [deg] |",
        "|---|---|---|---|---|---|",
    ]
    for m in methods:
        w2 = by(prim, "paper_wc2", m)
        if not w2:
            continue
        one = tables.mean_ci([_finite_mean(r["metrics"]["inter_event_one_sample_share"]) for r in w2])
        least = min(
            (x for r in w2 for x in r["metrics"]["inter_event_min"] if x is not None), default=math.nan
        )
        noisy = np.mean([_rate_without_heartbeats(r) for r in w2])
        quiet = [_rate_without_heartbeats(r) for r in by(noise_free, "paper_wc2", m)]
        ratio = noisy / np.mean(quiet) if quiet and np.mean(quiet) > 0 else math.nan
        yaw = np.mean([_share(r, ("plan_heading", "error_heading")) for r in by(prim, "paper_wc1", m) + w2])
        hh = tables.mean_ci(
            [
                180 / math.pi * tables.agent_mean(r["metrics"], "steady_rms_heading")
                for r in by(prim, "paper_wc1", m)
            ]
        )
        hm = tables.mean_ci(
            [
                180 / math.pi * tables.agent_mean(r["metrics"], "steady_rms_heading")
                for r in by(moment, "paper_wc1", m)
            ]
        )
        name = f"{m} (time-triggered)" if SPECS[m].rule == "periodic" else m
        L.append(
            f"| {name} | {100 * one[0]:.1f} % | {least:.2f} | {ratio:.2f} | {100 * yaw:.1f} % | "
            f"{tables.pm(hh, 2)} / {tables.pm(hm, 2)} |"
        )
    return L + [""]


def _tuning_lines(methods) -> list[str]:
    import tomllib

    from auv_marl.policies.registry import tuned_file, tuned_source

    L = [
        "| method | mode | trials (failed) | front | chosen: steady ‖z1‖ RMS [cm], rate (train draws) | "
        "held-out: steady, rate | command |",
        "|---|---|---|---|---|---|---|",
    ]
    from auv_marl.policies.registry import SPECS

    for m, mode in ((m, mode) for m in methods for mode in MODES):
        if SPECS[m].learned:
            if mode == MODES[0]:
                L.append(f"| {m} | {mode}: a trained policy, not tuned (see the learned methods) | | | | | |")
            continue
        path = tuned_source(m, mode)
        if path is None:
            L.append(f"| {m} | not tuned (defaults) | | | | | |")
            continue
        if tuned_file(m, mode) != path:
            L.append(f"| {m} | {mode} mode: runs {path.name} | | | | | |")
            continue
        doc = tomllib.loads(path.read_text())
        meta, v, h = doc.get("meta", {}), doc.get("values", {}), doc.get("heldout", {})
        if "front" not in doc:
            L.append(f"| {m} | {path.name} (older procedure) | | | | | |")
            continue
        held = (
            "failed"
            if h.get("failed")
            else f"{100 * h.get('steady_rms_z1', math.nan):.1f} cm, "
            f"{100 * h.get('trigger_rate', math.nan):.1f} %"
        )
        L.append(
            f"| {m} | {meta.get('mode')} | {meta.get('trials')} ({meta.get('failed_trials')}) | "
            f"{len(doc['front'])} points | {100 * v['steady_rms_z1']:.1f} cm, "
            f"{100 * v['trigger_rate']:.1f} % | "
            f"{held} | `{meta.get('command')}` |"
        )
    return L + [""]


def _robustness_md(grid, conditions) -> list[str]:
    L = ["| method | " + " | ".join(conditions) + " |", "|---|" + "---|" * len(conditions)]
    for m, per in grid.items():
        cells = []
        for seeds in per:
            e = tables.mean_ci([100 * v["steady"] for v in seeds if math.isfinite(v["steady"])])
            r = tables.mean_ci([100 * v["rate"] for v in seeds])
            fail = sum(v["failed"] for v in seeds)
            cells.append(f"{tables.pm(e, 1)} cm, {r[0]:.1f} %" + (f", {fail} failed" if fail else ""))
        L.append(f"| {m} | " + " | ".join(cells) + " |")
    return L + [""]


def _contract_md(rows, seeds: int) -> list[str]:
    """The env contract's sensitivity on paper_wc1: per method and variant, the steady-state
    ||z1|| RMS (mean over agents, mean +- 95 % CI over seeds), actuator updates and broadcasts per
    second per agent; and the leader's packet feed-forward error per option."""
    if not rows:
        return []
    labels = list(dict.fromkeys(label for label, _, _ in rows))
    by = {(label, m): rs for label, m, rs in rows}
    methods = list(dict.fromkeys(m for _, m, _ in rows))
    L = [
        f"## The env contract: packets, actuator and modem (paper_wc1, {seeds} seeds)",
        "",
        "Each scripted method at its tuned point under the default contract (packets carry the "
        "sender's reference acceleration, zero-order hold, the paper's unlimited channel) and one "
        "change at a time: the packet's feed-forward (`zero`, the controller's `commanded` "
        "acceleration, a modelled `imu`, the `nominal` model of contract v2, the `true` "
        "acceleration as an oracle bound), a plan-playing actuator "
        "(`plan_moves = 25`, 0.5 s), an acoustic modem of 0.5 broadcasts/s. Cells: steady ‖z1‖ RMS "
        "[cm] (mean ± 95 % CI over seeds); actuator updates / broadcasts per second per AUV.",
        "",
        "| method | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    for m in methods:
        cells = []
        for label in labels:
            rs = by.get((label, m), [])
            if not rs:
                cells.append("–")
                continue
            e = tables.mean_ci([100 * float(np.mean(r["metrics"]["steady_rms_z1_norm"])) for r in rs])
            up = np.mean([np.mean(r["metrics"]["updates_per_s"]) for r in rs])
            bc = np.mean(
                [np.mean(r["metrics"].get("broadcasts_per_s", r["metrics"]["updates_per_s"])) for r in rs]
            )
            fail = sum(bool(r["metrics"].get("diverged")) for r in rs)
            cells.append(f"{tables.pm(e, 1)}; {up:.1f} / {bc:.1f}" + (f", {fail} failed" if fail else ""))
        L.append(f"| {m} | " + " | ".join(cells) + " |")
    L += [
        "",
        "The leader's packet feed-forward against its true acceleration at each send from t = "
        f"{metrics.TRANSIENT_END:g} s on (RMS, m/s², over every method's runs of that option):",
        "",
        "| option | error RMS | true acceleration RMS |",
        "|---|---|---|",
    ]
    for label in ["default"] + [lab for lab, env in CONTRACT_VARIANTS if "packet" in env]:
        sq = [
            (r["metrics"]["packet_accel_error_steady"][0], r["metrics"]["packet_accel_rms_steady"][0])
            for m in methods
            for r in by.get((label, m), [])
            if r["metrics"].get("packet_accel_error_steady", [None])[0] is not None
        ]
        if sq:
            err = math.sqrt(np.mean([a * a for a, _ in sq]))
            acc = math.sqrt(np.mean([b * b for _, b in sq]))
            name = "reference (default)" if label == "default" else label
            L.append(f"| {name} | {err:.4f} | {acc:.4f} |")
    return L + [""]


def _report_md(summary, methods, t2, t3, cl, figs, out, records, extra) -> str:
    from auv_marl.policies.registry import METHODS, SPECS
    from auv_marl.scenarios import list_scenarios

    from .tune import CHOICE_RULE

    prim, mom = MODES
    L = ["# auv-marl: the paper's evaluation, reproduced", ""]
    L += [
        f"{summary['episodes']} episodes{' (quick run)' if summary['quick'] else ''}; "
        f"{summary['episodes_run_now']} run now in {summary['sweep_wall_s']:.0f} s, the rest reused "
        f"(over every session: {summary['episode_seconds'] / 3600:.2f} h of episode time, "
        f"{summary['log_span_s'] / 3600:.2f} h from the first episode's landing to the last). "
        f"Fronts and tuned-point tables: {summary['seeds']} paired seeds ({prim} mode), "
        f"{summary['moment_seeds']} ({mom} mode); robustness: {summary['robustness_seeds']} seeds; "
        f"randomised layout: {summary['plan']['randomised_seeds']} seeds; obstacle scenarios: "
        f"{summary['path_seeds']} seeds; noise-free check: {summary['noise_seeds']} seeds; "
        f"{summary['duration']:g} s episodes.",
        "",
        f"**Modes.** The paper scenarios run in the *{prim} set-point mode* (their states are "
        "translational: Table 2's z1 = x, y, z and z2 = u, v, w), in which each vehicle's autopilot "
        "holds the commanded heading and the rules watch translation only; heading error stays a "
        "measured quantity (steady-state RMS). The *moment mode* (the controllers command the yaw "
        "moment and the rules watch heading too) runs its own tuning where one is stored (`auv-marl "
        "tune --mode moment`), else the heading mode's gains and thresholds (the tuning table says "
        "which).",
        "",
        "**Tuning.** `auv-marl tune --mode MODE`: a seeded NSGA-II study per method on draws of "
        "the `train` distribution (never an evaluation scenario), objectives steady RMS, transient "
        "ISE, heading RMS and trigger rate apart; the registry's point: "
        f"{CHOICE_RULE}. Periodic baselines tune the period (1-64 steps) as a dimension, and "
        "their fronts use each period's own gains.",
        "",
    ]
    L += _tuning_lines(methods)
    L += ["## Set-up", "", "| scenario | description |", "|---|---|"]
    L += [f"| `{k}` | {v} |" for k, v in list_scenarios().items() if k in EVAL_SCENARIOS]
    L += ["", "| method | label | what |", "|---|---|---|"]
    L += [f"| `{m}` | {SPECS[m].label} | {METHODS[m]} |" for m in methods]
    L += [
        "",
        "## The paper's claims, judged on our runs",
        "",
        "The trigger claim is decided on the fronts: it holds for a scenario only if ETM-MPC needs "
        "clearly fewer triggers than each compared method at that method's accuracy **and** has the "
        "lower steady-state error against periodic MPC at most of the matched rates both fronts "
        "reach. Every comparison is a paired Wilcoxon signed-rank test over seeds (effect size: "
        "rank-biserial r), Holm-corrected within its claim; with "
        f"{summary['seeds']} seeds the smallest exact p is {stats.min_exact_p(summary['seeds']):.3g}, "
        f"with {summary['moment_seeds']} (the moment mode) {stats.min_exact_p(summary['moment_seeds']):.3g}. "
        f"A comparison **holds** when its Holm-adjusted p is below {fronts.ALPHA:g} in the claim's "
        "favour, **fails** when it is below it against the claim, and is **undecided** otherwise, "
        "and always when no outcome could be significant at its number of seeds (the smallest exact p "
        "times the family's size is at least the level); a claim of several comparisons fails if one "
        "fails, holds if all hold, and is undecided otherwise. A matched rate a front never reaches is "
        "not measured, not a failure. (No equivalence margin is stated yet, so a claim cannot fail "
        "by equivalence.)",
        "",
        "| claim | verdict | numbers |",
        "|---|---|---|",
    ]
    for c in cl:
        verdict = c.get("verdict", "n/a")
        L.append(f"| {c['claim']} | {verdict if verdict == 'n/a' else f'**{verdict}**'} | {c['detail']} |")
    L += ["", "## Error against trigger rate", ""]
    L += [
        "Each event-triggered method's front is a threshold sweep around its tuned point (its rule's "
        f"thresholds × {', '.join(f'{k:g}' for k in summary['plan']['factors'])}; gains and heartbeat "
        "kept); each periodic baseline's is its period sweep "
        f"({', '.join(str(k) for k in summary['plan']['periods'])} steps) with every period's own "
        "gains. Points: mean over seeds with 95 % CIs on both axes.",
        "",
    ]
    for (s, mode), ranges in extra["ranges"].items():
        L += [
            f"### {s}, {mode} mode",
            "",
            f"![front_{s}_{mode}]({Path(figs[f'front_{s}_{mode}']).relative_to(out)})",
            "",
        ]
        L.append(
            "Measured rate range per method (mean over seeds, % of steps): "
            + ", ".join(f"{m} {100 * lo:.1f}–{100 * hi:.1f}" for m, (lo, hi) in ranges.items())
        )
        out_ = extra.get("refused", {}).get((s, mode), {})
        L.append("")
        L.append(
            f"Front points refused (their event condition caused under {fronts.MIN_EVENT_SHARE:.0%} of "
            "their triggers, the rest mostly heartbeats; mean over seeds): "
            + (
                "; ".join(
                    f"{m} " + ", ".join(f"{lab} ({100 * sh:.0f} %)" for lab, sh in pts.items())
                    for m, pts in out_.items()
                )
                if out_
                else "none"
            )
        )
        L.append("")
    L += extra["matched"]
    L += extra.get("learned", [])
    L += ["## Errors at the tuned points, transient and steady state apart", ""]
    L += [
        "The paper's MSE over the whole run measures the start-up transient, and it averages m² with "
        "(m/s)². Here the steady state (t ≥ 10 s, RMS, heading included so that no rule wins by "
        "ignoring it) and the transient (integral of squared error, t < 10 s) are measured apart, each "
        "in its own unit; a diverged episode is counted as failed, never as an error value.",
        "",
    ]
    for s in FRONT_SCENARIOS:
        L.append(tables.measures_markdown(tables.measures(records, s, methods), f"{s}, {prim} mode"))
    for s in sorted({r["scenario"] for r in extra["moment"]}):
        L.append(tables.measures_markdown(tables.measures(extra["moment"], s, methods), f"{s}, {mom} mode"))
    if extra["randomised"]:
        L += [
            "With the start layout and the reference's phase drawn per seed "
            "(`auv_marl.distributions.randomised_layout`), so that the CIs describe the method and not "
            "one configuration:",
            "",
        ]
        for s in FRONT_SCENARIOS:
            L.append(
                tables.measures_markdown(
                    tables.measures(extra["randomised"], s, methods), f"{s}, randomised layout"
                )
            )
    for s in PATH_SCENARIOS:
        L.append(tables.measures_markdown(tables.measures(records, s, methods), s))
    L += [
        "## Chattering, noise and heading: the acceptance measures",
        "",
        "At the tuned points (every rule's minimum inter-event time at dt or below): the share of "
        "one-sample inter-event intervals on `paper_wc2` and the least interval; each rule's trigger "
        "rate on `paper_wc2` against the same scenario without sensor noise (heartbeats excluded); "
        "the share of triggers caused by heading in the heading set-point mode; and the heading RMS "
        "in both modes.",
        "",
    ]
    L += _acceptance(records, extra["moment"], extra["noise_free"], methods)
    L += [
        "## Table 2 analogue (paper_wc1)",
        "",
        "The printed values are a reference, not a target: they do not fit a BlueROV2 (a 3.7 m/s "
        "velocity error is five times its top speed) nor each other in places (the z1z 'MSE' row, "
        "0.5906, is below its 'Average' row, 0.5957, though a maximum over AUVs cannot be below "
        "their mean).",
        "",
    ]
    dur = extra["durations"]
    L.append(tables.to_markdown(t2=t2["paper_wc1"], scenario="paper_wc1", duration=dur["paper_wc1"]))
    L += [
        "## Table 2 analogue (paper_wc2)",
        "",
        tables.to_markdown(t2=t2["paper_wc2"], scenario="paper_wc2", duration=dur["paper_wc2"]),
    ]
    L += [
        "## Table 3 analogue",
        "",
        tables.to_markdown(t3=t3["paper_wc1"], scenario="paper_wc1", duration=dur["paper_wc1"]),
        tables.to_markdown(t3=t3["paper_wc2"], scenario="paper_wc2", duration=dur["paper_wc2"]),
        tables.causes_markdown(t3["paper_wc1"], "paper_wc1"),
        tables.causes_markdown(t3["paper_wc2"], "paper_wc2"),
    ]
    L += [
        "## Robustness to the channel (paper_wc1)",
        "",
        "Steady-state ‖z1‖ RMS and trigger rate per packet-loss probability and delivery delay:",
        "",
    ]
    L += _robustness_md(extra["grid"], extra["conditions"])
    L += [f"![robustness]({Path(figs['robustness']).relative_to(out)})", ""]
    L += _contract_md(extra.get("contract", []), summary["plan"]["contract_seeds"])
    L += ["## Figures", ""]
    captions = {
        "fig5_obstacles": "Fig. 5 analogue: paths among obstacles (`obstacles`), every method",
        "fig6_positions": "Fig. 6 analogue: positions",
        "fig7_position_errors": "Fig. 7 analogue: position errors z1",
        "fig8_velocities": "Fig. 8 analogue: body velocities",
        "fig9_velocity_errors": "Fig. 9 analogue: velocity errors z2",
        "fig10_disturbance": "Fig. 10 analogue: composite disturbance and its estimate",
        "fig11_triggers": "Fig. 11 analogue: trigger instants per method",
        "inter_event_paper_wc1": "Inter-event times per method, paper_wc1 (minimum, one-sample share)",
        "inter_event_paper_wc2": "Inter-event times per method, paper_wc2 (with sensor noise)",
        "fig12_cluttered": "Fig. 12 analogue: paths in the cluttered scenario",
    }

    def order(name: str) -> tuple[int, str]:  # the paper's figures by number, the others after fig 11
        head = name.split("_")[0]
        return (int(head[3:]), name) if head.startswith("fig") and head[3:].isdigit() else (11, name)

    for k in sorted((k for k in figs if k in captions), key=order):
        L += [f"### {captions[k]}", "", f"![{k}]({Path(figs[k]).relative_to(out)})", ""]
    L += ["## Cost", "", "Mean wall time per episode (s):", "", "| scenario/method | s |", "|---|---|"]
    L += [f"| {k} | {v:.1f} |" for k, v in sorted(summary["wall_by_scenario_method"].items())]
    return "\n".join(L) + "\n"


def report_html(md: str, out: Path) -> str:
    """The report's Markdown as one self-contained HTML page: every figure it links (PNG paths
    relative to ``out``) embedded as a data URI, so the page opens anywhere without its folder."""
    import re

    import markdown

    # converted with the figures' paths, then each path replaced by its data URI (markdown's inline
    # patterns scan megabytes of base64 slowly; the page is the same)
    body = markdown.markdown(md, extensions=["tables"])

    def embed(m):
        data = base64.b64encode((out / m.group(1)).read_bytes()).decode()
        return f'src="data:image/png;base64,{data}"'

    body = re.sub(r'src="([^"]+\.png)"', embed, body)
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px}img{max-width:100%}"  # noqa: E501
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>auv-marl "
        f"report</title><style>{style}</style></head><body>{body}</body></html>"
    )
