"""Inputs, configuration and results of :func:`agent.alignment.align`.

Frames and conventions: poses ``T_W_B`` map body points into the consensus frame W; pose
covariances are 6x6 over the left perturbation ``xi = [rho (m), phi (rad)]`` of the pose they
accompany; point covariances are 3x3 in m^2 in the frame of the points they accompany.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent.alignment_jit import Backend
from agent.alignment_solver import SolverConfig, SolverStatus
from agent.matching import MatchingConfig, VerificationConfig
from agent.spatial_matching import SpatialGateConfig
from protocol.config import require


class AlignmentStatus(enum.Enum):
    """What the last alignment did for one agent."""

    ALIGNED = "aligned"  # in at least one accepted edge; its correction was solved
    NO_EDGE = "no_edge"  # no neighbour shares enough verified features (or it is alone)
    NOT_OBSERVABLE = "not_observable"  # shared features are degenerate (e.g. collinear) or the solve failed
    REJECTED = "rejected"  # every candidate edge failed the consistency gate (a wildly wrong map)
    INVALID_INPUT = "invalid_input"  # its map could not be used at all (NaN pose, bad shapes, duplicate id)


class EdgeStatus(enum.Enum):
    """Outcome of one candidate pair."""

    ACCEPTED = "accepted"
    NO_OVERLAP = "no_overlap"  # the mapped extents do not come within the spatial gate: nothing to match
    TOO_FEW_MATCHES = "too_few_matches"
    TOO_FEW_INLIERS = "too_few_inliers"
    DEGENERATE = "degenerate"
    INCONSISTENT = "inconsistent"  # failed the gate: the implied correction is implausible
    CONTRADICTED = "contradicted"  # passed the gate, but a triangle of verified pairs does not close with it


@dataclass(frozen=True)
class GateConfig:
    """Consistency gate on the relative correction ``D`` that RANSAC finds for a pair.

    ``max_correction_m``: largest accepted displacement of the shared features (at their
    centroid) between the two agents' estimates; ``max_correction_rad``: largest relative
    rotation. These bound what alignment may fix without evidence from a third agent; a map
    offset or rotated beyond them is rejected. ``chi2_threshold`` (6 dof), off by default:
    also reject when ``log(D)^T (Sigma_a + Sigma_b + Sigma_fit)^-1 log(D)`` exceeds it. It is
    the right test when the VIO covariances are honest; with typical over-confident VIO
    covariances (or injected drift) it rejects true alignments, hence opt-in (e.g. 35.9 for a
    1e-6 false-rejection rate).

    ``max_cycle_error_m`` / ``max_cycle_error_rad`` / ``cycle_chi2``: a triangle of verified
    pairs whose closure error is beyond either size bound and whose chi-square (6 dof, under
    the three fits' covariances) exceeds ``cycle_chi2`` does not close, and its two weaker
    pairs are contradicted unless a triangle that closes confirms them
    (:mod:`agent.alignment_cycles`); ``cycle_chi2 = inf`` turns the
    check off. 35.9: a 1e-6 false alarm rate if the fit covariances were honest; they are
    over-confident (honest closures in a three-agent flight: chi-square median 36, 99th
    percentile 295), so the size bounds decide: there, 99 % of the closures were within 0.20 m
    and 0.16 rad (all within 0.31 m; the few beyond 0.25 rad held a weak pair, ~20 inliers,
    off by 0.4 rad against two strong ones), and a rogue map turned 45 degrees was 1.0 rad off.
    """

    max_correction_m: float = 3.0
    max_correction_rad: float = 0.35
    chi2_threshold: float | None = None
    max_cycle_error_m: float = 0.75
    max_cycle_error_rad: float = 0.25
    cycle_chi2: float = 35.9

    def __post_init__(self) -> None:
        require(self.max_correction_m > 0.0, "max_correction_m", "must be positive")
        require(0.0 < self.max_correction_rad <= np.pi, "max_correction_rad", "must be within (0, pi]")
        require(self.chi2_threshold is None or self.chi2_threshold > 0.0, "chi2_threshold", "must be positive")
        require(self.max_cycle_error_m > 0.0, "max_cycle_error_m", "must be positive")
        require(0.0 < self.max_cycle_error_rad <= np.pi, "max_cycle_error_rad", "must be within (0, pi]")
        require(self.cycle_chi2 > 0.0, "cycle_chi2", "must be positive")


@dataclass(frozen=True)
class AlignmentConfig:
    """Everything :func:`agent.alignment.align` can be tuned by (TOML table ``[alignment]``).

    ``spatial_gate``: which features may be compared at all (:mod:`agent.spatial_matching`).
    ``point_sigma_floor_m`` is added in quadrature to every feature covariance and
    ``pose_sigma_floor_m`` / ``pose_sigma_floor_rad`` to every prior pose covariance, so that
    zero (noise-free simulation) or singular covariances stay invertible. ``seed`` seeds
    RANSAC; each pair's generator is derived from it and the two agent ids only (see
    :func:`agent.alignment.pair_seed`), so every agent draws the same samples for a pair.
    ``backend``: compiled kernels (default) or the numpy reference; they agree to rounding
    (integer results exactly), so all agents of a swarm should use the same one.
    """

    matching: MatchingConfig = field(default_factory=MatchingConfig)
    spatial_gate: SpatialGateConfig = field(default_factory=SpatialGateConfig)
    verification: VerificationConfig = field(default_factory=VerificationConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    point_sigma_floor_m: float = 1e-3
    pose_sigma_floor_m: float = 1e-4
    pose_sigma_floor_rad: float = 1e-5
    seed: int = 0
    backend: Backend = Backend.COMPILED

    def __post_init__(self) -> None:
        require(self.point_sigma_floor_m >= 0.0, "point_sigma_floor_m", "must be non-negative")
        require(self.pose_sigma_floor_m > 0.0, "pose_sigma_floor_m", "must be positive")
        require(self.pose_sigma_floor_rad > 0.0, "pose_sigma_floor_rad", "must be positive")
        require(0 <= self.seed < 2**63, "seed", "must be a non-negative 63-bit integer")


@dataclass(frozen=True, eq=False)
class AgentMapInput:
    """One agent's contribution to an alignment: its pose estimate in W and its local map.

    ``T_W_B (4, 4)``, ``pose_cov (6, 6)``; ``descriptors (m, 32) uint8``; ``points_B (m, 3)``
    (m) and ``point_cov_B (m, 3, 3)`` (m^2) in the body frame; ``landmark_ids (m,)`` true
    landmark ids (simulation only: passed through for evaluation, never used to match).
    Construction never validates content: :func:`agent.alignment.align` checks every input
    and reports an unusable one as ``INVALID_INPUT`` instead of raising.
    """

    agent: str
    T_W_B: Any
    pose_cov: Any
    descriptors: Any
    points_B: Any
    point_cov_B: Any
    landmark_ids: Any = None
    seq: int = 0
    stamp_ns: int = 0

    @classmethod
    def from_feature_map(cls, msg) -> AgentMapInput:
        """From a :class:`protocol.messages.FeatureMap` (already validated by the codec)."""
        return cls(agent=msg.agent, T_W_B=msg.T_W_B, pose_cov=msg.pose_cov, descriptors=msg.descriptors,
                   points_B=msg.points_B, point_cov_B=msg.point_cov_B, landmark_ids=msg.landmark_ids,
                   seq=msg.seq, stamp_ns=msg.stamp_ns)


@dataclass(frozen=True, eq=False)
class AgentAlignment:
    """Per-agent outcome. ``xi (6,)`` is the correction (zero unless ALIGNED): ``T_W_B =
    exp(xi) @ prior_T_W_B``; ``pose_cov`` is the marginal posterior covariance of ``T_W_B``
    (the prior, floored, unless ALIGNED). ``prior_chi2 = xi^T Sigma_p^-1 xi``.
    ``n_features``: usable features; ``n_dropped``: features dropped as non-finite or with an
    invalid covariance; ``n_shared``: features fused with another agent's."""

    agent: str
    status: AlignmentStatus
    xi: np.ndarray
    T_W_B: np.ndarray
    pose_cov: np.ndarray
    prior_T_W_B: np.ndarray
    prior_cov: np.ndarray
    prior_chi2: float
    n_features: int
    n_dropped: int
    n_shared: int
    reason: str = ""


@dataclass(frozen=True)
class EdgeReport:
    """One candidate pair (agents in id order). ``n_matches``: descriptor matches;
    ``n_inliers``: RANSAC inliers (the covisible set). ``correction_m`` / ``correction_rad``:
    size of the relative correction RANSAC found; ``gate_chi2``: its chi-square against the
    priors (always computed). After the solve, for accepted edges: ``residual_rms_m`` (body
    frame) and ``residual_chi2_per_dof`` of the observations the edge shares (``nan``
    otherwise). ``n_candidates``: descriptor pairs compared (within the spatial gate);
    ``ungated``: the out-of-gate probe found the pair's matches beyond the gate, so it was
    matched without it (see :mod:`agent.spatial_matching`)."""

    agents: tuple[str, str]
    status: EdgeStatus
    n_matches: int
    n_inliers: int
    inlier_rms_m: float
    correction_m: float
    correction_rad: float
    gate_chi2: float
    residual_rms_m: float = float("nan")
    residual_chi2_per_dof: float = float("nan")
    n_candidates: int = 0
    ungated: bool = False


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Points in W with covariance and provenance.

    ``points_W (n, 3)`` m; ``cov_W (n, 3, 3)`` m^2; ``feature_index (n, A)``: for each of the
    ``agents`` (column order), the index of the feature in that agent's input map, or -1;
    ``landmark_ids (n,)``: the true landmark when the inputs carried ids (-1 unknown, -2 when
    the fused observers' ids disagree, i.e. a wrong match survived).
    """

    agents: tuple[str, ...]
    points_W: np.ndarray
    cov_W: np.ndarray
    feature_index: np.ndarray
    landmark_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.points_W.shape[0])

    @property
    def n_observers(self) -> np.ndarray:
        return np.count_nonzero(self.feature_index >= 0, axis=1)

    def observers(self, k: int) -> tuple[str, ...]:
        """Ids of the agents that observed point ``k``."""
        return tuple(a for a, i in zip(self.agents, self.feature_index[k], strict=True) if i >= 0)

    def subset(self, rows: slice | np.ndarray) -> LandmarkSet:
        return LandmarkSet(self.agents, self.points_W[rows], self.cov_W[rows], self.feature_index[rows],
                           self.landmark_ids[rows])


@dataclass(frozen=True)
class SolverDiagnostics:
    """How the joint solve went (``status`` None when nothing needed solving)."""

    status: SolverStatus | None
    iterations: int
    initial_cost: float
    final_cost: float
    n_agents: int
    n_landmarks: int
    n_observations: int
    n_conflicting_tracks: int

    @property
    def converged(self) -> bool:
        return self.status is SolverStatus.CONVERGED


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """Everything one alignment produced. Agents are in id order.

    ``union`` is the planner's map ``P^W``: the first ``n_fused`` rows are landmarks seen by
    two or more agents (jointly estimated), the rest singly observed features mapped through
    the corrected poses. ``error`` is set only if an unexpected internal failure was caught
    (then nothing was corrected).
    """

    agents: tuple[AgentAlignment, ...]
    edges: tuple[EdgeReport, ...]
    union: LandmarkSet
    n_fused: int
    solver: SolverDiagnostics
    error: str | None = None

    def agent(self, agent_id: str) -> AgentAlignment:
        for a in self.agents:
            if a.agent == agent_id:
                return a
        raise KeyError(agent_id)

    @property
    def fused(self) -> LandmarkSet:
        return self.union.subset(slice(0, self.n_fused))

    @property
    def singles(self) -> LandmarkSet:
        return self.union.subset(slice(self.n_fused, None))

    @property
    def any_aligned(self) -> bool:
        return any(a.status is AlignmentStatus.ALIGNED for a in self.agents)
