"""Simulated VIO pose estimates: drift that follows what the camera tracks, with a consistent covariance.

Model (per vehicle; all vehicles are updated together at each camera frame):

* The estimate is ``T~_W_B = D(t) T_W_B``. The drift ``D`` is a random walk in translation and
  yaw (roll and pitch stay observable through gravity, as in a real VIO). At each frame, over
  ``dt`` seconds in which the vehicle truly travelled ``ds`` metres while tracking ``n``
  features, the increment has per-axis translation variance
  ``q_p = (s_pt^2 dt + s_pd^2 ds) g(n)`` and yaw variance ``q_y = (s_yt^2 dt + s_yd^2 ds) g(n)``
  with ``g(n) = clip(n_nominal / n, 1, g_max)``: a time term (hover drift), a distance term
  (odometry drift) and a penalty that grows as fewer features are tracked (the information a
  VIO gets is proportional to n). The yaw increment turns about the vehicle's *estimated*
  position, so the estimate does not jump: ``D <- exp(delta) D`` with
  ``delta = [dp - dyaw e_z x p~, dyaw e_z]`` (a twist in W, translation first).
* Failure: below ``min_features`` for ``failure_delay_s`` the VIO is FAILED and drifts at the
  failure rates ``s_pf``, ``s_yf`` (per sqrt(s)) regardless of motion. It recovers after
  tracking at least ``degraded_features`` for ``recovery_s``: it re-initialises from its last
  (drifted) estimate, so the error accumulated so far stays, and so does its covariance; a real
  estimator that restarts in its old frame behaves this way. Between ``min_features`` and
  ``degraded_features`` it is DEGRADED.
* Jitter: each reported pose carries white noise in the body frame (``jitter_pos_m``,
  ``jitter_att_rad``), which does not accumulate.
* Covariance: ``P`` (6x6, over the left perturbation ``T = exp(eps) T~`` in W) accumulates
  ``G Q G^T`` with ``G = [[I, -(e_z x p~)], [0, e_z]]``, exactly the covariance of the
  increments above; the reported covariance adds the jitter mapped by ``Ad(T~)``, then is mapped
  to the VIO frame by ``Ad(T_V_W)``. So the reported covariance describes the actual error and
  the NEES is chi-square with 6 degrees of freedom (to first order).
* Velocity: ``v~ = R_D v + n_v`` (rotated by the yaw drift), ``n_v`` white with standard
  deviation ``sigma_vel_mps sqrt(g(n))``, or ``sigma_vel_failed_mps`` when FAILED.
* Injected drift (the alignment experiment): a fixed offset ``D_inj`` (translation in W, and
  optionally a yaw about the vehicle's position at switch-on) applied on top,
  ``T~ = D_inj D T``, from a given time on. It is a fault the estimator does not know about,
  so it is *not* in the covariance.

The VIO frame V is the world W (``VioFrame.WORLD``) or the vehicle's gravity-aligned start pose
(``VioFrame.START``: yaw and position at initialisation), and ``T_V_B = T_V_W T~_W_B``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent.geometry import invert_transform, rot_z, se3_adjoint, se3_log, yaw_of
from protocol.config import require
from protocol.messages import VioHealth
from sim_world.se3_shared import se3_exp


class VioFrame(enum.Enum):
    """Where a simulated VIO puts its frame V."""

    START = "start"  # gravity-aligned start pose of the vehicle (yaw and position)
    WORLD = "world"  # V = W


@dataclass(frozen=True)
class VioConfig:
    """Simulated VIO. Defaults: a good stereo VIO (about 0.3 % drift of distance with 80+ features).

    Drift intensities are per axis, per square root of time (``_per_sqrt_s``) or of distance
    travelled (``_per_sqrt_m``). The local map keeps the landmarks seen within
    ``history_window_s``, at most ``max_features`` (most recent first), each with its
    descriptor and ``descriptor_flip_bits`` random bits flipped; a ``descriptor_confusion``
    fraction of them is reported with another landmark's descriptor (matching outliers).
    """

    frame: VioFrame = VioFrame.START
    nominal_features: int = 80
    degraded_features: int = 30
    min_features: int = 8
    failure_delay_s: float = 0.5
    recovery_s: float = 2.0
    max_drift_factor: float = 25.0
    sigma_pos_time_m_per_sqrt_s: float = 0.003
    sigma_pos_dist_m_per_sqrt_m: float = 0.02
    sigma_yaw_time_rad_per_sqrt_s: float = 0.0005
    sigma_yaw_dist_rad_per_sqrt_m: float = 0.002
    sigma_pos_failed_m_per_sqrt_s: float = 0.3
    sigma_yaw_failed_rad_per_sqrt_s: float = 0.03
    jitter_pos_m: float = 0.003
    jitter_att_rad: float = 0.002
    sigma_vel_mps: float = 0.02
    sigma_vel_failed_mps: float = 0.5
    history_window_s: float = 1.0
    max_features: int = 400
    descriptor_flip_bits: int = 4
    descriptor_confusion: float = 0.0
    point_noise: bool = True

    def __post_init__(self) -> None:
        require(self.nominal_features >= 1, "nominal_features", "must be at least 1")
        require(0 <= self.min_features <= self.degraded_features, "degraded_features",
                "must be >= min_features >= 0")
        require(self.failure_delay_s >= 0, "failure_delay_s", "must be non-negative")
        require(self.recovery_s >= 0, "recovery_s", "must be non-negative")
        require(self.max_drift_factor >= 1, "max_drift_factor", "must be >= 1")
        for name in ("sigma_pos_time_m_per_sqrt_s", "sigma_pos_dist_m_per_sqrt_m", "sigma_yaw_time_rad_per_sqrt_s",
                     "sigma_yaw_dist_rad_per_sqrt_m", "sigma_pos_failed_m_per_sqrt_s",
                     "sigma_yaw_failed_rad_per_sqrt_s", "sigma_vel_mps", "sigma_vel_failed_mps"):
            require(getattr(self, name) >= 0, name, "must be non-negative")
        require(self.jitter_pos_m > 0, "jitter_pos_m", "must be positive (keeps the covariance full rank)")
        require(self.jitter_att_rad > 0, "jitter_att_rad", "must be positive (keeps the covariance full rank)")
        require(self.history_window_s > 0, "history_window_s", "must be positive")
        require(self.max_features >= 1, "max_features", "must be at least 1")
        require(0 <= self.descriptor_flip_bits <= 256, "descriptor_flip_bits", "must be in [0, 256]")
        require(0.0 <= self.descriptor_confusion <= 1.0, "descriptor_confusion", "must be in [0, 1]")

    def drift_factor(self, n_tracked: np.ndarray) -> np.ndarray:
        """``g(n) = clip(n_nominal / n, 1, max_drift_factor)`` (``max_drift_factor`` at n = 0)."""
        n = np.asarray(n_tracked, dtype=float)
        with np.errstate(divide="ignore"):
            return np.clip(self.nominal_features / n, 1.0, self.max_drift_factor)


def initial_T_W_V(start_T_W_B: np.ndarray, frame: VioFrame) -> np.ndarray:
    """Pose of the VIO frame V in W for a VIO initialised at ``start_T_W_B`` ``(..., 4, 4)``."""
    start = np.asarray(start_T_W_B, dtype=float)
    if frame is VioFrame.WORLD:
        return np.broadcast_to(np.eye(4), start.shape).copy()
    T = np.zeros(start.shape)
    T[..., :3, :3] = rot_z(yaw_of(start[..., :3, :3]))
    T[..., :3, 3] = start[..., :3, 3]
    T[..., 3, 3] = 1.0
    return T


class DriftModel:
    """Drift, health and covariance of ``n`` simulated VIOs (see the module docstring).

    ``rngs``: one generator per vehicle (their streams do not depend on the others').
    """

    def __init__(self, config: VioConfig, T_W_V: np.ndarray, rngs: list[np.random.Generator]):
        self.config = config
        self.T_W_V = np.asarray(T_W_V, dtype=float).reshape(-1, 4, 4).copy()
        self.n = len(self.T_W_V)
        if len(rngs) != self.n:
            raise ValueError(f"{len(rngs)} generators for {self.n} vehicles")
        self._rngs = list(rngs)
        self.D = np.broadcast_to(np.eye(4), (self.n, 4, 4)).copy()
        self.P = np.zeros((self.n, 6, 6))
        self.D_inj = np.broadcast_to(np.eye(4), (self.n, 4, 4)).copy()
        self.health = np.array([VioHealth.OK] * self.n, dtype=object)
        self.n_tracked = np.zeros(self.n, dtype=np.int64)
        self._below_s = np.zeros(self.n)  # time spent below min_features
        self._good_s = np.zeros(self.n)  # time spent at or above degraded_features while failed
        self.failed = np.zeros(self.n, dtype=bool)
        self.failures = np.zeros(self.n, dtype=np.int64)  # count of entries into FAILED
        self._noise = np.zeros((self.n, 9))  # this frame's jitter (6) and velocity noise (3)
        self._p_prev: np.ndarray | None = None
        # The reported pose's white jitter, (6, 6) over [rho, phi] in the body frame.
        self._jitter_cov = np.diag([config.jitter_pos_m**2] * 3 + [config.jitter_att_rad**2] * 3)
        self._frame_maps: tuple[bytes, np.ndarray, np.ndarray] | None = None  # see _vio_frame_maps

    # --- per frame ------------------------------------------------------------------------

    def update(self, dt_s: float, T_W_B: np.ndarray, n_tracked: np.ndarray) -> None:
        """Advance the drift over ``dt_s`` to the true poses ``T_W_B (n, 4, 4)`` with ``n_tracked (n,)``."""
        cfg = self.config
        T_W_B = np.asarray(T_W_B, dtype=float).reshape(self.n, 4, 4)
        n_tracked = np.asarray(n_tracked, dtype=np.int64).reshape(self.n)
        p = T_W_B[:, :3, 3]
        ds = np.zeros(self.n) if self._p_prev is None else np.linalg.norm(p - self._p_prev, axis=1)
        self._p_prev = p.copy()
        self.n_tracked = n_tracked
        self._update_health(dt_s, n_tracked)
        g = cfg.drift_factor(n_tracked)
        q_p = (cfg.sigma_pos_time_m_per_sqrt_s**2 * dt_s + cfg.sigma_pos_dist_m_per_sqrt_m**2 * ds) * g
        q_y = (cfg.sigma_yaw_time_rad_per_sqrt_s**2 * dt_s + cfg.sigma_yaw_dist_rad_per_sqrt_m**2 * ds) * g
        q_p = np.where(self.failed, cfg.sigma_pos_failed_m_per_sqrt_s**2 * dt_s, q_p)
        q_y = np.where(self.failed, cfg.sigma_yaw_failed_rad_per_sqrt_s**2 * dt_s, q_y)
        draws = np.stack([r.standard_normal(13) for r in self._rngs])  # 4 drift, 6 jitter, 3 velocity
        self._noise = draws[:, 4:]
        # Increment as a twist about the estimated position (so the estimate does not jump).
        c = (self.D @ T_W_B)[:, :3, 3]
        G = self.jacobian(c)  # (n, 6, 4)
        std = np.sqrt(np.stack([q_p, q_p, q_p, q_y], axis=1))
        delta = np.einsum("nij,nj->ni", G, std * draws[:, :4])
        self.D = se3_exp(delta) @ self.D
        Q = np.zeros((self.n, 4, 4))
        Q[:, [0, 1, 2, 3], [0, 1, 2, 3]] = std**2
        self.P = self.P + G @ Q @ np.swapaxes(G, 1, 2)
        self.P = 0.5 * (self.P + np.swapaxes(self.P, 1, 2))

    @staticmethod
    def jacobian(p_est_W: np.ndarray) -> np.ndarray:
        """``G (n, 6, 4)`` mapping ``[dp (3), dyaw]`` to the twist increment about ``p_est_W``."""
        n = len(p_est_W)
        G = np.zeros((n, 6, 4))
        G[:, :3, :3] = np.eye(3)
        # -(e_z x p), written out as np.cross evaluates it (a1 b2 - a2 b1, ...; the same bits,
        # signed zeros included) at a fraction of its cost for a few rows.
        x, y, z = p_est_W[:, 0], p_est_W[:, 1], p_est_W[:, 2]
        G[:, 0, 3] = -(0.0 * z - 1.0 * y)
        G[:, 1, 3] = -(1.0 * x - 0.0 * z)
        G[:, 2, 3] = -(0.0 * y - 0.0 * x)
        G[:, 5, 3] = 1.0
        return G

    def _update_health(self, dt_s: float, n: np.ndarray) -> None:
        cfg = self.config
        below = n < cfg.min_features
        self._below_s = np.where(below, self._below_s + dt_s, 0.0)
        good = n >= cfg.degraded_features
        self._good_s = np.where(self.failed & good, self._good_s + dt_s, 0.0)
        recover = self.failed & good & (self._good_s >= cfg.recovery_s)
        fail = ~self.failed & below & (self._below_s >= cfg.failure_delay_s)
        self.failures += fail
        self.failed = (self.failed | fail) & ~recover
        self._good_s[recover] = 0.0
        self.health = np.where(self.failed, VioHealth.FAILED,
                               np.where(n < cfg.degraded_features, VioHealth.DEGRADED, VioHealth.OK))

    # --- injection ------------------------------------------------------------------------

    def inject(self, i: int, offset_W, yaw_rad: float, T_W_B_now: np.ndarray) -> None:
        """Switch on a fixed drift fault for vehicle ``i``: ``offset_W`` (m) and a yaw about its current
        estimated position. Replaces any earlier injection."""
        T_est = self.D[i] @ np.asarray(T_W_B_now, dtype=float)
        c = T_est[:3, 3]
        D = np.eye(4)
        D[:3, :3] = rot_z(yaw_rad)
        D[:3, 3] = c - D[:3, :3] @ c + np.asarray(offset_W, dtype=float)
        self.D_inj[i] = D

    # --- outputs --------------------------------------------------------------------------

    def estimate_W(self, T_W_B: np.ndarray) -> np.ndarray:
        """Reported estimates ``T~_W_B (n, 4, 4)``: injected fault, drift and this frame's jitter."""
        cfg = self.config
        T_est = self.D_inj @ self.D @ np.asarray(T_W_B, dtype=float).reshape(self.n, 4, 4)
        jitter = np.concatenate([cfg.jitter_pos_m * self._noise[:, :3], cfg.jitter_att_rad * self._noise[:, 3:6]],
                                axis=1)
        return T_est @ se3_exp(jitter)  # a right (body-frame) perturbation

    def covariance_W(self, T_est_W: np.ndarray) -> np.ndarray:
        """``(n, 6, 6)`` covariance of the left perturbation of ``T~_W_B`` in W."""
        Ad = se3_adjoint(T_est_W)
        S = self.P + Ad @ self._jitter_cov @ np.swapaxes(Ad, 1, 2)
        return 0.5 * (S + np.swapaxes(S, 1, 2))

    def velocity_W(self, v_W: np.ndarray) -> np.ndarray:
        """Estimated velocities ``(n, 3)`` in W: rotated by the drift's yaw, plus white noise."""
        cfg = self.config
        g = cfg.drift_factor(self.n_tracked)
        sigma = np.where(self.failed, cfg.sigma_vel_failed_mps, cfg.sigma_vel_mps * np.sqrt(g))
        R = (self.D_inj @ self.D)[:, :3, :3]
        return np.einsum("nij,nj->ni", R, np.asarray(v_W, dtype=float)) + sigma[:, None] * self._noise[:, 6:9]

    def in_vio_frame(self, T_est_W: np.ndarray, cov_W: np.ndarray, v_est_W: np.ndarray):
        """``(T_V_B, cov_V, v_V)`` from the W-frame estimate, covariance and velocity."""
        T_V_W, Ad = self._vio_frame_maps()
        cov_V = Ad @ cov_W @ np.swapaxes(Ad, 1, 2)
        v_V = np.einsum("nij,nj->ni", T_V_W[:, :3, :3], v_est_W)
        return T_V_W @ T_est_W, 0.5 * (cov_V + np.swapaxes(cov_V, 1, 2)), v_V

    def _vio_frame_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """``T_V_W (n, 4, 4)`` and its adjoint ``(n, 6, 6)``: fixed once the frames are anchored,
        so kept until ``T_W_V`` changes (compared by value: it is a public, mutable array)."""
        key = self.T_W_V.tobytes()
        if self._frame_maps is None or self._frame_maps[0] != key:
            T_V_W = invert_transform(self.T_W_V)
            self._frame_maps = (key, T_V_W, se3_adjoint(T_V_W))
        return self._frame_maps[1], self._frame_maps[2]


def pose_error_twist(T_true: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """``eps`` with ``T_true = exp(eps) T_est`` (the left perturbation), ``(..., 6)`` as [rho, phi]."""
    return se3_log(np.asarray(T_true, dtype=float) @ invert_transform(T_est))


def nees(eps: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``eps^T cov^-1 eps``, ``(...,)``."""
    return np.einsum("...i,...i->...", eps, np.linalg.solve(cov, eps[..., None])[..., 0])

