"""Executors: where independent sub-problems run.

The decomposition minimiser (and, in the distributed issue, STBA's cluster solves) hands an
executor a pure function and its tasks made of plain arrays (a list, or an iterable that builds
each task when asked); the executor returns the results in the order of the tasks.
:class:`LocalExecutor` runs them in threads of this process (torch, numba and CHOLMOD release
the GIL in their kernels), and takes a task from the iterable only when a worker is free: with
a generator of sub-problems, at most ``num_workers`` of them (and their Jacobians) are alive at
once, each dropped when its result is back. The Ray executor lives
in :mod:`sbax.distributed`, above this module; :func:`sbax.plans.make_executor` picks one of
the two, so the core never imports ray, and asking for it without ray installed is a clear error.

>>> with LocalExecutor(num_workers=2) as ex:
...     ex.map(abs, [-1, 2, -3])
[1, 2, 3]
"""

from __future__ import annotations

import functools
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from enum import StrEnum
from typing import Callable, Iterable, Protocol, TypeVar

T = TypeVar("T")
R = TypeVar("R")

#: Ray: seconds to reach the cluster and for its first worker to run a task (``--start-timeout``).
DEFAULT_START_TIMEOUT_S = 120.0
#: Ray: seconds a wait for results may pass with no task finished (``--task-timeout``).
DEFAULT_TASK_TIMEOUT_S = 3600.0


class ExecutorType(StrEnum):
    LOCAL = "local"
    RAY = "ray"


class Executor(Protocol):
    num_workers: int

    def map(self, fn: Callable[[T], R], tasks: Iterable[T]) -> list[R]: ...

    def close(self) -> None: ...


@functools.cache
def _threads_may_share_kernels() -> bool:
    """False where numba's work-queue layer runs the kernels (no OpenMP or TBB): two threads
    launching parallel kernels at once abort the process there, so the tasks run one by one."""
    from sbax.kernels.jit import concurrent_calls_safe

    safe = concurrent_calls_safe()
    if not safe:
        import logging

        logging.getLogger("sbax").warning("numba's work-queue threading layer takes no concurrent kernels: "
                                          "the local workers run their tasks one at a time")
    return safe


class LocalExecutor:
    """Threads in this process; ``num_workers = 1`` runs the tasks in order in the caller."""

    def __init__(self, num_workers: int = 1):
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        self.num_workers = int(num_workers)
        self._pool = ThreadPoolExecutor(self.num_workers) if self.num_workers > 1 else None

    def map(self, fn, tasks):
        pool = self._pool
        if pool is None or not _threads_may_share_kernels():
            return [fn(t) for t in tasks]
        results, pending, source = {}, {}, enumerate(tasks)

        def submit() -> None:
            for i, task in source:  # at most one: the next task, built only now
                pending[pool.submit(fn, task)] = i
                return

        for _ in range(self.num_workers):
            submit()
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                results[pending.pop(future)] = future.result()
                submit()
        return [results[i] for i in range(len(results))]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
