"""The trust-region loop: one shared contract for every strategy, and the ladybug-49 baselines."""

from __future__ import annotations

import math

import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.io.bal import read_bal
from sbax.linear_solvers import LinearSolverOptions
from sbax.minimizers import TrustRegionOptions
from sbax.problem import Problem
from sbax.residuals import AutodiffResidual
from sbax.solver import SolverOptions, solve
from sbax.summary import TerminationType

CERES_LADYBUG_COST = 1.334431840e04  # Ceres 2.1 sparse_schur, default tolerances

CONFIGS = {
    "lm-sparse-schur": SolverOptions(),
    "lm-dense": SolverOptions(linear_solver=LinearSolverOptions(type="dense")),
    "lm-iterative-schur": SolverOptions(linear_solver=LinearSolverOptions(type="iterative-schur")),
    "lm-cg": SolverOptions(linear_solver=LinearSolverOptions(type="cg")),
    "dogleg-traditional": SolverOptions(method="dogleg"),
    "dogleg-subspace": SolverOptions(method="dogleg", trust_region=TrustRegionOptions(dogleg_type="subspace")),
    "lm-stba-damping": SolverOptions(trust_region=TrustRegionOptions.stba_paper()),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_contract_on_ladybug_subset(ladybug_subset, name):
    """Every strategy: monotone accepted costs, cumulative times increase, best point returned, summary complete."""
    problem = problem_from_scene(read_bal(ladybug_subset))
    opts = CONFIGS[name]
    trust_region = TrustRegionOptions(**{**opts.trust_region.__dict__, "max_num_iterations": 15})
    opts = SolverOptions(**{**opts.__dict__, "trust_region": trust_region})
    values, summary = solve(problem, opts)
    costs = [it.cost for it in summary.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:])), costs
    times = [it.cumulative_time_s for it in summary.iterations]
    assert all(b >= a for a, b in zip(times, times[1:]))
    assert summary.final_cost == costs[-1] < 0.05 * summary.initial_cost
    from sbax.evaluator import Evaluator

    assert float(Evaluator(problem).cost(values)) == pytest.approx(summary.final_cost, rel=1e-12)
    d = summary.to_dict()
    for key in ("initial_cost", "final_cost", "termination_type", "message", "num_iterations", "total_time_s",
                "iterations"):
        assert key in d
    assert all({"iteration", "cost", "time_s"} <= set(it) for it in d["iterations"])
    assert summary.termination_type in (TerminationType.CONVERGENCE, TerminationType.NO_CONVERGENCE)
    assert str(summary.termination_type) in summary.full_report()


def test_ladybug_sparse_schur_matches_ceres(ladybug):
    problem = problem_from_scene(read_bal(ladybug))
    _, summary = solve(problem, SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=100)))
    assert summary.final_cost <= CERES_LADYBUG_COST * (1 + 1e-6)
    assert summary.termination_type == TerminationType.CONVERGENCE
    assert "Function tolerance reached" in summary.message


def test_ladybug_iterative_schur_within_1e5(ladybug):
    problem = problem_from_scene(read_bal(ladybug))
    opts = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=100),
                         linear_solver=LinearSolverOptions(type="iterative-schur", preconditioner="schur-jacobi"))
    _, summary = solve(problem, opts)
    assert summary.final_cost <= CERES_LADYBUG_COST * (1 + 1e-5), summary.message


# Ceres 2.1 Dog-leg (sparse_schur, default tolerances, our driver) on ladybug-49: 1.3441857766e+04 after 16
# steps, both traditional and subspace; with function_tolerance 1e-10 it is still 1.34417e+04 after 200. Dog-leg
# settles 0.73 % above LM on this file, in Ceres as in sbax, so the test holds sbax's Dog-leg to Ceres's Dog-leg.
CERES_LADYBUG_DOGLEG_COST = 1.3441857766e04


@pytest.mark.parametrize("variant", ["traditional", "subspace"])
def test_ladybug_dogleg_matches_ceres_dogleg(ladybug, variant):
    problem = problem_from_scene(read_bal(ladybug))
    opts = SolverOptions(method="dogleg", trust_region=TrustRegionOptions(max_num_iterations=100, dogleg_type=variant))
    _, summary = solve(problem, opts)
    assert summary.final_cost == pytest.approx(CERES_LADYBUG_DOGLEG_COST, rel=1e-6), summary.message


def _rosenbrock_problem():
    def fn(x):
        return torch.stack([10.0 * (x[:, 1] - x[:, 0] ** 2), 1.0 - x[:, 0]], 1)

    p = Problem()
    p.add_parameter_group("x", torch.tensor([[-1.2, 1.0]], dtype=torch.float64))
    p.add_residual_group("rosenbrock", AutodiffResidual(fn, residual_dim=2, argument_dims=(2,)), ["x"],
                         [torch.tensor([0])])
    return p


@pytest.mark.parametrize("method, solver", [("lm", "dense"), ("lm", "cg"), ("dogleg", "dense")])
def test_general_nlls_rosenbrock(method, solver):
    p = _rosenbrock_problem()
    opts = SolverOptions(method=method, linear_solver=LinearSolverOptions(type=solver),
                         trust_region=TrustRegionOptions(max_num_iterations=200, gradient_tolerance=1e-12))
    values, summary = solve(p, opts)
    assert summary.final_cost < 1e-15  # stops on the parameter tolerance
    assert torch.allclose(values["x"], torch.tensor([[1.0, 1.0]], dtype=torch.float64), atol=1e-7)


def test_termination_by_iterations_and_gradient():
    p = _rosenbrock_problem()
    _, s = solve(p, SolverOptions(linear_solver=LinearSolverOptions(type="dense"),
                                  trust_region=TrustRegionOptions(max_num_iterations=2)))
    assert s.termination_type == TerminationType.NO_CONVERGENCE and "Maximum number of iterations" in s.message
    assert s.num_iterations == 2
    p.parameter_groups["x"].values = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    _, s = solve(p, SolverOptions(linear_solver=LinearSolverOptions(type="dense")))
    assert s.termination_type == TerminationType.CONVERGENCE and "Gradient tolerance" in s.message


def test_max_successful_steps_stops_before_linearizing_the_last_point(monkeypatch):
    """K accepted steps (ddlm's sub-problems): the same iterates as the unlimited solve's first K
    accepted ones, and no Jacobian at the K-th (one linearization per accepted step before it)."""
    from sbax.evaluator import Evaluator

    full_values, full = solve(_rosenbrock_problem(), SolverOptions(linear_solver=LinearSolverOptions(type="dense")))
    accepted = [r for r in full.iterations if r.iteration > 0 and r.step_is_successful]
    calls = []
    linearize = Evaluator.linearize
    monkeypatch.setattr(Evaluator, "linearize", lambda self, values: calls.append(1) or linearize(self, values))
    _, s = solve(_rosenbrock_problem(), SolverOptions(linear_solver=LinearSolverOptions(type="dense"),
                                                      trust_region=TrustRegionOptions(max_num_successful_steps=3)))
    assert s.num_successful_steps == 3 and s.termination_type == TerminationType.NO_CONVERGENCE
    assert "successful steps" in s.message
    assert s.final_cost == pytest.approx(accepted[2].cost, rel=1e-12)  # the same iterates
    assert len(calls) == 3  # at the start and after the first two accepted steps, not after the third
    assert math.isnan(s.iterations[-1].gradient_max_norm)
    with pytest.raises(ValueError, match="max_num_successful_steps"):
        TrustRegionOptions(max_num_successful_steps=0).validate()


def test_invalid_steps_end_in_failure():
    """A residual that is NaN away from the start point: every step is rejected and the start point is kept."""
    def fn(x):
        return torch.where(x == 0.5, x - 1.0, torch.full_like(x, float("nan")))

    p = Problem()
    p.add_parameter_group("x", torch.tensor([[0.5]], dtype=torch.float64))
    p.add_residual_group("bad", AutodiffResidual(fn, residual_dim=1, argument_dims=(1,)), ["x"], [torch.tensor([0])])
    values, s = solve(p, SolverOptions(linear_solver=LinearSolverOptions(type="dense"),
                                       trust_region=TrustRegionOptions(max_num_iterations=30)))
    assert float(values["x"]) == 0.5
    assert math.isfinite(s.final_cost) and s.final_cost == s.initial_cost


def test_options_validate():
    with pytest.raises(ValueError, match="initial_trust_region_radius"):
        TrustRegionOptions(initial_trust_region_radius=-1).validate()
    with pytest.raises(ValueError, match="max_num_iterations"):
        LinearSolverOptions(max_num_iterations=0).validate()


@pytest.mark.parametrize("solver", ["iterative-schur", "cg", "sparse-schur"])
def test_torch_reference_path_solves_like_the_compiled_one(ladybug_subset, solver, monkeypatch):
    """The torch code (the CUDA path) without the numba kernels reaches the same cost as the compiled path."""
    import sbax.kernels as kernels

    opts = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=8),
                         linear_solver=LinearSolverOptions(type=solver))
    _, fast = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    _, ref = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    assert [it.cost for it in ref.iterations] == pytest.approx([it.cost for it in fast.iterations], rel=1e-9)


def test_float32_solve(ladybug_subset):
    from sbax.ba import BundleAdjustmentOptions

    problem = problem_from_scene(read_bal(ladybug_subset), BundleAdjustmentOptions(dtype=torch.float32))
    _, summary = solve(problem, SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=10)))
    assert summary.final_cost < 0.05 * summary.initial_cost


@pytest.mark.parametrize("shape", [(1, 2), (8, 2), (5, 3), (40, 9)])
def test_finiteness_check_finds_every_nan_and_inf(shape):
    """The loop's finiteness check (Python floats for a few entries, NumPy or torch above) is
    True for finite blocks, huge ones included, and False for a NaN or ±Inf at any entry."""
    from sbax.minimizers.trust_region import _all_finite

    base = torch.full(shape, 1e308, dtype=torch.float64)
    assert _all_finite({"a": base, "b": torch.zeros(0, 3, dtype=torch.float64)})
    for bad in (float("nan"), float("inf"), -float("inf")):
        for i in range(base.numel()):
            v = base.clone().view(-1)
            v[i] = bad
            assert not _all_finite({"ok": torch.ones(2, 2, dtype=torch.float64), "bad": v.view(shape)}), (bad, i)
