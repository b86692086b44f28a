"""Value checks of message arrays: finite values, rigid transforms, covariances.

Every received map runs these checks, so they are on the latency path of every message: a
1,000-feature map holds 3,000 point coordinates and 9,000 covariance entries, a 10,000-feature
one ten times as many. Each check is one compiled pass over the array
(:mod:`protocol.wire_kernels`) that gathers every statistic the decision needs, instead of a
chain of numpy calls that each allocate a temporary and walk the data again. The plain numpy
functions ``reference_*`` are their twins: the definition the kernels must equal (tests
compare them on hostile arrays) and the path that runs where numba is missing.

The decisions (identical in both paths):

* **finite**: no NaN or infinity anywhere. The kernel sums ``x * 0`` over the array, which is
  a signed zero for finite ``x`` and NaN for an infinity or a NaN, so the sum is zero exactly
  when every entry is finite (no overflow, no comparisons in the loop).
* **rigid** ``(..., 4, 4)``: finite; last row ``[0, 0, 0, 1]`` within ``1e-9``; no rotation
  entry above 2 in magnitude (which no near-rotation has; it keeps hostile 1e308 entries from
  overflowing into a NaN error that compares as small); the rotation block orthonormal,
  ``max |R^T R - I| <= 1e-6``, with ``|det R - 1| <= 1e-6``. The kernel
  takes the determinant by cofactors and the reference by LU (numpy), which agree to rounding
  (~1e-16), far inside the tolerance.
* **covariance** ``(..., n, n)``: finite; symmetric, ``max_{i<j} |C_ij - C_ji| <= 1e-6 s``;
  no variance below ``-1e-12 s``; with the scale ``s = 1 + max |C|`` over the whole stack (the
  same arithmetic as the reference, so the same bits).

Each function returns ``None`` for a good array, else the problem as a short text (the
caller names the field). Message arrays (read-only, C-contiguous) go to the kernels as they
are; others are viewed or copied to that form first. Non-native or other dtypes take the
numpy path.
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency, but the numpy twins keep covis usable without it.
    from protocol import wire_kernels as _k

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _k = None
    HAVE_NUMBA = False

# The same thresholds as the kernels (protocol.wire_kernels); repeated here for the numpy twins.
ENTRY_BOUND = 2.0
ROTATION_TOLERANCE = 1e-6
LAST_ROW_TOLERANCE = 1e-9
SYMMETRY_TOLERANCE = 1e-6
VARIANCE_TOLERANCE = 1e-12

NOT_FINITE = "contains NaN or infinite values"
BAD_LAST_ROW = "last row of a transform must be [0, 0, 0, 1]"
NEGATIVE_VARIANCE = "covariance has a negative variance"

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)


def _not_rotation(err: float) -> str:
    return f"rotation is not orthonormal with det +1 (error {err:.2e})"


def _entry_too_large(rmax: float) -> str:
    return f"rotation is not orthonormal (an entry of {rmax:.2e})"


def _asymmetric(asym: float) -> str:
    return f"covariance is not symmetric (asymmetry {asym:.2e})"


# --- public checks ----------------------------------------------------------------------


def _flat(a: np.ndarray) -> np.ndarray:
    """``a`` as a read-only C-contiguous vector (a view when ``a`` is C-contiguous)."""
    flat = a.reshape(-1)
    if not flat.flags.c_contiguous:
        flat = np.ascontiguousarray(flat)
    if flat.flags.writeable:
        flat = flat.view()
        flat.flags.writeable = False
    return flat


def finite_problem(a: np.ndarray) -> str | None:
    """``None`` if every entry of the float array ``a`` is finite, else the problem."""
    if HAVE_NUMBA and a.dtype.kind == "f" and a.dtype.itemsize in (4, 8) and a.dtype.isnative:
        return None if _k.finite_kernel(_flat(a)) else NOT_FINITE
    return reference_finite_problem(a)


def rigid_problem(T: np.ndarray) -> str | None:
    """``None`` if ``T (..., 4, 4)`` float64 holds finite rigid transforms, else the problem."""
    if not HAVE_NUMBA or T.dtype != np.float64 or not T.dtype.isnative:
        return reference_rigid_problem(T)
    if T.size == 0:
        return None
    bad, row_err, rmax, orth_err, det_err = _k.rigid_kernel(_flat(T))
    if bad != 0.0:  # NaN: some entry is not finite
        return NOT_FINITE
    if row_err > LAST_ROW_TOLERANCE:
        return BAD_LAST_ROW
    if rmax > ENTRY_BOUND:
        return _entry_too_large(rmax)
    if orth_err > ROTATION_TOLERANCE or det_err > ROTATION_TOLERANCE:
        return _not_rotation(orth_err)
    return None


def covariance_problem(C: np.ndarray) -> str | None:
    """``None`` if ``C (..., n, n)`` float64 holds finite symmetric covariances, else the problem."""
    if not HAVE_NUMBA or C.dtype != np.float64 or not C.dtype.isnative:
        return reference_covariance_problem(C)
    if C.size == 0:
        return None
    bad, amax, asym, dmin = _k.covariance_kernel(_flat(C), C.shape[-1])
    if bad != 0.0:
        return NOT_FINITE
    scale = 1.0 + amax
    if asym > SYMMETRY_TOLERANCE * scale:
        return _asymmetric(asym)
    if dmin < -VARIANCE_TOLERANCE * scale:
        return NEGATIVE_VARIANCE
    return None


# --- numpy twins (the definitions) ------------------------------------------------------


def reference_finite_problem(a: np.ndarray) -> str | None:
    """The plain numpy definition of :func:`finite_problem`."""
    return None if np.isfinite(a).all() else NOT_FINITE


def reference_rigid_problem(T: np.ndarray) -> str | None:
    """The plain numpy definition of :func:`rigid_problem`."""
    if not np.isfinite(T).all():
        return NOT_FINITE
    if T.size == 0:
        return None
    if np.abs(T[..., 3, :] - _LAST_ROW).max() > LAST_ROW_TOLERANCE:
        return BAD_LAST_ROW
    R = T[..., :3, :3]
    rmax = float(np.abs(R).max())
    if rmax > ENTRY_BOUND:
        return _entry_too_large(rmax)
    err = float(np.abs(R.swapaxes(-1, -2) @ R - _EYE3).max())
    if err > ROTATION_TOLERANCE or np.abs(np.linalg.det(R) - 1.0).max() > ROTATION_TOLERANCE:
        return _not_rotation(err)
    return None


def reference_covariance_problem(C: np.ndarray) -> str | None:
    """The plain numpy definition of :func:`covariance_problem`."""
    if not np.isfinite(C).all():
        return NOT_FINITE
    if C.size == 0:
        return None
    rows, cols = np.triu_indices(C.shape[-1], 1)
    with np.errstate(all="ignore"):  # a difference of two 1e308 entries is inf: a rejection
        asym = float(np.abs(C[..., rows, cols] - C[..., cols, rows]).max(initial=0.0))
    scale = 1.0 + float(np.abs(C).max())
    if asym > SYMMETRY_TOLERANCE * scale:
        return _asymmetric(asym)
    if C.diagonal(0, -2, -1).min() < -VARIANCE_TOLERANCE * scale:
        return NEGATIVE_VARIANCE
    return None


def warm_up() -> None:
    """Run every kernel once (they are compiled or loaded at import; this checks they work)."""
    finite_problem(np.zeros(5))
    finite_problem(np.zeros(5, np.float32))
    rigid_problem(np.eye(4))
    covariance_problem(np.eye(3)[None])
    covariance_problem(np.eye(6))
