"""Collision checks of candidate trajectories: against the depth image, and against neighbours.

Static (depth image). Points of each candidate, spaced at most ``spacing_m`` apart along the
path (the count comes from the exact peak speed, :func:`agent.feasibility.max_speed`), are
projected into the depth camera *as it was at capture* (``T_W_C`` of the image). A point is
free only if it projects inside the image and lies nearer than the measured depth minus the
vehicle radius and a margin, conservatively over the vehicle's footprint: the minimum depth over the pixel window of
half-width ``(radius + margin) f / z`` around its projection (clipped to the image). Pixels
without a return carry the sensor's maximum range ("at least this far"). Points outside the
image, behind the camera, or with no depth image at all are not free. Points within
``start_free_radius_m`` of the vehicle's current position and in the camera's horizontal view
(their bearing from the vehicle's centre inside the image's horizontal angle) are free by
definition: the camera looks that way but cannot see so near (it is mounted ahead of the
centre, and has a minimum depth). Beside and behind the camera the start ball frees only the
points within ``start_self_radius_m``: there the camera has never looked, and a path that
turns back or sideways (a candidate starting from a hard deceleration dips 0.2 m backwards)
would otherwise enter the unseen space beside the vehicle on no evidence (Table III, room,
agnostic, seed 13 at ``7d92e46``: the central block, 0.41 m to the rear left and never in
view, hit that way). A point the
current image cannot judge (outside it, behind the camera, or with a footprint past its side)
is free if one of the earlier views of :mod:`agent.view_memory` showed it free by the same
rule; a point the current image shows blocked stays blocked.

Window minima use a 2-D sparse table (min over power-of-two blocks, four look-ups per query).
Images wider than ``MAX_TABLE_WIDTH_PX`` are first min-pooled, which is conservative.

Inter-agent. The candidate (time 0 = now) and each neighbour's shared trajectory (starting
``start_rel_s`` from now; before its start it is at its initial state, after its end held at
its final position) are sampled together on ``[0, H]``, ``H`` the later of the two ends (after
both ends both are held, so the distance no longer changes). The sample step keeps the
relative displacement between samples below ``spacing_m``, so the true minimum distance is at
least the sampled minimum less half a step's displacement; that bound must be ``>= d_safe_m``.
Holding the candidate after its own end matches what its receivers assume
(``protocol.messages.TrajectoryPlan``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent import collision_kernel as _kernel
from agent.feasibility import max_speed
from agent.geometry import row_norm
from agent.information import camera_point
from agent.jit import HAVE_NUMBA
from agent.point_grid import PointGrid
from agent.primitives import MinJerkTrajectory
from protocol.errors import InputError
from protocol.messages import DepthImage

MAX_TABLE_WIDTH_PX = 160
CONTAINED_FROM_DEPTH_M = 1.0  # beyond this depth a path point's body footprint must lie inside the image
_SPEED_SLACK = 1e-9  # relative, on the exact peak speed (root-finding accuracy)
# The compiled kernels (agent.collision_kernel) compute exactly what the numpy code below does;
# that code stays as their reference (tests switch this off to compare) and for want of numba.
USE_KERNELS = HAVE_NUMBA


@dataclass(frozen=True, eq=False)
class DepthView:
    """A depth image with its intrinsics and the camera pose ``T_W_C`` at capture (W)."""

    depth_m: np.ndarray  # (h, w), distance along the camera z axis (m)
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    T_W_C: np.ndarray  # (4, 4)
    max_range_m: float = np.inf

    def __post_init__(self) -> None:
        d = np.asarray(self.depth_m, dtype=float)
        if d.ndim != 2 or d.size == 0:
            raise InputError("depth_m", f"expected a non-empty (h, w) image, got shape {d.shape}")
        d = np.where(np.isfinite(d), d, 0.0)  # unknown pixels count as obstacles at the camera
        object.__setattr__(self, "depth_m", d)
        object.__setattr__(self, "T_W_C", np.asarray(self.T_W_C, dtype=float))

    @functools.cached_property
    def _lookup(self):
        """``(min table, fx, fy, cx, cy, shape)`` of the pooled image, built once per view."""
        img, fx, fy, cx, cy = _pooled(self)
        return _MinTable(img), fx, fy, cx, cy, img.shape

    def surface_points_C(self) -> np.ndarray:
        """The observed surface points ``(k, 3)`` in the camera frame C: every pixel with a return
        short of the maximum range, back-projected through its centre."""
        return surface_points_C(self.depth_m, self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.max_range_m)

    @functools.cached_property
    def _surface(self):
        """:meth:`surface_points_C` for clearance queries (:class:`agent.point_grid.PointGrid`),
        built once per view; None when nothing is seen."""
        pts = self.surface_points_C()
        return PointGrid(pts) if len(pts) else None

    def moved(self, T_W_C: np.ndarray) -> DepthView:
        """The same image taken at ``T_W_C``, sharing the pose-free lookups already built (the
        min table and the surface points live in the image and camera frames)."""
        out = DepthView(self.depth_m, self.fx_px, self.fy_px, self.cx_px, self.cy_px, T_W_C, self.max_range_m)
        for name in ("_lookup", "_surface"):
            if name in self.__dict__:
                out.__dict__[name] = self.__dict__[name]
        return out

    @classmethod
    def from_message(cls, msg: DepthImage, T_W_B: np.ndarray) -> DepthView:
        """From a :class:`DepthImage` and the body pose estimate in W at its ``stamp_ns``."""
        return cls(msg.depth_m.astype(float), msg.fx_px, msg.fy_px, msg.cx_px, msg.cy_px,
                   np.asarray(T_W_B, dtype=float) @ msg.T_B_C, msg.max_range_m)


class _MinTable:
    """2-D sparse table for minima over axis-aligned pixel rectangles.

    ``table[i, j, v, u]`` is the minimum over ``[u, u + 2^j) x [v, v + 2^i)``; only entries whose
    block fits in the image are ever read, so the rest is left unset. Stored in float32, the
    precision depth images come in (a float64 image is rounded, by at most ~1e-7 relative).
    """

    def __init__(self, img: np.ndarray):
        h, w = img.shape
        self.ky, self.kx = int(np.floor(np.log2(h))) + 1, int(np.floor(np.log2(w))) + 1
        table = np.empty((self.ky, self.kx, h, w), dtype=np.float32)
        table[0, 0] = img
        for j in range(1, self.kx):
            s = 1 << (j - 1)
            table[0, j, :, : w - s] = np.minimum(table[0, j - 1, :, : w - s], table[0, j - 1, :, s:])
        for i in range(1, self.ky):
            s = 1 << (i - 1)
            table[i, :, : h - s, :] = np.minimum(table[i - 1, :, : h - s, :], table[i - 1, :, s:, :])
        self.table = table

    def query(self, u0, u1, v0, v1) -> np.ndarray:
        """Minimum over the inclusive integer rectangles ``[u0, u1] x [v0, v1]`` (arrays)."""
        kx = np.floor(np.log2(u1 - u0 + 1)).astype(int)
        ky = np.floor(np.log2(v1 - v0 + 1)).astype(int)
        ue, ve = u1 - (1 << kx) + 1, v1 - (1 << ky) + 1
        t = self.table
        return np.minimum(np.minimum(t[ky, kx, v0, u0], t[ky, kx, v0, ue]),
                          np.minimum(t[ky, kx, ve, u0], t[ky, kx, ve, ue]))


def surface_points_C(depth_m: np.ndarray, fx_px: float, fy_px: float, cx_px: float, cy_px: float,
                     max_range_m: float = np.inf) -> np.ndarray:
    """Back-project the pixels of a depth image with a return (``0 < d < max_range_m``), ``(k, 3)`` in C."""
    d = np.asarray(depth_m, dtype=float)
    h, w = d.shape
    v, u = np.mgrid[0:h, 0:w]
    hit = np.isfinite(d) & (d > 0.0) & (d < max_range_m)
    z = d[hit]
    return np.stack([(u[hit] + 0.5 - cx_px) / fx_px * z, (v[hit] + 0.5 - cy_px) / fy_px * z, z], axis=1)


def _pooled(depth: DepthView):
    """Depth and intrinsics after conservative min-pooling to at most ``MAX_TABLE_WIDTH_PX`` wide."""
    d = depth.depth_m
    f = int(np.ceil(d.shape[1] / MAX_TABLE_WIDTH_PX))
    if f <= 1:
        return d, depth.fx_px, depth.fy_px, depth.cx_px, depth.cy_px
    h, w = (d.shape[0] // f) * f, (d.shape[1] // f) * f
    pooled = d[:h, :w].reshape(h // f, f, w // f, f).min(axis=(1, 3))
    return pooled, depth.fx_px / f, depth.fy_px / f, depth.cx_px / f, depth.cy_px / f


def peak_speed(traj: MinJerkTrajectory) -> np.ndarray:
    """An upper bound on each trajectory's speed over [0, T] (m/s), ``(n,)``: the exact maximum plus 1 mm/s."""
    return max_speed(traj) * (1.0 + _SPEED_SLACK) + 1e-3


def _speed_bound(traj: MinJerkTrajectory, speed_bound) -> np.ndarray:
    if speed_bound is None:
        return peak_speed(traj)
    bound = np.asarray(speed_bound, dtype=float).reshape(-1)
    if bound.shape != (traj.n,):
        raise InputError("speed_bound", f"expected ({traj.n},) speeds, got {bound.shape}")
    return bound


def path_samples(traj: MinJerkTrajectory, spacing_m: float, speed_bound=None) -> tuple[np.ndarray, np.ndarray]:
    """Points along each trajectory at most ``spacing_m`` apart: ``(positions (M, 3), owner (M,))``.

    Each trajectory gets its own count (from its peak speed, or from ``speed_bound (n,)``, an
    upper bound on it, when the caller already has one), so the samples form one ragged list;
    ``owner`` names the trajectory of each point.
    """
    if USE_KERNELS:
        return _kernel.path_samples(traj, _speed_bound(traj, speed_bound), spacing_m)
    counts = np.maximum(np.ceil(_speed_bound(traj, speed_bound) * traj.duration_s / spacing_m).astype(np.int64) + 1,
                        2)
    owner = np.repeat(np.arange(traj.n), counts)
    first = np.cumsum(counts) - counts
    frac = (np.arange(owner.size) - first[owner]) / (counts[owner] - 1)
    t = frac * traj.duration_s[owner]
    return _clamped_positions(traj, owner, t), owner


def static_free(traj: MinJerkTrajectory, depth: DepthView | None, p_start_W, *, vehicle_radius_m: float,
                depth_margin_m: float, start_free_radius_m: float, spacing_m: float, speed_bound=None,
                remembered=None, past: Sequence[DepthView] = (), start_self_radius_m: float = 0.0) -> np.ndarray:
    """True where every sampled point of a trajectory is known free in the depth image, ``(n,)``.

    ``start_free_radius_m`` and ``start_self_radius_m``: the start ball in view and all round
    (module docstring).

    ``speed_bound``: optional ``(n,)`` upper bounds on the trajectories' speeds (see :func:`path_samples`).
    ``remembered``: optional :class:`agent.point_grid.PointGrid` (or ``scipy.spatial.cKDTree``) of
    surface points in W seen in recent depth images (:mod:`agent.obstacle_memory`): every point
    also keeps the clearance to them, which covers obstacles that have just left the view (a
    corner the vehicle turns around). ``past``: optional earlier depth views (newest first, in W,
    :mod:`agent.view_memory`), consulted only for points that ``depth`` cannot judge.
    """
    if depth is None:
        return np.zeros(traj.n, dtype=bool)
    pts, owner = path_samples(traj, spacing_m, speed_bound)
    near_start = start_ball(depth, pts, p_start_W, start_free_radius_m, start_self_radius_m)
    clearance = vehicle_radius_m + depth_margin_m
    free, blocked, p_C = _view_verdict(depth, pts, vehicle_radius_m, clearance)
    free |= near_start
    # The current image has the last word on what it shows; a point it cannot judge (outside
    # it, or a footprint reaching past its side) is free if a remembered view showed it free
    # (see agent.view_memory), keeping the clearance to that view's surfaces too.
    ask = ~free & ~blocked
    for view in past:
        if not ask.any():
            break
        idx = np.flatnonzero(ask)
        ok, _, q_C = _view_verdict(view, pts[idx], vehicle_radius_m, clearance)
        surface = view._surface
        if surface is not None and surface.n and ok.any():
            ok[ok] = ~surface.any_within(q_C[ok], clearance)
        free[idx[ok]] = True
        ask[idx[ok]] = False
    # Depth along the camera axis understates the distance to a surface seen at a grazing angle
    # (a wall beside the path), and the start ball must not reach into a wall the vehicle is
    # creeping towards: every point also keeps the Euclidean clearance to every observed point.
    for tree, pts_frame in ((depth._surface, p_C), (remembered, pts)):
        if tree is not None and tree.n and free.any():
            if isinstance(tree, PointGrid):
                free[np.flatnonzero(free)] = ~tree.any_within(pts_frame[free], clearance)
            else:  # a k-d tree (cKDTree)
                gap, _ = tree.query(pts_frame[free], k=1, distance_upper_bound=clearance)
                free[np.flatnonzero(free)] = ~np.isfinite(gap) | (gap >= clearance)
    return np.bincount(owner, weights=~free, minlength=traj.n) == 0


def start_ball(view: DepthView, pts_W: np.ndarray, p_start_W, radius_m: float, self_radius_m: float) -> np.ndarray:
    """Which points ``(M, 3)`` in W the start ball frees, ``(M,)`` bool: within ``self_radius_m``
    of ``p_start_W``, or within ``radius_m`` and in the horizontal view of ``view``'s camera as
    seen from ``p_start_W`` (the image's columns, at any height: above and below, the floor and
    ceiling half-spaces and the depth check bound the path, as for the body's footprint)."""
    d = pts_W - np.asarray(p_start_W, dtype=float)
    dist = row_norm(d, axis=-1)
    _, fx, _, cx, _, (_, w) = view._lookup
    d_C = d @ view.T_W_C[:3, :3]  # directions in C (x right, z forward)
    x, z = d_C[..., 0], d_C[..., 2]
    level = np.hypot(x, z) <= 1e-9  # straight up or down: no bearing
    in_view = level | ((z > 0.0) & (x >= -cx / fx * z) & (x <= (w - cx) / fx * z))
    return (dist <= self_radius_m) | ((dist <= radius_m) & in_view)


def _view_verdict(view: DepthView, pts_W: np.ndarray, vehicle_radius_m: float,
                  clearance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What one depth view says of points ``(M, 3)`` in W: ``(free, blocked, p_C)``.

    ``free``: the point projects into the image, the body's footprint is in view (see below),
    and it lies nearer than the least depth over the footprint less ``clearance``. ``blocked``:
    it projects into the image and is not nearer than that (a surface in view is in the way).
    Neither: the view cannot tell (behind the camera, outside the image, or a footprint that
    reaches past the image's side). ``p_C``: the points in the view's camera frame.
    """
    table, fx, fy, cx, cy, (h, w) = view._lookup
    if USE_KERNELS:
        return _kernel.view_verdict_of(view.T_W_C, table.table, fx, fy, cx, cy, h, w, pts_W, vehicle_radius_m,
                                       clearance, CONTAINED_FROM_DEPTH_M)
    p_C = camera_point(pts_W, view.T_W_C)
    z = p_C[..., 2]
    pos = z > 1e-6
    zs = np.where(pos, z, 1.0)
    u = fx * p_C[..., 0] / zs + cx
    v = fy * p_C[..., 1] / zs + cy
    inside = pos & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ru = np.where(inside, np.ceil(clearance * fx / zs), 0)
    rv = np.where(inside, np.ceil(clearance * fy / zs), 0)
    ui = np.clip(np.where(inside, u, 0).astype(int), 0, w - 1)
    vi = np.clip(np.where(inside, v, 0).astype(int), 0, h - 1)
    # The vehicle's body must be in view horizontally: beside the image nothing is known, and an
    # obstacle just outside it is what a path along the image border would hit (seen in the
    # room world, cutting the block's corner). Nearer than CONTAINED_FROM_DEPTH_M the body's
    # footprint spans much of the image, so there only the part in view is checked (that space
    # was mostly in view on the way in); above and below, the floor and ceiling half-spaces
    # bound the path instead.
    rb = np.where(inside, np.ceil(vehicle_radius_m * fx / zs), 0)  # the body itself, without the margin
    contained = inside & (((ui - rb >= 0) & (ui + rb <= w - 1)) | (z < CONTAINED_FROM_DEPTH_M))
    u0 = np.clip(ui - ru, 0, w - 1).astype(int)
    u1 = np.clip(ui + ru, 0, w - 1).astype(int)
    v0 = np.clip(vi - rv, 0, h - 1).astype(int)
    v1 = np.clip(vi + rv, 0, h - 1).astype(int)
    nearer = z < table.query(u0, u1, v0, v1) - clearance
    return contained & nearer, inside & ~nearer, p_C


def _clamped_positions(traj: MinJerkTrajectory, owner: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions ``(M, 3)`` of trajectory ``owner[i]`` at time ``t[i]``, clamped to its [0, T]."""
    tc = np.clip(t, 0.0, traj.duration_s[owner])
    C = traj.power_coefficients(0)[owner]  # (M, 6, 3)
    p = C[:, 5]
    for k in range(4, -1, -1):  # Horner in the power basis
        p = p * tc[:, None] + C[:, k]
    return p


def neighbour_separation(traj: MinJerkTrajectory, nb_traj: MinJerkTrajectory, start_rel_s,
                         spacing_m: float, speed_bound=None, nb_speed_bound: float | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sampled separation of each candidate from one neighbour: ``(bound, min_sampled, start,
    end)``, each ``(n,)`` in metres.

    ``bound``: a lower bound on the true minimum distance over the window (module docstring).
    Between two samples the relative position moves by at most ``step``, so the distance there
    is at least ``(d_i + d_{i+1} - step) / 2``; the bound is the least of these over the
    intervals (never below the least sample less half a step). ``min_sampled``: the least
    sampled distance; ``start``: the distance now (the first sample, exact); ``end``: the distance
    at the end of the window (the last sample, exact: both held at their end points by then).
    ``nb_traj`` holds one trajectory that starts ``start_rel_s`` from the candidates' start
    (negative: it started earlier; an ``(n,)`` array gives each candidate its own, for
    candidates that start at different times, such as the stops after a batch); after its end
    it is held there. Each candidate gets its own sample count, so its figures do not depend on
    the rest of the batch. ``speed_bound (n,)`` and ``nb_speed_bound``: optional upper bounds
    on the speeds.
    """
    if nb_traj.n != 1:
        raise InputError("neighbour.trajectory", "expected a single trajectory")
    start = np.broadcast_to(np.asarray(start_rel_s, dtype=float), (traj.n,))
    nb_speed = float(peak_speed(nb_traj)[0]) if nb_speed_bound is None else float(nb_speed_bound)
    if USE_KERNELS and traj.n:
        return _kernel.separation_of(traj, _speed_bound(traj, speed_bound), nb_traj, start, nb_speed, spacing_m)
    nb_end = start + float(nb_traj.duration_s[0])
    horizon = np.maximum(traj.duration_s, nb_end)  # (n,)
    v_rel = _speed_bound(traj, speed_bound) + nb_speed
    counts = np.maximum(np.ceil(v_rel * horizon / spacing_m).astype(np.int64) + 1, 2)
    owner = np.repeat(np.arange(traj.n), counts)
    first = np.cumsum(counts) - counts
    t = (np.arange(owner.size) - first[owner]) / (counts[owner] - 1) * horizon[owner]  # time from now
    p = _clamped_positions(traj, owner, t)
    q = _clamped_positions(nb_traj, np.zeros_like(owner), t - start[owner])
    d = row_norm(p - q, axis=1)
    step = v_rel * horizon / (counts - 1)
    pair = 0.5 * (d[:-1] + d[1:] - step[owner[:-1]])
    pair[owner[:-1] != owner[1:]] = np.inf  # no interval between two candidates' samples
    # Every candidate has at least two samples, so each segment of ``pair`` holds an interval.
    bound = np.minimum.reduceat(pair, first) if pair.size else np.full(traj.n, np.inf)
    return bound, np.minimum.reduceat(d, first), d[first], d[first + counts - 1]


def neighbour_distance_bound(traj: MinJerkTrajectory, nb_traj: MinJerkTrajectory, start_rel_s,
                             spacing_m: float, speed_bound=None, nb_speed_bound: float | None = None) -> np.ndarray:
    """A lower bound on each candidate's minimum distance to one neighbour (m), ``(n,)``
    (see :func:`neighbour_separation`)."""
    return neighbour_separation(traj, nb_traj, start_rel_s, spacing_m, speed_bound, nb_speed_bound)[0]


def inter_agent_clear(traj: MinJerkTrajectory, neighbours, d_safe_m: float, spacing_m: float,
                      speed_bound=None, *, t0_s=None) -> np.ndarray:
    """True where a trajectory keeps ``>= d_safe_m`` from every neighbour, ``(n,)``.

    ``neighbours``: a sequence of ``(trajectory, start_rel_s)``, ``(trajectory, start_rel_s,
    speed_bound)`` or ``(trajectory, start_rel_s, speed_bound, d_required_m)`` tuples
    (``d_required_m`` replaces ``d_safe_m`` for that neighbour, e.g. widened by estimation
    uncertainty). ``start_rel_s`` is from now; ``t0_s (n,)``: the batch's trajectories start
    this long after now (the stops after a batch of candidates), default 0. Most candidates are
    far from a neighbour: a coarse bound (step up to 1 m) proves them clear; the rest get the
    fine bound. Either is a lower bound on the true distance, so a pass is sound.

    Escape. Two vehicles that are already closer than ``d_safe_m`` plus half a sample step
    (brought there by estimation error or a neighbour's late change of plan) could never pass
    the bound, not even by moving apart, and would hold face to face for ever. Such a candidate
    also passes when it moves out: no sample nearer than the distance now (so the bound is no
    more than half a step below it, the most the path can dip between two samples), and the
    required distance reached by the end of the window. Approaching is never allowed, so the
    rule cannot bring two vehicles closer; nor can a vehicle stay inside the required distance
    by flying round or alongside the neighbour (a first version, "never nearer", let it: a
    hallway flight circled a landing neighbour 0.5 m away, 0.1 m inside d_safe, on its way to
    a goal beside it, and dipped to 0.44 m true with its tracking error).
    """
    ok = np.ones(traj.n, dtype=bool)
    speeds = _speed_bound(traj, speed_bound)
    coarse = max(spacing_m, 1.0)
    parsed = _parse_neighbours(traj, neighbours, d_safe_m, t0_s)
    if USE_KERNELS and parsed and traj.n:
        if any(nb_traj.n != 1 for nb_traj, *_ in parsed):
            raise InputError("neighbour.trajectory", "expected a single trajectory")
        return _kernel.inter_agent_of(traj, speeds, parsed, coarse, spacing_m)
    for nb_traj, start, nb_speed, d_req in parsed:
        todo = np.flatnonzero(neighbour_distance_bound(traj, nb_traj, start, coarse, speeds, nb_speed) < d_req)
        todo = todo[ok[todo]]
        if todo.size:
            bound, nearest, now, end = neighbour_separation(traj.take(todo), nb_traj, start[todo], spacing_m,
                                                            speeds[todo], nb_speed)
            moving_out = (nearest >= now) & (end >= d_req)  # the bound is then at least ``now`` less half a step
            ok[todo] = (bound >= d_req) | moving_out
    return ok


def _parse_neighbours(traj: MinJerkTrajectory, neighbours, d_safe_m: float, t0_s):
    """``(trajectory, start_rel_s (n,), peak speed, required distance)`` per neighbour tuple of
    :func:`inter_agent_clear`, the start taken from each candidate's own start ``t0_s``."""
    t0 = np.zeros(traj.n) if t0_s is None else np.broadcast_to(np.asarray(t0_s, dtype=float), (traj.n,))
    return [(nb[0], nb[1] - t0, nb[2] if len(nb) > 2 and nb[2] is not None else float(peak_speed(nb[0])[0]),
             float(nb[3]) if len(nb) > 3 else d_safe_m) for nb in neighbours]


def separation_shortfall(traj: MinJerkTrajectory, neighbours, d_safe_m: float, spacing_m: float,
                         speed_bound=None, *, t0_s=None) -> np.ndarray:
    """By how much each trajectory keeps clear of its nearest-coming neighbour, ``(n,)`` metres:
    the least, over the neighbours, of the lower bound on the distance over the window
    (:func:`neighbour_separation`) less the required distance. Negative: it comes that much too
    close (by the bound); ``+inf`` with no neighbours. ``neighbours``, ``t0_s`` and
    ``speed_bound`` as for :func:`inter_agent_clear`, whose pass without the escape rule is
    ``shortfall >= 0``. The bound never exceeds the distance now, so among trajectories that all
    fall short the largest value is the one that closes in least.
    """
    out = np.full(traj.n, np.inf)
    if not traj.n:
        return out
    speeds = _speed_bound(traj, speed_bound)
    for nb_traj, start, nb_speed, d_req in _parse_neighbours(traj, neighbours, d_safe_m, t0_s):
        bound = neighbour_separation(traj, nb_traj, start, spacing_m, speeds, nb_speed)[0]
        out = np.minimum(out, bound - d_req)
    return out
