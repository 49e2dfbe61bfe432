"""The paper's Table 2 and Table 3, computed from stored runs, beside the values as printed.

Every number here is recomputed from the stored records' metrics (which are themselves pure
functions of the stored trajectories, :mod:`auv_marl.metrics`): mean and 95 % confidence interval
(Student t) over seeds.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
from scipy import stats

from auv_marl.policies.registry import SPECS

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "PAPER_METHODS",
    "mean_ci",
    "pm",
    "table2",
    "table3",
    "measures",
    "measures_markdown",
    "agent_mean",
    "causes_markdown",
    "to_markdown",
]

#: Our method -> the paper's column name.
PAPER_METHODS = {name: spec.label for name, spec in SPECS.items() if spec.paper}
COMPONENTS = ("z1_x", "z1_y", "z1_z", "z2_u", "z2_v", "z2_w")
_PAPER_ROWS = ("z1i_x", "z1i_y", "z1i_z", "z2i_u", "z2i_v", "z2i_w")

#: Table 2 as printed: "MSE" (we read: max over agents) and "Average MSE" (mean over agents).
PAPER_TABLE2 = {
    "max": {
        "This paper": (1.8244, 1.0671, 0.5906, 0.7306, 1.4694, 2.4233),
        "Method 1": (1.9175, 1.1215, 0.6208, 0.7679, 1.5444, 2.5469),
        "Method 2": (2.6898, 2.0024, 1.0846, 1.7863, 1.7791, 2.9532),
        "Backstepping": (2.7447, 2.0433, 1.1067, 1.8228, 1.8155, 3.0135),
    },
    "mean": {
        "This paper": (1.0486, 0.6640, 0.5957, 0.5192, 0.8731, 1.4015),
        "Method 1": (1.0800, 0.6839, 0.6136, 0.5348, 0.8993, 1.4435),
        "Method 2": (1.8656, 1.5892, 1.0741, 1.4504, 1.2923, 2.3939),
        "Backstepping": (1.8096, 1.5415, 1.0418, 1.4069, 1.2536, 2.3221),
    },
}
#: Table 3 as printed: triggers per AUV in a 50 s run.
PAPER_TABLE3 = {
    "paper_wc1": {
        "This paper": (1002, 1287, 1379, 1314, 1385),
        "Method 1": (1242, 1595, 1709, 1629, 1717),
        "Method 2": (1302, 1673, 1792, 1708, 1800),
        "Backstepping": (1503, 1930, 2068, 1971, 2075),
    },
    "paper_wc2": {
        "This paper": (701, 900, 965, 919, 969),
        "Method 1": (841, 1070, 1158, 1092, 1163),
        "Method 2": (833, 1081, 1146, 1103, 1151),
        "Backstepping": (999, 1297, 1376, 1324, 1382),
    },
}


def mean_ci(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval (nan for a single value: one
    seed has no interval, and :func:`pm` says so)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _group(records, scenario):
    g = defaultdict(list)
    for r in records:
        if r["scenario"] == scenario:
            g[r["method"]].append(r)
    return g


def table2(records, scenario: str = "paper_wc1", methods=None) -> dict:
    """{kind: {method: {component: (mean, ci)}}} with kind "max" (the paper's "MSE") and "mean"
    (its "Average MSE"), plus the seed count per method."""
    g = _group(records, scenario)
    methods = methods or list(g)
    out = {"max": {}, "mean": {}, "seeds": {}}
    for m in methods:
        rs = g.get(m, [])
        out["seeds"][m] = len(rs)
        for kind, key in (("max", "mse_max"), ("mean", "mse_mean")):
            out[kind][m] = {c: mean_ci([r["metrics"][key][c] for r in rs]) for c in COMPONENTS}
    return out


def table3(records, scenario: str, methods=None) -> dict:
    """{method: {"count": [(mean, ci) per AUV], "fraction": [...], "seeds": n}}."""
    g = _group(records, scenario)
    methods = methods or list(g)
    out = {}
    for m in methods:
        rs = g.get(m, [])
        if not rs:
            continue
        n = len(rs[0]["metrics"]["triggers"])
        causes: dict[str, list[float]] = defaultdict(list)
        for r in rs:
            counts = r["metrics"].get("trigger_causes", {})
            total = max(sum(counts.values()), 1)
            for c in set(counts) | set(causes):
                causes[c].append(counts.get(c, 0) / total)
        out[m] = {
            "count": [mean_ci([r["metrics"]["triggers"][i] for r in rs]) for i in range(n)],
            "fraction": [mean_ci([r["metrics"]["trigger_fraction"][i] for r in rs]) for i in range(n)],
            "seeds": len(rs),
            # one trigger = one broadcast + one actuator update; the controller computes on each
            "triggers_total": mean_ci([sum(r["metrics"]["triggers"]) for r in rs]),
            "computations_total": mean_ci([sum(r["metrics"].get("computations", [])) for r in rs]),
            "qp_solves_total": mean_ci([sum(r["metrics"].get("qp_solves", [])) for r in rs]),
            "cause_share": {
                c: float(np.mean(v + [0.0] * (len(rs) - len(v)))) for c, v in sorted(causes.items())
            },
        }
    return out


def causes_markdown(t3: dict, scenario: str) -> str:
    """Triggers, controller computations and QP solves per episode (all AUVs), and what caused the
    triggers (share of all triggers, mean over seeds)."""
    names = sorted({c for row in t3.values() for c in row.get("cause_share", {})})
    hdr = ["method", "triggers", "computations", "QP solves"] + names
    lines = [
        f"**Triggers, computations, QP solves and trigger causes, {scenario}** (per episode, all AUVs)",
        "",
        "| " + " | ".join(hdr) + " |",
        "|" + "---|" * len(hdr),
    ]
    for m, row in t3.items():
        cells = [m] + [
            f"{row[k][0]:.0f}" for k in ("triggers_total", "computations_total", "qp_solves_total")
        ]
        cells += [f"{100 * row['cause_share'].get(c, 0.0):.1f} %" for c in names]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


#: (key, label, unit, scale, per-agent reduction) of the measures table: each in its own unit
MEASURES = (
    ("steady_rms_z1_norm", "steady ‖z1‖ RMS", "cm", 100.0),
    ("steady_rms_z2_norm", "steady ‖z2‖ RMS", "cm/s", 100.0),
    ("steady_rms_heading", "steady heading RMS", "deg", 180.0 / math.pi),
    ("transient_ise_z1", "transient ISE z1 (t < 10 s)", "m² s", 1.0),
    ("trigger_fraction", "trigger rate", "% of steps", 100.0),
    ("return", "env return (per AUV)", "reward", 1.0),
)


def agent_mean(metrics: dict, key: str) -> float:
    v = np.asarray(metrics.get(key, []), dtype=float)
    if v.ndim == 2:  # per agent and component: the sum over components (|z|^2 integrates so)
        v = v.sum(axis=1)
    return float(np.mean(v)) if v.size else math.nan


def measures(records, scenario: str, methods=None) -> dict:
    """{method: {"seeds", "failed", "collided", key: (mean, ci)}}: the steady state (t >= 10 s) and
    the transient (t < 10 s) apart, each in its own unit, averaged over agents, then mean and 95 %
    CI over the seeds that did not fail. A failed (diverged) episode is counted in ``failed`` and
    never enters an error mean; ``collided`` counts episodes with any collision."""
    g = _group(records, scenario)
    methods = methods or list(g)
    out = {}
    for m in methods:
        rs = g.get(m, [])
        ok = [r for r in rs if not r.get("failed", False)]
        row = {
            "seeds": len(rs),
            "failed": len(rs) - len(ok),
            "collided": sum(1 for r in rs if sum(r["metrics"].get("collision_steps", [])) > 0),
        }
        for key, _, _, scale in MEASURES:
            row[key] = mean_ci([scale * agent_mean(r["metrics"], key) for r in ok])
        out[m] = row
    return out


def measures_markdown(t: dict, scenario: str) -> str:
    """The measures table; with one seed a CI is "n/a (1 seed)", never "± 0"."""
    hdr = ["method", "seeds", "failed", "collided"] + [f"{label} [{unit}]" for _, label, unit, _ in MEASURES]
    lines = [
        f"**Steady state and transient apart, {scenario}** (mean over AUVs; mean ± 95 % CI over seeds)",
        "",
        "| " + " | ".join(hdr) + " |",
        "|" + "---|" * len(hdr),
    ]
    for m, row in t.items():
        cells = [m, str(row["seeds"]), str(row["failed"]), str(row["collided"])]
        for key, *_ in MEASURES:
            mean, ci = row[key]
            if not math.isfinite(mean):
                cells.append("–")
            elif row["seeds"] - row["failed"] == 1:
                cells.append(f"{mean:.3g} (n/a, 1 seed)")
            else:
                cells.append(f"{mean:.3g} ± {ci:.2g}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def pm(mc, digits=4) -> str:
    """ "mean ± ci"; "mean (n/a, 1 seed)" without an interval, never "± 0"; "–" without a mean."""
    m, c = mc
    if not math.isfinite(m):
        return "–"
    if not math.isfinite(c):
        return f"{m:.{digits}f} (n/a, 1 seed)"
    return f"{m:.{digits}f} ± {c:.{digits}f}"


_fmt = pm


def to_markdown(t2: dict | None = None, t3: dict | None = None, scenario: str = "") -> str:
    """Markdown for a Table 2 and/or a Table 3 analogue with the printed values beside ours."""
    lines = []
    if t2 is not None:
        methods = list(t2["max"])
        for kind, title in (("max", "MSE (max over AUVs)"), ("mean", "Average MSE (mean over AUVs)")):
            hdr = ["component"] + [f"{m} (n={t2['seeds'][m]})" for m in methods]
            printed = [m for m in methods if m in PAPER_METHODS]
            hdr += [f"{PAPER_METHODS[m]} as printed" for m in printed]
            lines += [
                f"**{title}, {scenario}** (ours: mean ± 95 % CI over seeds)",
                "",
                "| " + " | ".join(hdr) + " |",
                "|" + "---|" * len(hdr),
            ]
            for c in COMPONENTS[: len(_PAPER_ROWS)]:
                row = [c] + [_fmt(t2[kind][m][c]) for m in methods]
                row += [f"{PAPER_TABLE2[kind][PAPER_METHODS[m]][COMPONENTS.index(c)]:.4f}" for m in printed]
                lines.append("| " + " | ".join(row) + " |")
            lines.append("")
    if t3 is not None:
        methods = list(t3)
        printed = [m for m in methods if m in PAPER_METHODS]
        hdr = (
            ["AUV"]
            + [f"{m} (n={t3[m]['seeds']})" for m in methods]
            + [f"{PAPER_METHODS[m]} as printed" for m in printed]
        )
        lines += [
            f"**Triggers per AUV, {scenario}** (count, and share of the episode's steps; mean ± 95 % CI)",
            "",
            "| " + " | ".join(hdr) + " |",
            "|" + "---|" * len(hdr),
        ]
        n = len(next(iter(t3.values()))["count"]) if t3 else 0
        for i in range(n):
            row = [f"AUV{i + 1}"]
            for m in methods:
                c, f = t3[m]["count"][i], t3[m]["fraction"][i]
                row.append(f"{pm(c, 0)} ({100 * f[0]:.1f} %)")
            pt = PAPER_TABLE3.get(scenario, {})
            row += [
                str(pt[PAPER_METHODS[m]][i]) if PAPER_METHODS[m] in pt and i < 5 else "–" for m in printed
            ]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)
