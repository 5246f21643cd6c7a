"""Joining or starting Ray, and moving torch tensors through its object store as NumPy arrays.

:func:`connect` joins the cluster at ``address`` (``HOST:PORT`` of a ``ray start --head``) or,
without an address, starts a Ray of this process only (``address="local"``: never a cluster
some other program started on this machine), bound to 127.0.0.1, without the dashboard and
without usage statistics. It tells the caller whether it started the connection, so that the
caller shuts down only what it started.

Nothing waits forever. Joining a cluster first checks that its address answers (within
``start_timeout_s``); a local Ray does not hold the driver's start until its first workers
have registered (``RAY_prestart_worker_first_driver=0``: with Ray's default, workers that die at
start block ``ray.init`` in native code for good). :func:`check_workers_start` then runs one
empty task, so that workers that cannot start (they die at start, or no node has the CPUs a
task asks for) are an :class:`~sbax.errors.ExecutionError` after ``start_timeout_s``, and
:func:`wait_results` is ``ray.get`` with a time limit per task and a clear error for a worker,
actor or node that died.

Torch tensors are registered with Ray's serialiser as ``(ndarray, device)`` pairs: the bytes
go through the object store as a NumPy buffer (shared, not copied, between the processes of a
node) instead of ``torch.save``'s pickled storage; the receiving side copies the buffer into a
fresh, writable tensor. Each process that sends tensors registers them (:func:`register_torch`;
the executor and the shard actors call it).
"""

from __future__ import annotations

import logging
import os
import socket
import time

import numpy as np
import torch

from sbax.errors import ExecutionError
from sbax.execution import DEFAULT_START_TIMEOUT_S, DEFAULT_TASK_TIMEOUT_S

log = logging.getLogger(__name__)

#: Set for every Ray this package starts, and for its workers (they inherit the environment).
RAY_ENVIRONMENT = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0",
                   "RAY_prestart_worker_first_driver": "0"}


def import_ray():
    """``ray``, or a RuntimeError that says how to install it. Sets :data:`RAY_ENVIRONMENT` first
    (where not set): Ray reads it when imported, and with it a "127.0.0.1" address stays the
    loopback address instead of becoming the machine's public one."""
    for key, value in RAY_ENVIRONMENT.items():
        os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--executor ray needs the 'ray' package: "
                           "pip install 'sbax[ray]' (or pip install ray)") from exc
    # Imported before the variable was set (by the caller): Ray's constant already holds the
    # default, which would turn 127.0.0.1 into the machine's address. Keep the variable's meaning.
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") == "0" and getattr(constants, "ENABLE_RAY_CLUSTER", False):
        constants.ENABLE_RAY_CLUSTER = False
    return ray


def _tensor_to_numpy(t: torch.Tensor):
    return t.detach().to("cpu").contiguous().numpy(), str(t.device)


def _numpy_to_tensor(state) -> torch.Tensor:
    array, device = state
    t = torch.from_numpy(np.array(array, copy=True))  # writable: the object-store buffer is read-only
    if device != "cpu" and torch.device(device).type == "cuda" and torch.cuda.is_available():
        t = t.to(device)
    return t


def register_torch() -> None:
    """Registers the tensor serialiser in this process's Ray serialisation context."""
    ray = import_ray()
    ray.util.register_serializer(torch.Tensor, serializer=_tensor_to_numpy, deserializer=_numpy_to_tensor)


def _check_reachable(address: str, timeout_s: float) -> None:
    """An ExecutionError unless ``HOST:PORT`` accepts a TCP connection within ``timeout_s``
    (``ray.init`` retries an address that does not answer for ever)."""
    host, sep, port = address.rpartition(":")
    if address.startswith(("ray://", "auto")) or not sep or not port.isdigit():
        return  # Ray's own forms ("auto", the client's ray://): Ray checks them
    try:
        socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise ExecutionError(f"--address {address}: no Ray cluster answers there ({why}, --start-timeout "
                             f"{timeout_s:g} s); start one with 'ray start --head' or drop --address") from None


def connect(address: str | None = None, *, num_cpus: int | None = None, object_store_memory: int | None = None,
            start_timeout_s: float = DEFAULT_START_TIMEOUT_S) -> bool:
    """Joins the Ray at ``address`` or starts a local one; returns True when it started the
    connection here (the caller then calls ``ray.shutdown()`` when done), False when this process
    was already connected. A cluster that does not answer, or a Ray that fails to start, is an
    :class:`~sbax.errors.ExecutionError`."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    try:
        if address:
            _check_reachable(address, start_timeout_s)
            log.info("joining the Ray cluster at %s", address)
            ray.init(address=address, log_to_driver=False)
        else:
            log.info("starting a local Ray with %s CPUs", num_cpus)
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                     object_store_memory=object_store_memory, log_to_driver=False)
    except ExecutionError:
        raise
    except Exception as exc:  # ConnectionError, RuntimeError, ...: Ray's own words, on one line
        where = f"join the Ray cluster at {address}" if address else "start a local Ray"
        text = " ".join(str(exc).split())[:300]
        raise ExecutionError(f"--executor ray: could not {where} ({type(exc).__name__}: {text})") from exc
    register_torch()
    return True


def _logs_hint(ray) -> str:
    try:
        return f"; see the Ray logs in {ray._private.worker._global_node.get_logs_dir_path()}"
    except Exception:  # noqa: BLE001 - a hint only (another Ray version, a client connection)
        return ""


def _ray_failure(ray, exc: BaseException, what: str, retries: int = 0) -> ExecutionError | None:
    """The one-line error for Ray's own failures (a worker, actor or node that died, an object
    lost); None for an error raised by the task's code, which goes up as it is."""
    errors = ray.exceptions
    if isinstance(exc, errors.RayTaskError) or not isinstance(exc, errors.RayError):
        return None
    if isinstance(exc, errors.RayActorError):
        happened = "its Ray actor died"
    elif isinstance(exc, errors.WorkerCrashedError):
        happened = "its Ray worker died (killed, out of memory, or crashed)"
    elif isinstance(exc, getattr(errors, "OutOfMemoryError", ())):
        happened = "its Ray worker was killed: the node ran out of memory"
    elif isinstance(exc, getattr(errors, "NodeDiedError", ())):
        happened = "its Ray node died"
    elif isinstance(exc, errors.ObjectLostError):
        happened = "its data was lost from Ray's object store"
    else:
        happened = f"Ray failed ({type(exc).__name__})"
    first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
    again = f", also on its {retries} {'retry' if retries == 1 else 'retries'}" if retries else ""
    return ExecutionError(f"{what} failed: {happened}{again}" + (f" ({first[:200]})" if first else ""))


def wait_results(refs: list, *, what: str, task_timeout_s: float | None = DEFAULT_TASK_TIMEOUT_S,
                 retries: int = 0) -> list:
    """``ray.get(refs)`` that never waits for ever: an :class:`~sbax.errors.ExecutionError` when
    ``task_timeout_s`` seconds pass with no task of ``refs`` finished (so some task ran that long,
    or no worker runs them), or when Ray reports a worker, actor or node that died (after its
    ``retries``, said in the message). The unfinished tasks are cancelled; ``what`` names them."""
    ray = import_ray()
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=len(pending), timeout=task_timeout_s, fetch_local=False)
        if not done:
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - an actor task cannot be force-cancelled; it is killed on close
                    pass
            raise ExecutionError(f"{what}: {len(pending)} of {len(refs)} tasks did not finish within "
                                 f"{task_timeout_s:g} s (--task-timeout){_logs_hint(ray)}")
    try:
        return ray.get(list(refs))
    except Exception as exc:
        failure = _ray_failure(ray, exc, what, retries)
        if failure is None:
            raise
        raise failure from exc


def check_workers_start(*, start_timeout_s: float = DEFAULT_START_TIMEOUT_S, cpus_per_task: int = 1) -> None:
    """Runs one empty task of ``cpus_per_task`` CPUs (``ray::_start_check``) and waits at most
    ``start_timeout_s`` for it: workers that die at start, or a cluster without a node of
    ``cpus_per_task`` CPUs, are an ExecutionError."""
    ray = import_ray()
    started = time.perf_counter()
    ref = ray.remote(num_cpus=cpus_per_task, max_retries=0)(_start_check).remote()
    done, _ = ray.wait([ref], timeout=start_timeout_s, fetch_local=False)
    if not done:
        try:
            ray.cancel(ref, force=True)
        except Exception:  # noqa: BLE001
            pass
        most = max((float(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")), default=0.0)
        why = (f"no node has the {cpus_per_task} CPUs a task needs (the largest has {most:g})" if most < cpus_per_task
               else "their processes die at start or never register")
        raise ExecutionError(f"--executor ray: no Ray worker started within {start_timeout_s:g} s (--start-timeout): "
                             f"{why}{_logs_hint(ray)}")
    try:
        ray.get(ref)
    except Exception as exc:
        failure = _ray_failure(ray, exc, "--executor ray: the first task (a start-up check)")
        if failure is None:
            raise ExecutionError(f"--executor ray: a worker could not run sbax ({type(exc).__name__}: "
                                 f"{' '.join(str(exc).split())[:200]})") from exc
        raise failure from exc
    log.info("Ray workers answer (%.1f s)", time.perf_counter() - started)


def _start_check() -> bool:
    """The start-up check's task: importing sbax (and torch) in the worker is the test."""
    return True


def cluster_cpus() -> int:
    """The CPUs of the connected cluster (at least 1)."""
    ray = import_ray()
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def set_worker_threads(num_threads: int) -> None:
    """Inside a Ray worker: torch and numba use the CPUs the task was given, no more."""
    torch.set_num_threads(num_threads)
    try:
        import numba

        numba.set_num_threads(max(1, min(num_threads, numba.config.NUMBA_NUM_THREADS)))
    except ImportError:  # pragma: no cover
        pass
