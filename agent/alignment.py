"""Feature-map frame alignment (paper Section IV-A): ``align(maps, config) -> AlignmentResult``.

Pipeline, per call (the agent runtime calls it every communication step, 0.1 s):

1. Check and order the inputs by agent id; an unusable map is ``INVALID_INPUT``, unusable
   features (non-finite, invalid covariance) are dropped and counted.
2. For every pair: descriptor matching among the spatially plausible pairs of features
   (:mod:`agent.spatial_matching`: a sorted grid, pairs whose maps do not come within the
   gate are skipped, an out-of-gate probe falls back to ungated matching for maps that are far
   off), then RANSAC verification of the matched points mapped into W through each agent's
   current estimate (:mod:`agent.matching`), then the consistency gate on the relative
   corrections RANSAC found (:class:`GateConfig`, all pairs at once), and the cycle check:
   a triangle of verified pairs that does not close suspects its two weaker pairs, and a
   suspect that no closing triangle confirms is contradicted (:mod:`agent.alignment_cycles`).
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

Speed: the inner loops run as compiled kernels with numpy twins (``AlignmentConfig.backend``;
see :mod:`agent.alignment_jit`); :func:`warm_up` compiles or loads them before flight.
"""

from __future__ import annotations

import dataclasses
import time
import zlib
from collections.abc import Sequence

import numpy as np

from agent.alignment_cycles import VerifiedPair, contradicted_pairs, mahalanobis_sq
from agent.alignment_inputs import CheckedAgent, check_input, order_inputs
from agent.alignment_jit import Backend, use_kernels
from agent.alignment_kernel_ops import warm_up_solver
from agent.alignment_outputs import agent_results, edge_residuals, fallback_result, gather, union_map
from agent.alignment_solver import (
    AlignmentProblem,
    RobustLoss,
    SolverConfig,
    SolverStatus,
    solve_alignment,
    symmetric3_inverse,
)
from agent.alignment_types import (
    AgentMapInput,
    AlignmentConfig,
    AlignmentResult,
    EdgeReport,
    EdgeStatus,
    SolverDiagnostics,
)
from agent.geometry import make_transform, rot_z, se3_log
from agent.matching import VerificationStatus, verify_rigid
from agent.spatial_matching import SpatialGateConfig, bounding_box, match_pair, warm_up_matching
from agent.tracks import PairMatches, build_tracks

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


def _gate(pending: list, valid: list[CheckedAgent], cfg: AlignmentConfig) -> list[tuple[bool, float, float, float]]:
    """Size of each verified pair's relative correction and its chi-square against the two priors.

    ``pending``: ``(i, j, verification, centroid of b's inliers)`` per verified pair; all pairs at once (one
    batched SE(3) log and solve instead of one per pair).
    """
    if not pending:
        return []
    P = len(pending)
    T = np.zeros((P, 4, 4))
    T[:, 3, 3] = 1.0
    C = np.empty((P, 6, 6))
    centroid = np.empty((P, 3))
    for q, (i, j, ver, c) in enumerate(pending):
        T[q, :3, :3], T[q, :3, 3] = ver.R_ab, ver.t_ab
        C[q] = valid[i].cov + valid[j].cov + ver.fit_cov
        centroid[q] = c
    delta = se3_log(T)
    moved = np.einsum("pij,pj->pi", T[:, :3, :3], centroid) + T[:, :3, 3] - centroid
    shift = np.sqrt(np.sum(moved * moved, axis=1))
    angle = np.sqrt(np.sum(delta[:, 3:] * delta[:, 3:], axis=1))
    chi2 = mahalanobis_sq(C, delta)
    g = cfg.gate
    ok = (shift <= g.max_correction_m) & (angle <= g.max_correction_rad)
    if g.chi2_threshold is not None:
        ok &= chi2 <= g.chi2_threshold
    return [(bool(ok[q]), float(shift[q]), float(angle[q]), float(chi2[q])) for q in range(P)]


def _match_and_verify(a: CheckedAgent, b: CheckedAgent, cfg: AlignmentConfig):
    """Match and verify one pair: ``(report, None)`` if it failed, else ``(partial report, (ver, matches, centroids))``.

    The partial report still needs the gate (:func:`_gate`).
    """
    ids = (a.inp.agent, b.inp.agent)
    nan = float("nan")
    gm = match_pair(a.desc, a.p_W, b.desc, b.p_W, cfg.spatial_gate, cfg.matching, cfg.backend,
                    box_a=a.box, box_b=b.box)
    matches = gm.matches
    n = len(matches)
    report = EdgeReport(ids, EdgeStatus.TOO_FEW_MATCHES, n, 0, nan, nan, nan, nan, n_candidates=gm.n_candidates,
                        ungated=gm.ungated)
    if not gm.overlap and not gm.ungated:
        return dataclasses.replace(report, status=EdgeStatus.NO_OVERLAP), None
    if n < cfg.verification.min_inliers:
        return report, None
    rng = np.random.default_rng(pair_seed(cfg.seed, *ids))
    ia, ib = matches.idx_a, matches.idx_b
    Ra, Rb = a.T[:3, :3], b.T[:3, :3]
    ver = verify_rigid(a.p_W[ia], b.p_W[ib], Ra @ a.cov_B[ia] @ Ra.T, Rb @ b.cov_B[ib] @ Rb.T, cfg.verification,
                       rng, lmax_a=a.lmax[ia], lmax_b=b.lmax[ib], backend=cfg.backend)
    if ver.status is not VerificationStatus.OK:
        return dataclasses.replace(report, status=_VERIFY_TO_EDGE[ver.status]), None
    centroids = (a.p_W[ia[ver.inliers]].mean(axis=0), b.p_W[ib[ver.inliers]].mean(axis=0))
    return dataclasses.replace(report, n_inliers=ver.n_inliers, inlier_rms_m=ver.rms_m), (ver, matches, centroids)


def align(maps: Sequence[AgentMapInput], config: AlignmentConfig | None = None) -> AlignmentResult:
    """Align the agents' maps into one consensus frame. Never raises (see the module docstring)."""
    cfg = config or AlignmentConfig()
    try:
        return _align(maps, cfg)
    except Exception as err:  # a flight-critical loop must get a result, not a traceback
        return fallback_result(maps, f"{type(err).__name__}: {err}")


def _align(maps: Sequence[AgentMapInput], cfg: AlignmentConfig) -> AlignmentResult:
    inputs, bad = order_inputs(list(maps))
    checked: list[CheckedAgent | str] = []
    for inp in inputs:
        checked.append(bad.get(inp.agent) or check_input(inp, cfg))
    valid = [c for c in checked if isinstance(c, CheckedAgent)]
    for ag in valid:
        R, t = ag.T[:3, :3], ag.T[:3, 3]
        ag.p_W = ag.p_B @ R.T + t
        ag.box = bounding_box(ag.p_W)

    edges: list[EdgeReport] = []
    pending = []  # (edge index, i, j, verification, matches, (centroid of a's inliers, of b's)) of verified pairs
    for i in range(len(valid)):
        for j in range(i + 1, len(valid)):
            report, verified = _match_and_verify(valid[i], valid[j], cfg)
            if verified is not None:
                pending.append((len(edges), i, j, *verified))
            edges.append(report)
    accepted: list[tuple[int, int, np.ndarray, np.ndarray]] = []
    gates = _gate([(i, j, ver, c_b) for _, i, j, ver, _, (_, c_b) in pending], valid, cfg)
    g = cfg.gate
    contradicted = contradicted_pairs([VerifiedPair(i, j, ver.R_ab, ver.t_ab, ver.n_inliers, c_a, ver.fit_cov)
                                       for _, i, j, ver, _, (c_a, _) in pending],
                                      g.max_cycle_error_m, g.max_cycle_error_rad, g.cycle_chi2)
    for q, ((e, i, j, ver, matches, _), (ok, shift, angle, chi2)) in enumerate(zip(pending, gates, strict=True)):
        status = EdgeStatus.ACCEPTED if ok else EdgeStatus.INCONSISTENT
        if ok and q in contradicted:
            ok, status = False, EdgeStatus.CONTRADICTED
        edges[e] = dataclasses.replace(edges[e], status=status, correction_m=shift, correction_rad=angle,
                                       gate_chi2=chi2)
        if ok:
            accepted.append((i, j, matches.idx_a[ver.inliers], matches.idx_b[ver.inliers]))

    tracks = build_tracks([ag.desc.shape[0] for ag in valid], [PairMatches(i, j, fa, fb) for i, j, fa, fb in accepted],
                          cfg.backend)
    in_solve = sorted({i for i, _, _, _ in accepted} | {j for _, j, _, _ in accepted})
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
            obs_p_B=gather(valid, tracks, "p_B"),
            obs_info=symmetric3_inverse(gather(valid, tracks, "cov_B")),
            n_landmarks=tracks.n_tracks,
        )
        result = solve_alignment(prob, cfg.solver, backend=cfg.backend)
        diag = SolverDiagnostics(result.status, result.iterations, result.initial_cost, result.final_cost,
                                 len(in_solve), tracks.n_tracks, int(tracks.obs_agent.size), tracks.n_conflicts)
        solved = result.status is not SolverStatus.NUMERICAL_FAILURE
        if solved:
            xi[in_solve] = result.xi
            post_cov[in_solve] = result.pose_cov
            edges = edge_residuals(edges, valid, tracks, result)

    agents_out = agent_results(checked, inputs, valid, edges, xi, post_cov, solved, set(in_solve), tracks)
    union, n_fused = union_map(valid, inputs, tracks, result if solved else None, xi, post_cov, cfg.backend)
    return AlignmentResult(agents=tuple(agents_out), edges=tuple(edges), union=union, n_fused=n_fused, solver=diag)


def warm_up() -> float:
    """Compile (or load from numba's on-disk cache) every alignment kernel; returns the seconds it took.

    The agent runtime calls this once at start-up, so the first communication step does not
    pay the JIT (~17 s on a fresh install, ~0.2 s from numba's cache).
    """
    t0 = time.perf_counter()
    if use_kernels(Backend.COMPILED):
        rng = np.random.default_rng(0)
        pts = rng.uniform(-1.0, 1.0, (12, 3))
        desc = rng.integers(0, 256, (12, 32), dtype=np.uint8)
        cov = np.broadcast_to(1e-4 * np.eye(3), (12, 3, 3)).copy()
        shifted = make_transform(rot_z(0.01), [0.05, 0.0, 0.0])
        maps = [AgentMapInput(f"warm{i}", T, 0.01 * np.eye(6), desc, pts, cov)
                for i, T in enumerate((np.eye(4), shifted))]
        for loss in RobustLoss:
            align(maps, AlignmentConfig(solver=dataclasses.replace(SolverConfig(), loss=loss)))
        align(maps, AlignmentConfig(spatial_gate=dataclasses.replace(SpatialGateConfig(), enabled=False)))
        warm_up_matching()
        warm_up_solver()
    return time.perf_counter() - t0
