"""Top-view figures in the style of the paper's Fig. 7.

Trajectories of the agents (true positions), their starts and goals, the obstacles seen from
above, and the landmarks coloured by who saw them: light grey never seen, the agent's colour
seen by that agent only, purple seen by two or more agents in the same frame (covisible).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

AGENT_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
COVISIBLE_COLOUR = "purple"


def _matplotlib():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    return plt


def draw_obstacles(ax, scene) -> None:
    """Box footprints (rotated rectangles) and cylinders of a :class:`sim_world.scene.Scene`."""
    from matplotlib.patches import Circle, Polygon

    for box in getattr(scene, "boxes", ()):
        if box.inverted or box.ground:
            continue  # the room itself and floor slabs: walls show through their landmarks
        half = np.asarray(box.half_m)
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half[:2]
        R = np.asarray(box.R_W_O)[:2, :2]
        xy = corners @ R.T + np.asarray(box.center_m)[:2]
        ax.add_patch(Polygon(xy, closed=True, facecolor="0.85", edgecolor="0.4", lw=0.8, zorder=1))
    for cyl in getattr(scene, "cylinders", ()):
        ax.add_patch(Circle(np.asarray(cyl.center_xy_m), cyl.radius_m, facecolor="0.85", edgecolor="0.4", lw=0.8,
                            zorder=1))


def plot_topview(path: str | Path, *, landmarks_W: np.ndarray, seen_by: np.ndarray, coseen: np.ndarray,
                 trajectories: list[np.ndarray], agents: list[str], starts: np.ndarray, goals: np.ndarray,
                 scene=None, title: str = "") -> Path:
    """Write a top-view PNG. ``seen_by (L,)`` bitmask (bit i = agent i), ``coseen (L,)`` bool,
    ``trajectories[i] (T_i, 3)`` true positions."""
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=120)
    if scene is not None:
        draw_obstacles(ax, scene)
    L = np.asarray(landmarks_W, dtype=float).reshape(-1, 3)
    bits = np.asarray(seen_by, dtype=np.int64)
    cos = np.asarray(coseen, dtype=bool)
    never = bits == 0
    ax.scatter(L[never, 0], L[never, 1], s=2, c="0.8", lw=0, zorder=2, label="not seen")
    for i in range(len(agents)):
        only = (bits == (1 << i)) & ~cos
        ax.scatter(L[only, 0], L[only, 1], s=3, c=AGENT_COLOURS[i % len(AGENT_COLOURS)], lw=0, alpha=0.6, zorder=3)
    ax.scatter(L[cos, 0], L[cos, 1], s=4, c=COVISIBLE_COLOUR, lw=0, zorder=4, label="covisible")
    for i, (a, traj) in enumerate(zip(agents, trajectories, strict=True)):
        c = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        traj = np.asarray(traj, dtype=float).reshape(-1, 3)
        if len(traj):
            ax.plot(traj[:, 0], traj[:, 1], c=c, lw=1.6, zorder=5, label=f"{a}")
        ax.plot(*starts[i][:2], marker="o", c=c, ms=7, mfc="white", zorder=6)
        ax.plot(*goals[i][:2], marker="*", c=c, ms=12, zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "top view: o start, * goal, purple = covisible landmarks")
    ax.legend(loc="upper right", fontsize=7, markerscale=2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
