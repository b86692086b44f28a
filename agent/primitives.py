"""Minimum-jerk motion primitives (Mueller, Hehn, D'Andrea, IEEE T-RO 2015), batched.

Per axis, the position is the quintic

    s(t) = alpha/120 t^5 + beta/24 t^4 + gamma/6 t^3 + a0/2 t^2 + v0 t + p0,   0 <= t <= T,

so jerk(t) = gamma + beta t + alpha/2 t^2 and snap(t) = beta + alpha t. It minimises the
integral of squared jerk from (p0, v0, a0) to the end position, with the end velocity and the
end acceleration each either fixed or free, per axis. A free end quantity gets the natural
boundary condition: free acceleration means jerk(T) = 0, free velocity means snap(T) = 0.

With dp = pf - p0 - v0 T - a0 T^2/2, dv = vf - v0 - a0 T and da = af - a0, the end
conditions (fixed values or the natural conditions) give, in closed form:

* all fixed:      [alpha, beta, gamma] = [720 dp - 360 T dv + 60 T^2 da,
                   -360 T dp + 168 T^2 dv - 24 T^3 da, 60 T^2 dp - 24 T^3 dv + 3 T^4 da] / T^5
* free acc:       [320 dp - 120 T dv, -200 T dp + 72 T^2 dv, 40 T^2 dp - 12 T^3 dv] / T^5
* free vel:       [90 dp - 15 T^2 da, -90 T dp + 15 T^3 da, 30 T^2 dp - 3 T^4 da] / (2 T^5)
* both free:      [20 dp, -20 T dp, 10 T^2 dp] / T^5

Cost. :meth:`MinJerkTrajectory.cost` is the *time-averaged* squared jerk
``sum_k (1/T) int_0^T jerk_k^2 dt`` (the convention of the T-RO reference implementation and
of ``shared/reference/min_jerk_vectors.json``); :meth:`MinJerkTrajectory.cost_integral` is the
plain integral ``T * cost``.

Past its end, a trajectory is *held*: :meth:`MinJerkTrajectory.sample_clamped` returns the
final position with zero velocity and acceleration for ``t > T`` (how receivers treat a
neighbour's shared trajectory, see ``protocol.messages.TrajectoryPlan``), and the initial
state for ``t < 0``.

Evaluation is in the power basis (:meth:`MinJerkTrajectory.power_coefficients`, public for
callers that evaluate many points themselves); :meth:`MinJerkTrajectory.derivatives` returns
several derivatives from one table of time powers.

Shapes: a batch holds ``n`` trajectories; vectors are ``(n, 3)`` in W (m, m/s, m/s^2, ...),
durations ``(n,)`` in s. Times ``t`` may be a scalar (-> ``(n, 3)``), ``(n_t,)`` shared by all
trajectories (-> ``(n, n_t, 3)``) or ``(n, n_t)`` per trajectory (-> ``(n, n_t, 3)``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from protocol.errors import InputError
from protocol.messages import TrajectoryPlan, YawPolicy

_INV_FACTORIAL = 1.0 / np.array([1.0, 1.0, 2.0, 6.0, 24.0, 120.0])


def min_jerk_coefficients(
    p0, v0, a0, pf, vf, af, duration_s, vf_free=False, af_free=False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form minimum-jerk coefficients ``(alpha, beta, gamma)``, each ``(n, 3)``.

    ``p0, v0, a0, pf`` ``(n, 3)`` or broadcastable; ``vf, af`` likewise, ignored (may be NaN)
    where the matching ``*_free`` mask is True. ``vf_free, af_free``: bool, broadcastable to
    ``(n, 3)`` (free or fixed per trajectory and axis). ``duration_s`` ``(n,)`` or scalar, > 0.
    """
    T = np.asarray(duration_s, dtype=float)
    p0, v0, a0, pf = (np.asarray(x, dtype=float) for x in (p0, v0, a0, pf))
    shape = np.broadcast_shapes(p0.shape, v0.shape, a0.shape, pf.shape, (*T.shape, 3) if T.ndim else (3,))
    if not np.all(T > 0.0):
        raise InputError("duration_s", "every duration must be positive")
    T = np.broadcast_to(T[..., None] if T.ndim else T, shape)
    vf_free = np.broadcast_to(np.asarray(vf_free, dtype=bool), shape)
    af_free = np.broadcast_to(np.asarray(af_free, dtype=bool), shape)
    vf = np.where(vf_free, 0.0, np.broadcast_to(np.asarray(vf, dtype=float), shape))
    af = np.where(af_free, 0.0, np.broadcast_to(np.asarray(af, dtype=float), shape))
    T2 = T * T
    T3 = T2 * T
    T5 = T3 * T2
    dp = pf - p0 - v0 * T - 0.5 * a0 * T2
    dv = vf - v0 - a0 * T
    da = af - a0
    both = (20.0 * dp / T5, -20.0 * dp / (T5 / T), 10.0 * dp / T3)
    free_acc = (
        (320.0 * dp - 120.0 * T * dv) / T5,
        (-200.0 * T * dp + 72.0 * T2 * dv) / T5,
        (40.0 * T2 * dp - 12.0 * T3 * dv) / T5,
    )
    free_vel = (
        (90.0 * dp - 15.0 * T2 * da) / (2.0 * T5),
        (-90.0 * T * dp + 15.0 * T3 * da) / (2.0 * T5),
        (30.0 * T2 * dp - 3.0 * T2 * T2 * da) / (2.0 * T5),
    )
    fixed = (
        (720.0 * dp - 360.0 * T * dv + 60.0 * T2 * da) / T5,
        (-360.0 * T * dp + 168.0 * T2 * dv - 24.0 * T3 * da) / T5,
        (60.0 * T2 * dp - 24.0 * T3 * dv + 3.0 * T2 * T2 * da) / T5,
    )
    out = []
    for i in range(3):
        c = np.where(vf_free, np.where(af_free, both[i], free_vel[i]), np.where(af_free, free_acc[i], fixed[i]))
        out.append(np.ascontiguousarray(c))
    return out[0], out[1], out[2]


def _as_batch(x, name: str) -> np.ndarray:
    a = np.array(x, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(name, f"expected shape (n, 3), got {np.shape(x)}")
    if not np.isfinite(a).all():
        raise InputError(name, "contains NaN or infinite values")
    return a


@dataclass(frozen=True, eq=False)
class MinJerkTrajectory:
    """A batch of ``n`` minimum-jerk trajectories in W (see the module docstring)."""

    p0: np.ndarray  # (n, 3) m
    v0: np.ndarray  # (n, 3) m/s
    a0: np.ndarray  # (n, 3) m/s^2
    alpha: np.ndarray  # (n, 3) m/s^5
    beta: np.ndarray  # (n, 3) m/s^4
    gamma: np.ndarray  # (n, 3) m/s^3
    duration_s: np.ndarray  # (n,) s

    def __post_init__(self) -> None:
        fields = {}
        for name in ("p0", "v0", "a0", "alpha", "beta", "gamma"):
            fields[name] = _as_batch(getattr(self, name), name)
        n = fields["p0"].shape[0]
        T = np.array(self.duration_s, dtype=float).reshape(-1)
        if T.size == 1 and n > 1:
            T = np.full(n, T[0])
        if any(a.shape[0] != n for a in fields.values()) or T.shape != (n,):
            raise InputError("duration_s", "all fields must hold the same number of trajectories")
        if not (np.isfinite(T).all() and np.all(T > 0.0)):
            raise InputError("duration_s", "durations must be finite and positive")
        fields["duration_s"] = T
        for name, a in fields.items():
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    # --- construction ------------------------------------------------------------------

    @classmethod
    def from_boundary(cls, p0, v0, a0, pf, duration_s, vf=None, af=None, vf_free=None, af_free=None):
        """Solve for the trajectories from start states to end positions.

        ``vf``/``af`` None means free on every axis; otherwise ``(n, 3)`` values with optional
        ``vf_free``/``af_free`` masks (an entry that is NaN is free as well).
        """
        pf = _as_batch(pf, "pf")
        n = pf.shape[0]
        p0, v0, a0 = (np.broadcast_to(_as_batch(x, k), (n, 3)) for x, k in ((p0, "p0"), (v0, "v0"), (a0, "a0")))

        def end(value, mask):
            if value is None:
                return np.zeros((n, 3)), np.ones((n, 3), dtype=bool)
            v = np.broadcast_to(np.array(value, dtype=float), (n, 3))
            free = np.isnan(v) if mask is None else (np.broadcast_to(mask, (n, 3)) | np.isnan(v))
            return np.where(free, 0.0, v), free

        vf_v, vf_m = end(vf, vf_free)
        af_v, af_m = end(af, af_free)
        T = np.broadcast_to(np.asarray(duration_s, dtype=float), (n,))
        alpha, beta, gamma = min_jerk_coefficients(p0, v0, a0, pf, vf_v, af_v, T, vf_m, af_m)
        return cls(p0.copy(), v0.copy(), a0.copy(), alpha, beta, gamma, T.copy())

    @classmethod
    def from_plan_message(cls, msg: TrajectoryPlan) -> MinJerkTrajectory:
        """The single trajectory carried by a :class:`TrajectoryPlan` (``n == 1``)."""
        return cls(msg.p0, msg.v0, msg.a0, msg.alpha, msg.beta, msg.gamma, np.array([msg.duration_s]))

    def to_plan_message(
        self, agent: str, seq: int, t_start_ns: int, yaw_policy: YawPolicy, yaw_rad: float,
        tracking_peak_m: float = 0.0,
    ) -> TrajectoryPlan:
        """Encode a single trajectory (``n == 1``; use :meth:`take` first) as a message."""
        if self.n != 1:
            raise InputError("trajectory", f"a plan message carries one trajectory, this batch holds {self.n}")
        return TrajectoryPlan(
            agent=agent, seq=seq, t_start_ns=t_start_ns, duration_s=float(self.duration_s[0]),
            p0=self.p0[0], v0=self.v0[0], a0=self.a0[0], alpha=self.alpha[0], beta=self.beta[0],
            gamma=self.gamma[0], yaw_policy=yaw_policy, yaw_rad=float(yaw_rad),
            tracking_peak_m=float(tracking_peak_m),
        )

    # --- batch handling ----------------------------------------------------------------

    @property
    def n(self) -> int:
        return int(self.duration_s.shape[0])

    def __len__(self) -> int:
        return self.n

    def take(self, index) -> MinJerkTrajectory:
        """A sub-batch: an int gives a batch of one, an index array or mask a batch of many."""
        idx = np.atleast_1d(np.asarray(index))
        if idx.dtype != bool:
            idx = idx.astype(np.intp)
        return MinJerkTrajectory._validated(
            self.p0[idx], self.v0[idx], self.a0[idx], self.alpha[idx], self.beta[idx], self.gamma[idx],
            self.duration_s[idx],
        )

    @classmethod
    def _validated(cls, p0, v0, a0, alpha, beta, gamma, duration_s) -> MinJerkTrajectory:
        """Construction from arrays already known valid (rows of a validated batch): no checks.

        Sub-batches are taken in the planner's hot path, where re-validating costs more than the work.
        """
        obj = object.__new__(cls)
        for name, a in zip(("p0", "v0", "a0", "alpha", "beta", "gamma", "duration_s"),
                           (p0, v0, a0, alpha, beta, gamma, duration_s), strict=True):
            a = np.ascontiguousarray(a, dtype=float)
            a.flags.writeable = False
            object.__setattr__(obj, name, a)
        return obj

    @classmethod
    def concatenate(cls, batches) -> MinJerkTrajectory:
        """One batch holding the trajectories of ``batches`` in order."""
        batches = list(batches)
        # Rows of valid batches are valid: no checks (the planner joins batches every step).
        return cls._validated(*(np.concatenate([getattr(b, f) for b in batches]) for f in
                                ("p0", "v0", "a0", "alpha", "beta", "gamma", "duration_s")))

    def tail(self, t0_s) -> MinJerkTrajectory:
        """The remaining part after ``t0_s`` (scalar or ``(n,)``, ``0 <= t0 < T``), re-timed to start at 0.

        Exact: the same polynomial, shifted (the jerk coefficients are re-expanded about t0).
        """
        t0 = np.broadcast_to(np.asarray(t0_s, dtype=float), (self.n,))
        if not np.all((t0 >= 0.0) & (t0 < self.duration_s)):
            raise InputError("t0_s", "the split time must lie in [0, duration)")
        c = t0[:, None]
        p, v, a = self.position(c)[:, 0], self.velocity(c)[:, 0], self.acceleration(c)[:, 0]
        gamma = self.gamma + self.beta * c + 0.5 * self.alpha * c * c
        beta = self.beta + self.alpha * c
        # The same (valid) polynomials, shifted, with positive remaining durations: no checks.
        return MinJerkTrajectory._validated(p, v, a, self.alpha.copy(), beta, gamma, self.duration_s - t0)

    def moved(self, T_new_old) -> MinJerkTrajectory:
        """The same trajectories seen through the rigid change of frame ``T_new_old`` (4x4):
        ``p_new(t) = R p_old(t) + t``, velocities and every higher derivative rotated by ``R``.

        Exact: each of ``p0 .. alpha`` is a coefficient vector of the same polynomial in time, so
        rotating them (and translating ``p0``) maps the whole curve. Durations are unchanged.
        """
        T = np.asarray(T_new_old, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        turn = [getattr(self, f) @ R.T for f in ("v0", "a0", "alpha", "beta", "gamma")]
        return MinJerkTrajectory._validated(self.p0 @ R.T + t, *turn, self.duration_s.copy())

    # --- evaluation --------------------------------------------------------------------

    def _times(self, t) -> tuple[np.ndarray, bool]:
        t = np.asarray(t, dtype=float)
        if t.ndim == 0:
            return np.broadcast_to(t, (self.n, 1)), True
        if t.ndim == 1:
            return np.broadcast_to(t, (self.n, t.shape[0])), False
        if t.ndim == 2 and t.shape[0] == self.n:
            return t, False
        raise InputError("t", f"times must be a scalar, (n_t,) or ({self.n}, n_t); got {t.shape}")

    @functools.cached_property
    def _taylor(self) -> np.ndarray:
        """``(n, 6, 3)``: the derivatives 0..5 at t = 0 (p0, v0, a0, gamma, beta, alpha)."""
        taylor = np.empty((self.n, 6, 3))  # filled row by row: np.stack's generality costs more here
        for k, row in enumerate((self.p0, self.v0, self.a0, self.gamma, self.beta, self.alpha)):
            taylor[:, k] = row
        taylor.flags.writeable = False
        return taylor

    def power_coefficients(self, order: int = 0) -> np.ndarray:
        """Power-basis coefficients of derivative ``order`` (0 = position ... 5), ``(n, 6 - order, 3)``.

        Row ``k`` multiplies ``t^k``: derivative ``order`` at ``t`` is ``sum_k C[:, k] t^k``
        (in W, units m/s^order), ``C[:, k] = s^(order + k)(0) / k!``. A fresh array.
        """
        if not 0 <= order <= 5:
            raise InputError("order", f"a quintic has derivatives 0..5, got {order}")
        return self._taylor[:, order:] * _INV_FACTORIAL[: 6 - order, None]

    @staticmethod
    def _powers(tt: np.ndarray, m: int) -> np.ndarray:
        """``t^0 .. t^(m-1)`` along a new last axis."""
        powers = np.empty((*tt.shape, m))
        powers[..., 0] = 1.0
        if m > 1:
            powers[..., 1] = tt
        for k in range(2, m):
            np.multiply(powers[..., k - 1], tt, out=powers[..., k])
        return powers

    def derivative_table(self, max_order: int = 3) -> np.ndarray:
        """``(n, 6, 3 (max_order + 1))``: row ``k`` multiplies ``t^k``; column block ``d`` holds
        derivative ``d`` (0 = position), so ``[1, t, .., t^5] @ table`` gives them all at once."""
        if not 0 <= max_order <= 5:
            raise InputError("max_order", f"a quintic has derivatives 0..5, got {max_order}")
        C = np.zeros((self.n, 6, 3 * (max_order + 1)))
        for order in range(max_order + 1):
            C[:, : 6 - order, 3 * order: 3 * order + 3] = self.power_coefficients(order)
        return C

    def derivatives(self, t, max_order: int = 3) -> tuple[np.ndarray, ...]:
        """Derivatives ``0 .. max_order`` at times ``t`` (shapes as for :meth:`position`), in one pass.

        One shared table of time powers and one batched product with the stacked coefficients:
        much cheaper than separate calls when several derivatives are needed (pose sampling).
        """
        table = self.derivative_table(max_order)  # checks max_order
        tt, scalar = self._times(t)
        out = self._powers(tt, 6) @ table  # (n, n_t, 3 (max_order + 1))
        if scalar:
            out = out[:, 0]
        return tuple(out[..., 3 * k: 3 * k + 3] for k in range(max_order + 1))

    def _poly(self, t, order: int) -> np.ndarray:
        """Derivative ``order`` (0 = position ... 4 = snap) at times ``t``, ``(n, n_t, 3)``.

        One batched product of the time powers with the power-basis coefficients.
        """
        tt, scalar = self._times(t)
        C = self.power_coefficients(order)
        out = self._powers(tt, C.shape[1]) @ C
        return out[:, 0] if scalar else out

    def position(self, t) -> np.ndarray:
        """s(t) in W (m); see the module docstring for the shapes of ``t`` and the result."""
        return self._poly(t, 0)

    def velocity(self, t) -> np.ndarray:
        """v(t) in W (m/s)."""
        return self._poly(t, 1)

    def acceleration(self, t) -> np.ndarray:
        """a(t) in W (m/s^2), without gravity."""
        return self._poly(t, 2)

    def jerk(self, t) -> np.ndarray:
        """j(t) in W (m/s^3)."""
        return self._poly(t, 3)

    def snap(self, t) -> np.ndarray:
        """Snap (m/s^4)."""
        return self._poly(t, 4)

    def sample_clamped(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) with ``t`` clamped to [0, T]; past T the vehicle is held at rest.

        Before 0 the initial state (p0, v0, a0) is returned. Shapes as for :meth:`position`.
        """
        tt, scalar = self._times(t)
        T = self.duration_s[:, None]
        tc = np.clip(tt, 0.0, T)
        p, v, a = self.position(tc), self.velocity(tc), self.acceleration(tc)
        after = (tt > T)[..., None]
        v = np.where(after, 0.0, v)
        a = np.where(after, 0.0, a)
        if scalar:
            return p[:, 0], v[:, 0], a[:, 0]
        return p, v, a

    def position_clamped(self, t) -> np.ndarray:
        """Positions only, with :meth:`sample_clamped` semantics (cheaper when rates are not needed)."""
        tt, scalar = self._times(t)
        p = self.position(np.clip(tt, 0.0, self.duration_s[:, None]))
        return p[:, 0] if scalar else p

    def final_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, v, a) at T, each ``(n, 3)``."""
        T = self.duration_s[:, None]
        return self.position(T)[:, 0], self.velocity(T)[:, 0], self.acceleration(T)[:, 0]

    def cost_per_axis(self) -> np.ndarray:
        """Time-averaged squared jerk per axis, ``(1/T) int_0^T jerk_k^2 dt``, ``(n, 3)`` (m^2/s^6)."""
        T = self.duration_s[:, None]
        a, b, g = self.alpha, self.beta, self.gamma
        return g * g + b * g * T + (b * b + a * g) * T**2 / 3.0 + a * b * T**3 / 4.0 + a * a * T**4 / 20.0

    def cost(self) -> np.ndarray:
        """Time-averaged squared jerk norm ``(n,)``: the T-RO reference's ``get_cost``."""
        return self.cost_per_axis().sum(axis=1)

    def cost_integral(self) -> np.ndarray:
        """Integrated squared jerk norm ``int_0^T |jerk|^2 dt``, ``(n,)`` (m^2/s^5)."""
        return self.cost() * self.duration_s
