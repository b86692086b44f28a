"""Candidate trajectories: end points sampled in the camera's view, minimum-jerk from the start state.

Following the paper (Section IV-B, Fig. 4) an end point is drawn inside the camera frustum at
the current pose estimate: a pixel ``(u, v)`` uniform over the image (less an optional margin
on each side), a depth ``z`` uniform in ``[range_min_m, range_max_m]`` along the optical axis,
``p_C = z K^-1 [u, v, 1]``, then ``p_W = T_W_B T_B_C p_C`` — so candidates are returned in W.
Durations are uniform in ``[duration_min_s, duration_max_s]``. The end velocity and
acceleration are free (natural boundary conditions) by default; ``ZERO`` ends at rest instead
(slower progress, but every candidate is a complete stopping manoeuvre). All randomness comes
from the injected generator, so a seed reproduces a candidate set.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import transform_points
from agent.primitives import MinJerkTrajectory
from protocol.config import require


class EndCondition(enum.Enum):
    """How a candidate's end velocity or acceleration is set."""

    FREE = "free"  # natural boundary condition (minimum jerk decides)
    ZERO = "zero"  # fixed to zero


@dataclass(frozen=True)
class CandidateConfig:
    """Sampling of candidate trajectories (defaults: the paper's setting)."""

    n_traj: int = 100
    range_min_m: float = 1.0
    range_max_m: float = 6.0
    duration_min_s: float = 1.0
    duration_max_s: float = 3.0
    image_margin_frac: float = 0.0
    end_velocity: EndCondition = EndCondition.FREE
    end_acceleration: EndCondition = EndCondition.FREE

    def __post_init__(self) -> None:
        require(self.n_traj >= 1, "n_traj", "must be >= 1")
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


def sample_candidates(p0_W, v0_W, a0_W, T_W_B, camera: CameraConfig, config: CandidateConfig,
                      rng: np.random.Generator) -> MinJerkTrajectory:
    """``n_traj`` minimum-jerk candidates in W from the start state ``(p0, v0, a0)`` (each ``(3,)``).

    End points come from the camera frustum at the pose estimate ``T_W_B`` (4x4), durations from
    the configured range; draws happen in a fixed order (pixels, depths, durations).
    """
    p_C = sample_endpoints_C(camera, config, rng)
    durations = rng.uniform(config.duration_min_s, config.duration_max_s, config.n_traj)
    T_W_C = np.asarray(T_W_B, dtype=float) @ camera.T_B_C
    p_W = transform_points(T_W_C, p_C)
    n = config.n_traj
    zero = np.zeros((n, 3))
    vf = None if config.end_velocity is EndCondition.FREE else zero
    af = None if config.end_acceleration is EndCondition.FREE else zero
    return MinJerkTrajectory.from_boundary(p0_W, v0_W, a0_W, p_W, durations, vf=vf, af=af)
