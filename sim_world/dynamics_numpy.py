"""The numpy reference of :class:`~sim_world.dynamics.QuadrotorFleet`'s cascade.

The fleet runs its sub-steps compiled (:mod:`sim_world.dynamics_kernel`) where numba is there
and its ground is one that the kernel can evaluate; otherwise, or with ``compiled=False``, it runs
them here, as whole-array numpy operations over the vehicles. This path is also the reference that
the kernel is tested against (equal to rounding; tests/test_sim_dynamics_kernel.py), so the two
must change together.

:class:`NumpyCascade` is a mixin of the fleet: it reads and writes the fleet's state arrays
(``p``, ``v``, ``R``, ``w``, ``f``, ``a``, ``integ``, ``gust``, ``hold_p``, ``hold_yaw``,
``yaw_sp``, ``had_setpoint``, ``on_ground``, ``_thrust_sp``), its gains and its step counter, and
calls its ``ground_height`` and ``_settle``. Frames: W is ENU, B is FLU; units SI.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.geometry import project_to_so3, yaw_of
from sim_world.vehicle_types import Setpoint

RENORMALISE_EVERY = 256  # sub-steps between re-orthonormalisations of R (both paths)


class NumpyCascade:
    """The fleet's command packing and sub-step in numpy (mixin of QuadrotorFleet)."""

    def _command(self, setpoints: Sequence[Setpoint | None], armed: np.ndarray) -> _Command:
        """Pack the setpoints into per-axis arrays and the masks the cascade needs (once per step).

        Built straight into the compiled kernel's two ``(n, 12)`` arrays (see
        :meth:`_Command.packed`); the numpy path's per-axis fields are views of them. Columns:
        ``[p (3), v (3), a (3), yaw, yaw rate, 0]``, NaN = not commanded until replaced by 0.
        """
        n = self.n
        if len(setpoints) != n:
            raise ValueError(f"{len(setpoints)} setpoints for {n} vehicles")
        raw = np.full((n, 12), np.nan)
        raw[:, 11] = 0.0
        present = np.zeros(n, dtype=bool)
        for i, sp in enumerate(setpoints):
            if sp is None:
                continue
            present[i] = True
            if sp.p_W is not None:
                raw[i, 0:3] = sp.p_W
            if sp.v_W is not None:
                raw[i, 3:6] = sp.v_W
            if sp.a_W is not None:
                raw[i, 6:9] = sp.a_W
            if sp.yaw_rad is not None:
                raw[i, 9] = sp.yaw_rad
            if sp.yaw_rate_radps is not None:
                raw[i, 10] = sp.yaw_rate_radps
        # Latch the hold position/heading when a vehicle's setpoint goes away, and hold them.
        lost = ~present & self.had_setpoint
        if lost.any():
            self.hold_p[lost] = self.p[lost]
            self.hold_yaw[lost] = yaw_of(self.R[lost])
        self.had_setpoint = present
        if not present.all():
            absent = ~present
            raw[absent, 0:3] = self.hold_p[absent]
            raw[absent, 9] = self.hold_yaw[absent]
        # Setpoints hold no infinities (Setpoint rejects them), so "finite" is "not NaN" and a
        # plain np.where does what nan_to_num did, at a fraction of its call overhead.
        has = np.isfinite(raw)
        vals = np.where(has, raw, 0.0)
        has_p, has_v, has_a = has[:, 0:3], has[:, 3:6], has[:, 6:9]
        acc_only = ~has_p & ~has_v & has_a
        flags = np.empty((n, 12), dtype=np.int64)
        flags[:, 0:3] = has_p
        flags[:, 3:6] = acc_only
        flags[:, 6:9] = ~acc_only
        flags[:, 9:11] = has[:, 9:11]
        flags[:, 11] = armed
        return _Command(
            has_p=has_p,
            p=vals[:, 0:3],
            # Velocity term: feed-forward with a position, the setpoint without, zero with nothing.
            v=vals[:, 3:6],
            a=vals[:, 6:9],
            acc_only=acc_only,
            closed=~acc_only,
            has_yaw=has[:, 9],
            yaw=vals[:, 9],
            has_rate=has[:, 10],
            rate=vals[:, 10],
            armed=armed.copy(),
            packed_f=vals,
            packed_b=flags,
        )

    def _substep(self, h: float, cmd: _Command) -> None:
        P = self.params
        if self._steps % self._outer_every == 0:
            self._outer(h * self._outer_every, cmd)
        f_cmd, w_cmd = self._inner(cmd)
        f_cmd[~cmd.armed] = 0.0
        w_cmd[~cmd.armed] = 0.0
        # Actuators: first-order lags, discretised exactly.
        self.f += (f_cmd - self.f) * (1.0 - math.exp(-h / P.thrust_time_constant_s))
        self.w += (w_cmd - self.w) * (1.0 - math.exp(-h / P.rate_time_constant_s))
        # Wind: Ornstein-Uhlenbeck gusts around the mean, acting through rotor drag.
        if P.gust_sigma_mps > 0:
            decay = math.exp(-h / P.gust_time_constant_s)
            self.gust = decay * self.gust + (P.gust_sigma_mps * math.sqrt(1 - decay * decay)) * \
                self._rng.standard_normal((self.n, 3))
        wind = self._wind_mean + self.gust
        # Rigid body (semi-implicit Euler; exact rotation update).
        acc = self.f[:, None] * self.R[:, :, 2] - P.drag_per_s * (self.v - wind)
        acc[:, 2] -= P.gravity_mps2
        p_prev_xy = self.p[:, :2].copy()
        was_on_ground = self.on_ground.copy()
        self.v += acc * h
        self.p += self.v * h
        self.R = self.R @ _exp_so3(self.w * h)
        self.a = acc
        self._steps += 1
        if self._steps % RENORMALISE_EVERY == 0:  # rounding slowly un-orthonormalises products of rotations
            self.R = project_to_so3(self.R)
        self._ground_contact(p_prev_xy, was_on_ground)

    def _outer(self, h: float, cmd: _Command) -> None:
        """Position and velocity loops (run every ``_outer_every`` sub-steps, ``h`` apart): the
        thrust-vector setpoint and the heading setpoint."""
        P = self.params
        g = P.gravity_mps2
        # 1. position P (+ velocity feed-forward); velocity-only axes take the velocity setpoint.
        v_sp = np.where(cmd.has_p, self._kp * (cmd.p - self.p) + cmd.v, cmd.v)
        v_sp[cmd.acc_only] = 0.0
        vxy2 = v_sp[:, 0] ** 2 + v_sp[:, 1] ** 2
        too_fast = vxy2 > P.vel_max_xy_mps**2
        if too_fast.any():
            v_sp[too_fast, :2] *= (P.vel_max_xy_mps / np.sqrt(vxy2[too_fast]))[:, None]
        np.clip(v_sp[:, 2], -P.vel_max_down_mps, P.vel_max_up_mps, out=v_sp[:, 2])
        # 2. velocity PID (+ acceleration feed-forward). The integrator is frozen while landed
        #    (PX4 resets it in the landed state) and unused on open-loop axes.
        e_v = v_sp - self.v
        self.integ += self._ki * e_v * h
        self.integ[self.on_ground] = 0.0
        self.integ[cmd.acc_only] = 0.0
        np.clip(self.integ, -P.vel_integral_max_mps2, P.vel_integral_max_mps2, out=self.integ)
        a_sp = np.where(cmd.closed, self._kv * e_v + self.integ - self._kd * self.a, 0.0) + cmd.a
        # 3. thrust vector: tilt limit, then cut the horizontal part first when saturated.
        thrust = a_sp
        thrust[:, 2] = np.clip(thrust[:, 2] + g, 0.1 * g, P.thrust_max_mps2)  # cannot pull down
        horiz = np.sqrt(thrust[:, 0] ** 2 + thrust[:, 1] ** 2)
        max_h = np.minimum(thrust[:, 2] * self._tan_tilt,
                           np.sqrt(np.maximum(P.thrust_max_mps2**2 - thrust[:, 2] ** 2, 0.0)))
        cut = horiz > max_h
        if cut.any():
            thrust[cut, :2] *= (max_h[cut] / horiz[cut])[:, None]
        self._thrust_sp = thrust
        # Heading: commanded, else integrate the commanded rate, else keep; on the ground with no
        # heading command it follows the vehicle.
        self.yaw_sp = np.where(cmd.has_yaw, cmd.yaw,
                               np.where(cmd.has_rate, self.yaw_sp + cmd.rate * h, self.yaw_sp))
        follow = self.on_ground & ~cmd.has_yaw
        self.yaw_sp[follow] = np.arctan2(self.R[follow, 1, 0], self.R[follow, 0, 0])

    def _inner(self, cmd: _Command) -> tuple[np.ndarray, np.ndarray]:
        """Thrust and attitude loops (every sub-step): collective thrust and body-rate commands."""
        P = self.params
        thrust = self._thrust_sp
        z_d = thrust / np.sqrt(np.einsum("ij,ij->i", thrust, thrust))[:, None]
        # Collective thrust: the desired vector projected on the current body z (as PX4 does).
        z_b = self.R[:, :, 2]
        f_cmd = np.clip(np.einsum("ij,ij->i", thrust, z_b), P.thrust_min_mps2, P.thrust_max_mps2)
        # Landed without a climb demand: idle thrust (PX4's land detector keeps the motors at idle).
        f_cmd[self.on_ground & (thrust[:, 2] <= P.gravity_mps2)] = P.thrust_min_mps2
        # 4. attitude P, tilt first (PX4 AttitudeControl): the shortest arc from the body z to the
        #    desired z, and the heading error about the body z. With PX4's yaw weight w the yaw part
        #    of its mixed setpoint is w * e_yaw at gain K_yaw / w, i.e. K_yaw * e_yaw for small
        #    errors, which is what is applied here.
        axis_W = _cross(z_b, z_d)
        sin_a = np.sqrt(np.einsum("ij,ij->i", axis_W, axis_W))
        angle = np.arctan2(sin_a, np.einsum("ij,ij->i", z_b, z_d))
        tilt_W = axis_W * (angle / np.maximum(sin_a, 1e-12))[:, None]
        yaw_now = np.arctan2(self.R[:, 1, 0], self.R[:, 0, 0])
        yaw_err = (self.yaw_sp - yaw_now + math.pi) % (2 * math.pi) - math.pi
        # The heading error is corrected about the body z, the thrust axis, so that turning does
        # not swing the tilt (and the thrust's horizontal part) around the world z; only the yaw
        # rate feed-forward is applied about the world z, whose body-frame axis is R^T e_z (the
        # third row of R), as PX4 does.
        e_z_B = self.R[:, 2, :]
        w_cmd = self._katt_rp * np.einsum("nji,nj->ni", self.R, tilt_W)
        w_cmd += cmd.rate[:, None] * e_z_B
        w_cmd[:, 2] += self._katt_yaw * yaw_err
        np.clip(w_cmd, -self._rate_max, self._rate_max, out=w_cmd)
        return f_cmd, w_cmd

    def _ground_contact(self, p_prev_xy: np.ndarray, was_on_ground: np.ndarray) -> None:
        """Vehicles at or below the ground rest on it; one already resting does not slide."""
        z_ground = self.ground_height(self.p[:, :2]) + self.params.landing_gear_height_m
        touch = self.p[:, 2] <= z_ground
        if touch.any():
            keep = touch & was_on_ground
            self.p[keep, :2] = p_prev_xy[keep]
            self._settle(touch, z_ground)
        self.on_ground = touch


@dataclass(frozen=True)
class _Command:
    """Per-axis setpoint arrays of one fleet step (NaN replaced by 0 and masks)."""

    has_p: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    acc_only: np.ndarray
    closed: np.ndarray
    has_yaw: np.ndarray
    yaw: np.ndarray
    has_rate: np.ndarray
    rate: np.ndarray
    armed: np.ndarray
    packed_f: np.ndarray  # (n, 12), the fields above are views of these two
    packed_b: np.ndarray

    def packed(self) -> tuple[np.ndarray, np.ndarray]:
        """``(n, 12)`` floats ``[p, v, a, yaw, rate, 0]`` and ints ``[has_p, acc_only, closed,
        has_yaw, has_rate, armed]`` for the compiled kernel."""
        return self.packed_f, self.packed_b


_I1, _I2 = [1, 2, 0], [2, 0, 1]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of ``(n, 3)`` arrays (np.cross is slow for small batches)."""
    return a[:, _I1] * b[:, _I2] - a[:, _I2] * b[:, _I1]


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues for ``(n, 3)`` rotation vectors (a lean version of agent.geometry.so3_exp)."""
    theta2 = np.einsum("ij,ij->i", phi, phi)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    S = np.zeros((phi.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.eye(3) + A[:, None, None] * S + B[:, None, None] * (S @ S)
