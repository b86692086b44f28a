"""The outputs of :func:`agent.alignment.align`: per-agent results, edge residuals and the union map.

Everything here is vectorised over agents and features (the union map, the planner's ``P^W``,
holds every usable feature of every agent, thousands of rows, rebuilt at every alignment):
the singly observed features of all agents are mapped through their corrected poses in one
pass, by a compiled kernel or its numpy twin, with covariance
``R Sigma_B R^T + [I, -S(p)] P [I, -S(p)]^T`` (the feature noise rotated into W plus the pose
uncertainty ``P`` moving the point by ``[I, -S(p)] delta``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from agent.alignment_jit import Backend, jit, use_kernels
from agent.alignment_types import (
    AgentAlignment,
    AgentMapInput,
    AlignmentResult,
    AlignmentStatus,
    EdgeReport,
    EdgeStatus,
    LandmarkSet,
    SolverDiagnostics,
)
from agent.geometry import se3_exp, skew


def gather(valid, tracks, name: str) -> np.ndarray:
    """Per-observation rows of ``valid[agent].<name>[feature]`` in track order."""
    stacked = np.concatenate([getattr(ag, name) for ag in valid])
    offsets = np.concatenate([[0], np.cumsum([ag.desc.shape[0] for ag in valid])])
    return stacked[offsets[tracks.obs_agent] + tracks.obs_feature]


def edge_residuals(edges: list[EdgeReport], valid, tracks, result) -> list[EdgeReport]:
    """Attach post-solve residual statistics (body-frame RMS, chi-square per dof) to accepted edges."""
    col = {ag.inp.agent: a for a, ag in enumerate(valid)}
    member = np.zeros((tracks.n_tracks, len(valid)), dtype=bool)
    member[tracks.obs_track, tracks.obs_agent] = True
    res_sq = np.sum(result.residuals_B * result.residuals_B, axis=1)
    out = []
    for e in edges:
        if e.status is not EdgeStatus.ACCEPTED:
            out.append(e)
            continue
        i, j = col[e.agents[0]], col[e.agents[1]]
        both = member[:, i] & member[:, j]  # tracks the pair shares
        sel = ((tracks.obs_agent == i) | (tracks.obs_agent == j)) & both[tracks.obs_track]
        n = int(np.count_nonzero(sel))
        rms = float(np.sqrt(res_sq[sel].sum() / n)) if n else float("nan")
        chi = float(result.chi2[sel].sum() / n / 3.0) if n else float("nan")
        out.append(EdgeReport(**{**e.__dict__, "residual_rms_m": rms, "residual_chi2_per_dof": chi}))
    return out


def agent_results(checked, inputs, valid, edges, xi, post_cov, solved, in_solve, tracks) -> list[AgentAlignment]:
    """One :class:`AgentAlignment` per input, in id order (see :class:`AlignmentStatus`)."""
    kinds: dict[str, set] = {}
    for e in edges:
        kinds.setdefault(e.agents[0], set()).add(e.status)
        kinds.setdefault(e.agents[1], set()).add(e.status)
    status_of, reason_of = [], []
    for a, ag in enumerate(valid):
        k = kinds.get(ag.inp.agent, set())
        if a in in_solve and solved:
            status, reason = AlignmentStatus.ALIGNED, ""
        elif a in in_solve:
            status, reason = AlignmentStatus.NOT_OBSERVABLE, "the joint solve failed (singular system)"
        elif k & {EdgeStatus.INCONSISTENT, EdgeStatus.CONTRADICTED}:
            status, reason = AlignmentStatus.REJECTED, "every verified edge failed the consistency gate or a cycle"
        elif EdgeStatus.DEGENERATE in k:
            status, reason = AlignmentStatus.NOT_OBSERVABLE, "shared features are degenerate (nearly collinear)"
        else:
            status = AlignmentStatus.NO_EDGE
            reason = "no other agent" if len(valid) < 2 else "no neighbour shares enough verified features"
        status_of.append(status)
        reason_of.append(reason)
    if valid:
        aligned = np.array([s is AlignmentStatus.ALIGNED for s in status_of])
        x_all = np.where(aligned[:, None], xi, 0.0)
        prior_cov = np.stack([ag.cov for ag in valid])
        T_all = se3_exp(x_all) @ np.stack([ag.T for ag in valid])
        chi2_all = np.einsum("ni,ni->n", x_all, np.linalg.solve(prior_cov, x_all[..., None])[..., 0])
    out = []
    v = 0
    for inp, c in zip(inputs, checked, strict=True):
        if isinstance(c, str):
            T = np.asarray(inp.T_W_B, dtype=float) if np.shape(inp.T_W_B) == (4, 4) else np.full((4, 4), np.nan)
            cov = np.full((6, 6), np.nan)
            out.append(AgentAlignment(inp.agent, AlignmentStatus.INVALID_INPUT, np.zeros(6), T, cov, T, cov,
                                      0.0, 0, 0, 0, c))
            continue
        a, v = v, v + 1
        ok = status_of[a] is AlignmentStatus.ALIGNED
        cov = post_cov[a] if ok else c.cov
        shared = int(np.count_nonzero(tracks.node_track[a] >= 0)) if ok else 0
        out.append(AgentAlignment(inp.agent, status_of[a], x_all[a].copy(), T_all[a], cov.copy(), c.T.copy(),
                                  c.cov.copy(), float(chi2_all[a]), int(c.desc.shape[0]), c.n_dropped, shared,
                                  reason_of[a]))
    return out


@jit()
def _map_features(R, t, P, agent, p_B, cov_B, p_W, cov_W):
    """``p_W = R p_B + t`` and ``cov_W = R cov_B R^T + G P G^T``, ``G = [I, -S(p_W)]``, per feature."""
    RC = np.empty((3, 3))
    GP = np.empty((3, 6))
    G = np.zeros((3, 6))
    G[0, 0] = G[1, 1] = G[2, 2] = 1.0
    for s in range(agent.shape[0]):
        a = agent[s]
        for i in range(3):
            p_W[s, i] = R[a, i, 0] * p_B[s, 0] + R[a, i, 1] * p_B[s, 1] + R[a, i, 2] * p_B[s, 2] + t[a, i]
        x, y, z = p_W[s, 0], p_W[s, 1], p_W[s, 2]
        G[0, 4], G[0, 5] = z, -y  # -S(p) = [[0, z, -y], [-z, 0, x], [y, -x, 0]]
        G[1, 3], G[1, 5] = -z, x
        G[2, 3], G[2, 4] = y, -x
        for i in range(3):
            for j in range(3):
                RC[i, j] = R[a, i, 0] * cov_B[s, 0, j] + R[a, i, 1] * cov_B[s, 1, j] + R[a, i, 2] * cov_B[s, 2, j]
            for j in range(6):
                acc = 0.0
                for q in range(6):
                    acc += G[i, q] * P[a, q, j]
                GP[i, j] = acc
        for i in range(3):
            for j in range(3):
                acc = RC[i, 0] * R[a, j, 0] + RC[i, 1] * R[a, j, 1] + RC[i, 2] * R[a, j, 2]
                for q in range(6):
                    acc += GP[i, q] * G[j, q]
                cov_W[s, i, j] = acc


def map_features(R, t, P, agent, p_B, cov_B, backend: Backend = Backend.COMPILED):
    """Features ``p_B (S, 3)``, ``cov_B (S, 3, 3)`` of agents ``agent (S,)`` mapped into W through
    ``R (N, 3, 3)``, ``t (N, 3)`` with pose covariances ``P (N, 6, 6)``. ``-> p_W, cov_W``."""
    S = agent.shape[0]
    if use_kernels(backend):
        p_W, cov_W = np.empty((S, 3)), np.empty((S, 3, 3))
        f64 = np.ascontiguousarray
        _map_features(f64(R), f64(t), f64(P), f64(agent, dtype=np.int64), f64(p_B), f64(cov_B), p_W, cov_W)
        return p_W, cov_W
    Rs = R[agent]
    p_W = np.einsum("sij,sj->si", Rs, p_B) + t[agent]
    G = np.concatenate([np.broadcast_to(np.eye(3), (S, 3, 3)), -skew(p_W)], axis=2)
    cov_W = Rs @ cov_B @ np.swapaxes(Rs, 1, 2) + G @ P[agent] @ np.swapaxes(G, 1, 2)
    return p_W, cov_W


def union_map(valid, inputs, tracks, result, xi, post_cov, backend: Backend = Backend.COMPILED):
    """Fused landmarks (when solved) followed by every other usable feature, mapped into W.

    Returns ``(union, n_fused)``; rows of the singles are grouped by agent in id order.
    """
    columns = tuple(inp.agent for inp in inputs)
    col_of = {ag.inp.agent: columns.index(ag.inp.agent) for ag in valid}
    A = len(columns)
    pts, covs, fidx, lids = [], [], [], []
    n_fused = 0
    if result is not None:
        K = tracks.n_tracks
        n_fused = K
        fi = np.full((K, A), -1, dtype=np.int64)
        col_lut = np.array([col_of[ag.inp.agent] for ag in valid], dtype=np.int64)
        fi[tracks.obs_track, col_lut[tracks.obs_agent]] = gather(valid, tracks, "index")
        pts.append(result.landmarks_W)
        covs.append(result.landmark_cov)
        fidx.append(fi)
        lids.append(fused_ids(valid, tracks, K))
    if valid:
        single = [tracks.node_track[a] < 0 if result is not None else np.ones(ag.desc.shape[0], dtype=bool)
                  for a, ag in enumerate(valid)]
        counts = [int(np.count_nonzero(s)) for s in single]
        agent = np.repeat(np.arange(len(valid)), counts)
        T = se3_exp(xi) @ np.stack([ag.T for ag in valid])
        p, cov = map_features(T[:, :3, :3], T[:, :3, 3], post_cov, agent,
                              np.concatenate([ag.p_B[s] for ag, s in zip(valid, single, strict=True)]),
                              np.concatenate([ag.cov_B[s] for ag, s in zip(valid, single, strict=True)]), backend)
        fi = np.full((p.shape[0], A), -1, dtype=np.int64)
        fi[np.arange(p.shape[0]), np.array([col_of[ag.inp.agent] for ag in valid], dtype=np.int64)[agent]] = (
            np.concatenate([ag.index[s] for ag, s in zip(valid, single, strict=True)]))
        pts.append(p)
        covs.append(cov)
        fidx.append(fi)
        lids.append(np.concatenate([ag.ids[s] if ag.ids is not None else np.full(n, -1, dtype=np.int64)
                                    for ag, s, n in zip(valid, single, counts, strict=True)]))
    if not pts:
        union = LandmarkSet(columns, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, A), dtype=np.int64),
                            np.zeros(0, dtype=np.int64))
    else:
        union = LandmarkSet(columns, np.concatenate(pts), np.concatenate(covs), np.concatenate(fidx),
                            np.concatenate(lids))
    for arr in (union.points_W, union.cov_W, union.feature_index, union.landmark_ids):
        arr.flags.writeable = False
    return union, n_fused


def fused_ids(valid, tracks, K: int) -> np.ndarray:
    """True landmark id of each track if all observers carry the same one; -2 if they disagree, -1 unknown."""
    obs_ids = np.full(tracks.obs_agent.size, -1, dtype=np.int64)
    known = np.zeros(tracks.obs_agent.size, dtype=bool)
    for a, ag in enumerate(valid):
        sel = tracks.obs_agent == a
        if ag.ids is not None and np.any(sel):
            obs_ids[sel] = ag.ids[tracks.obs_feature[sel]]
            known[sel] = True
    out = np.full(K, -1, dtype=np.int64)
    if not np.any(known):
        return out
    big = np.iinfo(np.int64).max
    lo = np.full(K, big)
    hi = np.full(K, -big)
    np.minimum.at(lo, tracks.obs_track[known], obs_ids[known])
    np.maximum.at(hi, tracks.obs_track[known], obs_ids[known])
    has = lo != big
    out[has] = np.where(lo[has] == hi[has], lo[has], -2)
    return out


def fallback_result(maps, error: str) -> AlignmentResult:
    """A result that corrects nothing, for an unexpected internal failure."""
    agents = []
    ids = []
    for m in maps if isinstance(maps, Sequence) else []:
        if isinstance(m, AgentMapInput) and isinstance(m.agent, str) and m.agent not in ids:
            ids.append(m.agent)
    for agent_id in sorted(ids):
        nan4, nan6 = np.full((4, 4), np.nan), np.full((6, 6), np.nan)
        agents.append(AgentAlignment(agent_id, AlignmentStatus.NOT_OBSERVABLE, np.zeros(6), nan4, nan6, nan4, nan6,
                                     0.0, 0, 0, 0, f"internal error: {error}"))
    A = len(agents)
    union = LandmarkSet(tuple(sorted(ids)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, A), dtype=np.int64),
                        np.zeros(0, dtype=np.int64))
    return AlignmentResult(tuple(agents), (), union, 0, SolverDiagnostics(None, 0, 0.0, 0.0, 0, 0, 0, 0), error)
