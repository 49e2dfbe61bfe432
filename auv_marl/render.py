"""Top view of the formation (east to the right, north up), drawn with matplotlib's Agg canvas:
obstacles, the leader's reference path, trails, formation links and slots, and a depth cue (marker
fill colour = depth z, m, down positive, on a fixed colour scale with a labelled colour bar). Each
AUV's colour is keyed in a legend by its agent name and the paper's number (:func:`agent_label`:
``auv_0 (AUV1, leader)``, ``auv_1 (AUV2)``, ...), as in every experiment figure."""

from __future__ import annotations

from collections import deque

import numpy as np

from .layout import agent_names

__all__ = ["TopViewRenderer", "AGENT_COLOURS", "DEPTH_LABEL", "agent_name", "agent_label", "draw_obstacles"]

#: One colour per AUV, shared with the experiment figures.
AGENT_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
#: What the frame's colour scale encodes, and its unit.
DEPTH_LABEL = "marker fill: depth z [m] (down positive)"


def agent_name(i: int) -> str:
    """The env's name of AUV ``i`` (``FormationEnv.possible_agents``): ``auv_0`` is the leader."""
    return agent_names(i + 1)[i]


def draw_obstacles(ax, obstacles) -> None:
    """The obstacles' top view on matplotlib axes ``ax`` (east right, north up), as every frame
    and figure draws them: a cylinder dark grey and hatched, a sphere light grey, each its
    horizontal cross-section at its centre; nothing for None."""
    from matplotlib.patches import Circle

    if obstacles is None:
        return
    for k in range(len(obstacles)):
        c = obstacles.center[k]
        cyl = obstacles.kind[k] == 1
        ax.add_patch(
            Circle(
                (c[1], c[0]),
                obstacles.radius[k],
                facecolor="0.55" if cyl else "0.75",
                edgecolor="0.3",
                hatch="//" if cyl else None,
                zorder=1,
            )
        )


def agent_label(i: int, role: bool = True) -> str:
    """The name of AUV ``i`` in every legend, axis and table: the env's agent name, then the
    paper's number (the paper counts from 1): ``auv_0 (AUV1, leader)``, ``auv_1 (AUV2)``, ...
    (without ``role``, ``auv_0 (AUV1)``)."""
    return f"{agent_name(i)} (AUV{i + 1}{', leader' if i == 0 and role else ''})"


class TopViewRenderer:
    def __init__(self, env, size=(640, 640), dpi=100, trail=750):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D

        self.fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        # the map, and to its right the colour bar (with its label) above the AUVs' key, all
        # inside the frame
        self.ax = self.fig.add_axes((0.09, 0.1, 0.7, 0.76))
        self.cax = self.fig.add_axes((0.83, 0.46, 0.03, 0.4))
        n = len(env.possible_agents)
        handles = [Line2D([], [], color=AGENT_COLOURS[i % len(AGENT_COLOURS)], lw=2) for i in range(n)]
        handles.append(Line2D([], [], color="k", ls="--", lw=0.8))
        self.fig.legend(
            handles,
            [agent_label(i) for i in range(n)] + ["leader reference"],
            loc="lower right",
            bbox_to_anchor=(0.995, 0.1),
            fontsize=6,
            frameon=False,
        )
        self.trails = deque(maxlen=trail)
        sc = env.scenario
        t = np.linspace(0.0, sc.duration, 400)
        self.ref_path = np.asarray(sc.reference.evaluate(t)[0])
        starts = np.asarray(sc.initial.positions, dtype=float)
        pts = np.vstack([self.ref_path, starts, self.ref_path[-1] + env.formation_offsets(0.0)])
        lo, hi = pts.min(0) - 3.0, pts.max(0) + 3.0
        span = max(hi[0] - lo[0], hi[1] - lo[1])
        mid = 0.5 * (lo + hi)
        self.xlim = (mid[1] - span / 2, mid[1] + span / 2)  # east
        self.ylim = (mid[0] - span / 2, mid[0] + span / 2)  # north
        self.depth_range = (float(pts[:, 2].min() - 1.0), float(pts[:, 2].max() + 1.0))
        self._window = None

    def reset(self):
        self.trails.clear()

    def record(self, env):
        self.trails.append(env.true_states[:, :3].copy())

    def draw(self, env) -> np.ndarray:
        ax = self.ax
        ax.clear()
        ax.set_xlim(*self.xlim)
        ax.set_ylim(*self.ylim)
        ax.set_aspect("equal")
        ax.set_xlabel("east y [m]")
        ax.set_ylabel("north x [m]")
        ax.set_title(f"{env.scenario.name}  t = {env.time:5.2f} s")
        draw_obstacles(ax, env.obstacles)
        ax.plot(self.ref_path[:, 1], self.ref_path[:, 0], "k--", lw=0.8, label="leader reference", zorder=2)
        x = env.true_states
        if self.trails:
            tr = np.asarray(self.trails)
            for i in range(x.shape[0]):
                ax.plot(
                    tr[:, i, 1], tr[:, i, 0], color=AGENT_COLOURS[i % len(AGENT_COLOURS)], lw=1.0, zorder=3
                )
        slots = x[0, :3] + env.formation_offsets(x[0, 5])
        for i in range(1, x.shape[0]):
            ax.plot([x[0, 1], x[i, 1]], [x[0, 0], x[i, 0]], color="0.6", lw=0.6, zorder=2)
            ax.plot(
                slots[i, 1],
                slots[i, 0],
                "o",
                mfc="none",
                mec=AGENT_COLOURS[i % len(AGENT_COLOURS)],
                ms=7,
                zorder=3,
            )
        sc = ax.scatter(
            x[:, 1],
            x[:, 0],
            c=x[:, 2],
            cmap="viridis_r",
            vmin=self.depth_range[0],
            vmax=self.depth_range[1],
            s=60,
            edgecolors=[AGENT_COLOURS[i % len(AGENT_COLOURS)] for i in range(x.shape[0])],
            linewidths=2.0,
            zorder=4,
        )
        for i in range(x.shape[0]):  # heading ticks
            psi = x[i, 5]
            ax.plot(
                [x[i, 1], x[i, 1] + 0.8 * np.sin(psi)],
                [x[i, 0], x[i, 0] + 0.8 * np.cos(psi)],
                "k-",
                lw=1,
                zorder=5,
            )
        if not hasattr(self, "_cbar"):
            self._cbar = self.fig.colorbar(sc, cax=self.cax)
            self._cbar.set_label(DEPTH_LABEL, fontsize=7)
            self.cax.tick_params(labelsize=7)
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def show(self, frame):
        """Show a frame in a window when matplotlib has an interactive backend; headless: no-op."""
        import matplotlib

        if matplotlib.get_backend().lower() in ("agg", "pdf", "svg", "ps", "cairo", "template"):
            return
        import matplotlib.pyplot as plt

        if self._window is None:
            self._window = plt.figure("auv-marl")
            self._image = self._window.add_axes((0, 0, 1, 1)).imshow(frame)
            self._window.axes[0].set_axis_off()
        else:
            self._image.set_data(frame)
        plt.pause(0.001)

    def close(self):
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window)
            self._window = None
