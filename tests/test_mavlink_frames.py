"""ENU/FLU <-> NED/FRD adapter: known answers, round trips, batch == loop, type masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.geometry import quat_xyzw_from_matrix, rot_x, rot_y, rot_z, so3_exp
from agent.mavlink_frames import (
    IGNORE_YAW,
    MASK_POSITION,
    MASK_POSITION_VELOCITY,
    MASK_POSITION_VELOCITY_ACCELERATION,
    LocalFrame,
    TrackingSetpoint,
    attitude_from_ned,
    attitude_one_from_ned,
    attitude_to_ned,
    position_from_ned,
    position_to_ned,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_wxyz,
    setpoint_to_ned,
    vector_from_ned,
    vector_to_ned,
    yaw_from_ned,
    yaw_rate_to_ned,
    yaw_to_ned,
)


def test_type_masks_are_px4s_documented_values():
    assert MASK_POSITION == 0x09F8
    assert MASK_POSITION_VELOCITY == 0x09C0
    assert MASK_POSITION_VELOCITY_ACCELERATION == 0x0800


def test_aligned_frame_positions_known_answers():
    frame = LocalFrame((10.0, 20.0, 0.5))
    np.testing.assert_allclose(position_to_ned(frame, [11.0, 22.0, 1.5]), [2.0, 1.0, -1.0])
    np.testing.assert_allclose(position_from_ned(frame, [2.0, 1.0, -1.0]), [11.0, 22.0, 1.5])
    np.testing.assert_allclose(position_to_ned(LocalFrame(), [1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])


def test_rotated_frame_known_answer():
    # L's east axis points along W's +y: a point 1 m along W's y is 1 m east of PX4's origin.
    frame = LocalFrame((0.0, 0.0, 0.0), math.pi / 2)
    np.testing.assert_allclose(position_to_ned(frame, [0.0, 1.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)
    # W's +x is then L's south: NED north = -1.
    np.testing.assert_allclose(vector_to_ned(frame, [1.0, 0.0, 0.0]), [-1.0, 0.0, 0.0], atol=1e-12)


def test_yaw_known_answers_and_rates():
    aligned = LocalFrame()
    assert yaw_to_ned(aligned, 0.0) == pytest.approx(math.pi / 2)  # facing east
    assert yaw_to_ned(aligned, math.pi / 2) == pytest.approx(0.0)  # facing north
    assert yaw_from_ned(aligned, math.pi / 2) == pytest.approx(0.0)
    assert yaw_rate_to_ned(0.3) == pytest.approx(-0.3)  # counter-clockwise from above = negative about down
    turned = LocalFrame((0, 0, 0), 0.4)
    for yaw in np.linspace(-3, 3, 13):
        assert float(yaw_from_ned(turned, yaw_to_ned(turned, yaw))) == pytest.approx(yaw, abs=1e-12)


def test_attitude_known_answers():
    frame = LocalFrame()
    # FLU body facing east, level: in NED the FRD body is yawed +90 deg about down.
    q = attitude_to_ned(frame, np.eye(3))
    np.testing.assert_allclose(q, [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)], atol=1e-12)
    # Facing north with an FLU roll of +0.3 rad (left side up) is an FRD roll of +0.3 (right wing down).
    q = attitude_to_ned(frame, rot_z(math.pi / 2) @ rot_x(0.3))
    np.testing.assert_allclose(q, [math.cos(0.15), math.sin(0.15), 0.0, 0.0], atol=1e-12)
    # Nose up (FLU pitch about the left axis, -0.2 rad in FLU) is a positive FRD pitch.
    q = attitude_to_ned(frame, rot_z(math.pi / 2) @ rot_y(-0.2))
    np.testing.assert_allclose(q, [math.cos(0.1), 0.0, math.sin(0.1), 0.0], atol=1e-12)


def test_attitude_round_trip_batch_equals_loop(rng):
    frame = LocalFrame((1.0, -2.0, 0.3), 0.7)
    R = so3_exp(rng.normal(size=(20, 3)))
    q = attitude_to_ned(frame, R)
    assert q.shape == (20, 4)
    np.testing.assert_allclose(attitude_from_ned(frame, q), R, atol=1e-12)
    for i in range(20):
        np.testing.assert_allclose(attitude_to_ned(frame, R[i]), q[i], atol=1e-12)
    assert np.all(q[:, 0] >= 0)


def test_one_attitude_on_scalars_equals_the_batch_path(rng):
    """The offboard client's per-message path (quaternions on scalars) against the batch path
    (rotation matrices, then Shepperd's method), for unnormalised quaternions of either sign
    in rotated frames; and a known answer: level, facing east in W = L."""
    for _ in range(200):
        frame = LocalFrame((0.5, -1.0, 0.2), float(rng.uniform(-4.0, 4.0)))
        q_wxyz = rng.normal(size=4) * rng.uniform(0.6, 1.9)
        R, q = attitude_one_from_ned(frame, *q_wxyz)
        np.testing.assert_allclose(R, attitude_from_ned(frame, q_wxyz), atol=1e-12)
        np.testing.assert_allclose(q, quat_xyzw_from_matrix(R), atol=1e-12)
        assert q[3] >= 0.0 and abs(np.linalg.norm(q) - 1.0) < 1e-12
    east = attitude_to_ned(LocalFrame(), np.eye(3))
    R, q = attitude_one_from_ned(LocalFrame(), *(-2.0 * east))  # -q is the same rotation
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(q, [0.0, 0.0, 0.0, 1.0], atol=1e-12)


def test_positions_and_vectors_round_trip_batch_equals_loop(rng):
    frame = LocalFrame((3.0, 4.0, -1.0), -1.1)
    p = rng.normal(size=(7, 5, 3))
    ned = position_to_ned(frame, p)
    np.testing.assert_allclose(position_from_ned(frame, ned), p, atol=1e-12)
    np.testing.assert_allclose(vector_from_ned(frame, vector_to_ned(frame, p)), p, atol=1e-12)
    for i in range(7):
        for j in range(5):
            np.testing.assert_allclose(position_to_ned(frame, p[i, j]), ned[i, j], atol=1e-12)
    # Distances are preserved (a rigid map), the vertical is negated.
    np.testing.assert_allclose(np.linalg.norm(ned[..., :2] - position_to_ned(frame, frame.p_W_origin)[:2], axis=-1),
                               np.linalg.norm(p[..., :2] - np.array(frame.p_W_origin)[:2], axis=-1))
    np.testing.assert_allclose(ned[..., 2], -(p[..., 2] - frame.p_W_origin[2]))


def test_quaternion_reordering():
    q = np.array([[0.1, 0.2, 0.3, 0.9]])
    np.testing.assert_array_equal(quat_wxyz_from_xyzw(q), [[0.9, 0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(quat_xyzw_from_wxyz(quat_wxyz_from_xyzw(q)), q)


def test_setpoint_to_ned_chooses_the_mask_and_converts():
    frame = LocalFrame((1.0, 1.0, 0.0))
    ned = setpoint_to_ned(frame, TrackingSetpoint([2.0, 3.0, 1.5], yaw_rad=0.0))
    assert ned.type_mask == MASK_POSITION
    assert (ned.x, ned.y, ned.z) == pytest.approx((2.0, 1.0, -1.5))
    assert ned.yaw == pytest.approx(math.pi / 2)
    ned = setpoint_to_ned(frame, TrackingSetpoint([1, 1, 1], v_W=[0.5, 0.0, 0.2], yaw_rad=0.0))
    assert ned.type_mask == MASK_POSITION_VELOCITY
    assert (ned.vx, ned.vy, ned.vz) == pytest.approx((0.0, 0.5, -0.2))
    ned = setpoint_to_ned(frame, TrackingSetpoint([1, 1, 1], v_W=[0, 0, 0], a_W=[0.0, 1.0, -0.5], yaw_rad=1.0))
    assert ned.type_mask == MASK_POSITION_VELOCITY_ACCELERATION
    assert (ned.afx, ned.afy, ned.afz) == pytest.approx((1.0, 0.0, 0.5))
    assert setpoint_to_ned(frame, TrackingSetpoint([1, 1, 1])).type_mask == MASK_POSITION | IGNORE_YAW


@pytest.mark.parametrize("kwargs", [
    {"p_W": None},
    {"p_W": [1.0, 2.0]},
    {"p_W": [1.0, np.nan, 0.0]},
    {"p_W": [0, 0, 0], "a_W": [0, 0, 1]},
    {"p_W": [0, 0, 0], "yaw_rad": math.inf},
])
def test_tracking_setpoint_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        TrackingSetpoint(**kwargs)


def test_local_frame_rejects_bad_values():
    with pytest.raises(ValueError):
        LocalFrame((0.0, math.nan, 0.0))
    with pytest.raises(ValueError):
        LocalFrame((0.0, 0.0))
