"""Hover heading: the view with the most information from the known map."""

from __future__ import annotations

import numpy as np
import pytest

from agent.camera import CameraConfig
from agent.geometry import wrap_angle
from agent.hover_view import best_hover_yaw, hover_view_scores
from agent.planner_config import PerceptionConfig

CAM = CameraConfig()
PERC = PerceptionConfig()


def _wall(rng, y_m: float, n: int = 400) -> np.ndarray:
    """Features on the plane y = y_m, x in [-3, 1], z in [0.5, 2.5] (out of a +x-facing camera's view)."""
    return np.column_stack([rng.uniform(-3, 1, n), np.full(n, y_m), rng.uniform(0.5, 2.5, n)])


def test_turns_from_a_blank_view_to_the_textured_wall(rng):
    pts = _wall(rng, 2.5)  # only the +y wall carries features; facing +x sees none of them
    yaw, why = best_hover_yaw([0.0, 0.0, 1.5], 0.0, pts, CAM, PERC)
    assert not why["kept"] and why["visible_now"] == 0 and why["visible_best"] > 100
    assert abs(wrap_angle(yaw - np.pi / 2)) <= np.deg2rad(30)  # looks at the wall (within the grid step)


def test_keeps_a_view_that_is_as_good(rng):
    pts = np.concatenate([_wall(rng, 2.5), _wall(rng, -2.5)])  # two equal walls: facing either is as good
    for yaw_now in (np.pi / 2, -np.pi / 2):
        yaw, why = best_hover_yaw([0.0, 0.0, 1.5], yaw_now, pts, CAM, PERC, margin_nats=5.0)
        assert why["kept"] and yaw == pytest.approx(yaw_now)
    yaw, why = best_hover_yaw([0.0, 0.0, 1.5], 0.0, np.zeros((0, 3)), CAM, PERC)
    assert why["kept"] and yaw == 0.0


def test_scores_are_those_of_single_views(rng):
    """Batch over headings equals one heading at a time."""
    pts = np.concatenate([_wall(rng, 2.5), _wall(rng, -2.5, 100)])
    yaws = np.linspace(-np.pi, np.pi, 7, endpoint=False)
    r, vis = hover_view_scores([0.3, 0.1, 1.4], yaws, pts, CAM, PERC)
    for k, y in enumerate(yaws):
        r1, v1 = hover_view_scores([0.3, 0.1, 1.4], [y], pts, CAM, PERC)
        assert r1[0] == pytest.approx(r[k], rel=1e-12) and v1[0] == vis[k]
    assert vis[np.argmin(np.abs(wrap_angle(yaws - np.pi / 2)))] > vis[np.argmin(np.abs(wrap_angle(yaws + np.pi / 2)))]
