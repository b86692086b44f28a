"""SET_POSITION_TARGET_LOCAL_NED as PX4's receiver reads it: the type mask, the frames it
takes (LOCAL_NED, BODY_NED), the pairs its multicopter controller needs, and the values no
flight asks for (:func:`parse_position_target`)."""

from __future__ import annotations

import math

import numpy as np

from agent.geometry import R_ned_frd_from_enu_flu
from agent.mavlink_frames import (
    FORCE_SET,
    IGNORE_ACCELERATION,
    IGNORE_AX,
    IGNORE_AY,
    IGNORE_AZ,
    IGNORE_VELOCITY,
    IGNORE_VX,
    IGNORE_VY,
    IGNORE_VZ,
    IGNORE_X,
    IGNORE_Y,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    IGNORE_Z,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    LocalFrame,
    position_from_ned,
    vector_from_ned,
    yaw_from_ned,
)
from sim_world.dynamics import Setpoint

# Setpoint and command values beyond these are corrupt or hostile, not a flight: refused.
MAX_POSITION_M = 1e5
MAX_SPEED_MPS = 1e3
MAX_ACCELERATION_MPS2 = 1e3
MAX_YAW_RAD = 100.0


class SetpointRejection(Exception):
    """Why a SET_POSITION_TARGET_LOCAL_NED was refused (``reason``: frame, force, empty, pair, value)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def parse_position_target(msg, frame: LocalFrame, R_W_B: np.ndarray) -> Setpoint:
    """Turn a SET_POSITION_TARGET_LOCAL_NED into a world setpoint as PX4's receiver does.

    MAV_FRAME_LOCAL_NED: every axis whose ignore bit is clear is commanded (NaN = not
    commanded, per axis). MAV_FRAME_BODY_NED: position is ignored, velocity and acceleration
    are body FRD vectors (ignored components zero) rotated by the attitude. Refused (raises
    :class:`SetpointRejection`): other frames; FORCE together with an acceleration; nothing
    commanded; x/y (or vx/vy, ax/ay) not given as a pair, as PX4's multicopter controller needs;
    infinite values, and absurd ones (beyond ``MAX_POSITION_M``, ``MAX_SPEED_MPS``,
    ``MAX_ACCELERATION_MPS2``, ``MAX_YAW_RAD``: no flight asks for those, a corrupt or hostile
    sender does).
    """
    mask = int(msg.type_mask)
    values = np.array([msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz], dtype=float)
    limits = np.repeat([MAX_POSITION_M, MAX_SPEED_MPS, MAX_ACCELERATION_MPS2], 3)
    with np.errstate(invalid="ignore"):
        absurd = bool((np.abs(values) > limits).any())  # NaN compares False: NaN means "not commanded"
    if np.isinf(values).any() or absurd or math.isinf(msg.yaw) or math.isinf(msg.yaw_rate) or \
            abs(msg.yaw) > MAX_YAW_RAD or abs(msg.yaw_rate) > MAX_YAW_RAD:
        raise SetpointRejection("value")
    bits = (IGNORE_X, IGNORE_Y, IGNORE_Z, IGNORE_VX, IGNORE_VY, IGNORE_VZ, IGNORE_AX, IGNORE_AY, IGNORE_AZ)
    if msg.coordinate_frame == MAV_FRAME_LOCAL_NED:
        axes = np.where([bool(mask & b) for b in bits], np.nan, values)
        p_ned, v_ned, a_ned = axes[0:3], axes[3:6], axes[6:9]
    elif msg.coordinate_frame == MAV_FRAME_BODY_NED:
        zeroed = np.where([bool(mask & b) for b in bits], 0.0, values)
        R_ned_frd = _R_ned_frd(frame, R_W_B)
        p_ned = np.full(3, np.nan)
        v_ned = R_ned_frd @ zeroed[3:6] if (mask & IGNORE_VELOCITY) != IGNORE_VELOCITY else np.full(3, np.nan)
        a_ned = R_ned_frd @ zeroed[6:9] if (mask & IGNORE_ACCELERATION) != IGNORE_ACCELERATION else np.full(3, np.nan)
    else:
        raise SetpointRejection("frame")
    has_p, has_v, has_a = (bool(np.isfinite(x).any()) for x in (p_ned, v_ned, a_ned))
    if has_a and mask & FORCE_SET:
        raise SetpointRejection("force")
    if not (has_p or has_v or has_a):
        raise SetpointRejection("empty")
    for vec in (p_ned, v_ned, a_ned):
        if np.isfinite(vec[0]) != np.isfinite(vec[1]):
            raise SetpointRejection("pair")
    p_W = position_from_ned(frame, p_ned) if has_p else None
    v_W = vector_from_ned(frame, v_ned) if has_v else None
    a_W = vector_from_ned(frame, a_ned) if has_a else None
    yaw = None if mask & IGNORE_YAW or math.isnan(msg.yaw) else float(yaw_from_ned(frame, msg.yaw))
    rate = None if mask & IGNORE_YAW_RATE or math.isnan(msg.yaw_rate) else -float(msg.yaw_rate)
    return Setpoint(p_W=p_W, v_W=v_W, a_W=a_W, yaw_rad=yaw, yaw_rate_radps=rate)


def _R_ned_frd(frame: LocalFrame, R_W_B: np.ndarray) -> np.ndarray:
    return R_ned_frd_from_enu_flu(frame.R_W_L.T @ R_W_B)
