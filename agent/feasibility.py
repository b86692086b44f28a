"""Input and position feasibility of minimum-jerk trajectories (Mueller et al., T-RO 2015), batched.

Input feasibility. A quadrotor following s(t) needs the mass-normalised thrust
``f(t) = |a(t) - g|`` (m/s^2, ``g = (0, 0, -9.81)`` in ENU) within ``[f_min, f_max]`` and body
rates ``|omega| <= omega_max``. The T-RO paper proves a section [t1, t2] feasible or infeasible
from cheap bounds and otherwise halves it, recursively, down to a minimum section time:

1. a section shorter than ``min_section_s`` is ``INDETERMINABLE``;
2. thrust at t1 or t2 above f_max: ``INFEASIBLE_THRUST_HIGH``; below f_min: ``INFEASIBLE_THRUST_LOW``;
3. per axis, the acceleration range on the section (from the ends and the interior roots of the
   jerk) bounds the thrust vector: any axis component beyond f_max is ``INFEASIBLE_THRUST_HIGH``;
   the box gives ``f_lo <= f <= f_hi`` (an axis whose range crosses zero adds nothing to f_lo)
   and, with the largest squared jerk per axis, ``|omega| <= sqrt(sum j_max^2) / f_lo``;
4. ``f_hi < f_min``: ``INFEASIBLE_THRUST_LOW``; ``f_lo > f_max``: ``INFEASIBLE_THRUST_HIGH``;
5. if any bound is inconclusive (``f_lo < f_min``, ``f_hi > f_max`` or the rate bound above
   ``omega_max``) the section is halved; otherwise it is ``FEASIBLE``.

The verdict of a trajectory is that of its first section, in time order, that is not proven
feasible, which is what the paper's depth-first recursion returns. Here all trajectories and
sections are processed level by level (breadth first) with numpy, pruning sections that start
after a known failure, which gives the same verdict. Nothing is cached between calls (the
reference's stale peak-time cache is a known trap). Callers treat ``INDETERMINABLE`` as
infeasible (:attr:`InputFeasibility.is_feasible`).

Speed limits (not part of the T-RO test). ``DynamicLimits.max_speed_mps`` bounds ``|v|`` and
``max_vertical_speed_mps`` bounds ``|v . up|`` on all of [0, T], checked exactly from the
polynomials (:func:`peak_speeds`); :func:`dynamic_feasibility` applies them before the input
test and reports ``INFEASIBLE_SPEED``.

Position feasibility. A half-space ``{p : (p - point) . n > margin}`` (n normalised; floor,
walls, ceiling) holds on [0, T] iff the minimum of the quintic ``(s(t) - point) . n`` over
[0, T] exceeds the margin; the minimum is at an end or at a root of the quartic
``v(t) . n``. Only [0, T] is considered (touching counts as infeasible). A vehicle can be
outside already (an overshoot past a geofence's ceiling, an estimate that moved); then no
trajectory keeps the margin, so ``position_feasible(..., recovering=True)`` also passes one
that never goes further out than its start: back in, or along the plane.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent.geometry import row_norm
from agent.poly_roots import roots_in_interval
from agent.primitives import MinJerkTrajectory
from protocol.config import require

GRAVITY_W = np.array([0.0, 0.0, -9.81])


class InputFeasibility(enum.IntEnum):
    """Outcome of the input feasibility test; :attr:`reference_name` is the T-RO code's name."""

    FEASIBLE = 0
    INDETERMINABLE = 1
    INFEASIBLE_THRUST_HIGH = 2
    INFEASIBLE_THRUST_LOW = 3
    INFEASIBLE_SPEED = 4  # not a T-RO outcome: the speed limits (only from dynamic_feasibility)

    @property
    def reference_name(self) -> str:
        return _REFERENCE_NAMES[self]

    @classmethod
    def from_reference_name(cls, name: str) -> InputFeasibility:
        return {v: k for k, v in _REFERENCE_NAMES.items()}[name]

    @property
    def is_feasible(self) -> bool:
        """The coarse view: only a proof of feasibility counts (indeterminable is infeasible)."""
        return self is InputFeasibility.FEASIBLE


_REFERENCE_NAMES = {
    InputFeasibility.FEASIBLE: "Feasible",
    InputFeasibility.INDETERMINABLE: "Indeterminable",
    InputFeasibility.INFEASIBLE_THRUST_HIGH: "InfeasibleThrustHigh",
    InputFeasibility.INFEASIBLE_THRUST_LOW: "InfeasibleThrustLow",
    InputFeasibility.INFEASIBLE_SPEED: "InfeasibleSpeed",
}

_SPLIT = -1  # internal code: the section must be halved


@dataclass(frozen=True)
class DynamicLimits:
    """Limits of the vehicle: inputs (mass-normalised thrust, body rates) and speeds.

    Input defaults for a typical 1-2 kg research quadrotor: thrust 5-25 m/s^2 (a thrust-to-weight
    ratio of about 2.5, and enough collective thrust to keep the rotors well above idle),
    body rates up to 10 rad/s, and sections down to 20 ms (the T-RO paper's value).

    Speed defaults for indoor flight with a VIO camera in rooms and hallways of 10-20 m:
    ``max_speed_mps = 2.0`` (stopping from it takes about 1 m at a gentle 2 m/s^2, less than
    the depth camera's reliable range, and keeps motion blur moderate) and
    ``max_vertical_speed_mps = 1.0`` (PX4's indoor-safe climb and descent rates are of this
    order, and descending fast into one's own downwash is what to avoid). ``inf`` disables
    either (TOML configs take finite numbers only: use a large value there).
    :func:`input_feasibility` (the T-RO test) ignores them;
    :func:`dynamic_feasibility` checks both, exactly, along the whole trajectory.
    """

    f_min_mps2: float = 5.0
    f_max_mps2: float = 25.0
    omega_max_radps: float = 10.0
    min_section_s: float = 0.02
    max_speed_mps: float = 2.0
    max_vertical_speed_mps: float = 1.0

    def __post_init__(self) -> None:
        require(self.f_min_mps2 >= 0.0, "f_min_mps2", "must be >= 0")
        require(self.f_max_mps2 > self.f_min_mps2, "f_max_mps2", "must exceed f_min_mps2")
        require(self.omega_max_radps > 0.0, "omega_max_radps", "must be positive")
        require(self.min_section_s > 0.0, "min_section_s", "must be positive")
        require(self.max_speed_mps > 0.0, "max_speed_mps", "must be positive (inf disables it)")
        require(self.max_vertical_speed_mps > 0.0, "max_vertical_speed_mps", "must be positive (inf disables it)")

    @property
    def limits_speed(self) -> bool:
        """True if either speed limit is finite."""
        return bool(np.isfinite(self.max_speed_mps) or np.isfinite(self.max_vertical_speed_mps))


def thrust(traj: MinJerkTrajectory, t, gravity_W=GRAVITY_W) -> np.ndarray:
    """Mass-normalised thrust ``|a(t) - g|`` (m/s^2); shape of ``traj.position(t)`` without the last axis."""
    return row_norm(traj.acceleration(t) - gravity_W, axis=-1)


def thrust_direction_rate_norm(traj: MinJerkTrajectory, t, gravity_W=GRAVITY_W) -> np.ndarray:
    """``|d/dt (a - g)/|a - g||`` = ``|j - n (n . j)| / |a - g|`` (rad/s): the body rate without yaw."""
    f = traj.acceleration(t) - gravity_W
    j = traj.jerk(t)
    fn = row_norm(f, axis=-1, keepdims=True)
    n = f / fn
    return row_norm(j - n * np.sum(n * j, axis=-1, keepdims=True), axis=-1) / fn[..., 0]


def _poly_acc(c, t):
    """Acceleration per axis of the coefficient rows ``c = (a0, gamma, beta, alpha)``, t ``(k,)`` or ``(k, m)``."""
    a0, ga, be, al = c
    return a0 + t * (ga + t * (be / 2.0 + t * al / 6.0))


def _section_verdicts(coef, t1, t2, limits: DynamicLimits, gravity_W) -> np.ndarray:
    """Verdict codes (:class:`InputFeasibility` or ``_SPLIT``) of sections [t1, t2], each ``(k,)``.

    ``coef`` = (a0, gamma, beta, alpha), each ``(k, 3)``: the coefficients of each section's trajectory.
    """
    _, ga, be, al = coef
    fmin, fmax, wmax = limits.f_min_mps2, limits.f_max_mps2, limits.omega_max_radps
    tt1, tt2 = t1[:, None], t2[:, None]
    acc1 = _poly_acc(coef, tt1)
    acc2 = _poly_acc(coef, tt2)
    f1 = row_norm(acc1 - gravity_W, axis=1)
    f2 = row_norm(acc2 - gravity_W, axis=1)

    # Interior extrema of the acceleration: roots of jerk = alpha/2 t^2 + beta t + gamma.
    with np.errstate(divide="ignore", invalid="ignore"):
        quad = al != 0.0
        det = be * be - 2.0 * ga * al
        sq = np.sqrt(np.where(det >= 0.0, det, 0.0))
        r1 = np.where(quad, np.where(det >= 0.0, (-be + sq) / al, np.nan), np.where(be != 0.0, -ga / be, np.nan))
        r2 = np.where(quad & (det >= 0.0), (-be - sq) / al, np.nan)
    amin = np.minimum(acc1, acc2)
    amax = np.maximum(acc1, acc2)
    for r in (r1, r2):
        inside = (r > tt1) & (r < tt2)
        ar = _poly_acc(coef, np.where(inside, r, 0.0))
        amin = np.where(inside, np.minimum(amin, ar), amin)
        amax = np.where(inside, np.maximum(amax, ar), amax)
    lo = amin - gravity_W
    hi = amax - gravity_W
    axis_high = np.any(np.maximum(lo * lo, hi * hi) > fmax * fmax, axis=1)
    lo_abs, hi_abs = np.abs(lo), np.abs(hi)
    fmin_sq = np.sum(np.where(lo * hi < 0.0, 0.0, np.minimum(lo_abs, hi_abs) ** 2), axis=1)
    fmax_sq = np.sum(np.maximum(lo_abs, hi_abs) ** 2, axis=1)

    # Largest squared jerk on the section: ends, and the vertex of the jerk parabola.
    j1 = ga + be * tt1 + al / 2.0 * tt1 * tt1
    j2 = ga + be * tt2 + al / 2.0 * tt2 * tt2
    jsq = np.maximum(j1 * j1, j2 * j2)
    with np.errstate(divide="ignore", invalid="ignore"):
        tv = np.where(quad, -be / al, np.nan)
    inside = (tv > tt1) & (tv < tt2)
    tvs = np.where(inside, tv, 0.0)
    jv = ga + be * tvs + al / 2.0 * tvs * tvs
    jsq = np.where(inside, np.maximum(jv * jv, jsq), jsq)
    jmax_sq = jsq.sum(axis=1)

    f_lo = np.sqrt(fmin_sq)
    f_hi = np.sqrt(fmax_sq)
    with np.errstate(divide="ignore", invalid="ignore"):
        w_bound = np.where(fmin_sq > 1e-6, np.sqrt(jmax_sq / fmin_sq), np.inf)

    # The checks in the paper's order; np.select takes the first condition that holds.
    conditions = [
        (t2 - t1) < limits.min_section_s,
        np.maximum(f1, f2) > fmax,
        np.minimum(f1, f2) < fmin,
        axis_high,
        f_hi < fmin,
        f_lo > fmax,
        (f_lo < fmin) | (f_hi > fmax) | (w_bound > wmax),
    ]
    choices = [
        InputFeasibility.INDETERMINABLE,
        InputFeasibility.INFEASIBLE_THRUST_HIGH,
        InputFeasibility.INFEASIBLE_THRUST_LOW,
        InputFeasibility.INFEASIBLE_THRUST_HIGH,
        InputFeasibility.INFEASIBLE_THRUST_LOW,
        InputFeasibility.INFEASIBLE_THRUST_HIGH,
        _SPLIT,
    ]
    return np.select(conditions, [int(c) for c in choices], default=int(InputFeasibility.FEASIBLE))


def input_feasibility(traj: MinJerkTrajectory, limits: DynamicLimits, gravity_W=GRAVITY_W) -> np.ndarray:
    """Input feasibility verdict of every trajectory, ``(n,) int8`` of :class:`InputFeasibility` codes."""
    gravity_W = np.asarray(gravity_W, dtype=float)
    n = traj.n
    verdict = np.full(n, int(InputFeasibility.FEASIBLE), dtype=np.int8)
    first_bad = np.full(n, np.inf)  # start time of the earliest section known not to be feasible
    owner = np.arange(n)
    t1 = np.zeros(n)
    t2 = traj.duration_s.copy()
    coef_all = (traj.a0, traj.gamma, traj.beta, traj.alpha)
    while owner.size:
        keep = t1 < first_bad[owner]
        owner, t1, t2 = owner[keep], t1[keep], t2[keep]
        if not owner.size:
            break
        codes = _section_verdicts(tuple(c[owner] for c in coef_all), t1, t2, limits, gravity_W)
        bad = (codes != _SPLIT) & (codes != int(InputFeasibility.FEASIBLE))
        if np.any(bad):
            bo, bt, bc = owner[bad], t1[bad], codes[bad]
            earliest = first_bad.copy()
            np.minimum.at(earliest, bo, bt)
            winner = bt == earliest[bo]
            improved = winner & (bt < first_bad[bo])
            verdict[bo[improved]] = bc[improved]
            first_bad = earliest
        split = codes == _SPLIT
        half = (t1[split] + t2[split]) / 2.0
        owner = np.concatenate([owner[split], owner[split]])
        t1, t2 = np.concatenate([t1[split], half]), np.concatenate([half, t2[split]])
    return verdict


# --- speed limits --------------------------------------------------------------------------


def _product_sum(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Coefficients (ascending) of ``sum_axis A_axis(t) B_axis(t)``; ``A (n, da, 3)``, ``B (n, db, 3)``."""
    n, da, _ = A.shape
    db = B.shape[1]
    out = np.zeros((n, da + db - 1))
    for i in range(da):
        out[:, i: i + db] += np.einsum("nj,nkj->nk", A[:, i], B)
    return out


def max_speed(traj: MinJerkTrajectory) -> np.ndarray:
    """Exact maximum over [0, T] of the speed ``|v(t)|``, ``(n,)`` (m/s); see :func:`peak_speeds`."""
    T = traj.duration_s
    zero = np.zeros(traj.n)
    Cv, Ca = traj.power_coefficients(1), traj.power_coefficients(2)  # (n, 5, 3), (n, 4, 3)
    t = np.concatenate([zero[:, None], T[:, None], roots_in_interval(_product_sum(Cv, Ca), zero, T)], axis=1)
    v = traj.velocity(t)
    return np.sqrt(np.max(np.sum(v * v, axis=-1), axis=1))


def max_vertical_speed(traj: MinJerkTrajectory, vertical_W=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Exact maximum over [0, T] of ``|v(t) . up|``, ``(n,)`` (m/s); see :func:`peak_speeds`."""
    up = np.asarray(vertical_W, dtype=float)
    up = up / np.linalg.norm(up)
    T = traj.duration_s
    zero = np.zeros(traj.n)
    Ca = traj.power_coefficients(2)
    t = np.concatenate([zero[:, None], T[:, None], roots_in_interval(Ca @ up, zero, T)], axis=1)
    return np.max(np.abs(traj.velocity(t) @ up), axis=1)


def peak_speeds(traj: MinJerkTrajectory, vertical_W=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Exact maxima over [0, T] of the speed ``|v(t)|`` and of ``|v(t) . up|``, each ``(n,)`` (m/s).

    ``|v|^2`` is a polynomial of degree 8: its maximum is at an end or at a real root of its
    derivative ``2 v . a`` (degree 7); ``v . up`` is a quartic whose extremes are at the ends or
    at roots of ``a . up`` (a cubic). The roots in [0, T] come from :mod:`agent.poly_roots`
    (isolation by derivatives), so the result is exact to floating-point accuracy.
    """
    return max_speed(traj), max_vertical_speed(traj, vertical_W)


def speed_feasible(traj: MinJerkTrajectory, limits: DynamicLimits, vertical_W=(0.0, 0.0, 1.0),
                   peaks=None) -> np.ndarray:
    """True where ``|v| <= max_speed_mps`` and ``|v . up| <= max_vertical_speed_mps`` on all of [0, T], ``(n,)``.

    ``peaks``: the ``(speed, vertical)`` of :func:`peak_speeds` if the caller has them.
    """
    if not limits.limits_speed:
        return np.ones(traj.n, dtype=bool)
    speed, vertical = peak_speeds(traj, vertical_W) if peaks is None else peaks
    return (speed <= limits.max_speed_mps) & (vertical <= limits.max_vertical_speed_mps)


def dynamic_feasibility(traj: MinJerkTrajectory, limits: DynamicLimits, gravity_W=GRAVITY_W,
                        peaks=None) -> np.ndarray:
    """Speed limits, then the T-RO input test: ``(n,) int8`` :class:`InputFeasibility` codes.

    ``INFEASIBLE_SPEED`` where a speed limit is exceeded anywhere on [0, T]; otherwise the
    verdict of :func:`input_feasibility`. Up is minus the gravity direction. ``peaks``: as for
    :func:`speed_feasible`.
    """
    g = np.asarray(gravity_W, dtype=float)
    ok = speed_feasible(traj, limits, -g, peaks)
    verdict = np.full(traj.n, int(InputFeasibility.INFEASIBLE_SPEED), dtype=np.int8)
    if ok.any():
        rows = np.flatnonzero(ok)
        verdict[rows] = input_feasibility(traj if rows.size == traj.n else traj.take(rows), limits, g)
    return verdict


# --- position feasibility ----------------------------------------------------------------


@dataclass(frozen=True)
class HalfSpace:
    """The allowed side ``(p - point_W) . normal > 0`` of a plane (normal need not be unit)."""

    point_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        require(float(np.linalg.norm(self.normal)) > 1e-9, "normal", "must be a non-zero vector")


def box_half_spaces(lo_W, hi_W) -> tuple[HalfSpace, ...]:
    """The six half-spaces whose intersection is the box ``lo_W < p < hi_W`` (W, m): a geofence."""
    lo, hi = (tuple(float(x) for x in v) for v in (lo_W, hi_W))
    require(len(lo) == 3 and len(hi) == 3 and all(a < b for a, b in zip(lo, hi, strict=True)), "geofence",
            "needs three lower bounds each below its upper bound")
    out = []
    for axis in range(3):
        n = [0.0, 0.0, 0.0]
        n[axis] = 1.0
        out.append(HalfSpace(lo, tuple(n)))
        n[axis] = -1.0
        out.append(HalfSpace(hi, tuple(n)))
    return tuple(out)


def _real_roots_clipped(coeffs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Real parts of all roots of polynomials ``coeffs (k, d+1)`` (ascending powers), clipped to [lo, hi].

    The companion-matrix reference of :func:`agent.poly_roots.roots_in_interval` (used without numba).

    Complex roots are kept (their real parts, clipped): every returned time lies in [lo, hi], so
    evaluating there never undershoots the true minimum, and every real root inside is included.
    Degree drops (vanishing leading coefficients) are handled by grouping.
    """
    d1 = coeffs.shape[1]
    deg = d1 - 1
    out = np.repeat(lo[:, None], deg, axis=1)
    mag = np.abs(coeffs)
    scale = mag.max(axis=1)
    significant = mag > 1e-13 * np.where(scale > 0, scale, 1.0)[:, None]
    eff = np.where(significant.any(axis=1), d1 - 1 - np.argmax(significant[:, ::-1], axis=1), 0)
    for d in ([deg] if np.all(eff == deg) else np.unique(eff)):
        if d < 1:
            continue
        rows = np.flatnonzero(eff == d)
        c = coeffs[rows, : d + 1]
        comp = np.zeros((rows.size, d, d))
        comp[:, 0, :] = -c[:, d - 1 :: -1] / c[:, d : d + 1]
        if d > 1:
            comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
        out[rows, :d] = np.linalg.eigvals(comp).real
    return np.clip(out, lo[:, None], hi[:, None])


def min_plane_distance(traj: MinJerkTrajectory, points_W, normals) -> np.ndarray:
    """Minimum over [0, T] of ``(s(t) - point) . n_hat`` per trajectory and plane, ``(n, m)`` (m).

    ``points_W``, ``normals``: ``(m, 3)``; normals are normalised here.
    """
    return _plane_distances(traj, points_W, normals)[0]


def _plane_distances(traj: MinJerkTrajectory, points_W, normals) -> tuple[np.ndarray, np.ndarray]:
    """``(minimum over [0, T], value at t = 0)`` of the signed plane distances, each ``(n, m)``."""
    P = np.atleast_2d(np.asarray(points_W, dtype=float))
    N = np.atleast_2d(np.asarray(normals, dtype=float))
    N = N / row_norm(N, axis=1, keepdims=True)
    n, m = traj.n, P.shape[0]
    proj = lambda x: x @ N.T  # noqa: E731  (n, 3) -> (n, m)
    # d'(t) = v(t).n = c0 + c1 t + c2 t^2 + c3 t^3 + c4 t^4
    coeffs = np.stack(
        [proj(traj.v0), proj(traj.a0), proj(traj.gamma) / 2.0, proj(traj.beta) / 6.0, proj(traj.alpha) / 24.0],
        axis=-1,
    ).reshape(n * m, 5)
    T = np.repeat(traj.duration_s, m)
    roots = roots_in_interval(coeffs, np.zeros(n * m), T).reshape(n, m, 4)
    times = np.concatenate([np.zeros((n, m, 1)), T.reshape(n, m, 1), roots], axis=2)  # (n, m, 6)
    pos = traj.position(times.reshape(n, m * 6)).reshape(n, m, 6, 3)
    d = np.einsum("nmkj,mj->nmk", pos - P[None, :, None, :], N)
    return d.min(axis=2), d[:, :, 0]


def position_feasible(traj: MinJerkTrajectory, half_spaces, margin_m: float = 0.0, *,
                      recovering: bool = False) -> np.ndarray:
    """True where a trajectory keeps ``(s(t) - point) . n_hat > margin_m`` for every half-space on [0, T].

    ``half_spaces``: a sequence of :class:`HalfSpace`. Returns ``(n,)`` bool (all True if empty).
    ``recovering``: a half-space also holds where the distance never falls below its value at
    ``t = 0`` (the minimum is the start itself): the only trajectories left to a vehicle that
    starts outside it, and never a way out for one that starts inside (whose start is above
    the margin, so this implies the strict test).
    """
    if not half_spaces:
        return np.ones(traj.n, dtype=bool)
    P = np.array([h.point_W for h in half_spaces], dtype=float)
    N = np.array([h.normal for h in half_spaces], dtype=float)
    lowest, start = _plane_distances(traj, P, N)
    ok = lowest > margin_m
    if recovering:
        ok |= lowest >= start  # the start is one of the sampled times, so equality is exact
    return np.all(ok, axis=1)
