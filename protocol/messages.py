"""The messages agents and the world exchange: frozen dataclasses with numpy fields.

Every message validates itself on construction (types, dtypes, shapes, one feature count ``m``
across a map's arrays, finite values, rigid transforms, symmetric covariances), so a message
that exists is a valid one: a publisher cannot send garbage, and the codec builds decoded
messages through a trusted path that skips only what the decoder has already checked (see
:mod:`protocol.field_checks`). Arrays are stored read-only and C-contiguous. Equality
compares arrays exactly (dtype, shape, values).

Frames follow the project conventions: ``T_V_B`` is the body pose in the VIO's own frame V,
``T_W_B`` in the consensus world W (ENU), ``T_B_C`` the camera in the FLU body. Pose
covariances are 6x6 over the left perturbation ``xi = [rho, phi]`` of the pose they accompany.
Times are integer nanoseconds (``*_ns``) on the sender's clock; durations are seconds.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from protocol.errors import ValidationError
from protocol.field_checks import Checks, Spec, array, choice, compile_checks, counter_map, id_list, ident, real, uint

# 3: TrajectoryPlan carries tracking_peak_m. 2: every array carries a pad that aligns its data
# (1: [dtype, shape, data]).
SCHEMA_VERSION = 3
DESCRIPTOR_BYTES = 32  # 256-bit binary descriptors



class MessageKind(enum.Enum):
    """Message type tags on the wire; the per-agent ones equal their key topic."""

    VIO = "vio"
    DEPTH = "depth"
    FEATURES = "features"
    TRAJECTORY = "trajectory"
    STATUS = "status"
    TRUTH = "truth"


class YawPolicy(enum.Enum):
    """How yaw evolves along a trajectory.

    ``HOLD``: keep ``yaw_rad`` throughout. ``VELOCITY``: face the horizontal velocity, falling
    back to ``yaw_rad`` (then to the last heading) while the horizontal speed is near zero.
    """

    HOLD = "hold"
    VELOCITY = "velocity"


class VioHealth(enum.Enum):
    """State of a visual-inertial estimator."""

    OK = "ok"
    DEGRADED = "degraded"  # tracking few features: drift grows faster
    FAILED = "failed"  # lost: the estimate is not to be trusted


class AgentMode(enum.Enum):
    """What an agent is doing."""

    INIT = "init"  # waiting for VIO, depth and the vehicle link
    TAKEOFF = "takeoff"
    FLYING = "flying"  # planning and tracking
    HOVER = "hover"  # braking or holding (no feasible plan, or at the goal)
    LANDING = "landing"
    LANDED = "landed"
    FAILED = "failed"


class HealthFlags(enum.IntFlag):
    """Health bits reported in :class:`AgentStatus`."""

    NONE = 0
    VIO_OK = 1
    VIO_DEGRADED = 2
    VIO_FAILED = 4
    VEHICLE_LINK = 8  # MAVLink heartbeats arriving
    OFFBOARD = 16
    ARMED = 32
    ALIGNED = 64  # the last alignment found at least one edge
    NO_FEASIBLE_PLAN = 128
    PLAN_OVERRUN = 256
    DEPTH_STALE = 512


@functools.cache
def _validator(cls: type[Message]) -> Checks:
    return compile_checks(cls.specs())


class Message:
    """Base of all covis messages: validation on construction and exact equality."""

    KIND: ClassVar[MessageKind]

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        values = self.__dict__
        for name, is_array, check in _validator(type(self)).full:
            values[name] = check(values[name], dims) if is_array else check(values[name])
        self._check_relations()

    @classmethod
    def _from_decoded(cls, values: dict[str, Any]) -> Message:
        """Build a message from decoded wire values, running only the checks left to do.

        For :mod:`protocol.codec` only: ``values`` must hold every field, scalars of their wire
        type and arrays of the exact dtype and shape (with consistent shared dimensions), C
        contiguous and read-only. ``values`` becomes the message's attribute dict.
        """
        for name, check in _validator(cls).trusted:
            values[name] = check(values[name])
        msg = object.__new__(cls)
        object.__setattr__(msg, "__dict__", values)  # frozen: no __init__, no per-field setattr
        msg._check_relations()
        return msg

    def _check_relations(self) -> None:
        """Checks that tie several fields together (beyond the shared dimensions)."""

    @classmethod
    def specs(cls) -> dict[str, Spec]:
        cached = cls.__dict__.get("_specs")
        if cached is None:
            cached = {f.name: f.metadata["spec"] for f in dataclasses.fields(cls)}
            cls._specs = cached
        return cached

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name, spec in self.specs().items():
            a, b = getattr(self, name), getattr(other, name)
            if spec.kind == "array":
                if (a is None) != (b is None):
                    return False
                if a is not None and (a.dtype != b.dtype or a.shape != b.shape or not np.array_equal(a, b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    @property
    def order_key(self) -> tuple[int, int]:
        """``(stamp, seq)``: how a receiver orders one sender's messages of this kind (later is larger).

        By stamp first: a sender that restarted counts ``seq`` from 0 again, its clock does not
        go back. A trajectory is stamped by its start time.
        """
        return self.stamp_ns, self.seq

    @property
    def feature_count(self) -> int:
        """Number of features (``m``) for map messages, else 0."""
        d = getattr(self, "descriptors", None)
        return 0 if d is None else int(d.shape[0])


@dataclass(frozen=True, eq=False)
class VioEstimate(Message):
    """One output of an agent's visual-inertial odometry.

    ``T_V_B``: body pose in the VIO frame V. ``v_V``: body velocity in V (m/s). ``pose_cov``:
    6x6 covariance of the left perturbation of ``T_V_B`` ([rho (m), phi (rad)]). The local
    feature map holds ``m`` features tracked over a short history, in the current body frame:
    256-bit descriptors ``(m, 32) uint8``, positions ``points_B (m, 3)`` (m) and their
    covariances ``point_cov_B (m, 3, 3)`` (m^2). ``landmark_ids`` (simulation only) carry the
    true landmark of each feature for evaluation; agents never use them to match.
    """

    KIND: ClassVar[MessageKind] = MessageKind.VIO
    agent: str = ident()
    seq: int = uint()
    stamp_ns: int = uint()
    T_V_B: np.ndarray = array(np.float64, (4, 4), rigid=True)
    v_V: np.ndarray = array(np.float64, (3,))
    pose_cov: np.ndarray = array(np.float64, (6, 6), covariance=True)
    health: VioHealth = choice(VioHealth)
    descriptors: np.ndarray = array(np.uint8, ("m", DESCRIPTOR_BYTES))
    points_B: np.ndarray = array(np.float64, ("m", 3))
    point_cov_B: np.ndarray = array(np.float64, ("m", 3, 3), covariance=True)
    landmark_ids: np.ndarray | None = array(np.int64, ("m",), optional=True)


@dataclass(frozen=True, eq=False)
class FeatureMap(Message):
    """What an agent shares with its neighbours: its local map and its consensus-frame pose.

    ``T_W_B`` is the agent's pose estimate in W after its latest correction (``T_W_V @ T_V_B``
    at ``stamp_ns``, the time of the map), ``pose_cov`` its 6x6 covariance. The map fields are
    those of :class:`VioEstimate`, in the body frame at ``stamp_ns``.
    """

    KIND: ClassVar[MessageKind] = MessageKind.FEATURES
    agent: str = ident()
    seq: int = uint()
    stamp_ns: int = uint()
    T_W_B: np.ndarray = array(np.float64, (4, 4), rigid=True)
    pose_cov: np.ndarray = array(np.float64, (6, 6), covariance=True)
    descriptors: np.ndarray = array(np.uint8, ("m", DESCRIPTOR_BYTES))
    points_B: np.ndarray = array(np.float64, ("m", 3))
    point_cov_B: np.ndarray = array(np.float64, ("m", 3, 3), covariance=True)
    landmark_ids: np.ndarray | None = array(np.int64, ("m",), optional=True)


@dataclass(frozen=True, eq=False)
class TrajectoryPlan(Message):
    """A minimum-jerk trajectory in W, enough for any receiver to evaluate it at any time.

    Per axis k, for ``0 <= t <= duration_s`` after ``t_start_ns``:
    ``s(t) = alpha/120 t^5 + beta/24 t^4 + gamma/6 t^3 + a0/2 t^2 + v0 t + p0``.
    After ``duration_s`` the vehicle is taken to continue from its final state at rest in
    acceleration (receivers hold it at the final position for collision checks).

    ``tracking_peak_m``: the largest distance between the sender's measured position and its
    reference over its last few planning steps (:mod:`agent.tracking_peak`). The vehicle flies
    the plan offset by about that much, so receivers keep that much more distance from it.
    """

    KIND: ClassVar[MessageKind] = MessageKind.TRAJECTORY
    agent: str = ident()
    seq: int = uint()
    t_start_ns: int = uint()
    duration_s: float = real(positive=True)
    p0: np.ndarray = array(np.float64, (3,))
    v0: np.ndarray = array(np.float64, (3,))
    a0: np.ndarray = array(np.float64, (3,))
    alpha: np.ndarray = array(np.float64, (3,))
    beta: np.ndarray = array(np.float64, (3,))
    gamma: np.ndarray = array(np.float64, (3,))
    yaw_policy: YawPolicy = choice(YawPolicy)
    yaw_rad: float = real()
    tracking_peak_m: float = real(minimum=0.0, default=0.0)

    @property
    def order_key(self) -> tuple[int, int]:
        return self.t_start_ns, self.seq


@dataclass(frozen=True, eq=False)
class DepthImage(Message):
    """A depth image of an agent's camera, taken at ``stamp_ns`` (pair it with the VIO pose).

    ``depth_m (h, w) float32``: distance along the camera z axis, metres; pixels without a
    return hold ``max_range_m`` ("at least this far"). Intrinsics are those of this image.
    """

    KIND: ClassVar[MessageKind] = MessageKind.DEPTH
    agent: str = ident()
    seq: int = uint()
    stamp_ns: int = uint()
    fx_px: float = real(positive=True)
    fy_px: float = real(positive=True)
    cx_px: float = real()
    cy_px: float = real()
    max_range_m: float = real(positive=True)
    T_B_C: np.ndarray = array(np.float64, (4, 4), rigid=True)
    depth_m: np.ndarray = array(np.float32, ("h", "w"))


@dataclass(frozen=True, eq=False)
class AgentStatus(Message):
    """An agent's 1 Hz status: mode, goal, estimated position, health bits and counters."""

    KIND: ClassVar[MessageKind] = MessageKind.STATUS
    agent: str = ident()
    seq: int = uint()
    stamp_ns: int = uint()
    mode: AgentMode = choice(AgentMode)
    goal_W: np.ndarray = array(np.float64, (3,))
    p_W: np.ndarray = array(np.float64, (3,))
    health: int = uint()
    counters: dict[str, int] = counter_map()

    @property
    def health_flags(self) -> HealthFlags:
        return HealthFlags(self.health)


@dataclass(frozen=True, eq=False)
class GroundTruth(Message):
    """True vehicle states from the simulator, for evaluation only (agents never read it)."""

    KIND: ClassVar[MessageKind] = MessageKind.TRUTH
    seq: int = uint()
    stamp_ns: int = uint()
    agents: tuple[str, ...] = id_list()
    T_W_B: np.ndarray = array(np.float64, ("n", 4, 4), rigid=True)
    v_W: np.ndarray = array(np.float64, ("n", 3))

    def _check_relations(self) -> None:
        if len(self.agents) != self.T_W_B.shape[0]:
            raise ValidationError("agents", f"{len(self.agents)} ids for {self.T_W_B.shape[0]} poses")


MESSAGE_TYPES: dict[MessageKind, type[Message]] = {
    cls.KIND: cls for cls in (VioEstimate, DepthImage, FeatureMap, TrajectoryPlan, AgentStatus, GroundTruth)
}
