"""The quadrotor's data types: setpoints (PX4 offboard semantics), parameters and state.

Frames: W is ENU (z up), B is FLU. Units SI. :mod:`sim_world.dynamics` integrates them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agent.geometry import rot_z, yaw_of
from protocol.config import require
from protocol.errors import InputError

GroundFn = Callable[[np.ndarray], np.ndarray]
"""Ground height (m) under horizontal positions ``(n, 2)`` -> ``(n,)``."""


def _vector_or_none(value, name: str) -> np.ndarray | None:
    if value is None:
        return None
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise InputError(f"Setpoint.{name}", f"expected 3 values, got shape {np.shape(value)}")
    if np.isinf(arr).any():
        raise InputError(f"Setpoint.{name}", "must be finite or NaN (NaN = axis not commanded)")
    arr.flags.writeable = False
    return arr


def _scalar_or_none(value, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"Setpoint.{name}", f"expected a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise InputError(f"Setpoint.{name}", "must be finite")
    return float(value)


@dataclass(frozen=True, eq=False)
class Setpoint:
    """What the position controller is asked to track, in W (ENU).

    Each field may be ``None`` (not commanded); vector entries may be NaN (that axis not
    commanded), as in PX4's trajectory setpoint. ``p_W`` (m), ``v_W`` (m/s), ``a_W`` (m/s^2):
    position, velocity, acceleration; with a position, velocity and acceleration are
    feed-forward. ``yaw_rad`` (ENU heading) and ``yaw_rate_radps``: with both, the rate is
    feed-forward; with only the rate, the yaw setpoint integrates it.
    """

    p_W: np.ndarray | None = None
    v_W: np.ndarray | None = None
    a_W: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None

    def __post_init__(self) -> None:
        for name in ("p_W", "v_W", "a_W"):
            object.__setattr__(self, name, _vector_or_none(getattr(self, name), name))
        for name in ("yaw_rad", "yaw_rate_radps"):
            object.__setattr__(self, name, _scalar_or_none(getattr(self, name), name))

    @classmethod
    def from_checked(cls, p_W: np.ndarray | None = None, v_W: np.ndarray | None = None,
                     a_W: np.ndarray | None = None, yaw_rad: float | None = None,
                     yaw_rate_radps: float | None = None) -> Setpoint:
        """A setpoint from values that already pass the checks, without running them again.

        For code that derives a setpoint from a checked one at every control step (the world's
        frame change): vectors must be fresh ``(3,)`` float64 arrays the caller gives away
        (they are frozen here, as the constructor freezes its copies) with no infinities,
        scalars floats or None. The result equals ``Setpoint(...)`` of the same values.
        """
        sp = object.__new__(cls)
        for name, vec in (("p_W", p_W), ("v_W", v_W), ("a_W", a_W)):
            if vec is not None:
                vec.flags.writeable = False
            object.__setattr__(sp, name, vec)
        object.__setattr__(sp, "yaw_rad", yaw_rad)
        object.__setattr__(sp, "yaw_rate_radps", yaw_rate_radps)
        return sp

    @classmethod
    def hold(cls, p_W, yaw_rad: float | None = None) -> Setpoint:
        """Hold a position (and a heading, if given)."""
        return cls(p_W=p_W, yaw_rad=yaw_rad)


@dataclass(frozen=True)
class QuadrotorParams:
    """Quadrotor and controller parameters. Gains and limits default to PX4's multicopter defaults.

    Vehicle: thrust between ``thrust_min_mps2`` (armed idle) and ``thrust_max_mps2`` (a
    thrust-to-weight ratio of about 2.5), body-rate limits 220/220/200 deg/s, rate and thrust
    lags of 30 ms and 20 ms, linear rotor drag 0.3 /s. Controller: MPC_XY_P 0.95, MPC_Z_P 1.0,
    MPC_XY_VEL_P/I/D_ACC 1.8/0.4/0.2, MPC_Z_VEL_P/I/D_ACC 4.0/2.0/0.0, speeds 12 (horizontal),
    3 (up), 1.5 (down) m/s, 45 deg tilt, MC_ROLL_P/MC_PITCH_P 6.5, MC_YAW_P 2.8.
    Wind: none by default (``gust_sigma_mps`` 0). The rigid body, thrust and attitude loops run
    at ``physics_rate_hz``; the position and velocity loops at ``position_rate_hz`` (PX4 runs them
    at its estimator's rate, 100-250 Hz).
    """

    gravity_mps2: float = 9.81
    thrust_min_mps2: float = 1.0
    thrust_max_mps2: float = 25.0
    rate_max_radps: tuple[float, float, float] = (3.84, 3.84, 3.49)
    rate_time_constant_s: float = 0.03
    thrust_time_constant_s: float = 0.02
    drag_per_s: float = 0.3
    landing_gear_height_m: float = 0.05
    pos_gain_xy: float = 0.95
    pos_gain_z: float = 1.0
    vel_p_xy: float = 1.8
    vel_i_xy: float = 0.4
    vel_d_xy: float = 0.2
    vel_p_z: float = 4.0
    vel_i_z: float = 2.0
    vel_d_z: float = 0.0
    vel_integral_max_mps2: float = 5.0
    vel_max_xy_mps: float = 12.0
    vel_max_up_mps: float = 3.0
    vel_max_down_mps: float = 1.5
    tilt_max_rad: float = math.radians(45.0)
    att_gain_roll_pitch: float = 6.5
    att_gain_yaw: float = 2.8
    physics_rate_hz: float = 250.0
    position_rate_hz: float = 125.0
    wind_mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma_mps: float = 0.0
    gust_time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        require(self.gravity_mps2 > 0, "gravity_mps2", "must be positive")
        require(0 <= self.thrust_min_mps2 < self.gravity_mps2, "thrust_min_mps2", "must be in [0, g)")
        require(self.thrust_max_mps2 > self.gravity_mps2, "thrust_max_mps2", "must exceed g to fly")
        require(all(r > 0 for r in self.rate_max_radps), "rate_max_radps", "must be positive")
        require(self.rate_time_constant_s > 0, "rate_time_constant_s", "must be positive")
        require(self.thrust_time_constant_s > 0, "thrust_time_constant_s", "must be positive")
        require(self.drag_per_s >= 0, "drag_per_s", "must be non-negative")
        require(self.landing_gear_height_m >= 0, "landing_gear_height_m", "must be non-negative")
        for name in ("pos_gain_xy", "pos_gain_z", "vel_p_xy", "vel_p_z", "att_gain_roll_pitch", "att_gain_yaw"):
            require(getattr(self, name) > 0, name, "must be positive")
        for name in ("vel_i_xy", "vel_d_xy", "vel_i_z", "vel_d_z", "vel_integral_max_mps2"):
            require(getattr(self, name) >= 0, name, "must be non-negative")
        for name in ("vel_max_xy_mps", "vel_max_up_mps", "vel_max_down_mps"):
            require(getattr(self, name) > 0, name, "must be positive")
        require(0 < self.tilt_max_rad < math.pi / 2, "tilt_max_rad", "must be in (0, pi/2)")
        require(self.physics_rate_hz >= 200, "physics_rate_hz", "must be at least 200 Hz")
        require(0 < self.position_rate_hz <= self.physics_rate_hz, "position_rate_hz",
                "must be positive and at most physics_rate_hz")
        require(self.gust_sigma_mps >= 0, "gust_sigma_mps", "must be non-negative")
        require(self.gust_time_constant_s > 0, "gust_time_constant_s", "must be positive")


@dataclass(frozen=True, eq=False)
class QuadrotorState:
    """Kinematic state: ``p_W`` (m), ``v_W`` (m/s), attitude ``R_W_B``, ``omega_B`` (rad/s), thrust (m/s^2)."""

    p_W: np.ndarray
    v_W: np.ndarray
    R_W_B: np.ndarray
    omega_B: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_mps2: float = 0.0

    def __post_init__(self) -> None:
        for name, shape in (("p_W", (3,)), ("v_W", (3,)), ("R_W_B", (3, 3)), ("omega_B", (3,))):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != shape or not np.isfinite(arr).all():
                raise InputError(f"QuadrotorState.{name}", f"expected finite values of shape {shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "thrust_mps2", float(self.thrust_mps2))

    @property
    def T_W_B(self) -> np.ndarray:
        """The pose as a ``(4, 4)`` transform."""
        T = np.eye(4)
        T[:3, :3] = self.R_W_B
        T[:3, 3] = self.p_W
        return T

    @property
    def yaw_rad(self) -> float:
        return float(yaw_of(self.R_W_B))

    @classmethod
    def at_rest(cls, p_W, yaw_rad: float = 0.0) -> QuadrotorState:
        """Level, still, motors off, at ``p_W`` (put it on the ground: see :meth:`Quadrotor.resting`)."""
        return cls(p_W=p_W, v_W=np.zeros(3), R_W_B=rot_z(yaw_rad), thrust_mps2=0.0)

    @classmethod
    def hovering(cls, p_W, yaw_rad: float = 0.0, gravity_mps2: float = 9.81) -> QuadrotorState:
        """Level and still in the air with hover thrust."""
        return cls(p_W=p_W, v_W=np.zeros(3), R_W_B=rot_z(yaw_rad), thrust_mps2=gravity_mps2)
