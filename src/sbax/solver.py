"""The entry point: solve a problem with nested, frozen options — plan, then run.

:func:`solve` validates the options, sets the process's thread counts, asks
:func:`sbax.plans.make_plan` for the method's plan (minimizer, linear solver, hooks, executor,
options used) and runs it. It has no branch per method: each method's assembly is its plan.

>>> from sbax.synth import SynthSpec, SceneKind, generate_scene  # doctest: +SKIP
>>> from sbax.ba import problem_from_scene                          # doctest: +SKIP
>>> values, summary = solve(problem_from_scene(scene))               # doctest: +SKIP
"""

from __future__ import annotations

import logging
import time

import torch

from sbax.chunking import MIN_PARALLEL_RESIDUALS, threads_for
from sbax.minimizers.state import TrustRegionState
from sbax.options import FIRST_ORDER_METHODS, ExecutionOptions, Method, SolverOptions
from sbax.plans import make_plan, with_method_rewrites
from sbax.problem import Problem
from sbax.summary import SolverSummary

__all__ = ["FIRST_ORDER_METHODS", "ExecutionOptions", "Method", "SolverOptions", "check_state_fits", "set_threads", "solve"]

log = logging.getLogger(__name__)


def set_threads(num_threads: int) -> None:
    """The threads of torch and of the compiled kernels (numba) in this process. numba first: with
    its OpenMP layer, ``numba.set_num_threads`` resets the OpenMP thread count that torch reads
    (torch set first then reported 2 threads for ``--threads 1``)."""
    try:
        import numba

        numba.set_num_threads(min(num_threads, numba.config.NUMBA_NUM_THREADS))  # type: ignore[attr-defined]
    except ImportError:  # pragma: no cover
        pass
    torch.set_num_threads(num_threads)


def solve(problem: Problem, options: SolverOptions | None = None, callbacks=None, linear_solver=None,
          before_iteration=None, *, state_callbacks=None, resume: TrustRegionState | None = None, verbose: int = 0,
          ) -> tuple[dict[str, torch.Tensor], SolverSummary]:
    """Minimises ½ Σ ρ(‖r‖²) from the problem's current values. Returns the best values and a summary.

    The problem itself is not changed; call ``problem.set_values(values)`` to keep the result.
    ``state_callbacks`` see the loop's :class:`TrustRegionState` at the top of every iteration
    (a checkpoint keeps the last); ``resume`` continues from such a state, with the same problem
    and options, to the result of the unbroken solve. ``linear_solver`` and ``before_iteration``
    replace the plan's own (see :func:`sbax.plans.make_plan`). ``verbose`` prints what ``sbax solve``
    prints: 2 the iteration table as it goes, 1 (or 2) the full report at the end.
    """
    started = time.perf_counter()
    options = with_method_rewrites(options or SolverOptions())
    options.validate()
    given = options.given()
    if verbose >= 2:
        from sbax.summary import TABLE_HEADER, format_iteration

        print(TABLE_HEADER, flush=True)
        callbacks = [*(callbacks or []), lambda record: print(format_iteration(record), flush=True)]
    previous = torch.get_num_threads()
    set_threads(threads_for(problem.num_residuals, options.execution.num_threads))
    plan = make_plan(problem, options, callbacks=callbacks, state_callbacks=state_callbacks,
                     resumable=bool(state_callbacks) or resume is not None, linear_solver=linear_solver,
                     before_iteration=before_iteration)
    try:
        if resume is not None:
            check_state_fits(problem, resume)
            first = next(iter(problem.parameter_groups.values())).values
            resume = resume.to(first.device, first.dtype)
        values, summary = plan.minimizer.minimize(problem.values(), state=resume, setup_s=time.perf_counter() - started)
    finally:
        plan.close()
        if problem.num_residuals < MIN_PARALLEL_RESIDUALS:
            set_threads(previous)  # the caller's torch and numba threads as they were
    summary.options_given = given
    summary.options_used = plan.options_used()
    if verbose >= 1:
        print(summary.full_report(), flush=True)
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
