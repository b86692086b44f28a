"""The executing plan's setpoint reference equals the batch evaluators it shortcuts."""

from __future__ import annotations

import numpy as np
import pytest

from agent.active_plan import ActivePlan, PlanKind
from agent.attitude import yaw_along
from agent.geometry import invert_transform, make_transform, rot_z
from agent.primitives import MinJerkTrajectory
from protocol.messages import YawPolicy

S = 1_000_000_000


def _expected(plan: ActivePlan, now_ns: int):
    t = (now_ns - plan.t_start_ns) * 1e-9
    p, v, a = plan.trajectory.sample_clamped(t)
    psi, _ = yaw_along(plan.trajectory, np.array([min(max(t, 0.0), plan.duration_s)]), plan.yaw_policy,
                       plan.yaw_rad, plan.min_yaw_speed_mps)
    return p[0], v[0], a[0], float(psi[0, 0])


def _trajectory(rng, k):
    """Every third one slow (below the yaw speed, where the held heading applies), the rest fast."""
    scale = 0.05 if k % 3 == 0 else 2.0
    return MinJerkTrajectory.from_boundary(rng.normal(size=(1, 3)), scale * rng.normal(size=(1, 3)),
                                           scale * rng.normal(size=(1, 3)), rng.normal(size=(1, 3)) * scale,
                                           rng.uniform(0.5, 3.0, 1))


@pytest.mark.parametrize("policy", list(YawPolicy))
def test_reference_equals_sample_clamped_and_yaw_along(rng, policy):
    for k in range(40):
        plan = ActivePlan(_trajectory(rng, k), 5 * S, policy, float(rng.uniform(-np.pi, np.pi)), 1, PlanKind.PLANNED)
        T_ns = round(plan.duration_s * S)
        for now in (5 * S - S // 10, 5 * S, 5 * S + T_ns // 3, 5 * S + T_ns, 5 * S + T_ns + S // 2,
                    5 * S + int(rng.integers(0, T_ns))):
            got, want = plan.reference(now), _expected(plan, now)
            for g, w in zip(got[:3], want[:3], strict=True):
                np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
            assert got[3] == pytest.approx(want[3], abs=1e-12)


@pytest.mark.parametrize("policy", list(YawPolicy))
def test_a_moved_plan_gives_the_same_setpoints_in_the_vehicle_frame(rng, policy):
    """Carrying a plan into a new W (``T_new_old``) while the vehicle frame's map from W changes
    by the same motion leaves every setpoint in L as it was: position, velocity, acceleration, yaw."""
    for k in range(20):
        plan = ActivePlan(_trajectory(rng, k), 5 * S, policy, float(rng.uniform(-np.pi, np.pi)), 3, PlanKind.BRAKE)
        T_new_old = make_transform(rot_z(rng.uniform(-0.5, 0.5)), rng.normal(size=3))
        T_L_W_old = make_transform(rot_z(rng.uniform(-np.pi, np.pi)), rng.normal(size=3))
        T_L_W_new = T_L_W_old @ invert_transform(T_new_old)
        moved = plan.moved(T_new_old, seq=4)
        assert (moved.seq, moved.kind, moved.yaw_policy, moved.t_start_ns) == (4, PlanKind.BRAKE, policy, 5 * S)
        T_ns = round(plan.duration_s * S)
        for now in (5 * S - S // 10, 5 * S, 5 * S + T_ns // 3, 5 * S + T_ns + S // 2):
            a, b = plan.setpoint(now, T_L_W_old), moved.setpoint(now, T_L_W_new)
            for f in ("p_W", "v_W", "a_W"):
                np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=0, atol=1e-9)
            assert np.cos(b.yaw_rad - a.yaw_rad) == pytest.approx(1.0, abs=1e-12)
