"""The codec: exact round trips of every message type, the wire format, and every rejection."""

from __future__ import annotations

import dataclasses
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agent.geometry import se3_exp
from protocol.codec import DecodeLimits, decode, encode, wire_dtype
from protocol.config import config_from_dict
from protocol.errors import ConfigError, DecodeError, LimitError, ProtocolError, SchemaError, ValidationError
from protocol.fuzzing import packb_aligned, random_message
from protocol.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    AgentMode,
    AgentStatus,
    DepthImage,
    FeatureMap,
    GroundTruth,
    MessageKind,
    TrajectoryPlan,
    VioEstimate,
    VioHealth,
    YawPolicy,
)

# --- strategies of valid messages -------------------------------------------------------

idents = st.from_regex(r"[a-z0-9_-]{1,64}", fullmatch=True)
u63 = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


def vectors(shape):
    return hnp.arrays(np.float64, shape, elements=finite)


@st.composite
def rigid(draw, n=None):
    """Rigid transforms from the exponential map of bounded twists (any rotation angle)."""
    shape = (6,) if n is None else (n, 6)
    return se3_exp(draw(hnp.arrays(np.float64, shape, elements=st.floats(-50, 50))))


@st.composite
def spd(draw, dim, n=None):
    shape = (dim, dim) if n is None else (n, dim, dim)
    A = draw(hnp.arrays(np.float64, shape, elements=st.floats(-100, 100)))
    C = A @ np.swapaxes(A, -1, -2) + 1e-9 * np.eye(dim)
    return 0.5 * (C + np.swapaxes(C, -1, -2))


@st.composite
def map_fields(draw):
    m = draw(st.integers(0, 300))
    return {
        "descriptors": draw(hnp.arrays(np.uint8, (m, 32))),
        "points_B": draw(vectors((m, 3))),
        "point_cov_B": draw(spd(3, m)),
        "landmark_ids": draw(st.none() | hnp.arrays(np.int64, (m,))),
    }


@st.composite
def vio_estimates(draw):
    return VioEstimate(agent=draw(idents), seq=draw(u63), stamp_ns=draw(u63), T_V_B=draw(rigid()),
                       v_V=draw(vectors(3)), pose_cov=draw(spd(6)), health=draw(st.sampled_from(VioHealth)),
                       **draw(map_fields()))


@st.composite
def feature_maps(draw):
    return FeatureMap(agent=draw(idents), seq=draw(u63), stamp_ns=draw(u63), T_W_B=draw(rigid()),
                      pose_cov=draw(spd(6)), **draw(map_fields()))


@st.composite
def trajectory_plans(draw):
    return TrajectoryPlan(agent=draw(idents), seq=draw(u63), t_start_ns=draw(u63),
                          duration_s=draw(st.floats(min_value=1e-9, max_value=1e9)),
                          **{k: draw(vectors(3)) for k in ("p0", "v0", "a0", "alpha", "beta", "gamma")},
                          yaw_policy=draw(st.sampled_from(YawPolicy)), yaw_rad=draw(finite),
                          tracking_peak_m=draw(st.floats(min_value=0.0, max_value=1e6)))


@st.composite
def depth_images(draw):
    h, w = draw(st.integers(0, 24)), draw(st.integers(0, 32))
    return DepthImage(agent=draw(idents), seq=draw(u63), stamp_ns=draw(u63),
                      fx_px=draw(st.floats(min_value=1e-3, max_value=1e5)),
                      fy_px=draw(st.floats(min_value=1e-3, max_value=1e5)), cx_px=draw(finite), cy_px=draw(finite),
                      max_range_m=draw(st.floats(min_value=1e-3, max_value=1e4)), T_B_C=draw(rigid()),
                      depth_m=draw(hnp.arrays(np.float32, (h, w), elements=finite32)))


@st.composite
def agent_statuses(draw):
    return AgentStatus(agent=draw(idents), seq=draw(u63), stamp_ns=draw(u63), mode=draw(st.sampled_from(AgentMode)),
                       goal_W=draw(vectors(3)), p_W=draw(vectors(3)), health=draw(u63),
                       counters=draw(st.dictionaries(st.text(max_size=128), u63, max_size=20)))


@st.composite
def ground_truths(draw):
    n = draw(st.integers(0, 8))
    return GroundTruth(seq=draw(u63), stamp_ns=draw(u63), agents=tuple(draw(st.lists(idents, min_size=n, max_size=n))),
                       T_W_B=draw(rigid(n)), v_W=draw(vectors((n, 3))))


STRATEGIES = {
    MessageKind.VIO: vio_estimates(),
    MessageKind.FEATURES: feature_maps(),
    MessageKind.TRAJECTORY: trajectory_plans(),
    MessageKind.DEPTH: depth_images(),
    MessageKind.STATUS: agent_statuses(),
    MessageKind.TRUTH: ground_truths(),
}


def test_every_message_type_has_a_strategy():
    assert set(STRATEGIES) == set(MESSAGE_TYPES)


@pytest.mark.parametrize("kind", list(MessageKind), ids=lambda k: k.value)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_round_trip_is_exact(kind, data):
    msg = data.draw(STRATEGIES[kind])
    wire = encode(msg)
    back = decode(wire)
    assert type(back) is type(msg) and back == msg
    assert encode(back) == wire  # bit-identical, including -0.0 and subnormals
    for name, spec in type(msg).specs().items():
        value = getattr(back, name)
        if spec.kind == "array" and value is not None:
            assert value.dtype == spec.dtype and not value.flags.writeable


@pytest.mark.parametrize("kind", list(MessageKind), ids=lambda k: k.value)
def test_round_trip_of_generated_messages(kind, rng):
    for _ in range(20):
        msg = random_message(kind, rng)
        assert decode(encode(msg)) == msg


@pytest.mark.parametrize("full_validation", [False, True], ids=["fast", "reference"])
def test_decoded_arrays_are_read_only_views_that_cannot_be_made_writable(rng, full_validation):
    msg = random_message(MessageKind.FEATURES, rng, m=50, with_ids=True)
    back = decode(encode(msg), full_validation=full_validation)
    for arr in (back.T_W_B, back.descriptors, back.points_B, back.point_cov_B, back.landmark_ids):
        assert not arr.flags.writeable and not arr.flags.owndata
        assert arr.flags.c_contiguous and arr.flags.aligned
        with pytest.raises(ValueError):
            arr.flags.writeable = True
        owner = arr
        while isinstance(owner, np.ndarray) and owner.base is not None:
            owner = owner.base
        # immutable memory: msgpack's bin, or (fast path) the payload itself, which the array keeps alive
        assert isinstance(owner, bytes)


def test_fast_path_arrays_are_views_of_the_payload_itself(rng):
    msg = random_message(MessageKind.FEATURES, rng, m=50, with_ids=True)
    wire = encode(msg)
    back = decode(wire)
    for arr in (back.T_W_B, back.descriptors, back.points_B, back.point_cov_B, back.landmark_ids):
        assert arr.base is wire
    del wire
    assert decode(encode(msg)) == back  # the arrays hold the payload: it outlives the caller's reference


def test_bytearray_and_memoryview_inputs_decode(rng):
    msg = random_message(MessageKind.TRAJECTORY, rng)
    wire = encode(msg)
    assert decode(bytearray(wire)) == msg and decode(memoryview(wire)) == msg


# --- the wire format itself ---------------------------------------------------------------


def _f8(values, pad=b""):
    a = np.asarray(values, dtype="<f8")
    return ["<f8", list(a.shape), pad, a.tobytes()]


def _hand_made_plan() -> tuple[bytes, TrajectoryPlan]:
    """A TrajectoryPlan envelope written by hand from the documented format."""
    fields = {"agent": "uav-1", "seq": 7, "t_start_ns": 123456789, "duration_s": 2.5,
              "p0": _f8([0, 0, 1]), "v0": _f8([1, 0, 0]), "a0": _f8([0, 0, 0]),
              "alpha": _f8([0.5, -0.5, 0.0]), "beta": _f8([0, 0, 0.25]), "gamma": _f8([1, 2, 3]),
              "yaw_policy": "velocity", "yaw_rad": -0.75, "tracking_peak_m": 0.125}
    expected = TrajectoryPlan(agent="uav-1", seq=7, t_start_ns=123456789, duration_s=2.5, p0=[0, 0, 1],
                              v0=[1, 0, 0], a0=[0, 0, 0], alpha=[0.5, -0.5, 0], beta=[0, 0, 0.25], gamma=[1, 2, 3],
                              yaw_policy=YawPolicy.VELOCITY, yaw_rad=-0.75, tracking_peak_m=0.125)
    # Empty pads, so the data is not aligned: valid, decoded by the general path.
    return msgpack.packb(["covis", 3, "trajectory", fields], use_bin_type=True), expected


def test_a_hand_written_envelope_decodes_to_the_expected_message():
    wire, expected = _hand_made_plan()
    assert decode(wire) == expected


def test_encode_writes_the_documented_envelope(rng):
    msg = random_message(MessageKind.VIO, rng, m=5, with_ids=False)
    env = msgpack.unpackb(encode(msg), raw=False)
    assert env[:3] == ["covis", 3, "vio"] and SCHEMA_VERSION == 3
    fields = env[3]
    assert list(fields) == list(VioEstimate.specs())
    assert fields["health"] == msg.health.value and fields["landmark_ids"] is None
    dtype, shape, pad, data = fields["point_cov_B"]
    assert (dtype, shape) == ("<f8", [5, 3, 3]) and data == msg.point_cov_B.astype("<f8").tobytes()
    assert len(pad) <= 7 and not any(pad)
    assert fields["descriptors"][0] == "|u1" and wire_dtype(np.float32) == "<f4"


def test_every_array_starts_at_a_multiple_of_8_bytes(rng):
    for kind in MessageKind:
        for m in (1, 5, 130):
            msg = random_message(kind, rng, m=m, agent="a" * int(rng.integers(1, 65)))
            wire = encode(msg)
            for name, spec in type(msg).specs().items():
                value = getattr(msg, name)
                if spec.kind == "array" and value is not None and value.nbytes >= 16 and np.any(value):
                    assert wire.index(value.tobytes()) % 8 == 0, (kind, name)


def _packb_envelope(msg):
    """The envelope packed by msgpack itself (pads worked out from msgpack's own piece lengths):
    what encode() must write, byte for byte."""
    fields = {}
    for name, spec in type(msg).specs().items():
        value = getattr(msg, name)
        if spec.kind == "array":
            fields[name] = None if value is None else [wire_dtype(value.dtype), list(value.shape), b"",
                                                       value.astype(value.dtype.newbyteorder("<")).tobytes()]
        else:
            fields[name] = value.value if spec.kind == "enum" else list(value) if spec.kind == "idents" else value
    return packb_aligned(["covis", SCHEMA_VERSION, msg.KIND.value, fields])


@pytest.mark.parametrize("kind", list(MessageKind), ids=lambda k: k.value)
def test_encode_is_byte_identical_to_msgpack(kind, rng):
    # Sizes across msgpack's int and bin header widths (fixint/uint8/16/32/64, bin8/16/32).
    for m in (0, 1, 7, 127, 128, 300, 3000):
        msg = random_message(kind, rng, m=m)
        for seq in (0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1):
            variant = dataclasses.replace(msg, seq=seq)
            assert encode(variant) == _packb_envelope(variant), (kind, m, seq)


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        encode({"agent": "a0"})


# --- rejections, each naming its field ----------------------------------------------------


def _envelope(msg):
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(env):
    return msgpack.packb(env, use_bin_type=True)


def _plan_env():
    wire, _ = _hand_made_plan()
    return msgpack.unpackb(wire, raw=False)


def _with(env, **fields):
    env[3].update(fields)
    return env


@pytest.mark.parametrize(
    ("mutate", "error", "field"),
    [
        (lambda e: e[:3], DecodeError, "envelope"),
        (lambda e: ["kovis", *e[1:]], DecodeError, "envelope"),
        (lambda e: [e[0], 1, *e[2:]], SchemaError, "schema"),  # the unpadded arrays of version 1
        (lambda e: [e[0], 2, *e[2:]], SchemaError, "schema"),  # plans without tracking_peak_m
        (lambda e: [e[0], 4, *e[2:]], SchemaError, "schema"),
        (lambda e: [e[0], "1", *e[2:]], SchemaError, "schema"),
        (lambda e: [e[0], True, *e[2:]], SchemaError, "schema"),
        (lambda e: [*e[:2], "teleport", e[3]], SchemaError, "type"),
        (lambda e: [*e[:2], "features", e[3]], SchemaError, "stamp_ns"),  # another type: its fields are missing
        (lambda e: [*e[:3], []], DecodeError, "fields"),
        (lambda e: (e[3].pop("gamma"), e)[1], SchemaError, "gamma"),
        (lambda e: (e[3].pop("tracking_peak_m"), e)[1], SchemaError, "tracking_peak_m"),
        (lambda e: _with(e, tracking_peak_m=-0.1), ValidationError, "tracking_peak_m"),
        (lambda e: _with(e, bogus=1), SchemaError, "'bogus'"),
        (lambda e: _with(e, seq=7.0), ValidationError, "seq"),
        (lambda e: _with(e, seq=True), ValidationError, "seq"),
        (lambda e: _with(e, seq=-1), ValidationError, "seq"),
        (lambda e: _with(e, seq=2**64 - 1), ValidationError, "seq"),
        (lambda e: _with(e, duration_s=2), ValidationError, "duration_s"),  # an int where a float is due
        (lambda e: _with(e, duration_s=float("nan")), ValidationError, "duration_s"),
        (lambda e: _with(e, agent="UAV/1"), ValidationError, "agent"),
        (lambda e: _with(e, agent=b"uav"), ValidationError, "agent"),
        (lambda e: _with(e, yaw_policy="spin"), ValidationError, "yaw_policy"),
        (lambda e: _with(e, yaw_policy=["hold"]), ValidationError, "yaw_policy"),
        (lambda e: _with(e, p0=["<f4", [3], b"", np.zeros(3, "<f4").tobytes()]), ValidationError, "p0"),  # no casts
        (lambda e: _with(e, p0=[">f8", [3], b"", np.zeros(3, ">f8").tobytes()]), ValidationError, "p0"),
        (lambda e: _with(e, p0=["<f8", [3], b"", b"\x00" * 23]), DecodeError, "p0"),
        (lambda e: _with(e, p0=["<f8", [4], b"", b"\x00" * 32]), ValidationError, "p0"),
        (lambda e: _with(e, p0=["<f8", [3, 1], b"", b"\x00" * 24]), ValidationError, "p0"),
        (lambda e: _with(e, p0=["<f8", [-3], b"", b""]), ValidationError, "p0"),
        (lambda e: _with(e, p0=["<f8", [3], b"", "not bytes"]), DecodeError, "p0"),
        (lambda e: _with(e, p0=["<f8", [3], b"\x00" * 24]), DecodeError, "p0"),  # version 1's [dtype, shape, data]
        (lambda e: _with(e, p0=_f8([0, 0, 0], pad=b"\x00" * 8)), DecodeError, "p0"),  # pads are at most 7 bytes
        (lambda e: _with(e, p0=_f8([0, 0, 0], pad=b"\x00\x01")), DecodeError, "p0"),  # and zero
        (lambda e: _with(e, p0=_f8([0, 0, 0], pad="  ")), DecodeError, "p0"),  # and a bin
        (lambda e: _with(e, p0=_f8([0, 0, 0], pad=None)), DecodeError, "p0"),
        (lambda e: _with(e, p0=["<f8", [3]]), DecodeError, "p0"),
        (lambda e: _with(e, p0=None), ValidationError, "p0"),
        (lambda e: _with(e, p0=_f8([0, np.inf, 0])), ValidationError, "p0"),
    ],
)
def test_bad_envelopes_are_refused_naming_the_field(mutate, error, field):
    with pytest.raises(error) as info:
        decode(_pack(mutate(_plan_env())))
    assert info.value.field == field
    assert isinstance(info.value, ProtocolError)


def test_map_arrays_must_agree_on_the_feature_count(rng):
    env = _envelope(random_message(MessageKind.FEATURES, rng, m=4, with_ids=True))
    env[3]["landmark_ids"] = ["<i8", [5], b"", np.arange(5, dtype="<i8").tobytes()]
    with pytest.raises(ValidationError) as info:
        decode(_pack(env))
    assert info.value.field == "landmark_ids" and "m=4" in str(info.value)


def test_non_rigid_transforms_and_asymmetric_covariances_are_refused(rng):
    env = _envelope(random_message(MessageKind.FEATURES, rng, m=3))
    env[3]["T_W_B"] = _f8(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(ValidationError, match="T_W_B"):
        decode(_pack(env))
    env = _envelope(random_message(MessageKind.FEATURES, rng, m=3))
    cov = np.tile(np.eye(3), (3, 1, 1))
    cov[1, 0, 2] = 0.5
    env[3]["point_cov_B"] = _f8(cov)
    with pytest.raises(ValidationError, match="point_cov_B"):
        decode(_pack(env))


def test_trailing_bytes_truncation_and_non_bytes_are_refused(rng):
    wire = encode(random_message(MessageKind.STATUS, rng))
    for bad in (wire + b"\x00", wire[:-1], wire[: len(wire) // 2], b""):
        with pytest.raises(DecodeError):
            decode(bad)
    with pytest.raises(DecodeError, match="payload"):
        decode("a string")  # type: ignore[arg-type]


def test_hostile_length_prefixes_do_not_allocate():
    for header in (b"\xc6", b"\xdb", b"\xdd", b"\xdf"):  # bin32, str32, array32, map32
        with pytest.raises(DecodeError):
            decode(header + struct.pack(">I", 2**32 - 1) + b"\x00" * 8)
    with pytest.raises(DecodeError, match="nesting"):
        decode(b"\x91" * 100_000 + b"\xc0")
    with pytest.raises(DecodeError):
        decode(b"\xd6\xff\x00\x00\x00\x00")  # a msgpack timestamp: extension types are refused


# --- limits ---------------------------------------------------------------------------------


def test_too_many_features_is_a_limit_error(rng):
    wire = encode(random_message(MessageKind.FEATURES, rng, m=11))
    assert decode(wire, DecodeLimits(max_features=11)).feature_count == 11
    with pytest.raises(LimitError) as info:
        decode(wire, DecodeLimits(max_features=10))
    assert info.value.field == "descriptors"


def test_too_many_bytes_is_a_limit_error_before_unpacking(rng):
    wire = encode(random_message(MessageKind.VIO, rng, m=20))
    with pytest.raises(LimitError, match="payload"):
        decode(wire, DecodeLimits(max_bytes=len(wire) - 1))
    with pytest.raises(LimitError):  # garbage too: the size is checked before msgpack sees it
        decode(b"\xff" * 1001, DecodeLimits(max_bytes=1000))
    assert decode(wire, DecodeLimits(max_bytes=len(wire))) is not None


def test_default_limits_accept_50000_features_and_refuse_one_more(rng):
    msg = random_message(MessageKind.FEATURES, rng, m=50_000)
    assert len(encode(msg)) <= DecodeLimits().max_bytes
    assert decode(encode(msg)).feature_count == 50_000
    env = _envelope(random_message(MessageKind.FEATURES, rng, m=0, with_ids=False))
    for name, row in (("descriptors", 32), ("points_B", 24), ("point_cov_B", 72)):
        dtype, shape, _, _ = env[3][name]
        env[3][name] = [dtype, [50_001, *shape[1:]], b"", b"\x00" * (50_001 * row)]
    with pytest.raises(LimitError, match="max_features"):
        decode(_pack(env))


def test_image_agent_and_counter_limits(rng):
    depth = encode(random_message(MessageKind.DEPTH, rng, image_hw=(10, 10)))
    with pytest.raises(LimitError, match="max_pixels"):
        decode(depth, DecodeLimits(max_pixels=99))
    truth = dataclasses.replace(random_message(MessageKind.TRUTH, rng), agents=("a", "b", "c"),
                                T_W_B=np.tile(np.eye(4), (3, 1, 1)), v_W=np.zeros((3, 3)))
    with pytest.raises(LimitError, match="max_agents"):
        decode(encode(truth), DecodeLimits(max_agents=2))
    status = dataclasses.replace(random_message(MessageKind.STATUS, rng), counters={f"c{i}": i for i in range(5)})
    with pytest.raises(LimitError, match="max_counters"):
        decode(encode(status), DecodeLimits(max_counters=4))


def test_decode_limits_are_a_validated_config():
    limits = config_from_dict(DecodeLimits, {"max_features": 1000, "max_bytes": 1 << 20})
    assert limits.max_features == 1000 and limits.max_pixels == DecodeLimits().max_pixels
    with pytest.raises(ConfigError, match="max_features"):
        DecodeLimits(max_features=0)
    with pytest.raises(ConfigError, match="max_bytes"):
        config_from_dict(DecodeLimits, {"max_bytes": 2**40})
