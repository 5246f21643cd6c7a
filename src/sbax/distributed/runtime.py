"""Joining or starting Ray, and moving torch tensors through its object store as NumPy arrays.

:func:`connect` joins the cluster at ``address`` (``HOST:PORT`` of a ``ray start --head``) or,
without an address, starts a Ray of this process only (``address="local"``: never a cluster
some other program started on this machine), bound to 127.0.0.1, without the dashboard and
without usage statistics. It tells the caller whether it started the connection, so that the
caller shuts down only what it started.

Torch tensors are registered with Ray's serialiser as ``(ndarray, device)`` pairs: the bytes
go through the object store as a NumPy buffer (shared, not copied, between the processes of a
node) instead of ``torch.save``'s pickled storage; the receiving side copies the buffer into a
fresh, writable tensor. Each process that sends tensors registers them (:func:`register_torch`;
the executor and the shard actors call it).
"""

from __future__ import annotations

import logging
import os

import numpy as np
import torch

log = logging.getLogger(__name__)

#: Set for every Ray this package starts, and for its workers (they inherit the environment).
RAY_ENVIRONMENT = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def import_ray():
    """``ray``, or a RuntimeError that says how to install it. Sets :data:`RAY_ENVIRONMENT` first
    (where not set): Ray reads it when imported, and with it a "127.0.0.1" address stays the
    loopback address instead of becoming the machine's public one."""
    for key, value in RAY_ENVIRONMENT.items():
        os.environ.setdefault(key, value)
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--executor ray needs the 'ray' package: pip install 'sbax[ray]' (or pip install ray)") from exc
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


def connect(address: str | None = None, *, num_cpus: int | None = None, object_store_memory: int | None = None) -> bool:
    """Joins the Ray at ``address`` or starts a local one; returns True when it started the
    connection here (the caller then calls ``ray.shutdown()`` when done), False when this process
    was already connected."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    if address:
        log.info("joining the Ray cluster at %s", address)
        ray.init(address=address, log_to_driver=False)
    else:
        log.info("starting a local Ray with %s CPUs", num_cpus)
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                 object_store_memory=object_store_memory, log_to_driver=False)
    register_torch()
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
