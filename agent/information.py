"""Fisher information of one camera pose from map features: Jacobians and per-feature terms.

Which pose is perturbed. The paper's pose error is the left perturbation of the body pose,
``T_W_B = exp(xi) T~_W_B`` (eq. 5), so the camera moves with it: ``T_W_C = exp(xi) T~_W_C``.
A world point ``p_W`` then appears in the camera at ``p_C = T~_C_W exp(-xi) p_W``, whence

    dp_C/dxi = -R_C_W [I, -S(p_W - o)]            (o = 0 for eq. 5 literally)
    J^p     = dp_B/dxi = -R_B_W [I, -S(p_W - o)]   (the paper's eq. 8 for o = 0)

where ``o`` is the origin about which ``xi`` rotates (:func:`pose_jacobian_world`,
:func:`point_jacobian_body`). The hot path works with the equivalent *camera-centred*
perturbation ``xi_C`` of the same pose, ``T_W_C = T~_W_C exp(xi_C)``, related by the adjoint
``xi = Ad(T~_W_C) xi_C``: there ``dp_C/dxi_C = [-I, S(p_C)]`` and the Jacobians take their
classic closed forms (:func:`pose_jacobian_camera`). Since ``det Ad = 1``, ``log det`` of the
information is the same for ``xi`` and ``xi_C``; but ``Lambda + eps I`` is only meaningful in
a frame at the vehicle (about the world origin the rotation/translation coupling, and so the
reward, would depend on where the consensus origin happens to be), so eps is added in the
camera-centred frame.

Measurements and their noise, per feature k at one pose:

* projection ``b = (f_x x/z + c_x, f_y y/z + c_y)`` of ``p_C = (x, y, z)``; its Jacobian
  ``J_k = Pi(p_C) dp_C/dxi`` with ``Pi = [[f_x/z, 0, -f_x x/z^2], [0, f_y/z, -f_y y/z^2]]``;
* image-plane velocity ``b_dot = Pi(p_C) p_C_dot``, ``p_C_dot = -omega_C x p_C - v_C``, where
  ``omega_C`` is the camera's angular velocity and ``v_C`` the velocity of its centre, both in C
  (rotational plus translational flow; :func:`image_velocity`);
* motion blur (Wu, Chen, Sreenath, Mueller, IEEE Access 2022): blur over the exposure
  ``t_exp`` smears a feature along ``u_hat = b_dot/|b_dot|`` over ``L = t_exp |b_dot|`` pixels;
  uniform over the exposure that adds variance ``sigma_blur^2 L^2`` with ``sigma_blur^2 = 1/12``:
  ``Sigma_b = sigma_px^2 I + sigma_blur^2 (t_exp |b_dot|)^2 u_hat u_hat^T``, whose inverse is
  ``(I - c u_hat u_hat^T) / sigma_px^2`` with ``c = s^2 / (sigma_px^2 + s^2)``, ``s^2`` the blur term;
* prior information ``J_k^T Sigma_b^-1 J_k`` (eq. 9, per feature);
* stereo 3D measurement of a covisible feature with the covariance of
  :meth:`agent.camera.CameraConfig.stereo_covariance_C` (pixel noise on u, v and disparity
  noise on ``d = f_x b / z``): its inverse is ``M^T diag(1/s_u^2, 1/s_v^2, 1/s_d^2) M`` with
  ``M = d(u, v, d)/dp_C``, and its information ``J^pT Sigma_m^-1 J^p`` (eq. 10, per feature).

Shapes: leading batch dimensions broadcast; points ``(..., 3)`` in m, pixels in px, rates in
rad/s, information in the units of ``xi = [rho (m), phi (rad)]``.
"""

from __future__ import annotations

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import make_transform, se3_adjoint, skew


def camera_point(p_W, T_W_C) -> np.ndarray:
    """``p_C = R_C_W (p_W - t_W_C)``; ``p_W (..., 3)``, ``T_W_C (..., 4, 4)`` broadcast."""
    T_W_C = np.asarray(T_W_C, dtype=float)
    d = np.asarray(p_W, dtype=float) - T_W_C[..., :3, 3]
    return np.einsum("...ji,...j->...i", T_W_C[..., :3, :3], d)


def projection_jacobian(p_C, camera: CameraConfig) -> np.ndarray:
    """``Pi = db/dp_C``, ``(..., 2, 3)`` (px/m)."""
    p_C = np.asarray(p_C, dtype=float)
    x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
    Pi = np.zeros((*p_C.shape[:-1], 2, 3))
    Pi[..., 0, 0] = camera.fx_px / z
    Pi[..., 0, 2] = -camera.fx_px * x / z**2
    Pi[..., 1, 1] = camera.fy_px / z
    Pi[..., 1, 2] = -camera.fy_px * y / z**2
    return Pi


def pose_jacobian_world(p_W, T_W_C, camera: CameraConfig, origin_W=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``J_k = db/dxi`` ``(..., 2, 6)`` for ``T_W_B = Tr(o) exp(xi) Tr(-o) T~_W_B`` (o = 0: eq. 5)."""
    T_W_C = np.asarray(T_W_C, dtype=float)
    p_C = camera_point(p_W, T_W_C)
    q = np.asarray(p_W, dtype=float) - np.asarray(origin_W, dtype=float)
    A = np.concatenate([np.broadcast_to(np.eye(3), (*q.shape[:-1], 3, 3)), -skew(q)], axis=-1)
    R_C_W = np.swapaxes(T_W_C[..., :3, :3], -1, -2)
    return projection_jacobian(p_C, camera) @ (-(R_C_W @ A))


def point_jacobian_body(p_W, T_W_B, origin_W=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``J^p = dp_B/dxi = -R_B_W [I, -S(p_W - o)]`` ``(..., 3, 6)`` (eq. 8 for o = 0)."""
    T_W_B = np.asarray(T_W_B, dtype=float)
    q = np.asarray(p_W, dtype=float) - np.asarray(origin_W, dtype=float)
    A = np.concatenate([np.broadcast_to(np.eye(3), (*q.shape[:-1], 3, 3)), -skew(q)], axis=-1)
    return -(np.swapaxes(T_W_B[..., :3, :3], -1, -2) @ A)


def pose_jacobian_camera(p_C, camera: CameraConfig) -> np.ndarray:
    """``J_k = db/dxi_C`` ``(..., 2, 6)`` for the camera-centred ``T_W_C = T~_W_C exp(xi_C)``.

    ``dp_C/dxi_C = [-I, S(p_C)]``, so with ``xb = x/z, yb = y/z``:
    ``J_u = f_x [-1/z, 0, xb/z, xb yb, -(1 + xb^2), yb]`` and
    ``J_v = f_y [0, -1/z, yb/z, 1 + yb^2, -xb yb, -xb]``.
    """
    p_C = np.asarray(p_C, dtype=float)
    x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
    iz = 1.0 / z
    xb, yb = x * iz, y * iz
    zero = np.zeros_like(z)
    Ju = camera.fx_px * np.stack([-iz, zero, xb * iz, xb * yb, -(1.0 + xb * xb), yb], axis=-1)
    Jv = camera.fy_px * np.stack([zero, -iz, yb * iz, 1.0 + yb * yb, -xb * yb, -xb], axis=-1)
    return np.stack([Ju, Jv], axis=-2)


def depth_jacobian_camera(p_C, camera: CameraConfig) -> np.ndarray:
    """``d(disparity)/dxi_C`` ``(..., 6)`` (px) with ``d = f_x b / z``: ``-(f_x b / z^2) [0, 0, -1, -y, x, 0]``."""
    p_C = np.asarray(p_C, dtype=float)
    x, y, z = p_C[..., 0], p_C[..., 1], p_C[..., 2]
    k = -camera.fx_px * camera.stereo_baseline_m / z**2
    zero = np.zeros_like(z)
    return k[..., None] * np.stack([zero, zero, -np.ones_like(z), -y, x, zero], axis=-1)


def image_velocity(p_C, v_C, omega_C, camera: CameraConfig) -> np.ndarray:
    """``b_dot`` (px/s) ``(..., 2)`` of a static point seen by a camera moving at ``v_C``, ``omega_C`` (in C)."""
    p_C = np.asarray(p_C, dtype=float)
    p_dot = -np.cross(np.asarray(omega_C, dtype=float), p_C) - np.asarray(v_C, dtype=float)
    return np.einsum("...ij,...j->...i", projection_jacobian(p_C, camera), p_dot)


def blur_information(b_dot, sigma_px: float, exposure_s: float, sigma_blur_sq: float) -> np.ndarray:
    """``Sigma_b^-1`` ``(..., 2, 2)`` (1/px^2) of the anisotropic motion-blur model."""
    b_dot = np.asarray(b_dot, dtype=float)
    speed_sq = np.sum(b_dot * b_dot, axis=-1)
    s2 = sigma_blur_sq * exposure_s**2 * speed_sq
    c = s2 / (sigma_px**2 + s2)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(speed_sq[..., None] > 0.0, b_dot / np.sqrt(speed_sq)[..., None], 0.0)
    return (np.eye(2) - c[..., None, None] * u[..., :, None] * u[..., None, :]) / sigma_px**2


def stereo_information_C(p_C, camera: CameraConfig) -> np.ndarray:
    """Inverse of :meth:`CameraConfig.stereo_covariance_C`, ``(..., 3, 3)`` (1/m^2), without inverting."""
    p_C = np.asarray(p_C, dtype=float)
    z = p_C[..., 2]
    M = np.zeros((*p_C.shape[:-1], 3, 3))
    M[..., :2, :] = projection_jacobian(p_C, camera)
    M[..., 2, 2] = -camera.fx_px * camera.stereo_baseline_m / z**2
    w = 1.0 / np.array([camera.sigma_pixel_px, camera.sigma_pixel_px, camera.sigma_disparity_px]) ** 2
    return np.swapaxes(M, -1, -2) @ (w[:, None] * M)


def prior_information_camera(p_C, b_dot, camera: CameraConfig, sigma_px: float, exposure_s: float,
                             sigma_blur_sq: float) -> np.ndarray:
    """Per-feature ``J_k^T Sigma_b^-1 J_k`` ``(..., 6, 6)`` over ``xi_C`` (eq. 9 before the sum)."""
    J = pose_jacobian_camera(p_C, camera)
    W = blur_information(b_dot, sigma_px, exposure_s, sigma_blur_sq)
    return np.swapaxes(J, -1, -2) @ W @ J


def measurement_information_camera(p_C, camera: CameraConfig) -> np.ndarray:
    """Per-feature ``J^pT Sigma_m^-1 J^p`` ``(..., 6, 6)`` over ``xi_C`` (eq. 10 before the sum).

    In the camera-centred frame ``J^p`` maps through ``dp_C/dxi_C = [-I, S(p_C)]``; the body
    frame only rotates it (``p_B = T_B_C p_C``), which leaves ``J^pT Sigma_m^-1 J^p`` unchanged.
    """
    p_C = np.asarray(p_C, dtype=float)
    G = np.concatenate([np.broadcast_to(-np.eye(3), (*p_C.shape[:-1], 3, 3)), skew(p_C)], axis=-1)
    return np.swapaxes(G, -1, -2) @ stereo_information_C(p_C, camera) @ G


def adjoint_to_world(Lambda_C, T_W_C, origin_W=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Information over ``xi`` (about ``origin_W``) from information over ``xi_C``.

    ``xi = Ad xi_C`` with ``Ad = Ad(Tr(-o) T_W_C)``, so ``Lambda_xi = Ad^-T Lambda_C Ad^-1``.
    """
    T = np.asarray(T_W_C, dtype=float).copy()
    T = make_transform(T[..., :3, :3], T[..., :3, 3] - np.asarray(origin_W, dtype=float))
    Ad_inv = np.linalg.inv(se3_adjoint(T))
    return np.swapaxes(Ad_inv, -1, -2) @ Lambda_C @ Ad_inv
