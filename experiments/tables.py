"""The paper's Table 2 and Table 3, computed from stored runs, beside the values as printed.

Every number here is recomputed from the stored records' metrics (which are themselves pure
functions of the stored trajectories, :mod:`auv_marl.metrics`): mean and 95 % confidence interval
(Student t) over seeds.

:func:`table2`, :func:`table3` and :func:`measures` return plain data in the units of the metrics
(SI: m, m/s, rad, s; a fraction of steps is 0-1), every mean-over-seeds a :func:`stat`
(``{"mean", "ci95", "n"}``) and every per-AUV value keyed by the agent's name: what
``auv-marl compare --json`` and ``tables.json`` print (:mod:`auv_marl.experiments.output`).
The renderings (:class:`TextTable`: Markdown for files and the report, rich for a terminal)
convert to the units their headers name (cm, %, deg).

The paper's printed values (:data:`PAPER_TABLE2`, :data:`PAPER_TABLE3`) are of its 50 s runs
(:data:`PAPER_DURATION`) of its two working conditions; they are shown beside runs of that length
of ``paper_wc1`` / ``paper_wc2`` only (:func:`shows_paper`), else a note says why they are not.
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from scipy import stats

from auv_marl.policies.registry import SPECS
from auv_marl.render import agent_label, agent_name

__all__ = [
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "PAPER_METHODS",
    "PAPER_DURATION",
    "TextTable",
    "mean_ci",
    "stat",
    "pm",
    "pm_stat",
    "run_length",
    "shows_paper",
    "measures_tables",
    "paper_tables",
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
#: The length of the paper's runs, s: its printed values are of 50 s runs.
PAPER_DURATION = 50.0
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
    v = _finite(values)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def _finite(values) -> np.ndarray:
    return np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)


def stat(values) -> dict:
    """A mean over seeds as labelled data: ``{"mean", "ci95", "n"}``, ``ci95`` the half-width of
    the 95 % Student-t interval (nan, null in JSON, below 2 values), ``n`` the finite values."""
    mean, ci = mean_ci(values)
    return {"mean": mean, "ci95": ci, "n": int(_finite(values).size)}


def _group(records, scenario):
    g = defaultdict(list)
    for r in records:
        if r["scenario"] == scenario:
            g[r["method"]].append(r)
    return g


def run_length(records, scenario: str) -> float | None:
    """The configured episode length (s) of the scenario's records, if they share one (else, or
    when a record does not say, None)."""
    lengths = {(r.get("config") or {}).get("duration") for r in records if r["scenario"] == scenario}
    return float(lengths.pop()) if len(lengths) == 1 and None not in lengths else None


def shows_paper(scenario: str, duration: float | None) -> bool:
    """Whether the paper's printed values describe runs of ``scenario`` lasting ``duration`` s:
    its two working conditions at its 50 s."""
    return scenario in PAPER_TABLE3 and duration is not None and math.isclose(duration, PAPER_DURATION)


def _paper_note(scenario: str, duration: float | None) -> str:
    if shows_paper(scenario, duration):
        return ""
    if scenario not in PAPER_TABLE3:
        why = f"{scenario} is not one of the paper's working conditions (paper_wc1, paper_wc2)"
    elif duration is None:
        why = "these runs' length is not known (or not the same for all)"
    else:
        why = f"these runs last {duration:g} s"
    return (
        f"The paper's printed values are of its {PAPER_DURATION:g} s runs of working conditions 1 "
        f"and 2 and are not shown: {why}."
    )


def table2(records, scenario: str = "paper_wc1", methods=None) -> dict:
    """{"mse_max" (the paper's "MSE": max over AUVs) / "mse_mean" (its "Average MSE": mean over
    AUVs): {method: {component: stat}}, "seeds": {method: n}}; MSE in m² (z1) and m²/s² (z2)."""
    g = _group(records, scenario)
    methods = methods or list(g)
    out = {"mse_max": {}, "mse_mean": {}, "seeds": {}}
    for m in methods:
        rs = g.get(m, [])
        out["seeds"][m] = len(rs)
        for key in ("mse_max", "mse_mean"):
            out[key][m] = {c: stat([r["metrics"][key][c] for r in rs]) for c in COMPONENTS}
    return out


def table3(records, scenario: str, methods=None) -> dict:
    """{method: {"seeds": n, "triggers" / "trigger_fraction": {agent: stat}, "triggers_total",
    "computations_total", "broadcasts_total", "qp_solves_total": stat (per episode, all AUVs), "cause_share":
    {cause: stat}}}: counts, and fractions of the episode's steps (0-1) or of its triggers."""
    g = _group(records, scenario)
    methods = methods or list(g)
    out = {}
    for m in methods:
        rs = g.get(m, [])
        if not rs:
            continue
        names = [agent_name(i) for i in range(len(rs[0]["metrics"]["triggers"]))]
        causes: dict[str, list[float]] = defaultdict(list)
        for r in rs:
            counts = r["metrics"].get("trigger_causes", {})
            total = max(sum(counts.values()), 1)
            for c in set(counts) | set(causes):
                causes[c].append(counts.get(c, 0) / total)
        out[m] = {
            "seeds": len(rs),
            "triggers": {a: stat([r["metrics"]["triggers"][i] for r in rs]) for i, a in enumerate(names)},
            "trigger_fraction": {
                a: stat([r["metrics"]["trigger_fraction"][i] for r in rs]) for i, a in enumerate(names)
            },
            # a trigger is an actuator update; the controller computes (solves) on each, and the
            # agent broadcasts unless its modem is busy (then the broadcast waits): counted apart
            "triggers_total": stat([sum(r["metrics"]["triggers"]) for r in rs]),
            "computations_total": stat([sum(r["metrics"].get("computations", [])) for r in rs]),
            "broadcasts_total": stat(
                [sum(r["metrics"].get("broadcasts", r["metrics"]["triggers"])) for r in rs]
            ),
            "qp_solves_total": stat([sum(r["metrics"].get("qp_solves", [])) for r in rs]),
            # a cause absent from a seed's run is a share of 0 there
            "cause_share": {c: stat(v + [0.0] * (len(rs) - len(v))) for c, v in sorted(causes.items())},
        }
    return out


#: (key, label, unit shown, scale from the metric's SI unit) of the measures table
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
    """{method: {"seeds", "failed", "collided", key: stat}}: the steady state (t >= 10 s) and the
    transient (t < 10 s) apart, averaged over agents, in the metrics' own units (m, m/s, rad,
    m² s, a 0-1 fraction of steps, reward), then mean and 95 % CI over the seeds that did not
    fail. A failed (diverged) episode is counted in ``failed`` and never enters an error mean;
    ``collided`` counts episodes with any collision."""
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
        for key, *_ in MEASURES:
            row[key] = stat([agent_mean(r["metrics"], key) for r in ok])
        out[m] = row
    return out


@dataclass
class TextTable:
    """One table as text cells, rendered as Markdown (:meth:`markdown`: files, the report) or for
    a terminal (:meth:`rich`); ``note`` is a line below it. ``transposable``: a terminal too narrow
    for it may show it with rows and columns swapped (:meth:`transposed`)."""

    title: str
    caption: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""
    transposable: bool = True

    def markdown(self) -> str:
        lines = [
            f"**{self.title}** {self.caption}".rstrip(),
            "",
            "| " + " | ".join(self.header) + " |",
            "|" + "---|" * len(self.header),
        ]
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        lines.append("")
        if self.note:
            lines += [self.note, ""]
        return "\n".join(lines)

    def transposed(self) -> TextTable:
        """The same cells with rows and columns swapped (the first column's cells the header)."""
        header = [""] + [row[0] for row in self.rows]
        rows = [[h] + [row[k] for row in self.rows] for k, h in enumerate(self.header) if k > 0]
        return TextTable(self.title, self.caption, header, rows, self.note)

    def rich(self) -> list:
        """For a terminal: the title line (:class:`rich.text.Text`, wrapped at the console's
        width), the :class:`rich.table.Table` (cells as plain text, never markup; a column of
        numbers right-aligned, one of words left-aligned) and the note, if any."""
        from rich import box
        from rich.table import Table
        from rich.text import Text

        title = Text(self.title, style="bold")
        if self.caption:
            title.append(" " + self.caption)
        t = Table(box=box.SIMPLE_HEAD)
        for k, h in enumerate(self.header):
            cells = [row[k] for row in self.rows if row[k]]
            numeric = k > 0 and bool(cells) and all(_NUMERIC.match(c) for c in cells)
            # the first column names the row (a method, an agent): never wrapped
            t.add_column(Text(h), justify="right" if numeric else "left", overflow="fold", no_wrap=k == 0)
        for row in self.rows:
            t.add_row(*(Text(c) for c in row))
        return [title, t] + ([Text(self.note)] if self.note else [])


#: a cell that reads as a number (or as a number's absence): right-aligned in a terminal table
_NUMERIC = re.compile(r"^([-+−]?[0-9.]|–$|n/a|never$)")


def measures_tables(t: dict, scenario: str) -> list[TextTable]:
    """The measures table (one :class:`TextTable`); with one seed a CI is "n/a (1 seed)", never
    "± 0"."""
    hdr = ["method", "seeds", "failed", "collided"] + [f"{label} [{unit}]" for _, label, unit, _ in MEASURES]
    rows = []
    for m, row in t.items():
        cells = [m, str(row["seeds"]), str(row["failed"]), str(row["collided"])]
        for key, _, _, scale in MEASURES:
            s = row[key]
            mean, ci = scale * s["mean"], scale * s["ci95"]
            if not math.isfinite(mean):
                cells.append("–")
            elif row["seeds"] - row["failed"] == 1:
                cells.append(f"{mean:.3g} (n/a, 1 seed)")
            else:
                cells.append(f"{mean:.3g} ± {ci:.2g}")
        rows.append(cells)
    return [
        TextTable(
            f"Steady state and transient apart, {scenario}",
            "(mean over AUVs; mean ± 95 % CI over seeds)",
            hdr,
            rows,
        )
    ]


def measures_markdown(t: dict, scenario: str) -> str:
    """The measures table in Markdown (:func:`measures_tables`)."""
    return "".join(x.markdown() for x in measures_tables(t, scenario))


def causes_table(t3: dict, scenario: str) -> TextTable:
    """Triggers (actuator updates), controller computations (solves), broadcasts and QP solves per
    episode (all AUVs), and what caused the triggers (share of all triggers, mean over seeds)."""
    names = sorted({c for row in t3.values() for c in row.get("cause_share", {})})
    rows = []
    for m, row in t3.items():
        cells = [m] + [
            f"{row[k]['mean']:.0f}"
            for k in ("triggers_total", "computations_total", "broadcasts_total", "qp_solves_total")
        ]
        share = row["cause_share"]
        cells += [f"{100 * share[c]['mean']:.1f} %" if c in share else "0.0 %" for c in names]
        rows.append(cells)
    return TextTable(
        f"Triggers (actuator updates), computations, broadcasts, QP solves and trigger causes, {scenario}",
        "(per episode, all AUVs)",
        ["method", "triggers", "computations", "broadcasts", "QP solves"] + names,
        rows,
    )


def causes_markdown(t3: dict, scenario: str) -> str:
    """:func:`causes_table` in Markdown."""
    return causes_table(t3, scenario).markdown()


def pm(mc, digits=4) -> str:
    """ "mean ± ci"; "mean (n/a, 1 seed)" without an interval, never "± 0"; "–" without a mean."""
    m, c = mc
    if not math.isfinite(m):
        return "–"
    if not math.isfinite(c):
        return f"{m:.{digits}f} (n/a, 1 seed)"
    return f"{m:.{digits}f} ± {c:.{digits}f}"


def pm_stat(s: dict, digits=4, scale: float = 1.0) -> str:
    """:func:`pm` of a :func:`stat` (times ``scale``)."""
    return pm((scale * s["mean"], scale * s["ci95"]), digits)


def paper_tables(
    t2: dict | None = None, t3: dict | None = None, scenario: str = "", duration: float | None = None
) -> list[TextTable]:
    """A Table 2 and/or a Table 3 analogue; the paper's printed values beside ours when they
    describe runs like these (:func:`shows_paper`: ``duration`` s of a working condition), else a
    note saying why they are not."""
    out = []
    paper = shows_paper(scenario, duration)
    note = _paper_note(scenario, duration)
    if t2 is not None:
        methods = list(t2["mse_max"])
        printed = [m for m in methods if m in PAPER_METHODS] if paper else []
        for key, kind, title in (
            ("mse_max", "max", "MSE (max over AUVs)"),
            ("mse_mean", "mean", "Average MSE (mean over AUVs)"),
        ):
            hdr = ["component"] + [f"{m} (n={t2['seeds'][m]})" for m in methods]
            hdr += [f"{PAPER_METHODS[m]} as printed" for m in printed]
            rows = []
            for c in COMPONENTS[: len(_PAPER_ROWS)]:
                row = [c] + [pm_stat(t2[key][m][c]) for m in methods]
                row += [f"{PAPER_TABLE2[kind][PAPER_METHODS[m]][COMPONENTS.index(c)]:.4f}" for m in printed]
                rows.append(row)
            out.append(
                TextTable(
                    f"{title}, {scenario}",
                    "(ours: mean ± 95 % CI over seeds; z1 in m², z2 in m²/s²)",
                    hdr,
                    rows,
                    note,
                )
            )
    if t3 is not None:
        methods = list(t3)
        printed = [m for m in methods if m in PAPER_METHODS] if paper else []
        hdr = (
            ["AUV"]
            + [f"{m} (n={t3[m]['seeds']})" for m in methods]
            + [f"{PAPER_METHODS[m]} as printed" for m in printed]
        )
        agents = list(next(iter(t3.values()))["triggers"]) if t3 else []
        pt = PAPER_TABLE3.get(scenario, {})
        rows = []
        for i, a in enumerate(agents):
            row = [agent_label(i)]
            for m in methods:
                c, f = t3[m]["triggers"][a], t3[m]["trigger_fraction"][a]
                row.append(f"{pm_stat(c, 0)} ({100 * f['mean']:.1f} %)")
            row += [
                str(pt[PAPER_METHODS[m]][i]) if PAPER_METHODS[m] in pt and i < 5 else "–" for m in printed
            ]
            rows.append(row)
        out.append(
            TextTable(
                f"Triggers per AUV, {scenario}",
                "(count, and share of the episode's steps; mean ± 95 % CI)",
                hdr,
                rows,
                note,
            )
        )
    for x in out[:-1]:  # the note once, below the last table
        x.note = ""
    return out


def to_markdown(
    t2: dict | None = None, t3: dict | None = None, scenario: str = "", duration: float | None = None
) -> str:
    """Markdown for a Table 2 and/or a Table 3 analogue (:func:`paper_tables`)."""
    return "\n".join(x.markdown() for x in paper_tables(t2, t3, scenario, duration))
