"""The persistent correction from an agent's VIO frame V to the consensus frame W.

Each agent keeps ``T_W_V`` and reports its pose in W as ``T_W_B = T_W_V @ T_V_B``. After
every successful alignment the correction absorbs the solved left perturbation of the pose,
``exp(xi) @ T_W_B = (exp(xi) @ T_W_V) @ T_V_B``, so corrections accumulate: the next solve
starts from the corrected estimate and only has to remove the drift since the last one.

Uncertainty model (all 6x6 over left perturbations ``[rho (m), phi (rad)]`` in W)::

    cov(T_W_B, t) = P + Ad(T_W_V) dSigma_vio(t) Ad(T_W_V)^T + Q (t - t_s)
    dSigma_vio(t) = psd( Sigma_vio(t) - Sigma_vio(t_s) )

``P`` is the posterior covariance of the pose at the last solve ``t_s`` (it is the
correction's covariance: the VIO pose at ``t_s`` is what was corrected), floored.
``dSigma_vio`` is the VIO's uncertainty *increment* since ``t_s``: the drift already present
at ``t_s`` was measured and removed by the solve, so counting the VIO's full covariance on
top of ``P`` would count it twice (its positive part, so a VIO whose covariance shrinks adds
nothing). ``Q`` is optional process noise for unmodelled drift.

Why the floor. Solves run every 0.1 s on largely the same features, whose errors are
strongly correlated between consecutive steps (same landmarks, same depth errors). Feeding
each posterior back as the next prior as if the measurements were new would shrink ``P``
like 1/k, and an over-confident prior then resists real new drift. The floor ``P >=
diag(floor_sigma_m^2, floor_sigma_rad^2)`` (applied in whitened coordinates, so every
direction of ``P`` respects it) bounds what repeated solves can claim. It keeps the relative
pose free to follow the measurements (the prior of a pair is at least ~2 floors, far weaker
than hundreds of features), while the common motion of all agents, which features cannot
observe, stays anchored by the priors: the consensus frame does not wander.

The state is replaced as one immutable object, so a reader on another thread never sees a
half-updated correction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.alignment_types import AlignmentResult, AlignmentStatus
from agent.geometry import se3_adjoint, se3_exp
from protocol.config import require


@dataclass(frozen=True)
class CorrectionConfig:
    """Persistent-correction settings (TOML table ``[correction]``).

    ``floor_sigma_m`` / ``floor_sigma_rad``: smallest standard deviation the correction may
    claim in any direction after a solve (see the module docstring). ``process_noise_*``:
    random-walk density of unmodelled drift, per sqrt(second) (0 by default: the VIO's own
    covariance growth is the drift model). ``initial_sigma_*``: how well the initial ``T_W_V``
    (the launch placement) is known.
    """

    floor_sigma_m: float = 0.01
    floor_sigma_rad: float = 0.002
    process_noise_m_per_sqrt_s: float = 0.0
    process_noise_rad_per_sqrt_s: float = 0.0
    initial_sigma_m: float = 0.0
    initial_sigma_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("floor_sigma_m", "floor_sigma_rad"):
            require(getattr(self, name) > 0.0, name, "must be positive")
        for name in ("process_noise_m_per_sqrt_s", "process_noise_rad_per_sqrt_s", "initial_sigma_m",
                     "initial_sigma_rad"):
            require(getattr(self, name) >= 0.0, name, "must be non-negative")


@dataclass(frozen=True)
class _State:
    T_W_V: np.ndarray
    P: np.ndarray
    vio_cov_ref: np.ndarray
    stamp_ns: int | None
    n_updates: int


def _frozen(a: object) -> bool:
    """A read-only array (as messages hold them): its identity stands for its content."""
    return isinstance(a, np.ndarray) and not a.flags.writeable


def psd_part(C: np.ndarray) -> np.ndarray:
    """The positive semi-definite part of a symmetric matrix (negative eigenvalues set to zero)."""
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    return (V * np.maximum(w, 0.0)) @ V.T


def floor_covariance(P: np.ndarray, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """``P`` with every direction raised to at least ``diag(sigma_m^2 I3, sigma_rad^2 I3)``.

    In coordinates whitened by the floor, eigenvalues below 1 are raised to 1; the result is
    the smallest such matrix sharing P's whitened eigenvectors, and equals P where P already
    exceeds the floor.
    """
    s = np.array([sigma_m] * 3 + [sigma_rad] * 3)
    W = 0.5 * (P + P.T) / np.outer(s, s)
    w, V = np.linalg.eigh(W)
    return ((V * np.maximum(w, 1.0)) @ V.T) * np.outer(s, s)


class PersistentCorrection:
    """``T_W_V`` and its uncertainty, updated after every alignment (see the module docstring)."""

    def __init__(self, config: CorrectionConfig | None = None, T_W_V: np.ndarray | None = None):
        self.config = config or CorrectionConfig()
        c = self.config
        P0 = np.diag([c.initial_sigma_m**2] * 3 + [c.initial_sigma_rad**2] * 3)
        T = np.eye(4) if T_W_V is None else np.array(T_W_V, dtype=float)
        self._state = _State(T, P0, np.zeros((6, 6)), None, 0)
        self._memo: tuple | None = None  # the last pose_in_world: (state, T_V_B, vio_cov, stamp_ns, T_W_B, cov)

    @property
    def T_W_V(self) -> np.ndarray:
        return self._state.T_W_V.copy()

    @property
    def covariance(self) -> np.ndarray:
        """``P``: covariance of the correction itself (left perturbation of ``T_W_V`` in W)."""
        return self._state.P.copy()

    @property
    def n_updates(self) -> int:
        return self._state.n_updates

    @property
    def stamp_ns(self) -> int | None:
        """Time of the map the last applied solve used (None before the first)."""
        return self._state.stamp_ns

    def pose_in_world(
        self, T_V_B: np.ndarray, vio_cov: np.ndarray, stamp_ns: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(T_W_B (4, 4), cov_W (6, 6))`` for a VIO pose ``T_V_B`` with covariance ``vio_cov`` (in V).

        ``stamp_ns`` (the VIO pose's time) is needed only for process noise.
        """
        st = self._state
        memo = self._memo
        # The agent asks for the same VIO pose several times per VIO frame (the estimate, its
        # map, its published pose): a frame's read-only message arrays, the same state and stamp
        # give the same answer, which is kept (an eigendecomposition per call is most of the work).
        if (memo is not None and memo[0] is st and memo[1] is T_V_B and memo[2] is vio_cov
                and memo[3] == stamp_ns):
            return memo[4].copy(), memo[5].copy()
        T_W_B = st.T_W_V @ np.asarray(T_V_B, dtype=float)
        Ad = se3_adjoint(st.T_W_V)
        dvio = psd_part(np.asarray(vio_cov, dtype=float) - st.vio_cov_ref)
        cov = st.P + Ad @ dvio @ Ad.T
        if stamp_ns is not None and st.stamp_ns is not None and stamp_ns > st.stamp_ns:
            c = self.config
            dt = (stamp_ns - st.stamp_ns) * 1e-9
            cov = cov + dt * np.diag([c.process_noise_m_per_sqrt_s**2] * 3 + [c.process_noise_rad_per_sqrt_s**2] * 3)
        cov = 0.5 * (cov + cov.T)
        if _frozen(T_V_B) and _frozen(vio_cov):
            self._memo = (st, T_V_B, vio_cov, stamp_ns, T_W_B, cov)
        return T_W_B.copy(), cov.copy()

    def update(self, xi: np.ndarray, posterior_cov: np.ndarray, *, vio_cov: np.ndarray, stamp_ns: int) -> None:
        """Apply a solved correction.

        ``xi (6,)``: the left perturbation the solve applied to this agent's ``T_W_B``;
        ``posterior_cov (6, 6)``: its marginal posterior covariance; ``vio_cov``: the VIO
        covariance of the pose the solved map was taken at (time ``stamp_ns``).
        """
        xi = np.asarray(xi, dtype=float)
        post = np.asarray(posterior_cov, dtype=float)
        if xi.shape != (6,) or post.shape != (6, 6) or not (np.all(np.isfinite(xi)) and np.all(np.isfinite(post))):
            raise ValueError("xi / posterior_cov: expected finite (6,) and (6, 6)")
        st = self._state
        c = self.config
        self._state = _State(
            T_W_V=se3_exp(xi) @ st.T_W_V,
            P=floor_covariance(post, c.floor_sigma_m, c.floor_sigma_rad),
            vio_cov_ref=np.array(vio_cov, dtype=float),
            stamp_ns=int(stamp_ns),
            n_updates=st.n_updates + 1,
        )

    def apply(self, result: AlignmentResult, agent_id: str, *, vio_cov: np.ndarray, stamp_ns: int) -> bool:
        """Update from an :class:`AlignmentResult` if it aligned ``agent_id``; return whether it did."""
        try:
            mine = result.agent(agent_id)
        except KeyError:
            return False
        if mine.status is not AlignmentStatus.ALIGNED:
            return False
        self.update(mine.xi, mine.pose_cov, vio_cov=vio_cov, stamp_ns=stamp_ns)
        return True
