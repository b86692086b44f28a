"""Compiled (numba) kernels of the wire path: array value checks and the envelope scanner.

Two users:

* :mod:`protocol.array_checks` calls the three check kernels (finite values, rigid transforms,
  covariances) for every message that is constructed or decoded;
* :mod:`protocol.wire_fast` calls :func:`scan_envelope`, which parses a canonical covis
  envelope (exactly what :func:`protocol.codec.encode` writes) and runs the same checks on
  each array where it lies in the payload (aligned by the encoder's pads), in one call.

The statistics of every check are computed by the helpers below, shared by both users, so the
two decide identically. All kernels live in this one file on purpose: numba's disk cache
notices a change of a kernel's own file only, and a helper in another file could otherwise
leave a stale compiled caller behind.

No fast-math (IEEE arithmetic in the written order; the finiteness sums rely on it), no
Python objects, explicit signatures: the kernels compile (or load from numba's disk cache)
at import, never inside a subscriber's first message. Arrays reach the kernels read-only and
C-contiguous.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from numba import types
from numba.np.unsafe.ndarray import to_fixed_tuple

# A rotation's entries are at most 1 in magnitude; one above 2 fails orthonormality for sure
# (a column norm >= 2), and bounding them first keeps R^T R and det R free of overflow.
ENTRY_BOUND = 2.0
ROTATION_TOLERANCE = 1e-6
LAST_ROW_TOLERANCE = 1e-9
SYMMETRY_TOLERANCE = 1e-6  # relative to 1 + max |C|
VARIANCE_TOLERANCE = 1e-12  # relative to 1 + max |C|

_jit = functools.partial(numba.njit, cache=True, error_model="numpy", nogil=True)
_inline = functools.partial(numba.njit, inline="always", error_model="numpy")

# Message arrays are read-only, which numba types apart from writable ones.
F8 = types.Array(types.float64, 1, "C", readonly=True)
F4 = types.Array(types.float32, 1, "C", readonly=True)
U8 = types.Array(types.uint8, 1, "C", readonly=True)

# Binary max/min only: numba's many-argument max is several times slower in these loops.


@_inline
def finite_sum(x):  # pragma: no cover - compiled
    """Sum of ``x * 0`` over a vector: a signed zero iff every entry is finite, else NaN.

    Eight independent partial sums: no branch, no overflow, and the loop runs at memory speed.
    """
    n = x.size
    q = n // 8
    z0 = z1 = z2 = z3 = z4 = z5 = z6 = z7 = 0.0
    for i in range(q):
        k = 8 * i
        z0 += x[k] * 0.0
        z1 += x[k + 1] * 0.0
        z2 += x[k + 2] * 0.0
        z3 += x[k + 3] * 0.0
        z4 += x[k + 4] * 0.0
        z5 += x[k + 5] * 0.0
        z6 += x[k + 6] * 0.0
        z7 += x[k + 7] * 0.0
    z = ((z0 + z1) + (z2 + z3)) + ((z4 + z5) + (z6 + z7))
    for k in range(8 * q, n):
        z += x[k] * 0.0
    return z


@_inline
def rigid_stats(t):  # pragma: no cover - compiled
    """(non-finite flag, max last-row error, max |R_ij|, max |R^T R - I|, max |det R - 1|) over the
    4x4 blocks of a flat vector; the last two only over blocks with entries of at most 2."""
    bad = 0.0
    row_err = rmax = orth_err = det_err = 0.0
    for blk in range(t.size // 16):
        b = 16 * blk
        block_max = 0.0
        for k in range(16):
            bad += t[b + k] * 0.0
        for i in range(3):
            for j in range(3):
                block_max = max(block_max, abs(t[b + 4 * i + j]))
        row_err = max(max(row_err, max(abs(t[b + 12]), abs(t[b + 13]))), max(abs(t[b + 14]), abs(t[b + 15] - 1.0)))
        rmax = max(rmax, block_max)
        if not block_max <= ENTRY_BOUND:
            continue
        for i in range(3):
            for j in range(3):
                g = t[b + i] * t[b + j] + t[b + 4 + i] * t[b + 4 + j] + t[b + 8 + i] * t[b + 8 + j]
                orth_err = max(orth_err, abs(g - (1.0 if i == j else 0.0)))
        r00, r01, r02 = t[b], t[b + 1], t[b + 2]
        r10, r11, r12 = t[b + 4], t[b + 5], t[b + 6]
        r20, r21, r22 = t[b + 8], t[b + 9], t[b + 10]
        det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
        det_err = max(det_err, abs(det - 1.0))
    return bad, row_err, rmax, orth_err, det_err


@_inline
def rigid_ok(t):  # pragma: no cover - compiled
    bad, row_err, rmax, orth_err, det_err = rigid_stats(t)
    return (bad == 0.0 and row_err <= LAST_ROW_TOLERANCE and rmax <= ENTRY_BOUND
            and orth_err <= ROTATION_TOLERANCE and det_err <= ROTATION_TOLERANCE)


@_inline
def covariance_stats(c, n):  # pragma: no cover - compiled
    """(non-finite flag, max |C|, max_{i<j} |C_ij - C_ji|, min_i C_ii) over the n x n blocks of a
    flat vector."""
    bad = amax = asym = 0.0
    dmin = np.inf
    if n == 3:  # feature covariances: the whole 3x3 block unrolled, one pass
        for blk in range(c.size // 9):
            b = 9 * blk
            c0, c1, c2, c3, c4 = c[b], c[b + 1], c[b + 2], c[b + 3], c[b + 4]
            c5, c6, c7, c8 = c[b + 5], c[b + 6], c[b + 7], c[b + 8]
            bad += (((c0 * 0.0) + (c1 * 0.0)) + ((c2 * 0.0) + (c3 * 0.0))) \
                + (((c4 * 0.0) + (c5 * 0.0)) + ((c6 * 0.0) + (c7 * 0.0))) + (c8 * 0.0)
            amax = max(amax, max(max(max(abs(c0), abs(c1)), max(abs(c2), abs(c3))),
                                 max(max(abs(c4), abs(c5)), max(max(abs(c6), abs(c7)), abs(c8)))))
            asym = max(asym, max(abs(c1 - c3), max(abs(c2 - c6), abs(c5 - c7))))
            dmin = min(dmin, min(c0, min(c4, c8)))
        return bad, amax, asym, dmin
    nn = n * n
    for blk in range(c.size // nn):
        b = nn * blk
        for i in range(n):
            dmin = min(dmin, c[b + i * (n + 1)])
            for j in range(n):
                v = c[b + i * n + j]
                bad += v * 0.0
                amax = max(amax, abs(v))
                if j > i:
                    asym = max(asym, abs(v - c[b + j * n + i]))
    return bad, amax, asym, dmin


@_inline
def covariance_ok(c, n):  # pragma: no cover - compiled
    bad, amax, asym, dmin = covariance_stats(c, n)
    scale = 1.0 + amax
    return bad == 0.0 and asym <= SYMMETRY_TOLERANCE * scale and dmin >= -VARIANCE_TOLERANCE * scale


# --- the check kernels (protocol.array_checks) ------------------------------------------


@_jit([types.boolean(F8), types.boolean(F4)])
def finite_kernel(x):  # pragma: no cover - compiled
    return finite_sum(x) == 0.0


@_jit(types.UniTuple(types.float64, 5)(F8))
def rigid_kernel(t):  # pragma: no cover - compiled
    return rigid_stats(t)


@_jit(types.UniTuple(types.float64, 4)(F8, types.int64))
def covariance_kernel(c, n):  # pragma: no cover - compiled
    return covariance_stats(c, n)


# --- the envelope scanner (protocol.wire_fast) ------------------------------------------
#
# Field table, one int64 row per field in wire order (built by protocol.wire_fast):
#   [kind, key_offset, key_len, head_offset, head_len, ndim, dim0, dim1, dim2, dim3, itemsize, check, optional,
#    sign]   (sign of a float: 0 any, SIGN_POSITIVE > 0, SIGN_NON_NEGATIVE >= 0)
# ``key``: the packed field name; ``head``: the packed "[dtype, " of an array (0x94 + dtype str).
# Dimensions >= 0 are fixed sizes, -1 - s a shared symbol s (0 m, 1 h, 2 w, 3 n).
# Results: RESULT_COLUMNS int64 per field, flat (``ints[f * RESULT_COLUMNS + k]``): ident/enum (start,
# end) of the string in the payload; uint (value); array (offset of its data in the payload, or -1 for
# nil, then the dimensions); and ``floats[f]`` for a float field. They come back as tuples (boxed by
# numba's wrapper in C), so Python needs no result array, no tolist and no view per message.

KIND_IDENT, KIND_UINT, KIND_FLOAT, KIND_ENUM, KIND_ARRAY = 1, 2, 3, 4, 5
CHECK_NONE, CHECK_FINITE8, CHECK_FINITE4, CHECK_RIGID, CHECK_COVARIANCE = 0, 1, 2, 3, 4
SIGN_ANY, SIGN_POSITIVE, SIGN_NON_NEGATIVE = 0, 1, 2
TABLE_COLUMNS = 14
RESULT_COLUMNS = 5
MAX_FIELDS = 15  # the scanner expects a fixmap
RESULT_INTS = MAX_FIELDS * RESULT_COLUMNS
FALLBACK = 1  # anything the scanner does not accept goes to the general decoder


@_inline
def _str_span(buf, p):  # pragma: no cover - compiled
    """(start, length) of a fixstr or str8 at p, or (-1, 0)."""
    n = buf.size
    if p >= n:
        return -1, 0
    b = buf[p]
    if 0xA0 <= b <= 0xBF:
        start, length = p + 1, int(b) - 0xA0
    elif b == 0xD9 and p + 1 < n:
        start, length = p + 2, int(buf[p + 1])
    else:
        return -1, 0
    if start + length > n:
        return -1, 0
    return start, length


@_inline
def _uint(buf, p):  # pragma: no cover - compiled
    """(value, next position) of a non-negative msgpack int below 2**63 at p, or (-1, p)."""
    n = buf.size
    if p >= n:
        return -1, p
    b = buf[p]
    if b <= 0x7F:
        return int(b), p + 1
    if b < 0xCC or b > 0xCF:
        return -1, p
    width = 1 << (int(b) - 0xCC)  # uint8, uint16, uint32, uint64
    if p + 1 + width > n or (width == 8 and buf[p + 1] >= 0x80):
        return -1, p
    v = 0
    for i in range(width):
        v = (v << 8) | int(buf[p + 1 + i])
    return v, p + 1 + width


@_inline
def _equal(buf, p, blob, q, length):  # pragma: no cover - compiled
    if p + length > buf.size:
        return False
    for i in range(length):
        if buf[p + i] != blob[q + i]:
            return False
    return True


_TABLE = types.Array(types.int64, 2, "C", readonly=True)


@_inline
def _scan(buf, start, table, blob, res, fl, max_features, max_pixels):  # pragma: no cover - compiled
    """The body of :func:`scan_envelope`: 0 or FALLBACK, results written to ``res`` and ``fl``."""
    n = buf.size
    base = buf.ctypes.data  # the data of an array must be aligned in memory, not only in the payload
    dims = np.full(4, -1, np.int64)
    p = start
    for f in range(table.shape[0]):
        row = table[f]
        kind = row[0]
        r = f * RESULT_COLUMNS  # this field's results
        if not _equal(buf, p, blob, row[1], row[2]):  # the field name, in table order
            return FALLBACK
        p += row[2]
        if p >= n:
            return FALLBACK
        if kind == KIND_IDENT or kind == KIND_ENUM:
            s, length = _str_span(buf, p)
            if s < 0:
                return FALLBACK
            if kind == KIND_IDENT:
                if length < 1 or length > 64:
                    return FALLBACK
                for i in range(length):
                    c = buf[s + i]
                    if not ((0x61 <= c <= 0x7A) or (0x30 <= c <= 0x39) or c == 0x5F or c == 0x2D):
                        return FALLBACK
            res[r] = s
            res[r + 1] = s + length
            p = s + length
        elif kind == KIND_UINT:
            v, p = _uint(buf, p)
            if v < 0:
                return FALLBACK
            res[r] = v
        elif kind == KIND_FLOAT:
            if buf[p] != 0xCB or p + 9 > n:
                return FALLBACK
            bits = 0
            for i in range(8):
                bits = (bits << 8) | int(buf[p + 1 + i])  # wraps into the sign bit: the same 64 bits
            exponent = (bits >> 52) & 0x7FF
            if exponent == 0x7FF:  # infinity or NaN
                return FALLBACK
            if row[13] == SIGN_POSITIVE and bits <= 0:  # a finite double is > 0 iff its bits are > 0 as int64
                return FALLBACK
            if row[13] == SIGN_NON_NEGATIVE and bits < 0:  # -0.0 too (the general decoder judges it)
                return FALLBACK
            res[r] = bits
            fl[f] = res[r:r + 1].view(np.float64)[0]
            p += 9
        elif kind == KIND_ARRAY:
            if buf[p] == 0xC0:
                if row[12] == 0:
                    return FALLBACK
                res[r] = -1
                p += 1
                continue
            if not _equal(buf, p, blob, row[3], row[4]):  # 0x94 and the dtype string
                return FALLBACK
            p += row[4]
            ndim = row[5]
            if p >= n or buf[p] != 0x90 + ndim:
                return FALLBACK
            p += 1
            count = 1
            for a in range(ndim):
                d, p = _uint(buf, p)
                if d < 0 or d > n:  # more entries than payload bytes cannot match the data
                    return FALLBACK
                want = row[6 + a]
                if want >= 0:
                    if d != want:
                        return FALLBACK
                else:
                    sym = -1 - want
                    if dims[sym] < 0:
                        dims[sym] = d
                    elif dims[sym] != d:
                        return FALLBACK
                res[r + 1 + a] = d
                count *= d
                if count > n:
                    return FALLBACK
            nbytes = count * row[10]
            # The pad: a bin of 0-7 zero bytes that puts the data at a multiple of 8 bytes.
            if p + 1 >= n or buf[p] != 0xC4 or buf[p + 1] > 7:
                return FALLBACK
            pad = int(buf[p + 1])
            p += 2
            if p + pad > n:
                return FALLBACK
            for i in range(pad):
                if buf[p + i] != 0:
                    return FALLBACK
            p += pad
            if p >= n:
                return FALLBACK
            h = buf[p]
            if h == 0xC4:
                hl = 2
            elif h == 0xC5:
                hl = 3
            elif h == 0xC6:
                hl = 5
            else:
                return FALLBACK
            if p + hl > n:
                return FALLBACK
            length = 0
            for i in range(1, hl):
                length = (length << 8) | int(buf[p + i])
            p += hl
            if length != nbytes or p + length > n or (base + p) & 7:
                return FALLBACK
            o = p
            p += length
            check = row[11]
            if check == CHECK_FINITE8:
                if finite_sum(buf[o:o + length].view(np.float64)) != 0.0:
                    return FALLBACK
            elif check == CHECK_FINITE4:
                if finite_sum(buf[o:o + length].view(np.float32)) != 0.0:
                    return FALLBACK
            elif check == CHECK_RIGID:
                if not rigid_ok(buf[o:o + length].view(np.float64)):
                    return FALLBACK
            elif check == CHECK_COVARIANCE:
                if length and not covariance_ok(buf[o:o + length].view(np.float64), res[r + ndim]):
                    return FALLBACK
            res[r] = o
        else:
            return FALLBACK
    if p != n:  # trailing bytes
        return FALLBACK
    if dims[0] > max_features or (dims[1] >= 0 and dims[2] >= 0 and dims[1] * dims[2] > max_pixels):
        return FALLBACK
    return 0


@_jit(types.Tuple((types.int64, types.UniTuple(types.int64, RESULT_INTS), types.UniTuple(types.float64, MAX_FIELDS)))(
    U8, types.int64, _TABLE, U8, types.int64, types.int64))
def scan_envelope(buf, start, table, blob, max_features, max_pixels):  # pragma: no cover - compiled
    """Parse and check a canonical envelope in place: (0 or FALLBACK, ints, floats) (see above).

    Returns 0 when every field is present in table order, canonically encoded (each array's data
    8-byte aligned in memory, after its pad), within the limits and valid (ids, ranges, finite and
    positive floats, array checks), which the arrays pass where they lie in ``buf``: nothing is
    copied. Any other input returns FALLBACK, without saying why: the general decoder then accepts
    it (a valid but unusual encoding) or refuses it with the precise error.
    """
    res = np.zeros(RESULT_INTS, np.int64)
    fl = np.zeros(MAX_FIELDS, np.float64)
    status = _scan(buf, start, table, blob, res, fl, max_features, max_pixels)
    return status, to_fixed_tuple(res, RESULT_INTS), to_fixed_tuple(fl, MAX_FIELDS)
