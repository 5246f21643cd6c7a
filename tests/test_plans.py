"""Each method's plan on its own (sbax.plans): what it builds, the options it reports as used,
and that solve() only plans and runs."""

from __future__ import annotations

import ast
import inspect

import pytest
import torch

from sbax import solver as solver_module
from sbax.ba import problem_from_scene
from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
from sbax.decomposition import DecompositionOptions, DomainDecompositionMinimizer
from sbax.execution import LocalExecutor
from sbax.io.bal import read_bal
from sbax.linear_solvers import IterativeSchurSolver, LinearSolverOptions, LinearSolverType, make_linear_solver
from sbax.linear_solvers.cluster_schur import ClusterSchurSolver
from sbax.minimizers.first_order import FirstOrderMinimizer
from sbax.minimizers.strategies import DoglegStrategy, LevenbergMarquardtStrategy
from sbax.minimizers.trust_region import TrustRegionMinimizer
from sbax.options import Method, SolverOptions
from sbax.plans import make_plan, with_method_rewrites

ITERATIVE = LinearSolverOptions(type="iterative-schur")  # no CHOLMOD needed to build it


@pytest.fixture(scope="module")
def problem(request):
    from tests.conftest import LADYBUG_SUBSET, require

    return problem_from_scene(read_bal(require(LADYBUG_SUBSET)))


def _plan(problem, **options):
    options = with_method_rewrites(SolverOptions(**options))
    options.validate()
    return make_plan(problem, options)


def test_lm_plan(problem):
    plan = _plan(problem, linear_solver=ITERATIVE)
    assert isinstance(plan.minimizer, TrustRegionMinimizer)
    assert isinstance(plan.minimizer.strategy, LevenbergMarquardtStrategy)
    assert isinstance(plan.minimizer.linear_solver, IterativeSchurSolver)
    assert plan.minimizer.before_iteration is None and plan.executor is None
    assert plan.options_used()["linear_solver"] == "iterative-schur"


def test_dogleg_plan_is_the_loop_with_the_dogleg_strategy(problem):
    plan = _plan(problem, method="dogleg", linear_solver=ITERATIVE)
    assert isinstance(plan.minimizer.strategy, DoglegStrategy)
    assert plan.options.trust_region.strategy == "dogleg"
    assert plan.options_used()["trust_region_strategy"] == "dogleg"


def test_stba_plan_uses_the_cluster_schur_solver_and_the_clustering_hook(problem):
    plan = _plan(problem, method="stba",
                 clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10)))
    assert plan.options.linear_solver.type == LinearSolverType.CLUSTER_SCHUR
    driver = plan.minimizer.components["clustering"]
    assert isinstance(plan.minimizer.linear_solver, ClusterSchurSolver)
    assert driver.solver is plan.minimizer.linear_solver
    assert plan.minimizer.before_iteration == driver.before_iteration
    assert plan.options_used()["linear_solver"] == "cluster-schur"


def test_stba_hook_reads_the_state_and_returns_the_radius(problem):
    plan = _plan(problem, method="stba",
                 clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10)))
    driver = plan.minimizer.components["clustering"]
    radius = driver.before_iteration(1, None, 1e12)  # no state yet: the first iteration
    assert radius == pytest.approx(1.0 / plan.options.stba.min_lambda)  # λ held at the floor with several clusters
    assert driver.solver.num_clusters > 1


def test_ddlm_plan_runs_through_its_executor(problem):
    plan = _plan(problem, method="ddlm", decomposition=DecompositionOptions(num_clusters=5, max_num_epochs=1))
    assert isinstance(plan.minimizer, DomainDecompositionMinimizer)
    assert isinstance(plan.executor, LocalExecutor) and plan.minimizer.executor is plan.executor
    plan.close()


@pytest.mark.parametrize("method", ["sgd", "adam"])
def test_first_order_plans(problem, method):
    plan = _plan(problem, method=method)
    assert isinstance(plan.minimizer, FirstOrderMinimizer)
    assert plan.options_used()["linear_solver"] == "-"


@pytest.mark.parametrize("method", ["ddlm", "sgd"])
def test_only_the_trust_region_methods_resume(problem, method):
    with pytest.raises(ValueError, match="--checkpoint / --resume"):
        make_plan(problem, SolverOptions(method=method), resumable=True)


def test_planning_is_free_of_process_side_effects(problem):
    before = torch.get_num_threads()
    _plan(problem, linear_solver=ITERATIVE, execution=solver_module.ExecutionOptions(num_threads=before + 1))
    assert torch.get_num_threads() == before


def test_the_cluster_schur_type_needs_the_stba_plan(problem):
    with pytest.raises(ValueError, match="method stba"):
        make_linear_solver(problem, LinearSolverOptions(type="cluster-schur"))


def test_solve_has_no_branch_per_method():
    tree = ast.parse(inspect.getsource(solver_module.solve))
    names = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    assert not names & {m.name for m in Method}, "solve() names a method: its assembly belongs in sbax.plans"
    assert not any(isinstance(n, ast.Constant) and n.value in {str(m) for m in Method} for n in ast.walk(tree))


def test_threads_and_seed_have_one_owner_each(problem):
    """The linear solver's threads come from ``execution.num_threads``, every component's seed from
    ``SolverOptions.seed``; a component's own seed (deprecated) still holds, with a warning."""
    from sbax.minimizers.stba import StbaOptions
    from sbax.options import ExecutionOptions

    clusters = ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10))
    plan = _plan(problem, method="stba", seed=7, clustering=clusters, execution=ExecutionOptions(num_threads=3))
    o = plan.options
    assert o.linear_solver.num_threads == 3 and plan.minimizer.evaluator.num_threads == 3
    assert o.stba.seed == o.decomposition.seed == o.linear_solver.seed == 7
    assert plan.components[0].clusterer.seed == 7
    with pytest.warns(DeprecationWarning, match="StbaOptions.seed is deprecated"):
        plan = _plan(problem, method="stba", clustering=clusters, stba=StbaOptions(seed=4))
    assert plan.components[0].clusterer.seed == 4
