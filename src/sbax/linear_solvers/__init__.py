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
from sbax.linear_solvers.sparse_cholesky import SparseCholeskySolver

# Up to this many parameters a problem with nothing to eliminate is solved densely. Measured on the
# extended Rosenbrock function (LM, 36 iterations, a loaded 2-core machine), ms per linear solve
# dense / sparse Cholesky: 2 parameters 0.50 / 0.52, 50: 0.56 / 0.50, 100: 0.71 / 0.58,
# 200: 0.99 / 0.54, 400: 4.2 / 0.53, 1000: 60 / 1.3: below ~50 both are per-call overhead.
DENSE_MAX_PARAMETERS = 64
# Above DENSE_MAX_PARAMETERS and up to this many, such a problem is factored sparse (CHOLMOD):
# the pose graph of examples/pose_graph.py (1200 parameters) took 158 PCG iterations a step
# (0.22 s), one factorisation takes about a millisecond. Beyond it the fill-in of an unstructured
# problem is unknown, and full-system PCG (DeepLM's solver) keeps memory linear.
SPARSE_CHOLESKY_MAX_PARAMETERS = 100_000


def options_for(problem, options: LinearSolverOptions, *, dense_when_small: bool = True) -> LinearSolverOptions:
    """The options as they apply to ``problem``: a Schur solver asked for where nothing is
    eliminated becomes a dense Cholesky on small problems (up to ``DENSE_MAX_PARAMETERS``
    parameters), a sparse Cholesky of the whole system up to ``SPARSE_CHOLESKY_MAX_PARAMETERS``
    and full-system PCG (DeepLM's global solver) above, reported as the option used. With
    ``dense_when_small=False`` (ddlm's sub-problems, to keep DeepLM's solver) it is always PCG."""
    from dataclasses import replace

    if problem.eliminate is None and options.type in (LinearSolverType.SPARSE_SCHUR, LinearSolverType.ITERATIVE_SCHUR):
        kind = LinearSolverType.CG
        if dense_when_small and problem.num_parameters <= DENSE_MAX_PARAMETERS:
            kind = LinearSolverType.DENSE
        elif dense_when_small and problem.num_parameters <= SPARSE_CHOLESKY_MAX_PARAMETERS:
            kind = LinearSolverType.SPARSE_CHOLESKY
        return replace(options, type=kind)
    return options


def make_linear_solver(problem, options: LinearSolverOptions) -> LinearSolver:
    """The solver named by ``options.type`` for this problem."""
    options.validate()
    kind = LinearSolverType(options.type)
    if kind == LinearSolverType.DENSE:
        return DenseSolver(problem, options)
    if kind == LinearSolverType.SPARSE_SCHUR:
        return SparseSchurSolver(problem, options)
    if kind == LinearSolverType.SPARSE_CHOLESKY:
        return SparseCholeskySolver(problem, options)
    if kind == LinearSolverType.ITERATIVE_SCHUR:
        return IterativeSchurSolver(problem, options)
    if kind == LinearSolverType.CLUSTER_SCHUR:
        raise ValueError("the cluster-schur linear solver needs a clustering every iteration: use method stba "
                         "(sbax.plans builds it with STBA's driver)")
    return ConjugateGradientsSolver(problem, options)


__all__ = [
    "ConjugateGradientsSolver", "DenseSolver", "HAVE_CHOLMOD", "IterativeSchurSolver", "LinearSolver",
    "LinearSolverOptions", "LinearSolverSummary", "LinearSolverTermination", "LinearSolverType",
    "DENSE_MAX_PARAMETERS", "OrderingType", "PreconditionerType", "SPARSE_CHOLESKY_MAX_PARAMETERS", "SparseCholeskySolver",
    "options_for", "SparseSchurSolver", "TangentLayout", "make_linear_solver",
]
