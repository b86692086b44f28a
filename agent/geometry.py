"""SO(3) and SE(3) helpers, batched over leading axes.

Conventions (the project's, see README):

* ``T_A_B`` is a ``(..., 4, 4)`` homogeneous transform mapping points in B to A:
  ``p_A = T_A_B @ p_B``. Compose only when inner letters match: ``T_W_C = T_W_B @ T_B_C``.
* Twists are ``xi = [rho, phi]`` (translation first), applied as *left* perturbations:
  ``T = se3_exp(xi) @ T_est`` (the paper's eq. 5-6).
* Quaternions are ``q_xyzw`` (scalar last) everywhere outside the MAVLink adapter.
* World W is ENU (z up), bodies are FLU. The NED/FRD helpers at the end exist for the
  MAVLink adapter only; no NED-valued quantity should travel anywhere else.

All functions accept arbitrary leading batch dimensions and never loop in Python.
"""

from __future__ import annotations

import numpy as np

# Below this rotation angle (rad) the closed forms switch to Taylor series; the series are
# accurate to well below float64 epsilon here.
_SMALL_ANGLE = 1e-5


def row_norm(x: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """Euclidean norms along ``axis`` of a float array: ``np.linalg.norm(x, axis=axis)``'s
    arithmetic exactly (the same products and the same reduction), without its argument
    handling, which costs more than the work on the few-element rows of the hot paths."""
    return np.sqrt(np.add.reduce(x * x, axis=axis, keepdims=keepdims))


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``S(v)`` with ``S(v) @ w == cross(v, w)``. ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def unskew(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` (uses the antisymmetric part). ``(..., 3, 3) -> (..., 3)``."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]],
        axis=-1,
    )


def angle_coefficients(theta: np.ndarray):
    """A = sin(t)/t, B = (1-cos t)/t^2, C = (t - sin t)/t^3, stable near zero."""
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    t2 = t * t
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(t) / t)
    B = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(t)) / t2)
    C = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (t - np.sin(t)) / (t2 * t))
    return A, B, C


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: rotation vector (rad) to rotation matrix. ``(..., 3) -> (..., 3, 3)``."""
    phi = np.asarray(phi, dtype=float)
    theta = row_norm(phi)[..., None, None]
    A, B, _ = angle_coefficients(theta)
    S = skew(phi)
    return np.eye(3) + A * S + B * (S @ S)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to rotation vector with angle in [0, pi]. ``(..., 3, 3) -> (..., 3)``.

    Near pi the antisymmetric part vanishes, so the axis is taken from the symmetric part
    ``(R + I) / 2 = a a^T`` (largest diagonal column) and its sign from the antisymmetric part.
    """
    R = np.asarray(R, dtype=float)
    cos_theta = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    w = unskew(R)  # = sin(theta) * axis
    # atan2 stays well conditioned near 0 and pi, where arccos loses half the digits.
    theta = np.arctan2(row_norm(w), cos_theta)
    small = theta < _SMALL_ANGLE
    sin_theta = np.sin(theta)
    # Generic branch: phi = theta / sin(theta) * w.
    safe_sin = np.where(small | (sin_theta < 1e-6), 1.0, sin_theta)
    phi = (np.where(small, 1.0 + theta**2 / 6.0, theta / safe_sin))[..., None] * w
    near_pi = (~small) & (theta > np.pi - 1e-3)
    if np.any(near_pi):
        Rp = R[near_pi]
        Bsym = 0.5 * (Rp + np.swapaxes(Rp, -1, -2))
        # (R + R^T)/2 = cos(t) I + (1 - cos t) a a^T  ->  a a^T = (sym - cos I) / (1 - cos)
        ct = cos_theta[near_pi][..., None, None]
        aa = (Bsym - ct * np.eye(3)) / (1.0 - ct)
        idx = np.argmax(np.diagonal(aa, axis1=-2, axis2=-1), axis=-1)
        col = np.take_along_axis(aa, idx[:, None, None].repeat(3, axis=1), axis=2)[..., 0]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.sign(np.sum(axis * w[near_pi], axis=-1))
        sign = np.where(sign == 0, 1.0, sign)
        phi[near_pi] = (sign * theta[near_pi])[:, None] * axis
    return phi


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian ``J_l(phi) = I + B S + C S^2`` of SO(3). ``(..., 3) -> (..., 3, 3)``."""
    phi = np.asarray(phi, dtype=float)
    theta = row_norm(phi)[..., None, None]
    _, B, C = angle_coefficients(theta)
    S = skew(phi)
    return np.eye(3) + B * S + C * (S @ S)


def so3_left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian ``I - S/2 + D S^2`` with ``D = (1 - A/(2B)) / t^2``."""
    phi = np.asarray(phi, dtype=float)
    theta = row_norm(phi)[..., None, None]
    A, B, _ = angle_coefficients(theta)
    small = theta < _SMALL_ANGLE
    t2 = np.where(small, 1.0, theta * theta)
    D = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, (1.0 - A / (2.0 * B)) / t2)
    S = skew(phi)
    return np.eye(3) - 0.5 * S + D * (S @ S)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble ``(..., 4, 4)`` transforms from ``(..., 3, 3)`` rotations and ``(..., 3)`` translations."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros((*shape, 4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T_A_B: np.ndarray) -> np.ndarray:
    """``T_B_A`` from ``T_A_B`` using the rotation's transpose (exact for rigid transforms)."""
    T_A_B = np.asarray(T_A_B, dtype=float)
    R_B_A = np.swapaxes(T_A_B[..., :3, :3], -1, -2)
    return make_transform(R_B_A, -np.einsum("...ij,...j->...i", R_B_A, T_A_B[..., :3, 3]))


def transform_points(T_A_B: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """Map points ``p_B`` of shape ``(..., n, 3)`` through ``T_A_B`` of shape ``(..., 4, 4)``.

    The batch dimensions of ``T_A_B`` broadcast against the leading dimensions of ``p_B``
    (everything before the point axis). Returns ``(..., n, 3)`` in frame A.
    """
    T_A_B = np.asarray(T_A_B, dtype=float)
    p_B = np.asarray(p_B, dtype=float)
    R = T_A_B[..., None, :3, :3]
    t = T_A_B[..., None, :3, 3]
    return np.einsum("...ij,...j->...i", R, p_B) + t


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Exponential of a twist ``xi = [rho, phi]``: ``R = exp(phi)``, ``t = J_l(phi) rho``.

    ``(..., 6) -> (..., 4, 4)``.
    """
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., :3], xi[..., 3:]
    t = np.einsum("...ij,...j->...i", so3_left_jacobian(phi), rho)
    return make_transform(so3_exp(phi), t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`se3_exp`. ``(..., 4, 4) -> (..., 6)`` as ``[rho, phi]``."""
    T = np.asarray(T, dtype=float)
    phi = so3_log(T[..., :3, :3])
    rho = np.einsum("...ij,...j->...i", so3_left_jacobian_inv(phi), T[..., :3, 3])
    return np.concatenate([rho, phi], axis=-1)


def perturb_left(xi: np.ndarray, T_est: np.ndarray) -> np.ndarray:
    """Left perturbation ``exp(xi) @ T_est`` (eq. 5)."""
    return se3_exp(xi) @ np.asarray(T_est, dtype=float)


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint of T for ``[rho, phi]`` twists: ``exp(Ad_T xi) = T exp(xi) T^-1``. ``(...,6,6)``."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros((*T.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = skew(t) @ R
    return Ad


def rot_x(angle_rad: np.ndarray) -> np.ndarray:
    """Rotation about x by ``angle_rad``. ``(...,) -> (..., 3, 3)``."""
    return _rot_axis(angle_rad, 0)


def rot_y(angle_rad: np.ndarray) -> np.ndarray:
    """Rotation about y by ``angle_rad``. ``(...,) -> (..., 3, 3)``."""
    return _rot_axis(angle_rad, 1)


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """Rotation about z by ``angle_rad`` (yaw in ENU). ``(...,) -> (..., 3, 3)``."""
    return _rot_axis(angle_rad, 2)


def _rot_axis(angle_rad, axis: int) -> np.ndarray:
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.zeros((*a.shape, 3, 3))
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def yaw_of(R_W_B: np.ndarray) -> np.ndarray:
    """Heading (rad, ENU, about z) of the body x axis projected on the horizontal plane."""
    R_W_B = np.asarray(R_W_B, dtype=float)
    return np.arctan2(R_W_B[..., 1, 0], R_W_B[..., 0, 0])


def quat_xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``q_xyzw`` with non-negative w from a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate formulas; pick the numerically largest denominator per element.
    cand = np.stack(
        [
            np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1], 1.0 + tr], axis=-1),
            np.stack([1.0 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                      R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] - R[..., 1, 2]], axis=-1),
            np.stack([R[..., 0, 1] + R[..., 1, 0], 1.0 - m00 + m11 - m22,
                      R[..., 1, 2] + R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0]], axis=-1),
            np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                      1.0 - m00 - m11 + m22, R[..., 1, 0] - R[..., 0, 1]], axis=-1),
        ],
        axis=-2,
    )
    pivots = np.stack([1.0 + tr, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22,
                       1.0 - m00 - m11 + m22], axis=-1)
    k = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, k[..., None, None].repeat(4, axis=-1), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def matrix_from_quat_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix from a (not necessarily unit) quaternion ``q_xyzw``."""
    q = np.asarray(q_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def orthonormality_error(R: np.ndarray) -> np.ndarray:
    """Max-abs deviation of ``R^T R`` from I, plus ``|det R - 1|``; 0 for a rotation."""
    R = np.asarray(R, dtype=float)
    dev = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    return dev + np.abs(np.linalg.det(R) - 1.0)


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to ``M`` by SVD, with the determinant forced to +1."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros((*np.shape(d), 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


# --- ENU/FLU <-> NED/FRD: for the MAVLink adapter only ------------------------------------

# p_NED = P @ p_ENU (swap x/y, negate z). P is its own inverse.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# p_FLU = Q @ p_FRD (negate y and z). Q is its own inverse.
FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v_ENU: np.ndarray) -> np.ndarray:
    """Vectors (positions, velocities, accelerations) from ENU to NED. ``(..., 3)``."""
    return np.asarray(v_ENU, dtype=float) @ ENU_TO_NED.T


def ned_to_enu(v_NED: np.ndarray) -> np.ndarray:
    """Vectors from NED to ENU. ``(..., 3)``."""
    return np.asarray(v_NED, dtype=float) @ ENU_TO_NED.T


def R_ned_frd_from_enu_flu(R_ENU_FLU: np.ndarray) -> np.ndarray:
    """Attitude of an FRD body in NED from the same body's FLU attitude in ENU."""
    return ENU_TO_NED @ np.asarray(R_ENU_FLU, dtype=float) @ FRD_TO_FLU


def R_enu_flu_from_ned_frd(R_NED_FRD: np.ndarray) -> np.ndarray:
    """Inverse of :func:`R_ned_frd_from_enu_flu`."""
    return ENU_TO_NED @ np.asarray(R_NED_FRD, dtype=float) @ FRD_TO_FLU


def yaw_ned_from_enu(yaw_enu_rad: np.ndarray) -> np.ndarray:
    """Heading measured from north, clockwise (NED), from ENU yaw (from east, counter-clockwise)."""
    return wrap_angle(np.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float))


def yaw_enu_from_ned(yaw_ned_rad: np.ndarray) -> np.ndarray:
    """Inverse of :func:`yaw_ned_from_enu` (the map is an involution)."""
    return yaw_ned_from_enu(yaw_ned_rad)


def wrap_angle(a_rad: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
