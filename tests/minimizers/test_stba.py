"""STBA through the trust-region loop: Γ = ∞ is LM, a real clustering still converges, the CLI runs it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
from sbax.evaluator import EvaluatorOptions
from sbax.io.bal import read_bal
from sbax.minimizers import TrustRegionOptions
from sbax.minimizers.stba import StbaOptions
from sbax.solver import ExecutionOptions, SolverOptions, solve
from tests.conftest import DATA

COLMAP = DATA / "colmap"


def _stba(max_cluster_size, clustering="stochastic", correction=True, iterations=12):
    return SolverOptions(
        method="stba", seed=3, trust_region=TrustRegionOptions(max_num_iterations=iterations),
        clustering=ClusteringOptions(clustering_type=clustering,
                                     stochastic=StochasticClusteringOptions(max_cluster_size=max_cluster_size)),
        stba=StbaOptions(correction=correction),
    )


def test_one_cluster_reproduces_lm_at_every_iteration(ladybug):
    _, lm = solve(problem_from_scene(read_bal(ladybug)),
                  SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=12)))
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
    # LM reaches 1.6 %; fixed clusterings (louvain) stall higher, as in STBA Fig. 9a
    assert s.final_cost < 0.05 * s.initial_cost
    assert max(it.num_clusters for it in s.iterations[1:]) >= 4


def test_singletons_and_correction_run(ladybug_subset):
    _, with_c = solve(problem_from_scene(read_bal(ladybug_subset)), _stba(1, iterations=10))
    _, without = solve(problem_from_scene(read_bal(ladybug_subset)), _stba(1, correction=False, iterations=10))
    assert with_c.final_cost < with_c.initial_cost and without.final_cost < without.initial_cost
    assert all(it.num_clusters == 49 for it in with_c.iterations[1:])


def test_cli_stba(ladybug_subset, tmp_path):
    out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(ladybug_subset), "--method", "stba",
                          "--max-cluster-size", "10", "--cluster-solve", "cholmod", "--edge-weighting", "jaccard",
                          "--complementary", "--min-lambda", "0.1", "--max-iterations", "5",
                          "--report-json", str(tmp_path / "r.json")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["options_used"]["linear_solver"] == "cluster-schur"
    assert all(it["num_clusters"] >= 5 for it in report["iterations"][1:])


def test_stba_paper_rule_accepts_by_cost_decrease(ladybug_subset):
    """Algorithm 1's rule: steps whose model does not decrease are still tried and kept when the cost falls."""
    opts = SolverOptions(method="stba", seed=1, trust_region=TrustRegionOptions.stba_paper(max_num_iterations=20),
                         clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=8)))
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
    monkeypatch.setattr(ClusterSchurSolver, "set_clustering",
                        lambda self, labels: (calls.append(1), original(self, labels)))
    opts = SolverOptions(
        method="stba", seed=2, trust_region=TrustRegionOptions(max_num_iterations=12),
        clustering=ClusteringOptions(edge_weighting="jaccard", complementary=True,
                                     stochastic=StochasticClusteringOptions(max_cluster_size=10, local_softmax=True)),
        stba=StbaOptions(recluster="after-rejection", cluster_solve="cholmod"),
    )
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    rejected = sum(1 for it in s.iterations[1:-1] if not it.step_is_successful)  # each followed by another iteration
    assert len(calls) == 1 + rejected < len(s.iterations) - 1  # a new clustering only after a rejected step
    assert s.final_cost < 0.1 * s.initial_cost
    driver = StbaDriver(problem_from_scene(read_bal(ladybug_subset)), opts.clustering, opts.stba, opts.linear_solver)
    assert driver.clusterer.graph.weights.max() <= 1.0 and opts.clustering.edge_weighting == EdgeWeighting.JACCARD


# ------------------------------------------------------------------------------------------------
# Small clusters that converge (the two-level step), STBA on COLMAP models (issue 17)

ONE_THREAD = ExecutionOptions(num_threads=1)  # small problems: no oversubscription on a busy machine


def _lm_final(problem, iterations=100):
    _, s = solve(problem, SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=iterations),
                                        execution=ONE_THREAD))
    return s.final_cost


F64_STORAGE = EvaluatorOptions(jacobian_dtype=torch.float64)


def _small_clusters(gamma, iterations=100, seed=0, **stba):
    return SolverOptions(method="stba", seed=seed, trust_region=TrustRegionOptions(max_num_iterations=iterations),
                         execution=ONE_THREAD,
                         clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=gamma)),
                         stba=StbaOptions(**stba))


def test_small_clusters_reach_lm_on_the_subset(ladybug_subset):
    """Γ = 10 (5–7 clusters of the 49 cameras): within 1 % of LM's final cost after 100 iterations,
    every step valid. The paper's split step alone stays far above (measured 13 % on Ladybug-49):
    it is no test of this tolerance, so it runs 20 iterations only, to show the gap."""
    f_star = _lm_final(problem_from_scene(read_bal(ladybug_subset)))
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(10))
    assert s.final_cost <= 1.01 * f_star
    assert all(it.step_is_valid for it in s.iterations[1:]) and min(it.num_clusters for it in s.iterations[1:]) >= 4
    _, paper = solve(problem_from_scene(read_bal(ladybug_subset)),
                     _small_clusters(10, iterations=20, coarse_vectors=None, min_lambda=0.0))
    _, ours = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(10, iterations=20))
    assert ours.final_cost < paper.final_cost


@pytest.mark.parametrize("gamma", [pytest.param(5, marks=pytest.mark.slow), 10,
                                   pytest.param(20, marks=pytest.mark.slow)])
def test_small_clusters_reach_lm_on_ladybug(ladybug, gamma):
    """The issue's target: Ladybug-49 with 5–20 cameras per cluster ends within 1 % of F* after 100
    iterations (measured 0.05–0.5 % over three seeds)."""
    f_star = _lm_final(problem_from_scene(read_bal(ladybug)))
    _, s = solve(problem_from_scene(read_bal(ladybug)), _small_clusters(gamma))
    assert s.final_cost <= 1.01 * f_star


def _colmap_problem(name, fix_intrinsics=False, sigma=0.002):
    """A shared COLMAP model, its points and camera centres moved by ``sigma`` of the scene's extent."""
    import numpy as np

    from sbax.ba import BundleAdjustmentOptions
    from sbax.io.formats import load_scene
    from sbax.synth import perturb_scene

    path = COLMAP / name
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    scene = load_scene(path)
    extent = float(np.ptp(scene.points, axis=0).max())
    scene = perturb_scene(scene, point_sigma=sigma * extent, camera_sigma=sigma * extent, rotation_sigma=sigma, seed=0)
    return problem_from_scene(scene, BundleAdjustmentOptions(refine_intrinsics=not fix_intrinsics))


@pytest.mark.parametrize("fix_intrinsics", [False, True], ids=["shared-intrinsics", "fixed-intrinsics"])
@pytest.mark.parametrize("name", ["lund_door_gt", "crane_mast_8imgs"])
def test_stba_on_colmap_models(name, fix_intrinsics):
    """6-dof poses clustered, the COLMAP camera's intrinsics fixed or solved as a group of their own:
    the final cost equals LM's to 1 %."""
    f_star = _lm_final(_colmap_problem(name, fix_intrinsics))
    problem = _colmap_problem(name, fix_intrinsics)
    _, s = solve(problem, _small_clusters(4))
    assert s.final_cost <= 1.01 * f_star and s.final_cost < 0.01 * s.initial_cost
    assert max(it.num_clusters for it in s.iterations[1:]) >= 2
    if fix_intrinsics:
        assert "intrinsics" not in problem.parameter_groups or problem.parameter_groups["intrinsics"].num_free == 0


def test_one_cluster_with_shared_intrinsics_is_lm():
    """With shared intrinsics the step minimises the exact model over a span that holds LM's step
    when there is one cluster: Γ = ∞ reproduces LM's costs."""
    lm_opts = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=6), execution=ONE_THREAD)
    _, lm = solve(_colmap_problem("crane_mast_8imgs"), lm_opts)
    _, stba = solve(_colmap_problem("crane_mast_8imgs"), _small_clusters(None, iterations=6))
    assert len(lm.iterations) == len(stba.iterations)
    for a, b in zip(lm.iterations, stba.iterations):
        assert b.cost == pytest.approx(a.cost, rel=1e-8)


def test_cli_stba_on_a_colmap_model(tmp_path):
    """``sbax solve MODEL_DIR --method stba``: the refined model, read back by the COLMAP reader,
    has LM's cost to 1 %."""
    from sbax.ba import problem_from_scene as build
    from sbax.evaluator import Evaluator
    from sbax.io.colmap import read_colmap

    model = COLMAP / "lund_door_gt"
    if not model.exists():
        pytest.skip(f"real data not present: {model}")
    costs = {}
    for method in ("lm", "stba"):
        out = tmp_path / method
        run = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(model), "--method", method,
                              "--max-cluster-size", "4", "--max-iterations", "20", "--threads", "1", "--verbose", "0",
                              "--output", str(out)],
                             capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        problem = build(read_colmap(out))
        costs[method] = float(Evaluator(problem).cost(problem.values()))
    assert costs["stba"] <= 1.01 * costs["lm"]


def test_cli_split_step_and_coarse_vectors(ladybug_subset, tmp_path):
    """--split-step is the paper's step (no two-level step), --coarse-vectors sets the coarse space."""
    from sbax.cli import main

    finals = {}
    for name, extra in (("split", ["--split-step"]), ("two-level", ["--coarse-vectors", "8"])):
        report = tmp_path / f"{name}.json"
        assert main(["solve", str(ladybug_subset), "--method", "stba", "--max-cluster-size", "10", "--max-iterations",
                     "4", "--threads", "1", "--verbose", "0", "--report-json", str(report), *extra]) == 0
        finals[name] = json.loads(report.read_text())["final_cost"]
    assert finals["two-level"] < finals["split"]


def test_public_code_reclusters_after_accepted_steps(ladybug_subset, monkeypatch):
    """--recluster after-success (the public code): a rejected step is retried on the same clustering."""
    from sbax.linear_solvers.cluster_schur import ClusterSchurSolver

    calls = []
    original = ClusterSchurSolver.set_clustering
    monkeypatch.setattr(ClusterSchurSolver, "set_clustering",
                        lambda self, labels: (calls.append(1), original(self, labels)))
    opts = _small_clusters(10, iterations=15, recluster="after-success", coarse_vectors=None, min_lambda=0.0)
    _, s = solve(problem_from_scene(read_bal(ladybug_subset)), opts)
    accepted = sum(1 for it in s.iterations[1:-1] if it.step_is_successful)  # each followed by another iteration
    assert len(calls) == 1 + accepted < len(s.iterations) - 1


def test_two_level_from_first_rejection(ladybug_subset):
    """``two_level_from="first-rejection"``: the paper's split step while every step is accepted
    (the same iterates as ``--split-step`` up to the first rejection), the two-level step after it;
    within 1 % of LM after 100 iterations (Γ = 10), where the split step alone is not."""
    f_star = _lm_final(problem_from_scene(read_bal(ladybug_subset)))
    _, split = solve(problem_from_scene(read_bal(ladybug_subset)),
                     _small_clusters(10, iterations=100, coarse_vectors=None))
    _, mixed = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(10, iterations=100,
                                                                                      two_level_from="first-rejection"))
    first = next(i for i, it in enumerate(split.iterations) if i > 0 and not it.step_is_successful)
    split_costs = [it.cost for it in split.iterations[:first + 1]]
    assert [it.cost for it in mixed.iterations[:first + 1]] == pytest.approx(split_costs, rel=1e-12)
    assert mixed.final_cost <= 1.01 * f_star < split.final_cost


def test_dense_batches_are_wired_and_change_nothing_but_memory(ladybug_subset):
    """``--stba-batch-mb`` reaches the cluster solver, and a solve in small batches (several per
    iteration on this subset) has the iterates of the default one batch, to the bit (the same
    computation per cluster, the batches only take the buffer in turn)."""
    from sbax.arguments import options_from_args
    from sbax.cli import build_parser
    from sbax.minimizers.stba import StbaDriver

    args = build_parser().parse_args(["solve", str(ladybug_subset), "--method", "stba", "--stba-batch-mb", "0.05"])
    opts = options_from_args(args)
    assert opts.stba.dense_batch_mb == 0.05
    problem = problem_from_scene(read_bal(ladybug_subset))
    driver = StbaDriver(problem, opts.clustering, opts.stba, opts.linear_solver)
    assert driver.solver.dense_batch_bytes == int(0.05 * 2**20)
    base = _small_clusters(10, iterations=8)
    _, one = solve(problem, base)
    _, batched = solve(problem, SolverOptions(**{**vars(base), "stba": StbaOptions(dense_batch_mb=0.05)}))
    assert [it.cost for it in batched.iterations] == [it.cost for it in one.iterations]


def _stba_options_parser(path):
    """``parse(*flags)``: the SolverOptions of ``sbax solve path --method stba *flags``."""
    from sbax.arguments import options_from_args
    from sbax.cli import build_parser

    return lambda *extra: options_from_args(build_parser().parse_args(["solve", str(path), "--method", "stba", *extra]))


def test_cluster_precision_is_wired_and_reported(ladybug_subset):
    """``--stba-precision`` (default float32) reaches the cluster solver (a float32 buffer where there
    are several clusters), is recorded in the options given and used, and an 8-iteration solve at
    Γ = 10 ends within 1e-6 of float64's cost: the float32 rounding of S'_k moves each step by about
    κ·2⁻²⁴ (``test_float32_cluster_matrices_...``), and every cost and the step's acceptance are
    float64. One cluster stays float64 (STBA with Γ = ∞ is LM exactly), and says so."""
    from sbax.minimizers.stba import StbaDriver

    parse = _stba_options_parser(ladybug_subset)
    opts = parse()
    assert opts.stba.cluster_precision == "float32" and opts.given()["stba_precision"] == "float32"
    f64_opts = parse("--stba-precision", "float64")
    assert f64_opts.stba.cluster_precision == "float64" and f64_opts.given()["stba_precision"] == "float64"
    problem = problem_from_scene(read_bal(ladybug_subset))
    driver = StbaDriver(problem, opts.clustering, opts.stba, opts.linear_solver)
    driver.solver.set_clustering(np.arange(49) % 7)
    assert driver.solver.cluster_dtype == np.float32
    driver.solver.set_clustering(np.zeros(49, dtype=np.int64))
    assert driver.solver.cluster_dtype == np.float64
    # float64 Jacobian storage in both (STBA's default where it clusters is float32: its own test below)
    base = SolverOptions(**{**vars(_small_clusters(10, iterations=8)), "evaluator": F64_STORAGE})
    _, f32 = solve(problem_from_scene(read_bal(ladybug_subset)), base)
    _, f64 = solve(problem_from_scene(read_bal(ladybug_subset)),
                   SolverOptions(**{**vars(base), "stba": StbaOptions(cluster_precision="float64")}))
    assert f32.options_used["stba_precision"] == "float32" and f64.options_used["stba_precision"] == "float64"
    assert f32.final_cost == pytest.approx(f64.final_cost, rel=1e-6)
    assert f32.final_cost != f64.final_cost  # it did run in float32
    _, one = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(None, iterations=2))
    assert one.options_used["stba_precision"].startswith("float64 (one cluster")
    with pytest.raises(ValueError, match="cluster_precision"):
        StbaOptions(cluster_precision="float16")


def test_float32_jacobian_storage_is_the_default_where_stba_clusters(ladybug_subset):
    """Where the clustering splits the cameras (Γ below their number) STBA stores the Jacobian blocks
    in float32 unless a storage is named (its kernels read them as stored: the peak memory at most LM
    iterative Schur's, docs/memory.md), and says so in the options used; one cluster (Γ = ∞, STBA is
    then LM) and a named ``--jacobian-dtype float64`` stay float64. Γ = 10, 8 iterations: the final
    cost within 1e-5 of float64 storage's (measured 1.3e-6 here: the float32 rounding of each
    Jacobian entry moves the step by about 2⁻²⁴ relative; the cost is float64 in both)."""
    parse = _stba_options_parser(ladybug_subset)
    assert parse().evaluator.jacobian_dtype is None  # resolved by the plan, which knows the cameras
    assert parse("--jacobian-dtype", "float64").evaluator.jacobian_dtype == torch.float64
    assert parse("--jacobian-dtype", "float64").given()["jacobian_dtype"] == "float64"
    base = _small_clusters(10, iterations=8)
    _, narrow = solve(problem_from_scene(read_bal(ladybug_subset)), base)
    _, wide = solve(problem_from_scene(read_bal(ladybug_subset)),
                    SolverOptions(**{**vars(base), "evaluator": F64_STORAGE}))
    assert narrow.options_used["jacobian_dtype"].startswith("float32")
    assert wide.options_used["jacobian_dtype"] == "float64"
    assert narrow.final_cost == pytest.approx(wide.final_cost, rel=1e-5)
    assert narrow.final_cost != wide.final_cost  # it did store float32
    _, one = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(None, iterations=2))
    assert "jacobian_dtype" not in one.options_used
    _, many = solve(problem_from_scene(read_bal(ladybug_subset)), _small_clusters(49, iterations=2))
    assert "jacobian_dtype" not in many.options_used  # Γ at the number of cameras: one cluster
