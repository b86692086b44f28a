"""Feature-map frame alignment (paper Section IV-A): ``align(maps, config) -> AlignmentResult``.

Pipeline, per call (the agent runtime calls it every communication step, 0.1 s):

1. Check and order the inputs by agent id; an unusable map is ``INVALID_INPUT``, unusable
   features (non-finite, invalid covariance) are dropped and counted.
2. For every pair: descriptor matching, then RANSAC verification of the matched points
   mapped into W through each agent's current estimate (:mod:`agent.matching`), then the
   consistency gate on the relative correction RANSAC found (:class:`GateConfig`).
3. Accepted pairs' inliers are merged into tracks (:mod:`agent.tracks`).
4. One joint solve over the agents with accepted edges (:mod:`agent.alignment_solver`).
5. Outputs: corrections and marginal covariances, fused landmarks, singly observed features
   mapped through the corrected poses, and their union with provenance.

Determinism: the result depends only on the set of inputs and the config, not on their
order (agents are sorted by id, duplicates resolved by ``(seq, stamp_ns)``) nor on the
process: the only randomness, RANSAC, uses a generator seeded by :func:`pair_seed`. So two
agents holding the same maps compute the same consensus.

``align`` never raises: bad inputs give a per-agent status with a reason, and an unexpected
internal failure is caught and reported in ``AlignmentResult.error``.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.alignment_solver import AlignmentProblem, SolverStatus, solve_alignment
from agent.alignment_types import (
    AgentAlignment,
    AgentMapInput,
    AlignmentConfig,
    AlignmentResult,
    AlignmentStatus,
    EdgeReport,
    EdgeStatus,
    LandmarkSet,
    SolverDiagnostics,
)
from agent.descriptors import DESCRIPTOR_BYTES
from agent.geometry import se3_exp, se3_log, skew
from agent.matching import VerificationStatus, verify_rigid
from agent.spatial_matching import match_pair
from agent.tracks import PairMatches, build_tracks

_RIGID_TOLERANCE = 1e-6
_VERIFY_TO_EDGE = {
    VerificationStatus.TOO_FEW_MATCHES: EdgeStatus.TOO_FEW_MATCHES,
    VerificationStatus.TOO_FEW_INLIERS: EdgeStatus.TOO_FEW_INLIERS,
    VerificationStatus.DEGENERATE: EdgeStatus.DEGENERATE,
}


def pair_seed(seed: int, agent_a: str, agent_b: str) -> np.random.SeedSequence:
    """RANSAC seed of the pair (a, b), a < b: the config seed and CRC-32s of the two ids.

    CRC-32 (unlike Python's ``hash``) is the same in every process and on every machine.
    """
    return np.random.SeedSequence([seed, zlib.crc32(agent_a.encode()), zlib.crc32(agent_b.encode())])


@dataclass
class _Agent:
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
    p_W: np.ndarray | None = None
    cov_W: np.ndarray | None = None


def _check(inp: AgentMapInput, cfg: AlignmentConfig) -> _Agent | str:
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
    C = 0.5 * (C + np.swapaxes(C, 1, 2)) + cfg.point_sigma_floor_m**2 * np.eye(3)
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(C), axis=(1, 2))
    if np.any(ok):
        ok[ok] = np.linalg.eigvalsh(C[ok])[:, 0] > 0
    keep = np.flatnonzero(ok)
    return _Agent(inp=inp, T=T, cov=cov, desc=np.ascontiguousarray(desc[keep]), p_B=p[keep], cov_B=C[keep],
                  ids=None if ids is None else ids[keep], index=keep, n_dropped=int(m - keep.size))


def _order_inputs(maps: Sequence[AgentMapInput]) -> tuple[list[AgentMapInput], dict[str, str]]:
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


def _gate(T_ab: np.ndarray, fit_cov: np.ndarray, a: _Agent, b: _Agent, centroid: np.ndarray, cfg: AlignmentConfig):
    """Size of the relative correction and its chi-square against the two priors."""
    delta = se3_log(T_ab)
    shift = float(np.linalg.norm(T_ab[:3, :3] @ centroid + T_ab[:3, 3] - centroid))
    angle = float(np.linalg.norm(delta[3:]))
    try:
        chi2 = float(delta @ np.linalg.solve(a.cov + b.cov + fit_cov, delta))
    except np.linalg.LinAlgError:
        chi2 = float("inf")
    g = cfg.gate
    ok = shift <= g.max_correction_m and angle <= g.max_correction_rad
    if g.chi2_threshold is not None:
        ok = ok and chi2 <= g.chi2_threshold
    return ok, shift, angle, chi2


def _examine_pair(a: _Agent, b: _Agent, cfg: AlignmentConfig):
    """Match, verify and gate one pair. Returns the edge report and the verified matches (or None)."""
    ids = (a.inp.agent, b.inp.agent)
    nan = float("nan")
    gm = match_pair(a.desc, a.p_W, b.desc, b.p_W, cfg.spatial_gate, cfg.matching, cfg.backend)
    matches = gm.matches
    n = len(matches)
    extra = {"n_candidates": gm.n_candidates, "ungated": gm.ungated}
    if not gm.overlap and not gm.ungated:
        return EdgeReport(ids, EdgeStatus.NO_OVERLAP, 0, 0, nan, nan, nan, nan, **extra), None
    if n < cfg.verification.min_inliers:
        return EdgeReport(ids, EdgeStatus.TOO_FEW_MATCHES, n, 0, nan, nan, nan, nan, **extra), None
    rng = np.random.default_rng(pair_seed(cfg.seed, *ids))
    ver = verify_rigid(a.p_W[matches.idx_a], b.p_W[matches.idx_b], a.cov_W[matches.idx_a],
                       b.cov_W[matches.idx_b], cfg.verification, rng)
    if ver.status is not VerificationStatus.OK:
        return EdgeReport(ids, _VERIFY_TO_EDGE[ver.status], n, 0, nan, nan, nan, nan, **extra), None
    T_ab = np.eye(4)
    T_ab[:3, :3], T_ab[:3, 3] = ver.R_ab, ver.t_ab
    centroid = b.p_W[matches.idx_b[ver.inliers]].mean(axis=0)
    ok, shift, angle, chi2 = _gate(T_ab, ver.fit_cov, a, b, centroid, cfg)
    status = EdgeStatus.ACCEPTED if ok else EdgeStatus.INCONSISTENT
    report = EdgeReport(ids, status, n, ver.n_inliers, ver.rms_m, shift, angle, chi2, **extra)
    if not ok:
        return report, None
    return report, (matches.idx_a[ver.inliers], matches.idx_b[ver.inliers])


def align(maps: Sequence[AgentMapInput], config: AlignmentConfig | None = None) -> AlignmentResult:
    """Align the agents' maps into one consensus frame. Never raises (see the module docstring)."""
    cfg = config or AlignmentConfig()
    try:
        return _align(maps, cfg)
    except Exception as err:  # a flight-critical loop must get a result, not a traceback
        return _fallback(maps, cfg, f"{type(err).__name__}: {err}")


def _align(maps: Sequence[AgentMapInput], cfg: AlignmentConfig) -> AlignmentResult:
    inputs, bad = _order_inputs(list(maps))
    checked: list[_Agent | str] = []
    for inp in inputs:
        checked.append(bad.get(inp.agent) or _check(inp, cfg))
    valid = [c for c in checked if isinstance(c, _Agent)]
    for ag in valid:
        R, t = ag.T[:3, :3], ag.T[:3, 3]
        ag.p_W = ag.p_B @ R.T + t
        ag.cov_W = R @ ag.cov_B @ R.T

    edges: list[EdgeReport] = []
    accepted: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    for i in range(len(valid)):
        for j in range(i + 1, len(valid)):
            report, verified = _examine_pair(valid[i], valid[j], cfg)
            edges.append(report)
            if verified is not None:
                accepted.append((i, j, *verified))

    tracks = build_tracks([ag.desc.shape[0] for ag in valid], [PairMatches(i, j, fa, fb) for i, j, fa, fb in accepted])
    in_solve = sorted({i for i, _, _, _ in accepted} | {j for _, j, _, _ in accepted})
    solve_index = {a: s for s, a in enumerate(in_solve)}
    lut = np.full(len(valid), -1, dtype=np.int64)  # valid-agent index -> solve index
    lut[in_solve] = np.arange(len(in_solve))

    xi = np.zeros((len(valid), 6))
    post_cov = np.stack([ag.cov for ag in valid]) if valid else np.zeros((0, 6, 6))
    solved = False
    diag = SolverDiagnostics(None, 0, 0.0, 0.0, 0, 0, 0, tracks.n_conflicts)
    result = None
    if in_solve and tracks.n_tracks:
        prob = AlignmentProblem(
            T_W_B=np.stack([valid[a].T for a in in_solve]),
            prior_info=np.linalg.inv(np.stack([valid[a].cov for a in in_solve])),
            obs_agent=lut[tracks.obs_agent],
            obs_landmark=tracks.obs_track,
            obs_p_B=_gather(valid, tracks, "p_B"),
            obs_info=np.linalg.inv(_gather(valid, tracks, "cov_B")),
            n_landmarks=tracks.n_tracks,
        )
        result = solve_alignment(prob, cfg.solver)
        diag = SolverDiagnostics(result.status, result.iterations, result.initial_cost, result.final_cost,
                                 len(in_solve), tracks.n_tracks, int(tracks.obs_agent.size), tracks.n_conflicts)
        solved = result.status is not SolverStatus.NUMERICAL_FAILURE
        if solved:
            for s, a in enumerate(in_solve):
                xi[a] = result.xi[s]
                post_cov[a] = result.pose_cov[s]
            edges = _edge_residuals(edges, valid, tracks, result, solve_index)

    agents_out = _agent_results(checked, inputs, valid, edges, xi, post_cov, solved, set(in_solve), tracks)
    union, n_fused = _union_map(valid, inputs, tracks, result if solved else None, xi, post_cov)
    return AlignmentResult(agents=tuple(agents_out), edges=tuple(edges), union=union, n_fused=n_fused, solver=diag)


def _gather(valid: list[_Agent], tracks, name: str) -> np.ndarray:
    """Per-observation rows of ``valid[agent].<name>[feature]`` in track order."""
    stacked = np.concatenate([getattr(ag, name) for ag in valid])
    offsets = np.concatenate([[0], np.cumsum([ag.desc.shape[0] for ag in valid])])
    return stacked[offsets[tracks.obs_agent] + tracks.obs_feature]


def _edge_residuals(edges, valid, tracks, result, solve_index) -> list[EdgeReport]:
    """Attach post-solve residual statistics to each accepted edge."""
    ids = [ag.inp.agent for ag in valid]
    K = tracks.n_tracks
    member = np.zeros((K, len(valid)), dtype=bool)
    member[tracks.obs_track, tracks.obs_agent] = True
    res_norm = np.linalg.norm(result.residuals_B, axis=1)
    out = []
    for e in edges:
        if e.status is not EdgeStatus.ACCEPTED:
            out.append(e)
            continue
        i, j = ids.index(e.agents[0]), ids.index(e.agents[1])
        sel = np.isin(tracks.obs_agent, [i, j]) & member[tracks.obs_track, i] & member[tracks.obs_track, j]
        rms = float(np.sqrt(np.mean(res_norm[sel] ** 2))) if np.any(sel) else float("nan")
        chi = float(np.mean(result.chi2[sel]) / 3.0) if np.any(sel) else float("nan")
        out.append(EdgeReport(**{**e.__dict__, "residual_rms_m": rms, "residual_chi2_per_dof": chi}))
    return out


def _agent_results(checked, inputs, valid, edges, xi, post_cov, solved, in_solve, tracks) -> list[AgentAlignment]:
    out = []
    v = 0
    for inp, c in zip(inputs, checked, strict=True):
        if isinstance(c, str):
            T = np.asarray(inp.T_W_B, dtype=float) if np.shape(inp.T_W_B) == (4, 4) else np.full((4, 4), np.nan)
            cov = np.full((6, 6), np.nan)
            out.append(AgentAlignment(inp.agent, AlignmentStatus.INVALID_INPUT, np.zeros(6), T, cov, T, cov,
                                      0.0, 0, 0, 0, c))
            continue
        a = v
        v += 1
        mine = [e for e in edges if inp.agent in e.agents]
        kinds = {e.status for e in mine}
        if a in in_solve and solved:
            status, reason = AlignmentStatus.ALIGNED, ""
        elif a in in_solve:
            status, reason = AlignmentStatus.NOT_OBSERVABLE, "the joint solve failed (singular system)"
        elif EdgeStatus.INCONSISTENT in kinds:
            status, reason = AlignmentStatus.REJECTED, "every verified edge failed the consistency gate"
        elif EdgeStatus.DEGENERATE in kinds:
            status, reason = AlignmentStatus.NOT_OBSERVABLE, "shared features are degenerate (nearly collinear)"
        else:
            status = AlignmentStatus.NO_EDGE
            reason = "no other agent" if len(valid) < 2 else "no neighbour shares enough verified features"
        x = xi[a] if status is AlignmentStatus.ALIGNED else np.zeros(6)
        T = se3_exp(x) @ c.T
        cov = post_cov[a] if status is AlignmentStatus.ALIGNED else c.cov
        chi2 = float(x @ np.linalg.solve(c.cov, x))
        shared = int(np.count_nonzero(tracks.node_track[a] >= 0)) if status is AlignmentStatus.ALIGNED else 0
        out.append(AgentAlignment(inp.agent, status, x.copy(), T, cov.copy(), c.T.copy(), c.cov.copy(), chi2,
                                  int(c.desc.shape[0]), c.n_dropped, shared, reason))
    return out


def _union_map(valid, inputs, tracks, result, xi, post_cov) -> tuple[LandmarkSet, int]:
    """Fused landmarks (when solved) followed by every other usable feature, mapped into W."""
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
        fi[tracks.obs_track, col_lut[tracks.obs_agent]] = _gather(valid, tracks, "index")
        pts.append(result.landmarks_W)
        covs.append(result.landmark_cov)
        fidx.append(fi)
        lids.append(_fused_ids(valid, tracks, K))
    for a, ag in enumerate(valid):
        single = tracks.node_track[a] < 0 if result is not None else np.ones(ag.desc.shape[0], dtype=bool)
        T = se3_exp(xi[a]) @ ag.T
        R, t = T[:3, :3], T[:3, 3]
        p = ag.p_B[single] @ R.T + t
        # Feature noise rotated into W plus the pose uncertainty moving the point by [I, -S(p)] delta.
        Jp = np.concatenate([np.broadcast_to(np.eye(3), (p.shape[0], 3, 3)), -skew(p)], axis=2)
        cov = R @ ag.cov_B[single] @ R.T + Jp @ post_cov[a] @ np.swapaxes(Jp, 1, 2)
        fi = np.full((p.shape[0], A), -1, dtype=np.int64)
        fi[:, col_of[ag.inp.agent]] = ag.index[single]
        pts.append(p)
        covs.append(cov)
        fidx.append(fi)
        lids.append(ag.ids[single] if ag.ids is not None else np.full(p.shape[0], -1, dtype=np.int64))
    if not pts:
        union = LandmarkSet(columns, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, A), dtype=np.int64),
                            np.zeros(0, dtype=np.int64))
    else:
        union = LandmarkSet(columns, np.concatenate(pts), np.concatenate(covs), np.concatenate(fidx),
                            np.concatenate(lids))
    for arr in (union.points_W, union.cov_W, union.feature_index, union.landmark_ids):
        arr.flags.writeable = False
    return union, n_fused


def _fused_ids(valid, tracks, K: int) -> np.ndarray:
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


def _fallback(maps, cfg: AlignmentConfig, error: str) -> AlignmentResult:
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
    union = LandmarkSet(tuple(ids), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, A), dtype=np.int64),
                        np.zeros(0, dtype=np.int64))
    return AlignmentResult(tuple(agents), (), union, 0, SolverDiagnostics(None, 0, 0.0, 0.0, 0, 0, 0, 0), error)
