"""Compiled (numba) kernels of the collision checks of :mod:`agent.collision`.

The checks handle tens to a few thousand points per call, so their numpy form spends most of
its time creating small temporaries. These kernels do the same work in loops, with the same
arithmetic in the same order as the numpy code (which stays, in :mod:`agent.collision`, as the
reference and as the path without numba; tests check that both give identical results):

* Horner in the power basis, ``p = (((C5 t + C4) t + C3) ...) t + C0``, on times clamped to
  ``[0, T]`` as ``np.clip`` does; sample times ``(j / (count - 1)) * T`` (numpy's int / int
  true division);
* distances ``sqrt((dx dx + dy dy) + dz dz)``, which is what ``np.linalg.norm(., axis=1)``
  computes for ``(M, 3)`` (summed left to right; a test checks it), and the camera frame
  ``p_C[i] = (R[0, i] d0 + R[1, i] d1) + R[2, i] d2``, as ``np.einsum`` sums it;
* the depth test in float32 where numpy computes in float32: the window minimum of the
  float32 table less the clearance (numpy 2 keeps a Python float operand in the array's
  float32), then compared with the float64 depth of the point;
* minima that propagate NaN, as ``np.minimum`` does.

No fast-math (see :mod:`agent.jit`): nothing may be reassociated or contracted. Compiled on
first use (cached on disk); :func:`warm_up` does that before flight.
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import jit as _jit


@_jit(inline="always")
def _nanmin(a, b):
    """``np.minimum(a, b)``: the lesser, NaN if either is NaN."""
    if a != a or b < a or b != b:
        return b if a == a else a
    return a


@_jit(inline="always")
def _horner(C, i, t, T):
    """Position ``(x, y, z)`` of trajectory ``i`` (coefficients ``C (n, 6, 3)``) at ``t`` clamped to ``[0, T]``."""
    tc = min(max(t, 0.0), T)
    x, y, z = C[i, 5, 0], C[i, 5, 1], C[i, 5, 2]
    for k in range(4, -1, -1):
        x = x * tc + C[i, k, 0]
        y = y * tc + C[i, k, 1]
        z = z * tc + C[i, k, 2]
    return x, y, z


@_jit()
def separation_one(C, i, T_i, speed_i, C_nb, T_nb, start_i, nb_speed, spacing):
    """``(bound, min_sampled, start, end)`` of candidate ``i`` against one neighbour (trajectory 0
    of ``C_nb``, starting ``start_i`` from now), as :func:`agent.collision.neighbour_separation`."""
    nb_end = start_i + T_nb
    horizon = T_i if T_i >= nb_end or T_i != T_i else nb_end  # np.maximum
    v_rel = speed_i + nb_speed
    vh = v_rel * horizon
    count = max(np.int64(np.ceil(vh / spacing)) + 1, 2)
    last = np.float64(count - 1)
    step = vh / last
    bound = np.inf
    nearest = np.inf
    now = 0.0
    prev = 0.0
    for j in range(count):
        t = (np.float64(j) / last) * horizon
        px, py, pz = _horner(C, i, t, T_i)
        qx, qy, qz = _horner(C_nb, 0, t - start_i, T_nb)
        dx, dy, dz = px - qx, py - qy, pz - qz
        d = math.sqrt((dx * dx + dy * dy) + dz * dz)
        if j == 0:
            now = d
        else:
            bound = _nanmin(bound, 0.5 * ((prev + d) - step))
        nearest = _nanmin(nearest, d)
        prev = d
    return bound, nearest, now, prev


@_jit()
def separation(C, T, speed, C_nb, T_nb, start, nb_speed, spacing, bound, nearest, now, end):
    """:func:`separation_one` for every candidate, into ``bound, nearest, now, end (n,)``."""
    for i in range(C.shape[0]):
        bound[i], nearest[i], now[i], end[i] = separation_one(C, i, T[i], speed[i], C_nb, T_nb, start[i], nb_speed,
                                                              spacing)


@_jit()
def inter_agent(C, T, speed, C_nb, T_nb, start, nb_speed, d_req, coarse, spacing, ok):
    """:func:`agent.collision.inter_agent_clear` over neighbours ``k``: ``C_nb (k, 6, 3)``,
    ``T_nb, nb_speed, d_req (k,)``, ``start (k, n)``; clears ``ok (n,)`` where a candidate fails.
    A candidate is checked against each neighbour in turn until one fails it: first the coarse
    bound, then, if that is below ``d_req``, the fine bound or the escape rule (never nearer than
    now, and ``d_req`` apart at the end)."""
    for k in range(C_nb.shape[0]):
        for i in range(C.shape[0]):
            if not ok[i]:
                continue
            b = separation_one(C, i, T[i], speed[i], C_nb[k:k + 1], T_nb[k], start[k, i], nb_speed[k], coarse)[0]
            if b < d_req[k]:
                b, nearest, now, end = separation_one(C, i, T[i], speed[i], C_nb[k:k + 1], T_nb[k], start[k, i],
                                                      nb_speed[k], spacing)
                ok[i] = (b >= d_req[k]) | ((nearest >= now) & (end >= d_req[k]))


@_jit()
def sample_counts(T, speed, spacing):
    """Samples per trajectory, ``(n,)``: ``max(ceil(speed T / spacing) + 1, 2)``."""
    counts = np.empty(T.shape[0], dtype=np.int64)
    for i in range(T.shape[0]):
        counts[i] = max(np.int64(np.ceil(speed[i] * T[i] / spacing)) + 1, 2)
    return counts


@_jit()
def samples(C, T, counts):
    """``(positions (M, 3), owner (M,))``: ``counts[i]`` evenly timed points of each trajectory."""
    total = 0
    for i in range(counts.shape[0]):
        total += counts[i]
    pts = np.empty((total, 3))
    owner = np.empty(total, dtype=np.int64)
    r = 0
    for i in range(counts.shape[0]):
        last = np.float64(counts[i] - 1)
        for j in range(counts[i]):
            pts[r, 0], pts[r, 1], pts[r, 2] = _horner(C, i, (np.float64(j) / last) * T[i], T[i])
            owner[r] = i
            r += 1
    return pts, owner


@_jit(inline="always")
def _floor_log2(n):
    """``floor(log2(n))`` of an integer ``n >= 1``, exactly (its highest set bit)."""
    k = 0
    while n > 1:
        n >>= 1
        k += 1
    return k


@_jit()
def view_verdict(pts, R, t, table, fx, fy, cx, cy, h, w, rx, ry, rb_f, clearance, wide, contained_from):
    """``(free, blocked, p_C)`` of points ``(M, 3)`` in one view (camera ``R, t`` in W), as
    :func:`agent.collision._view_verdict`; ``table`` is the view's float32 min table. ``rx, ry,
    rb_f``: the clearance times ``fx``, ``fy`` and the vehicle radius times ``fx`` (px m);
    ``wide``: the window minimum less the clearance is formed in float64, not float32;
    ``contained_from``: :data:`agent.collision.CONTAINED_FROM_DEPTH_M`."""
    m = pts.shape[0]
    free = np.zeros(m, dtype=np.bool_)
    blocked = np.zeros(m, dtype=np.bool_)
    p_C = np.empty((m, 3))
    clear32 = np.float32(clearance)
    for r in range(m):
        d0, d1, d2 = pts[r, 0] - t[0], pts[r, 1] - t[1], pts[r, 2] - t[2]
        x = (R[0, 0] * d0 + R[1, 0] * d1) + R[2, 0] * d2
        y = (R[0, 1] * d0 + R[1, 1] * d1) + R[2, 1] * d2
        z = (R[0, 2] * d0 + R[1, 2] * d1) + R[2, 2] * d2
        p_C[r, 0], p_C[r, 1], p_C[r, 2] = x, y, z
        if not z > 1e-6:
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
        if not ((u >= 0) & (u < w) & (v >= 0) & (v < h)):
            continue
        ru, rv, rb = np.ceil(rx / z), np.ceil(ry / z), np.ceil(rb_f / z)
        ui = min(max(np.int64(u), 0), w - 1)
        vi = min(max(np.int64(v), 0), h - 1)
        contained = ((ui - rb >= 0) & (ui + rb <= w - 1)) | (z < contained_from)
        u0 = np.int64(min(max(ui - ru, 0.0), w - 1.0))
        u1 = np.int64(min(max(ui + ru, 0.0), w - 1.0))
        v0 = np.int64(min(max(vi - rv, 0.0), h - 1.0))
        v1 = np.int64(min(max(vi + rv, 0.0), h - 1.0))
        kx, ky = _floor_log2(u1 - u0 + 1), _floor_log2(v1 - v0 + 1)
        ue, ve = u1 - (1 << kx) + 1, v1 - (1 << ky) + 1
        least = _nanmin(_nanmin(table[ky, kx, v0, u0], table[ky, kx, v0, ue]),
                        _nanmin(table[ky, kx, ve, u0], table[ky, kx, ve, ue]))
        nearer = z < ((np.float64(least) - clearance) if wide else np.float64(np.float32(least - clear32)))
        free[r] = contained & nearer
        blocked[r] = not nearer
    return free, blocked, p_C


def _f64(a) -> np.ndarray:
    """A fresh C-contiguous float64 copy: one argument type for the kernels (so one compiled
    version), whatever the input's flags (read-only arrays from decoded messages)."""
    return np.array(a, dtype=float, order="C")


def path_samples(traj, speeds, spacing_m):
    """:func:`agent.collision.path_samples` with speed bounds ``speeds (n,)``."""
    T = _f64(traj.duration_s)
    return samples(traj.power_coefficients(0), T, sample_counts(T, _f64(speeds), float(spacing_m)))


def view_verdict_of(T_W_C, table, fx, fy, cx, cy, h, w, pts_W, vehicle_radius_m, clearance, contained_from_m):
    """:func:`agent.collision._view_verdict` of a view with pose ``T_W_C``, float32 min table
    ``table`` and (pooled) intrinsics ``fx .. cy`` of an ``h x w`` image."""
    # The scalar products as numpy forms them (in the intrinsics' own type), and the window
    # minimum less the clearance in float32 unless the clearance is a numpy float64 (NEP 50).
    wide = np.result_type(np.float32, clearance) == np.float64
    return view_verdict(_f64(pts_W).reshape(-1, 3), _f64(T_W_C[:3, :3]), _f64(T_W_C[:3, 3]), table, float(fx),
                        float(fy), float(cx), float(cy), int(h), int(w), float(clearance * fx), float(clearance * fy),
                        float(vehicle_radius_m * fx), float(clearance), bool(wide), float(contained_from_m))


def separation_of(traj, speeds, nb_traj, start, nb_speed, spacing_m):
    """:func:`agent.collision.neighbour_separation`: ``(bound, min_sampled, start, end)``, each
    ``(n,)``; ``start (n,)`` the neighbour's start from now per candidate."""
    out = np.empty((4, traj.n))
    separation(traj.power_coefficients(0), _f64(traj.duration_s), _f64(speeds), nb_traj.power_coefficients(0),
               float(nb_traj.duration_s[0]), _f64(start), float(nb_speed), float(spacing_m), out[0], out[1], out[2],
               out[3])
    return out[0], out[1], out[2], out[3]


def inter_agent_of(traj, speeds, neighbours, coarse_m, spacing_m) -> np.ndarray:
    """:func:`agent.collision.inter_agent_clear`, ``(n,)`` bool; ``neighbours``: ``(trajectory,
    start_rel_s (n,) from the candidates' start, speed bound, required distance)`` each."""
    ok = np.ones(traj.n, dtype=np.bool_)
    inter_agent(traj.power_coefficients(0), _f64(traj.duration_s), _f64(speeds),
                np.concatenate([nb[0].power_coefficients(0) for nb in neighbours]),
                np.array([float(nb[0].duration_s[0]) for nb in neighbours]),
                np.array([np.broadcast_to(np.asarray(nb[1], dtype=float), (traj.n,)) for nb in neighbours]),
                np.array([float(nb[2]) for nb in neighbours]), np.array([float(nb[3]) for nb in neighbours]),
                float(coarse_m), float(spacing_m), ok)
    return ok


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels, with the argument types the checks pass."""
    from agent.jit import HAVE_NUMBA

    if not HAVE_NUMBA:  # pragma: no cover
        return
    C = np.zeros((1, 6, 3))
    T, one = np.ones(1), np.ones(1)
    separation(C, T, one, C, 1.0, np.zeros(1), 1.0, 0.1, np.empty(1), np.empty(1), np.empty(1), np.empty(1))
    inter_agent(C, T, one, C, T, np.zeros((1, 1)), one, one, 1.0, 0.1, np.ones(1, dtype=np.bool_))
    samples(C, T, sample_counts(T, one, 0.1))
    table = np.zeros((1, 1, 1, 1), dtype=np.float32)
    for wide in (False, True):
        view_verdict(np.zeros((1, 3)), np.eye(3), np.zeros(3), table, 1.0, 1.0, 0.5, 0.5, 1, 1, 0.4, 0.4, 0.2, 0.4,
                     wide, 1.0)
