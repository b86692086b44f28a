"""The quadrotor fleet's physics sub-steps, compiled (numba).

:meth:`sim_world.dynamics.QuadrotorFleet.step` runs 5 sub-steps per 20 ms control step, and
in numpy each one is some 80 tiny array operations on ``(n, 3)`` arrays: the call overhead,
not the arithmetic, was the cost. :func:`run_substeps` does the same cascade (position and
velocity loops every ``outer_every`` sub-steps, attitude and thrust loops, actuator lags,
wind, rigid body, ground contact) one vehicle at a time in compiled code, on the fleet's own
state arrays (updated in place).

The numpy path of :mod:`sim_world.dynamics` stays the reference. The results agree to
rounding, not to the last bit: numpy evaluates ``arctan2``/``exp`` with SIMD routines,
3 x 3 products through BLAS (fused multiply-adds) and some dot products as fused sums, where
this kernel uses libm and plain left-to-right sums. Scalars the reference computes in Python
(the lag factors, squared limits) are computed by the caller in Python and passed in, so they
are identical. The ground is a :class:`~sim_world.cast_kernel.PackedScene` (its
:meth:`~sim_world.scene.Scene.ground_height`, compiled).
"""

from __future__ import annotations

import math

import numpy as np

from agent.jit import HAVE_NUMBA
from agent.jit import jit as _jit
from sim_world import cast_kernel

__all__ = ["HAVE_NUMBA", "PAR_SIZE", "run_substeps", "warm_up"]

# Indices into the float parameter vector (built by QuadrotorFleet, see QuadrotorFleet._kernel_par).
(G, THRUST_MIN, THRUST_MAX, THRUST_MAX2, VEL_MAX_XY, VEL_MAX_XY2, VEL_UP, VEL_DOWN, INTEG_MAX, TAN_TILT, KATT_RP,
 KATT_YAW, DRAG, GEAR, K_F, K_W, H, H_OUTER, G_MIN, GROUND_DEFAULT, GUST_DECAY, GUST_SCALE) = range(22)
PAR_SIZE = 22


def run_substeps(n_sub, steps0, outer_every, stop_every, par, gains, cmd_f, cmd_b, noise, p, v, R, w, f, a, integ,
                 gust, thrust_sp, yaw_sp, on_ground, ground: cast_kernel.PackedScene):
    """Run up to ``n_sub`` sub-steps of every vehicle from global sub-step ``steps0``; return how many ran.

    Stops early right after a sub-step whose count is a multiple of ``stop_every`` (the caller
    re-orthonormalises R there, as the reference does, then continues).

    ``par (PAR_SIZE,)`` scalars (see the index names); ``gains (6, 3)`` rows ``K_p, K_v, K_i,
    K_d, rate_max, wind_mean``; ``cmd_f (n, 12)`` the command's ``[p (3), v (3), a (3), yaw,
    yaw_rate, 0]``; ``cmd_b (n, 12)`` int ``[has_p (3), acc_only (3), closed (3), has_yaw,
    has_rate, armed]``; ``noise (n_sub, n, 3)`` standard normal gust draws (read only when
    ``par[GUST_SCALE] > 0``). State (m, m/s, rad/s, m/s^2 in W or B as in the fleet): ``p, v,
    w, a, integ, gust, thrust_sp (n, 3)``, ``R (n, 3, 3)``, ``f, yaw_sp (n,)``, ``on_ground
    (n,)`` bool.
    """
    g = ground
    return _kernel(int(n_sub), int(steps0), int(outer_every), int(stop_every), par, gains, cmd_f, cmd_b, noise, p, v,
                   R, w, f, a, integ, gust, thrust_sp, yaw_sp, on_ground, g.box_c, g.box_R, g.box_h, g.box_flags,
                   g.cyl, g.cyl_ground, g.hf_coef, g.hf_par)


def _clip(x, lo, hi):
    return cast_kernel._mn(cast_kernel._mx(x, lo), hi)


def _outer(i, par, gains, cmd_f, cmd_b, p, v, R, a, integ, thrust_sp, yaw_sp, on_ground):
    """QuadrotorFleet._outer for vehicle i."""
    h = par[H_OUTER]
    vs = np.empty(3)
    for k in range(3):
        vs[k] = gains[0, k] * (cmd_f[i, k] - p[i, k]) + cmd_f[i, 3 + k] if cmd_b[i, k] != 0 else cmd_f[i, 3 + k]
        if cmd_b[i, 3 + k] != 0:
            vs[k] = 0.0
    vxy2 = vs[0] * vs[0] + vs[1] * vs[1]
    if vxy2 > par[VEL_MAX_XY2]:
        s = par[VEL_MAX_XY] / math.sqrt(vxy2)
        vs[0] *= s
        vs[1] *= s
    vs[2] = _clip(vs[2], -par[VEL_DOWN], par[VEL_UP])
    th = np.empty(3)
    for k in range(3):
        e = vs[k] - v[i, k]
        integ[i, k] += gains[2, k] * e * h
        if on_ground[i] or cmd_b[i, 3 + k] != 0:
            integ[i, k] = 0.0
        integ[i, k] = _clip(integ[i, k], -par[INTEG_MAX], par[INTEG_MAX])
        th[k] = (gains[1, k] * e + integ[i, k] - gains[3, k] * a[i, k] if cmd_b[i, 6 + k] != 0 else 0.0) + \
            cmd_f[i, 6 + k]
    th[2] = _clip(th[2] + par[G], par[G_MIN], par[THRUST_MAX])
    horiz = math.sqrt(th[0] * th[0] + th[1] * th[1])
    max_h = cast_kernel._mn(th[2] * par[TAN_TILT], math.sqrt(cast_kernel._mx(par[THRUST_MAX2] - th[2] * th[2], 0.0)))
    if horiz > max_h:
        s = max_h / horiz
        th[0] *= s
        th[1] *= s
    for k in range(3):
        thrust_sp[i, k] = th[k]
    if cmd_b[i, 9] != 0:
        yaw_sp[i] = cmd_f[i, 9]
    elif cmd_b[i, 10] != 0:
        yaw_sp[i] = yaw_sp[i] + cmd_f[i, 10] * h
    if on_ground[i] and cmd_b[i, 9] == 0:
        yaw_sp[i] = math.atan2(R[i, 1, 0], R[i, 0, 0])


def _substep(i, j, par, gains, cmd_f, cmd_b, noise, p, v, R, w, f, a, gust, thrust_sp, yaw_sp, on_ground, box_c,
             box_R, box_h, box_flags, cyl, cyl_ground, hf_coef, hf_par):
    """The rest of ``dynamics_numpy.NumpyCascade._substep`` for vehicle i (``j``: index into
    ``noise``)."""
    g = par[G]
    # Inner loops: collective thrust and body-rate commands.
    t0, t1, t2 = thrust_sp[i, 0], thrust_sp[i, 1], thrust_sp[i, 2]
    nt = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    zd0, zd1, zd2 = t0 / nt, t1 / nt, t2 / nt
    zb0, zb1, zb2 = R[i, 0, 2], R[i, 1, 2], R[i, 2, 2]
    f_cmd = _clip(t0 * zb0 + t1 * zb1 + t2 * zb2, par[THRUST_MIN], par[THRUST_MAX])
    if on_ground[i] and t2 <= g:
        f_cmd = par[THRUST_MIN]
    ax0 = zb1 * zd2 - zb2 * zd1
    ax1 = zb2 * zd0 - zb0 * zd2
    ax2 = zb0 * zd1 - zb1 * zd0
    sin_a = math.sqrt(ax0 * ax0 + ax1 * ax1 + ax2 * ax2)
    angle = math.atan2(sin_a, zb0 * zd0 + zb1 * zd1 + zb2 * zd2)
    sc = angle / cast_kernel._mx(sin_a, 1e-12)
    tl0, tl1, tl2 = ax0 * sc, ax1 * sc, ax2 * sc
    yaw_now = math.atan2(R[i, 1, 0], R[i, 0, 0])
    yaw_err = (yaw_sp[i] - yaw_now + math.pi) % (2 * math.pi) - math.pi
    yaw_fb = par[KATT_YAW] * yaw_err  # about the body z (the thrust axis), as PX4 mixes it
    yaw_ff = cmd_f[i, 10]  # the rate feed-forward about the world z, as PX4 applies it
    armed = cmd_b[i, 11] != 0
    for k in range(3):
        wc = par[KATT_RP] * (R[i, 0, k] * tl0 + R[i, 1, k] * tl1 + R[i, 2, k] * tl2)
        wc += yaw_ff * R[i, 2, k]
        if k == 2:
            wc += yaw_fb
        wc = _clip(wc, -gains[4, k], gains[4, k])
        if not armed:
            wc = 0.0
        w[i, k] += (wc - w[i, k]) * par[K_W]
    if not armed:
        f_cmd = 0.0
    f[i] += (f_cmd - f[i]) * par[K_F]
    # Wind (Ornstein-Uhlenbeck gusts) and the rigid body (semi-implicit Euler, exact rotation).
    h = par[H]
    px, py = p[i, 0], p[i, 1]
    was_on_ground = on_ground[i]
    for k in range(3):
        if par[GUST_SCALE] > 0:
            gust[i, k] = par[GUST_DECAY] * gust[i, k] + par[GUST_SCALE] * noise[j, i, k]
        acc = f[i] * R[i, k, 2] - par[DRAG] * (v[i, k] - (gains[5, k] + gust[i, k]))
        if k == 2:
            acc -= g
        a[i, k] = acc
        v[i, k] += acc * h
        p[i, k] += v[i, k] * h
    _rotate(R, i, w[i, 0] * h, w[i, 1] * h, w[i, 2] * h)
    # Ground contact: at or below the ground it rests there; one already resting does not slide.
    z_ground = cast_kernel._ground_one(p[i, 0], p[i, 1], par[GROUND_DEFAULT], box_c, box_R, box_h, box_flags, cyl,
                                       cyl_ground, hf_coef, hf_par) + par[GEAR]
    touch = p[i, 2] <= z_ground
    if touch:
        if was_on_ground:
            p[i, 0], p[i, 1] = px, py
        p[i, 2] = z_ground
        yaw = math.atan2(R[i, 1, 0], R[i, 0, 0])
        c, s = math.cos(yaw), math.sin(yaw)
        for k in range(3):
            v[i, k] = 0.0
            w[i, k] = 0.0
            a[i, k] = 0.0
            for m in range(3):
                R[i, k, m] = 0.0
        R[i, 0, 0], R[i, 0, 1], R[i, 1, 0], R[i, 1, 1], R[i, 2, 2] = c, -s, s, c, 1.0
    on_ground[i] = touch


def _rotate(R, i, x, y, z):
    """``R[i] <- R[i] @ exp([x, y, z]^)`` (Rodrigues, as dynamics_numpy._exp_so3)."""
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < 1e-4:
        A = 1.0 - theta2 / 6.0
        B = 0.5 - theta2 / 24.0
    else:
        A = math.sin(theta) / theta
        B = (1.0 - math.cos(theta)) / (theta * theta)
    # E = I + A S + B S^2 with S = [x, y, z]^ and S^2 = v v^T - theta^2 I.
    E = np.empty((3, 3))
    E[0, 0] = 1.0 + B * (-(y * y) - z * z)
    E[1, 1] = 1.0 + B * (-(x * x) - z * z)
    E[2, 2] = 1.0 + B * (-(x * x) - y * y)
    E[0, 1] = -A * z + B * (x * y)
    E[1, 0] = A * z + B * (x * y)
    E[0, 2] = A * y + B * (x * z)
    E[2, 0] = -A * y + B * (x * z)
    E[1, 2] = -A * x + B * (y * z)
    E[2, 1] = A * x + B * (y * z)
    r = np.empty(3)
    for k in range(3):
        for m in range(3):
            r[m] = R[i, k, 0] * E[0, m] + R[i, k, 1] * E[1, m] + R[i, k, 2] * E[2, m]
        for m in range(3):
            R[i, k, m] = r[m]


def _kernel(n_sub, steps0, outer_every, stop_every, par, gains, cmd_f, cmd_b, noise, p, v, R, w, f, a, integ, gust,
            thrust_sp, yaw_sp, on_ground, box_c, box_R, box_h, box_flags, cyl, cyl_ground, hf_coef, hf_par):
    # Vehicles are independent, so each runs its sub-steps in turn (its state stays in cache).
    done = n_sub
    for j in range(n_sub):
        if (steps0 + j + 1) % stop_every == 0:
            done = j + 1
            break
    for i in range(p.shape[0]):
        for j in range(done):
            if (steps0 + j) % outer_every == 0:
                _outer(i, par, gains, cmd_f, cmd_b, p, v, R, a, integ, thrust_sp, yaw_sp, on_ground)
            _substep(i, j, par, gains, cmd_f, cmd_b, noise, p, v, R, w, f, a, gust, thrust_sp, yaw_sp, on_ground,
                     box_c, box_R, box_h, box_flags, cyl, cyl_ground, hf_coef, hf_par)
    return done


if HAVE_NUMBA:
    _clip = _jit()(_clip)
    _outer = _jit()(_outer)
    _rotate = _jit()(_rotate)
    _substep = _jit()(_substep)
    _kernel = _jit()(_kernel)


def warm_up() -> float:
    """Compile (or load from the cache) every sim_world kernel: the fleet's, the ray caster's and
    the frustum tests'; returns the seconds it took. A real-time loop calls it before it starts."""
    import time

    from sim_world import frustum_kernel
    from sim_world.dynamics import QuadrotorFleet, QuadrotorParams, QuadrotorState

    t0 = time.perf_counter()
    cast_kernel.warm_up()
    frustum_kernel.warm_up()
    fleet = QuadrotorFleet(QuadrotorParams(), [QuadrotorState.hovering([0.0, 0.0, 1.0])])
    fleet.step(0.02, [None], [True])
    return time.perf_counter() - t0
