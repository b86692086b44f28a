"""Candidate trajectories: end points sampled in the camera's view, minimum-jerk from the start state.

Following the paper (Section IV-B, Fig. 4) an end point is drawn inside the camera frustum at
the current pose estimate: a pixel ``(u, v)`` uniform over the image (less an optional margin
on each side), a depth ``z`` uniform in ``[range_min_m, range_max_m]`` along the optical axis,
``p_C = z K^-1 [u, v, 1]``, then ``p_W = T_W_B T_B_C p_C`` — so candidates are returned in W.
Durations are uniform in ``[duration_min_s, duration_max_s]``. The end velocity and
acceleration are free (natural boundary conditions) by default; ``ZERO`` ends at rest instead
(slower progress, but every candidate is a complete stopping manoeuvre). All randomness comes
from the injected generator, so a seed reproduces a candidate set.

Speed limits. The paper's sampling ignores speed: a free-end primitive from rest reaches
``2.5 d / T`` at its end (``1.875 d / T`` mid-way when it ends at rest), so 6 m in 1-3 s means
5-15 m/s, far above an indoor limit of ~2 m/s, and most candidates would be rejected. Given the
:class:`agent.feasibility.DynamicLimits`, a candidate that would exceed them is shortened along
its ray instead: its end point is pulled towards the start to the largest fraction ``lambda``
of the drawn offset that respects both limits, its duration is kept. A primitive is linear in
its boundary values; with ``tau = t / T`` its velocity is
``v(tau T) = W_v0(tau) v0 + W_a0(tau) a0 T + lambda W_D(tau) (p_f - p0) / T`` (the end values
are free or zero) with the weights ``W`` of the unit-duration primitive, so at each of
``SPEED_SAMPLES`` instants the admissible ``lambda`` is an interval (a quadratic inequality for
the speed, a linear one for the vertical speed, against ``RETIME_MARGIN`` times the limits at
the interior instants), and ``lambda`` is the largest value in ``(0, 1]`` of their
intersection. At low speed the candidates become short hops, at cruise they keep the full depth
range; directions and durations keep the paper's distributions. Choosing longer durations
instead was tried and rejected: the progress reward then ties between near and far end points
(all at the limit's mean speed), and the long ones, chosen half the time, accelerate the
vehicle far more slowly (jerk ``~10 d / T^3``). The exact check
(:func:`agent.feasibility.dynamic_feasibility`) still decides; a start state moving fast away
from an end point can leave no admissible ``lambda`` (free-end primitives overshoot by
``1.5 v0``): such a candidate keeps its end point and is rejected.
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

from agent.camera import CameraConfig
from agent.feasibility import DynamicLimits
from agent.geometry import transform_points
from agent.primitives import MinJerkTrajectory
from protocol.config import require


class EndCondition(enum.Enum):
    """How a candidate's end velocity or acceleration is set."""

    FREE = "free"  # natural boundary condition (minimum jerk decides)
    ZERO = "zero"  # fixed to zero


@dataclass(frozen=True)
class CandidateConfig:
    """Sampling of candidate trajectories (defaults: the paper's setting).

    ``goal_candidates``: beside the ``n_traj`` samples, this many stops *at the goal* (end
    velocity and acceleration zero) of increasing duration, added when the goal is within
    ``range_max_m``. Frustum samples alone rarely end at the goal, so near it a receding-horizon
    agent circles it; the goal stops let it arrive (they still pass every check: a goal out
    of view fails the depth check like any other candidate). 0 gives the paper's candidate set.
    """

    n_traj: int = 100
    range_min_m: float = 1.0
    range_max_m: float = 6.0
    duration_min_s: float = 1.0
    duration_max_s: float = 3.0
    image_margin_frac: float = 0.0
    end_velocity: EndCondition = EndCondition.FREE
    end_acceleration: EndCondition = EndCondition.FREE
    goal_candidates: int = 4

    def __post_init__(self) -> None:
        require(self.n_traj >= 1, "n_traj", "must be >= 1")
        require(self.goal_candidates >= 0, "goal_candidates", "must be >= 0")
        require(self.range_min_m > 0.0, "range_min_m", "must be positive")
        require(self.range_max_m >= self.range_min_m, "range_max_m", "must be >= range_min_m")
        require(self.duration_min_s > 0.0, "duration_min_s", "must be positive")
        require(self.duration_max_s >= self.duration_min_s, "duration_max_s", "must be >= duration_min_s")
        require(0.0 <= self.image_margin_frac < 0.5, "image_margin_frac", "must be in [0, 0.5)")


def sample_endpoints_C(camera: CameraConfig, config: CandidateConfig, rng: np.random.Generator) -> np.ndarray:
    """End points in the camera frame, ``(n_traj, 3)`` (m)."""
    n = config.n_traj
    mu, mv = config.image_margin_frac * camera.width_px, config.image_margin_frac * camera.height_px
    u = rng.uniform(mu, camera.width_px - mu, n)
    v = rng.uniform(mv, camera.height_px - mv, n)
    z = rng.uniform(config.range_min_m, config.range_max_m, n)
    return np.stack([(u - camera.cx_px) / camera.fx_px * z, (v - camera.cy_px) / camera.fy_px * z, z], axis=1)


SPEED_SAMPLES = 13  # instants (ends included) at which a candidate's speed is bounded
RETIME_MARGIN = 0.97  # interior instants must stay within this fraction of the limits (sampling slack)


@functools.lru_cache(maxsize=8)
def _velocity_weights(config: CandidateConfig) -> np.ndarray:
    """``(3, SPEED_SAMPLES)``: ``W_v0, W_a0, W_D`` of the unit-duration primitive at ``tau = 0 .. 1``.

    Three unit-duration primitives along x: from unit start velocity, from unit start
    acceleration, and to a unit end offset (the others zero); their x velocities are the weights.
    """
    unit = np.zeros((3, 3, 3))  # (input, trajectory, axis): v0, a0, pf
    unit[np.arange(3), np.arange(3), 0] = 1.0
    zero = np.zeros((3, 3))
    traj = MinJerkTrajectory.from_boundary(
        zero, unit[0], unit[1], unit[2], 1.0,
        vf=None if config.end_velocity is EndCondition.FREE else zero,
        af=None if config.end_acceleration is EndCondition.FREE else zero)
    weights = traj.velocity(np.linspace(0.0, 1.0, SPEED_SAMPLES))[:, :, 0]
    weights.flags.writeable = False
    return weights


def _interval_quadratic(A, B, C):
    """``{x : A x^2 + 2 B x + C <= 0}`` as ``(lo, hi)`` arrays (empty: lo > hi), for ``A >= 0``
    and ``B = 0`` wherever ``A = 0`` (as for ``|c + x b|^2 <= V^2``)."""
    pos = A > 0.0
    safe = np.where(pos, A, 1.0)
    disc = B * B - A * C
    root = np.sqrt(np.maximum(disc, 0.0))
    empty = np.where(pos, disc < 0.0, C > 0.0)
    lo = np.where(empty, np.inf, np.where(pos, (-B - root) / safe, -np.inf))
    hi = np.where(empty, -np.inf, np.where(pos, (-B + root) / safe, np.inf))
    return lo, hi


def _interval_linear(b, c):
    """``{x : b x + c <= 0}`` as ``(lo, hi)`` arrays (empty: lo > hi)."""
    x = -c / np.where(b != 0.0, b, 1.0)
    empty = (b == 0.0) & (c > 0.0)
    lo = np.where(empty, np.inf, np.where(b < 0.0, x, -np.inf))
    hi = np.where(empty, -np.inf, np.where(b > 0.0, x, np.inf))
    return lo, hi


def _dot3(a, b):
    """Dot products over the last axis (length 3), written out so that a batch rounds like a single row."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def admissible_fractions(v0_W, a0_W, offsets_W, durations, config: CandidateConfig, limits: DynamicLimits,
                         up_W=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The fraction ``lambda (n,)`` of each end offset ``offsets_W (n, 3)`` to keep (see the module docstring).

    1 where the full offset respects the limits at the sampled instants (or where no fraction
    does), else the largest admissible fraction.
    """
    w0, w1, w2 = _velocity_weights(config)
    v0, a0 = np.asarray(v0_W, dtype=float).reshape(3), np.asarray(a0_W, dtype=float).reshape(3)
    up = np.asarray(up_W, dtype=float)
    D = np.asarray(offsets_W, dtype=float)
    T = np.asarray(durations, dtype=float)[:, None]
    # The start state is what it is; later instants leave room for the speed between samples.
    margin = 1.0 - (1.0 - RETIME_MARGIN) * np.linspace(0.0, 1.0, SPEED_SAMPLES)
    # v = c + lambda b per candidate and instant, c = w0 v0 + w1 T a0, b = (w2 / T) D: only dot products.
    k = w2 / T  # (n, S)
    cc = w0 * w0 * _dot3(v0, v0) + 2.0 * w0 * w1 * T * _dot3(v0, a0) + (w1 * T) ** 2 * _dot3(a0, a0)
    cb = k * (w0 * _dot3(D, v0)[:, None] + w1 * T * _dot3(D, a0)[:, None])
    bb = k * k * _dot3(D, D)[:, None]
    V = margin * limits.max_speed_mps
    lo, hi = _interval_quadratic(bb, cb, cc - V * V)
    if np.isfinite(limits.max_vertical_speed_mps):
        cz = w0 * _dot3(v0, up) + w1 * T * _dot3(a0, up)
        bz = k * _dot3(D, up)[:, None]
        Vz = margin * limits.max_vertical_speed_mps
        for sign in (1.0, -1.0):  # sign (cz + lambda bz) <= Vz
            lo_z, hi_z = _interval_linear(sign * bz, sign * cz - Vz)
            lo, hi = np.maximum(lo, lo_z), np.minimum(hi, hi_z)
    lo, hi = lo.max(axis=1), hi.min(axis=1)
    ok = (hi >= lo) & (hi > 0.0) & (lo <= 1.0)
    return np.where(ok, np.clip(hi, 0.0, 1.0), 1.0)


def sample_candidates(p0_W, v0_W, a0_W, T_W_B, camera: CameraConfig, config: CandidateConfig,
                      rng: np.random.Generator, limits: DynamicLimits | None = None,
                      up_W=(0.0, 0.0, 1.0)) -> MinJerkTrajectory:
    """``n_traj`` minimum-jerk candidates in W from the start state ``(p0, v0, a0)`` (each ``(3,)``).

    End points come from the camera frustum at the pose estimate ``T_W_B`` (4x4), durations from
    the configured range; draws happen in a fixed order (pixels, depths, durations). With
    ``limits``, end points are pulled in to respect its speed limits (see the module docstring).
    """
    p_C = sample_endpoints_C(camera, config, rng)
    durations = rng.uniform(config.duration_min_s, config.duration_max_s, config.n_traj)
    T_W_C = np.asarray(T_W_B, dtype=float) @ camera.T_B_C
    p_W = transform_points(T_W_C, p_C)
    if limits is not None and limits.limits_speed:
        p0 = np.asarray(p0_W, dtype=float).reshape(3)
        lam = admissible_fractions(v0_W, a0_W, p_W - p0, durations, config, limits, up_W)
        p_W = p0 + lam[:, None] * (p_W - p0)
    n = config.n_traj
    zero = np.zeros((n, 3))
    vf = None if config.end_velocity is EndCondition.FREE else zero
    af = None if config.end_acceleration is EndCondition.FREE else zero
    return MinJerkTrajectory.from_boundary(p0_W, v0_W, a0_W, p_W, durations, vf=vf, af=af)


GOAL_DURATION_FACTORS = (1.0, 1.3, 1.7, 2.2, 3.0, 4.0)


def goal_candidates(p0_W, v0_W, a0_W, goal_W, config: CandidateConfig,
                    limits: DynamicLimits | None = None) -> MinJerkTrajectory | None:
    """Stops at the goal (end velocity and acceleration zero), or None when the goal is farther
    than ``range_max_m`` or none are asked for. Durations start at the rest-to-rest time that
    keeps the speed limit (``1.875 d / v_max``, not below ``duration_min_s``) and grow by the
    factors of :data:`GOAL_DURATION_FACTORS`."""
    k = min(config.goal_candidates, len(GOAL_DURATION_FACTORS))
    p0 = np.asarray(p0_W, dtype=float).reshape(3)
    goal = np.asarray(goal_W, dtype=float).reshape(3)
    d = float(np.linalg.norm(goal - p0))
    if k == 0 or d > config.range_max_m or d < 1e-6:
        return None
    v_max = limits.max_speed_mps if limits is not None and limits.limits_speed else np.inf
    t_rest = max(config.duration_min_s, 1.875 * d / v_max if np.isfinite(v_max) else 0.0)
    durations = t_rest * np.asarray(GOAL_DURATION_FACTORS[:k])
    zero = np.zeros((k, 3))
    return MinJerkTrajectory.from_boundary(p0, v0_W, a0_W, np.broadcast_to(goal, (k, 3)), durations, vf=zero, af=zero)
