"""The planner's rewards: goal progress and the Fisher-information perception reward (eq. 1, 9-12).

Goal progress (m/s): ``R_goal = (|s_G - s(0)| - |s_G - s(T)|) / T``, the rate at which a
trajectory closes the distance to the goal (at most the mean speed, negative when it recedes).

Perception (nats). At each of ``n_poses`` sampled poses ``tau`` (times ``T tau / n_poses``,
``tau = 1..n_poses``: the shared start pose tells candidates nothing apart):

* visible features: map points inside the camera frustum (image bounds and the camera's
  ``[min_depth_m, max_depth_m]``; occlusion is unknown to the planner, whose map has no surfaces);
* covisible features: visible ones that a neighbour's camera also sees at its own predicted pose
  at the same time (from its shared trajectory, yaw policy and camera);
* ``Lambda_tau = sum_visible J_k^T Sigma_b,k^-1 J_k + sum_covisible J^pT Sigma_m^-1 J^p + eps I``
  with the forms, noise models and the perturbation of :mod:`agent.information` (the camera's
  image-plane velocity includes translational and rotational flow; the blur follows Wu et al.);
* ``R_perc = mean_tau log det Lambda_tau``.

Scale. Each well-spread feature at a few metres adds roughly ``(f / sigma_px)^2 / z^2 ~ 10^3``
per metre^2 of translation information (and ``~10^4`` per rad^2), so a pose seeing ~100 features
has ``log det ~ 50-60`` nats; doubling the features adds ``6 ln 2 = 4.2`` nats; a blind pose has
``6 ln eps`` (-27.6 nats for the default ``eps = 1e-2``, a prior of 10 m / 10 rad standard
deviation, i.e. no information). ``eps`` keeps ``log det`` finite with fewer than three features.

Defaults: ``sigma_px = 3`` px and ``sigma_blur^2 = 1/12`` (Wu et al.), exposure 10 ms (typical
of a global-shutter VIO camera indoors).

Two implementations compute the same matrices: :func:`reference_information` (plain numpy, one
pose at a time over all features; the benchmark's baseline and the fallback) and the compiled
kernel of :mod:`agent.information_kernel` (culled, loops); tests check that they agree.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent.attitude import PoseSamples
from agent.camera import CameraConfig
from agent.feature_grid import build_grid, single_cell
from agent.geometry import row_norm
from agent.information import (
    camera_point,
    image_velocity,
    measurement_information_camera,
    prior_information_camera,
)
from agent.information_kernel import HAVE_NUMBA, information_kernel, log_det_shifted
from agent.primitives import MinJerkTrajectory
from protocol.config import require
from protocol.errors import InputError

# Culling grid cell size as a fraction of the camera's maximum depth (2 m for 8 m).
GRID_CELL_FRACTION = 0.25


class RewardKernel(enum.Enum):
    """Which implementation computes the information matrices."""

    AUTO = "auto"  # the compiled kernel where numba is installed, else numpy
    NUMBA = "numba"
    NUMPY = "numpy"  # the reference: one pose at a time over all features


@dataclass(frozen=True)
class PerceptionConfig:
    """Perception reward parameters (see the module docstring for the model and the scales).

    ``lazy_when_unweighted``: when the effective weight ``k_perc`` is 0 (the perception-agnostic
    planner, or at the goal itself), :func:`agent.planner.plan` scores the perception of its
    chosen trajectory alone (for the records) instead of every candidate's, which cannot change
    the choice; False scores every candidate (their counts are then in ``PlanResult.scores``).

    ``lazy_below_floor``: with a positive weight and lazy checks, ``plan`` scores the perception
    of the candidates within the progress floor first (they rank before all others whatever
    their rewards) and that of the others only if none of the first passes the checks: the same
    choice, often for a fraction of the information kernel's work (in Table III flights about 17
    % of the candidates are within the floor, and one of them is chosen in about 60 % of the
    steps). False scores every candidate.
    """

    n_poses: int = 10
    sigma_px: float = 3.0
    exposure_s: float = 0.01
    sigma_blur_sq: float = 1.0 / 12.0
    epsilon: float = 1e-2
    cull: bool = True
    kernel: RewardKernel = RewardKernel.AUTO
    lazy_when_unweighted: bool = True
    lazy_below_floor: bool = True

    def __post_init__(self) -> None:
        require(self.n_poses >= 1, "n_poses", "must be >= 1")
        require(self.sigma_px > 0.0, "sigma_px", "must be positive")
        require(self.exposure_s >= 0.0, "exposure_s", "must be >= 0")
        require(self.sigma_blur_sq >= 0.0, "sigma_blur_sq", "must be >= 0")
        require(self.epsilon > 0.0, "epsilon", "must be positive (log det must stay finite)")


def goal_reward(traj: MinJerkTrajectory, goal_W) -> np.ndarray:
    """``R_goal`` (m/s) of every trajectory, ``(n,)``."""
    g = np.asarray(goal_W, dtype=float)
    start = row_norm(g - traj.p0, axis=1)
    end = row_norm(g - traj.final_state()[0], axis=1)
    return (start - end) / traj.duration_s


def pose_times(traj: MinJerkTrajectory, n_poses: int) -> np.ndarray:
    """The sampled pose times ``T tau / n_poses``, ``tau = 1..n_poses``, ``(n, n_poses)`` (s)."""
    return traj.duration_s[:, None] * (np.arange(1, n_poses + 1) / n_poses)[None, :]


@dataclass(frozen=True, eq=False)
class CameraViews:
    """Camera poses and motion at sampled times: ``T_W_C (n, k, 4, 4)``, ``v_C``/``omega_C (n, k, 3)``.

    ``v_C`` is the velocity of the camera centre and ``omega_C`` its angular velocity, both in C.
    """

    T_W_C: np.ndarray
    v_C: np.ndarray
    omega_C: np.ndarray

    @classmethod
    def from_poses(cls, poses: PoseSamples, T_B_C: np.ndarray) -> CameraViews:
        T_B_C = np.asarray(T_B_C, dtype=float)
        R_B_C, t_B_C = T_B_C[:3, :3], T_B_C[:3, 3]
        T_W_C = poses.T_W_C(T_B_C)
        R_C_W = np.swapaxes(T_W_C[..., :3, :3], -1, -2)
        # Velocity of the camera centre in W: v + R_W_B (omega_B x t_B_C).
        v_cam_W = poses.v_W + np.einsum("...ij,...j->...i", poses.R_W_B, np.cross(poses.omega_B, t_B_C))
        v_C = np.einsum("...ij,...j->...i", R_C_W, v_cam_W)
        omega_C = poses.omega_B @ R_B_C  # R_C_B omega_B
        return cls(T_W_C, v_C, omega_C)

    @classmethod
    def static(cls, T_W_C: np.ndarray) -> CameraViews:
        """Views without motion (neighbours: only their poses matter)."""
        T_W_C = np.asarray(T_W_C, dtype=float)
        z = np.zeros((*T_W_C.shape[:-2], 3))
        return cls(T_W_C, z, z)


@dataclass(frozen=True, eq=False)
class NeighbourViews:
    """A neighbour's camera poses at the same sample times as the candidates', ``(n, k, 4, 4)``."""

    T_W_C: np.ndarray
    camera: CameraConfig


@dataclass(frozen=True, eq=False)
class PerceptionScores:
    """Per candidate and pose: ``log_det (n, k)`` of ``Lambda + eps I``, visible and covisible counts."""

    r_perc: np.ndarray  # (n,) nats
    log_det: np.ndarray  # (n, k) nats
    visible: np.ndarray  # (n, k) int
    covisible: np.ndarray  # (n, k) int


def _check_points(points_W) -> np.ndarray:
    pts = np.ascontiguousarray(points_W, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError("points_W", f"expected shape (m, 3), got {pts.shape}")
    if not np.isfinite(pts).all():
        raise InputError("points_W", "contains NaN or infinite values")
    return pts


def reference_information(views: CameraViews, points_W, camera: CameraConfig, config: PerceptionConfig,
                          neighbours=()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Lambda`` without eps ``(n, k, 6, 6)``, visible and covisible counts ``(n, k)``: plain numpy.

    One pose at a time over all features, no culling: the straightforward implementation.
    """
    pts = _check_points(points_W)
    lead = views.T_W_C.shape[:-2]
    T = views.T_W_C.reshape(-1, 4, 4)
    v, w = views.v_C.reshape(-1, 3), views.omega_C.reshape(-1, 3)
    nbT = [nb.T_W_C.reshape(-1, 4, 4) for nb in neighbours]
    lam = np.zeros((T.shape[0], 6, 6))
    vis = np.zeros(T.shape[0], dtype=np.int64)
    covis = np.zeros(T.shape[0], dtype=np.int64)
    for q in range(T.shape[0]):
        p_C = camera_point(pts, T[q])
        seen = camera.in_frustum(p_C)
        p_C, p_W = p_C[seen], pts[seen]
        vis[q] = p_C.shape[0]
        b_dot = image_velocity(p_C, v[q], w[q], camera)
        lam[q] = prior_information_camera(p_C, b_dot, camera, config.sigma_px, config.exposure_s,
                                          config.sigma_blur_sq).sum(axis=0)
        if neighbours:
            both = np.zeros(p_C.shape[0], dtype=bool)
            for nb, Tn in zip(neighbours, nbT, strict=True):
                both |= nb.camera.in_frustum(camera_point(p_W, Tn[q]))
            covis[q] = int(both.sum())
            lam[q] += measurement_information_camera(p_C[both], camera).sum(axis=0)
    return lam.reshape(*lead, 6, 6), vis.reshape(lead), covis.reshape(lead)


def _intrinsics_row(camera: CameraConfig) -> np.ndarray:
    return np.array([camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, camera.width_px, camera.height_px,
                     camera.min_depth_m, camera.max_depth_m], dtype=float)


def frustum_corner_tangent(camera: CameraConfig) -> float:
    """Tangent of the angle between the optical axis and the farthest image corner."""
    tx = max(camera.cx_px, camera.width_px - camera.cx_px) / camera.fx_px
    ty = max(camera.cy_px, camera.height_px - camera.cy_px) / camera.fy_px
    return float(np.hypot(tx, ty))


def kernel_information(views: CameraViews, points_W, camera: CameraConfig, config: PerceptionConfig,
                       neighbours=(), cull: bool | None = None):
    """As :func:`reference_information`, by the compiled kernel (with culling unless ``cull=False``)."""
    if not HAVE_NUMBA:
        raise InputError("kernel", "numba is not installed")
    pts = _check_points(points_W)
    lead = views.T_W_C.shape[:-2]
    k = lead[-1] if len(lead) >= 2 else 1
    T = views.T_W_C.reshape(-1, 4, 4)
    R_C_W = np.ascontiguousarray(np.swapaxes(T[:, :3, :3], -1, -2))
    t = np.ascontiguousarray(T[:, :3, 3])
    P = T.shape[0]
    if neighbours:
        nbT = np.stack([nb.T_W_C.reshape(-1, 4, 4) for nb in neighbours])
        nb_R = np.ascontiguousarray(np.swapaxes(nbT[..., :3, :3], -1, -2))
        nb_t = np.ascontiguousarray(nbT[..., :3, 3])
        nb_cam = np.stack([_intrinsics_row(nb.camera) for nb in neighbours])
    else:
        nb_R, nb_t, nb_cam = np.zeros((0, P, 3, 3)), np.zeros((0, P, 3)), np.zeros((0, 8))
    noise = np.array([config.sigma_px, config.exposure_s, config.sigma_blur_sq, camera.stereo_baseline_m,
                      camera.sigma_pixel_px, camera.sigma_disparity_px])
    tan_c = frustum_corner_tangent(camera)
    cull = config.cull if cull is None else cull
    grid = build_grid(pts, GRID_CELL_FRACTION * camera.max_depth_m) if cull else single_cell(pts)
    lam, vis, covis = information_kernel(
        R_C_W, t, np.ascontiguousarray(views.v_C.reshape(-1, 3), dtype=float),
        np.ascontiguousarray(views.omega_C.reshape(-1, 3), dtype=float), nb_R, nb_t, nb_cam, *grid,
        _intrinsics_row(camera), noise, k, cull, float(np.sqrt(1 + tan_c**2)), tan_c,
    )
    return lam.reshape(*lead, 6, 6), vis.reshape(lead), covis.reshape(lead)


def information_matrices(views: CameraViews, points_W, camera: CameraConfig, config: PerceptionConfig,
                         neighbours=()):
    """``Lambda`` without eps and the counts, by the configured implementation."""
    use_kernel = config.kernel is RewardKernel.NUMBA or (config.kernel is RewardKernel.AUTO and HAVE_NUMBA)
    if use_kernel:
        return kernel_information(views, points_W, camera, config, neighbours)
    return reference_information(views, points_W, camera, config, neighbours)


def log_det_information(lam: np.ndarray, epsilon: float) -> np.ndarray:
    """``log det (Lambda + eps I)`` over the last two axes.

    By a compiled Cholesky where numba is installed (``Lambda`` is positive semi-definite, so
    ``Lambda + eps I`` is positive definite), else, and for any matrix where that fails, by LU
    (``-inf`` for a non-positive determinant).
    """
    lam = np.asarray(lam, dtype=float)
    flat = np.ascontiguousarray(lam.reshape(-1, 6, 6))
    if HAVE_NUMBA:
        out = log_det_shifted(flat, float(epsilon))
        bad = np.isnan(out)
    else:  # pragma: no cover
        out = np.empty(flat.shape[0])
        bad = np.ones(flat.shape[0], dtype=bool)
    if bad.any():
        sign, logdet = np.linalg.slogdet(flat[bad] + epsilon * np.eye(6))
        out[bad] = np.where(sign > 0, logdet, -np.inf)
    return out.reshape(lam.shape[:-2])


def perception_scores(views: CameraViews, points_W, camera: CameraConfig, config: PerceptionConfig,
                      neighbours=()) -> PerceptionScores:
    """``R_perc`` and per-pose counts for candidate views ``(n, k, ...)``."""
    lam, vis, covis = information_matrices(views, points_W, camera, config, neighbours)
    ld = log_det_information(lam, config.epsilon)
    return PerceptionScores(ld.mean(axis=-1), ld, vis, covis)
