"""The messages agents and the world exchange: frozen dataclasses with numpy fields.

Every message validates itself on construction (types, dtypes, shapes, one feature count ``m``
across a map's arrays, finite values, rigid transforms, symmetric covariances), so a message
that exists is a valid one: a publisher cannot send garbage, and the codec builds decoded
messages through a trusted path that skips only what the decoder has already checked (see
the validators below). Arrays are stored read-only and C-contiguous. Equality compares arrays
exactly (dtype, shape, values).

Frames follow the project conventions: ``T_V_B`` is the body pose in the VIO's own frame V,
``T_W_B`` in the consensus world W (ENU), ``T_B_C`` the camera in the FLU body. Pose
covariances are 6x6 over the left perturbation ``xi = [rho, phi]`` of the pose they accompany.
Times are integer nanoseconds (``*_ns``) on the sender's clock; durations are seconds.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from protocol import array_checks
from protocol.errors import KeyExprError, ValidationError
from protocol.keys import ident_ok, validate_ident

SCHEMA_VERSION = 1
DESCRIPTOR_BYTES = 32  # 256-bit binary descriptors

_INT64_MAX = 2**63 - 1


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


# --- validators, compiled once per message class ---------------------------------------
#
# Each field gets two checks, chosen from its spec when the class is first validated:
#
# * ``full(value, dims)``: everything, for values from any caller (the public constructor):
#   Python types, dtype (safe casts allowed), shape and the shared dimensions, then the value
#   checks; the result is normalised (a read-only, C-contiguous array of the spec's dtype; an
#   int, float or enum member).
# * ``trusted(value)``: only the value checks, for what the decoder has already established:
#   the wire type of a scalar, and an array's exact dtype, shape, shared dimensions and byte
#   length (a read-only, C-contiguous view of the received bytes). Finiteness, rigid
#   transforms, covariances, id syntax, integer ranges, positive floats, enum values, counter
#   and id lists are checked here exactly as in ``full``.
#
# Both raise ValidationError naming the field; both run the same value checks in the same
# field order, so a message is refused by the decoder's fast path exactly when the public
# constructor would refuse it (tests/test_codec_fast_path.py checks this differentially).


def _array_value_check(spec: Spec) -> Callable[[np.ndarray], str | None] | None:
    """The value check of an array field (one compiled pass), or None for integer arrays."""
    if spec.rigid:
        return array_checks.rigid_problem
    if spec.covariance:
        return array_checks.covariance_problem
    if spec.dtype.kind == "f":
        return array_checks.finite_problem
    return None


def _full_array(spec: Spec, name: str) -> Callable[[Any, dict[str, int]], np.ndarray | None]:
    value_check = _array_value_check(spec)
    info = np.iinfo(spec.dtype) if spec.dtype.kind in "iu" else None

    def check(value: Any, dims: dict[str, int]) -> np.ndarray | None:
        if value is None and spec.optional:
            return None
        if type(value) is np.ndarray:  # the common case: skip the ABC checks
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
            if info is not None and arr.size and (arr.min() < info.min or arr.max() > info.max):
                raise ValidationError(name, f"values out of range for {spec.dtype}")
            arr = arr.astype(spec.dtype)
        _check_shape(arr.shape, spec.shape, name, dims)
        if arr.flags.writeable or not arr.flags.c_contiguous:  # own a frozen, contiguous copy
            arr = np.array(arr, order="C")
            arr.flags.writeable = False
        if value_check is not None and (problem := value_check(arr)) is not None:
            raise ValidationError(name, problem)
        return arr

    return check


def _check_shape(shape: tuple[int, ...], want: tuple[int | str, ...], name: str, dims: dict[str, int]) -> None:
    if len(shape) != len(want):
        raise ValidationError(name, f"shape {shape} where {_shape_text(want)} is expected")
    for axis, (got, expected) in enumerate(zip(shape, want, strict=True)):
        if isinstance(expected, str):
            bound = dims.setdefault(expected, got)
            if bound != got:
                raise ValidationError(
                    name, f"axis {axis} has {got} entries but {expected}={bound} elsewhere in the message"
                )
        elif got != expected:
            raise ValidationError(name, f"shape {shape} where {_shape_text(want)} is expected")


def _trusted_array(spec: Spec, name: str) -> Callable[[Any], Any] | None:
    value_check = _array_value_check(spec)
    if value_check is None:
        return None  # an integer array of the right dtype and shape has nothing left to check

    def check(value: np.ndarray | None) -> np.ndarray | None:
        if value is not None and (problem := value_check(value)) is not None:
            raise ValidationError(name, problem)
        return value

    return check


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _ident_check(name: str) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        if type(value) is str and ident_ok(value):
            return value
        try:
            return validate_ident(value, name)
        except KeyExprError as err:  # report it as the message's own error type
            raise ValidationError(name, err.problem) from None

    return check


def _int_check(spec: Spec, name: str) -> Callable[[Any], int]:
    low = 0 if spec.minimum is not None else -_INT64_MAX - 1

    def check(value: Any) -> int:
        if type(value) is not int:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValidationError(name, f"expected an integer, got {type(value).__name__}")
            value = int(value)
        if not low <= value <= _INT64_MAX:
            raise ValidationError(name, f"{value} is out of range")
        return value

    return check


def _float_check(spec: Spec, name: str) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        if type(value) is not float:
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValidationError(name, f"expected a number, got {type(value).__name__}")
            value = float(value)
        if not math.isfinite(value):
            raise ValidationError(name, "must be finite")
        if spec.positive and value <= 0.0:
            raise ValidationError(name, f"must be positive, got {value}")
        if spec.minimum is not None and value < spec.minimum:
            raise ValidationError(name, f"must be >= {spec.minimum}, got {value}")
        return value

    return check


def _enum_check(spec: Spec, name: str) -> Callable[[Any], enum.Enum]:
    enum_type = spec.enum_type
    by_value = {member.value: member for member in enum_type}

    def check(value: Any) -> enum.Enum:
        if isinstance(value, enum_type):
            return value
        try:
            return by_value[value]  # what enum_type(value) does, without its overhead
        except (KeyError, TypeError):  # TypeError: an unhashable value
            raise ValidationError(name, f"{value!r} is not a valid {enum_type.__name__}") from None

    return check


def _counters_check(name: str) -> Callable[[Any], dict[str, int]]:
    def check(value: Any) -> dict[str, int]:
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

    return check


def _idents_check(name: str) -> Callable[[Any], tuple[str, ...]]:
    def check(value: Any) -> tuple[str, ...]:
        if not isinstance(value, (list, tuple)):
            raise ValidationError(name, f"expected a list of ids, got {type(value).__name__}")
        return tuple(_ident_check(f"{name}[{i}]")(v) for i, v in enumerate(value))

    return check


def _scalar_check(spec: Spec, name: str) -> Callable[[Any], Any]:
    if spec.kind == "ident":
        return _ident_check(name)
    if spec.kind == "int":
        return _int_check(spec, name)
    if spec.kind == "float":
        return _float_check(spec, name)
    if spec.kind == "enum":
        return _enum_check(spec, name)
    if spec.kind == "counters":
        return _counters_check(name)
    if spec.kind == "idents":
        return _idents_check(name)
    raise AssertionError(spec.kind)


class _Validator(NamedTuple):
    """The compiled checks of one message class, in field order."""

    full: tuple[tuple[str, bool, Callable], ...]  # (name, is_array, check)
    trusted: tuple[tuple[str, Callable], ...]  # only fields that have something left to check


@functools.cache
def _validator(cls: type[Message]) -> _Validator:
    full, trusted = [], []
    for name, spec in cls.specs().items():
        if spec.kind == "array":
            full.append((name, True, _full_array(spec, name)))
            check = _trusted_array(spec, name)
        else:
            check = _scalar_check(spec, name)
            full.append((name, False, check))
        if check is not None:
            trusted.append((name, check))
    return _Validator(tuple(full), tuple(trusted))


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

    def _check_relations(self) -> None:
        if len(self.agents) != self.T_W_B.shape[0]:
            raise ValidationError("agents", f"{len(self.agents)} ids for {self.T_W_B.shape[0]} poses")


MESSAGE_TYPES: dict[MessageKind, type[Message]] = {
    cls.KIND: cls for cls in (VioEstimate, DepthImage, FeatureMap, TrajectoryPlan, AgentStatus, GroundTruth)
}
