"""Attitude, body rates and camera poses along minimum-jerk trajectories (differential flatness).

A quadrotor's thrust is along its body z axis, so the acceleration fixes that axis:
``z_B = (a - g) / |a - g|`` with ``g = (0, 0, -9.81)`` (ENU). Yaw ``psi`` fixes the rest: with
the heading ``x_psi = (cos psi, sin psi, 0)``, ``y_B = z_B x x_psi / |z_B x x_psi|`` and
``x_B = y_B x z_B`` (so the body x axis is the heading tilted into the thrust plane, FLU).

Yaw policies (:class:`protocol.messages.YawPolicy`):

* ``HOLD``: ``psi = yaw_rad`` throughout, zero yaw rate.
* ``VELOCITY``: face the horizontal velocity, ``psi = atan2(v_y, v_x)``, with yaw rate
  ``(v_x a_y - v_y a_x) / |v_xy|^2``, wherever ``|v_xy| >= min_speed_mps``. Slower than that,
  the heading is held: at the heading of the last earlier instant that was fast enough (found
  on a grid of ``YAW_GRID`` points over [0, T]), or at ``yaw_rad`` if there was none. Times
  are clamped to [0, T] (a trajectory is held after its end), so every receiver of a shared
  trajectory predicts the same yaw at the same time.

Body rates ``omega_B`` (rad/s, in B) come from the exact derivative of this construction:
``R_dot = [x_B_dot, y_B_dot, z_B_dot]`` with ``z_B_dot = (j - z_B (z_B . j)) / |a - g|`` and the
quotient rule for the normalisations, and ``omega_B = vee(R^T R_dot)``. Its x/y part has the
magnitude ``|z_B_dot|`` (the T-RO paper's yaw-free rate); z adds the yaw rate's share.

Camera poses follow through the fixed mount: ``T_W_C = T_W_B @ T_B_C``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.feasibility import GRAVITY_W
from agent.geometry import make_transform, unskew
from agent.primitives import MinJerkTrajectory
from protocol.messages import YawPolicy

YAW_GRID = 64  # grid points per trajectory for "last heading" look-ups of the VELOCITY policy
DEFAULT_MIN_YAW_SPEED_MPS = 0.3



def _normalize_with_rate(u, u_dot):
    """``(u/|u|, d/dt(u/|u|))`` for vectors ``(..., 3)``."""
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    y = u / nu
    return y, (u_dot - y * np.sum(y * u_dot, axis=-1, keepdims=True)) / nu


def attitude_from_thrust(f_W, psi, f_dot_W=None, psi_dot=None):
    """Rotation ``R_W_B (..., 3, 3)`` (and its rate ``R_dot`` if rates are given).

    ``f_W = a - g`` ``(..., 3)`` (m/s^2), ``psi`` ``(...)`` (rad); ``f_dot_W`` = jerk ``(..., 3)``,
    ``psi_dot`` ``(...)`` rad/s. The heading must not be parallel to the thrust (never for
    thrust above zero tilt of 90 degrees).
    """
    f_W = np.asarray(f_W, dtype=float)
    psi = np.asarray(psi, dtype=float)
    want_rate = f_dot_W is not None
    if not want_rate:
        f_dot_W = np.zeros_like(f_W)
        psi_dot = np.zeros_like(psi)
    z, z_dot = _normalize_with_rate(f_W, np.asarray(f_dot_W, dtype=float))
    c, s = np.cos(psi), np.sin(psi)
    x_psi = np.stack([c, s, np.zeros_like(c)], axis=-1)
    x_psi_dot = np.stack([-s, c, np.zeros_like(c)], axis=-1) * np.asarray(psi_dot, dtype=float)[..., None]
    u = np.cross(z, x_psi)
    u_dot = np.cross(z_dot, x_psi) + np.cross(z, x_psi_dot)
    y, y_dot = _normalize_with_rate(u, u_dot)
    x = np.cross(y, z)
    x_dot = np.cross(y_dot, z) + np.cross(y, z_dot)
    R = np.stack([x, y, z], axis=-1)
    if not want_rate:
        return R
    return R, np.stack([x_dot, y_dot, z_dot], axis=-1)


def body_rates(R_W_B, R_dot) -> np.ndarray:
    """``omega_B = vee(R^T R_dot)`` (rad/s), ``(..., 3)``."""
    return unskew(np.swapaxes(R_W_B, -1, -2) @ R_dot)


def _times_like(traj: MinJerkTrajectory, t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim == 1:
        t = np.broadcast_to(t, (traj.n, t.shape[0]))
    return t


def yaw_along(traj: MinJerkTrajectory, t, policy: YawPolicy, yaw_rad,
              min_speed_mps: float = DEFAULT_MIN_YAW_SPEED_MPS) -> tuple[np.ndarray, np.ndarray]:
    """Yaw (rad) and yaw rate (rad/s), each ``(n, n_t)``, at times ``t`` ``(n_t,)`` or ``(n, n_t)``.

    ``yaw_rad``: scalar or ``(n,)``, the held yaw (``HOLD``) or the fallback (``VELOCITY``).
    """
    tt = np.clip(_times_like(traj, t), 0.0, traj.duration_s[:, None])
    if policy is YawPolicy.HOLD:
        return _yaw_from_states(traj, tt, None, None, policy, yaw_rad, min_speed_mps)
    _, v, a = traj.derivatives(tt, 2)
    return _yaw_from_states(traj, tt, v, a, policy, yaw_rad, min_speed_mps)


def _yaw_from_states(traj, tt, v, a, policy, yaw_rad, min_speed_mps):
    """:func:`yaw_along` at clamped times ``tt (n, n_t)`` from the velocity and acceleration there."""
    yaw0 = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (traj.n,))
    if policy is YawPolicy.HOLD:
        return np.broadcast_to(yaw0[:, None], tt.shape).copy(), np.zeros(tt.shape)
    vx, vy = v[..., 0], v[..., 1]
    sp2 = vx * vx + vy * vy
    fast = sp2 >= min_speed_mps**2
    psi_fast = np.arctan2(vy, vx)
    rate_fast = np.where(fast, (vx * a[..., 1] - vy * a[..., 0]) / np.where(fast, sp2, 1.0), 0.0)
    if np.all(fast):
        return psi_fast, rate_fast
    # Held heading: the last fast grid point at or before t, else the fallback yaw; only for the
    # trajectories that have a slow sample (usually few).
    rows = np.flatnonzero(~fast.all(axis=1))
    sub = traj.take(rows)
    grid = sub.duration_s[:, None] * np.linspace(0.0, 1.0, YAW_GRID)[None, :]
    vg = sub.velocity(grid)
    gfast = vg[..., 0] ** 2 + vg[..., 1] ** 2 >= min_speed_mps**2
    gpsi = np.where(gfast, np.arctan2(vg[..., 1], vg[..., 0]), np.nan)
    idx = np.where(gfast, np.arange(YAW_GRID)[None, :], -1)
    last = np.maximum.accumulate(idx, axis=1)  # last fast grid index up to each grid point
    held = np.concatenate([yaw0[rows, None], gpsi], axis=1)  # column 0: fallback
    k = np.clip(np.floor(tt[rows] / sub.duration_s[:, None] * (YAW_GRID - 1) + 1e-9).astype(int), 0, YAW_GRID - 1)
    lk = np.take_along_axis(last, k, axis=1)
    psi = psi_fast.copy()
    psi[rows] = np.where(fast[rows], psi_fast[rows], np.take_along_axis(held, lk + 1, axis=1))
    return psi, rate_fast


@dataclass(frozen=True, eq=False)
class PoseSamples:
    """Kinematic state, attitude and rates at sample times; leading shape ``(n, n_t)``."""

    t_s: np.ndarray  # (n, n_t) s, trajectory time (clamped to [0, T] for the attitude)
    p_W: np.ndarray  # (n, n_t, 3) m
    v_W: np.ndarray  # (n, n_t, 3) m/s
    a_W: np.ndarray  # (n, n_t, 3) m/s^2
    yaw_rad: np.ndarray  # (n, n_t)
    R_W_B: np.ndarray  # (n, n_t, 3, 3)
    omega_B: np.ndarray  # (n, n_t, 3) rad/s

    @property
    def T_W_B(self) -> np.ndarray:
        return make_transform(self.R_W_B, self.p_W)

    def T_W_C(self, T_B_C: np.ndarray) -> np.ndarray:
        """Camera poses ``(n, n_t, 4, 4)`` through the mount ``T_B_C``."""
        return self.T_W_B @ np.asarray(T_B_C, dtype=float)


def _frame_and_rates(f, j, psi, psi_dot, rates: bool = True):
    """``R_W_B (..., 3, 3)`` and ``omega_B (..., 3)`` from thrust ``f = a - g``, jerk, yaw and yaw rate.

    The construction of :func:`attitude_from_thrust` written per component (no ``np.cross``
    temporaries), with ``omega_B = (z . y_dot, x . z_dot, -x . y_dot)``: the entries of
    ``R^T R_dot`` (its vee), since ``R = [x, y, z]``. ``rates=False``: ``R`` only (``omega`` is
    None; ``j`` and ``psi_dot`` are not read).
    """
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    nf = np.sqrt(fx * fx + fy * fy + fz * fz)
    zx, zy, zz = fx / nf, fy / nf, fz / nf
    c, s = np.cos(psi), np.sin(psi)
    ux, uy, uz = -zz * s, zz * c, zx * s - zy * c  # u = z x (c, s, 0)
    nu = np.sqrt(ux * ux + uy * uy + uz * uz)
    yx, yy, yz = ux / nu, uy / nu, uz / nu
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx  # x = y x z
    R = np.empty((*psi.shape, 3, 3))
    R[..., 0, 0], R[..., 1, 0], R[..., 2, 0] = xx, xy, xz
    R[..., 0, 1], R[..., 1, 1], R[..., 2, 1] = yx, yy, yz
    R[..., 0, 2], R[..., 1, 2], R[..., 2, 2] = zx, zy, zz
    if not rates:
        return R, None
    zj = zx * j[..., 0] + zy * j[..., 1] + zz * j[..., 2]
    dzx, dzy, dzz = (j[..., 0] - zx * zj) / nf, (j[..., 1] - zy * zj) / nf, (j[..., 2] - zz * zj) / nf
    # u's rate: z_dot x x_psi + z x x_psi_dot, with x_psi_dot = psi_dot (-s, c, 0).
    dux = -dzz * s - psi_dot * zz * c
    duy = dzz * c - psi_dot * zz * s
    duz = dzx * s - dzy * c + psi_dot * (zx * c + zy * s)
    yu = yx * dux + yy * duy + yz * duz
    dyx, dyy, dyz = (dux - yx * yu) / nu, (duy - yy * yu) / nu, (duz - yz * yu) / nu
    omega = np.empty((*psi.shape, 3))
    omega[..., 0] = zx * dyx + zy * dyy + zz * dyz
    omega[..., 1] = xx * dzx + xy * dzy + xz * dzz
    omega[..., 2] = -(xx * dyx + xy * dyy + xz * dyz)
    return R, omega


def camera_poses(traj: MinJerkTrajectory, t, policy: YawPolicy, yaw_rad, T_B_C,
                 min_speed_mps: float = DEFAULT_MIN_YAW_SPEED_MPS, gravity_W=GRAVITY_W) -> np.ndarray:
    """``T_W_C (n, n_t, 4, 4)`` at ``t`` with :func:`sample_poses` ``clamped=True`` semantics, without rates.

    The cheap path for a neighbour's predicted cameras (only their poses matter).
    """
    tt = _times_like(traj, t)
    T = traj.duration_s[:, None]
    tc = np.clip(tt, 0.0, T)
    p, v, a = traj.derivatives(tc, 2)
    psi, _ = _yaw_from_states(traj, tc, v, a, policy, yaw_rad, min_speed_mps)
    a = np.where((tt > T)[..., None], 0.0, a)  # held at rest after the end
    R, _ = _frame_and_rates(a - np.asarray(gravity_W, dtype=float), None, psi, None, rates=False)
    T_B_C = np.asarray(T_B_C, dtype=float)
    out = np.zeros((*tt.shape, 4, 4))
    out[..., :3, :3] = R @ T_B_C[:3, :3]
    out[..., :3, 3] = p + R @ T_B_C[:3, 3]
    out[..., 3, 3] = 1.0
    return out


def sample_poses(traj: MinJerkTrajectory, t, policy: YawPolicy, yaw_rad,
                 min_speed_mps: float = DEFAULT_MIN_YAW_SPEED_MPS, clamped: bool = False,
                 gravity_W=GRAVITY_W) -> PoseSamples:
    """Poses and body rates at ``t`` (``(n_t,)`` or ``(n, n_t)``).

    ``clamped=True`` evaluates :meth:`MinJerkTrajectory.sample_clamped` semantics: past the end
    the vehicle is held at rest (hovering attitude at the held yaw, zero rates); use it for
    neighbours and for execution after the end.
    """
    tt = _times_like(traj, t)
    T = traj.duration_s[:, None]
    tc = np.clip(tt, 0.0, T)
    inside = np.array_equal(tc, tt)
    # The yaw policy always reads the state at the clamped time (see yaw_along).
    p, v, a, j = traj.derivatives(tc if (clamped or inside) else tt, 3)
    if clamped or inside:
        psi, psi_dot = _yaw_from_states(traj, tc, v, a, policy, yaw_rad, min_speed_mps)
    else:
        _, vc, ac = traj.derivatives(tc, 2)
        psi, psi_dot = _yaw_from_states(traj, tc, vc, ac, policy, yaw_rad, min_speed_mps)
    if clamped and not inside:
        after = tt > T
        v, a, j = (np.where(after[..., None], 0.0, x) for x in (v, a, j))
        psi_dot = np.where(after, 0.0, psi_dot)
    R, omega = _frame_and_rates(a - np.asarray(gravity_W, dtype=float), j, psi, psi_dot)
    return PoseSamples(tt, p, v, a, psi, R, omega)
