"""The paper's figures, drawn from stored runs (matplotlib, Agg).

Every function takes :class:`~auv_marl.experiments.runner.Trajectory` objects (and the scenario), returns
the matplotlib ``Figure`` (so tests can read back what was plotted) and saves it when ``path`` is
given. Colours: one per AUV (:data:`auv_marl.render.AGENT_COLOURS`), one per method (:data:`METHOD_COLOURS`).
Every AUV is named as the env names it, with the paper's number beside it
(:func:`auv_marl.render.agent_label`: ``auv_0 (AUV1, leader)``, ``auv_1 (AUV2)``, ...), in every
legend, axis label and tick. No figure here has a continuous colour scale (the colours are
categorical and keyed in legends); the env's own frame has one, labelled
(:data:`auv_marl.render.DEPTH_LABEL`).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from auv_marl.policies.registry import SPECS  # noqa: E402
from auv_marl.render import AGENT_COLOURS, agent_label, draw_obstacles  # noqa: E402

__all__ = [
    "top_view",
    "fig_paths",
    "fig_states",
    "fig_disturbance",
    "fig_triggers",
    "fig_inter_event",
    "fig_learning",
    "METHOD_COLOURS",
    "DPI",
]

DPI = 200
METHOD_COLOURS = {name: spec.colour for name, spec in SPECS.items()}


def _colour(i):
    return AGENT_COLOURS[i % len(AGENT_COLOURS)]


def _offset_ned(o, psi, rotate: bool):
    """A formation offset in NED over time: fixed, or rotated with the leader's heading psi (T,)."""
    if not rotate:
        return o
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([c * o[0] - s * o[1], s * o[0] + c * o[1], np.full_like(psi, o[2])], -1)


def _save(fig, path):
    if path is not None:
        fig.savefig(Path(path), dpi=DPI)
    return fig


def top_view(traj, scenario, path=None, obstacles=None, title: str | None = None, ax=None):
    """Paths of every AUV in the horizontal plane (east right, north up): solid the actual paths
    (AUVkA in the paper), dashed the leader's reference, dotted each follower's desired path
    (leader's actual path + offset; AUVkB)."""
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.5, 6.0))
    else:
        fig = ax.figure
    draw_obstacles(ax, obstacles)
    ax.plot(traj.ref_pos[:, 1], traj.ref_pos[:, 0], "k--", lw=1.0, label="leader reference", zorder=2)
    offsets = np.vstack(
        [np.zeros((1, 3)), np.asarray(scenario.formation.offsets, dtype=float).reshape(-1, 3)]
    )
    for i in range(traj.eta.shape[1]):
        p = traj.eta[:, i, :3]
        ax.plot(p[:, 1], p[:, 0], color=_colour(i), lw=1.4, label=agent_label(i), zorder=3)
        ax.plot(p[0, 1], p[0, 0], "o", color=_colour(i), ms=5, zorder=4)
        if i > 0:
            d = traj.eta[:, 0, :3] + _offset_ned(
                offsets[i], traj.eta[:, 0, 5], scenario.formation.rotate_with_leader
            )
            ax.plot(d[:, 1], d[:, 0], ":", color=_colour(i), lw=0.9, zorder=2)
    ax.set_xlabel("east y [m]")
    ax.set_ylabel("north x [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"{scenario.name}: paths (dotted: desired follower paths)", fontsize=9)
    ax.legend(fontsize=6, loc="best")
    ax.grid(alpha=0.3)
    if own:
        fig.tight_layout()
        _save(fig, path)
    return fig


def fig_paths(trajs: dict, scenario, obstacles, path=None, title=""):
    """Fig. 5 / Fig. 12: one top view per method."""
    n = len(trajs)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows), squeeze=False)
    for ax, (m, tr) in zip(axes.flat, trajs.items()):
        top_view(tr, scenario, obstacles=obstacles, title=m, ax=ax)
    for ax in list(axes.flat)[n:]:
        ax.set_axis_off()
    fig.suptitle(title or f"{scenario.name}: paths among obstacles", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_states(traj, kind: str, path=None, title=""):
    """Fig. 6 (kind="position"), 7 ("position_error"), 8 ("velocity"), 9 ("velocity_error"):
    one panel per component, one line per AUV."""
    t = traj.t
    if kind == "position":
        data, names, unit = traj.eta[:, :, :3], ("x", "y", "z"), "m"
    elif kind == "position_error":
        data, names, unit = traj.z1, ("$z_{1x}$", "$z_{1y}$", "$z_{1z}$"), "m"
    elif kind == "velocity":
        data, names, unit = traj.nu[:, :, :3], ("u", "v", "w"), "m/s"
    elif kind == "velocity_error":
        data, names, unit = traj.z2, ("$z_{2u}$", "$z_{2v}$", "$z_{2w}$"), "m/s"
    else:
        raise ValueError(f"kind: one of position, position_error, velocity, velocity_error; got {kind!r}")
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 6.5), sharex=True)
    for c, ax in enumerate(axes):
        for i in range(data.shape[1]):
            ax.plot(t, data[:, i, c], color=_colour(i), lw=1.0, label=agent_label(i))
        ax.set_ylabel(f"{names[c]} [{unit}]")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time t [s]")
    axes[0].legend(fontsize=6, ncol=5, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_disturbance(traj, path=None, title=""):
    """Fig. 10: the composite disturbance (the lumped unknown NED acceleration the env reports)
    and the controller's estimate, per AUV (rows) and axis (columns)."""
    t = traj.t[: traj.lumped.shape[0]]
    n = traj.lumped.shape[1]
    fig, axes = plt.subplots(n, 3, figsize=(9.0, 1.5 * n + 1.0), sharex=True, squeeze=False)
    for i in range(n):
        for c in range(3):
            ax = axes[i, c]
            ax.plot(t, traj.lumped[:, i, c], color="0.3", lw=0.8, label="true (lumped)")
            if not np.all(np.isnan(traj.estimate[:, i, c])):
                ax.plot(t, traj.estimate[:, i, c], color=_colour(i), lw=0.9, label="estimate")
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(f"{agent_label(i)}\n[m/s²]", fontsize=6)
            if i == 0:
                ax.set_title(("north", "east", "down")[c], fontsize=8)
    for c in range(3):
        axes[-1, c].set_xlabel("time t [s]")
    axes[0, 0].legend(fontsize=6)
    fig.suptitle(title or "composite disturbance (true lumped term) and its estimate", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_triggers(trajs: dict, path=None, title=""):
    """Fig. 11: event-trigger timing, one panel per method, one row of ticks per AUV."""
    n = len(trajs)
    fig, axes = plt.subplots(n, 1, figsize=(8.0, 1.3 * n + 0.8), sharex=True, squeeze=False)
    for ax, (m, tr) in zip(axes[:, 0], trajs.items()):
        t = tr.t[: tr.trig.shape[0]]
        for i in range(tr.trig.shape[1]):
            ti = t[tr.trig[:, i]]
            ax.vlines(ti, i + 0.6, i + 1.4, color=_colour(i), lw=0.4)
        ax.set_yticks(
            range(1, tr.trig.shape[1] + 1), [agent_label(i) for i in range(tr.trig.shape[1])], fontsize=6
        )
        ax.set_ylabel(m, fontsize=7, color=METHOD_COLOURS.get(m, "k"))
        ax.set_ylim(0.4, tr.trig.shape[1] + 0.6)
    axes[-1, 0].set_xlabel("time t [s]")
    fig.suptitle(title or "event-trigger instants", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_inter_event(trajs: dict, dt: float, path=None, title=""):
    """Inter-event times per method (every AUV's intervals pooled), on a log axis in control
    steps, with the minimum and the share of one-sample intervals (a rule chattering at the
    sampling rate) in each label. Periodic methods show as one bar."""
    fig, ax = plt.subplots(figsize=(7.0, 3.6))
    edges = np.unique(np.round(np.logspace(0, 3.5, 36)).astype(int))
    for m, tr in trajs.items():
        gaps = np.concatenate([np.diff(np.flatnonzero(tr.trig[:, i])) for i in range(tr.trig.shape[1])])
        if gaps.size == 0:
            continue
        one = float(np.mean(gaps == 1))
        label = f"{m}: min {gaps.min() * dt:.2f} s, one-sample {one:.0%}"
        ax.hist(gaps, bins=edges, histtype="step", lw=1.3, color=METHOD_COLOURS.get(m, "k"), label=label)
    ax.set_xscale("log")
    ax.set_xlabel(f"inter-event time [control steps of {dt:g} s]")
    ax.set_ylabel("intervals")
    ax.legend(fontsize=6, loc="upper right")
    ax.set_title(title or "inter-event times", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_front(fronts: dict, dt: float, path=None, title=""):
    """Error against trigger rate: triggers per AUV per second (log) against the steady-state
    ‖z1‖ RMS (left) and the transient ISE of z1 (right), one curve per method through its front's
    points in order, each point the mean over seeds with 95 % CIs on both axes. ``fronts``:
    {method: [per-seed value dicts of each front point]}
    (:func:`~auv_marl.experiments.fronts.point_values`)."""
    from . import tables

    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.2))
    for m, pts in fronts.items():
        xs, ys = [], []
        for seeds in pts:
            x = tables.mean_ci([v["per_s"] for v in seeds])
            y0 = tables.mean_ci([100.0 * v["steady"] for v in seeds if math.isfinite(v["steady"])])
            y1 = tables.mean_ci([v["transient"] for v in seeds if math.isfinite(v["transient"])])
            xs.append(x)
            ys.append((y0, y1))
        order = np.argsort([x[0] for x in xs])
        colour = METHOD_COLOURS.get(m, "k")
        for k, ax in enumerate(axes):
            xm = np.array([xs[i][0] for i in order])
            xc = np.nan_to_num(np.array([xs[i][1] for i in order]))
            ym = np.array([ys[i][k][0] for i in order])
            yc = np.nan_to_num(np.array([ys[i][k][1] for i in order]))
            ax.errorbar(
                xm, ym, xerr=xc, yerr=yc, color=colour, marker="o", ms=3.5, lw=1.2, capsize=2, label=m
            )
    for ax, lab in zip(
        axes, ("steady-state ‖z1‖ RMS, t ≥ 10 s [cm]", "transient ISE of z1, t < 10 s [m² s]")
    ):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"triggers per AUV per second (1/s; every step = {1 / dt:g})")
        ax.set_ylabel(lab)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
    axes[0].legend(fontsize=6, loc="best")
    fig.suptitle(title or "error against trigger rate", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_robustness(grid: dict, conditions: list[str], path=None, title=""):
    """Steady-state ‖z1‖ RMS (left) and trigger rate (right) per channel condition, one line per
    method, mean ± 95 % CI over seeds. ``grid``: {method: [per-seed value dicts per condition]}."""
    from . import tables

    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.0))
    x = np.arange(len(conditions))
    for m, per in grid.items():
        colour = METHOD_COLOURS.get(m, "k")
        for ax, key, scale in ((axes[0], "steady", 100.0), (axes[1], "rate", 100.0)):
            mc = [tables.mean_ci([scale * v[key] for v in seeds if math.isfinite(v[key])]) for seeds in per]
            ax.errorbar(
                x,
                [c[0] for c in mc],
                yerr=np.nan_to_num([c[1] for c in mc]),
                color=colour,
                marker="o",
                ms=3,
                lw=1.0,
                capsize=2,
                label=m,
            )
    for ax, lab in zip(axes, ("steady-state ‖z1‖ RMS [cm]", "trigger rate [% of steps]")):
        ax.set_xticks(x, conditions, rotation=30, fontsize=7, ha="right")
        ax.set_yscale("log")
        ax.set_ylabel(lab)
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
    axes[0].legend(fontsize=6, loc="best")
    fig.suptitle(title or "robustness to the channel", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def fig_learning(records, path=None, title=""):
    """Mean episode return (per agent, SB3's 100-episode window) against agent-steps."""
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for rec in records:
        x, y = rec["curve"]
        if x.size:
            base = rec["name"].split("@")[0]
            ls = "-" if "@" not in rec["name"] else "--"
            ax.plot(x, y, ls, color=METHOD_COLOURS.get(base), label=rec["name"])
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("mean episode return per agent")
    ax.grid(alpha=0.3)
    if records:
        ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    return _save(fig, path)
