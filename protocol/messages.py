"""The messages agents and the world exchange: frozen dataclasses with numpy fields.

Every message validates itself on construction (types, dtypes, shapes, one feature count ``m``
across a map's arrays, finite values, rigid transforms, symmetric covariances), so a message
that exists is a valid one: the codec decodes by constructing, and a publisher cannot send
garbage. Arrays are stored read-only. Equality compares arrays exactly (dtype, shape, values).

Frames follow the project conventions: ``T_V_B`` is the body pose in the VIO's own frame V,
``T_W_B`` in the consensus world W (ENU), ``T_B_C`` the camera in the FLU body. Pose
covariances are 6x6 over the left perturbation ``xi = [rho, phi]`` of the pose they accompany.
Times are integer nanoseconds (``*_ns``) on the sender's clock; durations are seconds.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from protocol.errors import KeyExprError, ValidationError
from protocol.keys import validate_ident

SCHEMA_VERSION = 1
DESCRIPTOR_BYTES = 32  # 256-bit binary descriptors

_INT64_MAX = 2**63 - 1
_ROTATION_TOLERANCE = 1e-6
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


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


# --- field specifications ---------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """How one message field is checked and normalised."""

    kind: str  # "ident", "int", "float", "enum", "array", "counters", "idents"
    dtype: Any = None
    shape: tuple[int | str, ...] = ()
    optional: bool = False
    rigid: bool = False  # a (..., 4, 4) rigid transform
    covariance: bool = False  # (..., n, n) symmetric with a non-negative diagonal
    minimum: float | None = None
    positive: bool = False
    enum_type: type | None = None


def _spec(**kw) -> dict:
    return {"spec": Spec(**kw)}


def ident() -> Any:
    return field(metadata=_spec(kind="ident"))


def uint() -> Any:
    return field(metadata=_spec(kind="int", minimum=0))


def real(*, positive: bool = False, minimum: float | None = None) -> Any:
    return field(metadata=_spec(kind="float", positive=positive, minimum=minimum))


def array(dtype, shape, *, optional=False, rigid=False, covariance=False) -> Any:
    meta = _spec(kind="array", dtype=np.dtype(dtype), shape=tuple(shape), optional=optional,
                 rigid=rigid, covariance=covariance)
    return field(default=None, metadata=meta) if optional else field(metadata=meta)


def choice(enum_type) -> Any:
    return field(metadata=_spec(kind="enum", enum_type=enum_type))


def _check_array(value: Any, spec: Spec, name: str, dims: dict[str, int]) -> np.ndarray:
    if type(value) is np.ndarray:  # the common case (and every decoded array): skip the ABC checks
        arr = value
    elif isinstance(value, (str, bytes, Mapping)) or value is None:
        raise ValidationError(name, f"expected an array, got {type(value).__name__}")
    else:
        arr = value if isinstance(value, np.ndarray) else np.asarray(value)
    if arr.dtype != spec.dtype:
        same_family = (spec.dtype.kind == "f" and arr.dtype.kind in "fiu") or (
            spec.dtype.kind in "iu" and arr.dtype.kind in "iu"
        )
        if arr.dtype == object or not same_family or not np.can_cast(arr.dtype, spec.dtype, "same_kind"):
            raise ValidationError(name, f"dtype {arr.dtype} where {spec.dtype} is expected")
        if spec.dtype.kind in "iu" and arr.size and (
            arr.min() < np.iinfo(spec.dtype).min or arr.max() > np.iinfo(spec.dtype).max
        ):
            raise ValidationError(name, f"values out of range for {spec.dtype}")
        arr = arr.astype(spec.dtype)
    if arr.ndim != len(spec.shape):
        raise ValidationError(name, f"shape {arr.shape} where {_shape_text(spec.shape)} is expected")
    for axis, (got, want) in enumerate(zip(arr.shape, spec.shape, strict=True)):
        if isinstance(want, str):
            bound = dims.setdefault(want, got)
            if bound != got:
                raise ValidationError(
                    name, f"axis {axis} has {got} entries but {want}={bound} elsewhere in the message"
                )
        elif got != want:
            raise ValidationError(name, f"shape {arr.shape} where {_shape_text(spec.shape)} is expected")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValidationError(name, "contains NaN or infinite values")
    if spec.rigid:
        _check_rigid(arr, name)
    if spec.covariance:
        _check_covariance(arr, name)
    if arr.flags.writeable:
        arr = arr.copy()
        arr.flags.writeable = False
    return arr


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _check_rigid(T: np.ndarray, name: str) -> None:
    if T.size == 0:
        return
    if np.abs(T[..., 3, :] - _LAST_ROW).max() > 1e-9:
        raise ValidationError(name, "last row of a transform must be [0, 0, 0, 1]")
    R = T[..., :3, :3]
    err = np.abs(R.swapaxes(-1, -2) @ R - _EYE3).max()
    if err > _ROTATION_TOLERANCE or np.abs(np.linalg.det(R) - 1.0).max() > _ROTATION_TOLERANCE:
        raise ValidationError(name, f"rotation is not orthonormal with det +1 (error {err:.2e})")


@functools.lru_cache(maxsize=8)
def _upper_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the strict upper triangle of an n x n matrix (cached)."""
    return np.triu_indices(n, 1)


def _check_covariance(C: np.ndarray, name: str) -> None:
    if C.size == 0:
        return
    # Compare only the off-diagonal pairs: a gather of n(n-1)/2 entries per matrix is several
    # times faster than subtracting the whole transposed stack (10,000-feature maps).
    rows, cols = _upper_pairs(C.shape[-1])
    asym = np.abs(C[..., rows, cols] - C[..., cols, rows]).max(initial=0.0)
    scale = 1.0 + np.abs(C).max()
    if asym > 1e-6 * scale:
        raise ValidationError(name, f"covariance is not symmetric (asymmetry {asym:.2e})")
    if C.diagonal(0, -2, -1).min() < -1e-12 * scale:
        raise ValidationError(name, "covariance has a negative variance")


def _check_scalar(value: Any, spec: Spec, name: str) -> Any:
    if spec.kind == "ident":
        try:
            return validate_ident(value, name)
        except KeyExprError as err:  # report it as the message's own error type
            raise ValidationError(name, err.problem) from None
    if spec.kind == "int":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise ValidationError(name, f"expected an integer, got {type(value).__name__}")
        value = int(value)
        if not (0 if spec.minimum is not None else -_INT64_MAX - 1) <= value <= _INT64_MAX:
            raise ValidationError(name, f"{value} is out of range")
        return value
    if spec.kind == "float":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValidationError(name, f"expected a number, got {type(value).__name__}")
        value = float(value)
        if not np.isfinite(value):
            raise ValidationError(name, "must be finite")
        if spec.positive and value <= 0.0:
            raise ValidationError(name, f"must be positive, got {value}")
        if spec.minimum is not None and value < spec.minimum:
            raise ValidationError(name, f"must be >= {spec.minimum}, got {value}")
        return value
    if spec.kind == "enum":
        if isinstance(value, spec.enum_type):
            return value
        try:
            return spec.enum_type(value)
        except (ValueError, TypeError):
            raise ValidationError(name, f"{value!r} is not a valid {spec.enum_type.__name__}") from None
    if spec.kind == "counters":
        if not isinstance(value, Mapping):
            raise ValidationError(name, f"expected a mapping, got {type(value).__name__}")
        out = {}
        for k, v in value.items():
            if not isinstance(k, str) or len(k) > 128:
                raise ValidationError(name, f"counter name {k!r} is not a short string")
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= _INT64_MAX:
                raise ValidationError(f"{name}[{k}]", f"expected a non-negative integer, got {v!r}")
            out[k] = int(v)
        return out
    if spec.kind == "idents":
        if not isinstance(value, (list, tuple)):
            raise ValidationError(name, f"expected a list of ids, got {type(value).__name__}")
        return tuple(_check_scalar(v, Spec(kind="ident"), f"{name}[{i}]") for i, v in enumerate(value))
    raise AssertionError(spec.kind)


class Message:
    """Base of all covis messages: validation on construction and exact equality."""

    KIND: ClassVar[MessageKind]
    SPECS: ClassVar[dict[str, Spec]]

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        for name, spec in type(self).specs().items():
            value = getattr(self, name)
            if spec.kind == "array":
                if value is None and spec.optional:
                    continue
                value = _check_array(value, spec, name, dims)
            else:
                value = _check_scalar(value, spec, name)
            object.__setattr__(self, name, value)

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
    counters: dict[str, int] = field(default_factory=dict, metadata=_spec(kind="counters"))

    @property
    def health_flags(self) -> HealthFlags:
        return HealthFlags(self.health)


@dataclass(frozen=True, eq=False)
class GroundTruth(Message):
    """True vehicle states from the simulator, for evaluation only (agents never read it)."""

    KIND: ClassVar[MessageKind] = MessageKind.TRUTH
    seq: int = uint()
    stamp_ns: int = uint()
    agents: tuple[str, ...] = field(metadata=_spec(kind="idents"))
    T_W_B: np.ndarray = array(np.float64, ("n", 4, 4), rigid=True)
    v_W: np.ndarray = array(np.float64, ("n", 3))

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.agents) != self.T_W_B.shape[0]:
            raise ValidationError("agents", f"{len(self.agents)} ids for {self.T_W_B.shape[0]} poses")


MESSAGE_TYPES: dict[MessageKind, type[Message]] = {
    cls.KIND: cls for cls in (VioEstimate, DepthImage, FeatureMap, TrajectoryPlan, AgentStatus, GroundTruth)
}
