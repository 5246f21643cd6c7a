"""The local executor: results in task order, and tasks built only when a worker is free."""

from __future__ import annotations

import threading
import time

import pytest

from sbax.execution import LocalExecutor


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_tasks_are_built_when_a_worker_takes_them(workers):
    """With a generator of tasks at most ``workers`` are alive (built, not yet finished) at once,
    as a domain decomposition's sub-problems must be; the results keep the tasks' order."""
    lock = threading.Lock()
    alive, most = [0], [0]

    def tasks():
        for i in range(9):
            with lock:
                alive[0] += 1
                most[0] = max(most[0], alive[0])
            yield i

    def run(i):
        time.sleep(0.002 * (9 - i))  # later tasks finish first
        with lock:
            alive[0] -= 1
        return i * i

    with LocalExecutor(workers) as ex:
        assert ex.map(run, tasks()) == [i * i for i in range(9)]
        assert ex.map(run, []) == []
    assert most[0] <= workers and alive[0] == 0
    if workers > 1:
        assert most[0] == workers  # and the workers were all used


def test_a_task_error_reaches_the_caller():
    def run(i):
        if i == 2:
            raise ValueError("task 2")
        return i

    with LocalExecutor(2) as ex, pytest.raises(ValueError, match="task 2"):
        ex.map(run, iter(range(5)))


def test_workers_share_kernels_only_where_the_threading_layer_allows(monkeypatch):
    """The kernels release the GIL; under numba's work-queue layer (no OpenMP, no TBB) concurrent
    launches abort the process, so the local workers then run the tasks one by one, in the caller."""
    import sbax.execution as execution
    from sbax.kernels.jit import concurrent_calls_safe

    assert concurrent_calls_safe() == (__import__("numba").threading_layer() != "workqueue")
    monkeypatch.setattr(execution, "_threads_may_share_kernels", lambda: False)
    with LocalExecutor(num_workers=2) as ex:
        seen = ex.map(lambda _: threading.get_ident(), range(4))
    assert set(seen) == {threading.get_ident()}
