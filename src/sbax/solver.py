"""The entry point: solve a problem with nested, frozen options.

>>> from sbax.synth import SynthSpec, SceneKind, generate_scene  # doctest: +SKIP
>>> from sbax.ba import problem_from_scene                          # doctest: +SKIP
>>> values, summary = solve(problem_from_scene(scene))               # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from enum import StrEnum

import torch

from sbax.clustering import ClusteringOptions
from sbax.decomposition import DecompositionOptions, DomainDecompositionMinimizer
from sbax.evaluator import Evaluator, EvaluatorOptions
from sbax.execution import DEFAULT_START_TIMEOUT_S, DEFAULT_TASK_TIMEOUT_S, ExecutorType
from sbax.plans import make_executor
from sbax.linear_solvers import LinearSolverOptions, LinearSolverType, make_linear_solver, options_for
from sbax.minimizers import TrustRegionMinimizer, TrustRegionOptions, TrustRegionStrategyType
from sbax.minimizers.state import TrustRegionState
from sbax.minimizers.first_order import FirstOrderMinimizer, FirstOrderOptions
from sbax.minimizers.stba import StbaDriver, StbaOptions
from sbax.problem import Problem
from sbax.summary import SolverSummary

log = logging.getLogger(__name__)


class Method(StrEnum):
    LM = "lm"
    DOGLEG = "dogleg"
    STBA = "stba"
    DDLM = "ddlm"  # DeepLM's stochastic domain decomposition
    SGD = "sgd"  # first-order baselines (torch.optim), DeepLM Fig. 8
    RMSPROP = "rmsprop"
    ADAM = "adam"


FIRST_ORDER_METHODS = (Method.SGD, Method.RMSPROP, Method.ADAM)


@dataclass(frozen=True, kw_only=True)
class ExecutionOptions:
    num_threads: int = 2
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
            "sparse_library": ls.sparse_library if ls.type == LinearSolverType.SPARSE_SCHUR else "-",
            "ordering": str(ls.ordering) if ls.type == LinearSolverType.SPARSE_SCHUR else "-",
            "max_num_iterations": tr.max_num_iterations,
            "function_tolerance": f"{tr.function_tolerance:g}",
            "gradient_tolerance": f"{tr.gradient_tolerance:g}",
            "parameter_tolerance": f"{tr.parameter_tolerance:g}",
            "num_threads": self.execution.num_threads,
            **({"clustering": str(self.clustering.clustering_type),
                "max_cluster_size": str(self.clustering.max_cluster_size or "inf"),
                "correction": str(self.stba.correction),
                "stba_step": "split" if self.stba.coarse_vectors is None else f"two-level ({self.stba.coarse_vectors} coarse vectors)",
                "two_level_from": str(self.stba.two_level_from) if self.stba.coarse_vectors is not None else "-",
                "recluster": str(self.stba.recluster)} if self.method == Method.STBA else {}),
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


def solve(problem: Problem, options: SolverOptions | None = None, callbacks=None, linear_solver=None,
          before_iteration=None, *, state_callbacks=None, resume: TrustRegionState | None = None
          ) -> tuple[dict[str, torch.Tensor], SolverSummary]:
    """Minimises ½ Σ ρ(‖r‖²) from the problem's current values. Returns the best values and a summary.

    The problem itself is not changed; call ``problem.set_values(values)`` to keep the result.
    ``state_callbacks`` see the loop's :class:`TrustRegionState` at the top of every iteration
    (a checkpoint keeps the last); ``resume`` continues from such a state, with the same problem
    and options, to the result of the unbroken solve.
    """
    started = time.perf_counter()
    options = options or SolverOptions()
    if options.method == Method.DOGLEG and options.trust_region.strategy != TrustRegionStrategyType.DOGLEG:
        options = replace(options, trust_region=replace(options.trust_region, strategy=TrustRegionStrategyType.DOGLEG))
    options.validate()
    given = options.given()
    options = replace(options, linear_solver=options_for(problem, options.linear_solver))
    torch.set_num_threads(options.execution.num_threads)
    try:
        import numba

        numba.set_num_threads(min(options.execution.num_threads, numba.config.NUMBA_NUM_THREADS))
    except ImportError:  # pragma: no cover
        pass
    if options.method == Method.DDLM or options.method in FIRST_ORDER_METHODS:
        if state_callbacks or resume is not None:
            raise ValueError(f"--checkpoint / --resume work with the trust-region methods (lm, dogleg, stba), not with --method {options.method}")
    if options.method == Method.DDLM:
        return _solve_decomposed(problem, options, callbacks, given)
    if options.method == Method.STBA and options.execution.executor == ExecutorType.RAY:
        # Observations sharded over Ray actors: the same trust-region loop with a sharded evaluator and solver.
        from sbax.distributed.stba import solve_distributed_stba

        if resume is not None:
            check_state_fits(problem, resume)
        values, summary = solve_distributed_stba(problem, options, callbacks, state_callbacks=state_callbacks, resume=resume)
        summary.options_given = given
        summary.options_used = {**given, **summary.options_used}
        return values, summary
    evaluator = Evaluator(problem, options.evaluator)
    if options.method in FIRST_ORDER_METHODS:
        tr = options.trust_region
        minimizer = FirstOrderMinimizer(problem, evaluator, str(options.method), options.first_order, tr.max_num_iterations,
                                        tr.max_solver_time_in_seconds, callbacks)
        values, summary = minimizer.minimize(problem.values())
        summary.options_given = given
        summary.options_used = {**given, "linear_solver": "-", "learning_rate": f"{options.first_order.learning_rate:g}"}
        return values, summary
    driver = None
    if options.method == Method.STBA:
        driver = StbaDriver(problem, options.clustering, options.stba, options.linear_solver,
                            options.trust_region.min_lambda_for_correction)
        solver = driver.solver
        if before_iteration is None:
            before_iteration = driver.before_iteration
    else:
        solver = linear_solver or make_linear_solver(problem, options.linear_solver)
    minimizer = TrustRegionMinimizer(problem, evaluator, solver, options.trust_region, callbacks, before_iteration,
                                     state_callbacks=state_callbacks,
                                     components={"clustering": driver} if driver is not None else None)
    if driver is not None:
        driver.minimizer = minimizer
    if resume is not None:
        check_state_fits(problem, resume)
        first = next(iter(problem.parameter_groups.values())).values
        resume = resume.to(first.device, first.dtype)
    values, summary = minimizer.minimize(problem.values(), state=resume, setup_s=time.perf_counter() - started)
    summary.options_given = given
    used = dict(given)
    used["linear_solver"] = str(options.linear_solver.type)
    if getattr(solver, "used", ""):
        if options.linear_solver.type == LinearSolverType.SPARSE_SCHUR or options.method == Method.STBA:
            used["sparse_library"] = solver.used
    if options.method == Method.STBA:
        used["linear_solver"] = "cluster-schur"
    summary.options_used = used
    return values, summary


def _solve_decomposed(problem, options: SolverOptions, callbacks, given):
    """DeepLM's domain decomposition: sub-problems through the executor, each by this module's loop."""
    ex = options.execution
    executor = make_executor(ex.executor, num_workers=ex.num_workers, address=ex.address,
                             start_timeout_s=ex.start_timeout_s, task_timeout_s=ex.task_timeout_s)
    try:
        minimizer = DomainDecompositionMinimizer(problem, options, executor, callbacks)
        values, summary = minimizer.minimize(problem.values())
    finally:
        executor.close()
    summary.options_given = given
    used = dict(summary.options_given)
    used["linear_solver"] = str(options.linear_solver.type)
    summary.options_used = used
    return values, summary


def check_state_fits(problem: Problem, state: TrustRegionState) -> None:
    """Raises ValueError when a saved state's parameter groups differ from the problem's."""
    for name, group in problem.parameter_groups.items():
        if name not in state.values:
            raise ValueError(f"the saved state has no parameter group {name!r}")
        if tuple(state.values[name].shape) != tuple(group.values.shape):
            raise ValueError(f"parameter group {name!r}: the saved state has shape {tuple(state.values[name].shape)}, "
                             f"the problem {tuple(group.values.shape)}")
    extra = set(state.values) - set(problem.parameter_groups)
    if extra:
        raise ValueError(f"the saved state has parameter groups the problem lacks: {sorted(extra)}")
