"""The lockstep world: vehicles, cameras, VIO and depth, advanced together by ``World.step(dt)``.

``World(world, n_agents, seed)`` builds the environment (a name such as ``"room"``, a
:class:`~sim_world.worlds.WorldSpec` or a built :class:`~sim_world.worlds.Environment`), puts
``n_agents`` vehicles at the world's starts (or at given ``starts``; resting on the ground, or
hovering with ``SimConfig.start_airborne``) and runs on a simulated clock in integer nanoseconds, so a run
is deterministic under its seed and as fast as the machine allows.

Control: each vehicle follows its current command (:meth:`World.command`, or
:meth:`set_setpoint` and :meth:`arm`), integrated by the PX4-like cascade of
:mod:`sim_world.dynamics`. A vehicle can instead be driven by externally supplied true poses
(:meth:`set_true_state`, for PX4 SITL read over MAVLink): it is then no longer integrated.

Camera frames happen at multiples of ``1 / camera_rate_hz``; :meth:`step` returns a
:class:`Frame` for each frame time it passes (usually zero or one), with every agent's
:class:`~protocol.messages.VioEstimate` and :class:`~protocol.messages.DepthImage` and the
ground truth an evaluator needs (:class:`FrameTruth`). Message stamps are
``epoch_ns + t_ns`` (the real-time server passes the wall clock at start as the epoch).

Collisions: a vehicle closer than ``vehicle_radius_m`` to a non-ground obstacle has collided
(recorded once per vehicle); with ``crash_on_collision`` it stops there (an inelastic impact),
its motors stop and it falls.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from agent.camera import CameraConfig
from agent.geometry import invert_transform, make_transform, row_norm
from protocol.config import require
from protocol.keys import validate_ident
from protocol.messages import DepthImage, GroundTruth, VioEstimate, VioHealth
from sim_world.depth import DepthConfig, DepthRenderer
from sim_world.dynamics import QuadrotorFleet, QuadrotorParams, QuadrotorState, Setpoint
from sim_world.feature_map import LocalFeatureMaps
from sim_world.scene import SceneGround
from sim_world.setpoint_frames import SetpointFrameChange, transform_setpoint  # noqa: F401 (re-exported)
from sim_world.vio import DriftModel, VioConfig, initial_T_W_V, pose_error_twist
from sim_world.visibility import Visibility, visible_landmarks
from sim_world.worlds import Environment, WorldSpec, build_environment, load_world

# Purposes of the per-vehicle random streams: np.random.default_rng([seed, vehicle, purpose]).
_RNG_DRIFT, _RNG_MAP, _RNG_DEPTH, _RNG_WIND = 1, 2, 3, 4
# Collision check: obstacle distances are exact up to radius + this; the certified clearance
# keeps a margin far above their rounding.
_COLLISION_CUTOFF_M = 0.1
_CLEARANCE_MARGIN_M = 1e-6


@dataclass(frozen=True)
class SimConfig:
    """Everything about a simulated run except the world and the number of agents.

    Defaults: the project's stereo camera, 64 x 48 depth images to 10 m, the default VIO and
    vehicle, camera frames at 20 Hz, a 0.2 m vehicle radius, crashing on collision, vehicles
    starting on the ground, depth images rendered (``render_depth = false`` skips them for
    evaluations that need none). ``landmark_seed`` re-draws the landmarks (geometry unchanged),
    ``landmark_count`` forces their number, ``density_scale`` scales every texture density.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    vio: VioConfig = field(default_factory=VioConfig)
    vehicle: QuadrotorParams = field(default_factory=QuadrotorParams)
    camera_rate_hz: float = 20.0
    vehicle_radius_m: float = 0.2
    crash_on_collision: bool = True
    start_airborne: bool = False
    render_depth: bool = True
    landmark_seed: int | None = None
    landmark_count: int | None = None
    density_scale: float = 1.0

    def __post_init__(self) -> None:
        require(0 < self.camera_rate_hz <= 200, "camera_rate_hz", "must be in (0, 200]")
        require(self.vehicle_radius_m > 0, "vehicle_radius_m", "must be positive")
        require(self.landmark_count is None or self.landmark_count >= 0, "landmark_count", "must be non-negative")
        require(self.density_scale >= 0, "density_scale", "must be non-negative")


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """Ground truth of one camera frame, for evaluation (agents never see it).

    ``T_W_B (n, 4, 4)``, ``v_W (n, 3)``: true states. ``T_W_B_est (n, 4, 4)``: each VIO's
    reported estimate mapped to W (``T_W_V T_V_B``). ``error (n, 6)``: the estimate's error
    twist ``[rho, phi]`` with ``T_true = exp(error) T_est`` (computed on first access: the
    evaluations read it for few frames, if any, and an SE(3) log per frame is not free).
    ``health``, ``n_tracked (n,)``,
    ``visible (n, L)`` (which landmarks each camera sees now), ``collided (n,)`` (ever),
    ``min_separation_m`` (closest pair of vehicles now; inf for one vehicle).
    """

    t_ns: int
    T_W_B: np.ndarray
    v_W: np.ndarray
    T_W_B_est: np.ndarray
    health: tuple[VioHealth, ...]
    n_tracked: np.ndarray
    visible: np.ndarray
    collided: np.ndarray
    min_separation_m: float

    @functools.cached_property
    def error(self) -> np.ndarray:
        """``(n, 6)`` error twist of the estimates, ``T_W_B = exp(error) T_W_B_est``."""
        return pose_error_twist(self.T_W_B, self.T_W_B_est)

    def covisible(self, i: int, j: int) -> np.ndarray:
        """Indices of the landmarks that vehicles ``i`` and ``j`` both see now."""
        return np.flatnonzero(self.visible[i] & self.visible[j])

    @property
    def position_error_m(self) -> np.ndarray:
        """``|p_true - p_est|`` per vehicle, ``(n,)``."""
        return row_norm(self.T_W_B[:, :3, 3] - self.T_W_B_est[:, :3, 3], axis=1)


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera frame: every agent's outputs (in agent order) and the ground truth."""

    seq: int
    t_ns: int
    stamp_ns: int
    vio: tuple[VioEstimate, ...]
    depth: tuple[DepthImage, ...]
    truth: FrameTruth


class World:
    """The lockstep simulation core (see the module docstring)."""

    def __init__(self, world: str | WorldSpec | Environment, n_agents: int, seed: int = 0,
                 config: SimConfig | None = None, *, epoch_ns: int = 0, agent_ids=None, starts=None, goals=None):
        self.config = cfg = config or SimConfig()
        require(n_agents >= 1, "agents", "need at least one agent")
        if isinstance(world, Environment):
            self.env = world
        else:
            spec = world if isinstance(world, WorldSpec) else load_world(world)
            self.env = build_environment(spec, landmark_seed=cfg.landmark_seed, landmark_count=cfg.landmark_count,
                                         density_scale=cfg.density_scale)
        self.n = n_agents
        self.seed = int(seed)
        self.agents: tuple[str, ...] = tuple(agent_ids) if agent_ids is not None else tuple(
            f"a{i}" for i in range(n_agents))
        require(len(self.agents) == n_agents, "agent_ids", "one id per agent")
        for k, a in enumerate(self.agents):
            validate_ident(a, f"agent_ids[{k}]")
        require(len(set(self.agents)) == n_agents, "agent_ids", "must be distinct")
        self.epoch_ns = int(epoch_ns)
        self.t_ns = 0
        self._period_ns = round(1e9 / cfg.camera_rate_hz)
        self._next_frame_ns = self._period_ns
        self._last_frame_ns = 0
        self._seq = 0
        # Placements: the world's, unless given ((n, 4) [x, y, z, yaw] and (n, 3), z absolute).
        starts = self.env.starts(n_agents) if starts is None else np.asarray(starts, dtype=float).reshape(n_agents, 4)
        goals = self.env.goals(n_agents) if goals is None else np.asarray(goals, dtype=float).reshape(n_agents, 3)
        self.starts, self.goals = starts, goals
        gear = cfg.vehicle.landing_gear_height_m
        ground = self.env.ground_height(starts[:, :2])
        states = [QuadrotorState.hovering([x, y, z], yaw, cfg.vehicle.gravity_mps2) if cfg.start_airborne
                  else QuadrotorState.at_rest([x, y, g + gear], yaw)
                  for (x, y, z, yaw), g in zip(starts, ground, strict=True)]
        self.fleet = QuadrotorFleet(cfg.vehicle, states, np.random.default_rng([self.seed, 0, _RNG_WIND]),
                                    ground=SceneGround(self.env.scene, self.env.spec.ground_default_z_m))
        self._setpoints: list[Setpoint | None] = [None] * n_agents
        self._vio_setpoints: list[Setpoint | None] = [None] * n_agents  # see command_vio
        self._vio_maps: list[tuple[tuple[bytes, ...], SetpointFrameChange] | None] = [None] * n_agents
        self._armed = np.zeros(n_agents, dtype=bool)
        self._external: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.collided = np.zeros(n_agents, dtype=bool)
        self.crashed = np.zeros(n_agents, dtype=bool)
        self.collision_t_ns = np.full(n_agents, -1, dtype=np.int64)
        # Collision check bookkeeping (_check_collisions): where each vehicle's obstacle distance
        # was last evaluated and how far it may move from there without coming within the radius.
        self._clear_p = np.zeros((n_agents, 3))
        self._clear_m = np.full(n_agents, -np.inf)
        hf = self.env.scene.heightfield
        self._lipschitz_distance = hf is None or hf.ground
        self._T_W_V = initial_T_W_V(self._true_poses()[0], cfg.vio.frame)
        self.drift = DriftModel(cfg.vio, self._T_W_V, [self._rng(i, _RNG_DRIFT) for i in range(n_agents)])
        self.maps = LocalFeatureMaps(cfg.vio, cfg.camera, self.env.landmarks,
                                     [self._rng(i, _RNG_MAP) for i in range(n_agents)])
        self.depth = DepthRenderer(cfg.camera, cfg.depth)
        self._depth_rngs = [self._rng(i, _RNG_DEPTH) for i in range(n_agents)]
        self._T_B_C = cfg.camera.T_B_C
        self._T_B_C.flags.writeable = False  # every DepthImage can hold it as it is (no copy per message)
        self.last_frame: Frame | None = None
        self._pending_faults: list[tuple[int, int, np.ndarray, float]] = []
        self._pairs = np.triu_indices(n_agents, 1)  # vehicle pairs, for the minimum separation

    def _rng(self, i: int, purpose: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, i + 1, purpose])

    # --- clock ----------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.t_ns * 1e-9

    @property
    def stamp_ns(self) -> int:
        return self.epoch_ns + self.t_ns

    @property
    def frame_period_s(self) -> float:
        return self._period_ns * 1e-9

    # --- commands and states ----------------------------------------------------------------

    def command(self, i: int, setpoint: Setpoint | None, armed: bool) -> None:
        """Set vehicle ``i``'s setpoint in the true world (None: hold / idle) and armed flag until changed."""
        self._setpoints[i] = setpoint
        self._vio_setpoints[i] = None
        self._armed[i] = bool(armed)

    def set_setpoint(self, i: int, setpoint: Setpoint | None) -> None:
        self._setpoints[i] = setpoint
        self._vio_setpoints[i] = None

    def command_vio(self, i: int, setpoint_V: Setpoint | None, armed: bool) -> None:
        """Command vehicle ``i`` in its VIO frame V, as an autopilot that fuses the VIO does.

        The vehicle's controller then sees its state through its VIO estimate: it holds the
        point where the *estimate* equals the setpoint, so drift moves the true vehicle. The
        setpoint is mapped to the true world at every control step through the current
        estimate error (``E^-1 T_W_V``, with ``T~_W_B = E T_W_B``), which is the same as closing
        the loop on the estimate while the drift changes slowly (it changes at camera frames).
        """
        self._vio_setpoints[i] = setpoint_V
        self._armed[i] = bool(armed)

    def estimate_error(self, i: int) -> np.ndarray:
        """``E (4, 4)`` of vehicle ``i``: its VIO estimate in W is ``E @ T_W_B`` (drift and injected fault)."""
        return self.drift.D_inj[i] @ self.drift.D[i]

    def vio_state(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(T_V_B, v_V)``: vehicle ``i``'s current VIO estimate without frame jitter, at the
        control rate (what an autopilot fusing the VIO reports as its local position)."""
        T_W_B, v_W = self._true_poses()
        E = self.estimate_error(i)
        T_V_W = invert_transform(self._T_W_V[i])
        return T_V_W @ E @ T_W_B[i], T_V_W[:3, :3] @ E[:3, :3] @ v_W[i]

    def estimated_state(self, i: int) -> QuadrotorState:
        """Vehicle ``i``'s state as its VIO sees it, in V (an autopilot fusing the VIO reports this)."""
        true = self.vehicle_state(i)
        T_V_B, v_V = self.vio_state(i)
        return QuadrotorState(T_V_B[:3, 3], v_V, T_V_B[:3, :3], true.omega_B, true.thrust_mps2)

    def _resolve_vio_setpoints(self) -> None:
        for i, sp in enumerate(self._vio_setpoints):
            if sp is not None:
                self._setpoints[i] = self._vio_to_world(i)(sp)

    def _vio_to_world(self, i: int) -> SetpointFrameChange:
        """The map of vehicle ``i``'s V-frame setpoints to W, ``E^-1 T_W_V``.

        The drift changes at camera frames (and on injections), the control steps are several
        times as many: the map is rebuilt only when its inputs' bytes changed (a check that
        costs less than the products, and cannot miss an in-place update).
        """
        key = (self.drift.D[i].tobytes(), self.drift.D_inj[i].tobytes(), self._T_W_V[i].tobytes())
        cached = self._vio_maps[i]
        if cached is None or cached[0] != key:
            cached = (key, SetpointFrameChange(invert_transform(self.estimate_error(i)) @ self._T_W_V[i]))
            self._vio_maps[i] = cached
        return cached[1]

    def arm(self, i: int, armed: bool = True) -> None:
        self._armed[i] = bool(armed)

    def armed(self, i: int) -> bool:
        return bool(self._armed[i] and not self.crashed[i])

    def vehicle_state(self, i: int) -> QuadrotorState:
        """True state of vehicle ``i`` (its external pose, if it has one)."""
        if i in self._external:
            T, v = self._external[i]
            return QuadrotorState(T[:3, 3], v, T[:3, :3])
        return self.fleet.state(i)

    def on_ground(self, i: int) -> bool:
        return False if i in self._external else bool(self.fleet.on_ground[i])

    def set_true_state(self, i: int, T_W_B: np.ndarray, v_W: np.ndarray) -> None:
        """Drive vehicle ``i`` by an externally supplied true pose (e.g. PX4 SITL over MAVLink).

        From the first call on the vehicle is no longer integrated; the latest pose is used at
        each frame. If no frame has been produced yet, its VIO frame is re-anchored there.
        """
        T = np.asarray(T_W_B, dtype=float).reshape(4, 4)
        self._external[i] = (T.copy(), np.asarray(v_W, dtype=float).reshape(3).copy())
        if self._seq == 0:
            self._T_W_V[i] = initial_T_W_V(T, self.config.vio.frame)
            self.drift.T_W_V[i] = self._T_W_V[i]

    def initial_T_W_V(self, i: int) -> np.ndarray:
        """Pose of agent ``i``'s VIO frame V in W, ``(4, 4)``, which the launcher tells the agent."""
        return self._T_W_V[i].copy()

    def inject_drift(self, i: int, offset_W, yaw_rad: float = 0.0, at_s: float | None = None) -> None:
        """From ``at_s`` (default: now) on, agent ``i``'s estimate carries a fixed fault ``offset_W``
        (m, in W) and a yaw about its position at that time (the alignment experiment).
        ``(0, 0, 0), 0`` removes it. A scheduled fault switches on at the first frame at or after
        ``at_s``."""
        if at_s is not None and round(at_s * 1e9) > self.t_ns:
            self._pending_faults.append((round(at_s * 1e9), i, np.asarray(offset_W, dtype=float), float(yaw_rad)))
            return
        T_W_B, _ = self._true_poses()
        self.drift.inject(i, offset_W, yaw_rad, T_W_B[i])

    def _true_poses(self) -> tuple[np.ndarray, np.ndarray]:
        T = make_transform(self.fleet.R, self.fleet.p)
        v = self.fleet.v.copy()
        for i, (Te, ve) in self._external.items():
            T[i], v[i] = Te, ve
        return T, v

    # --- stepping ---------------------------------------------------------------------------

    def step(self, dt_s: float) -> list[Frame]:
        """Advance the world by ``dt_s`` seconds; the camera frames that fall within it, in order."""
        require(dt_s >= 0, "dt_s", "must be non-negative")
        t_end = self.t_ns + round(dt_s * 1e9)
        frames = []
        while self._next_frame_ns <= t_end:
            self._advance(self._next_frame_ns)
            frames.append(self._frame())
            self._next_frame_ns += self._period_ns
        self._advance(t_end)
        return frames

    def _advance(self, t_target_ns: int) -> None:
        if t_target_ns <= self.t_ns:
            return
        dt = (t_target_ns - self.t_ns) * 1e-9
        if len(self._external) < self.n:  # vehicles with external poses need no integration
            self._resolve_vio_setpoints()
            self.fleet.step(dt, self._setpoints, self._armed & ~self.crashed)
        self.t_ns = t_target_ns
        self._check_collisions()

    def _check_collisions(self) -> None:
        p = self.fleet.p.copy()  # true positions (of every control step: no full poses needed)
        for i, (Te, _) in self._external.items():
            p[i] = Te[:3, 3]
        radius = self.config.vehicle_radius_m
        # Skipped while no vehicle can have come within the radius: the scene's distance is
        # 1-Lipschitz, so a vehicle that moved less than its certified clearance since the last
        # evaluation is not closer than the radius now (see _certify_clearance). When any may
        # be, all are evaluated together, the same call as without the skip (the same values).
        if not (row_norm(p - self._clear_p, axis=1) < self._clear_m)[~self.collided].all():
            d = self.env.scene.signed_distance(p, cutoff_m=radius + _COLLISION_CUTOFF_M)
            self._certify_clearance(p, d)
            hit = (d < radius) & ~self.collided
        else:
            hit = np.zeros(self.n, dtype=bool)
        if hit.any():
            self.collided |= hit
            self.collision_t_ns[hit] = self.t_ns
            if self.config.crash_on_collision:
                # An inelastic impact: it stops where it hit, the motors stop, it falls.
                self.crashed |= hit
                self.fleet.v[hit] = 0.0
                self.fleet.w[hit] = 0.0

    def _certify_clearance(self, p: np.ndarray, d: np.ndarray) -> None:
        """Record how far the vehicles may move from ``p`` before their distances ``d`` must be
        evaluated again.

        With a cutoff the distance is exact below it and some value at or above it otherwise,
        so ``min(d, cutoff)`` bounds the true distance from below (to rounding, far inside the
        micrometre margin); moving by ``s`` lowers it by at most ``s``. A scene with a non-ground
        height field has none: its distance jumps at the field's border (infinite outside).
        """
        if self._lipschitz_distance:
            radius = self.config.vehicle_radius_m
            self._clear_p = p
            self._clear_m = np.minimum(d, radius + _COLLISION_CUTOFF_M) - radius - _CLEARANCE_MARGIN_M

    def capture(self) -> Frame:
        """A camera frame at the current time (e.g. at t = 0, before the first step)."""
        return self._frame()

    def _frame(self) -> Frame:
        cfg = self.config
        t = self.t_ns
        stamp = self.epoch_ns + t
        T_W_B, v_W = self._true_poses()
        for fault in [f for f in self._pending_faults if f[0] <= t]:
            self._pending_faults.remove(fault)
            self.drift.inject(fault[1], fault[2], fault[3], T_W_B[fault[1]])
        T_W_C = T_W_B @ self._T_B_C
        vis: Visibility = visible_landmarks(self.env.scene, cfg.camera, T_W_C, self.env.landmarks.positions_W)
        counts = vis.counts
        self.maps.observe(t, vis, T_W_C)
        self.drift.update((t - self._last_frame_ns) * 1e-9, T_W_B, counts)
        self._last_frame_ns = t
        T_est_W = self.drift.estimate_W(T_W_B)
        cov_W = self.drift.covariance_W(T_est_W)
        v_est_W = self.drift.velocity_W(v_W)
        T_V_B, cov_V, v_V = self.drift.in_vio_frame(T_est_W, cov_W, v_est_W)
        depth = self.depth.render(self.env.scene, T_W_C, rngs=self._depth_rngs) if cfg.render_depth else None
        # The messages take read-only, C-contiguous arrays as they are: freezing these fresh
        # batches lets each message hold its row as a view instead of copying it.
        for batch in (T_V_B, cov_V, v_V) if depth is None else (T_V_B, cov_V, v_V, depth):
            batch.flags.writeable = False
        seq = self._seq
        vio_msgs, depth_msgs = [], []
        for i, agent in enumerate(self.agents):
            m = self.maps.build(i, t, T_W_B[i])
            vio_msgs.append(VioEstimate(
                agent=agent, seq=seq, stamp_ns=stamp, T_V_B=T_V_B[i], v_V=v_V[i], pose_cov=cov_V[i],
                health=self.drift.health[i], descriptors=m.descriptors, points_B=m.points_B,
                point_cov_B=m.point_cov_B, landmark_ids=m.landmark_ids))
            if depth is not None:
                depth_msgs.append(self.depth.message(agent, seq, stamp, self._T_B_C, depth[i]))
        p = T_W_B[:, :3, 3]
        if self.n > 1:
            dd = row_norm(p[:, None] - p[None], axis=2)
            min_sep = float(dd[self._pairs].min())
        else:
            min_sep = float("inf")
        truth = FrameTruth(t, T_W_B, v_W, T_est_W, tuple(self.drift.health), counts, vis.visible,
                           self.collided.copy(), min_sep)
        self._seq += 1
        frame = Frame(seq, t, stamp, tuple(vio_msgs), tuple(depth_msgs), truth)
        self.last_frame = frame
        return frame

    def ground_truth(self, frame: Frame | None = None) -> GroundTruth:
        """The :class:`~protocol.messages.GroundTruth` message of a frame (default: now)."""
        if frame is None:
            T, v = self._true_poses()
            return GroundTruth(seq=self._seq, stamp_ns=self.stamp_ns, agents=self.agents, T_W_B=T, v_W=v)
        return GroundTruth(seq=frame.seq, stamp_ns=frame.stamp_ns, agents=self.agents, T_W_B=frame.truth.T_W_B,
                           v_W=frame.truth.v_W)


def hover_setpoint(start_xyzyaw: np.ndarray) -> Setpoint:
    """Hold the start position and heading (a takeoff to it from the ground)."""
    x, y, z, yaw = (float(v) for v in start_xyzyaw)
    return Setpoint(p_W=[x, y, z], yaw_rad=yaw)

