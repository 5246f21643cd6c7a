"""STBA through the trust-region loop: Γ = ∞ is LM, a real clustering still converges, the CLI runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sbax.ba import problem_from_scene
from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
from sbax.io.bal import read_bal
from sbax.minimizers import TrustRegionOptions
from sbax.minimizers.stba import StbaOptions
from sbax.solver import SolverOptions, solve


def _stba(max_cluster_size, clustering="stochastic", correction=True, iterations=12):
    return SolverOptions(
        method="stba", trust_region=TrustRegionOptions(max_num_iterations=iterations),
        clustering=ClusteringOptions(clustering_type=clustering, stochastic=StochasticClusteringOptions(max_cluster_size=max_cluster_size)),
        stba=StbaOptions(correction=correction, seed=3),
    )


def test_one_cluster_reproduces_lm_at_every_iteration(ladybug):
    _, lm = solve(problem_from_scene(read_bal(ladybug)), SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=12)))
    _, stba = solve(problem_from_scene(read_bal(ladybug)), _stba(None))
    assert len(lm.iterations) == len(stba.iterations)
    for a, b in zip(lm.iterations, stba.iterations):
        assert b.cost == pytest.approx(a.cost, rel=1e-10)
    assert all(it.num_clusters == 1 for it in stba.iterations[1:])


@pytest.mark.parametrize("clustering", ["stochastic", "fixed", "louvain", "kmeans", "ncut"])
def test_clusterings_converge_on_ladybug_subset(ladybug_subset, clustering):
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), _stba(12, clustering, iterations=25))
    costs = [it.cost for it in s.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert s.final_cost < 0.05 * s.initial_cost  # LM reaches 1.6 %; fixed clusterings (louvain) stall higher, as in STBA Fig. 9a
    assert max(it.num_clusters for it in s.iterations[1:]) >= 4


def test_singletons_and_correction_run(ladybug_subset):
    _, with_c = solve(problem_from_scene(read_bal(ladybug_subset)), _stba(1, iterations=10))
    _, without = solve(problem_from_scene(read_bal(ladybug_subset)), _stba(1, correction=False, iterations=10))
    assert with_c.final_cost < with_c.initial_cost and without.final_cost < without.initial_cost
    assert all(it.num_clusters == 49 for it in with_c.iterations[1:])


def test_cli_stba(ladybug_subset, tmp_path):
    out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug_subset), "--method", "stba", "--max-cluster-size", "10",
                          "--cluster-solve", "cholmod", "--edge-weighting", "jaccard", "--complementary", "--min-lambda", "0.1",
                          "--max-iterations", "5", "--report-json", str(tmp_path / "r.json")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["options_used"]["linear_solver"] == "cluster-schur"
    assert all(it["num_clusters"] >= 5 for it in report["iterations"][1:])


def test_stba_paper_rule_accepts_by_cost_decrease(ladybug_subset):
    """Algorithm 1's rule: steps whose model does not decrease are still tried and kept when the cost falls."""
    opts = SolverOptions(method="stba", trust_region=TrustRegionOptions.stba_paper(max_num_iterations=20),
                         clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=8)),
                         stba=StbaOptions(seed=1))
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    costs = [it.cost for it in s.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert all(it.step_is_valid for it in s.iterations[1:])  # nothing is discarded on the model alone
    assert s.final_cost < 0.05 * s.initial_cost


def test_split_model_with_one_cluster_is_the_gauss_newton_model(ladybug_subset):
    """With one cluster the split model is the full one: its decrease equals −(r + ½JΔ)ᵀJΔ at the step."""
    import torch

    from sbax.evaluator import Evaluator
    from sbax.linear_solvers.cluster_schur import ClusterSchurSolver

    problem = problem_from_scene(read_bal(ladybug_subset))
    lin = Evaluator(problem).linearize(problem.values())
    damping = {k: torch.clamp(v, 1e-6, 1e32) * 1e-2 for k, v in lin.jacobian_column_norms_squared().items()}
    step, summary = ClusterSchurSolver(problem, model="split").solve(lin, damping)
    Js = lin.j(step)
    full = -float(sum(((gl.residuals + 0.5 * y) * y).sum() for gl, y in zip(lin.groups, Js)))
    assert summary.model_cost_change == pytest.approx(full, rel=1e-8)


def test_public_code_options_are_wired(ladybug_subset, monkeypatch):
    from sbax.clustering import EdgeWeighting
    from sbax.linear_solvers.cluster_schur import ClusterSchurSolver
    from sbax.minimizers.stba import StbaDriver

    calls = []
    original = ClusterSchurSolver.set_clustering
    monkeypatch.setattr(ClusterSchurSolver, "set_clustering", lambda self, labels: (calls.append(1), original(self, labels)))
    opts = SolverOptions(
        method="stba", trust_region=TrustRegionOptions(max_num_iterations=12),
        clustering=ClusteringOptions(edge_weighting="jaccard", complementary=True,
                                     stochastic=StochasticClusteringOptions(max_cluster_size=10, local_softmax=True)),
        stba=StbaOptions(seed=2, recluster="after-rejection", cluster_solve="cholmod"),
    )
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    rejected = sum(1 for it in s.iterations[1:-1] if not it.step_is_successful)  # each followed by another iteration
    assert len(calls) == 1 + rejected < len(s.iterations) - 1  # a new clustering only after a rejected step
    assert s.final_cost < 0.1 * s.initial_cost
    driver = StbaDriver(problem_from_scene(read_bal(ladybug_subset)), opts.clustering, opts.stba, opts.linear_solver, 0.1)
    assert driver.clusterer.graph.weights.max() <= 1.0 and opts.clustering.edge_weighting == EdgeWeighting.JACCARD
