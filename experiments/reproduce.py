"""The paper's whole evaluation from our own runs: sweep, figures, tables, claims, report.

``auv-marl reproduce [-o DIR] [--quick]`` runs every method of :mod:`auv_marl.policies.registry` on the four
evaluation scenarios with several seeds (resumable), then writes ``DIR/REPORT.md`` and a
self-contained ``DIR/report.html``.
"""

from __future__ import annotations

import base64
import math
import time
from pathlib import Path

import numpy as np

from auv_marl import metrics
from auv_marl.scenarios import load_scenario

from . import figures, tables
from .runner import load_run
from .sweep import Job, sweep

__all__ = ["EVAL_SCENARIOS", "plan_jobs", "reproduce", "claims"]

EVAL_SCENARIOS = ("paper_wc1", "paper_wc2", "obstacles", "cluttered")
PAPER_ORDER = tuple(tables.PAPER_METHODS)  # the paper's methods, in the registry's order
#: ``--quick``: one seed of 40 s episodes (long enough for the formation to reach the obstacles).
QUICK_DURATION = 40.0


def plan_jobs(methods, scenarios=EVAL_SCENARIOS, seeds=10, duration=None) -> list[Job]:
    return [Job(s, m, seed, duration) for s in scenarios for seed in range(seeds) for m in methods]


def _mean_sum_mse(rec):
    return float(np.mean([rec["metrics"]["mse_mean"][c] for c in tables.COMPONENTS]))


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


def claims(records, methods) -> list[dict]:
    """Each of the paper's claims, judged on our runs, with the numbers."""
    out = []
    paper = [m for m in PAPER_ORDER if m in methods]

    def by(s, m):
        return [r for r in records if r["scenario"] == s and r["method"] == m]

    for s in ("paper_wc1", "paper_wc2"):
        vals = {m: tables.mean_ci([_mean_sum_mse(r) for r in by(s, m)]) for m in paper}
        vals = {m: v for m, v in vals.items() if math.isfinite(v[0])}
        if vals:
            best = min(vals, key=lambda m: vals[m][0])
            ordered = sorted(vals, key=lambda m: vals[m][0])
            clear = (
                len(ordered) < 2
                or vals[ordered[0]][0] + vals[ordered[0]][1] < vals[ordered[1]][0] - vals[ordered[1]][1]
            )
            out.append(
                {
                    "claim": f"ETM-MPC has the lowest MSE ({s}; mean over the six Table-2 "
                    "components of the average-over-AUVs MSE)",
                    "holds": best == "etm_mpc",
                    "detail": ", ".join(
                        f"{m} {tables.pm(v, 4)}" for m, v in sorted(vals.items(), key=lambda kv: kv[1][0])
                    )
                    + ("" if clear else " (the two best overlap within their 95 % CIs)"),
                }
            )
        trig = {m: tables.mean_ci([float(np.sum(r["metrics"]["triggers"])) for r in by(s, m)]) for m in paper}
        trig = {m: v for m, v in trig.items() if math.isfinite(v[0])}
        if trig:
            best = min(trig, key=lambda m: trig[m][0])
            out.append(
                {
                    "claim": f"ETM-MPC needs the fewest triggers ({s}; total over the five AUVs)",
                    "holds": best == "etm_mpc",
                    "detail": ", ".join(
                        f"{m} {tables.pm(v, 0)}" for m, v in sorted(trig.items(), key=lambda kv: kv[1][0])
                    ),
                }
            )
        em = by(s, "etm_mpc")
        if em:
            per = np.mean([r["metrics"]["triggers"] for r in em], axis=0)
            out.append(
                {
                    "claim": f"the leader AUV1 triggers least ({s}, ETM-MPC)",
                    "holds": bool(np.argmin(per) == 0),
                    "detail": "mean triggers per AUV: "
                    + ", ".join(f"AUV{i + 1} {c:.0f}" for i, c in enumerate(per)),
                }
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
                {
                    "claim": f"the formation avoids the obstacles ({s})",
                    "holds": coll == 0,
                    "detail": f"ETM-MPC: {coll} collision steps over {len(rs)} seeds, least "
                    f"clearance {clr:.2f} m; "
                    + "others' collision steps: "
                    + ", ".join(f"{m} {c}" for m, c in others.items()),
                }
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
                "holds": None,
                "detail": f"measured: {tables.pm(emax, 2)} m and {tables.pm(vmax, 2)} m/s "
                "(a 3.7 m/s velocity error is five times the BlueROV2's top speed; the paper's "
                "vehicle is not stated)",
            }
        )
    return out


def _load_traj(run_dir, job):
    return load_run(run_dir, job.stem)[0]


def reproduce(
    out_dir,
    quick: bool = False,
    seeds: int | None = None,
    workers: int = 2,
    methods=None,
    progress=None,
    log=print,
) -> dict:
    from auv_marl.policies.registry import METHODS, TUNED_DIR

    out = Path(out_dir)
    run_dir = out / "runs"
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    methods = list(methods or METHODS)
    seeds = seeds if seeds is not None else (1 if quick else 10)
    duration = QUICK_DURATION if quick else None
    jobs = plan_jobs(methods, EVAL_SCENARIOS, seeds, duration)
    t0 = time.perf_counter()
    records, ran = sweep(jobs, run_dir, workers, progress)
    sweep_s = time.perf_counter() - t0

    figs = {}
    first = {s: {m: Job(s, m, 0, duration) for m in methods} for s in EVAL_SCENARIOS}
    main = "etm_mpc" if "etm_mpc" in methods else methods[0]
    sc1 = load_scenario("paper_wc1")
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
    for s in ("paper_wc1", "paper_wc2"):  # inter-event times: the chattering a minimum interval would hide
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

    t2 = {s: tables.table2(records, s, methods) for s in ("paper_wc1", "paper_wc2")}
    t3 = {s: tables.table3(records, s, methods) for s in ("paper_wc1", "paper_wc2")}
    cl = claims(records, methods)
    tuned = {}
    for m in methods:
        p = TUNED_DIR / f"{m}.toml"
        tuned[m] = p.read_text() if p.exists() else None
    walls = {}
    for r in records:
        walls.setdefault((r["scenario"], r["method"]), []).append(r["wall_time_s"])
    summary = {
        "episodes": len(jobs),
        "episodes_run_now": ran,
        "sweep_wall_s": sweep_s,
        "seeds": seeds,
        "quick": quick,
        "duration": duration or sc1.duration,
        "wall_by_scenario_method": {f"{s}/{m}": float(np.mean(v)) for (s, m), v in walls.items()},
    }
    md = _report_md(summary, methods, t2, t3, cl, figs, tuned, out, records)
    (out / "REPORT.md").write_text(md)
    (out / "report.html").write_text(_html(md, out))
    from .runner import dumps

    (out / "summary.json").write_text(dumps({"summary": summary, "claims": cl}, indent=1))
    return {
        "summary": summary,
        "claims": cl,
        "tables": {"table2": t2, "table3": t3},
        "figures": {k: str(v) for k, v in figs.items()},
    }


def _report_md(summary, methods, t2, t3, cl, figs, tuned, out, records=()) -> str:
    from auv_marl.policies.registry import METHODS
    from auv_marl.scenarios import list_scenarios

    L = ["# auv-marl: the paper's evaluation, reproduced", ""]
    L += [
        f"{summary['episodes']} episodes ({summary['seeds']} seeds × {len(methods)} methods × "
        f"{len(EVAL_SCENARIOS)} scenarios, "
        f"{summary['duration']:g} s each{' — quick run' if summary['quick'] else ''}); "
        f"{summary['episodes_run_now']} run now in {summary['sweep_wall_s']:.0f} s, the rest reused.",
        "",
    ]
    L += ["## Set-up", "", "| scenario | description |", "|---|---|"]
    L += [f"| `{k}` | {v} |" for k, v in list_scenarios().items() if k in EVAL_SCENARIOS]
    L += [
        "",
        "Vehicle: BlueROV2 Heavy (von Benzon et al. 2022, Table A1), Fossen 6-DOF, dt = 0.02 s. "
        "Controllers get the "
        "nominal model; the plant carries the scenario's model mismatch.",
        "",
        "| method | what |",
        "|---|---|",
    ]
    L += [f"| `{m}` | {METHODS[m]} |" for m in methods]
    L += [
        "",
        "Tuning: `auv-marl tune` (a seeded multi-objective Optuna study per method on draws of "
        "the `train` distribution, or, for results older than it, one seeded random search on "
        "the `tuning` scenario); the stored results:",
        "",
    ]
    for m in methods:
        if tuned[m]:
            meta = [
                ln
                for ln in tuned[m].splitlines()
                if ln.startswith(
                    ("best_value", "default_value", "budget", "command", "optimiser", "chosen_trial")
                )
            ]
            L.append(f"- `{m}`: " + "; ".join(meta))
        else:
            L.append(f"- `{m}`: not tuned (defaults)")
    L += [
        "",
        "## The paper's claims, judged on our runs",
        "",
        "| claim | holds here? | numbers |",
        "|---|---|---|",
    ]
    for c in cl:
        verdict = "n/a" if c["holds"] is None else ("**yes**" if c["holds"] else "**no**")
        L.append(f"| {c['claim']} | {verdict} | {c['detail']} |")
    L += ["", "## Errors, transient and steady state apart", ""]
    L += [
        "The paper's MSE over the whole run measures the start-up transient (the first 10 s hold "
        "nearly all of it), and it averages m² with (m/s)². Here the steady state (t ≥ 10 s, RMS, "
        "heading included so that no rule wins by ignoring it) and the transient (integral of "
        "squared error, t < 10 s) are measured apart, each in its own unit; a diverged episode is "
        "counted as failed, never as an error value.",
        "",
    ]
    for s in EVAL_SCENARIOS:
        L.append(tables.measures_markdown(tables.measures(records, s, methods), s))
    L += [
        "",
        "## Table 2 analogue (paper_wc1)",
        "",
        "The printed values are a reference, not a target: they do not fit a BlueROV2 (a 3.7 m/s "
        "velocity error is five "
        "times its top speed) nor each other in places (the z1z 'MSE' row, 0.5906, is below its "
        "'Average' row, 0.5957, "
        "though a maximum over AUVs cannot be below their mean).",
        "",
    ]
    L.append(tables.to_markdown(t2=t2["paper_wc1"], scenario="paper_wc1"))
    L += ["## Table 2 analogue (paper_wc2)", "", tables.to_markdown(t2=t2["paper_wc2"], scenario="paper_wc2")]
    L += [
        "## Table 3 analogue",
        "",
        tables.to_markdown(t3=t3["paper_wc1"], scenario="paper_wc1"),
        tables.to_markdown(t3=t3["paper_wc2"], scenario="paper_wc2"),
        tables.causes_markdown(t3["paper_wc1"], "paper_wc1"),
        tables.causes_markdown(t3["paper_wc2"], "paper_wc2"),
    ]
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

    for k in sorted(figs, key=order):
        L += [f"### {captions[k]}", "", f"![{k}]({Path(figs[k]).relative_to(out)})", ""]
    L += ["## Cost", "", "Mean wall time per episode (s):", "", "| scenario/method | s |", "|---|---|"]
    L += [f"| {k} | {v:.1f} |" for k, v in sorted(summary["wall_by_scenario_method"].items())]
    return "\n".join(L) + "\n"


def _html(md: str, out: Path) -> str:
    import re

    import markdown

    def embed(m):
        alt, src = m.group(1), m.group(2)
        data = base64.b64encode((out / src).read_bytes()).decode()
        return f"![{alt}](data:image/png;base64,{data})"

    body = markdown.markdown(re.sub(r"!\[([^\]]*)\]\(([^)]+\.png)\)", embed, md), extensions=["tables"])
    style = (
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
        "table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px}img{max-width:100%}"  # noqa: E501
    )
    return (
        "<!doctype html><html><head><meta charset='utf-8'><title>auv-marl "
        f"report</title><style>{style}</style></head><body>{body}</body></html>"
    )
