"""Figures drawn from stored runs (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from auv_marl.render import AGENT_COLOURS  # noqa: E402

__all__ = ["top_view"]


def _agent_label(i: int) -> str:
    return f"AUV{i + 1} (leader)" if i == 0 else f"AUV{i + 1}"


def top_view(traj, scenario, path, obstacles=None, title: str | None = None):
    """Paths of every AUV in the horizontal plane (east right, north up) with the leader's
    reference and each follower's desired path (leader's actual path + offset), obstacles shaded."""
    fig, ax = plt.subplots(figsize=(6.5, 6.0), dpi=150)
    if obstacles is not None:
        for k in range(len(obstacles)):
            c = obstacles.center[k]
            cyl = obstacles.kind[k] == 1
            ax.add_patch(Circle((c[1], c[0]), obstacles.radius[k], facecolor="0.6" if cyl else "0.8",
                                edgecolor="0.3", hatch="//" if cyl else None, zorder=1))
    ax.plot(traj.ref_pos[:, 1], traj.ref_pos[:, 0], "k--", lw=1.0, label="leader reference", zorder=2)
    offsets = np.vstack([np.zeros((1, 3)), np.asarray(scenario.formation.offsets, dtype=float).reshape(-1, 3)])
    n = traj.eta.shape[1]
    for i in range(n):
        col = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        p = traj.eta[:, i, :3]
        ax.plot(p[:, 1], p[:, 0], color=col, lw=1.4, label=_agent_label(i), zorder=3)
        ax.plot(p[0, 1], p[0, 0], "o", color=col, ms=5, zorder=4)
        if i > 0:
            d = traj.eta[:, 0, :3] + offsets[i]
            ax.plot(d[:, 1], d[:, 0], ":", color=col, lw=0.9, zorder=2)
    ax.set_xlabel("east y [m]")
    ax.set_ylabel("north x [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"{scenario.name}: paths (dotted: desired follower paths)")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
