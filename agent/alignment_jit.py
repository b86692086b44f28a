"""Compiled-kernel support for the alignment pipeline: the backend choice, ``jit`` and popcount.

The alignment runs at 10 Hz in every agent on all the maps it holds, so its per-pair and
per-iteration work is compiled with numba (matching, RANSAC scoring, the solver's
linearisation and Schur reduction). Every kernel has a plain numpy twin, the reference that
the tests compare it with, which also runs where numba is unavailable.

Kernels are compiled without fast-math (IEEE arithmetic, no reassociation, no FMA
contraction), single-threaded and cached on disk (``cache=True``), so a kernel gives the same
bits in every process on a machine. The first call in a fresh environment compiles (seconds);
:func:`agent.alignment.warm_up` does that ahead of time.
"""

from __future__ import annotations

import enum

try:  # numba is a dependency, but the numpy path keeps alignment usable without it.
    import numba
    from numba import types
    from numba.extending import intrinsic

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None
    HAVE_NUMBA = False


class Backend(enum.Enum):
    """Which implementation of the alignment's inner loops runs."""

    COMPILED = "compiled"  # numba kernels (the numpy path where numba is missing)
    NUMPY = "numpy"  # the numpy reference


def use_kernels(backend: Backend) -> bool:
    """Whether ``backend`` runs the compiled kernels here."""
    return backend is Backend.COMPILED and HAVE_NUMBA


def jit(**kwargs):
    """``numba.njit`` with the alignment kernels' options, or the identity without numba.

    ``error_model="numpy"``: a division is a plain IEEE division (no zero check, no exception),
    as in numpy; no ``fastmath``, so rounding is exactly that of the written expression order.
    """
    if not HAVE_NUMBA:  # pragma: no cover
        return lambda f: f
    return numba.njit(cache=True, error_model="numpy", nogil=True, **kwargs)


if HAVE_NUMBA:

    @intrinsic
    def popcount64(typingctx, x):
        """Number of set bits of a ``uint64`` (LLVM ``ctpop``: one ``popcnt`` instruction on x86-64)."""
        if x != types.uint64:
            return None
        sig = types.int64(types.uint64)

        def codegen(context, builder, signature, args):
            return builder.ctpop(args[0])

        return sig, codegen

else:  # pragma: no cover

    def popcount64(x):
        return int(x).bit_count()
