"""Figures of the evaluations (matplotlib, Agg: files only, no display).

Top views follow the paper's Fig. 7 (and :mod:`launch_scripts.topview`): obstacles from above,
landmarks in light grey when nobody saw them, in an agent's colour when only that agent did, in
purple when two agents saw them in the same frame (covisible), and the true trajectories with
their starts (o) and goals (*). Bar charts show means with their 95 % confidence intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from launch_scripts.topview import AGENT_COLOURS, COVISIBLE_COLOUR, _matplotlib, draw_obstacles


def world_scene(world: str):
    """The obstacle geometry of a named world (no landmarks), or None if it cannot be built."""
    try:
        from sim_world.worlds import build_environment, load_world

        return build_environment(load_world(world), landmark_count=0).scene
    except Exception:  # a figure without outlines is still useful
        return None


def topview_panel(ax, trace: dict[str, Any], scene=None, title: str = "", legend: bool = True) -> None:
    """Draw one flight's top view (``trace`` from :func:`launch_scripts.eval_flight.flight_trace`)."""
    if scene is not None:
        draw_obstacles(ax, scene)
    L = np.asarray(trace["landmarks_W"], dtype=float).reshape(-1, 3)
    bits = np.asarray(trace["seen_by"], dtype=np.int64)
    cos = np.asarray(trace["coseen"], dtype=bool)
    agents = list(trace["agents"])
    ax.scatter(L[bits == 0, 0], L[bits == 0, 1], s=1.5, c="0.82", lw=0, zorder=2, label="not seen")
    for i, a in enumerate(agents):
        only = (bits == (1 << i)) & ~cos
        ax.scatter(L[only, 0], L[only, 1], s=2.5, c=AGENT_COLOURS[i % len(AGENT_COLOURS)], lw=0, alpha=0.55,
                   zorder=3, label=f"seen by {a} only")
    ax.scatter(L[cos, 0], L[cos, 1], s=3, c=COVISIBLE_COLOUR, lw=0, zorder=4, label="covisible")
    p = np.asarray(trace["p_W"], dtype=float)
    for i in range(len(agents)):
        c = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        if len(p):
            ax.plot(p[:, i, 0], p[:, i, 1], c=c, lw=1.5, zorder=5)
        ax.plot(*np.asarray(trace["starts"])[i][:2], marker="o", c=c, ms=6, mfc="white", zorder=6)
        ax.plot(*np.asarray(trace["goals"])[i][:2], marker="*", c=c, ms=11, zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title, fontsize=9)
    if legend:
        ax.legend(loc="upper right", fontsize=6, markerscale=3, framealpha=0.8)


def topview_figure(path: str | Path, panels: Sequence[tuple[dict[str, Any], str]], scene=None,
                   suptitle: str = "") -> Path:
    """Top views side by side (one per ``(trace, title)``), written as one PNG."""
    plt = _matplotlib()
    n = len(panels)
    lo = np.min([np.asarray(t["landmarks_W"])[:, :2].min(axis=0) for t, _ in panels], axis=0)
    hi = np.max([np.asarray(t["landmarks_W"])[:, :2].max(axis=0) for t, _ in panels], axis=0)
    aspect = (hi[1] - lo[1] + 1.0) / (hi[0] - lo[0] + 1.0)
    width = 6.0 if n == 1 else 5.2
    fig, axes = plt.subplots(1, n, figsize=(width * n, max(2.8, width * aspect) + 0.8), dpi=110, squeeze=False)
    for k, (ax, (trace, title)) in enumerate(zip(axes[0], panels, strict=True)):
        topview_panel(ax, trace, scene, title, legend=k == 0)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def ci_bars(path: str | Path, groups: Sequence[str], series: dict[str, Sequence[dict[str, float]]], *,
            ylabel: str, title: str = "") -> Path:
    """Grouped bars: ``series[name][g]`` is a :func:`~launch_scripts.eval_common.mean_ci` dict for group g."""
    plt = _matplotlib()
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(groups), 3.4), dpi=110)
    names = list(series)
    width = 0.8 / max(1, len(names))
    x = np.arange(len(groups))
    for k, name in enumerate(names):
        cis = series[name]
        m = np.array([c["mean"] for c in cis], dtype=float)
        err = np.array([[c["mean"] - c["lo"], c["hi"] - c["mean"]] for c in cis], dtype=float).T
        err = np.where(np.isfinite(err), err, 0.0)
        ax.bar(x + (k - (len(names) - 1) / 2) * width, m, width, yerr=err, capsize=3, label=name)
    ax.set_xticks(x, groups)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    plt = _matplotlib()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
