"""Small synthetic planning scenes shared by the planner's benchmark and tests.

Not worlds (those are :mod:`sim_world`): just enough geometry for one planning step or a short
receding-horizon loop without the simulator: a room whose walls and floor carry map points,
the paper's Fig. 4 floor-and-wall scene, a ray-cast depth image of planes and boxes, and a
neighbour flying a simple rest-to-rest trajectory. Everything in W (ENU, z up), metres.
"""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.collision import DepthView
from agent.geometry import make_transform, rot_z
from agent.planner import Neighbour, PlannerInputs
from agent.primitives import MinJerkTrajectory

DEPTH_SIZE_PX = (64, 48)


def render_depth(planes, boxes, T_W_C: np.ndarray, camera: CameraConfig, max_range_m: float = 10.0) -> DepthView:
    """Ray-cast depth (along z_C) of infinite planes ``(point, normal)`` and boxes ``(lo, hi)``."""
    cam = camera.scaled(*DEPTH_SIZE_PX)
    u = np.arange(cam.width_px) + 0.5
    v = np.arange(cam.height_px) + 0.5
    uu, vv = np.meshgrid(u, v)
    d_C = np.stack([(uu - cam.cx_px) / cam.fx_px, (vv - cam.cy_px) / cam.fy_px, np.ones_like(uu)], axis=-1)
    d_W = d_C @ T_W_C[:3, :3].T  # lambda * d_W reaches depth lambda
    o = T_W_C[:3, 3]
    depth = np.full(uu.shape, max_range_m)
    for point, normal in planes:
        n = np.asarray(normal, float)
        den = d_W @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (np.dot(np.asarray(point, float) - o, n)) / den
        depth = np.where((lam > 0) & np.isfinite(lam), np.minimum(depth, lam), depth)
    for lo, hi in boxes:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (np.asarray(lo, float) - o) / d_W
            t2 = (np.asarray(hi, float) - o) / d_W
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tmax >= np.maximum(tmin, 0.0))
        depth = np.where(hit, np.minimum(depth, np.maximum(tmin, 0.0)), depth)
    return DepthView(depth.astype(np.float32), cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, T_W_C, max_range_m)


def room_map(rng: np.random.Generator, n: int, half_size_m: float = 15.0, height_m: float = 5.0) -> np.ndarray:
    """``n`` points uniform over the four walls and the floor of a square room centred at the origin."""
    L, H = half_size_m, height_m
    area = np.array([2 * L * H] * 4 + [4 * L * L])
    face = rng.choice(5, size=n, p=area / area.sum())
    a, b, c = rng.uniform(-L, L, n), rng.uniform(0.0, H, n), rng.uniform(-L, L, n)
    x = np.select([face == 0, face == 1], [np.full(n, L), np.full(n, -L)], a)
    y = np.select([face <= 1, face == 2, face == 3], [a, np.full(n, L), np.full(n, -L)], c)
    z = np.where(face == 4, 0.0, b)
    return np.stack([x, y, z], axis=1)


def wall_scene(rng: np.random.Generator, n: int = 1500, wall_y_m: float = 4.0):
    """The paper's Fig. 4 setting: a floor (z = 0, no features) and a textured wall at y = wall_y_m."""
    pts = np.stack([rng.uniform(-5.0, 25.0, n), np.full(n, wall_y_m), rng.uniform(0.0, 4.0, n)], axis=1)
    planes = [((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((0.0, wall_y_m, 0.0), (0.0, -1.0, 0.0))]
    return pts, planes


def hover_neighbour(agent: str, start_W, end_W, duration_s: float = 2.0, start_rel_s: float = -0.2) -> Neighbour:
    """A neighbour flying rest-to-rest from ``start_W`` to ``end_W``, started ``-start_rel_s`` ago."""
    traj = MinJerkTrajectory.from_boundary(start_W, [0, 0, 0], [0, 0, 0], [end_W], duration_s,
                                           vf=[[0, 0, 0]], af=[[0, 0, 0]])
    return Neighbour(agent, traj, start_rel_s)


def room_inputs(rng: np.random.Generator, n_features: int, camera: CameraConfig) -> PlannerInputs:
    """A planning step in the middle of a 30 m room: start at 1.5 m height, flying +x at 1 m/s."""
    p0 = np.array([0.0, 0.0, 1.5])
    T_W_B = make_transform(rot_z(0.0), p0)
    depth = render_depth([((0, 0, 0), (0, 0, 1))], [], T_W_B @ camera.T_B_C, camera)
    nb = hover_neighbour("nb", [2.0, 3.0, 1.5], [5.0, 3.0, 1.5])
    return PlannerInputs(p0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, T_W_B, [20.0, 0.0, 1.5],
                         room_map(rng, n_features), depth, (nb,))
