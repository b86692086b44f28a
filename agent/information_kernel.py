"""Compiled (numba) kernel: visibility, covisibility and information of many poses, with culling.

The same model as :mod:`agent.information` and :func:`agent.rewards.reference_information`
(the plain numpy path that it must equal; a test checks it), written as loops so that it runs
in a few milliseconds for 100 candidates x 10 poses x thousands of features:

1. Culling, per candidate (its ``k`` poses): a feature can only be visible from one of them if
   it lies within ``r + D`` of the centre ``m`` of the candidate's camera positions (``r`` their
   radius, ``D`` the farthest visible distance: the maximum depth times the frustum-corner
   factor), and, when the optical axes stay within ``beta`` of their mean ``f`` and
   ``theta = theta_corner + beta < 90 deg``, inside the cone of half-angle ``theta`` about ``f``
   with its apex moved back to ``m - (r / sin theta) f`` (which contains every pose's frustum).
   Both tests are conservative (with a small slack), so culling never changes the result.
2. For each pose and each surviving feature: the exact frustum test of
   :meth:`agent.camera.CameraConfig.in_frustum`; for a visible feature, the prior information
   ``J_k^T Sigma_b^-1 J_k`` with motion blur, and, if a neighbour's camera sees it at the same
   time, the stereo measurement information; both over the camera-centred perturbation ``xi_C``.

The kernel is compiled on first use (cached on disk by numba); :func:`warm_up` forces it.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a dependency, but the numpy path keeps the planner usable without it.
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    HAVE_NUMBA = False

# Intrinsics row layout: fx, fy, cx, cy, width, height, min_depth, max_depth.
_SLACK = 1e-6


def _in_frustum(x, y, z, cam):
    if z < cam[6] or z > cam[7]:
        return False
    u = cam[0] * x / z + cam[2]
    v = cam[1] * y / z + cam[3]
    return u >= 0.0 and u < cam[4] and v >= 0.0 and v < cam[5]


def _information_kernel(R_C_W, t_W_C, v_C, w_C, nb_R, nb_t, nb_cam, points, cell_center, cell_radius,
                        cell_start, cell_count, cam, noise, k_poses, cull, corner_factor, corner_tan):
    """See the module docstring. Poses ``P = n * k_poses``; ``nb_*`` are ``(n_nb, P, ...)``.

    ``points (N, 3)`` sorted by grid cell; cell ``i`` holds ``points[cell_start[i]:+cell_count[i]]``
    within ``cell_radius[i]`` of ``cell_center[i]``. ``noise`` = (sigma_px, exposure_s,
    sigma_blur_sq, baseline_m, sigma_pixel_stereo, sigma_disparity). Returns ``Lambda (P, 6, 6)``
    (without eps), visible and covisible counts ``(P,)``.
    """
    P = R_C_W.shape[0]
    N = points.shape[0]
    C = cell_center.shape[0]
    n_nb = nb_R.shape[0]
    n_cand = P // k_poses
    lam = np.zeros((P, 6, 6))
    vis = np.zeros(P, dtype=np.int64)
    covis = np.zeros(P, dtype=np.int64)
    sigma_sq = noise[0] * noise[0]
    blur_k = noise[2] * noise[1] * noise[1]
    w_st = 1.0 / (noise[4] * noise[4])
    w_d = 1.0 / (noise[5] * noise[5])
    fx, fy = cam[0], cam[1]
    fxb = cam[0] * noise[3]
    reach = cam[7] * corner_factor
    theta_corner = math.atan(corner_tan)
    zmin, zmax, width, height = cam[6], cam[7], cam[4], cam[5]
    # Side planes of the frustum through the camera centre, inward unit normals (in C).
    nl = math.hypot(cam[0], cam[2])
    nr = math.hypot(cam[0], width - cam[2])
    nt = math.hypot(cam[1], cam[3])
    nbm = math.hypot(cam[1], height - cam[3])
    cells = np.empty(C, dtype=np.int64)
    local = np.empty((N, 3))
    pc = np.empty((N, 3))
    flag = np.empty(N, dtype=np.bool_)
    for c in range(n_cand):
        p0 = c * k_poses
        # --- culling region of this candidate ---------------------------------------------
        m = np.zeros(3)
        f = np.zeros(3)
        for tau in range(k_poses):
            for i in range(3):
                m[i] += t_W_C[p0 + tau, i] / k_poses
                f[i] += R_C_W[p0 + tau, 2, i]
        fn = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        r = 0.0
        cos_beta = 1.0
        for tau in range(k_poses):
            d2 = 0.0
            cb = 0.0
            for i in range(3):
                d = t_W_C[p0 + tau, i] - m[i]
                d2 += d * d
                if fn > 0.0:
                    cb += R_C_W[p0 + tau, 2, i] * f[i] / fn
            r = max(r, math.sqrt(d2))
            cos_beta = min(cos_beta, cb)
        beta = math.acos(max(-1.0, min(1.0, cos_beta))) if fn > 0.0 else math.pi
        theta = theta_corner + beta + _SLACK
        use_cone = cull and theta < 0.5 * math.pi - 1e-3
        sin_theta = math.sin(theta)
        cos_theta = math.cos(theta)
        if use_cone:
            for i in range(3):
                f[i] /= fn
        n_cells = 0
        for i in range(C):
            if cull:
                rho = cell_radius[i] + _SLACK
                dx, dy, dz = cell_center[i, 0] - m[0], cell_center[i, 1] - m[1], cell_center[i, 2] - m[2]
                lim = (r + reach + rho) * (1.0 + _SLACK)
                if dx * dx + dy * dy + dz * dz > lim * lim:
                    continue
                if use_cone:
                    # Apex moved back so that the cone holds every pose's frustum grown by rho.
                    back = (r + rho + _SLACK) / sin_theta
                    ax, ay, az = dx + back * f[0], dy + back * f[1], dz + back * f[2]
                    along = ax * f[0] + ay * f[1] + az * f[2]
                    if along < 0.0 or along * along < (ax * ax + ay * ay + az * az) * cos_theta * cos_theta:
                        continue
            cells[n_cells] = i
            n_cells += 1
        # --- exact visibility and information, pose by pose -------------------------------
        for tau in range(k_poses):
            q = p0 + tau
            r00, r01, r02 = R_C_W[q, 0, 0], R_C_W[q, 0, 1], R_C_W[q, 0, 2]
            r10, r11, r12 = R_C_W[q, 1, 0], R_C_W[q, 1, 1], R_C_W[q, 1, 2]
            r20, r21, r22 = R_C_W[q, 2, 0], R_C_W[q, 2, 1], R_C_W[q, 2, 2]
            tx, ty, tz = t_W_C[q, 0], t_W_C[q, 1], t_W_C[q, 2]
            wx, wy, wz = w_C[q, 0], w_C[q, 1], w_C[q, 2]
            # Cells whose bounding sphere touches this pose's frustum; their points, contiguous.
            cnt = 0
            for ci in range(n_cells):
                i = cells[ci]
                if cull:
                    rho = cell_radius[i] + _SLACK
                    dx = cell_center[i, 0] - tx
                    dy = cell_center[i, 1] - ty
                    dz = cell_center[i, 2] - tz
                    z = r20 * dx + r21 * dy + r22 * dz
                    x = r00 * dx + r01 * dy + r02 * dz
                    y = r10 * dx + r11 * dy + r12 * dz
                    if z < zmin - rho or z > zmax + rho:
                        continue
                    if (cam[0] * x + cam[2] * z) / nl < -rho or (-cam[0] * x + (width - cam[2]) * z) / nr < -rho:
                        continue
                    if (cam[1] * y + cam[3] * z) / nt < -rho or (-cam[1] * y + (height - cam[3]) * z) / nbm < -rho:
                        continue
                for s in range(cell_start[i], cell_start[i] + cell_count[i]):
                    local[cnt, 0] = points[s, 0]
                    local[cnt, 1] = points[s, 1]
                    local[cnt, 2] = points[s, 2]
                    cnt += 1
            a00 = a01 = a02 = a03 = a04 = a05 = a11 = a12 = a13 = a14 = a15 = 0.0
            a22 = a23 = a24 = a25 = a33 = a34 = a35 = a44 = a45 = a55 = 0.0
            # Pass 1, branch-free (so that it vectorises and never mispredicts): the exact test of
            # CameraConfig.in_frustum, same arithmetic.
            for s in range(cnt):
                dx = local[s, 0] - tx
                dy = local[s, 1] - ty
                dz = local[s, 2] - tz
                z = r20 * dx + r21 * dy + r22 * dz
                x = r00 * dx + r01 * dy + r02 * dz
                y = r10 * dx + r11 * dy + r12 * dz
                u = cam[0] * x / z + cam[2]
                v = cam[1] * y / z + cam[3]
                flag[s] = (z >= zmin) & (z <= zmax) & (u >= 0.0) & (u < width) & (v >= 0.0) & (v < height)
                pc[s, 0] = x
                pc[s, 1] = y
                pc[s, 2] = z
            # Pass 2: the visible ones.
            for s in range(cnt):
                if not flag[s]:
                    continue
                x, y, z = pc[s, 0], pc[s, 1], pc[s, 2]
                vis[q] += 1
                iz = 1.0 / z
                xb, yb = x * iz, y * iz
                # Image-plane velocity: p_dot = -w x p - v.
                px = -(wy * z - wz * y) - v_C[q, 0]
                py = -(wz * x - wx * z) - v_C[q, 1]
                pz = -(wx * y - wy * x) - v_C[q, 2]
                bu = fx * iz * px - fx * x * iz * iz * pz
                bv = fy * iz * py - fy * y * iz * iz * pz
                sp2 = bu * bu + bv * bv
                s2 = blur_k * sp2
                cblur = s2 / (sigma_sq + s2)
                u0, u1, u2 = -fx * iz, 0.0, fx * xb * iz
                u3, u4, u5 = fx * xb * yb, -fx * (1.0 + xb * xb), fx * yb
                v0, v1, v2 = 0.0, -fy * iz, fy * yb * iz
                v3, v4, v5 = fy * (1.0 + yb * yb), -fy * xb * yb, -fy * xb
                seen = False
                for nb in range(n_nb):
                    ex = local[s, 0] - nb_t[nb, q, 0]
                    ey = local[s, 1] - nb_t[nb, q, 1]
                    ez = local[s, 2] - nb_t[nb, q, 2]
                    xn = nb_R[nb, q, 0, 0] * ex + nb_R[nb, q, 0, 1] * ey + nb_R[nb, q, 0, 2] * ez
                    yn = nb_R[nb, q, 1, 0] * ex + nb_R[nb, q, 1, 1] * ey + nb_R[nb, q, 1, 2] * ez
                    zn = nb_R[nb, q, 2, 0] * ex + nb_R[nb, q, 2, 1] * ey + nb_R[nb, q, 2, 2] * ez
                    if _in_frustum(xn, yn, zn, nb_cam[nb]):
                        seen = True
                        break
                w_uv = 1.0 / sigma_sq
                if seen:
                    covis[q] += 1
                    w_uv += w_st
                if sp2 > 0.0:
                    inv = 1.0 / math.sqrt(sp2)
                    nu, nv = bu * inv, bv * inv
                else:
                    nu, nv = 0.0, 0.0
                wb = cblur / sigma_sq
                j0, j1, j2 = nu * u0 + nv * v0, nu * u1 + nv * v1, nu * u2 + nv * v2
                j3, j4, j5 = nu * u3 + nv * v3, nu * u4 + nv * v4, nu * u5 + nv * v5
                a00 += w_uv * (u0 * u0 + v0 * v0) - wb * j0 * j0
                a01 += w_uv * (u0 * u1 + v0 * v1) - wb * j0 * j1
                a02 += w_uv * (u0 * u2 + v0 * v2) - wb * j0 * j2
                a03 += w_uv * (u0 * u3 + v0 * v3) - wb * j0 * j3
                a04 += w_uv * (u0 * u4 + v0 * v4) - wb * j0 * j4
                a05 += w_uv * (u0 * u5 + v0 * v5) - wb * j0 * j5
                a11 += w_uv * (u1 * u1 + v1 * v1) - wb * j1 * j1
                a12 += w_uv * (u1 * u2 + v1 * v2) - wb * j1 * j2
                a13 += w_uv * (u1 * u3 + v1 * v3) - wb * j1 * j3
                a14 += w_uv * (u1 * u4 + v1 * v4) - wb * j1 * j4
                a15 += w_uv * (u1 * u5 + v1 * v5) - wb * j1 * j5
                a22 += w_uv * (u2 * u2 + v2 * v2) - wb * j2 * j2
                a23 += w_uv * (u2 * u3 + v2 * v3) - wb * j2 * j3
                a24 += w_uv * (u2 * u4 + v2 * v4) - wb * j2 * j4
                a25 += w_uv * (u2 * u5 + v2 * v5) - wb * j2 * j5
                a33 += w_uv * (u3 * u3 + v3 * v3) - wb * j3 * j3
                a34 += w_uv * (u3 * u4 + v3 * v4) - wb * j3 * j4
                a35 += w_uv * (u3 * u5 + v3 * v5) - wb * j3 * j5
                a44 += w_uv * (u4 * u4 + v4 * v4) - wb * j4 * j4
                a45 += w_uv * (u4 * u5 + v4 * v5) - wb * j4 * j5
                a55 += w_uv * (u5 * u5 + v5 * v5) - wb * j5 * j5
                if seen:
                    # Disparity row: kd * [0, 0, -1, -y, x, 0].
                    kd = -fxb * iz * iz
                    Jd2, Jd3, Jd4 = -kd, -kd * y, kd * x
                    a22 += w_d * Jd2 * Jd2
                    a23 += w_d * Jd2 * Jd3
                    a24 += w_d * Jd2 * Jd4
                    a33 += w_d * Jd3 * Jd3
                    a34 += w_d * Jd3 * Jd4
                    a44 += w_d * Jd4 * Jd4
            lam[q, 0, 0] = a00
            lam[q, 0, 1] = a01
            lam[q, 1, 0] = a01
            lam[q, 0, 2] = a02
            lam[q, 2, 0] = a02
            lam[q, 0, 3] = a03
            lam[q, 3, 0] = a03
            lam[q, 0, 4] = a04
            lam[q, 4, 0] = a04
            lam[q, 0, 5] = a05
            lam[q, 5, 0] = a05
            lam[q, 1, 1] = a11
            lam[q, 1, 2] = a12
            lam[q, 2, 1] = a12
            lam[q, 1, 3] = a13
            lam[q, 3, 1] = a13
            lam[q, 1, 4] = a14
            lam[q, 4, 1] = a14
            lam[q, 1, 5] = a15
            lam[q, 5, 1] = a15
            lam[q, 2, 2] = a22
            lam[q, 2, 3] = a23
            lam[q, 3, 2] = a23
            lam[q, 2, 4] = a24
            lam[q, 4, 2] = a24
            lam[q, 2, 5] = a25
            lam[q, 5, 2] = a25
            lam[q, 3, 3] = a33
            lam[q, 3, 4] = a34
            lam[q, 4, 3] = a34
            lam[q, 3, 5] = a35
            lam[q, 5, 3] = a35
            lam[q, 4, 4] = a44
            lam[q, 4, 5] = a45
            lam[q, 5, 4] = a45
            lam[q, 5, 5] = a55
    return lam, vis, covis


if HAVE_NUMBA:
    _in_frustum = numba.njit(cache=True, inline="always")(_in_frustum)
    information_kernel = numba.njit(cache=True)(_information_kernel)
else:  # pragma: no cover
    information_kernel = None


def build_grid(points_W: np.ndarray, cell_m: float):
    """Sort points into cubic cells of ``cell_m``; per non-empty cell the centre and radius of
    the bounding box of its points. Returns ``(points_sorted, centre (C, 3), radius (C,), start, count)``.
    """
    pts = np.ascontiguousarray(points_W, dtype=float)
    if pts.shape[0] == 0:
        return pts, np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ijk = np.floor((pts - pts.min(axis=0)) / cell_m).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    pts, key = pts[order], key[order]
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    count = np.diff(np.r_[start, key.size])
    lo = np.minimum.reduceat(pts, start, axis=0)
    hi = np.maximum.reduceat(pts, start, axis=0)
    return (np.ascontiguousarray(pts), np.ascontiguousarray((lo + hi) / 2.0), np.linalg.norm(hi - lo, axis=1) / 2.0,
            start.astype(np.int64), count.astype(np.int64))


def single_cell(points_W: np.ndarray):
    """All points in one unbounded cell: what :func:`build_grid` gives when culling is off."""
    pts = np.ascontiguousarray(points_W, dtype=float)
    return pts, np.zeros((1, 3)), np.array([np.inf]), np.zeros(1, dtype=np.int64), np.array([pts.shape[0]])


def warm_up() -> float:
    """Compile (or load from the cache) the kernel; returns the seconds it took (0 without numba)."""
    if not HAVE_NUMBA:
        return 0.0
    import time

    t0 = time.perf_counter()
    P = 2
    eye = np.broadcast_to(np.eye(3), (P, 3, 3)).copy()
    cam = np.array([1.0, 1.0, 0.5, 0.5, 1.0, 1.0, 0.1, 10.0])
    grid = build_grid(np.array([[0.0, 0.0, 1.0]]), 1.0)
    information_kernel(eye, np.zeros((P, 3)), np.zeros((P, 3)), np.zeros((P, 3)), eye[None], np.zeros((1, P, 3)),
                       cam[None], *grid, cam, np.ones(6), 2, True, 1.5, 1.1)
    return time.perf_counter() - t0
