"""Recovery logic without processes: neighbour age rules, suspension and settling, relaunch,
waypoint missions, the runtime's takeover and relaunch policy, world checkpoints, bounded stats."""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import time
from pathlib import Path

import numpy as np
import pytest
from test_agent_core import S, WallScene, flying_core, pose, step

from agent.active_plan import PlanKind
from agent.core import Decision
from agent.neighbours import NeighbourTable
from agent.offboard_types import ClientCounters, ClientPhase, OffboardClientConfig, ReclaimPolicy, VehicleTelemetry
from agent.runtime import AgentOptions, AgentRuntime
from launch_scripts import cmd_agent, cmd_launch
from protocol.errors import ConfigError
from protocol.messages import AgentMode, FeatureMap, MessageKind, TrajectoryPlan
from sim_world import snapshot as snapshots
from sim_world.server import Ring
from sim_world.world import SimConfig, World

# --- neighbours: age ------------------------------------------------------------------------


def _map(agent, seq, stamp_ns):
    return FeatureMap(agent=agent, seq=seq, stamp_ns=stamp_ns, T_W_B=np.eye(4), pose_cov=np.eye(6),
                      descriptors=np.zeros((0, 32), np.uint8), points_B=np.zeros((0, 3)),
                      point_cov_B=np.zeros((0, 3, 3)))


def _plan(agent, seq, t_start_ns, duration_s=1.0):
    z = np.zeros(3)
    return TrajectoryPlan(agent=agent, seq=seq, t_start_ns=t_start_ns, duration_s=duration_s, p0=z, v0=z, a0=z,
                          alpha=z, beta=z, gamma=z, yaw_policy="hold", yaw_rad=0.0)


def test_stale_and_future_messages_are_dropped_without_keeping_a_neighbour_alive():
    nt = NeighbourTable("a0", timeout_s=1.0, max_clock_skew_s=0.5)
    now = 100 * S
    assert nt.ingest_map(_map("a1", 5, now - S // 2), now)  # half a second old: fine
    assert not nt.ingest_map(_map("a1", 6, now - 2 * S), now)  # older than the timeout: stale
    assert not nt.ingest_map(_map("a2", 0, now - 2 * S), now)  # a replay of one that is gone
    assert not nt.ingest_map(_map("a1", 7, now + S), now)  # one second ahead of our clock
    assert nt.ingest_map(_map("a1", 8, now + S // 4), now)  # within the skew
    assert nt.counters["map_stale"] == 2 and nt.counters["map_future"] == 1
    assert nt.ids() == ["a1"]  # the stale replay created no entry for a2
    # A plan is stale when it ended more than the timeout ago, whatever its start.
    assert nt.ingest_plan(_plan("a1", 0, now - 3 * S, duration_s=2.5), now)
    assert not nt.ingest_plan(_plan("a1", 1, now - 5 * S, duration_s=2.5), now)
    assert nt.counters["plan_stale"] == 1
    # Stale replays do not refresh liveness: a1 times out although its old messages keep coming.
    later = now + 2 * S
    assert not nt.ingest_map(_map("a1", 8, now + S // 4), later)
    assert nt.prune(later) == ["a1"]


def test_a_plan_that_ended_long_ago_is_counted_stale_once_per_step():
    """The recheck and the runtime's plan-age figure look at the live plans again within a step;
    only the step's own look counts the one left out."""
    nt = NeighbourTable("a0", timeout_s=1.0)
    now = 100 * S
    assert nt.ingest_plan(_plan("a1", 0, now - S // 2, duration_s=0.5), now)
    assert nt.ingest_map(_map("a1", 0, now + S), now + S)  # still heard from
    later = now + S + S // 2  # a1 heard 0.5 s ago (alive), its plan ended 1.5 s ago
    assert nt.live_plans(later) == [] and nt.counters["plan_stale"] == 1
    assert nt.live_plans(later, count=False) == [] and nt.counters["plan_stale"] == 1
    assert nt.live_plans(later) == [] and nt.counters["plan_stale"] == 2


def test_map_age_is_judged_on_the_receivers_sensor_clock_when_that_lags():
    """A simulator that cannot keep real time stamps every agent's frames late alike."""
    nt = NeighbourTable("a0", timeout_s=1.0)
    now, lag = 100 * S, 3 * S
    assert nt.ingest_map(_map("a1", 0, now - lag - S // 2), now, sensor_clock_ns=now - lag)
    assert not nt.ingest_map(_map("a1", 1, now - lag - 2 * S), now, sensor_clock_ns=now - lag)
    assert not nt.ingest_map(_map("a1", 2, now - 2 * S), now, sensor_clock_ns=now + S)  # no lag: wall clock
    assert nt.counters["map_stale"] == 2


# --- core: waypoints, suspension, relaunch ---------------------------------------------------


def test_waypoints_are_flown_in_order_without_stopping_and_patrols_wrap():
    scene = WallScene()
    core = flying_core(scene, goal=[(0.1, 0.0, 1.5), (4.0, 0.0, 1.5), (4.0, 1.0, 1.5)])
    prop = step(core, scene, 2 * S, 1)  # at the first waypoint already: on to the second
    assert prop.record.get("waypoint_reached") == 1 and core.mode is AgentMode.FLYING
    np.testing.assert_allclose(core.goal_W, [4.0, 0.0, 1.5])
    assert prop.decision is Decision.NEW  # planning towards it at once
    core.goal_index, core.goal_W = 2, core.goals_W[2].copy()
    at_last = pose(4.0, 1.0, 1.5)
    prop = step(core, scene, 3 * S, 2, T_W_B=at_last)
    assert prop.record.get("goal_reached") and core.mode is AgentMode.HOVER and core.mission_done
    patrol = flying_core(scene, goal=[(4.0, 0.0, 1.5), (0.05, 0.0, 1.5)])
    patrol.cycle_goals = True
    patrol.goal_index, patrol.goal_W = 1, patrol.goals_W[1].copy()
    step(patrol, scene, 2 * S, 1)
    assert patrol.goal_index == 0 and patrol.mode is AgentMode.FLYING and patrol.counters["waypoints_reached"] == 1
    # A patrol whose points all lie here cannot spin: the step ends.
    spin = flying_core(scene, goal=[(0.0, 0.0, 1.5), (0.05, 0.0, 1.5)])
    spin.cycle_goals = True
    step(spin, scene, 2 * S, 1)
    assert spin.mode is AgentMode.FLYING


def test_a_suspended_core_brakes_holds_and_after_resuming_waits_for_the_vehicle():
    scene = WallScene()
    core = flying_core(scene)
    for k in range(5):
        step(core, scene, 2 * S + k * S // 10, k + 1)
    assert core.active.kind is PlanKind.PLANNED
    core.suspend("link_lost")
    t = 2 * S + 5 * S // 10
    prop = step(core, scene, t, 6)
    assert prop.decision is Decision.BRAKE and prop.record["reason"] == "vehicle_link_lost" and prop.result is None
    hold = core.active.reference(t + 10 * S)[0]  # where the brake comes to rest
    for k in range(1, 4):  # no planning, no recovery turn while the vehicle is not ours
        prop = step(core, scene, t + k * S, 6 + k)
        assert prop.decision is Decision.KEEP and prop.result is None
    # The vehicle sank 1 m in a fail-safe; control is back: hold until it is back at the hold.
    core.resume()
    sunk = pose(hold[0], hold[1], hold[2] - 1.0)
    prop = step(core, scene, t + 5 * S, 10, T_W_B=sunk)
    assert prop.record["reason"] == "settling" and prop.decision is Decision.KEEP
    assert prop.record["tracking_error_m"] == pytest.approx(1.0, abs=0.05)
    prop = step(core, scene, t + 6 * S, 11, T_W_B=pose(*hold))
    assert prop.record.get("reason") != "settling" and prop.result is not None  # planning again
    assert core.counters["suspensions"] == 1


def test_settling_gives_up_after_its_timeout():
    scene = WallScene()
    cfg = flying_core(scene).config
    cfg = dataclasses.replace(cfg, behaviour=dataclasses.replace(cfg.behaviour, resume_settle_timeout_s=2.0))
    core = flying_core(scene, config=cfg)
    step(core, scene, 2 * S, 1)
    core.suspend("overridden")
    step(core, scene, 3 * S, 2)
    core.resume()
    far = pose(0.0, 3.0, 0.5)
    assert step(core, scene, 4 * S, 3, T_W_B=far).record["reason"] == "settling"
    assert step(core, scene, 6 * S + 1, 4, T_W_B=far).record.get("reason") != "settling"


def test_relaunch_returns_to_takeoff_keeping_goal_and_correction():
    scene = WallScene()
    core = flying_core(scene, goal=[(4.0, 0.0, 1.5), (4.0, 2.0, 1.5)])
    step(core, scene, 2 * S, 1)
    core.goal_index, core.goal_W = 1, core.goals_W[1].copy()
    T_before = core.correction.T_W_V
    core.landed()
    core.relaunch()
    assert core.mode is AgentMode.TAKEOFF and core.active is None and core.counters["relaunches"] == 1
    core.airborne(5 * S)
    assert core.mode is AgentMode.FLYING and core.active.kind is PlanKind.HOLD
    assert core.goal_index == 1 and np.allclose(core.correction.T_W_V, T_before)


# --- runtime: takeover and relaunch policy ---------------------------------------------------


class FakeClient:
    def __init__(self):
        self.phase = ClientPhase.IDLE
        self.tel = dict(link_ok=True, armed=False, mode="AUTO_LOITER", landed_state=1)
        self.counters = ClientCounters()
        self.events = []
        self.flown = self.landings = 0

    def telemetry(self):
        return VehicleTelemetry(0.0, self.tel["link_ok"], 0.1, self.tel["armed"], self.tel["mode"], 0,
                                self.tel["landed_state"], True, None, None, None, None, None, None, None, None)

    def fly(self):
        self.flown += 1

    def land(self):
        self.landings += 1


class FakeRecord:
    def __init__(self):
        self.lines = []

    def write(self, kind, **fields):
        self.lines.append({"kind": kind, **fields})


def _runtime(reclaim=ReclaimPolicy.AFTER_LINK_LOSS, tmp_path=Path("/nonexistent")):
    opts = AgentOptions(agent="a0", swarm="s", goal_W=(4.0, 0.0, 1.5), mavlink=OffboardClientConfig(reclaim=reclaim),
                        run_dir=tmp_path)
    rt = AgentRuntime(opts)
    rt.record = FakeRecord()
    scene = WallScene()
    core = rt.core
    core.on_vio(scene.vio("a0", pose(0, 0, 1.5), S, 0), S)
    core.on_depth(scene.free_depth("a0", S, 0), S)
    return rt


def test_a_restarted_agent_waits_for_a_vehicle_in_a_fail_safe_then_takes_off():
    rt, client = _runtime(), FakeClient()
    client.tel.update(armed=True, mode="POSCTL", landed_state=4)  # descending in its fail-safe
    assert rt._vehicle_phases(client) is None
    assert client.flown == 0 and rt.core.mode is AgentMode.INIT
    assert [ln["mode"] for ln in rt.record.lines] == ["waiting"]
    client.tel.update(armed=True, mode="AUTO_LAND", landed_state=1)  # down, its auto-disarm timer running
    assert rt._vehicle_phases(client) is None and client.flown == 0
    client.tel.update(armed=False, mode="AUTO_LOITER", landed_state=1)  # landed and disarmed
    rt._vehicle_phases(client)
    assert client.flown == 1 and rt.core.mode is AgentMode.TAKEOFF
    # The policy "always" takes it over in the air at once.
    rt2, client2 = _runtime(ReclaimPolicy.ALWAYS), FakeClient()
    client2.tel.update(armed=True, mode="POSCTL", landed_state=2)
    rt2._vehicle_phases(client2)
    assert client2.flown == 1
    # A vehicle hovering in OFFBOARD is ours to take over (the previous process was streaming).
    rt3, client3 = _runtime(), FakeClient()
    client3.tel.update(armed=True, mode="OFFBOARD", landed_state=2)
    rt3._vehicle_phases(client3)
    assert client3.flown == 1


def test_a_vehicle_left_armed_on_the_ground_is_taken_over_after_a_bounded_wait(monkeypatch):
    """Auto-disarm off (COM_DISARM_LAND < 0): the agent must not wait for ever."""
    from agent import runtime_vehicle as runtime_module

    rt, client = _runtime(), FakeClient()
    client.tel.update(armed=True, mode="AUTO_LAND", landed_state=1)
    rt._vehicle_phases(client)
    assert client.flown == 0 and "on the ground" in rt.record.lines[-1]["reason"]
    monkeypatch.setattr(runtime_module, "_GROUND_ARMED_WAIT_S", 0.0)
    rt._vehicle_phases(client)
    assert client.flown == 1 and rt.core.mode is AgentMode.TAKEOFF


def _flying(rt, client):
    rt._vehicle_phases(client)  # takeoff
    client.phase = ClientPhase.TRACKING
    rt._vehicle_phases(client)  # airborne
    assert rt.core.mode is AgentMode.FLYING


def test_control_is_suspended_while_the_link_is_lost_or_the_vehicle_overridden():
    rt, client = _runtime(), FakeClient()
    _flying(rt, client)
    client.tel["link_ok"] = False
    rt._vehicle_phases(client)
    assert rt.core.suspended == "link_lost"
    client.tel["link_ok"] = True
    client.phase = ClientPhase.SET_OFFBOARD  # reclaiming
    rt._vehicle_phases(client)
    assert rt.core.suspended == "set_offboard"
    client.phase = ClientPhase.TRACKING
    rt._vehicle_phases(client)
    assert rt.core.suspended is None
    states = [(ln.get("state"), ln.get("reason")) for ln in rt.record.lines if ln["kind"] == "control"]
    assert states == [("suspended", "link_lost"), ("suspended", "set_offboard"), ("resumed", None)]


def test_a_landing_after_a_lost_link_is_relaunched_a_pilots_landing_ends_the_run():
    rt, client = _runtime(), FakeClient()
    _flying(rt, client)
    client.counters.link_losses += 1  # the client saw its link drop since the takeoff
    client.phase = ClientPhase.LANDED
    assert rt._vehicle_phases(client) is None
    assert rt.core.mode is AgentMode.TAKEOFF and client.flown == 2 and rt.relaunches == 1
    client.phase = ClientPhase.TRACKING
    rt._vehicle_phases(client)
    client.phase = ClientPhase.LANDED  # no link loss since the relaunch: a pilot or another fail-safe
    assert rt._vehicle_phases(client) == 4
    assert rt.record.lines[-1]["mode"] == "failed"
    # Policy "never": no relaunch even after a link loss; the number of relaunches is bounded.
    rt2, client2 = _runtime(ReclaimPolicy.NEVER), FakeClient()
    _flying(rt2, client2)
    client2.counters.link_losses += 1
    client2.phase = ClientPhase.LANDED
    assert rt2._vehicle_phases(client2) == 4
    rt3, client3 = _runtime(ReclaimPolicy.ALWAYS), FakeClient()
    codes = []
    for _ in range(rt3.o.config.behaviour.max_relaunches + 1):
        _flying(rt3, client3)
        client3.phase = ClientPhase.LANDED
        codes.append(rt3._vehicle_phases(client3))
        client3.phase = ClientPhase.IDLE
    assert codes == [None] * rt3.o.config.behaviour.max_relaunches + [4]


def test_silent_senders_leave_the_inbox():
    rt = _runtime()
    old, fresh = time.time_ns() - 5 * S, time.time_ns()
    rt.inbox._clock = lambda: old
    rt.inbox.put(_map("rogue-1", 0, old))
    rt.inbox.put(_plan("a1", 0, old))
    rt.inbox._clock = lambda: fresh
    rt.inbox.put(_map("a2", 0, fresh))
    rt.core.neighbours.ingest_plan(_plan("a1", 1, fresh), fresh)  # a1 is a neighbour: kept
    rt._forget_silent_senders()
    assert set(rt.inbox.snapshot(MessageKind.FEATURES)) == {"a2"}
    assert set(rt.inbox.snapshot(MessageKind.TRAJECTORY)) == {"a1"}


def test_waypoint_flags():
    assert cmd_agent.parse_waypoints("1,2,3; 4,5,6;") == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
    assert cmd_agent.parse_waypoints(None) == ()
    for bad, field in (("1,2", "--waypoints[0]"), ("1,2,3;x,1,1", "--waypoints[1]"), (";", "--waypoints")):
        with pytest.raises(ConfigError) as err:
            cmd_agent.parse_waypoints(bad)
        assert err.value.field == field
    parser = argparse.ArgumentParser()
    cmd_agent.add_arguments(parser)
    opts = cmd_agent.options(parser.parse_args(["--id", "a0", "--goal", "1,0,1", "--waypoints", "2,0,1", "--patrol"]))
    assert opts.waypoints_W == ((2.0, 0.0, 1.0),) and opts.patrol
    rt = AgentRuntime(opts)
    assert rt.core.goals_W.shape == (2, 3) and rt.core.cycle_goals


def test_the_geofence_flag_fences_the_planner_and_a_bad_box_names_the_flag():
    parser = argparse.ArgumentParser()
    cmd_agent.add_arguments(parser)
    base = ["--id", "a0", "--goal", "1,0,1"]
    plain = cmd_agent.options(parser.parse_args(base)).config.planner.safety.half_spaces
    fenced = cmd_agent.options(parser.parse_args([*base, "--geofence-m=-6,-5,0,6,5,3"])).config
    extra = fenced.planner.safety.half_spaces[len(plain):]
    assert fenced.planner.safety.half_spaces[:len(plain)] == plain and len(extra) == 6
    ceiling = [h for h in extra if h.normal == (0.0, 0.0, -1.0)]
    assert len(ceiling) == 1 and ceiling[0].point_W[2] == 3.0
    for bad in ("1,2,3", "0,0,0,1,1,0", "0,0,x,1,1,1"):
        with pytest.raises(ConfigError) as err:
            cmd_agent.options(parser.parse_args([*base, f"--geofence-m={bad}"]))
        assert err.value.field == "--geofence-m"


def test_launch_fences_every_agent_to_the_world_bounds(tmp_path):
    args = argparse.Namespace(world="room", agents=2, swarm=None, duration_s=10.0, seed=0, px4=False,
                              run_dir=str(tmp_path), config=None, set=[], quiet=True)
    plan = cmd_launch.make_plan(args)
    for argv in plan.agent_argv.values():
        flag = next(a for a in argv if a.startswith("--geofence-m="))
        box = [float(v) for v in flag.split("=", 1)[1].split(",")]
        assert box == [-6.0, -5.0, 0.0, 6.0, 5.0, 3.0]  # sim_world/worlds/room.toml


# --- world checkpoints -----------------------------------------------------------------------


def test_a_resumed_world_continues_exactly_where_the_checkpoint_was(tmp_path):
    cfg = SimConfig(render_depth=False)
    world = World("wall", 2, seed=3, config=cfg)
    world.arm(0)
    for _ in range(30):
        world.step(0.05)
    path = snapshots.snapshot_path(tmp_path)
    size = snapshots.save(path, snapshots.capture(world))
    assert size > 10_000 and not path.with_name(path.name + ".tmp").exists()
    resumed = snapshots.load(path, world_name="wall", agents=("a0", "a1")).world
    assert resumed.t_ns == world.t_ns
    for _ in range(20):  # the same dynamics, drift, feature tracks and random streams
        a, b = world.step(0.05), resumed.step(0.05)
        assert len(a) == len(b)
        for fa, fb in zip(a, b, strict=True):
            np.testing.assert_array_equal(fa.truth.T_W_B, fb.truth.T_W_B)
            np.testing.assert_array_equal(fa.vio[1].T_V_B, fb.vio[1].T_V_B)
            np.testing.assert_array_equal(fa.vio[0].descriptors, fb.vio[0].descriptors)
    with pytest.raises(ConfigError, match="wall"):
        snapshots.load(path, world_name="room", agents=("a0", "a1"))
    path.write_bytes(b"not a pickle")
    with pytest.raises(ConfigError) as err:
        snapshots.load(path, world_name="wall", agents=("a0", "a1"))
    assert err.value.field == "--resume"
    path.write_bytes(pickle.dumps({"world": 1}))
    with pytest.raises(ConfigError):
        snapshots.load(path, world_name="wall", agents=("a0", "a1"))


def test_snapshotter_saves_once_per_period(tmp_path):
    world = World("wall", 1, seed=0, config=SimConfig(render_depth=False))
    snap = snapshots.Snapshotter(tmp_path / "s.pkl", world, period_s=0.5)
    for k in range(11):
        snap(k * 0.1)
    assert snap.saved == 3 and snap.failures == 0  # at 0.0, 0.5 and 1.0 s


def test_ring_keeps_the_newest_values_in_order():
    ring, ref = Ring(4), []
    assert len(ring) == 0 and np.asarray(ring).shape == (0,)
    for v in range(10):
        ring.append(float(v))
        ref.append(float(v))
        np.testing.assert_array_equal(np.asarray(ring), ref[-4:])
        assert ring[-1] == ref[-1] and ring[0] == ref[-4:][0] and len(ring) == min(len(ref), 4)
    with pytest.raises(IndexError):
        ring[4]
