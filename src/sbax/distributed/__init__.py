"""Distributed solving on Ray: DeepLM's sub-problems as Ray tasks, STBA over sharded actors.

Only this package imports ``ray`` (the core reaches it through
:func:`sbax.plans.make_executor` and ``--executor ray``). :class:`RayExecutor` runs
independent tasks (:mod:`sbax.distributed.executor`); :func:`build_distributed_stba` builds the
sharded evaluator, solver and clustering driver with which STBA's plan (:mod:`sbax.plans`) runs
over Ray actors (:mod:`sbax.distributed.stba`).
"""

from sbax.distributed.executor import RayExecutor
from sbax.distributed.runtime import connect, import_ray, register_torch
from sbax.distributed.stba import (
    PartitionedClusterer,
    PartitionedStbaDriver,
    ShardedClusterSchurSolver,
    ShardedEvaluator,
    ShardedLinearization,
    build_distributed_stba,
    camera_partition,
    refine_labels,
)

__all__ = [
    "PartitionedClusterer", "PartitionedStbaDriver", "RayExecutor", "ShardedClusterSchurSolver", "ShardedEvaluator",
    "ShardedLinearization", "build_distributed_stba", "camera_partition", "connect", "import_ray", "refine_labels",
    "register_torch",
]
