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

import numpy as np

from agent.geometry import project_to_so3, rot_z, yaw_of
from sim_world import dynamics_kernel as _dk
from sim_world.dynamics_numpy import RENORMALISE_EVERY, NumpyCascade
from sim_world.scene import Scene, SceneGround
from sim_world.vehicle_types import GroundFn, QuadrotorParams, QuadrotorState, Setpoint

_NO_NOISE = np.zeros((1, 0, 0))  # the kernel reads no gust draws without gusts
_NAN3, _NAN6 = (math.nan,) * 3, (math.nan,) * 6


def flat_ground(xy: np.ndarray) -> np.ndarray:
    """The default ground: a floor at z = 0."""
    return np.zeros(np.shape(xy)[0])


class QuadrotorFleet(NumpyCascade):
    """``n`` quadrotors stepped together (one vectorised cascade for all of them).

    ``rng`` drives the wind gusts only; without gusts the fleet is deterministic. Each vehicle's
    command is a :class:`Setpoint` (or ``None``) and an armed flag, given per step.

    The sub-steps run compiled (:mod:`sim_world.dynamics_kernel`) when numba is there and the
    ground is flat or a :class:`~sim_world.scene.SceneGround`, which the kernel evaluates
    itself; otherwise, or with ``compiled=False``, in numpy (:mod:`sim_world.dynamics_numpy`, the
    reference; equal to rounding).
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
        ``cmd_b``: the command as :meth:`dynamics_numpy._Command.packed` gives it."""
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
            done = _dk.run_substeps(n_sub - j, self._steps, self._outer_every, RENORMALISE_EVERY, par, self._gains,
                                    cmd_f, cmd_b, noise[j:], self.p, self.v, self.R, self.w, self.f, self.a,
                                    self.integ, self.gust, self._thrust_sp, self.yaw_sp, self.on_ground,
                                    self._packed_ground)
            j += done
            self._steps += done
            if self._steps % RENORMALISE_EVERY == 0:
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
