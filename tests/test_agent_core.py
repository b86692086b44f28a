"""The agent's decision logic: ordering, start state, hysteresis, braking, goal, frames, alignment."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from agent.active_plan import PlanKind
from agent.agent_config import AgentConfig, BehaviourConfig, VehicleFrame
from agent.brake import brake_trajectory
from agent.camera import CameraConfig
from agent.core import AgentCore, Decision
from agent.descriptors import random_descriptors
from agent.geometry import invert_transform, make_transform, rot_z, transform_points
from agent.neighbours import NeighbourTable
from agent.primitives import MinJerkTrajectory
from protocol.messages import AgentMode, DepthImage, FeatureMap, TrajectoryPlan, VioEstimate, VioHealth

CAM = CameraConfig()
S = 1_000_000_000  # ns per second


class WallScene:
    """Landmarks on a wall at x = 6 m (y in [-4, 4], z in [0, 3]), seen by a forward camera."""

    def __init__(self, seed=0, n=600):
        rng = np.random.default_rng(seed)
        self.points_W = np.column_stack([np.full(n, 6.0), rng.uniform(-4, 4, n), rng.uniform(0.2, 3.0, n)])
        self.desc = random_descriptors(n, rng)

    def vio(self, agent, T_W_B, stamp_ns, seq, *, drift=None, v_W=None):
        """A VIO message from true pose ``T_W_B``, the estimate being ``drift @ T_W_B`` (V = W)."""
        drift = np.eye(4) if drift is None else drift
        v_W = np.zeros(3) if v_W is None else v_W
        T_B_W = invert_transform(T_W_B)
        p_B = transform_points(T_B_W, self.points_W)
        p_C = transform_points(invert_transform(CAM.T_B_C), p_B)
        vis = np.flatnonzero(CAM.in_frustum(p_C))
        est = drift @ T_W_B
        return VioEstimate(agent=agent, seq=seq, stamp_ns=stamp_ns, T_V_B=est, v_V=drift[:3, :3] @ v_W,
                           pose_cov=np.diag([1e-4] * 3 + [1e-6] * 3), health=VioHealth.OK,
                           descriptors=self.desc[vis], points_B=p_B[vis],
                           point_cov_B=np.tile(np.eye(3) * 1e-4, (vis.size, 1, 1)), landmark_ids=vis)

    @staticmethod
    def free_depth(agent, stamp_ns, seq, depth_m=10.0):
        small = CAM.scaled(64, 48)
        return DepthImage(agent=agent, seq=seq, stamp_ns=stamp_ns, fx_px=small.fx_px, fy_px=small.fy_px,
                          cx_px=small.cx_px, cy_px=small.cy_px, max_range_m=10.0, T_B_C=CAM.T_B_C,
                          depth_m=np.full((48, 64), depth_m, np.float32))


def box_depth(agent, T_W_B, stamp_ns, seq, lo, hi, max_range_m=10.0):
    """A 64x48 depth image from inside the box ``lo..hi`` (W, m): each pixel's ray to the first wall."""
    small = CAM.scaled(64, 48)
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    rays_C = np.stack([(u - small.cx_px) / small.fx_px, (v - small.cy_px) / small.fy_px, np.ones_like(u)], axis=-1)
    T_W_C = T_W_B @ CAM.T_B_C
    d_W = rays_C @ T_W_C[:3, :3].T
    o = T_W_C[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d_W > 0, (hi - o) / d_W, (lo - o) / d_W)  # per axis: the wall ahead along the ray
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf).min(axis=-1)  # z_C = 1 on the ray: t is the depth
    depth = np.minimum(t, max_range_m).astype(np.float32)  # beyond the range: the range (as sim_world.depth)
    return DepthImage(agent=agent, seq=seq, stamp_ns=stamp_ns, fx_px=small.fx_px, fy_px=small.fy_px,
                      cx_px=small.cx_px, cy_px=small.cy_px, max_range_m=max_range_m, T_B_C=CAM.T_B_C, depth_m=depth)


def pose(x, y, z, yaw=0.0):
    return make_transform(rot_z(yaw), [x, y, z])


def flying_core(scene, goal=(4.0, 0.0, 1.5), config=None, seed=1, at=(0.0, 0.0, 1.5), t0=S):
    core = AgentCore("a0", goal, config or AgentConfig(), rng=np.random.default_rng(seed))
    core.on_vio(scene.vio("a0", pose(*at), t0, 0), t0)
    core.on_depth(scene.free_depth("a0", t0, 0), t0)
    assert core.ready_to_fly
    core.takeoff_started()
    core.airborne(t0)
    assert core.mode is AgentMode.FLYING
    return core


def step(core, scene, t_ns, seq, T_W_B=None, **kw):
    """Feed a VIO estimate at the current reference (perfect tracking) and plan."""
    if T_W_B is None:
        p, v, _, yaw = core.active.reference(t_ns)
        T_W_B, kw = pose(*p, yaw), {**kw, "v_W": v}
    core.on_vio(scene.vio("a0", T_W_B, t_ns, seq, **kw), t_ns)
    core.on_depth(scene.free_depth("a0", t_ns, seq), t_ns)
    prop = core.propose_plan(t_ns)
    core.commit(prop)
    return prop


# --- neighbour table ------------------------------------------------------------------------

def _plan(agent, seq, t_start_ns, duration_s=1.0):
    z = np.zeros(3)
    return TrajectoryPlan(agent=agent, seq=seq, t_start_ns=t_start_ns, duration_s=duration_s, p0=z, v0=z, a0=z,
                          alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)


def test_neighbour_ordering_duplicates_restart_and_timeouts():
    nt = NeighbourTable("a0", timeout_s=1.0)
    assert nt.ingest_plan(_plan("a1", 5, 10 * S), now_ns=10 * S)
    assert not nt.ingest_plan(_plan("a1", 5, 10 * S), now_ns=10 * S)  # duplicate
    assert not nt.ingest_plan(_plan("a1", 4, 9 * S), now_ns=10 * S)  # out of order
    assert nt.ingest_plan(_plan("a1", 0, 11 * S), now_ns=11 * S)  # restarted sender: seq reset, later stamp
    assert not nt.ingest_plan(_plan("a0", 9, 12 * S), now_ns=12 * S)  # our own echo
    assert nt.counters["plan_duplicate"] == 1 and nt.counters["plan_out_of_order"] == 1
    assert [p.seq for p in nt.live_plans(11 * S)] == [0]
    # ended more than the timeout ago: stale, although the sender is still heard from
    nt.ingest_map(FeatureMap(agent="a1", seq=0, stamp_ns=13 * S, T_W_B=np.eye(4), pose_cov=np.eye(6),
                             descriptors=np.zeros((0, 32), np.uint8), points_B=np.zeros((0, 3)),
                             point_cov_B=np.zeros((0, 3, 3))), now_ns=13 * S)
    assert nt.live_plans(13_500_000_000) == []
    assert len(nt.live_maps(13 * S)) == 1
    assert nt.prune(14_100_000_000) == ["a1"]
    nt.ingest_plan(_plan("a2", 0, 20 * S), now_ns=20 * S)
    nt.joined("a2")
    nt.left("a2")
    assert nt.live(20 * S) == [] and len(nt) == 0


# --- planning -------------------------------------------------------------------------------

def test_plans_alone_and_starts_from_the_reference_when_tracking():
    scene = WallScene()
    core = flying_core(scene)
    first = step(core, scene, 2 * S, 1)
    assert first.decision is Decision.NEW and core.active.kind is PlanKind.PLANNED
    nxt = step(core, scene, 2 * S + S // 10, 2)
    assert nxt.record["start"] == "reference"
    assert nxt.record["tracking_error_m"] < 1e-6


def test_a_step_samples_the_count_it_is_given():
    scene = WallScene()
    core = flying_core(scene, goal=(40.0, 0.0, 1.5))  # far: no stops at the goal join the candidates
    default = step(core, scene, 2 * S, 1)
    assert default.record["n_candidates"] == 100 and default.record["counters"]["candidates"] == 100
    core.on_vio(scene.vio("a0", pose(0.0, 0.0, 1.5), 2 * S + S // 10, 2), 2 * S + S // 10)
    fewer = core.propose_plan(2 * S + S // 10, n_candidates=30)
    assert fewer.record["n_candidates"] == 30 and fewer.record["counters"]["candidates"] == 30
    assert core.config.planner.sampling.n_traj == 100  # the configuration itself is unchanged


def test_starts_from_the_measured_state_when_tracking_error_is_large():
    scene = WallScene()
    core = flying_core(scene)
    step(core, scene, 2 * S, 1)
    p, *_ = core.active.reference(2 * S + S // 10)
    off = pose(p[0], p[1] + 0.5, p[2])
    prop = step(core, scene, 2 * S + S // 10, 2, T_W_B=off)
    assert prop.record["start"] == "measured"
    assert prop.record["tracking_error_m"] == pytest.approx(0.5, abs=0.05)
    if prop.decision is Decision.NEW:
        np.testing.assert_allclose(core.active.trajectory.p0[0], off[:3, 3], atol=0.06)


def test_hysteresis_keeps_the_current_trajectory_unless_clearly_beaten():
    """The rule, checked on a real step: NEW iff best > current remaining part + margin."""
    scene = WallScene(seed=3)
    core = flying_core(scene, goal=(4.5, 2.0, 1.5), seed=7)
    steps = [step(core, scene, 2 * S + k * S // 10, k + 1) for k in range(8)]
    assert steps[0].decision is Decision.NEW
    kept = [p for p in steps[1:] if p.decision is Decision.KEEP]
    assert kept and all(p.record["current_total"] is not None for p in kept)  # defended, not forced
    # Find a step where a candidate beat a still-valid current trajectory, then replay that
    # step from the same state with margins just below and just above the difference.
    for k in range(8, 40):
        t = 2 * S + k * S // 10
        p, v, _, yaw = core.active.reference(t)
        core.on_vio(scene.vio("a0", pose(*p, yaw), t, k + 1, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, k + 1), t)
        probe = copy.deepcopy(core).propose_plan(t)
        current = probe.record.get("current_total")
        gap = None if current is None else probe.record["total"] - current
        if gap is not None and gap > 1e-6:
            break
        core.commit(core.propose_plan(t))
    else:
        pytest.fail("no step where a candidate beat the current trajectory")
    for margin, expected in ((gap - 1e-7, Decision.NEW), (gap + 1e-7, Decision.KEEP)):
        c = copy.deepcopy(core)
        c.config = replace(c.config, behaviour=replace(c.config.behaviour, switch_margin=margin))
        assert c.propose_plan(t).decision is expected


def test_brakes_to_rest_when_nothing_is_free():
    scene = WallScene()
    core = flying_core(scene)
    core.on_depth(scene.free_depth("a0", S, 1, depth_m=0.3), S)  # a wall right in front
    core.active = None
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5), 2 * S, 1, v_W=np.array([1.0, 0, 0])), 2 * S)
    core.on_depth(scene.free_depth("a0", 2 * S, 2, depth_m=0.3), 2 * S)
    prop = core.propose_plan(2 * S)
    assert prop.decision is Decision.BRAKE
    core.commit(prop)
    traj = core.active.trajectory
    _, v, a = traj.sample_clamped(np.array([traj.duration_s[0]]))
    np.testing.assert_allclose(v[0, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(a[0, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(traj.v0[0], [1.0, 0, 0])
    assert core.status(2 * S).health & 128  # NO_FEASIBLE_PLAN


def test_a_late_brake_is_adopted_from_the_reference_at_commit_time():
    """A step that overran its budget and found nothing safe: flying on along the trajectory it
    just found unsafe is what took a vehicle into the room's block under CPU load (e2e, session
    8). The brake is adopted all the same, starting from the setpoints' state when it lands."""
    scene = WallScene()
    core = flying_core(scene)
    for k in range(10):
        step(core, scene, 2 * S + k * S // 10, 1 + k)
    flying = core.active
    t = 3 * S
    p, v, _, yaw = flying.reference(t)
    assert flying.kind is PlanKind.PLANNED and np.linalg.norm(v) > 0.3  # moving: the start state matters
    core.on_vio(scene.vio("a0", pose(*p, yaw), t, 11, v_W=v), t)
    core.on_depth(scene.free_depth("a0", t, 11, depth_m=0.3), t)  # a wall right in front
    prop = core.propose_plan(t)
    assert prop.decision is Decision.BRAKE
    late = t + 130_000_000  # the step took 130 ms
    core.commit_late(prop, late)
    assert core.active.kind is PlanKind.BRAKE and core.active is not prop.plan
    p_late, v_late, a_late, _ = flying.reference(late)
    brake = core.active.trajectory
    np.testing.assert_allclose(brake.p0[0], p_late, atol=1e-9)
    np.testing.assert_allclose(brake.v0[0], v_late, atol=1e-9)
    np.testing.assert_allclose(brake.a0[0], a_late, atol=1e-9)
    assert core.active.reference(late)[0] == pytest.approx(p_late)  # no jump in the setpoints
    assert prop.record["late_commit"] and core.counters["plan_late_commit"] == 1
    assert core.status(late).health & 256  # PLAN_OVERRUN


def test_late_stationary_proposals_a_turn_at_rest_and_the_hold_at_the_goal_are_adopted():
    """Under sustained overload every step overruns. A turn in place was discarded like a late
    new plan, so an agent blocked ahead proposed turn after turn and never turned (an 8-agent
    soak: 2,084 turns in 590 s, all discarded). Neither a turn at rest nor the hold at the goal
    has a start state that ages, and both are adopted late."""
    scene = WallScene()
    core = flying_core(scene)  # at rest, holding
    t = 2 * S
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5), t, 1), t)
    core.on_depth(scene.free_depth("a0", t, 1, depth_m=0.3), t)  # a wall right in front
    prop = core.propose_plan(t)
    assert prop.decision is Decision.TURN
    core.commit_late(prop, t + 130_000_000)
    assert core.active is prop.plan and prop.record["late_commit"]
    assert abs(core.active.reference(t + 200_000_000)[3]) == pytest.approx(core.config.behaviour.recovery_turn_rad)
    at_goal = flying_core(scene, goal=(0.1, 0.0, 1.5))
    at_goal.on_vio(scene.vio("a0", pose(0.05, 0, 1.5), 2 * S, 1), 2 * S)
    at_goal.on_depth(scene.free_depth("a0", 2 * S, 1), 2 * S)
    hold = at_goal.propose_plan(2 * S)
    assert hold.decision is Decision.HOLD
    at_goal.commit_late(hold, 2 * S + 130_000_000)
    assert at_goal.active is hold.plan
    np.testing.assert_allclose(at_goal.active.trajectory.p0[0], [0.1, 0, 1.5])


def test_a_late_new_plan_is_discarded_while_the_current_one_is_valid_and_adopted_when_not():
    scene = WallScene(seed=3)
    config = AgentConfig()
    core = flying_core(scene, goal=(4.5, 2.0, 1.5), seed=7, config=config)
    for k in range(40):  # a step where a new plan beats a still-valid current one
        t = 2 * S + k * S // 10
        if core.active is not None:
            p, v, _, yaw = core.active.reference(t)
            core.on_vio(scene.vio("a0", pose(*p, yaw), t, k + 1, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, k + 1), t)
        prop = copy.deepcopy(core).propose_plan(t)
        if prop.decision is Decision.NEW and prop.record["current_total"] is not None:
            break
        core.commit(core.propose_plan(t))
    else:
        pytest.fail("no step where a new plan beat a valid current one")
    valid = copy.deepcopy(core)
    prop = valid.propose_plan(t)
    assert prop.decision is Decision.NEW and prop.record["current_total"] is not None
    before = valid.active
    valid.commit_late(prop, t + 130_000_000)
    assert valid.active is before and "late_commit" not in prop.record  # the previous one continues
    assert valid.counters["plan_overrun"] == 1
    # The same step with the current trajectory's remaining part no longer valid (here: a tail
    # shorter than min_remaining_s is not defended): the late plan replaces it.
    short = copy.deepcopy(core)
    short.config = replace(config, behaviour=replace(config.behaviour, min_remaining_s=1e3))
    prop = short.propose_plan(t)
    assert prop.decision is Decision.NEW and prop.record["current_total"] is None
    short.commit_late(prop, t + 130_000_000)
    assert short.active is prop.plan and prop.record["late_commit"]


def test_a_late_new_plan_after_a_finished_brake_is_adopted():
    """Under sustained overload every step overruns. A late new plan was discarded whenever the
    current trajectory was a brake, so an agent stayed where its last brake ended (an 8-agent
    soak: 0.9 m from its waypoint for 60 s, 94 new plans discarded). A brake that had ended
    before the step began holds still, the new plan starts from that rest exactly, and it is
    adopted; the setpoint does not jump. While the brake is still under way it is discarded."""
    scene = WallScene()
    for phase, adopted in (("over", True), ("under way", False)):
        core = flying_core(scene)
        t0 = 2 * S
        # A brake from 1 m/s along x (say a neighbour crossed ahead); the way is free.
        core.active = core._brake_plan(t0, np.array([0.0, 0, 1.5]), np.array([1.0, 0, 0]), np.zeros(3), 0.0)
        brake = core.active
        assert brake.kind is PlanKind.BRAKE and brake.end_ns > t0
        t = brake.end_ns + S // 2 if phase == "over" else t0 + (brake.end_ns - t0) // 3
        p, v, _, yaw = brake.reference(t)
        core.on_vio(scene.vio("a0", pose(*p, yaw), t, 2, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, 2), t)
        prop = core.propose_plan(t)
        assert prop.decision is Decision.NEW, phase
        late = t + 130_000_000  # the step took 130 ms
        core.commit_late(prop, late)
        assert (core.active is prop.plan) is adopted, phase
        assert prop.record.get("late_commit", False) is adopted, phase
        if adopted:
            np.testing.assert_allclose(core.active.reference(late)[0], brake.reference(late)[0], atol=0.01)


def test_a_neighbour_blocking_every_candidate_at_the_end_of_the_plan_makes_it_turn_not_hold():
    """Every candidate heads into a neighbour hovering ahead: once the plan is over (its tail is
    no longer defended), brake, then turn to look elsewhere rather than hold for ever."""
    scene = WallScene()
    core = flying_core(scene, goal=(30.0, 0.0, 1.5))
    assert step(core, scene, 2 * S, 1).decision is Decision.NEW
    end_ns = core.active.end_ns
    p_end, _, _, yaw = core.active.reference(end_ns)
    ahead = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.zeros(3)
    t = end_ns + S // 10
    blocker = TrajectoryPlan(agent="a1", seq=0, t_start_ns=t - S, duration_s=30.0, p0=p_end + 0.75 * ahead, v0=z,
                             a0=z, alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=float(yaw) + np.pi)
    assert core.on_trajectory(blocker, t)
    decisions = []
    for k in range(40):
        tk = t + k * S // 10
        prop = step(core, scene, tk, 2 + k)
        decisions.append(prop.decision)
        if prop.decision is Decision.TURN:
            break
    assert decisions[0] is Decision.BRAKE, decisions  # the plan is over: not kept
    assert Decision.TURN in decisions, decisions


def _at_rest_before_a_wall(offset_m, z_m=1.5, v_W=None):
    """An agent at rest on a hold at (0, 0, 1.5) with a wall 0.3 m ahead (nothing feasible), whose
    estimate now says it is at (0, ``offset_m``, ``z_m``), moving at ``v_W``; the proposal of
    the next step."""
    from agent.active_plan import hold_plan

    scene = WallScene()
    core = flying_core(scene)
    t = 2 * S
    core.active = hold_plan(np.array([0.0, 0.0, 1.5]), 0.0, t - S, 7, 1.0)  # ended: at rest, nothing to defend
    at = pose(0.0, offset_m, z_m)
    core.on_vio(scene.vio("a0", at, t, 1, v_W=v_W), t)
    core.on_depth(scene.free_depth("a0", t, 1, depth_m=0.3), t)
    return core, core.propose_plan(t), at[:3, 3]


@pytest.mark.parametrize("offset_m, anchored_at", [(0.1, "reference"), (0.8, "measured")])
def test_a_recovery_turn_holds_where_the_vehicle_is_when_it_is_far_from_its_reference(offset_m, anchored_at):
    """A hold at a reference the vehicle is far from is an unchecked flight back to it (Table III,
    hallway, seed 74: after a VIO failure a vehicle flew 0.95 m back to its hold point, straight
    at its neighbour). Within the tracking threshold the turn keeps the reference (continuous
    setpoints); beyond it, it holds at the measured position, as a replan would start there."""
    core, prop, measured = _at_rest_before_a_wall(offset_m)
    assert prop.decision is Decision.TURN
    assert core.config.behaviour.tracking_error_threshold_m == pytest.approx(0.3)  # between the two offsets
    expected = np.array([0.0, 0.0, 1.5]) if anchored_at == "reference" else measured
    np.testing.assert_allclose(prop.plan.trajectory.p0[0], expected, atol=1e-9)


@pytest.mark.parametrize("z_m, vz_mps, anchored_at", [
    (0.1, 0.0, "reference"),  # within the vehicle radius of the floor
    (0.38, 0.0, "reference"),  # clear of it, but not by the depth check's clearance
    (0.46, -1.0, "reference"),  # clear now, but sinking: the brake comes to rest too low
    (0.8, 0.0, "measured"),  # far from the reference and clear: hold there
])
def test_a_recovery_never_rests_where_planning_could_not_go_on(z_m, vz_mps, anchored_at):
    """Sunk (a fail-safe's descent before the link loss was noticed, the fault e2e test): a
    brake from the measured state that comes to rest within the vehicle radius plus the depth
    margin of the floor starts from the reference instead, so the vehicle climbs back. (Down
    there every candidate fails the depth check on the floor: the agent turned in place.)"""
    from agent.brake import brake_trajectory

    v_W = np.array([0.0, 0.0, vz_mps])
    core, prop, measured = _at_rest_before_a_wall(0.0, z_m=z_m, v_W=v_W)
    s = core.config.planner.safety
    clearance = s.vehicle_radius_m + s.depth_margin_m
    rest_z = brake_trajectory(measured, v_W, np.zeros(3), core.config.planner.limits).final_state()[0][0, 2]
    assert (rest_z > clearance) == (anchored_at == "measured"), rest_z  # the cases are on the intended sides
    assert z_m > clearance or vz_mps == 0.0
    assert prop.decision in (Decision.TURN, Decision.BRAKE)
    expected = np.array([0.0, 0.0, 1.5]) if anchored_at == "reference" else measured
    np.testing.assert_allclose(prop.plan.trajectory.p0[0], expected, atol=1e-9)


def _fly_to_goal_behind(config, steps=60):
    scene = WallScene()
    core = flying_core(scene, goal=(-1.2, 0.4, 1.5), config=config)  # behind: the camera faces +x
    decisions = []
    for k in range(steps):
        prop = step(core, scene, 2 * S + k * S // 10, 1 + k)
        decisions.append(prop.decision)
        if core.mode is AgentMode.HOVER:
            break
    return core, decisions


def test_an_agent_beside_or_past_its_goal_turns_to_face_it_and_arrives():
    """The goal out of view: no stop at it passes the depth check and every frustum candidate
    recedes. The agent brakes, turns to face the goal, and then stops at it."""
    core, decisions = _fly_to_goal_behind(AgentConfig())
    assert core.mode is AgentMode.HOVER, decisions
    assert Decision.TURN in decisions and core.counters["approach_turns"] >= 1
    turn = decisions.index(Decision.TURN)
    assert Decision.NEW in decisions[turn:]  # the stop at the goal, planned once in view
    # Without the rule it does not arrive in the same time (it wanders off with the view).
    off = AgentConfig(behaviour=BehaviourConfig(goal_approach_radius_m=0.0, max_retreat_s=0.0))
    core_off, decisions_off = _fly_to_goal_behind(off)
    assert core_off.mode is not AgentMode.HOVER, decisions_off


def test_a_goal_below_the_view_is_reached_through_the_view_seen_on_the_way_in():
    """Above a goal 45 degrees below the horizontal (out of the camera's view from every yaw), a
    stop at it passes the depth check only on an earlier view that saw it (agent.view_memory);
    without the memory such agents hovered there until Table III's time limit."""
    from agent.planner_config import MemoryScope
    from agent.view_memory import ViewMemoryConfig

    def first_plan(config, health=VioHealth.OK):
        scene = WallScene()
        core = flying_core(scene, goal=(0.45, 0.0, 1.05), config=config, at=(-1.5, 0.0, 1.5))
        core.on_vio(replace(scene.vio("a0", pose(0.0, 0.0, 1.5), 2 * S, 1), health=health), 2 * S)
        core.on_depth(scene.free_depth("a0", 2 * S, 1), 2 * S)
        return core.propose_plan(2 * S)

    def ends_at_goal(prop):
        if prop.plan is None:
            return False
        traj = prop.plan.trajectory
        return bool(np.allclose(traj.position(traj.duration_s).reshape(3), [0.45, 0.0, 1.05], atol=1e-9))

    prop = first_plan(AgentConfig())
    assert prop.decision is Decision.NEW and ends_at_goal(prop), prop.record
    off = first_plan(AgentConfig(views=ViewMemoryConfig(horizon_s=0.0)))
    assert not ends_at_goal(off), off.record
    safety = replace(AgentConfig().planner.safety, memory_scope=MemoryScope.NONE)
    paper = first_plan(AgentConfig(planner=replace(AgentConfig().planner, safety=safety)))
    assert not ends_at_goal(paper), paper.record
    # A failed VIO drifts too fast to place earlier views: the memory is cleared, not consulted.
    failed = first_plan(AgentConfig(), health=VioHealth.FAILED)
    assert not ends_at_goal(failed), failed.record


def test_the_vertical_field_of_view_test_matches_the_image_edges():
    """Closed form: the default camera (fy 320 px, cy 240 px of 480, no pitch) sees 36.87 degrees
    up and down; the test keeps VERTICAL_VIEW_MARGIN_RAD inside that, and a pitched camera shifts it."""
    from agent.core_recovery import VERTICAL_VIEW_MARGIN_RAD

    core = AgentCore("a0", (1.0, 0.0, 1.0), AgentConfig(), rng=np.random.default_rng(0))
    half = np.arctan2(240.0, 320.0)
    for el, expected in ((0.0, True), (half - VERTICAL_VIEW_MARGIN_RAD - 1e-6, True),
                         (half - VERTICAL_VIEW_MARGIN_RAD + 1e-6, False), (np.pi / 2 - 1e-3, False)):
        for sign in (1.0, -1.0):
            offset = np.array([np.cos(el), 0.0, sign * np.sin(el)]) * 0.7
            assert core._goal_in_vertical_view(offset) is expected, (el, sign)
    cam = replace(AgentConfig().planner.camera, pitch_down_rad=0.3)
    pitched = AgentCore("a0", (1.0, 0.0, 1.0), AgentConfig(planner=replace(AgentConfig().planner, camera=cam)),
                        rng=np.random.default_rng(0))
    below = np.array([np.cos(half + 0.1), 0.0, -np.sin(half + 0.1)])
    assert not core._goal_in_vertical_view(below) and pitched._goal_in_vertical_view(below)
    above = np.array([np.cos(half - 0.2), 0.0, np.sin(half - 0.2)])
    assert core._goal_in_vertical_view(above) and not pitched._goal_in_vertical_view(above)


def test_near_a_steep_goal_only_plans_that_see_it_less_steeply_replace_the_turn_to_it():
    """Facing away from a goal 0.6 m below and 0.3 m ahead (63 degrees down, out of view): a
    receding plan that ends 1.1 m out at the same height (29 degrees) is flown; one that ends
    higher (68 degrees) is not, and the agent turns to the goal as it would for a goal in view."""
    core = AgentCore("a0", (0.3, 0.0, 0.9), AgentConfig(), rng=np.random.default_rng(0))
    p, T_W_B = np.array([0.0, 0.0, 1.5]), pose(0.0, 0.0, 1.5, np.pi)

    def plan_to(end):
        z = np.zeros(3)
        return MinJerkTrajectory.from_boundary(p, z, z, np.array(end), 1.5, vf=z, af=z)

    assert not core._should_face_goal(p, T_W_B, S, plan_to([-0.8, 0.0, 1.5]))
    assert core._should_face_goal(p, T_W_B, S, plan_to([-0.3, 0.0, 2.4]))
    assert not core._should_face_goal(p, T_W_B, S)  # no plan to judge: steep is enough
    level = AgentCore("a0", (1.5, 0.0, 1.2), AgentConfig(), rng=np.random.default_rng(0))
    assert level._should_face_goal(p, T_W_B, S, plan_to([-0.8, 0.0, 1.5]))  # in view: turn to it


def test_an_agent_above_a_goal_out_of_view_backs_off_until_it_sees_the_goal(monkeypatch):
    """0.63 m above and 0.42 m beside its goal (56 degrees below the horizontal: out of view at
    every yaw), with no earlier view of it (Table III, hallway, agnostic, seed 74: a VIO failure
    had cleared them): facing the goal cannot help, so the receding plans that back off are
    flown until the goal is in view; then the agent turns to it and stops there. With the turn
    to the goal forced as before, it turned in place until the time limit."""
    from agent.view_memory import ViewMemoryConfig

    cfg = AgentConfig(views=ViewMemoryConfig(horizon_s=0.0))
    # A corridor 3 m wide, its end 2 m ahead; the goal 0.42 m towards the near side wall (0.88 m
    # beyond it) and 0.63 m down: facing it, the wall is 1.3 m away and nothing fits.
    lo, hi = np.array([-12.0, -1.7, 0.0]), np.array([2.0, 1.3, 3.0])

    def fly(steps=200):
        scene = WallScene()
        core = flying_core(scene, goal=(0.0, 0.42, 0.87), config=cfg)
        decisions = []
        for k in range(steps):
            t = 2 * S + k * S // 10
            p, v, _, yaw = core.active.reference(t)
            core.on_vio(scene.vio("a0", pose(*p, yaw), t, 1 + k, v_W=v), t)
            core.on_depth(box_depth("a0", pose(*p, yaw), t, 1 + k, lo, hi), t)
            prop = core.propose_plan(t)
            core.commit(prop)
            decisions.append(prop.decision)
            if core.mode is AgentMode.HOVER:
                break
        return core, decisions

    core, decisions = fly()
    assert core.mode is AgentMode.HOVER, decisions
    monkeypatch.setattr(AgentCore, "_goal_in_vertical_view", lambda self, offset: True)
    core_old, decisions_old = fly()
    assert core_old.mode is not AgentMode.HOVER, decisions_old


def test_a_retreat_from_a_far_goal_is_bounded_then_the_agent_faces_the_goal():
    """A goal far behind (beyond the approach radius, as after a recovery turn away from a blocked
    corner): every frustum candidate recedes. The agent flies the least receding ones for at most
    ``max_retreat_s``, then brakes, turns to the goal and makes progress (here free space all
    round; in a corridor the retreat would otherwise run back along it: hallway seeds)."""
    def fly(config, steps=90):
        scene = WallScene()
        core = flying_core(scene, goal=(-8.0, 0.4, 1.5), config=config)
        log = []
        for k in range(steps):
            t = 2 * S + k * S // 10
            prop = step(core, scene, t, 1 + k)
            log.append((t, prop.decision, prop.record.get("r_goal")))
        return core, log

    core, log = fly(AgentConfig(behaviour=BehaviourConfig(max_retreat_s=2.0)))
    receding = [t for t, _, r in log if r is not None and r <= 0.0]
    turns = [t for t, d, _ in log if d is Decision.TURN]
    assert receding and turns, log
    assert turns[0] - receding[0] >= 2.0 * S  # the retreat was flown for its allowed time first
    assert any(d is Decision.NEW and r is not None and r > 0.0 for t, d, r in log if t > turns[0]), log
    assert core.counters["approach_turns"] >= 1
    p_end = core.estimate(log[-1][0])[0]
    assert np.linalg.norm(p_end - core.goal_W) < np.linalg.norm(np.array([0.0, 0.0, 1.5]) - core.goal_W) - 2.0
    _, log_off = fly(AgentConfig(behaviour=BehaviourConfig(max_retreat_s=0.0)))
    assert not any(d is Decision.TURN for _, d, _ in log_off)  # it wanders with its view instead


def test_goal_reached_then_hover_then_land():
    scene = WallScene()
    cfg = AgentConfig(behaviour=BehaviourConfig(hover_before_land_s=1.0))
    core = flying_core(scene, goal=(0.1, 0.0, 1.5), config=cfg)
    prop = step(core, scene, 2 * S, 1, T_W_B=pose(0.05, 0, 1.5))
    assert prop.decision is Decision.HOLD and core.mode is AgentMode.HOVER
    np.testing.assert_allclose(core.active.trajectory.p0[0], [0.1, 0, 1.5])
    step(core, scene, 3 * S + S // 10, 2, T_W_B=pose(0.1, 0, 1.5))
    assert core.wants_to_land


def test_setpoints_go_to_the_vehicle_frame():
    scene = WallScene()
    core = flying_core(scene)
    step(core, scene, 2 * S, 1)
    p, v, _, yaw = core.active.reference(2 * S + S // 20)
    # VIO frame: the vehicle's frame is V; T_W_V is the persistent correction
    T_W_V = pose(1.0, 2.0, 0.0, 0.3)
    core.correction._state = replace(core.correction._state, T_W_V=T_W_V)
    sp = core.setpoint(2 * S + S // 20)
    T_V_W = invert_transform(T_W_V)
    np.testing.assert_allclose(sp.p_W, transform_points(T_V_W, p[None])[0], atol=1e-12)
    np.testing.assert_allclose(sp.v_W, T_V_W[:3, :3] @ v, atol=1e-12)
    assert sp.yaw_rad == pytest.approx(yaw - 0.3)
    fixed = AgentCore("a0", (1, 0, 1), replace(AgentConfig(), vehicle_frame=VehicleFrame.FIXED),
                      rng=np.random.default_rng(0), T_W_L=pose(5.0, 0, 0))
    fixed.active = core.active
    np.testing.assert_allclose(fixed.setpoint(2 * S + S // 20).p_W, p - [5.0, 0, 0], atol=1e-12)


def test_alignment_with_a_drifted_neighbour_moves_the_correction():
    scene = WallScene(n=800)
    core = flying_core(scene, at=(0.0, -0.3, 1.5))
    # the neighbour, 0.6 m to the side, believes itself 0.4 m off along x
    drift = pose(0.4, 0.0, 0.0)
    nb_vio = scene.vio("a1", pose(0.0, 0.3, 1.5), S, 0, drift=drift)
    nb_map = FeatureMap(agent="a1", seq=0, stamp_ns=S, T_W_B=nb_vio.T_V_B, pose_cov=nb_vio.pose_cov,
                        descriptors=nb_vio.descriptors, points_B=nb_vio.points_B, point_cov_B=nb_vio.point_cov_B)
    assert core.on_feature_map(nb_map, S)
    out = core.communicate(S)
    assert out.record["status"] == "aligned"
    assert out.feature_map is not None and out.feature_map.agent == "a0"
    # equal priors: each agent takes half of the relative offset (agent a0 moves +0.2 m along x)
    np.testing.assert_allclose(core.correction.T_W_V[:3, 3], [0.2, 0.0, 0.0], atol=0.02)
    assert out.record["n_fused"] > 50


def _drifted_neighbour_map(scene):
    """A neighbour 0.6 m to the side of (0, -0.3, 1.5) that believes itself 0.4 m off along x."""
    nb_vio = scene.vio("a1", pose(0.0, 0.3, 1.5), S, 0, drift=pose(0.4, 0.0, 0.0))
    return FeatureMap(agent="a1", seq=0, stamp_ns=S, T_W_B=nb_vio.T_V_B, pose_cov=nb_vio.pose_cov,
                      descriptors=nb_vio.descriptors, points_B=nb_vio.points_B, point_cov_B=nb_vio.point_cov_B)


@pytest.mark.parametrize("kind", ["planned", "hold"])
def test_a_correction_carries_the_flown_plan_so_the_vehicles_setpoints_do_not_move(kind):
    scene = WallScene(n=800)
    core = flying_core(scene, at=(0.0, -0.3, 1.5))
    if kind == "planned":
        step(core, scene, S, 1, T_W_B=pose(0.0, -0.3, 1.5))
    assert core.active.kind is (PlanKind.PLANNED if kind == "planned" else PlanKind.HOLD)
    before, seq = core.active, core.active.seq
    times = S + np.array([0, 1, 3, 7, 20]) * (S // 10)
    setpoints = [core.setpoint(t) for t in times]
    assert core.on_feature_map(_drifted_neighbour_map(scene), S)
    out = core.communicate(S)
    assert out.record["applied"] and abs(core.correction.T_W_V[0, 3] - 0.2) < 0.02
    # the plan moved in W by the correction, as a new plan, and the vehicle is sent where it was
    assert core.active is not before and core.active.seq > seq and core.active.kind is before.kind
    assert out.record["plan_moved_m"] == pytest.approx(0.2, abs=0.02) and core.counters["plan_carried"] == 1
    assert np.array_equal(before.trajectory.p0, np.array([[0.0, -0.3, 1.5]]))  # planned from V = W
    for t in times:  # the correction maps the old W (here V) into the new: so does the carried plan
        np.testing.assert_allclose(core.active.reference(t)[0],
                                   transform_points(core.correction.T_W_V, before.reference(t)[0][None])[0], atol=1e-9)
    for t, sp in zip(times, setpoints, strict=True):
        now = core.setpoint(t)
        np.testing.assert_allclose(now.p_W, sp.p_W, atol=1e-9)
        np.testing.assert_allclose(now.v_W, sp.v_W, atol=1e-9)
        np.testing.assert_allclose(now.a_W, sp.a_W, atol=1e-9)
        # yaws add as headings; the correction's tilt (here ~1e-4 rad) bends a velocity heading at its square
        assert now.yaw_rad == pytest.approx(sp.yaw_rad, abs=1e-6)
    # the next replan starts from the carried reference: the vehicle's motion stays continuous
    prop = core.propose_plan(S + S // 10)
    assert prop.record["start"] == "reference"


def test_with_a_fixed_vehicle_frame_a_correction_leaves_the_plan_alone():
    scene = WallScene(n=800)
    cfg = replace(AgentConfig(), vehicle_frame=VehicleFrame.FIXED)
    core = flying_core(scene, at=(0.0, -0.3, 1.5), config=cfg)
    before = core.active
    assert core.on_feature_map(_drifted_neighbour_map(scene), S)
    out = core.communicate(S)
    assert out.record["applied"] and core.active is before and out.record["plan_moved_m"] == 0.0


def _empty_map(agent, stamp_ns):
    return FeatureMap(agent=agent, seq=stamp_ns // S, stamp_ns=stamp_ns, T_W_B=np.eye(4), pose_cov=np.eye(6) * 1e-6,
                      descriptors=np.zeros((0, 32), np.uint8), points_B=np.zeros((0, 3)),
                      point_cov_B=np.zeros((0, 3, 3)))


def test_a_live_neighbour_whose_plan_ended_long_ago_is_held_where_it_ended():
    """Seen in an 8-agent soak: an overloaded agent keeps flying (and sending) a plan past its
    end; its vehicle holds the end state. Dropping the stale plan made that vehicle invisible."""
    table = NeighbourTable("a0", timeout_s=1.0)
    z = np.zeros(3)
    plan = TrajectoryPlan(agent="b", seq=3, t_start_ns=10 * S, duration_s=2.0, p0=np.array([1.0, 0.0, 1.0]),
                          v0=np.array([1.0, 0.0, 0.0]), a0=z, alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)
    assert table.ingest_plan(plan, 10 * S)
    assert table.stale_holds(13 * S) == []  # ended 1 s ago: within the timeout, the plan itself is used
    for t in (13, 14, 15):
        assert table.ingest_map(_empty_map("b", t * S), t * S)  # still talking
    assert table.live_plans(15 * S) == []  # stale: no prediction, no covisibility
    (hold,) = table.stale_holds(15 * S)
    np.testing.assert_allclose(hold.p0, [3.0, 0.0, 1.0], atol=1e-12)  # where the plan ended (x = 1 + 1 m/s * 2 s)
    assert np.all(hold.v0 == 0) and hold.t_start_ns == 12 * S and hold.agent == "b"
    assert table.ingest_plan(replace(plan, seq=4, t_start_ns=15 * S), 15 * S)  # a fresh plan replaces the hold
    assert table.stale_holds(15 * S) == [] and len(table.live_plans(15 * S)) == 1
    table.prune(30 * S)  # silent: a departed hold instead (not both)
    assert table.stale_holds(30 * S) == [] and len(table.departed_plans(30 * S)) == 1


def test_the_planner_avoids_a_live_neighbour_holding_past_its_plan():
    scene = WallScene()
    core = flying_core(scene, goal=(30.0, 0.0, 1.5))
    assert step(core, scene, 2 * S, 1).decision is Decision.NEW
    p, _, _, yaw = core.active.reference(2 * S)
    z = np.zeros(3)
    ahead = p + 1.2 * np.array([np.cos(yaw), np.sin(yaw), 0.0])  # in the way of every candidate
    old = TrajectoryPlan(agent="a1", seq=0, t_start_ns=S // 2, duration_s=0.2, p0=ahead, v0=z, a0=z, alpha=z,
                         beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)
    core.neighbours.ingest_plan(old, S // 2)
    t = 2 * S + S // 10
    assert core.on_feature_map(_empty_map("a1", t), t)  # live, but its plan ended 1.4 s ago
    (nb,) = core._neighbour_inputs(t)
    assert not nb.sees and np.allclose(nb.trajectory.position_clamped(np.array([0.0]))[0], ahead)
    prop = step(core, scene, t, 2)
    assert prop.record["n_neighbours"] == 0 and prop.record["n_held"] == 1  # avoided where held, not seen with
    assert prop.record["counters"]["agents_clear"] < prop.record["counters"]["static_free"]  # it was checked


def test_a_departed_neighbours_vehicle_is_still_avoided_where_it_was_left():
    table = NeighbourTable("a0", timeout_s=1.0, departed_hold_s=25.0)
    z = np.zeros(3)
    plan = TrajectoryPlan(agent="b", seq=3, t_start_ns=10 * S, duration_s=2.0, p0=np.array([1.0, 0.0, 1.0]),
                          v0=np.array([1.0, 0.0, 0.0]), a0=z, alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)
    assert table.ingest_plan(plan, 10 * S)
    table.left("b", 11 * S)  # its process died 1 s into the plan: the vehicle was at x = 2
    assert table.live_plans(11 * S) == []
    (hold,) = table.departed_plans(11 * S)
    np.testing.assert_allclose(hold.p0, [2.0, 0.0, 1.0], atol=1e-12)
    assert np.all(hold.v0 == 0) and hold.t_start_ns == 11 * S
    table.joined("b")  # back, but no plan yet: the hold stays
    assert len(table.departed_plans(12 * S)) == 1
    assert table.ingest_plan(replace(plan, seq=0, t_start_ns=12 * S), 12 * S)  # its own plan replaces the hold
    assert table.departed_plans(12 * S) == []
    table.prune(20 * S)  # silent for longer than the timeout: the same hold, then forgotten
    assert len(table.departed_plans(20 * S)) == 1
    assert len(table.departed_plans(20 * S + 25 * S)) == 1  # held since 20 s (its last hold), for 25 s
    assert table.departed_plans(20 * S + 25 * S + 1) == []


def test_every_published_plan_carries_the_recent_peak_tracking_error():
    """Measured at each planning step as the distance from the estimate to the reference; the
    peak of the last ``tracking_window_s`` (2 s) goes out with the plan, whatever the decision."""
    scene = WallScene()
    core = flying_core(scene, goal=(30.0, 0.0, 1.5))
    step(core, scene, 2 * S, 1)
    assert core.commit(core.propose_plan(2 * S)).tracking_peak_m == pytest.approx(0.0, abs=1e-9)
    t = 2 * S + S // 10
    p, _, _, yaw = core.active.reference(t)
    prop = step(core, scene, t, 2, T_W_B=pose(p[0], p[1] + 0.2, p[2], yaw))  # flown 0.2 m off the plan
    assert prop.record["tracking_error_m"] == pytest.approx(0.2) and prop.record["start"] == "reference"
    msg = core.commit(prop)
    assert msg.tracking_peak_m == pytest.approx(0.2)
    for k in range(3, 23):  # back on the plan: the peak holds for the window, then it is gone
        t = 2 * S + k * S // 10
        prop = step(core, scene, t, k)
        expected = 0.2 if t < 2 * S + S // 10 + 2 * S else 0.0
        assert core._plan_message().tracking_peak_m == pytest.approx(expected, abs=1e-9), k
        assert prop.record["tracking_peak_m"] == pytest.approx(expected, abs=1e-9)


def test_a_neighbours_shared_tracking_peak_reaches_the_planner():
    scene = WallScene()
    core = flying_core(scene, goal=(30.0, 0.0, 1.5))
    z = np.zeros(3)
    plan = TrajectoryPlan(agent="a1", seq=0, t_start_ns=2 * S, duration_s=3.0, p0=np.array([3.0, 2.0, 1.5]), v0=z,
                          a0=z, alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0, tracking_peak_m=0.14)
    assert core.on_trajectory(plan, 2 * S)
    (nb,) = core._neighbour_inputs(2 * S)
    assert nb.tracking_peak_m == 0.14


def test_a_head_on_neighbour_mid_brake_gets_the_least_short_plan_even_late():
    """Braking at 1 m/s along x while a neighbour flies straight at us: with a wide d_safe
    nothing clears it, and the brake under way stops in its path. The step flies the candidate
    that falls least short instead (PlanStatus.LEAST_SHORTFALL), and adopts it even after an
    overrun, where a new plan during a brake is otherwise discarded (the test above)."""
    scene = WallScene()
    base = AgentConfig()
    config = replace(base, planner=replace(base.planner, safety=replace(base.planner.safety, d_safe_m=2.0)))
    for least_shortfall in (True, False):
        cfg = replace(config, planner=replace(config.planner, safety=replace(
            config.planner.safety, least_shortfall=least_shortfall)))
        core = flying_core(scene, goal=(30.0, 0.0, 1.5), config=cfg)
        t0 = 2 * S
        core.active = core._brake_plan(t0, np.array([0.0, 0, 1.5]), np.array([1.0, 0, 0]), np.zeros(3), 0.0)
        t = t0 + (core.active.end_ns - t0) // 3
        p, v, _, yaw = core.active.reference(t)
        z = np.zeros(3)
        head_on = TrajectoryPlan(agent="a1", seq=0, t_start_ns=t - S // 10, duration_s=3.0,
                                 p0=p + np.array([3.0, 0.0, 0.0]), v0=np.array([-2.0, 0.0, 0.0]), a0=z,
                                 alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=np.pi)
        assert core.on_trajectory(head_on, t)
        core.on_vio(scene.vio("a0", pose(*p, yaw), t, 2, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, 2), t)
        brake = core.active
        prop = core.propose_plan(t)
        if least_shortfall:
            assert prop.record["status"] == "least_shortfall" and prop.decision is Decision.NEW
            assert core.counters["plan_least_shortfall"] == 1
            core.commit_late(prop, t + 130_000_000)
            assert core.active is prop.plan and prop.record["late_commit"]
        else:
            assert prop.record["status"] == "no_feasible_candidate" and prop.decision is Decision.KEEP
            assert core.active is brake


def test_a_brake_towards_a_lower_head_on_neighbour_climbs_out_of_its_way_even_late():
    """Flying along x when a neighbour 0.1 m lower comes straight at us, with nothing clear of
    it (d_safe 2 m, least shortfall off): the brake stops 0.5 m above where the plain brake
    would (agent.evasive_brake), also when rebuilt for a late commit; switched off (the
    default), the plain brake."""
    scene = WallScene()
    base = AgentConfig()
    for late, climb in ((False, 0.5), (True, 0.5), (False, 0.0)):
        cfg = replace(base, planner=replace(base.planner, safety=replace(
            base.planner.safety, d_safe_m=2.0, least_shortfall=False, evasive_climb_m=climb)))
        core = flying_core(scene, goal=(30.0, 0.0, 1.5), config=cfg, at=(-3.0, 0.0, 1.5))
        # Fly on for 2 s, so that earlier depth views from behind show the space above and
        # below where a brake stops (the current view's vertical field misses it).
        for k in range(5):
            step(core, scene, 2 * S + k * S // 2, 1 + k)
        t = 4 * S + S // 2
        p, v, _, yaw = core.active.reference(t)
        assert v[0] > 0.5 and p[0] > -1.5
        z = np.zeros(3)
        head_on = TrajectoryPlan(agent="a1", seq=0, t_start_ns=t - S // 10, duration_s=3.0,
                                 p0=p + np.array([3.0, 0.0, -0.1]), v0=np.array([-2.0, 0.0, 0.0]), a0=z,
                                 alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=np.pi)
        assert core.on_trajectory(head_on, t)
        core.on_vio(scene.vio("a0", pose(*p, yaw), t, 6, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, 6), t)
        prop = core.propose_plan(t)
        assert prop.decision is Decision.BRAKE and prop.record["status"] == "no_feasible_candidate"
        assert prop.record["brake_climb_m"] == pytest.approx(climb) and prop.record["brake_shortfall_m"] < 0.0
        at = t + 130_000_000 if late else t
        if late:
            core.commit_late(prop, at)
            assert prop.record["late_commit"] and prop.record["brake_climb_m"] == pytest.approx(climb)
        else:
            core.commit(prop)
        start = core.active.reference(at)
        plain = brake_trajectory(start[0], start[1], start[2], cfg.planner.limits).final_state()[0][0]
        flown = core.active.trajectory.final_state()[0][0]
        np.testing.assert_allclose(flown, plain + np.array([0.0, 0.0, climb]), atol=1e-9)
        assert core.active.kind is PlanKind.BRAKE and core.counters["evasive_brakes"] == int(climb > 0)


def test_a_new_plan_is_rechecked_against_neighbour_plans_that_arrived_during_the_step():
    """Check-recheck: a neighbour that replans while the step runs made its plan against the
    trajectory flown now. A new plan in conflict with the arrival is dropped and the current
    trajectory continues; one clear of it, or with nothing new arrived, is adopted."""
    scene = WallScene()
    z = np.zeros(3)
    for where in ("on_path", "on_path_braking", "far", "none"):
        core = flying_core(scene, goal=(30.0, 0.0, 1.5))
        assert step(core, scene, 2 * S, 1).decision is Decision.NEW
        before = core.active
        t = 2 * S + S // 2
        p, v, _, yaw = before.reference(t)
        core.on_vio(scene.vio("a0", pose(*p, yaw), t, 2, v_W=v), t)
        core.on_depth(scene.free_depth("a0", t, 2), t)
        prop = core.propose_plan(t)
        if prop.decision is not Decision.NEW or where == "on_path_braking":
            # A brake is no planned trajectory to continue: the step has no current objective.
            core.active = core._brake_plan(t - S, p, np.zeros(3), np.zeros(3), yaw)
            prop = core.propose_plan(t)
        assert prop.decision is Decision.NEW and prop.record["nb_plans"] == {}
        assert (prop.record["current_total"] is None) == (where == "on_path_braking")
        before = core.active
        new_traj = prop.plan.trajectory
        at = new_traj.position_clamped(np.array([0.6 * new_traj.duration_s[0]]))[0, 0]
        spot = {"on_path": at, "on_path_braking": at, "far": at + np.array([0.0, 25.0, 0.0])}.get(where)
        if spot is not None:
            hold = TrajectoryPlan(agent="a1", seq=7, t_start_ns=t, duration_s=5.0, p0=spot, v0=z, a0=z, alpha=z,
                                  beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)
            assert core.on_trajectory(hold, t + S // 20)  # arrived while the step ran
        out = core.recheck(prop)
        core.commit(out)
        ts = np.linspace(0.0, new_traj.duration_s[0], 400)
        if spot is at:  # truly in conflict: the plan passes through where a1 holds
            assert np.min(np.linalg.norm(new_traj.position_clamped(ts)[0] - spot, axis=-1)) < 0.05
            assert out.record["recheck"] == "fail" and out.record["recheck_plans"] == {"a1": 7}
            assert core.counters["plan_recheck_failed"] == 1 and core.active is not prop.plan
            if where == "on_path":  # the current trajectory, still valid, continues
                assert out.decision is Decision.KEEP and core.active is before
            else:  # nothing valid to continue: brake or hold, as when nothing is feasible
                assert out.record["reason"] == "recheck_failed" and core.counters["no_plan_recheck_failed"] == 1
                assert out.decision is not Decision.NEW
        else:
            assert out is prop and core.active is prop.plan and core.counters["plan_recheck_failed"] == 0
            assert out.record.get("recheck") == ("pass" if where == "far" else None)


def test_a_vehicle_taking_off_announces_its_climb_until_it_flies():
    """The autopilot link flies the take-off, not a plan; the agent publishes the climb so that
    neighbours keep clear of it: from the estimate straight up by the link's climb, at rest
    after the remaining climb at the climb speed plus 1 s, renewed with a new seq each step."""
    scene = WallScene()
    core = AgentCore("a0", (4.0, 0.0, 1.5), AgentConfig(), rng=np.random.default_rng(0))
    t0 = S
    core.on_vio(scene.vio("a0", pose(1.0, 2.0, 0.1), t0, 0), t0)
    core.on_depth(scene.free_depth("a0", t0, 0), t0)
    assert core.takeoff_plan(t0) is None  # not taking off
    core.takeoff_started()
    assert core.mode is AgentMode.TAKEOFF and core.takeoff_plan(t0) is None  # no climb given: nothing to say
    core.takeoff_started(t0, climb_m=1.5, climb_speed_mps=1.0)
    first = core.takeoff_plan(t0)
    assert first.agent == "a0" and first.t_start_ns == t0
    np.testing.assert_allclose(first.p0, [1.0, 2.0, 0.1], atol=1e-12)
    assert first.duration_s == pytest.approx(2.5)
    traj = MinJerkTrajectory.from_plan_message(first)
    p_end, v_end, a_end = (x[0] for x in traj.final_state())
    np.testing.assert_allclose(p_end, [1.0, 2.0, 1.6], atol=1e-9)
    np.testing.assert_allclose(np.r_[v_end, a_end], 0.0, atol=1e-9)
    xy = traj.position(np.linspace(0.0, 2.5, 26))[0][:, :2]
    np.testing.assert_allclose(xy, [[1.0, 2.0]] * 26, atol=1e-12)  # straight up
    # Half-way up 1 s later: the rest of the climb, under a new seq.
    t1 = t0 + S
    core.on_vio(scene.vio("a0", pose(1.0, 2.0, 0.85), t1, 1, v_W=np.array([0.0, 0.0, 1.0])), t1)
    later = core.takeoff_plan(t1)
    assert later.seq > first.seq and later.duration_s == pytest.approx(1.75)
    np.testing.assert_allclose(later.v0, [0.0, 0.0, 1.0], atol=1e-12)
    assert core.counters["takeoff_plans"] == 2
    core.airborne(t1)
    assert core.mode is AgentMode.FLYING and core.takeoff_plan(t1) is None


def test_a_neighbour_plans_around_a_vehicle_still_taking_off():
    """A flying agent heading for its goal through the point where a neighbour is taking off:
    with the climb announced, the chosen plan keeps d_safe from it all along."""
    scene = WallScene()
    lifting = AgentCore("a1", (5.0, 0.0, 1.5), AgentConfig(), rng=np.random.default_rng(0))
    t0 = S
    lifting.on_vio(scene.vio("a1", pose(1.5, 0.0, 1.0), t0, 0, v_W=np.array([0.0, 0.0, 1.0])), t0)
    lifting.takeoff_started(t0, climb_m=0.5, climb_speed_mps=1.0)  # hovering at 1.5 m in 0.5 s
    climb = lifting.takeoff_plan(t0)
    core = flying_core(scene, goal=(4.0, 0.0, 1.5), t0=t0)
    core.on_presence("a1", True, t0)
    assert core.on_trajectory(climb, t0)
    t = t0 + S // 10
    prop = step(core, scene, t, 1)
    assert prop.record["n_neighbours"] == 1
    d_safe = AgentConfig().planner.safety.d_safe_m
    ts = np.linspace(0.0, 3.0, 301)
    ours = prop.plan.trajectory.position_clamped(ts + (t - prop.plan.t_start_ns) * 1e-9)[0]
    theirs = MinJerkTrajectory.from_plan_message(climb).position_clamped(ts + (t - t0) * 1e-9)[0]
    assert np.linalg.norm(ours - theirs, axis=1).min() >= d_safe


def test_a_landing_vehicle_announces_its_descent_where_it_is():
    """Landing away from the goal (a stop): the published plan is the descent from the estimate
    straight down to the height the vehicle took off from, at 0.7 m/s plus 1 s, not the hold
    above the goal; without a known take-off height, the hold as before."""
    scene = WallScene()
    for known_ground in (True, False):
        core = AgentCore("a0", (4.0, 0.0, 1.5), AgentConfig(), rng=np.random.default_rng(0))
        t0 = S
        core.on_vio(scene.vio("a0", pose(0.0, 0.0, 0.1), t0, 0), t0)
        core.on_depth(scene.free_depth("a0", t0, 0), t0)
        core.takeoff_started(*((t0, 1.5) if known_ground else ()))
        core.airborne(t0)
        t = 3 * S
        core.on_vio(scene.vio("a0", pose(1.0, -1.0, 1.5), t, 1), t)
        core.on_depth(scene.free_depth("a0", t, 1), t)
        core.mode = AgentMode.LANDING  # as the runtime's stop request sets it
        msg = core.commit(core.propose_plan(t))
        traj = MinJerkTrajectory.from_plan_message(msg)
        p_end = traj.final_state()[0][0]
        if known_ground:
            np.testing.assert_allclose(msg.p0, [1.0, -1.0, 1.5], atol=1e-12)
            np.testing.assert_allclose(p_end, [1.0, -1.0, 0.1], atol=1e-9)
            assert msg.duration_s == pytest.approx(1.4 / 0.7 + 1.0) and core.counters["landing_plans"] == 1
        else:
            np.testing.assert_allclose(p_end, [4.0, 0.0, 1.5], atol=1e-12)  # the hold above the goal
