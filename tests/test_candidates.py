"""Candidate sampling: the frustum, reproducibility, and end points pulled in to respect the speed limits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.candidates import (
    RETIME_MARGIN,
    CandidateConfig,
    EndCondition,
    admissible_fractions,
    goal_candidates,
    sample_candidates,
)
from agent.feasibility import DynamicLimits, InputFeasibility, dynamic_feasibility, peak_speeds
from agent.geometry import make_transform, rot_z
from agent.information import camera_point

CAM = CameraConfig()
CFG = CandidateConfig()
LIM = DynamicLimits()
P0 = np.array([0.0, 0.0, 1.5])
T_W_B = make_transform(rot_z(0.3), P0)


def test_end_points_in_the_frustum_and_reproducible():
    c = sample_candidates(P0, [0, 0, 0], [0, 0, 0], T_W_B, CAM, CFG, np.random.default_rng(4))
    p_C = camera_point(c.final_state()[0], T_W_B @ CAM.T_B_C)
    assert np.all(CAM.in_frustum(p_C))
    assert np.all((p_C[:, 2] >= CFG.range_min_m) & (p_C[:, 2] <= CFG.range_max_m))
    assert np.all((c.duration_s >= CFG.duration_min_s) & (c.duration_s <= CFG.duration_max_s))
    again = sample_candidates(P0, [0, 0, 0], [0, 0, 0], T_W_B, CAM, CFG, np.random.default_rng(4))
    np.testing.assert_array_equal(again.alpha, c.alpha)


def test_fraction_closed_form_from_rest():
    # Free ends from rest: the peak speed 2.5 lambda d / T is at the end, where the margin is RETIME_MARGIN.
    d = np.array([[4.0, 0.0, 0.0], [1.0, 0.0, 0.0], [6.0, 2.0, 0.0]])
    T = np.array([2.0, 2.0, 1.5])
    lam = admissible_fractions([0, 0, 0], [0, 0, 0], d, T, CFG, LIM)
    want = np.minimum(1.0, RETIME_MARGIN * LIM.max_speed_mps * T / (2.5 * np.linalg.norm(d, axis=1)))
    np.testing.assert_allclose(lam, want, rtol=1e-12)
    assert lam[1] == 1.0  # 1 m in 2 s peaks at 1.25 m/s: kept
    # Vertical offsets: the vertical limit binds.
    lam_z = admissible_fractions([0, 0, 0], [0, 0, 0], [[0.0, 0.0, 3.0]], [2.0], CFG, LIM)
    np.testing.assert_allclose(lam_z, RETIME_MARGIN * LIM.max_vertical_speed_mps * 2.0 / (2.5 * 3.0), rtol=1e-12)
    # Ends at rest: the peak 1.875 lambda d / T is mid-way, where the margin is halfway to RETIME_MARGIN.
    rest = replace(CFG, end_velocity=EndCondition.ZERO, end_acceleration=EndCondition.ZERO)
    lam_r = admissible_fractions([0, 0, 0], [0, 0, 0], [[6.0, 0.0, 0.0]], [2.0], rest, LIM)
    np.testing.assert_allclose(lam_r, (1 - (1 - RETIME_MARGIN) / 2) * 2.0 * 2.0 / (1.875 * 6.0), rtol=1e-9)


@pytest.mark.parametrize("v0,a0,min_ok", [([0, 0, 0], [0, 0, 0], 1.0), ([1.2, 0.4, 0.0], [0.5, 0, 0], 1.0),
                                          ([0.5, 0.2, -0.5], [0, 0, 1.0], 1.0),
                                          # Near the limit and braking: free-end primitives overshoot by
                                          # 1.5 v0 + 0.25 a0 T, which end points off the motion cannot cancel.
                                          ([1.8, 0.5, 0.2], [-1.0, 0, 0], 0.8)])
def test_pulled_candidates_respect_the_limits(v0, a0, min_ok):
    """Start states moving roughly along the view (the VELOCITY yaw policy keeps them so)."""
    plain = sample_candidates(P0, v0, a0, make_transform(rot_z(0.0), P0), CAM, CFG, np.random.default_rng(1))
    pulled = sample_candidates(P0, v0, a0, make_transform(rot_z(0.0), P0), CAM, CFG, np.random.default_rng(1), LIM)
    ok_plain = dynamic_feasibility(plain, LIM) != InputFeasibility.INFEASIBLE_SPEED
    ok = dynamic_feasibility(pulled, LIM) != InputFeasibility.INFEASIBLE_SPEED
    assert ok.mean() >= min_ok and ok_plain.mean() < 0.5
    # Same rays and durations: only the distance along each ray shrinks.
    np.testing.assert_array_equal(pulled.duration_s, plain.duration_s)
    d_plain, d_pulled = plain.final_state()[0] - P0, pulled.final_state()[0] - P0
    lam = np.linalg.norm(d_pulled, axis=1) / np.linalg.norm(d_plain, axis=1)
    np.testing.assert_allclose(d_pulled, lam[:, None] * d_plain, atol=1e-9)
    # Candidates fine as drawn keep (nearly: the sampled estimate has a margin) their full length.
    assert np.all(lam <= 1.0 + 1e-12) and np.all(lam[ok_plain] > 0.9)
    # The estimate is conservative enough that the exact peaks stay close under the limit.
    speed, _ = peak_speeds(pulled.take(np.flatnonzero(ok)))
    assert speed.max() <= LIM.max_speed_mps and speed.max() > 0.8 * LIM.max_speed_mps


def test_fractions_batch_equals_loop(rng):
    d = rng.normal(size=(20, 3)) * 4
    T = rng.uniform(1, 3, 20)
    lam = admissible_fractions([1.0, 0.2, 0.1], [0.3, -0.2, 0.4], d, T, CFG, LIM)
    for k in range(20):
        one = admissible_fractions([1.0, 0.2, 0.1], [0.3, -0.2, 0.4], d[k:k + 1], T[k:k + 1], CFG, LIM)
        assert one[0] == lam[k]


def test_goal_candidates_stop_at_the_goal_within_the_speed_limit():
    cfg, limits = CandidateConfig(goal_candidates=4), DynamicLimits()
    p0, goal = np.zeros(3), np.array([3.0, 1.0, 0.5])
    stops = goal_candidates(p0, np.zeros(3), np.zeros(3), goal, cfg, limits)
    assert stops.n == 4
    T = stops.duration_s
    p, v, a = stops.sample_clamped(T[:, None])
    np.testing.assert_allclose(p[:, 0], np.broadcast_to(goal, (4, 3)), atol=1e-9)
    np.testing.assert_allclose(v[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(a[:, 0], 0.0, atol=1e-9)
    # rest to rest: the shortest one peaks exactly at the speed limit (1.875 d / T)
    d = np.linalg.norm(goal)
    assert T[0] == pytest.approx(1.875 * d / limits.max_speed_mps)
    assert np.all(np.diff(T) > 0)
    assert peak_speeds(stops)[0][0] == pytest.approx(limits.max_speed_mps, rel=1e-6)
    assert goal_candidates(p0, np.zeros(3), np.zeros(3), [10.0, 0, 0], cfg, limits) is None  # beyond range
    assert goal_candidates(p0, np.zeros(3), np.zeros(3), goal, CandidateConfig(goal_candidates=0), limits) is None
