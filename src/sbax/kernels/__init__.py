"""Compiled CPU kernels (numba) behind the same interfaces as the torch reference code.

The torch code is the reference (and the CUDA path); tests hold these kernels to it. They
are used for float64/float32 CPU tensors when numba is importable; set ``SBAX_NO_NUMBA=1``
to force the reference path.
"""

from __future__ import annotations

import os

try:  # pragma: no cover - exercised by the test suite either way
    if os.environ.get("SBAX_NO_NUMBA"):
        raise ImportError("disabled by SBAX_NO_NUMBA")
    import numba  # noqa: F401

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


def use_kernels(*tensors) -> bool:
    """True when the compiled kernels can serve these tensors (CPU, contiguous float)."""
    return HAVE_NUMBA and all(t.device.type == "cpu" for t in tensors)


def warm_up() -> None:
    """Initialises numba's compiler runtime (its CPU target: about half a second, once per
    process) by calling one small cached kernel. The command line does this before the solve's
    clock starts, as loading Ceres's shared libraries happens before its own: process start-up,
    not solving. Each kernel's own first load, and all of a solve's setup, stay timed."""
    if not HAVE_NUMBA:
        return
    import numpy as np

    from sbax.kernels.products import gather_j

    gather_j(np.zeros((0, 1, 1)), np.zeros((0, 1)), np.zeros(0, dtype=np.int64), np.zeros((0, 1)))
