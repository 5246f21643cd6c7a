"""The options of a solve, nested by component (``SolverOptions.trust_region``, ``.linear_solver``, ...).

They are frozen and validated; :func:`sbax.plans.make_plan` turns them and a problem into what
the solve runs, and :func:`sbax.arguments.options_from_args` builds them from the command line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sbax.clustering import ClusteringOptions
from sbax.decomposition.minimizer import DecompositionOptions
from sbax.enums import Method as Method
from sbax.evaluator import EvaluatorOptions
from sbax.execution import DEFAULT_START_TIMEOUT_S, DEFAULT_TASK_TIMEOUT_S, ExecutorType
from sbax.linear_solvers.base import LinearSolverOptions, LinearSolverType
from sbax.minimizers.first_order import FirstOrderOptions
from sbax.minimizers.options import TrustRegionOptions, TrustRegionStrategyType
from sbax.minimizers.stba import StbaOptions

FIRST_ORDER_METHODS = (Method.SGD, Method.RMSPROP, Method.ADAM)
#: The linear solvers that factor a sparse matrix (their library and ordering are options).
SPARSE_FACTORISATIONS = (LinearSolverType.SPARSE_SCHUR, LinearSolverType.SPARSE_CHOLESKY)


@dataclass(frozen=True, kw_only=True)
class ExecutionOptions:
    num_threads: int = 2  # the one owner: a solve's plan gives it to the linear solver and the evaluator
    executor: ExecutorType = ExecutorType.LOCAL  # where independent sub-problems run (ddlm)
    num_workers: int = 1  # threads of the local executor, or Ray workers
    address: str | None = None  # Ray: HOST:PORT of a running cluster (None: start a local one)
    start_timeout_s: float = DEFAULT_START_TIMEOUT_S  # Ray: to reach the cluster and for its first worker to run a task
    task_timeout_s: float | None = DEFAULT_TASK_TIMEOUT_S  # Ray: longest wait with no task finished (None: no limit)

    def validate(self) -> None:
        if self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {self.num_threads}")
        ExecutorType(self.executor)
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {self.num_workers}")
        if not (math.isfinite(self.start_timeout_s) and self.start_timeout_s > 0):
            raise ValueError(f"start_timeout_s must be finite and > 0, got {self.start_timeout_s}")
        if self.task_timeout_s is not None and not (math.isfinite(self.task_timeout_s) and self.task_timeout_s > 0):
            raise ValueError(f"task_timeout_s must be finite and > 0 (or None: no limit), got {self.task_timeout_s}")


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """All options of a solve, nested by component."""

    method: Method = Method.LM
    seed: int = 0  # of every random choice (STBA's clusterings, ddlm's decompositions): the one owner
    trust_region: TrustRegionOptions = field(default_factory=TrustRegionOptions)
    linear_solver: LinearSolverOptions = field(default_factory=LinearSolverOptions)
    evaluator: EvaluatorOptions = field(default_factory=EvaluatorOptions)
    execution: ExecutionOptions = field(default_factory=ExecutionOptions)
    clustering: ClusteringOptions = field(default_factory=ClusteringOptions)  # STBA
    stba: StbaOptions = field(default_factory=StbaOptions)  # STBA
    decomposition: DecompositionOptions = field(default_factory=DecompositionOptions)  # ddlm
    first_order: FirstOrderOptions = field(default_factory=FirstOrderOptions)  # sgd, rmsprop, adam

    def validate(self) -> None:
        Method(self.method)
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed}")
        self.clustering.validate()
        self.stba.validate()
        self.decomposition.validate()
        self.first_order.validate()
        self.trust_region.validate()
        self.linear_solver.validate()
        self.evaluator.validate()
        self.execution.validate()

    def given(self) -> dict[str, object]:
        tr, ls = self.trust_region, self.linear_solver
        return {
            "method": str(self.method),
            "trust_region_strategy": str(tr.strategy),
            "dogleg_type": str(tr.dogleg_type) if tr.strategy == TrustRegionStrategyType.DOGLEG else "-",
            "damping_rule": str(tr.damping_rule),
            "linear_solver": str(ls.type),
            "preconditioner": str(ls.preconditioner) if ls.type in (LinearSolverType.ITERATIVE_SCHUR,) else "-",
            "sparse_library": ls.sparse_library if ls.type in SPARSE_FACTORISATIONS else "-",
            "ordering": str(ls.ordering) if ls.type in SPARSE_FACTORISATIONS else "-",
            "max_num_iterations": tr.max_num_iterations,
            "function_tolerance": f"{tr.function_tolerance:g}",
            "gradient_tolerance": f"{tr.gradient_tolerance:g}",
            "parameter_tolerance": f"{tr.parameter_tolerance:g}",
            "num_threads": self.execution.num_threads,
            # only where set, so the summaries and checkpoint fingerprints of other solves are unchanged
            **({"jacobian_dtype": str(self.evaluator.jacobian_dtype).removeprefix("torch.")}
               if self.evaluator.jacobian_dtype is not None else {}),
            **({"clustering": str(self.clustering.clustering_type),
                "max_cluster_size": str(self.clustering.max_cluster_size or "inf"),
                "correction": str(self.stba.correction),
                "stba_step": ("split" if self.stba.coarse_vectors is None
                              else f"two-level ({self.stba.coarse_vectors} coarse vectors)"),
                "two_level_from": (str(self.stba.two_level_from)
                                   + (f" (split step while η >= {self.stba.min_split_efficiency:g})"
                                      if self.stba.two_level_from == "adaptive" else "")
                                   if self.stba.coarse_vectors is not None else "-"),
                "recluster": str(self.stba.recluster),
                **({"dense_batches": f"{self.stba.dense_batch_mb:g} MiB"} if self.stba.dense_batch_mb else {}),
                "stba_precision": str(self.stba.cluster_precision),
                } if self.method == Method.STBA else {}),
            **({"num_clusters": str(self.decomposition.num_clusters or "-"),
                "max_cluster_size": str(self.decomposition.max_cluster_size or "-"),
                "clustering": str(self.decomposition.clustering),
                "global_reinit": str(self.decomposition.global_reinit),
                "inner_iterations": str(getattr(self.decomposition, "inner_iterations", "-")),
                "inner_retries": str(getattr(self.decomposition, "inner_retries", "-")),
                "acceleration_depth": str(getattr(self.decomposition, "acceleration_depth", "-")),
                "separator_rule": str(getattr(self.decomposition, "separator_rule", "-")),
                "max_num_epochs": self.decomposition.max_num_epochs,
                "executor": str(self.execution.executor)} if self.method == Method.DDLM else {}),
        }
