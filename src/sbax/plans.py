"""Method plans (the preprocessor): what a solve runs, decided before it runs.

:func:`make_executor` picks where independent sub-problems run: the local threads of
:mod:`sbax.execution`, or Ray (:mod:`sbax.distributed`, imported only when asked for).
"""

from __future__ import annotations

from sbax.execution import (
    DEFAULT_START_TIMEOUT_S,
    DEFAULT_TASK_TIMEOUT_S,
    Executor,
    ExecutorType,
    LocalExecutor,
)


def make_executor(kind: ExecutorType | str = ExecutorType.LOCAL, *, num_workers: int = 1, address: str | None = None,
                  start_timeout_s: float = DEFAULT_START_TIMEOUT_S,
                  task_timeout_s: float | None = DEFAULT_TASK_TIMEOUT_S) -> Executor:
    """The executor of that kind; ``ray`` needs the ``ray`` package (imported only here). The
    timeouts bound Ray's start and its waits for results (see :mod:`sbax.distributed.runtime`)."""
    kind = ExecutorType(kind)
    if kind == ExecutorType.LOCAL:
        return LocalExecutor(num_workers)
    try:
        from sbax.distributed import RayExecutor
    except ImportError as exc:  # ray missing, or the distributed module not importable
        raise RuntimeError(f"--executor ray needs the 'ray' package (pip install 'ray[default]'): {exc}") from exc
    return RayExecutor(num_workers=num_workers, address=address, start_timeout_s=start_timeout_s,
                       task_timeout_s=task_timeout_s)
