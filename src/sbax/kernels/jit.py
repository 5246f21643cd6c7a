"""``njit``: numba's compiler with its on-disk cache wherever one can be written.

numba looks for a cache folder in this order: ``$NUMBA_CACHE_DIR``, ``__pycache__`` beside the
source (a checkout, a user's own install), then the per-user cache folder (``$XDG_CACHE_HOME/numba``
or ``~/.cache/numba``: a system-wide or read-only install). Where none of them can be written,
``numba.njit(cache=True)`` raises ``RuntimeError: cannot cache function …: no locator available``
as the module is imported. This decorator asks the same question first and, where the answer is
no, compiles the kernel in memory for this process instead, with one warning line for the process.

A cached kernel is keyed by its signature and by the CPU it was compiled for (numba's index holds
the target triple, CPU name and features), so a cache made on another CPU is not used: the kernel
is compiled again, at set-up by ``sbax warm-up`` (:mod:`sbax.kernels.warmup`), not inside a solve.
"""

from __future__ import annotations

import logging

import numba

log = logging.getLogger("sbax")

# OpenMP first: its static schedule gives every chunk of a parallel loop the same work on every
# run with the same thread count, so a solve repeats to the bit (TBB, numba's own first choice
# where it is installed, schedules dynamically). The work queue is the fallback numba always has.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

_warned = False


def cache_available(func) -> bool:
    """True when numba finds a writable cache folder for ``func``'s source file."""
    from numba.core.caching import FunctionCache

    try:
        FunctionCache(func)
    except RuntimeError:
        return False
    return True


def njit(**options):
    """``numba.njit(cache=True, nogil=True, **options)`` where a cache folder is writable, else without
    a cache. The kernels touch no Python object, so they release the GIL: sub-problems solved on
    several local worker threads (ddlm's ``--workers``) run their kernels at the same time."""
    options.setdefault("nogil", True)
    global _warned

    def decorate(func):
        global _warned
        cache = cache_available(func)
        if not cache and not _warned:
            _warned = True
            log.warning("no writable folder for numba's kernel cache (%s, $NUMBA_CACHE_DIR, the per-user cache): "
                        "kernels are compiled in memory for this process; "
                        "set NUMBA_CACHE_DIR to a writable folder to keep them",
                        func.__code__.co_filename)
        return numba.njit(cache=cache, **options)(func)

    return decorate


def concurrent_calls_safe() -> bool:
    """True when parallel kernels may be called from several Python threads at once: the GIL is
    released in them (``nogil``), and numba's OpenMP and TBB layers take concurrent launches; its
    work-queue layer (the fallback where neither is installed) aborts the process on one. The
    layer is chosen at the first parallel launch, so a tiny kernel is launched here if none was."""
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        _first_parallel_launch(2)
        layer = numba.threading_layer()
    return layer != "workqueue"


def _first_parallel_launch(n: int) -> int:
    return int(_prange_sum(n))


@njit(parallel=True)
def _prange_sum(n):
    total = 0
    for i in numba.prange(n):
        total += i
    return total
