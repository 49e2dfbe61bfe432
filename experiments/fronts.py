"""Error against trigger rate, as event-triggered control is judged: every method's front on a
scenario, read at matched rates, and the paper's trigger claim decided on it with paired tests.

- **Fronts** (:func:`front_points`). An event-triggered method's front is a threshold sweep around
  its tuned point: the rule's threshold parameters (``MethodSpec.thresholds``) scaled together by
  each of :data:`FACTORS`, its gains and heartbeat kept. A periodic baseline's front is its period
  sweep, :data:`PERIODS`, each period with its own tuned gains (the tuned file's ``periods``
  table); a method triggered every step is one point.
- **Per-episode values** (:func:`point_values`): triggers per AUV per second, steady-state RMS of
  ‖z1‖ (t >= 10 s, m), transient ISE of z1 (t < 10 s, m² s) and steady heading RMS (rad), each
  the mean over the AUVs; a failed (diverged) episode is nan in every error and counted apart.
- **Matched rates** (:func:`matched`): each seed's curve read at a trigger rate by
  :func:`~auv_marl.experiments.stats.at_rate` (inside its measured range only), then mean and CI
  over seeds.
- **The trigger claim** (:func:`trigger_claims`): the paper's method must need clearly fewer
  triggers than each paper baseline at that baseline's accuracy, and have a lower steady-state
  error than periodic MPC at most matched rates; each is a small family of paired Wilcoxon tests,
  Holm-corrected within the claim.

Pure functions over records; nothing here runs an episode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from . import stats, tables

__all__ = [
    "FACTORS",
    "PERIODS",
    "MATCHED_RATES",
    "front_points",
    "point_values",
    "curves",
    "matched",
    "matched_markdown",
    "rate_at_error",
    "trigger_claims",
    "NON_EVENT_CAUSES",
    "MIN_EVENT_SHARE",
    "event_share",
    "admit",
]

#: threshold factors of an event-triggered method's front (1: its tuned point). Denser above 1,
#: where the measured curves bend; below 1/8 the rules' noise gates hold the rate where it is.
FACTORS = (0.125, 0.25, 0.5, 1.0, 1.5, 2.0, 4.0)
#: sampling periods of a periodic baseline's front, control steps
PERIODS = (1, 2, 4, 8, 16, 32, 64)
#: matched trigger rates, share of control steps
MATCHED_RATES = (0.02, 0.05, 0.10, 0.20)
ALPHA = 0.05
#: the trigger causes that are not an event rule's own condition: the first step, its heartbeat
#: floor, the shared safety event, a schedule, a rule that does not say
NON_EVENT_CAUSES = ("first", "heartbeat", "safety", "periodic", "unspecified")
#: the least share of a point's triggers its event condition must cause for it to be a front point
#: of an event-triggered method: a point whose triggers are mostly heartbeats measures the floor,
#: not the rule
MIN_EVENT_SHARE = 0.5


def front_points(method: str, mode: str, factors=FACTORS, periods=PERIODS) -> list[tuple[str, dict]]:
    """``(label, parameter overrides)`` for each point of the method's front in action ``mode``;
    the tuned point's overrides are empty (so it is the same job as the tables')."""
    from auv_marl.policies.registry import (
        PRICE_KEY,
        SPECS,
        method_params,
        period_params,
        rule_defaults,
        trained_prices,
    )

    spec = SPECS[method]
    if spec.learned:  # the headline policy, and one point per other trigger price it was trained at
        return [("trained", {})] + [(f"price {p}", {PRICE_KEY: float(p)}) for p in trained_prices(method)]
    base = method_params(method, mode=mode)
    if spec.periodic:
        out = []
        for P in periods:
            p = period_params(method, P, mode)
            out.append((f"P{P}", {} if p == base else p))
        return out
    if not spec.thresholds:
        return [("every step", {})]
    full = {**rule_defaults(method), **spec.defaults, **base}
    out = []
    for k in factors:
        over = {} if k == 1.0 else {key: float(full[key]) * k for key in spec.thresholds}
        out.append((f"x{k:g}", over))
    return out


def point_values(record: dict, dt: float) -> dict:
    """One episode's front values (means over AUVs); errors nan when it failed."""
    m = record["metrics"]
    rate = float(np.mean(m["trigger_fraction"]))
    failed = bool(record.get("failed", False))

    def err(key):
        return math.nan if failed else tables.agent_mean(m, key)

    return {
        "seed": int(record["seed"]),
        "event_share": event_share(record),
        "rate": rate,
        "per_s": rate / dt,
        "steady": err("steady_rms_z1_norm"),
        "transient": err("transient_ise_z1"),
        "heading": err("steady_rms_heading"),
        "failed": failed,
        "collided": sum(m.get("collision_steps", [])) > 0,
    }


def event_share(record: dict) -> float:
    """The share of one episode's triggers caused by the event condition itself (not
    :data:`NON_EVENT_CAUSES`), from its cause log; nan without a trigger."""
    causes = record["metrics"].get("trigger_causes", {})
    total = sum(causes.values())
    if not total:
        return math.nan
    return sum(c for k, c in causes.items() if k not in NON_EVENT_CAUSES) / total


def admit(points: list[list[dict]], labels: Sequence[str]) -> tuple[list[list[dict]], dict[str, float]]:
    """An event-triggered method's front points (per point, its seeds' :func:`point_values`) with
    those refused whose triggers the event condition caused less than :data:`MIN_EVENT_SHARE` of
    (mean over seeds); returns (the admitted points, {label: event share} of the refused)."""
    kept, refused = [], {}
    for label, seeds in zip(labels, points):
        shares = [v["event_share"] for v in seeds if math.isfinite(v.get("event_share", math.nan))]
        share = float(np.mean(shares)) if shares else math.nan
        if seeds and not share >= MIN_EVENT_SHARE:
            refused[label] = share
        else:
            kept.append(seeds)
    return kept, refused


def curves(points: dict[str, list[list[dict]]]) -> dict[str, dict[int, tuple[np.ndarray, ...]]]:
    """{method: {seed: (rates, steady, transient)}} from {method: [values of each front point's
    seeds]} (the output of :func:`point_values`, one list per front point)."""
    out: dict = {}
    for m, pts in points.items():
        by: dict[int, list] = {}
        for seeds in pts:
            for v in seeds:
                by.setdefault(v["seed"], []).append((v["rate"], v["steady"], v["transient"]))
        out[m] = {s: tuple(np.asarray(c, float).T) for s, c in sorted(by.items())}
    return out


def matched(cv: dict, rates: Sequence[float] = MATCHED_RATES, what: int = 1) -> dict:
    """{method: {rate: (per-seed values, (mean, ci))}}: each seed's curve at each rate (``what``:
    1 steady-state RMS, 2 transient ISE); a seed outside its measured range gives nan."""
    out = {}
    for m, seeds in cv.items():
        row = {}
        for r in rates:
            vals = {s: stats.at_rate(c[0], c[what], r) for s, c in seeds.items()}
            fin = [v for v in vals.values() if math.isfinite(v)]
            row[r] = (vals, tables.mean_ci(fin) if len(fin) * 2 >= len(vals) else (math.nan, math.nan))
        out[m] = row
    return out


def matched_markdown(mt: dict, scenario: str, mode: str, dt: float, scale: float = 100.0) -> str:
    rates = list(next(iter(mt.values()))) if mt else list(MATCHED_RATES)
    hdr = ["method"] + [f"{r:.0%} ({r / dt:g} /s)" for r in rates]
    lines = [
        f"**Steady-state ‖z1‖ RMS [cm] at matched trigger rates, {scenario}, {mode} mode** (each "
        "seed's front interpolated in log-rate, inside its measured range only; mean ± 95 % CI over "
        "seeds; n/a: fewer than half the seeds reach the rate)",
        "",
        "| " + " | ".join(hdr) + " |",
        "|" + "---|" * len(hdr),
    ]
    for m, row in mt.items():
        cells = [m]
        for r in rates:
            vals, (mean, ci) = row[r]
            n = sum(math.isfinite(v) for v in vals.values())
            if not math.isfinite(mean):
                cells.append("n/a")
            else:
                txt = tables.pm((scale * mean, scale * ci), 2)
                cells.append(txt + (f" (n = {n})" if n < len(vals) else ""))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def rate_at_error(rates, errors, target: float) -> float:
    """The lowest trigger rate at which one seed's curve reaches ``target`` error: the points sorted
    by rate, the first that is at or below the target, interpolated in log-rate with the point
    before it; inf when no measured point reaches it (the method never gets that accurate in its
    measured range), nan without a finite target."""
    r, e = np.asarray(rates, float), np.asarray(errors, float)
    ok = np.isfinite(r) & np.isfinite(e) & (r > 0)
    r, e = r[ok], e[ok]
    if not math.isfinite(target) or r.size == 0:
        return math.nan
    order = np.argsort(r)
    r, e = r[order], e[order]
    hit = np.nonzero(e <= target)[0]
    if hit.size == 0:
        return math.inf
    k = int(hit[0])
    if k == 0:
        return float(r[0])
    lr0, lr1 = math.log(r[k - 1]), math.log(r[k])
    w = (e[k - 1] - target) / (e[k - 1] - e[k])
    return float(math.exp(lr0 + w * (lr1 - lr0)))


def _finite_for_ranks(x: np.ndarray) -> np.ndarray:
    """inf (never reached) as a value above every finite one: the signed-rank test uses ranks."""
    x = np.asarray(x, float).copy()
    fin = x[np.isfinite(x)]
    big = 10.0 * (np.max(np.abs(fin)) if fin.size else 1.0) + 1.0
    x[np.isposinf(x)] = big
    return x


def _most(rows: Sequence[dict]) -> str:
    """ "At most matched rates", over the rates both fronts reach (a rate one front never reaches
    is not a failure, it is not measured): "holds" when more of them hold than do not, "fails"
    when more fail than do not, else "undecided" (also when no rate is reached)."""
    measured = [r["verdict"] for r in rows if r["n"] >= 2]
    if not measured:
        return "undecided"
    if 2 * measured.count("holds") > len(measured):
        return "holds"
    if 2 * measured.count("fails") > len(measured):
        return "fails"
    return "undecided"


def trigger_claims(
    cv: dict, tuned: dict[str, list[dict]], paper: str, baselines: Sequence[str], periodic: str | None
) -> list[dict]:
    """The paper's trigger claim on one scenario and mode, as two small families of paired tests.

    ``cv``: :func:`curves`; ``tuned``: {method: per-seed :func:`point_values` at its tuned point};
    ``paper``: the paper's method; ``baselines``: the paper's compared methods; ``periodic``: the
    periodic MPC baseline. Returns the two claims with their per-comparison numbers."""
    out = []
    if paper not in cv:
        return out
    rows, ps = [], []
    for b in baselines:
        if b not in tuned:
            continue
        pairs = []
        for v in tuned[b]:
            c = cv[paper].get(v["seed"])
            if c is None or not math.isfinite(v["steady"]):
                continue
            pairs.append((rate_at_error(c[0], c[1], v["steady"]), v["rate"]))
        if not pairs:
            continue
        a, bb = (np.array(x) for x in zip(*pairs))
        test = stats.paired_test(_finite_for_ranks(a), bb)
        rows.append(
            {
                "baseline": b,
                "n": len(pairs),
                "never_reached": int(np.sum(np.isinf(a))),
                "paper_rate_median": float(np.median(a)),
                "baseline_rate_median": float(np.median(bb)),
                **test,
            }
        )
        ps.append(test["p"])
    for row, padj in zip(rows, stats.holm(ps)):
        row["p_holm"] = padj
        row["verdict"] = stats.verdict(padj, row["median_difference"], row["n"], len(rows), ALPHA)
        if row["verdict"] == "holds" and row["never_reached"]:  # some seeds never get that accurate
            row["verdict"] = "undecided"
        row["fewer"] = row["verdict"] == "holds"
    v = stats.combine([r["verdict"] for r in rows])
    out.append(
        {
            "claim": "fewer triggers at each baseline's accuracy",
            "verdict": v,
            "holds": v == "holds",
            "rows": rows,
        }
    )
    if periodic in cv:
        rows, ps = [], []
        for r in MATCHED_RATES:
            a, b = [], []
            for s, c in cv[paper].items():
                d = cv[periodic].get(s)
                if d is None:
                    continue
                a.append(stats.at_rate(c[0], c[1], r))
                b.append(stats.at_rate(d[0], d[1], r))
            test = stats.paired_test(a, b)
            rows.append({"rate": r, **test})
            ps.append(test["p"])
        family = sum(r["n"] >= 2 for r in rows)  # the rates both fronts reach: Holm's family
        for row, padj in zip(rows, stats.holm(ps)):
            row["p_holm"] = padj
            row["verdict"] = stats.verdict(padj, row["median_difference"], row["n"], family, ALPHA)
            row["better"] = row["verdict"] == "holds"
        out.append(
            {
                "claim": "lower steady-state error than periodic MPC at most matched rates",
                "verdict": _most(rows),
                "holds": _most(rows) == "holds",
                "rows": rows,
            }
        )
    return out
