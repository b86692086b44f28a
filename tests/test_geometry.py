"""SO(3)/SE(3) helpers against closed forms, scipy and invariants."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from agent import geometry as g


def _twist_hat(xi):
    M = np.zeros((4, 4))
    M[:3, :3] = g.skew(xi[3:])
    M[:3, 3] = xi[:3]
    return M


def test_skew_is_cross_product(rng):
    v, w = rng.normal(size=(2, 50, 3))
    np.testing.assert_allclose(g.skew(v) @ w[..., None], np.cross(v, w)[..., None], atol=1e-12)
    np.testing.assert_allclose(g.unskew(g.skew(v)), v, atol=0)


@pytest.mark.parametrize("scale", [1e-9, 1e-6, 1e-3, 0.5, 2.0, 3.1])
def test_so3_exp_matches_matrix_exponential(rng, scale):
    phi = rng.normal(size=(20, 3))
    phi = scale * phi / np.linalg.norm(phi, axis=-1, keepdims=True)
    R = g.so3_exp(phi)
    for p, Ri in zip(phi, R, strict=True):
        np.testing.assert_allclose(Ri, expm(g.skew(p)), atol=1e-13)
    np.testing.assert_allclose(g.so3_log(R), phi, atol=1e-10)


def test_so3_log_near_pi_and_identity(rng):
    axes = rng.normal(size=(30, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    for theta in [np.pi, np.pi - 1e-7, np.pi - 1e-4, 1e-12, 0.0]:
        phi = theta * axes
        back = g.so3_log(g.so3_exp(phi))
        # at exactly pi the sign of the axis is ambiguous; compare rotations then
        np.testing.assert_allclose(g.so3_exp(back), g.so3_exp(phi), atol=1e-9)
        assert np.all(np.linalg.norm(back, axis=-1) <= np.pi + 1e-9)
        if theta < np.pi - 1e-6:
            np.testing.assert_allclose(back, phi, atol=1e-8)


def test_se3_exp_log_against_scipy(rng):
    xi = rng.normal(size=(25, 6))
    T = g.se3_exp(xi)
    for x, Ti in zip(xi, T, strict=True):
        np.testing.assert_allclose(Ti, expm(_twist_hat(x)), atol=1e-12)
        L = logm(Ti).real
        np.testing.assert_allclose(g.se3_log(Ti), np.concatenate([L[:3, 3], g.unskew(L[:3, :3])]), atol=1e-8)
    np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-10)


def test_left_jacobian_is_derivative_of_exp(rng):
    # exp(phi + d) ~= exp(J_l(phi) d) exp(phi)
    phi = rng.normal(size=3)
    d = 1e-7 * rng.normal(size=3)
    lhs = g.so3_exp(phi + d) @ g.so3_exp(phi).T
    np.testing.assert_allclose(g.so3_log(lhs), g.so3_left_jacobian(phi) @ d, atol=1e-13)
    np.testing.assert_allclose(g.so3_left_jacobian(phi) @ g.so3_left_jacobian_inv(phi), np.eye(3), atol=1e-12)


def test_transforms_compose_invert_and_map_points(rng):
    T_A_B = g.se3_exp(rng.normal(size=(4, 6)))
    p_B = rng.normal(size=(4, 7, 3))
    p_A = g.transform_points(T_A_B, p_B)
    loop = np.stack([[Ti[:3, :3] @ p + Ti[:3, 3] for p in pb] for Ti, pb in zip(T_A_B, p_B, strict=True)])
    np.testing.assert_allclose(p_A, loop, atol=1e-12)
    np.testing.assert_allclose(g.transform_points(g.invert_transform(T_A_B), p_A), p_B, atol=1e-12)
    np.testing.assert_allclose(g.invert_transform(T_A_B) @ T_A_B, np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)


def test_adjoint_conjugates_twists(rng):
    T = g.se3_exp(rng.normal(size=6))
    xi = rng.normal(size=6)
    np.testing.assert_allclose(g.se3_exp(g.se3_adjoint(T) @ xi), T @ g.se3_exp(xi) @ g.invert_transform(T), atol=1e-12)


def test_left_perturbation_convention():
    # A pure translation perturbation moves the body's origin in the world frame.
    T = g.make_transform(g.rot_z(0.7), [1.0, 2.0, 3.0])
    T2 = g.perturb_left(np.array([0.5, 0, 0, 0, 0, 0]), T)
    np.testing.assert_allclose(T2[:3, 3], [1.5, 2.0, 3.0])
    np.testing.assert_allclose(T2[:3, :3], T[:3, :3])


def test_quaternions_match_scipy(rng):
    R = Rotation.random(100, random_state=1).as_matrix()
    q = g.quat_xyzw_from_matrix(R)
    ref = Rotation.from_matrix(R).as_quat()  # scipy is scalar-last
    ref = np.where(ref[:, 3:4] < 0, -ref, ref)
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(g.matrix_from_quat_xyzw(q), R, atol=1e-12)
    # 180-degree rotations exercise the non-trace pivots
    for axis in np.eye(3):
        Rpi = g.so3_exp(np.pi * axis)
        np.testing.assert_allclose(g.matrix_from_quat_xyzw(g.quat_xyzw_from_matrix(Rpi)), Rpi, atol=1e-12)


def test_elementary_rotations_and_yaw():
    np.testing.assert_allclose(g.rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(g.rot_x(np.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(g.rot_y(np.pi / 2) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    assert np.isclose(g.yaw_of(g.rot_z(2.0) @ g.rot_y(0.3)), 2.0)
    np.testing.assert_allclose(g.wrap_angle([np.pi, -np.pi, 3 * np.pi + 0.1]), [-np.pi, -np.pi, -np.pi + 0.1])


def test_project_to_so3_and_orthonormality(rng):
    R = g.so3_exp(rng.normal(size=(10, 3)))
    assert g.orthonormality_error(R).max() < 1e-14
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    P = g.project_to_so3(noisy)
    assert g.orthonormality_error(P).max() < 1e-12
    assert np.abs(P - R).max() < 1e-2
    reflect = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(g.project_to_so3(reflect)) > 0


def test_enu_ned_conversions():
    # East 1, north 2, up 3 -> north 2, east 1, down -3
    np.testing.assert_allclose(g.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(g.ned_to_enu(g.enu_to_ned([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    # Facing north in ENU is yaw pi/2; in NED it is heading 0.
    assert np.isclose(g.yaw_ned_from_enu(np.pi / 2), 0.0)
    assert np.isclose(g.yaw_ned_from_enu(0.0), np.pi / 2)  # east
    # The FRD attitude of a level body facing east (ENU yaw 0) is a 90 deg NED heading.
    R_ned_frd = g.R_ned_frd_from_enu_flu(np.eye(3))
    np.testing.assert_allclose(R_ned_frd, g.rot_z(np.pi / 2), atol=1e-15)
    R = g.so3_exp(np.array([0.3, -0.2, 1.1]))
    np.testing.assert_allclose(g.R_enu_flu_from_ned_frd(g.R_ned_frd_from_enu_flu(R)), R, atol=1e-15)
    assert np.isclose(g.yaw_of(g.R_ned_frd_from_enu_flu(g.rot_z(0.4))), g.yaw_ned_from_enu(0.4))


@pytest.mark.parametrize("shape, axis", [((7, 3), 1), ((7, 3), -1), ((4, 5, 3), 2), ((4, 5, 3), 0), ((3,), -1)])
@pytest.mark.parametrize("keepdims", [False, True])
def test_row_norm_is_numpy_norm_bit_for_bit(rng, shape, axis, keepdims):
    x = rng.normal(size=shape) * 10.0 ** rng.integers(-8, 8, size=shape)
    want = np.linalg.norm(x, axis=axis, keepdims=keepdims)
    got = g.row_norm(x, axis=axis, keepdims=keepdims)
    assert np.shape(got) == np.shape(want) and np.array_equal(got, want)
