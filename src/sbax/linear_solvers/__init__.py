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

# Up to this many parameters a problem with nothing to eliminate is solved densely: JᵀJ is at most
# 8 MB and one Cholesky takes well under a millisecond, where PCG needs tens of products per step.
DENSE_MAX_PARAMETERS = 1000


def options_for(problem, options: LinearSolverOptions, *, dense_when_small: bool = True) -> LinearSolverOptions:
    """The options as they apply to ``problem``: a Schur solver asked for where nothing is
    eliminated becomes a dense Cholesky on small problems (up to ``DENSE_MAX_PARAMETERS``
    parameters; not with ``dense_when_small=False``, which ddlm's sub-problems pass to keep
    DeepLM's solver) and full-system PCG otherwise (DeepLM's global solver), reported as the
    option used."""
    from dataclasses import replace

    if problem.eliminate is None and options.type in (LinearSolverType.SPARSE_SCHUR, LinearSolverType.ITERATIVE_SCHUR):
        small = dense_when_small and problem.num_parameters <= DENSE_MAX_PARAMETERS
        return replace(options, type=LinearSolverType.DENSE if small else LinearSolverType.CG)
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
    "DENSE_MAX_PARAMETERS", "OrderingType", "PreconditionerType", "options_for", "SparseSchurSolver", "TangentLayout",
    "make_linear_solver",
]
