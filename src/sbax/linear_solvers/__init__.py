"""Linear solvers for the damped normal equations; see :mod:`sbax.linear_solvers.base`."""

from sbax.linear_solvers.base import (
    LinearSolver,
    LinearSolverOptions,
    LinearSolverSummary,
    LinearSolverTermination,
    LinearSolverType,
    OrderingType,
    PreconditionerType,
    TangentLayout,
)
from sbax.linear_solvers.dense import DenseSolver
from sbax.linear_solvers.iterative import ConjugateGradientsSolver, IterativeSchurSolver
from sbax.linear_solvers.schur import HAVE_CHOLMOD, SparseSchurSolver


def options_for(problem, options: LinearSolverOptions) -> LinearSolverOptions:
    """The options as they apply to ``problem``: a Schur solver asked for where nothing is
    eliminated becomes full-system PCG (DeepLM's global solver), reported as the option used."""
    from dataclasses import replace

    if problem.eliminate is None and options.type in (LinearSolverType.SPARSE_SCHUR, LinearSolverType.ITERATIVE_SCHUR):
        return replace(options, type=LinearSolverType.CG)
    return options


def make_linear_solver(problem, options: LinearSolverOptions) -> LinearSolver:
    """The solver named by ``options.type`` for this problem."""
    options.validate()
    kind = LinearSolverType(options.type)
    if kind == LinearSolverType.DENSE:
        return DenseSolver(problem, options)
    if kind == LinearSolverType.SPARSE_SCHUR:
        return SparseSchurSolver(problem, options)
    if kind == LinearSolverType.ITERATIVE_SCHUR:
        return IterativeSchurSolver(problem, options)
    if kind == LinearSolverType.CLUSTER_SCHUR:
        raise ValueError("the cluster-schur linear solver needs a clustering every iteration: use method stba "
                         "(sbax.plans builds it with STBA's driver)")
    return ConjugateGradientsSolver(problem, options)


__all__ = [
    "ConjugateGradientsSolver", "DenseSolver", "HAVE_CHOLMOD", "IterativeSchurSolver", "LinearSolver",
    "LinearSolverOptions", "LinearSolverSummary", "LinearSolverTermination", "LinearSolverType",
    "OrderingType", "PreconditionerType", "options_for", "SparseSchurSolver", "TangentLayout", "make_linear_solver",
]
