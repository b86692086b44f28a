"""The ENU/FLU <-> NED/FRD adapter between covis and a PX4 vehicle.

covis thinks in the world W (ENU, z up) with FLU bodies. PX4 thinks in its local frame: NED
axes with the origin where its estimator started (the EKF origin, usually the take-off point).
This module is the only place where NED, FRD and w-first quaternions appear; everything it
returns to covis is ENU/FLU in W.

Frames:
    L  the vehicle's local frame written ENU-style (x east, y north, z up, origin = PX4's local
       origin). PX4's NED coordinates of a point are ``enu_to_ned(p_L)``.
    :class:`LocalFrame` places L in W: ``p_W = T_W_L @ p_L`` with ``T_W_L`` a yaw rotation about
    z by ``yaw_W_L_rad`` plus the ENU position ``p_W_origin`` of PX4's origin. The default is
    L = W (a vehicle that booted at the world origin facing the world's north).

All functions broadcast over leading batch axes: vectors are ``(..., 3)``, angles ``(...)``,
quaternions ``(..., 4)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from agent.geometry import (
    R_enu_flu_from_ned_frd,
    R_ned_frd_from_enu_flu,
    make_transform,
    matrix_from_quat_xyzw,
    quat_xyzw_from_matrix,
    rot_z,
    wrap_angle,
)
from agent.geometry import enu_to_ned as _enu_to_ned
from agent.geometry import ned_to_enu as _ned_to_enu

# SET_POSITION_TARGET_LOCAL_NED.type_mask "ignore" bits (POSITION_TARGET_TYPEMASK).
IGNORE_X = 1
IGNORE_Y = 2
IGNORE_Z = 4
IGNORE_VX = 8
IGNORE_VY = 16
IGNORE_VZ = 32
IGNORE_AX = 64
IGNORE_AY = 128
IGNORE_AZ = 256
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
IGNORE_POSITION = IGNORE_X | IGNORE_Y | IGNORE_Z
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCELERATION = IGNORE_AX | IGNORE_AY | IGNORE_AZ

# The three combinations the offboard client sends (all with yaw, without yaw rate).
MASK_POSITION = IGNORE_VELOCITY | IGNORE_ACCELERATION | IGNORE_YAW_RATE  # 0x09F8
MASK_POSITION_VELOCITY = IGNORE_ACCELERATION | IGNORE_YAW_RATE  # 0x09C0
MASK_POSITION_VELOCITY_ACCELERATION = IGNORE_YAW_RATE  # 0x0800

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8


@dataclass(frozen=True)
class LocalFrame:
    """Pose of a vehicle's local frame L in the world W: a yaw about z and an ENU origin.

    ``p_W_origin``: ENU position (m) in W of PX4's local origin. ``yaw_W_L_rad``: angle (rad,
    counter-clockwise about up) from W's x axis to L's x (east) axis; 0 when the vehicle's
    north is W's +y.
    """

    p_W_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_W_L_rad: float = 0.0
    _R_W_L: np.ndarray = field(init=False, repr=False, compare=False)
    _q_W_L: tuple[float, float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        p = tuple(float(v) for v in self.p_W_origin)
        if len(p) != 3 or not all(math.isfinite(v) for v in p) or not math.isfinite(self.yaw_W_L_rad):
            raise ValueError(f"LocalFrame needs a finite 3-vector origin and yaw, got {self.p_W_origin}, "
                             f"{self.yaw_W_L_rad}")
        object.__setattr__(self, "p_W_origin", p)
        R = rot_z(float(self.yaw_W_L_rad))
        R.setflags(write=False)
        object.__setattr__(self, "_R_W_L", R)
        half = 0.5 * float(self.yaw_W_L_rad)
        object.__setattr__(self, "_q_W_L", (0.0, 0.0, math.sin(half), math.cos(half)))

    @property
    def R_W_L(self) -> np.ndarray:
        """``(3, 3)`` rotation of L (ENU-style axes) in W."""
        return self._R_W_L

    @property
    def q_W_L(self) -> tuple[float, float, float, float]:
        """The rotation of :attr:`R_W_L` as a quaternion ``q_xyzw`` (scalars)."""
        return self._q_W_L

    @property
    def T_W_L(self) -> np.ndarray:
        """``(4, 4)`` transform mapping points in L (ENU-style) to W."""
        return make_transform(self._R_W_L, np.asarray(self.p_W_origin))


def position_to_ned(frame: LocalFrame, p_W: np.ndarray) -> np.ndarray:
    """PX4 local NED position (m) of world points ``p_W`` (ENU, m). ``(..., 3) -> (..., 3)``."""
    p_L = (np.asarray(p_W, dtype=float) - np.asarray(frame.p_W_origin)) @ frame.R_W_L
    return _enu_to_ned(p_L)


def position_from_ned(frame: LocalFrame, p_ned: np.ndarray) -> np.ndarray:
    """World ENU position (m) of PX4 local NED positions. ``(..., 3) -> (..., 3)``."""
    return _ned_to_enu(p_ned) @ frame.R_W_L.T + np.asarray(frame.p_W_origin)


def vector_to_ned(frame: LocalFrame, v_W: np.ndarray) -> np.ndarray:
    """A free vector (velocity m/s, acceleration m/s^2) from W (ENU) to PX4's NED axes."""
    return _enu_to_ned(np.asarray(v_W, dtype=float) @ frame.R_W_L)


def vector_from_ned(frame: LocalFrame, v_ned: np.ndarray) -> np.ndarray:
    """A free vector from PX4's NED axes to W (ENU)."""
    return _ned_to_enu(v_ned) @ frame.R_W_L.T


def yaw_to_ned(frame: LocalFrame, yaw_W_rad: np.ndarray) -> np.ndarray:
    """PX4 yaw (rad, from north, clockwise, in [-pi, pi)) of an ENU heading in W."""
    return wrap_angle(np.pi / 2.0 - (np.asarray(yaw_W_rad, dtype=float) - frame.yaw_W_L_rad))


def yaw_from_ned(frame: LocalFrame, yaw_ned_rad: np.ndarray) -> np.ndarray:
    """ENU heading in W (rad, from W's x axis, counter-clockwise, in [-pi, pi)) of a PX4 yaw."""
    return wrap_angle(np.pi / 2.0 - np.asarray(yaw_ned_rad, dtype=float) + frame.yaw_W_L_rad)


def yaw_rate_to_ned(yaw_rate_W_radps: np.ndarray) -> np.ndarray:
    """Yaw rate about down (NED) from a yaw rate about up (ENU): the sign flips."""
    return -np.asarray(yaw_rate_W_radps, dtype=float)


def quat_wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from scalar-last to MAVLink's scalar-first."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def quat_xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 4)`` quaternions from MAVLink's scalar-first to scalar-last."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def attitude_from_ned(frame: LocalFrame, q_wxyz_ned_frd: np.ndarray) -> np.ndarray:
    """``R_W_B`` (FLU body in W) from PX4's attitude quaternion (FRD body in local NED, w first).

    ``(..., 4) -> (..., 3, 3)``.
    """
    R_ned_frd = matrix_from_quat_xyzw(quat_xyzw_from_wxyz(q_wxyz_ned_frd))
    return frame.R_W_L @ R_enu_flu_from_ned_frd(R_ned_frd)


# The two constant rotations of attitude_from_ned as quaternions q_xyzw: ENU from NED (half a
# turn about (1, 1, 0) / sqrt 2) and FRD from FLU (half a turn about x).
_Q_ENU_NED = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
_Q_FRD_FLU = (1.0, 0.0, 0.0, 0.0)


def _quat_mul(a: tuple, b: tuple) -> tuple[float, float, float, float]:
    """Hamilton product ``a b`` of quaternions ``q_xyzw`` (scalars)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def attitude_one_from_ned(frame: LocalFrame, q1: float, q2: float, q3: float, q4: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """One ATTITUDE_QUATERNION (``q1..q4``: w, x, y, z of FRD in local NED, not necessarily
    unit) as ``(R_W_B (3, 3), q_xyzw (4,) with w >= 0)`` of the FLU body in W.

    The same rotation as :func:`attitude_from_ned` and :func:`agent.geometry.quat_xyzw_from_matrix`
    of it, composed as quaternions on scalars: the offboard client applies this 50 times a second,
    where the batch functions' numpy calls on one quaternion took 67 us (a third of the client
    thread's work in an 8-agent swarm); this takes a few.
    """
    inv = 1.0 / math.sqrt(q1 * q1 + q2 * q2 + q3 * q3 + q4 * q4)
    x, y, z, w = _quat_mul(_quat_mul(frame.q_W_L, _Q_ENU_NED),
                           _quat_mul((q2 * inv, q3 * inv, q4 * inv, q1 * inv), _Q_FRD_FLU))
    n = 1.0 / math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        n = -n
    x, y, z, w = x * n, y * n, z * n, w * n
    R = np.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
                  [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
                  [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)]])
    return R, np.array([x, y, z, w])


def attitude_to_ned(frame: LocalFrame, R_W_B: np.ndarray) -> np.ndarray:
    """PX4's attitude quaternion (FRD in local NED, w first, w >= 0) of an FLU body ``R_W_B``."""
    R_L_B = frame.R_W_L.T @ np.asarray(R_W_B, dtype=float)
    return quat_wxyz_from_xyzw(quat_xyzw_from_matrix(R_ned_frd_from_enu_flu(R_L_B)))


@dataclass(frozen=True)
class TrackingSetpoint:
    """A reference state for the vehicle, in W (ENU): what the offboard client streams.

    ``p_W`` position (m); ``v_W`` velocity (m/s) and ``a_W`` acceleration (m/s^2) are
    feed-forward terms (``a_W`` needs ``v_W``, as PX4 takes acceleration only together with
    velocity in the combinations the client sends); ``yaw_rad`` ENU heading, or None to let
    PX4 keep its current heading.
    """

    p_W: np.ndarray
    v_W: np.ndarray | None = None
    a_W: np.ndarray | None = None
    yaw_rad: float | None = None

    def __post_init__(self):
        for name in ("p_W", "v_W", "a_W"):
            value = getattr(self, name)
            if value is None:
                if name == "p_W":
                    raise ValueError("TrackingSetpoint.p_W is required")
                continue
            arr = np.array(value, dtype=float).reshape(-1)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"TrackingSetpoint.{name} must be 3 finite numbers, got {value!r}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.a_W is not None and self.v_W is None:
            raise ValueError("TrackingSetpoint.a_W needs v_W (PX4 takes acceleration only with velocity)")
        if self.yaw_rad is not None:
            if not math.isfinite(self.yaw_rad):
                raise ValueError(f"TrackingSetpoint.yaw_rad must be finite, got {self.yaw_rad!r}")
            object.__setattr__(self, "yaw_rad", float(self.yaw_rad))


class NedSetpoint(NamedTuple):
    """The fields of one SET_POSITION_TARGET_LOCAL_NED (frame MAV_FRAME_LOCAL_NED)."""

    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float


def setpoint_to_ned(frame: LocalFrame, sp: TrackingSetpoint) -> NedSetpoint:
    """Convert a world setpoint into PX4's local NED fields with the matching type mask.

    Position only -> 0x09F8, with velocity -> 0x09C0, with velocity and acceleration -> 0x0800;
    a setpoint without yaw also sets the yaw-ignore bit. Ignored fields are sent as 0.
    """
    x, y, z = (float(c) for c in position_to_ned(frame, sp.p_W))
    vx = vy = vz = afx = afy = afz = 0.0
    if sp.v_W is None:
        mask = MASK_POSITION
    else:
        vx, vy, vz = (float(c) for c in vector_to_ned(frame, sp.v_W))
        if sp.a_W is None:
            mask = MASK_POSITION_VELOCITY
        else:
            afx, afy, afz = (float(c) for c in vector_to_ned(frame, sp.a_W))
            mask = MASK_POSITION_VELOCITY_ACCELERATION
    yaw = 0.0
    if sp.yaw_rad is None:
        mask |= IGNORE_YAW
    else:
        yaw = float(yaw_to_ned(frame, sp.yaw_rad))
    return NedSetpoint(mask, x, y, z, vx, vy, vz, afx, afy, afz, yaw, 0.0)
