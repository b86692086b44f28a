"""Checking the inputs of :func:`agent.alignment.align`: each map, its features, and the order of maps.

An unusable map (non-finite or non-rigid pose, a translation beyond 1e9 m, an invalid pose
covariance, wrong shapes) gives a reason string instead of a :class:`CheckedAgent`; unusable
features (non-finite position or covariance, a coordinate beyond 1e6 m, a covariance that is
not positive definite after the floor) are dropped and counted. The feature check is one pass
over the features (a compiled kernel, or its numpy twin with LAPACK eigenvalues); it also gives
each covariance's largest eigenvalue, which RANSAC uses as an isotropic bound (rotation
invariant, so the same in the body frame and in W). Frozen (message) arrays are copied once,
so the kernels always see the writable arrays they were compiled (and warmed up) for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.alignment_jit import Backend, jit, use_kernels
from agent.alignment_types import AgentMapInput, AlignmentConfig
from agent.descriptors import DESCRIPTOR_BYTES

_RIGID_TOLERANCE = 1e-6
# Bounds that keep every position in W far below the spatial grid's limits: no camera measures
# a feature 1000 km away, and W is local (ENU around the launch site).
MAX_FEATURE_RANGE_M = 1e6
MAX_TRANSLATION_M = 1e9


def _writable(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    return a if a.flags.writeable else a.copy()


@jit()
def _check_features(p, C, floor2, out_C, lmax, ok):
    """Symmetrise and floor each covariance into ``out_C``; ``ok``: finite and positive definite
    (Sylvester's criterion); ``lmax``: the largest eigenvalue (closed form for symmetric 3x3)."""
    for k in range(p.shape[0]):
        finite = np.isfinite(p[k, 0]) and np.isfinite(p[k, 1]) and np.isfinite(p[k, 2])
        for i in range(3):
            for j in range(3):
                finite = finite and np.isfinite(C[k, i, j])
        a, d, f = C[k, 0, 0] + floor2, C[k, 1, 1] + floor2, C[k, 2, 2] + floor2
        b, c, e = 0.5 * (C[k, 0, 1] + C[k, 1, 0]), 0.5 * (C[k, 0, 2] + C[k, 2, 0]), 0.5 * (C[k, 1, 2] + C[k, 2, 1])
        out_C[k, 0, 0], out_C[k, 0, 1], out_C[k, 0, 2] = a, b, c
        out_C[k, 1, 0], out_C[k, 1, 1], out_C[k, 1, 2] = b, d, e
        out_C[k, 2, 0], out_C[k, 2, 1], out_C[k, 2, 2] = c, e, f
        det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
        ok[k] = finite and a > 0 and a * d - b * b > 0 and det > 0
        lmax[k] = 0.0
        if not ok[k]:
            continue
        # Smith (1961): eigenvalues of a symmetric 3x3 from the trace, the deviator and an angle.
        q = (a + d + f) / 3.0
        p1 = b * b + c * c + e * e
        top = max(a, d, f)  # a lower bound of the largest eigenvalue (guards rounding)
        if p1 == 0.0:
            lmax[k] = top
            continue
        p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1
        pp = math.sqrt(p2 / 6.0)
        ba, bd, bf, bb, bc, be = (a - q) / pp, (d - q) / pp, (f - q) / pp, b / pp, c / pp, e / pp
        r = 0.5 * (ba * (bd * bf - be * be) - bb * (bb * bf - bc * be) + bc * (bb * be - bc * bd))
        phi = math.acos(min(1.0, max(-1.0, r))) / 3.0
        lmax[k] = max(top, q + 2.0 * pp * math.cos(phi))


def check_features(p: np.ndarray, C: np.ndarray, floor2: float, backend: Backend = Backend.COMPILED):
    """``(cov (m, 3, 3), lmax (m,), ok (m,) bool)`` for features ``p (m, 3)``, ``C (m, 3, 3)``.

    ``cov = sym(C) + floor2 I``; ``ok``: finite and positive definite; ``lmax``: the largest
    eigenvalue of ``cov`` (0 where not ok).
    """
    m = p.shape[0]
    if use_kernels(backend):
        out, lmax, ok = np.empty((m, 3, 3)), np.empty(m), np.empty(m, dtype=bool)
        _check_features(np.ascontiguousarray(p), np.ascontiguousarray(C), float(floor2), out, lmax, ok)
        return out, lmax, ok
    out = 0.5 * (C + np.swapaxes(C, 1, 2)) + floor2 * np.eye(3)
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(out), axis=(1, 2))
    lmax = np.zeros(m)
    if np.any(ok):
        eig = np.linalg.eigvalsh(out[ok])
        lmax[ok] = eig[:, -1]
        ok[ok] = eig[:, 0] > 0
    return out, lmax, ok


@dataclass
class CheckedAgent:
    """A checked input: arrays restricted to its usable features."""

    inp: AgentMapInput
    T: np.ndarray
    cov: np.ndarray  # floored prior covariance
    desc: np.ndarray
    p_B: np.ndarray
    cov_B: np.ndarray  # floored
    ids: np.ndarray | None
    index: np.ndarray  # original feature index of each kept feature
    n_dropped: int
    lmax: np.ndarray  # largest eigenvalue of each feature's covariance (rotation invariant: the same in W)
    p_W: np.ndarray | None = None  # features mapped into W through the current estimate
    box: tuple[list[float], list[float]] | None = None  # their bounding box (None without features)


def check_input(inp: AgentMapInput, cfg: AlignmentConfig) -> CheckedAgent | str:
    """Validate one input; return the checked agent or the reason it is unusable."""
    try:
        T = np.asarray(inp.T_W_B, dtype=float)
        cov = np.asarray(inp.pose_cov, dtype=float)
        desc = np.asarray(inp.descriptors)
        p = np.asarray(inp.points_B, dtype=float)
        C = np.asarray(inp.point_cov_B, dtype=float)
    except (TypeError, ValueError) as err:
        return f"arrays not numeric ({err})"
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return "T_W_B is not a finite 4x4 transform"
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOLERANCE or abs(np.linalg.det(R) - 1) > _RIGID_TOLERANCE:
        return "T_W_B rotation is not orthonormal"
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        return "pose_cov is not a finite 6x6 matrix"
    floor = np.diag([cfg.pose_sigma_floor_m**2] * 3 + [cfg.pose_sigma_floor_rad**2] * 3)
    cov = 0.5 * (cov + cov.T) + floor
    if np.linalg.eigvalsh(cov).min() <= 0:
        return "pose_cov is not positive semi-definite"
    m = desc.shape[0] if desc.ndim == 2 else -1
    if desc.dtype != np.uint8 or desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES:
        return f"descriptors must be (m, {DESCRIPTOR_BYTES}) uint8"
    if p.shape != (m, 3) or C.shape != (m, 3, 3):
        return "points_B / point_cov_B do not match the descriptors' feature count"
    ids = None
    if inp.landmark_ids is not None:
        ids = np.asarray(inp.landmark_ids)
        if ids.shape != (m,) or ids.dtype.kind not in "iu":
            return "landmark_ids must be (m,) integers"
        ids = ids.astype(np.int64)
    if np.abs(T[:3, 3]).max() > MAX_TRANSLATION_M:
        return f"T_W_B translation is beyond {MAX_TRANSLATION_M:g} m"
    # Writable, contiguous copies of frozen (message) arrays: the kernels are compiled for
    # writable arrays, and a read-only one would make numba compile a second version in flight.
    desc, p, C = _writable(desc), _writable(p), _writable(C)
    C, lmax, ok = check_features(p, C, cfg.point_sigma_floor_m**2, cfg.backend)
    ok &= np.abs(p).max(axis=1, initial=0.0) <= MAX_FEATURE_RANGE_M
    keep = np.flatnonzero(ok)
    if keep.size == m:  # the usual case: nothing to drop, no copies
        return CheckedAgent(inp=inp, T=T, cov=cov, desc=np.ascontiguousarray(desc), p_B=p, cov_B=C, ids=ids,
                            index=keep, n_dropped=0, lmax=lmax)
    return CheckedAgent(inp=inp, T=T, cov=cov, desc=np.ascontiguousarray(desc[keep]), p_B=p[keep], cov_B=C[keep],
                        ids=None if ids is None else ids[keep], index=keep, n_dropped=int(m - keep.size),
                        lmax=lmax[keep])


def order_inputs(maps: Sequence[AgentMapInput]) -> tuple[list[AgentMapInput], dict[str, str]]:
    """Sort by id; of several maps with one id keep the newest ``(seq, stamp_ns)``.

    Returns the kept inputs and, for ids that cannot be resolved (not a string, or exact
    duplicates), the reason.
    """
    bad: dict[str, str] = {}
    by_id: dict[str, list[AgentMapInput]] = {}
    for m in maps:
        if not isinstance(m, AgentMapInput) or not isinstance(m.agent, str) or not m.agent:
            continue
        by_id.setdefault(m.agent, []).append(m)
    kept = []
    for agent_id in sorted(by_id):
        group = sorted(by_id[agent_id], key=lambda m: (int(m.seq), int(m.stamp_ns)))
        if len(group) > 1 and (group[-1].seq, group[-1].stamp_ns) == (group[-2].seq, group[-2].stamp_ns):
            bad[agent_id] = "several maps with the same id, seq and stamp"
        kept.append(group[-1])
    return kept, bad
