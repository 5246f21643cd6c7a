"""The Ray executor: independent tasks (DeepLM's sub-problems) as Ray tasks.

``map(fn, tasks)`` puts every task into the object store (``ray.put``; its tensors travel as
NumPy buffers, see :mod:`sbax.distributed.runtime`), submits one Ray task per entry that runs
``fn`` on it, and fetches the results in the order of the tasks. ``fn`` must be importable
(a module-level function such as :func:`sbax.decomposition.solve_subproblem`), so it travels
as a reference, not as pickled code. A worker that dies (killed, out of memory, its node lost)
is replaced by Ray and its task run again, up to ``max_retries`` times: the tasks are pure, so
the solve ends with the result it would have had. Results come back with writable arrays
(the object store's zero-copy views are copied).

Nothing waits for ever (:mod:`sbax.distributed.runtime`): the executor checks on start that a
worker runs a task within ``start_timeout_s``, ``map`` fails when ``task_timeout_s`` pass with
no task finished, and a worker that dies on every retry is one clear
:class:`~sbax.errors.ExecutionError`, not a hang.

>>> from sbax.distributed import RayExecutor           # doctest: +SKIP
>>> with RayExecutor(num_workers=2) as ex:              # doctest: +SKIP
...     ex.map(abs, [-1, 2, -3])
[1, 2, 3]
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sbax.distributed.runtime import (
    DEFAULT_START_TIMEOUT_S,
    DEFAULT_TASK_TIMEOUT_S,
    check_workers_start,
    cluster_cpus,
    connect,
    import_ray,
    register_torch,
    set_worker_threads,
    wait_results,
)
from sbax.memory import release_library_pages_once


def _writable(obj):
    """``obj`` with its read-only NumPy arrays (zero-copy views of the object store) copied;
    walks dataclasses, dicts, lists and tuples, the shapes results have."""
    if isinstance(obj, np.ndarray):
        return obj if obj.flags.writeable else obj.copy()
    if isinstance(obj, dict):
        return {k: _writable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_writable(v) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            new = _writable(value)
            if new is not value:
                object.__setattr__(obj, f.name, new)
    return obj


def _run_task(fn, task, num_threads: int):
    """The body of every Ray task (its process title reads ``ray::_run_task`` while it runs)."""
    register_torch()  # the result's tensors go back as NumPy buffers too
    set_worker_threads(num_threads)
    release_library_pages_once()  # the CUDA libraries' pages the worker's torch import mapped (sbax.memory)
    return fn(task)


class RayExecutor:
    """Runs tasks on a Ray cluster: the one at ``address``, or a local Ray with ``num_workers`` CPUs.

    ``num_workers`` is the number of tasks that run at once: with ``address`` it is the
    cluster's CPUs. ``close()`` disconnects (and stops the local Ray) only when this executor
    connected; a process already connected to Ray keeps its connection. ``start_timeout_s``
    bounds the start (a cluster that does not answer, workers that do not start);
    ``task_timeout_s`` (None: no limit) how long ``map`` waits with no task finished.
    """

    def __init__(self, num_workers: int = 1, address: str | None = None, *, cpus_per_task: int = 1,
                 max_retries: int = 3, object_store_memory: int | None = None,
                 start_timeout_s: float = DEFAULT_START_TIMEOUT_S,
                 task_timeout_s: float | None = DEFAULT_TASK_TIMEOUT_S):
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        if cpus_per_task < 1:
            raise ValueError(f"cpus_per_task must be >= 1, got {cpus_per_task}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if not start_timeout_s > 0:
            raise ValueError(f"start_timeout_s must be > 0, got {start_timeout_s}")
        if task_timeout_s is not None and not task_timeout_s > 0:
            raise ValueError(f"task_timeout_s must be > 0 or None, got {task_timeout_s}")
        self.ray = import_ray()
        self.address = address
        self.start_timeout_s = float(start_timeout_s)
        self.task_timeout_s = None if task_timeout_s is None else float(task_timeout_s)
        self._owns_connection = connect(address, num_cpus=num_workers * cpus_per_task,
                                        object_store_memory=object_store_memory, start_timeout_s=self.start_timeout_s)
        try:
            register_torch()
            self.cpus_per_task = int(cpus_per_task)
            self.num_workers = max(1, cluster_cpus() // self.cpus_per_task)
            self.max_retries = int(max_retries)
            self._remote = self.ray.remote(num_cpus=self.cpus_per_task, max_retries=self.max_retries)(_run_task)
            check_workers_start(start_timeout_s=self.start_timeout_s, cpus_per_task=self.cpus_per_task)
        except BaseException:
            self.close()
            raise

    def map(self, fn, tasks):
        if self.ray is None:
            raise RuntimeError("the executor is closed")
        refs = [self._remote.remote(fn, self.ray.put(task), self.cpus_per_task) for task in tasks]
        name = getattr(fn, "__qualname__", None) or type(fn).__name__
        results = wait_results(refs, what=f"--executor ray: a task of {name}", task_timeout_s=self.task_timeout_s,
                               retries=self.max_retries)
        return [_writable(r) for r in results]

    def close(self) -> None:
        if self.ray is not None and self._owns_connection and self.ray.is_initialized():
            self.ray.shutdown()
        self._owns_connection = False
        self.ray = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
