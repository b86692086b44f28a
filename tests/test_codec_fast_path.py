"""The decoder's fast path (compiled scanner, trusted construction) against the reference path.

The reference is ``decode(data, full_validation=True)``: msgpack and the public constructor,
which repeats every check. The fast path must accept exactly what the reference accepts, build
the equal message, and refuse the rest with the reference's error (it hands every doubt to the
general path). Both are fed the fuzz corpus and hand-made canonical envelopes with one bad
value each; the compiled array checks are compared with their numpy definitions.
"""

from __future__ import annotations

import collections

import msgpack
import numpy as np
import pytest

from protocol import array_checks, wire_fast, wire_kernels
from protocol.codec import DecodeLimits, decode, encode
from protocol.errors import ProtocolError
from protocol.fuzzing import fuzz_inputs, packb_aligned, random_message, random_spd, random_transform, seed_corpus
from protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION, FeatureMap, MessageKind

LIMITS = DecodeLimits()


def outcome(data, limits=LIMITS, *, full_validation):
    try:
        return "ok", decode(data, limits, full_validation=full_validation)
    except ProtocolError as err:
        return type(err).__name__, str(err)


def scanner_accepts(data, limits=LIMITS) -> bool:
    return wire_fast.decode_canonical(data, limits.max_features, limits.max_pixels, limits.max_str_len) is not None


def assert_same(data, limits=LIMITS):
    fast, ref = outcome(data, limits, full_validation=False), outcome(data, limits, full_validation=True)
    assert fast[0] == ref[0], (fast, ref)
    if fast[0] == "ok":
        assert type(fast[1]) is type(ref[1]) and fast[1] == ref[1]
        assert encode(fast[1]) == encode(ref[1])  # bit-identical values (-0.0, subnormals, ...)
    else:
        assert fast[1] == ref[1]
        assert not scanner_accepts(data, limits)
    return fast[0]


def test_fast_and_reference_paths_agree_on_the_fuzz_corpus():
    rng = np.random.default_rng(99)
    corpus = seed_corpus(rng, per_kind=4, max_features=40)
    outcomes: collections.Counter[str] = collections.Counter()
    scanned = 0
    for data in [*corpus, *fuzz_inputs(rng, 6000, corpus)]:
        outcomes[assert_same(data)] += 1
        scanned += scanner_accepts(data)
    assert outcomes["ok"] > 100 and sum(outcomes.values()) - outcomes["ok"] > 4000, outcomes
    assert scanned > 100  # the fast path really decodes (the valid fuzz outputs are canonical)


def _canonical(kind, rng, **kw):
    msg = random_message(kind, rng, **kw)
    return msg, msgpack.unpackb(encode(msg), raw=False)


def _pack(env) -> bytes:
    """Packed with aligned pads, so that the scanner examines the edited envelope too."""
    return packb_aligned(env)


def _with_array(env, name, array):
    env[3][name] = [env[3][name][0], list(array.shape), b"", np.ascontiguousarray(array).tobytes()]
    return _pack(env)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e308, -0.0, 5e-324])
def test_one_value_in_a_map_array(rng, value):
    for name in ("points_B", "point_cov_B", "T_W_B", "pose_cov"):
        msg, env = _canonical(MessageKind.FEATURES, rng, m=7, with_ids=True)
        arr = getattr(msg, name).copy()
        arr.reshape(-1)[int(rng.integers(arr.size))] = value
        data = _with_array(env, name, arr)
        assert_same(data)


def test_rotations_near_the_tolerance(rng):
    for scale in (1e-8, 3e-7, 9e-7, 2e-6, 1e-4, 0.5, 1.5, 2.5, 1e10, 1e300):
        msg, env = _canonical(MessageKind.FEATURES, rng, m=2)
        T = msg.T_W_B.copy()
        T[int(rng.integers(3)), int(rng.integers(3))] += scale * rng.choice([-1, 1])
        assert_same(_with_array(env, "T_W_B", T))
        row = msg.T_W_B.copy()
        row[3, int(rng.integers(4))] += scale
        assert_same(_with_array(env, "T_W_B", row))
    mirror = random_transform(rng)
    mirror[:3, 0] *= -1  # orthonormal, det -1
    assert assert_same(_with_array(_canonical(MessageKind.FEATURES, rng, m=1)[1], "T_W_B", mirror)) != "ok"


def test_covariances_near_the_tolerances(rng):
    for asym in (0.0, 1e-9, 5e-7, 2e-6, 1e-3, 1e300):
        for var in (1e-3, 0.0, -1e-14, -1e-11, -1.0):
            msg, env = _canonical(MessageKind.FEATURES, rng, m=5)
            C = msg.point_cov_B.copy()
            k = int(rng.integers(5))
            C[k, 0, 1] += asym
            C[k, 2, 2] = var
            assert_same(_with_array(env, "point_cov_B", C))
            P = msg.pose_cov.copy()
            P[1, 4] += asym
            P[3, 3] = var
            assert_same(_with_array(env, "pose_cov", P))


def test_scalars_and_ids(rng):
    bad_values = {
        "agent": ["a0", "A0", "a0\n", "", "a" * 64, "a" * 65, "a/b", "é", "x-y_z9"],
        "seq": [0, 2**63 - 1, 2**63, 2**64 - 1, -1, True, 1.0],
        "duration_s": [1.5, 0.0, -0.0, -1.0, 5e-324, float("nan"), float("inf"), 3, True],
        "yaw_rad": [0.0, -0.0, -3.0, float("-inf"), 2],
        "tracking_peak_m": [0.0, -0.0, 0.25, 5e-324, -5e-324, -1.0, float("inf"), float("nan"), 1],
        "yaw_policy": ["hold", "velocity", "HOLD", "", 3, None],
    }
    for name, values in bad_values.items():
        for value in values:
            _, env = _canonical(MessageKind.TRAJECTORY, rng)
            env[3][name] = value
            assert_same(_pack(env))


def test_unusual_but_valid_encodings_take_the_general_path(rng):
    msg, env = _canonical(MessageKind.TRAJECTORY, rng)
    fields = env[3]
    reordered = ["covis", SCHEMA_VERSION, "trajectory", dict(reversed(list(fields.items())))]
    single = msgpack.packb(env, use_bin_type=True, use_single_float=True)  # float32 on the wire
    dtype, shape, pad, data = fields["p0"]
    misaligned_p0 = [dtype, shape, bytes((len(pad) + 1) % 8), data]
    unaligned = msgpack.packb(["covis", SCHEMA_VERSION, "trajectory", {**fields, "p0": misaligned_p0}])  # valid
    for data in (_pack(reordered), single, unaligned):
        assert not scanner_accepts(data)
        assert_same(data)
    assert decode(_pack(reordered)) == msg and decode(unaligned) == msg
    long_agent = _pack(["covis", SCHEMA_VERSION, "trajectory", {**fields, "agent": "q" * 40}])  # a str8 id
    assert scanner_accepts(long_agent) and assert_same(long_agent) == "ok"


def test_structure_errors_in_canonical_envelopes(rng):
    msg = random_message(MessageKind.FEATURES, rng, m=6, with_ids=True)
    wire = encode(msg)
    cases = [wire + b"\x00", wire[:-1], wire[:40]]
    shape_broken = msgpack.unpackb(wire, raw=False)
    shape_broken[3]["points_B"][1] = [7, 3]  # one more feature than the other arrays
    shape_broken[3]["points_B"][3] += b"\x00" * 24
    cases.append(_pack(shape_broken))
    nil = msgpack.unpackb(wire, raw=False)
    nil[3]["points_B"] = None
    cases.append(_pack(nil))
    for data in cases:
        assert assert_same(data) != "ok"
    optional = msgpack.unpackb(wire, raw=False)
    optional[3]["landmark_ids"] = None
    assert assert_same(_pack(optional)) == "ok"


def test_limits_hold_in_the_fast_path(rng):
    small = DecodeLimits(max_features=10, max_pixels=20)
    for m in (10, 11):
        assert_same(encode(random_message(MessageKind.FEATURES, rng, m=m)), small)
    for hw in ((4, 5), (3, 7)):
        assert_same(encode(random_message(MessageKind.DEPTH, rng, image_hw=hw)), small)
    short_strings = DecodeLimits(max_str_len=8)
    data = encode(random_message(MessageKind.TRAJECTORY, rng, agent="abcdefghij"))
    assert not scanner_accepts(data, short_strings) and assert_same(data, short_strings) != "ok"


def test_every_kind_the_scanner_takes_round_trips_through_it(rng):
    eligible = {layout.cls for layout in wire_fast._fast_layouts().values()}
    assert eligible == {MESSAGE_TYPES[k] for k in (MessageKind.VIO, MessageKind.DEPTH, MessageKind.FEATURES,
                                                   MessageKind.TRAJECTORY)}
    for kind in MessageKind:
        for _ in range(10):
            msg = random_message(kind, rng)
            data = encode(msg)
            assert scanner_accepts(data) == (type(msg) in eligible)
            assert decode(data) == msg


def test_large_maps_agree(rng):
    for m in (0, 1, 1000, 20_000):
        msg = random_message(MessageKind.FEATURES, rng, m=m, with_ids=bool(m % 2))
        data = encode(msg)
        assert scanner_accepts(data) and assert_same(data) == "ok"
        C = msg.point_cov_B.copy()
        if m:
            C[-1, 1, 0] += 1.0
            assert assert_same(_with_array(msgpack.unpackb(data, raw=False), "point_cov_B", C)) != "ok"


# --- the encoder ---------------------------------------------------------------------------


def _reference_encode(msg) -> bytes:
    """The envelope as plain msgpack.packb writes it (the documented format)."""
    fields = {}
    for name, spec in type(msg).specs().items():
        value = getattr(msg, name)
        if spec.kind == "array":
            fields[name] = None if value is None else [value.dtype.newbyteorder("<").str, list(value.shape), b"",
                                                       value.astype(value.dtype.newbyteorder("<")).tobytes()]
        elif spec.kind == "enum":
            fields[name] = value.value
        elif spec.kind == "idents":
            fields[name] = list(value)
        else:
            fields[name] = value
    return packb_aligned(["covis", SCHEMA_VERSION, msg.KIND.value, fields])


@pytest.mark.parametrize("kind", list(MessageKind), ids=lambda k: k.value)
def test_encode_writes_exactly_what_msgpack_writes(kind, rng):
    for m in (0, 3, 300):
        msg = random_message(kind, rng, m=m, image_hw=(1 + m // 10, 7))
        assert encode(msg) == _reference_encode(msg)
    if kind is MessageKind.FEATURES:  # bins of over 65535 bytes (bin32)
        big = random_message(kind, rng, m=3000)
        assert encode(big) == _reference_encode(big)


def test_encoding_a_non_contiguous_input_copies_it_at_construction(rng):
    T = np.asfortranarray(random_transform(rng))
    msg = FeatureMap(agent="a0", seq=1, stamp_ns=2, T_W_B=T, pose_cov=random_spd(rng, 6),
                     descriptors=np.zeros((2, 32), np.uint8), points_B=np.zeros((4, 3))[::2],
                     point_cov_B=np.tile(np.eye(3), (2, 1, 1)))
    assert msg.T_W_B.flags.c_contiguous and msg.points_B.flags.c_contiguous
    assert decode(encode(msg)) == msg and encode(msg) == _reference_encode(msg)


# --- the compiled array checks against their numpy definitions ----------------------------


def test_kernel_thresholds_equal_the_numpy_twins():
    for name in ("ENTRY_BOUND", "ROTATION_TOLERANCE", "LAST_ROW_TOLERANCE", "SYMMETRY_TOLERANCE",
                 "VARIANCE_TOLERANCE"):
        assert getattr(array_checks, name) == getattr(wire_kernels, name)


def _hostile_arrays(rng, shape, n=200):
    """Random arrays, some with one non-finite or huge entry, some scaled to 1e300 (overflow)."""
    for _ in range(n):
        base = rng.normal(size=shape) * 10.0 ** rng.integers(-3, 3)
        flat = base.reshape(-1)
        op = int(rng.integers(4))
        if op == 0 and flat.size:
            flat[int(rng.integers(flat.size))] = rng.choice([np.nan, np.inf, -np.inf, 1e308, -1e308])
        elif op == 1:
            flat *= 1e300
        yield base


def test_finite_check_equals_numpy(rng):
    for shape in ((0,), (1,), (7,), (1000, 3), (33, 3, 3)):
        for a in _hostile_arrays(rng, shape):
            assert array_checks.finite_problem(a) == array_checks.reference_finite_problem(a)
            with np.errstate(over="ignore"):
                b = a.astype(np.float32)
            assert array_checks.finite_problem(b) == array_checks.reference_finite_problem(b)


def test_covariance_check_equals_numpy(rng):
    for dim, n in ((3, 1), (3, 50), (6, None), (2, 4)):
        shape = (dim, dim) if n is None else (n, dim, dim)
        for a in _hostile_arrays(rng, shape):
            sym = random_spd(rng, dim, n)
            with np.errstate(invalid="ignore", over="ignore"):
                candidates = (a, sym, sym + 1e-7 * a, sym - np.abs(a) * np.eye(dim))
            for C in candidates:
                assert array_checks.covariance_problem(C) == array_checks.reference_covariance_problem(C)


def test_rigid_check_equals_numpy_away_from_the_threshold(rng):
    for n in (None, 1, 20):
        for a in _hostile_arrays(rng, (4, 4) if n is None else (n, 4, 4), 100):
            T = random_transform(rng, n)
            for cand in (a, T, T + 1e-3 * a, T + 1e-9 * a):
                got, want = array_checks.rigid_problem(cand), array_checks.reference_rigid_problem(cand)
                if want is not None and got is not None and want.startswith("rotation is not orthonormal with"):
                    # the error is printed; LU and cofactor determinants differ in the last bits
                    assert got[:30] == want[:30]
                else:
                    assert got == want


def test_empty_stacks_pass():
    assert array_checks.rigid_problem(np.zeros((0, 4, 4))) is None
    assert array_checks.covariance_problem(np.zeros((0, 3, 3))) is None
    assert array_checks.reference_rigid_problem(np.zeros((0, 4, 4))) is None


def test_hostile_big_rotations_are_refused_not_overflowed():
    T = np.eye(4)
    T[:3, :3] = [[1e308, 1e308, 0], [1e308, -1e308, 0], [0, 0, 1]]  # R^T R overflows to inf - inf = NaN
    for check in (array_checks.rigid_problem, array_checks.reference_rigid_problem):
        assert "not orthonormal" in check(T)


def test_without_numba_the_numpy_twins_decide_the_same(monkeypatch):
    rng = np.random.default_rng(123)
    corpus = seed_corpus(rng, per_kind=3, max_features=30)
    inputs = [*corpus, *fuzz_inputs(rng, 1500, corpus)]
    with_kernels = [outcome(data, full_validation=True) for data in inputs]
    monkeypatch.setattr(array_checks, "HAVE_NUMBA", False)
    monkeypatch.setattr(wire_fast, "_k", None)
    wire_fast._fast_layouts.cache_clear()
    try:
        assert wire_fast._fast_layouts() == {}
        for data, expected in zip(inputs, with_kernels, strict=True):
            for full in (True, False):
                got = outcome(data, full_validation=full)
                assert got == expected  # the same message, or the same error text
    finally:
        monkeypatch.undo()
        wire_fast._fast_layouts.cache_clear()
    assert wire_fast._fast_layouts()
