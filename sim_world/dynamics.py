"""Quadrotor dynamics driven by a PX4-like multicopter cascade, batched over vehicles.

The vehicle is a rigid body with mass-normalised collective thrust ``f`` (m/s^2) along its body
z axis and body rates ``omega_B`` that follow their setpoint with a first-order lag (an ideal
inner rate loop). Around it runs the cascade of PX4's multicopter position controller:

1. position P: ``v_sp = K_p (p_sp - p) + v_ff``, limited to the horizontal / up / down speeds;
2. velocity PID: ``a_sp = K_v e_v + K_i int(e_v) - K_d a + a_ff``, integrator clamped and frozen
   while landed;
3. thrust vector ``a_sp + g e_z`` with the tilt limited to ``tilt_max_rad`` and the horizontal
   part cut first when the thrust saturates (vertical priority), plus the yaw setpoint;
4. attitude P, tilt first as in PX4 (the shortest arc from body z to the desired z, plus the
   heading error corrected about the body z, the thrust axis, so that turning does not swing
   the tilt around), giving a body-rate setpoint (with the yaw-rate feed-forward about the
   world z, as PX4 applies it) clipped to the rate limits;
5. first-order rate response and first-order thrust response, within ``[f_min, f_max]``.

One design choice differs from PX4 on purpose: the attitude setpoint tilts along the full
thrust vector ``a_sp + g e_z`` (a geometric controller), where PX4 tilts by the horizontal
acceleration over g to stay robust to a mis-estimated hover thrust. The simulator knows its
hover thrust exactly, so the full vector tracks aggressive feed-forward better.

Setpoints follow PX4's offboard semantics per axis: a NaN entry (or ``None`` for the whole
vector) means "not commanded". An axis with a position is position-controlled (velocity and
acceleration then act as feed-forward); an axis with only a velocity is velocity-controlled;
an axis with only an acceleration is driven open loop; an axis with nothing is held at zero
velocity. ``setpoint=None`` while armed holds the position latched when the setpoint went away
(on the ground it idles). Disarmed, the motors are off: the vehicle falls and rests.

Ground contact: the body origin rests ``landing_gear_height_m`` above the ground height (a flat
floor at z = 0 unless a ``ground`` function is given). On touchdown the vehicle stops, levels
(keeping its yaw) and stays until the thrust lifts it. Wind is a mean plus Ornstein-Uhlenbeck
gusts acting through linear rotor drag. Integration is semi-implicit Euler at
``physics_rate_hz`` (>= 200 Hz) with exact exponential updates for the first-order lags and the
rotation; the position and velocity loops run at ``position_rate_hz`` (default 125 Hz, every
second physics step), the thrust and attitude loops at the physics rate.

Frames: W is ENU (z up), B is FLU. Units SI. The data types (:class:`Setpoint`,
:class:`QuadrotorParams`, :class:`QuadrotorState`) live in :mod:`sim_world.vehicle_types` and
are re-exported here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.geometry import project_to_so3, rot_z, yaw_of
from sim_world import dynamics_kernel as _dk
from sim_world.scene import Scene, SceneGround
from sim_world.vehicle_types import GroundFn, QuadrotorParams, QuadrotorState, Setpoint

_RENORMALISE_EVERY = 256  # sub-steps between re-orthonormalisations of R
_NO_NOISE = np.zeros((1, 0, 0))  # the kernel reads no gust draws without gusts
_NAN3, _NAN6 = (math.nan,) * 3, (math.nan,) * 6


def flat_ground(xy: np.ndarray) -> np.ndarray:
    """The default ground: a floor at z = 0."""
    return np.zeros(np.shape(xy)[0])


class QuadrotorFleet:
    """``n`` quadrotors stepped together (one vectorised cascade for all of them).

    ``rng`` drives the wind gusts only; without gusts the fleet is deterministic. Each vehicle's
    command is a :class:`Setpoint` (or ``None``) and an armed flag, given per step.

    The sub-steps run compiled (:mod:`sim_world.dynamics_kernel`) when numba is there and the
    ground is flat or a :class:`~sim_world.scene.SceneGround`, which the kernel evaluates
    itself; otherwise, or with ``compiled=False``, in numpy (the reference; equal to rounding).
    """

    def __init__(
        self,
        params: QuadrotorParams,
        states: Sequence[QuadrotorState],
        rng: np.random.Generator | None = None,
        *,
        ground: GroundFn | None = None,
        compiled: bool | None = None,
    ):
        self.params = params
        self.n = len(states)
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._ground = ground or flat_ground
        self.p = np.array([s.p_W for s in states], dtype=float).reshape(self.n, 3)
        self.v = np.array([s.v_W for s in states], dtype=float).reshape(self.n, 3)
        self.R = np.array([s.R_W_B for s in states], dtype=float).reshape(self.n, 3, 3)
        self.w = np.array([s.omega_B for s in states], dtype=float).reshape(self.n, 3)
        self.f = np.array([s.thrust_mps2 for s in states], dtype=float).reshape(self.n)
        self.a = np.zeros((self.n, 3))  # last acceleration, for the velocity loop's D term
        self.integ = np.zeros((self.n, 3))
        self.gust = np.zeros((self.n, 3))
        self.hold_p = self.p.copy()
        self.hold_yaw = yaw_of(self.R)
        self.yaw_sp = self.hold_yaw.copy()
        self.had_setpoint = np.zeros(self.n, dtype=bool)
        self.on_ground = np.zeros(self.n, dtype=bool)
        self._steps = 0
        self._settle_on_ground()
        self._kp = np.array([params.pos_gain_xy, params.pos_gain_xy, params.pos_gain_z])
        self._kv = np.array([params.vel_p_xy, params.vel_p_xy, params.vel_p_z])
        self._ki = np.array([params.vel_i_xy, params.vel_i_xy, params.vel_i_z])
        self._kd = np.array([params.vel_d_xy, params.vel_d_xy, params.vel_d_z])
        self._katt_rp = params.att_gain_roll_pitch
        self._katt_yaw = params.att_gain_yaw
        self._rate_max = np.array(params.rate_max_radps)
        self._tan_tilt = math.tan(params.tilt_max_rad)
        self._outer_every = max(1, round(params.physics_rate_hz / params.position_rate_hz))
        self._thrust_sp = np.tile([0.0, 0.0, params.gravity_mps2], (self.n, 1))
        self._wind_mean = np.asarray(params.wind_mean_mps, dtype=float)
        packed = None
        if ground is None or ground is flat_ground:
            packed = SceneGround(Scene(), 0.0)
        elif isinstance(ground, SceneGround):
            packed = ground
        self._compiled = (_dk.HAVE_NUMBA if compiled is None else compiled) and packed is not None
        if self._compiled:
            self._packed_ground = packed.scene.packed
            self._par = self._kernel_par(packed.default_m)
            self._par_by_h: dict[float, np.ndarray] = {}
            self._gains = np.array([self._kp, self._kv, self._ki, self._kd, self._rate_max, self._wind_mean])

    # --- state access -----------------------------------------------------------------

    def state(self, i: int) -> QuadrotorState:
        return QuadrotorState(self.p[i], self.v[i], self.R[i], self.w[i], self.f[i])

    def set_state(self, i: int, state: QuadrotorState) -> None:
        """Teleport vehicle ``i`` (controller memory is reset; ground contact re-evaluated)."""
        self.p[i], self.v[i], self.R[i], self.w[i], self.f[i] = (
            state.p_W, state.v_W, state.R_W_B, state.omega_B, state.thrust_mps2)
        self.integ[i] = 0.0
        self.a[i] = 0.0
        self.hold_p[i] = state.p_W
        self.hold_yaw[i] = self.yaw_sp[i] = yaw_of(state.R_W_B)
        self.had_setpoint[i] = False
        self.on_ground[i] = False
        self._settle_on_ground(np.arange(self.n) == i)

    def ground_height(self, xy: np.ndarray) -> np.ndarray:
        return np.asarray(self._ground(np.asarray(xy, dtype=float).reshape(-1, 2)), dtype=float)

    # --- stepping ---------------------------------------------------------------------

    def step(self, dt_s: float, setpoints: Sequence[Setpoint | None], armed) -> None:
        """Advance all vehicles by ``dt_s`` under constant commands (sub-stepped at the physics rate)."""
        if not dt_s > 0:
            return
        armed = np.asarray(armed, dtype=bool)
        if armed.shape != (self.n,):
            armed = np.broadcast_to(armed, (self.n,))
        n_sub = max(1, math.ceil(dt_s * self.params.physics_rate_hz - 1e-9))
        h = dt_s / n_sub
        if self._compiled:
            self._run_compiled(n_sub, h, *self._packed_command(setpoints, armed))
            return
        cmd = self._command(setpoints, armed)
        for _ in range(n_sub):
            self._substep(h, cmd)

    def _kernel_par(self, ground_default_m: float) -> np.ndarray:
        """The kernel's scalar parameters that do not depend on the step (see dynamics_kernel)."""
        P, par = self.params, np.zeros(_dk.PAR_SIZE)
        par[_dk.G], par[_dk.THRUST_MIN], par[_dk.THRUST_MAX] = P.gravity_mps2, P.thrust_min_mps2, P.thrust_max_mps2
        par[_dk.THRUST_MAX2] = P.thrust_max_mps2**2
        par[_dk.VEL_MAX_XY], par[_dk.VEL_MAX_XY2] = P.vel_max_xy_mps, P.vel_max_xy_mps**2
        par[_dk.VEL_UP], par[_dk.VEL_DOWN] = P.vel_max_up_mps, P.vel_max_down_mps
        par[_dk.INTEG_MAX], par[_dk.TAN_TILT] = P.vel_integral_max_mps2, self._tan_tilt
        par[_dk.KATT_RP], par[_dk.KATT_YAW] = self._katt_rp, self._katt_yaw
        par[_dk.DRAG], par[_dk.GEAR], par[_dk.G_MIN] = P.drag_per_s, P.landing_gear_height_m, 0.1 * P.gravity_mps2
        par[_dk.GROUND_DEFAULT] = ground_default_m
        return par

    def _run_compiled(self, n_sub: int, h: float, cmd_f: np.ndarray, cmd_b: np.ndarray) -> None:
        """The sub-steps in the compiled kernel, on the fleet's arrays (in place); ``cmd_f``,
        ``cmd_b``: the command as :meth:`_Command.packed` gives it."""
        P = self.params
        # Step-dependent scalars, computed in Python exactly as the numpy path computes them;
        # a world steps with a few distinct sub-step lengths only, so they are kept per h.
        par = self._par_by_h.get(h)
        if par is None:
            par = self._par.copy()
            par[_dk.H], par[_dk.H_OUTER] = h, h * self._outer_every
            par[_dk.K_F] = 1.0 - math.exp(-h / P.thrust_time_constant_s)
            par[_dk.K_W] = 1.0 - math.exp(-h / P.rate_time_constant_s)
            if P.gust_sigma_mps > 0:
                decay = math.exp(-h / P.gust_time_constant_s)
                par[_dk.GUST_DECAY], par[_dk.GUST_SCALE] = decay, P.gust_sigma_mps * math.sqrt(1 - decay * decay)
            else:
                par[_dk.GUST_SCALE] = 0.0
            if len(self._par_by_h) < 64:
                self._par_by_h[h] = par
        if P.gust_sigma_mps > 0:
            noise = self._rng.standard_normal((n_sub, self.n, 3))  # the same stream as n_sub draws of (n, 3)
        else:
            noise = _NO_NOISE
        for name in ("p", "v", "R", "w", "f", "a", "integ", "gust", "_thrust_sp", "yaw_sp", "on_ground"):
            arr = getattr(self, name)  # the numpy path may have replaced an array by a non-contiguous one
            if not arr.flags.c_contiguous or not arr.flags.writeable:
                setattr(self, name, np.ascontiguousarray(arr).copy())
        j = 0
        while j < n_sub:
            done = _dk.run_substeps(n_sub - j, self._steps, self._outer_every, _RENORMALISE_EVERY, par, self._gains,
                                    cmd_f, cmd_b, noise[j:], self.p, self.v, self.R, self.w, self.f, self.a,
                                    self.integ, self.gust, self._thrust_sp, self.yaw_sp, self.on_ground,
                                    self._packed_ground)
            j += done
            self._steps += done
            if self._steps % _RENORMALISE_EVERY == 0:
                # (The numpy path re-orthonormalises before the ground contact of this sub-step;
                # for a vehicle that touched down in it the two differ by rounding.)
                self.R = np.ascontiguousarray(project_to_so3(self.R))

    def _packed_command(self, setpoints: Sequence[Setpoint | None], armed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``self._command(setpoints, armed).packed()`` (the same bits, the same holds latched),
        built row by row from Python floats: for a few vehicles that is a fraction of the whole-
        array operations' call overhead, at every control step."""
        n = self.n
        if len(setpoints) != n:
            raise ValueError(f"{len(setpoints)} setpoints for {n} vehicles")
        present = [sp is not None for sp in setpoints]
        lost = [had and not now for had, now in zip(self.had_setpoint.tolist(), present, strict=True)]
        if any(lost):  # latch the hold position/heading where a setpoint went away
            mask = np.array(lost)
            self.hold_p[mask] = self.p[mask]
            self.hold_yaw[mask] = yaw_of(self.R[mask])
        self.had_setpoint = np.array(present)
        rows_f, rows_b = [], []
        for sp, on in zip(setpoints, armed.tolist(), strict=True):
            if sp is None:
                i = len(rows_f)
                raw = [*self.hold_p[i].tolist(), *_NAN6, float(self.hold_yaw[i]), math.nan]
            else:
                raw = [*(_NAN3 if sp.p_W is None else sp.p_W.tolist()), *(_NAN3 if sp.v_W is None else sp.v_W.tolist()),
                       *(_NAN3 if sp.a_W is None else sp.a_W.tolist()),
                       math.nan if sp.yaw_rad is None else sp.yaw_rad,
                       math.nan if sp.yaw_rate_radps is None else sp.yaw_rate_radps]
            has = [math.isfinite(x) for x in raw]
            rows_f.append([x if ok else 0.0 for x, ok in zip(raw, has, strict=True)] + [0.0])
            acc_only = [not (has[k] or has[3 + k]) and has[6 + k] for k in range(3)]
            rows_b.append([*has[0:3], *acc_only, *(not x for x in acc_only), has[9], has[10], on])
        return np.array(rows_f, dtype=float), np.array(rows_b, dtype=np.int64)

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
        if self._steps % 256 == 0:  # rounding slowly un-orthonormalises products of rotations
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

    def _settle_on_ground(self, mask: np.ndarray | None = None) -> None:
        """Put vehicles at or below the ground (all, or those in ``mask``) onto it."""
        z_ground = self.ground_height(self.p[:, :2]) + self.params.landing_gear_height_m
        below = self.p[:, 2] <= z_ground + 1e-9
        mask = below if mask is None else (mask & below)
        self._settle(mask, z_ground)
        self.on_ground = self.on_ground | mask

    def _settle(self, mask: np.ndarray, z_ground: np.ndarray) -> None:
        """Still and level (heading kept) at the ground height."""
        if not mask.any():
            return
        self.p[mask, 2] = z_ground[mask]
        self.v[mask] = 0.0
        self.w[mask] = 0.0
        self.a[mask] = 0.0
        self.R[mask] = rot_z(yaw_of(self.R[mask]))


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


class Quadrotor:
    """One simulated quadrotor: the API a MAVLink endpoint (or a test) drives.

    ``step(dt_s, setpoint, armed)`` advances it; ``state`` is a snapshot; ``on_ground`` tells
    whether it rests on the ground. ``rng`` drives wind gusts (if enabled); ``ground`` gives
    the terrain height (default: a floor at z = 0).
    """

    def __init__(
        self,
        params: QuadrotorParams,
        state: QuadrotorState,
        rng: np.random.Generator | None = None,
        *,
        ground: GroundFn | None = None,
    ):
        self._fleet = QuadrotorFleet(params, [state], rng, ground=ground)

    @classmethod
    def resting(
        cls,
        params: QuadrotorParams,
        p_xy_m,
        yaw_rad: float = 0.0,
        rng: np.random.Generator | None = None,
        *,
        ground: GroundFn | None = None,
    ) -> Quadrotor:
        """A vehicle standing on the ground at horizontal position ``p_xy_m``, motors off."""
        xy = np.asarray(p_xy_m, dtype=float).reshape(-1)[:2]
        ground_fn = ground or flat_ground
        z = float(np.asarray(ground_fn(xy[None, :]))[0]) + params.landing_gear_height_m
        return cls(params, QuadrotorState.at_rest([xy[0], xy[1], z], yaw_rad), rng, ground=ground)

    @property
    def params(self) -> QuadrotorParams:
        return self._fleet.params

    @property
    def state(self) -> QuadrotorState:
        return self._fleet.state(0)

    @state.setter
    def state(self, value: QuadrotorState) -> None:
        self._fleet.set_state(0, value)

    @property
    def on_ground(self) -> bool:
        return bool(self._fleet.on_ground[0])

    @property
    def a_W(self) -> np.ndarray:
        """Acceleration of the last physics step, m/s^2 in W (gravity included)."""
        return self._fleet.a[0].copy()

    def step(self, dt_s: float, setpoint: Setpoint | None, armed: bool) -> QuadrotorState:
        """Advance by ``dt_s`` seconds. Not armed: motors off. Returns the new state."""
        self._fleet.step(dt_s, [setpoint], np.array([bool(armed)]))
        return self.state


__all__ = [
    "GroundFn",
    "Quadrotor",
    "QuadrotorFleet",
    "QuadrotorParams",
    "QuadrotorState",
    "Setpoint",
    "flat_ground",
]
