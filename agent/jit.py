"""The numba switch shared by the planner's compiled kernels.

numba is a dependency, but every kernel keeps a pure-Python/numpy path so that the planner is
usable without it (slowly). All kernels compile with the same options: no fast-math (their
floating-point results must match the numpy references: visibility decisions exactly, sums to
1e-15), numpy's error model (a division is a plain division, without a zero check that would
stop vectorisation), cached on disk.
"""

from __future__ import annotations

try:
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    HAVE_NUMBA = False


def jit(**kwargs):
    """``numba.njit`` with the kernel's options (no fast-math; numpy's error model so that a
    division is a plain division without a zero check), or the identity without numba."""
    if not HAVE_NUMBA:  # pragma: no cover
        return lambda f: f
    return numba.njit(cache=True, error_model="numpy", **kwargs)
