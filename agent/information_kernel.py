"""Compiled (numba) kernel: visibility, covisibility and information of many poses, with culling.

The same model as :mod:`agent.information` and :func:`agent.rewards.reference_information`
(the plain numpy path that it must equal; tests check it), written as loops so that 100
candidates x 10 poses x thousands of features take a few milliseconds on one core:

1. Culling, per candidate (its ``k`` poses): a feature can only be visible from one of them if
   it lies within ``r + D`` of the centre ``m`` of the candidate's camera positions (``r`` their
   radius, ``D`` the farthest visible distance: the maximum depth times the frustum-corner
   factor), and, when the optical axes stay within ``beta`` of their mean ``f`` and
   ``theta = theta_corner + beta < 90 deg``, inside the cone of half-angle ``theta`` about ``f``
   with its apex moved back to ``m - (r / sin theta) f`` (which contains every pose's frustum).
   Then, per pose, the bounding sphere of each surviving cell must touch that pose's frustum
   (depth slab and the four side planes). All tests are conservative (with a small slack), so
   culling never changes the result.
2. Per pose, over the points of the surviving cells: the exact frustum test of
   :meth:`agent.camera.CameraConfig.in_frustum` (same arithmetic, so the counts equal the
   reference's exactly), compaction of the visible points, and the covisibility test in each
   neighbour's camera.
3. The information of the visible features. Every term is a quadratic form in the feature's
   position ``p_C``: with ``G = dp_C/dxi_C = [-I, S(p_C)]``, a feature contributes
   ``G^T Q G`` where ``Q`` (3x3) is the information about ``p_C`` of all its measurements:

   * the projection with blur: ``Q = Pi^T W Pi``, ``Pi = db/dp_C``,
     ``W = Sigma_b^-1 = (I - c u_hat u_hat^T) / sigma_px^2`` (``c = s^2 / (sigma_px^2 + s^2)``);
   * if covisible, the stereo measurement adds ``w_st Pi^T Pi`` (pixel noise) and
     ``w_d d d^T`` with ``d = d(disparity)/dp_C = (0, 0, -f_x b / z^2)``.

   So ``Lambda = [[sum Q, -sum T], [-sum T^T, sum S^T T]]`` with ``T = Q S(p_C)``: 21 sums of
   terms that are cheap to form (about 60 % fewer operations than summing ``J^T W J`` of the
   2x6 Jacobians). The accumulation alone may reassociate its sums and contract multiply-adds,
   so that the compiler vectorises it across features (4x faster than without): the sums then
   differ from the reference's at the 1e-16 level, and may differ between CPUs of different
   vector widths (a run is deterministic on one machine).

No other fast-math (the frustum tests must round exactly like numpy's, so the counts are exact). The kernel is
compiled on first use (cached on disk by numba); :func:`warm_up` forces it.
"""

from __future__ import annotations

import math

import numpy as np

from agent.feature_grid import build_grid
from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit

# Intrinsics row layout: fx, fy, cx, cy, width, height, min_depth, max_depth.
_SLACK = 1e-6
LANES = 16  # features are padded to a multiple of this (at least the widest SIMD width)
_SUM_FLAGS = {"reassoc", "contract"}  # the accumulation's licence, and no other (no nnan, ninf)
_SYM3 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # order of the 6 sums of a symmetric 3x3 block


@_jit()
def _candidate_cells(R_C_W, t_W_C, p0, k_poses, cell_center, cell_radius, reach, theta_corner, cull, out):
    """Indices of the cells that any of poses ``p0 .. p0 + k_poses - 1`` may see, into ``out``; their count."""
    C = cell_center.shape[0]
    if not cull:
        for i in range(C):
            out[i] = i
        return C
    mx = my = mz = 0.0
    fx = fy = fz = 0.0
    for tau in range(k_poses):
        q = p0 + tau
        mx += t_W_C[q, 0] / k_poses
        my += t_W_C[q, 1] / k_poses
        mz += t_W_C[q, 2] / k_poses
        fx += R_C_W[q, 2, 0]
        fy += R_C_W[q, 2, 1]
        fz += R_C_W[q, 2, 2]
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    r = 0.0
    cos_beta = 1.0
    for tau in range(k_poses):
        q = p0 + tau
        dx, dy, dz = t_W_C[q, 0] - mx, t_W_C[q, 1] - my, t_W_C[q, 2] - mz
        r = max(r, math.sqrt(dx * dx + dy * dy + dz * dz))
        if fn > 0.0:
            cos_beta = min(cos_beta, (R_C_W[q, 2, 0] * fx + R_C_W[q, 2, 1] * fy + R_C_W[q, 2, 2] * fz) / fn)
    beta = math.acos(max(-1.0, min(1.0, cos_beta))) if fn > 0.0 else math.pi
    theta = theta_corner + beta + _SLACK
    use_cone = theta < 0.5 * math.pi - 1e-3
    sin_theta = math.sin(theta)
    cos_sq = math.cos(theta) ** 2
    if use_cone:
        fx, fy, fz = fx / fn, fy / fn, fz / fn
    n = 0
    for i in range(C):
        rho = cell_radius[i] + _SLACK
        dx, dy, dz = cell_center[i, 0] - mx, cell_center[i, 1] - my, cell_center[i, 2] - mz
        lim = (r + reach + rho) * (1.0 + _SLACK)
        if dx * dx + dy * dy + dz * dz > lim * lim:
            continue
        if use_cone:
            # Apex moved back so that the cone holds every pose's frustum grown by rho.
            back = (r + rho + _SLACK) / sin_theta
            ax, ay, az = dx + back * fx, dy + back * fy, dz + back * fz
            along = ax * fx + ay * fy + az * fz
            if along < 0.0 or along * along < (ax * ax + ay * ay + az * az) * cos_sq:
                continue
        out[n] = i
        n += 1
    return n


@_jit()
def _visible_points(R, t, cam, cells, n_cells, ccx, ccy, ccz, crad, cell_start, cell_count, points, cull, planes,
                    keep, lx, ly, lz, flag, wx, wy, wz):
    """The points that the pose ``(R = R_C_W, t = t_W_C)`` sees, compacted into ``wx, wy, wz`` (W); their count.

    Only the cells (of this candidate, with centres and radii ``ccx, ccy, ccz, crad``) whose
    bounding sphere touches the pose's frustum are visited; ``planes`` = (zmin, zmax, then the
    four side planes' inward unit normals in C as (n_x, n_z) / (n_y, n_z) pairs). The tests run
    as long branch-free loops over contiguous buffers (``keep``, ``lx, ly, lz``, ``flag``) so
    that they vectorise; the point test has the arithmetic of ``CameraConfig.in_frustum`` exactly.
    """
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    tx, ty, tz = t[0], t[1], t[2]
    zmin, zmax = planes[0], planes[1]
    lxa, lza, rxa, rza = planes[2], planes[3], planes[4], planes[5]
    tya, tza, bya, bza = planes[6], planes[7], planes[8], planes[9]
    fx, fy, ppx, ppy, width, height = cam[0], cam[1], cam[2], cam[3], cam[4], cam[5]
    for ci in range(n_cells):
        rho = crad[ci] + _SLACK
        dx, dy, dz = ccx[ci] - tx, ccy[ci] - ty, ccz[ci] - tz
        z = r20 * dx + r21 * dy + r22 * dz
        x = r00 * dx + r01 * dy + r02 * dz
        y = r10 * dx + r11 * dy + r12 * dz
        keep[ci] = ((z >= zmin - rho) & (z <= zmax + rho) & (lxa * x + lza * z >= -rho) & (rxa * x + rza * z >= -rho)
                    & (tya * y + tza * z >= -rho) & (bya * y + bza * z >= -rho)) | (not cull)
    cnt = 0
    for ci in range(n_cells):
        if keep[ci]:
            i = cells[ci]
            for s in range(cell_start[i], cell_start[i] + cell_count[i]):
                lx[cnt] = points[s, 0]
                ly[cnt] = points[s, 1]
                lz[cnt] = points[s, 2]
                cnt += 1
    for s in range(cnt):
        dx = lx[s] - tx
        dy = ly[s] - ty
        dz = lz[s] - tz
        z = r20 * dx + r21 * dy + r22 * dz
        x = r00 * dx + r01 * dy + r02 * dz
        y = r10 * dx + r11 * dy + r12 * dz
        u = fx * x / z + ppx
        v = fy * y / z + ppy
        flag[s] = (z >= zmin) & (z <= zmax) & (u >= 0.0) & (u < width) & (v >= 0.0) & (v < height)
    nv = 0
    for s in range(cnt):  # compaction without branches: always write, advance on a hit
        wx[nv] = lx[s]
        wy[nv] = ly[s]
        wz[nv] = lz[s]
        nv += flag[s]
    return nv


@_jit()
def _covisible(nb_R, nb_t, nb_cam, q, nv, wx, wy, wz, seen):
    """``seen[s] = 1.0`` where visible point ``s`` (W) is inside some neighbour's frustum at pose ``q``, else 0.0.

    Returns the count. The test is ``CameraConfig.in_frustum``'s, branch-free.
    """
    for s in range(nv):
        seen[s] = 0.0
    for nb in range(nb_R.shape[0]):
        R = nb_R[nb, q]
        t = nb_t[nb, q]
        cam = nb_cam[nb]
        r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
        r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
        r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
        tx, ty, tz = t[0], t[1], t[2]
        fx, fy, ppx, ppy, width, height, zmin, zmax = cam[0], cam[1], cam[2], cam[3], cam[4], cam[5], cam[6], cam[7]
        for s in range(nv):
            ex = wx[s] - tx
            ey = wy[s] - ty
            ez = wz[s] - tz
            x = r00 * ex + r01 * ey + r02 * ez
            y = r10 * ex + r11 * ey + r12 * ez
            z = r20 * ex + r21 * ey + r22 * ez
            u = fx * x / z + ppx
            v = fy * y / z + ppy
            hit = (z >= zmin) & (z <= zmax) & (u >= 0.0) & (u < width) & (v >= 0.0) & (v < height)
            seen[s] = max(seen[s], 1.0 if hit else 0.0)
    n = 0.0
    for s in range(nv):
        n += seen[s]
    return int(n)


@_jit(fastmath=_SUM_FLAGS)
def _accumulate(npad, R, t, wx, wy, wz, seen, real, v_C, w_C, cam, noise, out):
    """``Lambda = sum G^T Q G`` over ``npad`` (a multiple of LANES) features into ``out (6, 6)``.

    Features: world points ``wx, wy, wz`` seen by the pose ``(R = R_C_W, t = t_W_C)`` moving at
    ``v_C``, ``w_C``; ``seen`` 1.0 where covisible (adds the stereo terms), ``real`` 0.0 for
    padding (contributes nothing).

    The 21 sums are plain scalars and this function alone may reassociate them and contract
    multiply-adds (``_SUM_FLAGS``), so the compiler vectorises the loop across features: a
    quarter of the time of interleaved partial sums in memory, which it did not keep in
    registers. The terms change by contraction alone (a fused multiply-add rounds once), the
    sums by their order; both at the 1e-16 level.
    """
    fx, fy = cam[0], cam[1]
    sigma_sq = noise[0] * noise[0]
    w_prior = 1.0 / sigma_sq
    w_stereo = 1.0 / (noise[4] * noise[4])
    w_d = 1.0 / (noise[5] * noise[5])
    w_blur = noise[2] * noise[1] * noise[1]
    fxb = fx * noise[3]
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    tx, ty, tz = t[0], t[1], t[2]
    vcx, vcy, vcz = v_C[0], v_C[1], v_C[2]
    ox, oy, oz = w_C[0], w_C[1], w_C[2]
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = 0.0
    a11 = a12 = a13 = a14 = a15 = a16 = a17 = a18 = a19 = a20 = 0.0
    for s in range(npad):
        # p_C as the visibility test computes it, written out again because this function has a
        # licence that one must not have (contraction may round p_C an ulp differently here, which
        # touches the information at 1e-16 and no count: visibility was decided there).
        dx = wx[s] - tx
        dy = wy[s] - ty
        dz = wz[s] - tz
        z = r20 * dx + r21 * dy + r22 * dz
        x = r00 * dx + r01 * dy + r02 * dz
        y = r10 * dx + r11 * dy + r12 * dz
        iz = 1.0 / z
        xb = x * iz
        yb = y * iz
        # Image-plane velocity b_dot = Pi p_dot, p_dot = -omega x p - v (px/s).
        qx = -(oy * z - oz * y) - vcx
        qy = -(oz * x - ox * z) - vcy
        qz = -(ox * y - oy * x) - vcz
        bu = fx * iz * (qx - xb * qz)
        bv = fy * iz * (qy - yb * qz)
        # W = w_iso I - h b_dot b_dot^T: the blur removes c / sigma^2 along u_hat = b_dot / |b_dot|.
        m = real[s]
        cv = seen[s]
        kb = m * w_blur
        h = kb / (sigma_sq * (sigma_sq + kb * (bu * bu + bv * bv)))
        wi = m * (w_prior + cv * w_stereo)
        w11 = wi - h * bu * bu
        w12 = -h * bu * bv
        w22 = wi - h * bv * bv
        # Q = Pi^T W Pi with Pi = [[a, 0, -a xb], [0, b, -b yb]], plus the disparity term.
        a = fx * iz
        b = fy * iz
        k00 = w11 * a
        k01 = w12 * b
        k02 = -(k00 * xb + k01 * yb)
        k10 = w12 * a
        k11 = w22 * b
        k12 = -(k10 * xb + k11 * yb)
        kd = fxb * iz * iz
        q00 = a * k00
        q01 = a * k01
        q02 = a * k02
        q11 = b * k11
        q12 = b * k12
        q22 = -(a * xb) * k02 - (b * yb) * k12 + (m * cv * w_d) * kd * kd
        # T = Q S(p), S(p) = [[0, -z, y], [z, 0, -x], [-y, x, 0]].
        t00 = q01 * z - q02 * y
        t01 = q02 * x - q00 * z
        t02 = q00 * y - q01 * x
        t10 = q11 * z - q12 * y
        t11 = q12 * x - q01 * z
        t12 = q01 * y - q11 * x
        t20 = q12 * z - q22 * y
        t21 = q22 * x - q02 * z
        t22 = q02 * y - q12 * x
        a0 += q00
        a1 += q01
        a2 += q02
        a3 += q11
        a4 += q12
        a5 += q22
        a6 += t00
        a7 += t01
        a8 += t02
        a9 += t10
        a10 += t11
        a11 += t12
        a12 += t20
        a13 += t21
        a14 += t22
        # S^T T (symmetric: the upper triangle).
        a15 += z * t10 - y * t20
        a16 += z * t11 - y * t21
        a17 += z * t12 - y * t22
        a18 += x * t21 - z * t01
        a19 += x * t22 - z * t02
        a20 += y * t02 - x * t12
    sums = (a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15, a16, a17, a18, a19, a20)
    # Lambda = [[sum Q, -sum T], [-sum T^T, sum S^T T]] over xi_C = [rho, phi]; upper triangles first.
    for k in range(6):
        i, j = _SYM3[k]
        out[i, j] = sums[k]
        out[3 + i, 3 + j] = sums[15 + k]
    for i in range(3):
        for j in range(3):
            out[i, 3 + j] = -sums[6 + 3 * i + j]
    for i in range(6):
        for j in range(i):
            out[i, j] = out[j, i]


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
    n_cand = P // k_poses
    lam = np.zeros((P, 6, 6))
    vis = np.zeros(P, dtype=np.int64)
    covis = np.zeros(P, dtype=np.int64)
    reach = cam[7] * corner_factor
    theta_corner = math.atan(corner_tan)
    # Depth slab and the frustum's side planes through the camera centre, inward unit normals in C.
    nl = math.hypot(cam[0], cam[2])
    nr = math.hypot(cam[0], cam[4] - cam[2])
    nt = math.hypot(cam[1], cam[3])
    nbm = math.hypot(cam[1], cam[5] - cam[3])
    planes = np.array([cam[6], cam[7], cam[0] / nl, cam[2] / nl, -cam[0] / nr, (cam[4] - cam[2]) / nr,
                       cam[1] / nt, cam[3] / nt, -cam[1] / nbm, (cam[5] - cam[3]) / nbm])
    cells = np.empty(C, dtype=np.int64)
    ccx, ccy, ccz, crad = np.empty(C), np.empty(C), np.empty(C), np.empty(C)
    keep = np.empty(C, dtype=np.bool_)
    cap = N + LANES
    lx, ly, lz = np.empty(N), np.empty(N), np.empty(N)
    flag = np.empty(N, dtype=np.bool_)
    wx, wy, wz = np.empty(cap), np.empty(cap), np.empty(cap)
    seen, real = np.empty(cap), np.ones(cap)
    for c in range(n_cand):
        p0 = c * k_poses
        n_cells = _candidate_cells(R_C_W, t_W_C, p0, k_poses, cell_center, cell_radius, reach, theta_corner, cull,
                                   cells)
        for ci in range(n_cells):
            i = cells[ci]
            ccx[ci] = cell_center[i, 0]
            ccy[ci] = cell_center[i, 1]
            ccz[ci] = cell_center[i, 2]
            crad[ci] = cell_radius[i]
        for tau in range(k_poses):
            q = p0 + tau
            R, t = R_C_W[q], t_W_C[q]
            nv = _visible_points(R, t, cam, cells, n_cells, ccx, ccy, ccz, crad, cell_start, cell_count, points,
                                 cull, planes, keep, lx, ly, lz, flag, wx, wy, wz)
            if nv == 0:
                continue
            vis[q] = nv
            covis[q] = _covisible(nb_R, nb_t, nb_cam, q, nv, wx, wy, wz, seen)
            npad = ((nv + LANES - 1) // LANES) * LANES
            for s in range(nv, npad):  # padding one metre along the optical axis: finite, and weighted 0
                wx[s] = t[0] + R[2, 0]
                wy[s] = t[1] + R[2, 1]
                wz[s] = t[2] + R[2, 2]
                seen[s] = 0.0
                real[s] = 0.0
            _accumulate(npad, R, t, wx, wy, wz, seen, real, v_C[q], w_C[q], cam, noise, lam[q])
            for s in range(nv, npad):
                real[s] = 1.0
    return lam, vis, covis


if HAVE_NUMBA:
    information_kernel = _jit()(_information_kernel)
else:  # pragma: no cover
    information_kernel = None


def _log_det_shifted(lam, epsilon):
    """``log det (Lambda + eps I)`` of each ``(P, 6, 6)`` matrix by Cholesky; NaN where it is not
    positive definite (the caller falls back to LU for those)."""
    P = lam.shape[0]
    out = np.empty(P)
    L = np.empty((6, 6))
    for q in range(P):
        total = 0.0
        for j in range(6):
            d = lam[q, j, j] + epsilon
            for k in range(j):
                d -= L[j, k] * L[j, k]
            if not d > 0.0:
                total = np.nan
                break
            L[j, j] = math.sqrt(d)
            total += math.log(d)
            for i in range(j + 1, 6):
                x = lam[q, i, j]
                for k in range(j):
                    x -= L[i, k] * L[j, k]
                L[i, j] = x / L[j, j]
        out[q] = total
    return out


log_det_shifted = _jit()(_log_det_shifted) if HAVE_NUMBA else None


def warm_up() -> float:
    """Compile (or load from the cache) the kernels of a planning step: the information kernel, the
    grid sort and the log det; returns the seconds it took (0 without numba)."""
    if not HAVE_NUMBA:
        return 0.0
    import time

    t0 = time.perf_counter()
    P = 2
    eye = np.broadcast_to(np.eye(3), (P, 3, 3)).copy()
    cam = np.array([1.0, 1.0, 0.5, 0.5, 1.0, 1.0, 0.1, 10.0])
    grid = build_grid(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 2.0]]), 1.0)
    information_kernel(eye, np.zeros((P, 3)), np.zeros((P, 3)), np.zeros((P, 3)), eye[None], np.zeros((1, P, 3)),
                       cam[None], *grid, cam, np.ones(6), 2, True, 1.5, 1.1)
    log_det_shifted(np.zeros((1, 6, 6)), 1.0)
    return time.perf_counter() - t0
