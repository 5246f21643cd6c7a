"""Method plans (Ceres's preprocessor): what a solve runs, decided before it runs.

:func:`make_plan` is one function per :class:`~sbax.options.Method` from the options and a
problem to a :class:`MethodPlan`: the minimizer (with its evaluator, linear solver and hooks),
the executor, what must be closed afterwards, and the options *used* — the given options after
the method's rewrites (Dog-leg is the trust-region loop with the Dog-leg strategy; a Schur solver
asked for where nothing is eliminated is full-system PCG; STBA's linear solver is the
cluster-diagonal Schur solver), completed after the run by what each component reports of itself
(a factorisation's fallback library, the number of shards). :func:`sbax.solver.solve` is "plan,
then run" with no per-method branch.

The four plans:

- ``lm``, ``dogleg``: the trust-region loop with the evaluator and the linear solver of
  ``options.linear_solver``.
- ``stba``: the same loop, the cluster-diagonal Schur solver and STBA's clustering hook
  (:class:`~sbax.minimizers.stba.StbaDriver`). With ``--executor ray`` the evaluator and the
  solver are the sharded ones of :mod:`sbax.distributed.stba`, and the driver cuts its
  clusterings at the shards: the same plan with other parts, not a second assembly.
- ``ddlm``: DeepLM's domain decomposition, its sub-problems through the executor.
- ``sgd``, ``rmsprop``, ``adam``: the first-order baselines.

:func:`make_executor` picks where independent sub-problems run: the local threads of
:mod:`sbax.execution`, or Ray (:mod:`sbax.distributed`, imported only when asked for).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Protocol, Sequence

import torch

from sbax.decomposition.minimizer import DomainDecompositionMinimizer
from sbax.evaluator import Evaluator
from sbax.execution import DEFAULT_START_TIMEOUT_S, DEFAULT_TASK_TIMEOUT_S, Executor, ExecutorType, LocalExecutor
from sbax.linear_solvers import LinearSolverType, make_linear_solver, options_for
from sbax.minimizers.first_order import FirstOrderMinimizer
from sbax.minimizers.options import TrustRegionStrategyType
from sbax.minimizers.state import TrustRegionState
from sbax.minimizers.stba import StbaDriver
from sbax.minimizers.trust_region import TrustRegionMinimizer
from sbax.options import FIRST_ORDER_METHODS, Method, SolverOptions
from sbax.problem import Problem
from sbax.summary import SolverSummary

#: The methods whose loop has a resumable state (``--checkpoint`` / ``--resume``).
RESUMABLE_METHODS = (Method.LM, Method.DOGLEG, Method.STBA)


class Minimizer(Protocol):
    """What a plan runs: from the problem's values (or a saved state, for the methods that have
    one) to the best values and a summary."""

    def minimize(self, values: dict[str, torch.Tensor], state: TrustRegionState | None = None, *,
                 setup_s: float = 0.0) -> tuple[dict[str, torch.Tensor], SolverSummary]: ...


@dataclass
class MethodPlan:
    """Everything one solve runs, built by :func:`make_plan`; :meth:`close` releases it."""

    method: Method
    options: SolverOptions  # the options used (after the method's rewrites)
    minimizer: Minimizer
    used: dict[str, object]  # the summary's options used, before the components' own reports
    components: Sequence[object] = ()  # each may report ``used_options()``
    executor: Executor | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    def options_used(self) -> dict[str, object]:
        """The options used, with what each component reports of its run (call after it)."""
        used = dict(self.used)
        for component in self.components:
            report = getattr(component, "used_options", None)
            if report is not None:
                used.update(report())
        return used

    def close(self) -> None:
        for close in reversed(self.closers):
            close()


def make_plan(problem: Problem, options: SolverOptions, *, callbacks=None, state_callbacks=None,
              resumable: bool = False, linear_solver=None, before_iteration=None) -> MethodPlan:
    """The plan of ``options.method`` for ``problem`` (validated options; see the module's docstring).

    ``resumable``: the caller checkpoints or resumes, which only the trust-region methods can.
    ``linear_solver`` / ``before_iteration`` replace the plan's own (tests, experiments)."""
    method = Method(options.method)
    if resumable and method not in RESUMABLE_METHODS:
        raise ValueError("--checkpoint / --resume work with the trust-region methods "
                         f"(lm, dogleg, stba), not with --method {method}")
    given = options.given()
    options = with_derived_options(options)
    if method in FIRST_ORDER_METHODS:
        return _first_order_plan(problem, options, given, callbacks)
    if method == Method.DDLM:
        return _ddlm_plan(problem, options, given, callbacks)
    if method == Method.STBA:
        return _stba_plan(problem, options, given, callbacks, state_callbacks, before_iteration)
    return _trust_region_plan(problem, options, given, callbacks, state_callbacks, linear_solver, before_iteration)


def with_method_rewrites(options: SolverOptions) -> SolverOptions:
    """The options as the method reads them: ``dogleg`` is the loop with the Dog-leg strategy."""
    if options.method == Method.DOGLEG and options.trust_region.strategy != TrustRegionStrategyType.DOGLEG:
        return replace(options, trust_region=replace(options.trust_region, strategy=TrustRegionStrategyType.DOGLEG))
    return options


def with_derived_options(options: SolverOptions) -> SolverOptions:
    """The options with every copy set from its one owner: the linear solver's thread count from
    ``execution.num_threads``, the components' seeds from ``SolverOptions.seed``. A component's
    own seed (deprecated) is kept where given, with a warning when it differs."""
    def seed_of(component: str, seed: int | None) -> int:
        if seed is None or seed == options.seed:
            return options.seed
        warnings.warn(f"{component}.seed is deprecated: set SolverOptions.seed (used here: {component}.seed = {seed})",
                      DeprecationWarning, stacklevel=4)
        return seed

    ls, stba, dd = options.linear_solver, options.stba, options.decomposition
    return replace(options,
                   linear_solver=replace(ls, num_threads=options.execution.num_threads,
                                         seed=seed_of("LinearSolverOptions", ls.seed)),
                   stba=replace(stba, seed=seed_of("StbaOptions", stba.seed)),
                   decomposition=replace(dd, seed=seed_of("DecompositionOptions", dd.seed)))


def _evaluator(problem: Problem, options: SolverOptions, *, dense: bool = False) -> Evaluator:
    return Evaluator(problem, options.evaluator, num_threads=options.execution.num_threads, dense=dense)


def _trust_region_plan(problem, options, given, callbacks, state_callbacks, linear_solver,
                       before_iteration) -> MethodPlan:
    """LM and Dog-leg: the loop with the evaluator and the linear solver the options name."""
    options = replace(options, linear_solver=options_for(problem, options.linear_solver))
    solver = linear_solver or make_linear_solver(problem, options.linear_solver)
    dense = linear_solver is None and options.linear_solver.type == LinearSolverType.DENSE  # J as one dense array
    minimizer = TrustRegionMinimizer(problem, _evaluator(problem, options, dense=dense), solver,
                                     options.trust_region, callbacks, before_iteration, state_callbacks=state_callbacks)
    used = {**given, "linear_solver": str(options.linear_solver.type)}
    components = [solver] if options.linear_solver.type in (LinearSolverType.SPARSE_SCHUR, LinearSolverType.SPARSE_CHOLESKY) else []
    return MethodPlan(Method(options.method), options, minimizer, used, components)


def _stba_jacobian_storage(problem, options):
    """STBA's default Jacobian storage: float32 for float64 parameters where the clustering splits the
    cameras (Γ below their number; its kernels read the blocks as stored, docs/memory.md), so that its
    peak is at most LM iterative Schur's; the parameters' dtype where it is one cluster (STBA is then
    LM) or where the options name a storage (``EvaluatorOptions.jacobian_dtype``). Local and sharded
    STBA resolve it alike."""
    gamma = options.clustering.max_cluster_size
    rg = problem.residual_groups[0] if problem.residual_groups else None
    cameras = [n for n in (rg.arguments if rg is not None else ()) if n != problem.eliminate]
    if options.evaluator.jacobian_dtype is not None or not gamma or problem.eliminate is None or not cameras:
        return options
    groups = problem.parameter_groups
    # the clustered group: the camera-side argument with the most blocks (ClusterSchurSolver's rule)
    if gamma >= max(groups[n].num_blocks for n in cameras) or any(g.values.dtype != torch.float64 for g in groups.values()):
        return options
    return replace(options, evaluator=replace(options.evaluator, jacobian_dtype=torch.float32))


def _stba_plan(problem, options, given, callbacks, state_callbacks, before_iteration) -> MethodPlan:
    """STBA: the loop, the cluster-diagonal solver and the clustering hook; sharded with ``--executor ray``."""
    options = replace(options, linear_solver=replace(options_for(problem, options.linear_solver),
                                                     type=LinearSolverType.CLUSTER_SCHUR))
    resolved = _stba_jacobian_storage(problem, options)
    if resolved is not options:
        given = {**given, "jacobian_dtype": "float32 (STBA's default where it clusters)"}
    options = resolved
    holds_radius = options.trust_region.strategy == TrustRegionStrategyType.LEVENBERG_MARQUARDT
    closers: list[Callable[[], None]] = []
    executor = None
    evaluator: Any
    driver: StbaDriver
    components: list[object]
    if options.execution.executor == ExecutorType.RAY:
        from sbax.distributed.stba import build_distributed_stba

        executor = make_executor(**_executor_arguments(options))
        closers.append(executor.close)
        try:
            parts = build_distributed_stba(problem, options, executor.num_workers)
        except BaseException:
            executor.close()
            raise
        closers.append(parts.close)
        evaluator, driver, components = parts.evaluator, parts.driver, [parts]
    else:
        evaluator = _evaluator(problem, options)
        driver = StbaDriver(problem, options.clustering, options.stba, options.linear_solver, holds_radius=holds_radius)
        components = [driver]
    minimizer = TrustRegionMinimizer(problem, evaluator, driver.solver, options.trust_region, callbacks,
                                     before_iteration or driver.before_iteration, state_callbacks=state_callbacks,
                                     components={"clustering": driver})
    return MethodPlan(Method.STBA, options, minimizer, dict(given), components, executor, closers)


def _ddlm_plan(problem, options, given, callbacks) -> MethodPlan:
    """DeepLM's domain decomposition: sub-problems through the executor, each by the trust-region loop."""
    executor = make_executor(**_executor_arguments(options))
    try:
        minimizer = DomainDecompositionMinimizer(problem, options, executor, callbacks)
    except BaseException:
        executor.close()
        raise
    used = {**given, "linear_solver": str(options.linear_solver.type)}
    return MethodPlan(Method.DDLM, options, minimizer, used, [], executor, [executor.close])


def _first_order_plan(problem, options, given, callbacks) -> MethodPlan:
    """The torch.optim baselines (DeepLM Fig. 8) on the problem's cost."""
    tr = options.trust_region
    minimizer = FirstOrderMinimizer(problem, _evaluator(problem, options), str(options.method),
                                    options.first_order,
                                    tr.max_num_iterations, tr.max_solver_time_in_seconds, callbacks)
    used = {**given, "linear_solver": "-", "learning_rate": f"{options.first_order.learning_rate:g}"}
    return MethodPlan(Method(options.method), options, minimizer, used)


def _executor_arguments(options: SolverOptions) -> dict:
    ex = options.execution
    return {"kind": ex.executor, "num_workers": ex.num_workers, "address": ex.address,
            "start_timeout_s": ex.start_timeout_s, "task_timeout_s": ex.task_timeout_s}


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
