"""The general NLLS API: variables, torch residual functions over index arrays, losses; the
documented examples (BA in twenty lines, a pose graph) and the first-order baselines."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import sbax
from sbax.ba import problem_from_scene
from sbax.io.formats import load_scene
from sbax.minimizers import TrustRegionOptions
from sbax.minimizers.first_order import FirstOrderOptions
from sbax.solver import SolverOptions, solve
from tests.conftest import LADYBUG, require

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "examples"))
import bundle_adjustment  # noqa: E402
import pose_graph  # noqa: E402


def test_add_residuals_infers_the_dimension_and_wraps_autodiff():
    p = sbax.Problem()
    p.add_variable("x", torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64), constant=[True, False])
    g = p.add_residuals(lambda a, d: a * a - d, [("x", [0, 1])], data=torch.ones(2, 2, dtype=torch.float64))
    assert g.function.residual_dim == 2 and g.function.argument_dims == (2,)
    values, summary = solve(p, SolverOptions(trust_region=TrustRegionOptions(function_tolerance=1e-14,
                                                                             parameter_tolerance=1e-14)))
    assert torch.equal(values["x"][0], torch.tensor([1.0, 2.0], dtype=torch.float64)), "constant rows stay"
    torch.testing.assert_close(values["x"][1].abs(), torch.ones(2, dtype=torch.float64), rtol=1e-6, atol=1e-6)
    assert summary.options_used["linear_solver"] == "dense", "small, nothing to eliminate: a dense Cholesky"


@pytest.mark.parametrize(("rows", "used"), [(32, "dense"), (33, "sparse-cholesky"), (5000, "sparse-cholesky")])
def test_nothing_to_eliminate_is_dense_when_small_and_sparse_cholesky_above(rows, used):
    """The default (sparse Schur) on a problem with no eliminated group: dense up to
    DENSE_MAX_PARAMETERS = 64 parameters, a sparse Cholesky of the whole system above, said as
    the option used."""
    from sbax.linear_solvers import DENSE_MAX_PARAMETERS

    assert DENSE_MAX_PARAMETERS == 64
    p = sbax.Problem()
    p.add_variable("x", torch.full((rows, 2), 2.0, dtype=torch.float64))
    p.add_residuals(lambda a, d: a * a - d, [("x", list(range(rows)))], data=torch.ones(rows, 2, dtype=torch.float64))
    values, summary = solve(p, SolverOptions())
    assert summary.options_used["linear_solver"] == used
    torch.testing.assert_close(values["x"], torch.ones(rows, 2, dtype=torch.float64), rtol=1e-5, atol=1e-5)


def test_nothing_to_eliminate_is_pcg_when_large_or_kept_for_ddlm():
    """Above SPARSE_CHOLESKY_MAX_PARAMETERS (fill-in unknown) and for ddlm's sub-problems
    (``dense_when_small=False``): full-system PCG, DeepLM's solver."""
    from types import SimpleNamespace

    from sbax.linear_solvers import SPARSE_CHOLESKY_MAX_PARAMETERS, LinearSolverOptions, options_for

    for n, keep, kind in ((SPARSE_CHOLESKY_MAX_PARAMETERS, True, "sparse-cholesky"), (SPARSE_CHOLESKY_MAX_PARAMETERS + 1, True, "cg"),
                          (10, False, "cg"), (5000, False, "cg")):
        problem = SimpleNamespace(eliminate=None, num_parameters=n)
        assert options_for(problem, LinearSolverOptions(), dense_when_small=keep).type == kind, (n, keep)


def test_a_small_solve_runs_on_one_thread_and_gives_the_threads_back():
    from sbax.chunking import MIN_PARALLEL_RESIDUALS
    from sbax.solver import set_threads

    set_threads(2)
    seen = []
    p = sbax.Problem()
    p.add_variable("x", torch.full((3, 2), 2.0, dtype=torch.float64))
    p.add_residuals(lambda a, d: a * a - d, [("x", [0, 1, 2])], data=torch.ones(3, 2, dtype=torch.float64))
    assert p.num_residuals < MIN_PARALLEL_RESIDUALS
    solve(p, SolverOptions(), callbacks=[lambda it: seen.append(torch.get_num_threads())])
    assert seen and set(seen) == {1}
    assert torch.get_num_threads() == 2  # the caller's count, restored


def test_set_threads_reaches_torch():
    """numba's OpenMP layer resets the count torch reads: set_threads sets numba first."""
    from sbax.solver import set_threads

    for n in (1, 2, 1):
        set_threads(n)
        assert torch.get_num_threads() == n
    set_threads(2)


def test_add_residuals_rejects_misuse():
    p = sbax.Problem()
    p.add_variable("x", torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="unknown variable 'y'"):
        p.add_residuals(lambda a: a, [("y", [0])])
    with pytest.raises(ValueError, match="out of range"):
        p.add_residuals(lambda a: a, [("x", [0, 5])])
    with pytest.raises(ValueError, match=r"\[q, r\]"):
        p.add_residuals(lambda a: a.sum(), [("x", [0, 1])])


@pytest.mark.slow
def test_ba_through_the_api_equals_the_built_in_path():
    """The example's torch residual (autodiff Jacobians) against the analytic, compiled built-in
    BA: the same cost at every LM iteration to 1e-10 relative on Ladybug-49."""
    scene = load_scene(require(LADYBUG))
    options = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=20))
    _, built_in = solve(problem_from_scene(scene), options)
    _, api = solve(bundle_adjustment.build_problem(scene), options)
    assert len(api.iterations) == len(built_in.iterations)
    for a, b in zip(api.iterations, built_in.iterations):
        assert a.cost == pytest.approx(b.cost, rel=1e-10), a.iteration
    assert api.final_cost == pytest.approx(built_in.final_cost, rel=1e-10)


def test_pose_graph_reaches_the_noise_level():
    """χ² at the optimum is about (residuals − free parameters) = 3·449 − 3·399 = 150, i.e. a
    cost of about 75; dead reckoning starts hundreds of times above it."""
    problem = pose_graph.build_problem(400)
    _, lm = solve(problem)
    assert lm.initial_cost > 100 * 75
    assert lm.final_cost < 2 * 75, lm.final_cost
    _, dd = solve(problem, SolverOptions(method="ddlm", decomposition=sbax.DecompositionOptions(num_clusters=5)))
    costs = [it.cost for it in dd.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert dd.final_cost < 1.5 * lm.final_cost, (dd.final_cost, lm.final_cost)


@pytest.mark.parametrize("method, lr", [("sgd", 1e-9), ("rmsprop", 1e-4), ("adam", 1e-2)])
def test_first_order_baselines_descend_but_stay_above_lm(ladybug_subset, method, lr):
    problem = problem_from_scene(load_scene(ladybug_subset))
    _, lm = solve(problem)
    o = SolverOptions(method=method, trust_region=TrustRegionOptions(max_num_iterations=60),
                      first_order=FirstOrderOptions(learning_rate=lr))
    values, fo = solve(problem, o)
    assert fo.final_cost < 0.1 * fo.initial_cost
    assert fo.final_cost > lm.final_cost, "first-order methods do not reach LM's cost in 60 steps"
    assert fo.final_cost == min(it.cost for it in fo.iterations), "the best point is returned"
    from sbax.evaluator import Evaluator

    assert float(Evaluator(problem).cost(values)) == pytest.approx(fo.final_cost, rel=1e-12)


def test_cli_ddlm_and_adam_write_reports(ladybug_subset, tmp_path):
    for extra in (["--method", "ddlm", "--num-clusters", "3", "--max-epochs", "3", "--global-reinit"],
                  ["--method", "adam", "--learning-rate", "0.01", "--max-iterations", "5"]):
        out = tmp_path / "r.json"
        proc = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug_subset), *extra, "--report-json",
                               str(out), "--verbose", "0"], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        rep = json.loads(out.read_text())
        assert rep["final_cost"] <= rep["initial_cost"] and rep["num_iterations"] in (3, 5)
        assert rep["options_given"]["method"] == extra[1]
        if extra[1] == "ddlm":
            assert rep["final_cost"] < 0.1 * rep["initial_cost"] and rep["iterations"][1]["num_clusters"] == 3
    proc = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug_subset), "--method", "ddlm",
                           "--clustering", "kmeans"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "stochastic or fixed" in proc.stderr


def test_verbose_prints_the_cli_table_and_report(capsys):
    from sbax.summary import TABLE_HEADER

    p = sbax.Problem()
    p.add_variable("x", torch.full((2, 2), 2.0, dtype=torch.float64))
    p.add_residuals(lambda a, d: a * a - d, [("x", [0, 1])], data=torch.ones(2, 2, dtype=torch.float64))
    _, summary = solve(p, SolverOptions(), verbose=2)
    out = capsys.readouterr().out
    assert out.startswith(TABLE_HEADER)
    assert out.count("\n") > summary.num_iterations + 5 and "Solver Summary (sbax)" in out
    solve(p, SolverOptions())
    assert capsys.readouterr().out == ""  # quiet by default
