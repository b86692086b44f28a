"""Message field specifications and the checks compiled from them, once per message class.

A message class declares each field with a helper (``ident()``, ``uint()``, ``real()``,
``array(dtype, shape, ...)``, ``choice(Enum)``, ``counter_map()``, ``id_list()``) that stores
a :class:`Spec` in the dataclass field's metadata. :func:`compile_checks` turns the
specs of a class into two check lists (see the section below): one for the public constructor,
one for messages the decoder builds. :mod:`protocol.messages` holds the message classes.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from protocol import array_checks
from protocol.errors import KeyExprError, ValidationError
from protocol.keys import ident_ok, validate_ident

_INT64_MAX = 2**63 - 1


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


def real(*, positive: bool = False, minimum: float | None = None, default: float | None = None) -> Any:
    """A finite float. ``default``: the constructor's default (the field is still required on the wire)."""
    meta = _spec(kind="float", positive=positive, minimum=minimum)
    return field(metadata=meta) if default is None else field(default=float(default), metadata=meta)


def array(dtype, shape, *, optional=False, rigid=False, covariance=False) -> Any:
    meta = _spec(kind="array", dtype=np.dtype(dtype), shape=tuple(shape), optional=optional,
                 rigid=rigid, covariance=covariance)
    return field(default=None, metadata=meta) if optional else field(metadata=meta)


def choice(enum_type) -> Any:
    return field(metadata=_spec(kind="enum", enum_type=enum_type))


def counter_map() -> Any:
    """A map of counter names to non-negative integers (empty by default)."""
    return field(default_factory=dict, metadata=_spec(kind="counters"))


def id_list() -> Any:
    """A tuple of agent ids."""
    return field(metadata=_spec(kind="idents"))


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


class Checks(NamedTuple):
    """The compiled checks of one message class, in field order."""

    full: tuple[tuple[str, bool, Callable], ...]  # (name, is_array, check)
    trusted: tuple[tuple[str, Callable], ...]  # only fields that have something left to check


def compile_checks(specs: Mapping[str, Spec]) -> Checks:
    """The full and the trusted checks of a message class with these field specs, in field order."""
    full, trusted = [], []
    for name, spec in specs.items():
        if spec.kind == "array":
            full.append((name, True, _full_array(spec, name)))
            check = _trusted_array(spec, name)
        else:
            check = _scalar_check(spec, name)
            full.append((name, False, check))
        if check is not None:
            trusted.append((name, check))
    return Checks(tuple(full), tuple(trusted))
