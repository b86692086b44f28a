"""Which way to look while hovering: the yaw whose view carries the most information.

A vehicle that stops at its goal keeps facing the way it arrived. At the end of a corridor that
is a blank end wall: the VIO loses its features, fails, drifts and takes the hovering (and then
landing) vehicle with it (seen in the hallway world: most failed flights of the planning
evaluation ended this way). The planner's own perception reward answers the question for a
hover as well as for a trajectory: at the hover point, level, at rest, the view of the known map
from each yaw on a grid gets ``log det (Lambda + eps I)`` (eq. 9-12 without motion blur), and the
vehicle turns to the best one unless its current yaw is within ``margin_nats`` of it (no turn
for nothing; ties keep the current heading). The known map is the planner's (the VIO's recent
features and the neighbours') with the places of :mod:`agent.landmark_memory` added: the
features the own VIO tracked over the last half minute, which include those behind the vehicle
that the recent map has already forgotten (:meth:`agent.core.AgentCore.propose_plan`).

Pure: numpy in, numpy out.
"""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import make_transform, rot_z, wrap_angle
from agent.planner_config import PerceptionConfig
from agent.rewards import CameraViews, perception_scores


def hover_view_scores(p_W, yaws_rad, points_W, camera: CameraConfig, perception: PerceptionConfig):
    """``(r_perc (m,), visible (m,))`` of the level, motionless views from ``p_W`` at ``yaws_rad (m,)``.

    ``p_W``: body position in W (m); ``points_W (N, 3)``: the map in W; ``r_perc`` in nats.
    """
    yaws = np.asarray(yaws_rad, dtype=float).reshape(-1)
    T_W_B = make_transform(rot_z(yaws), np.broadcast_to(np.asarray(p_W, dtype=float), (yaws.size, 3)))
    T_W_C = (T_W_B @ np.asarray(camera.T_B_C, dtype=float))[:, None]  # (m, 1, 4, 4): one pose per "candidate"
    scores = perception_scores(CameraViews.static(T_W_C), points_W, camera, perception)
    return scores.r_perc, scores.visible[:, 0]


def best_hover_yaw(p_W, yaw_now_rad: float, points_W, camera: CameraConfig, perception: PerceptionConfig,
                   n_yaws: int = 24, margin_nats: float = 1.0) -> tuple[float, dict]:
    """The yaw (rad) to hover at ``p_W`` with, and what decided it (for the records).

    The grid holds ``n_yaws`` headings evenly spaced from the current one; the current yaw is
    kept unless another is better by more than ``margin_nats``.
    """
    grid = wrap_angle(yaw_now_rad + np.arange(n_yaws) * (2.0 * np.pi / n_yaws))  # grid[0]: the current yaw
    pts = np.asarray(points_W, dtype=float).reshape(-1, 3)
    if not len(pts):
        return float(grid[0]), {"kept": True, "visible_now": 0, "visible_best": 0}
    r, vis = hover_view_scores(p_W, grid, pts, camera, perception)
    best = int(np.argmax(r))
    kept = not r[best] > r[0] + margin_nats
    choice = 0 if kept else best
    return float(grid[choice]), {"kept": bool(kept), "visible_now": int(vis[0]), "visible_best": int(vis[choice]),
                                 "r_perc_now": float(r[0]), "r_perc_best": float(r[choice])}
