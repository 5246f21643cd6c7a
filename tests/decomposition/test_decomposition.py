"""DeepLM's stochastic domain decomposition: partition invariants (both separator rules),
sub-problems and their inner steps, the secant acceleration, stopping, descriptors, the ball
chain, and ddlm on real BA data against LM."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.decomposition import (
    DecompositionOptions,
    DomainDecompositionMinimizer,
    RigidBlockTransform,
    SeparatorRule,
    VariableGraph,
    check_partition,
    extract,
)
from sbax.decomposition.acceleration import SecantHistory, chunked_cost, chunked_residuals, secant_extrapolation
from sbax.decomposition.descriptors import DESCRIPTOR_GROUP, TransformedReprojection
from sbax.decomposition.subproblem import solve_subproblem
from sbax.evaluator import Evaluator
from sbax.execution import LocalExecutor
from sbax.io.formats import load_scene
from sbax.losses import parse_loss
from sbax.plans import make_executor
from sbax.problem import Problem
from sbax.residuals import autodiff_of
from sbax.solver import SolverOptions, solve
from tests.conftest import DATA, LADYBUG, LADYBUG_SUBSET, require

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
sys.path.insert(0, str(EXAMPLES))
import ball_chain  # noqa: E402


@pytest.fixture(scope="module")
def ladybug_problem():
    return problem_from_scene(load_scene(require(LADYBUG)))


def _minimizer(problem, **dd):
    return DomainDecompositionMinimizer(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(**dd)))


# -- partition ---------------------------------------------------------------------------
@pytest.mark.parametrize("rule", list(SeparatorRule))
def test_partition_skips_the_last_pass_only_when_it_cuts_nothing(ladybug_problem, monkeypatch, rule):
    """The third pass's draws are skipped when no residual is left between two blocks: the same
    partitions, for both rules, as with the draws always made."""
    import sbax.decomposition.partition as partition

    m = _minimizer(ladybug_problem, num_clusters=5, separator_rule=rule)
    skipped = [m.partition(epoch) for epoch in (1, 2, 3)]
    monkeypatch.setattr(partition, "_any_cut", lambda labels, u, v: True)
    drawn = [m.partition(epoch) for epoch in (1, 2, 3)]
    for a, b in zip(skipped, drawn):
        assert a.num_blocks == b.num_blocks and all(np.array_equal(a.labels[n], b.labels[n]) for n in a.labels)


@pytest.mark.parametrize("num_clusters", [3, 5, 17])
def test_partition_has_no_residual_between_blocks(ladybug_problem, num_clusters):
    m = _minimizer(ladybug_problem, num_clusters=num_clusters)
    rg = ladybug_problem.residual_groups[0]
    cam, pt = rg.indices[0].numpy(), rg.indices[1].numpy()
    for epoch in (1, 2, 3):
        part = m.partition(epoch)
        assert check_partition(m.graph, part) == 0
        cl, pl = part.labels["cameras"], part.labels["points"]
        assert (cl >= 0).all(), "BA: every camera stays in a block"
        assert part.num_blocks <= num_clusters - 1
        # A point is a separator exactly when its cameras lie in more than one block.
        lo = np.full(pl.size, 1 << 30)
        hi = np.full(pl.size, -1)
        np.minimum.at(lo, pt, cl[cam])
        np.maximum.at(hi, pt, cl[cam])
        np.testing.assert_array_equal(pl == -1, lo != hi)
        np.testing.assert_array_equal(pl[lo == hi], lo[lo == hi])


@pytest.mark.parametrize("num_clusters", [3, 17])
def test_papers_rule_cuts_cameras_too_and_leaves_no_residual_between_blocks(ladybug_problem, num_clusters):
    """DeepLM's rule (one random end of every cut camera–point edge): valid, and on Ladybug's
    dense co-visibility it moves cameras to the separators (measured: 44 to 49 of 49)."""
    m = _minimizer(ladybug_problem, num_clusters=num_clusters, separator_rule="paper")
    for epoch in (1, 2):
        part = m.partition(epoch)
        assert check_partition(m.graph, part) == 0
        assert (part.labels["cameras"] == -1).sum() > 0
        assert all(((lab >= -1) & (lab < part.num_blocks)).all() for lab in part.labels.values())


def test_partition_changes_every_epoch_and_fixed_does_not(ladybug_problem):
    stochastic = _minimizer(ladybug_problem, num_clusters=5)
    fixed = _minimizer(ladybug_problem, num_clusters=5, clustering="fixed")
    a, b = stochastic.partition(1).labels["points"], stochastic.partition(2).labels["points"]
    assert (a != b).mean() > 0.05
    np.testing.assert_array_equal(fixed.partition(1).labels["cameras"], fixed.partition(2).labels["cameras"])
    np.testing.assert_array_equal(stochastic.partition(3).labels["points"], stochastic.partition(3).labels["points"])


def test_general_partition_on_a_chain_cuts_with_separators():
    problem = ball_chain.build_problem(60)
    graph = VariableGraph(problem)
    m = _minimizer(problem, num_clusters=5)
    for epoch in range(1, 6):
        part = m.partition(epoch)
        assert check_partition(graph, part) == 0
        assert part.num_blocks >= 2 and (part.labels["x"] == -1).sum() >= part.num_blocks - 1


# -- sub-problems --------------------------------------------------------------------------
def test_subproblem_cost_is_the_cost_of_its_residuals(ladybug_problem):
    m = _minimizer(ladybug_problem, num_clusters=5)
    part = m.partition(1)
    values = ladybug_problem.values()
    blocks = m.graph.residual_blocks(part)[0]
    total = 0.0
    for b in range(part.num_blocks):
        free = {n: lab == b for n, lab in part.labels.items()}
        sub, free_local, free_global = extract(ladybug_problem, values, free, [np.flatnonzero(blocks == b)])
        assert set(free_global) == {"cameras", "points"}
        assert np.array_equal(np.sort(free_global["cameras"]), np.flatnonzero(part.labels["cameras"] == b))
        r = Evaluator(ladybug_problem).residuals(values)[0][torch.as_tensor(np.flatnonzero(blocks == b))]
        sub_cost = float(Evaluator(sub).cost(sub.values()))
        assert sub_cost == pytest.approx(0.5 * float((r * r).sum()), rel=1e-12)
        total += sub_cost
    full = float(Evaluator(ladybug_problem).cost(values))
    assert total == pytest.approx(full, rel=1e-12), "every residual belongs to exactly one block"


def test_block_step_moves_only_block_variables(ladybug_problem):
    m = _minimizer(ladybug_problem, num_clusters=5)
    part = m.partition(1)
    values = ladybug_problem.values()
    new, results = m.block_step(values, part, 1e4)
    sep = torch.as_tensor(part.labels["points"] == -1)
    assert torch.equal(new["points"][sep], values["points"][sep])
    assert not torch.equal(new["cameras"], values["cameras"])
    assert len(results) == part.num_blocks


def test_a_subproblem_evaluates_its_first_cost_once(ladybug_problem, monkeypatch):
    """The inner loop's first cost is its first linearization's: one residual evaluation less per
    sub-problem, the same step to the bit."""
    import sbax.decomposition.subproblem as subproblem

    m = _minimizer(ladybug_problem, num_clusters=5)
    part = m.partition(1)
    values = ladybug_problem.values()
    blocks = m.graph.residual_blocks(part)
    free = {n: lab == 0 for n, lab in part.labels.items()}
    task = m._task(ladybug_problem, values, free, [np.flatnonzero(rb == 0) for rb in blocks], 1e4)
    calls = []
    cost = Evaluator.cost
    monkeypatch.setattr(Evaluator, "cost", lambda self, v: calls.append(1) or cost(self, v))
    once = solve_subproblem(task)
    assert len(calls) == once.num_iterations  # the trial points only
    calls.clear()
    monkeypatch.setattr(subproblem, "_LinearizeFirst", lambda evaluator: evaluator)
    twice = solve_subproblem(task)
    assert len(calls) == twice.num_iterations + 1
    # the same step: equal to rounding (the first cost comes from the residual kernel's Jacobian
    # variant, which another CPU's compiler may contract differently)
    assert (once.initial_cost, once.final_cost, once.radius) == pytest.approx(
        (twice.initial_cost, twice.final_cost, twice.radius), rel=1e-12)
    assert all(torch.equal(once.values[n], twice.values[n]) for n in once.values)


# -- inner steps -----------------------------------------------------------------------------
def _sines(n: int = 6) -> Problem:
    """n independent residuals sin(x_i) from x_i = 1.2: the Gauss–Newton step overshoots to
    1.2 − tan 1.2 ≈ −1.37, where the cost is higher, so a large radius is rejected."""
    p = Problem()
    p.add_variable("x", torch.full((n,), 1.2, dtype=torch.float64))
    p.add_residuals(lambda x: torch.sin(x), [("x", torch.arange(n))], name="sin")
    return p


def test_a_rejected_inner_step_is_retried_within_the_epoch():
    problem = _sines()
    for retries in (0, 5):
        m = _minimizer(problem, num_clusters=3, inner_retries=retries)
        part = m.partition(1)
        values = problem.values()
        new, results = m.block_step(values, part, 1e2)
        assert results
        if retries == 0:  # the paper: the epoch's one step was rejected, so nothing moves
            assert not any(r.successful for r in results)
            assert torch.equal(new["x"], values["x"])
        else:
            assert all(r.successful and r.num_accepted_steps == 1 and r.num_iterations > 1 for r in results)
            assert all(r.final_cost < r.initial_cost for r in results)


def test_inner_iterations_count_accepted_steps(ladybug_subset):
    problem = problem_from_scene(load_scene(ladybug_subset))
    finals = {}
    for k in (1, 3):
        m = _minimizer(problem, num_clusters=3, inner_iterations=k)
        part = m.partition(1)
        _, results = m.block_step(problem.values(), part, 1e4)
        assert all(r.num_accepted_steps == k for r in results), [(r.num_accepted_steps, r.num_iterations)
                                                                 for r in results]
        assert all(r.num_iterations <= k + m.dd.inner_retries for r in results)
        finals[k] = sum(r.final_cost for r in results)
    assert finals[3] < finals[1]


def test_options_validate_and_the_paper_preset():
    paper = DecompositionOptions.deeplm_paper()
    assert (paper.separator_rule, paper.inner_iterations, paper.inner_retries, paper.acceleration_depth) == (
        SeparatorRule.PAPER, 1, 0, 0)
    assert paper.num_clusters == 17 and paper.max_num_epochs == 20
    for bad in (dict(inner_iterations=0), dict(inner_retries=-1), dict(acceleration_depth=-1),
                dict(acceleration_depth=1.5), dict(separator_rule="paper", global_reinit=True),
                dict(clustering="louvain")):
        with pytest.raises(ValueError):
            DecompositionOptions(**bad).validate()
    with pytest.raises(ValueError):
        DecompositionOptions(separator_rule="nearest")


def test_ddlm_clustering_is_the_shared_clustering_type():
    from sbax.clustering import ClusteringType
    from sbax.decomposition import DecompositionClustering  # the deprecated name: the same enum

    assert DecompositionOptions(clustering="fixed").clustering is ClusteringType.FIXED
    assert DecompositionClustering.STOCHASTIC is ClusteringType.STOCHASTIC


# -- the epoch's cost and the secant acceleration ----------------------------------------------
def test_chunked_cost_is_the_evaluators_cost(ladybug_subset):
    """Same cost along another summation order (chunks of acceleration.CHUNK residuals): equal to rounding."""
    problem = problem_from_scene(load_scene(ladybug_subset))
    values = problem.values()
    assert chunked_cost(problem, values) == pytest.approx(float(Evaluator(problem).cost(values)), rel=1e-12)
    robust = Problem()
    for name, g in problem.parameter_groups.items():
        robust.add_parameter_group(name, g.values, constant_mask=g.constant_mask, manifold=g.manifold)
    rg = problem.residual_groups[0]
    robust.add_residual_group(rg.name, rg.function, rg.arguments, rg.indices, data=rg.data, loss=parse_loss("huber:2"))
    assert chunked_cost(robust, values) == pytest.approx(float(Evaluator(robust).cost(values)), rel=1e-12)


def test_chunked_residuals_from_the_tables_are_the_gathered_ones(ladybug_subset, monkeypatch):
    """The passes read the parameter tables in place (evaluate_indexed): the same residuals, to the
    bit, as from the gathered rows."""
    problem = problem_from_scene(load_scene(ladybug_subset))
    x0 = problem.values()
    x1 = {n: v * (1 + 1e-3) for n, v in x0.items()}
    cost = chunked_cost(problem, x1)
    moved, moved_cost, _ = secant_extrapolation(problem, x1, [x0])
    monkeypatch.setattr(type(problem.residual_groups[0].function), "evaluate_indexed", lambda *a, **k: None)
    assert chunked_cost(problem, x1) == cost
    gathered, gathered_cost, _ = secant_extrapolation(problem, x1, [x0])
    assert gathered_cost == moved_cost and all(torch.equal(gathered[n], moved[n]) for n in moved)


def test_secant_extrapolation_lowers_the_cost_or_keeps_the_point(ladybug_subset):
    problem = problem_from_scene(load_scene(ladybug_subset))
    x0 = problem.values()
    m = _minimizer(problem, num_clusters=5)
    x1, _ = m.block_step(x0, m.partition(1), 1e4)
    x2, _ = m.block_step(x1, m.partition(2), 1e4)
    c2 = chunked_cost(problem, x2)
    moved, cost, step = secant_extrapolation(problem, x2, [x1, x0])
    assert step.cost == pytest.approx(c2, rel=1e-12) and len(step.beta) == 2
    assert cost <= c2 and cost == pytest.approx(chunked_cost(problem, moved), rel=1e-12)
    assert step.accepted == (cost < c2)
    # No direction (the history is the point itself): nothing to extrapolate along.
    same, cost_same, flat = secant_extrapolation(problem, x2, [x2])
    assert not flat.accepted and cost_same == pytest.approx(c2, rel=1e-12)
    assert all(torch.equal(same[n], x2[n]) for n in x2)


def test_secant_history_reuses_residuals_equal_to_recomputed_ones(ladybug_subset):
    """SecantHistory evaluates each point's residuals once and keeps them: the residuals it keeps
    equal, to the bit, those evaluated again at the point, and its points and costs over several
    epochs are those of secant_extrapolation evaluating every iterate afresh."""
    problem = problem_from_scene(load_scene(ladybug_subset))
    m = _minimizer(problem, num_clusters=5)
    x = problem.values()
    history, fresh = SecantHistory(problem, 2), []
    assert history.cost(x) == chunked_cost(problem, x)
    y, accepted = x, []
    for epoch in range(1, 5):
        history.push(x)
        fresh = [y, *fresh][:2]
        x_bar, _ = m.block_step(x, m.partition(epoch), 1e4)
        x, cost, step = history.extrapolate(x_bar)
        y, cost_fresh, step_fresh = secant_extrapolation(problem, x_bar, fresh)
        assert cost == cost_fresh and step.beta == step_fresh.beta and all(torch.equal(x[n], y[n]) for n in x)
        accepted.append(step.accepted)
        kept, recomputed = history._current, chunked_residuals(problem, x)[0]
        assert len(kept) == len(recomputed) and all(torch.equal(a, b) for a, b in zip(kept, recomputed))
    assert len(history.iterates) == 2 and any(accepted)


def test_acceleration_beats_the_papers_epochs_on_the_subset(ladybug_subset):
    """17 clusters, 8 epochs, on the 1800-point Ladybug subset (49 cameras, 3 a block; 58 % of
    the points separators): measured 5.8 % above LM without the acceleration and 1.1 % with it."""
    problem = problem_from_scene(load_scene(ladybug_subset))
    final = {}
    for depth in (0, 2):
        _, summary = solve(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(
            num_clusters=17, max_num_epochs=8, acceleration_depth=depth)))
        costs = [it.cost for it in summary.iterations]
        assert all(b <= a for a, b in zip(costs, costs[1:]))
        final[depth] = summary.final_cost
    _, lm = solve(problem)
    assert final[2] - lm.final_cost < 0.5 * (final[0] - lm.final_cost), (final, lm.final_cost)


def test_cli_inner_iterations_separator_rule_and_acceleration(ladybug_subset, tmp_path, capsys):
    import json

    from sbax.cli import main

    out = tmp_path / "r.json"
    common = ["solve", str(ladybug_subset), "--method", "ddlm", "--num-clusters", "3", "--max-epochs", "2", "--verbose",
              "0", "--no-progress"]
    assert main([*common, "--inner-iterations", "2", "--inner-retries", "1", "--acceleration-depth", "0",
                 "--separator-rule", "paper", "--report-json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["num_iterations"] == 2 and rep["final_cost"] < 0.1 * rep["initial_cost"]
    capsys.readouterr()
    assert main([*common, "--separator-rule", "paper", "--global-reinit"]) == 2
    assert "separator_rule='points'" in capsys.readouterr().err


# -- stopping ------------------------------------------------------------------------------------
def test_ddlm_stops_on_function_tolerance_with_convergence(ladybug_subset):
    problem = problem_from_scene(load_scene(ladybug_subset))
    _, summary = solve(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(
        num_clusters=3, max_num_epochs=30, function_tolerance=1e-4)))
    assert summary.termination_type == "CONVERGENCE", summary.message
    assert summary.message.startswith("Function tolerance reached")
    assert summary.num_iterations < 30
    last = summary.iterations[-1]
    assert last.cost_change <= 1e-4 * last.cost


# -- global reinitialisation ---------------------------------------------------------------
def test_descriptor_jacobians_match_autodiff(ladybug_problem):
    rg = ladybug_problem.residual_groups[0]
    g = torch.Generator().manual_seed(0)
    for similarity in (False, True):
        fn = TransformedReprojection(rg.function, similarity)
        q = 200
        desc = 0.05 * torch.randn(q, fn.size, generator=g, dtype=torch.float64)
        args = [desc, ladybug_problem.parameter_groups["cameras"].values[rg.indices[0][:q]],
                ladybug_problem.parameter_groups["points"].values[rg.indices[1][:q]]]
        r, Js = fn.evaluate(args, rg.data[:q], jacobians=True)
        r_ad, Js_ad = autodiff_of(fn).evaluate(args, rg.data[:q], jacobians=True)
        torch.testing.assert_close(r, r_ad, rtol=1e-12, atol=1e-12)
        for J, J_ad in zip(Js, Js_ad):
            torch.testing.assert_close(J, J_ad, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("similarity", [False, True])
def test_descriptor_leaves_residuals_inside_blocks_unchanged(ladybug_problem, similarity):
    m = _minimizer(ladybug_problem, num_clusters=5)
    part = m.partition(1)
    d = RigidBlockTransform("cameras", "points", similarity=similarity)
    values = ladybug_problem.values()
    g = torch.Generator().manual_seed(1)
    desc = 0.1 * torch.randn(part.num_blocks + 1, d.size, generator=g, dtype=torch.float64)
    moved = d.apply(values, part, desc)
    ev = Evaluator(ladybug_problem)
    before, after = ev.residuals(values)[0], ev.residuals(moved)[0]
    rg = ladybug_problem.residual_groups[0]
    inside = torch.as_tensor(part.labels["points"] >= 0)[rg.indices[1]]
    torch.testing.assert_close(after[inside], before[inside], rtol=1e-9, atol=1e-7)
    assert (after[~inside] - before[~inside]).abs().max() > 1.0, "residuals to separators do move"
    # And the Eq. 5 residual of a separator row is the residual after moving the block.
    aug, aug_values, _, rows = d.augmented_problem(ladybug_problem, values, part)
    aug_values[DESCRIPTOR_GROUP] = torch.cat([desc[:-1], torch.zeros(1, d.size, dtype=torch.float64)])
    eq5 = Evaluator(aug).residuals(aug_values)[0][torch.as_tensor(rows[0])]
    moved_cams_only = dict(moved)
    moved_cams_only["points"] = values["points"]
    torch.testing.assert_close(eq5, ev.residuals(moved_cams_only)[0][torch.as_tensor(rows[0])], rtol=1e-9, atol=1e-7)


# -- the ball chain (DeepLM Sec. 4.2) -------------------------------------------------------
def test_ball_chain_stochastic_beats_fixed():
    """Same number of epochs (6), two blocks + separators: a new cut every epoch ends at least
    100× lower than the fixed cut, for each of four seeds (measured: 190× to 6000×)."""
    problem = ball_chain.build_problem(100)
    for seed in range(4):
        _, fixed = ball_chain.solve(problem, "fixed", 6, seed=seed)
        _, stochastic = ball_chain.solve(problem, "stochastic", 6, seed=seed)
        assert fixed.final_cost < 1e-3 * fixed.initial_cost, "both converge"
        assert stochastic.final_cost < 0.01 * fixed.final_cost, (seed, stochastic.final_cost, fixed.final_cost)


def test_epochs_are_monotone_and_executor_threads_do_not_change_the_result(ladybug_subset):
    problem = problem_from_scene(load_scene(ladybug_subset))
    o = SolverOptions(method="ddlm", decomposition=DecompositionOptions(num_clusters=5, max_num_epochs=4))
    _, one = solve(problem, o)
    _, two = solve(problem, replace(o, execution=replace(o.execution, num_workers=2)))
    costs = [it.cost for it in one.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    assert [it.cost for it in two.iterations] == costs


def test_ray_executor_needs_ray_or_says_so():
    try:
        import ray

        del ray
    except ImportError:
        with pytest.raises(RuntimeError, match="ray"):
            make_executor("ray")
    with LocalExecutor(2) as ex:
        assert ex.map(lambda x: x * x, [1, 2, 3]) == [1, 4, 9]


# -- ddlm on real data against LM --------------------------------------------------------
# Every real problem in ../shared/data/bal with at least 10 cameras (tests/test_all_real_data.py
# loads them all), with ddlm's defaults, the paper's 20 epochs and 3 clusters (2 blocks), against
# LM's final cost from the same start. The camera-tracking problems (libmv: 333 to 500 cameras
# seeing 26 to 71 points) are slow to solve at all (LM alone: 10 to 50 s) and run as ``slow``.
REAL_AT_3 = [LADYBUG, LADYBUG_SUBSET, DATA / "colmap" / "lund_door_gt"]
REAL_AT_3_SLOW = sorted(DATA.glob("libmv/*.bin")) if DATA.exists() else []


def test_every_real_problem_with_ten_cameras_is_held_to_the_target():
    from tests.test_all_real_data import PROBLEMS

    if not PROBLEMS:
        pytest.skip("no shared data")
    held = {p.resolve() for p in REAL_AT_3 + REAL_AT_3_SLOW}
    for path in PROBLEMS:
        if path.resolve() not in held:
            assert load_scene(path).num_cameras < 10, f"{path} has >= 10 cameras: add it to REAL_AT_3"


def _ratio_to_lm(problem, **dd):
    _, lm = solve(problem)
    _, dd_summary = solve(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(**dd)))
    costs = [it.cost for it in dd_summary.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:]))
    return dd_summary.final_cost / lm.final_cost


@pytest.mark.slow
@pytest.mark.parametrize("path", REAL_AT_3, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_ddlm_within_3_percent_of_lm_at_three_clusters(path):
    """Measured (defaults, 20 epochs, 3 clusters): Ladybug-49 0.2 % above LM, its subset 0.06 %,
    Lund door (which starts at its optimum) 0.0 %; DeepLM as published: 2.6 % and 0.2 %; sbax's
    earlier defaults (no retry, no acceleration): 1.7 % and 0.25 %."""
    ratio = _ratio_to_lm(problem_from_scene(load_scene(require(path))), num_clusters=3)
    assert ratio <= 1.03, ratio


@pytest.mark.slow
@pytest.mark.parametrize("path", REAL_AT_3_SLOW, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_ddlm_within_3_percent_of_lm_on_camera_tracking(path):
    """libmv problem_01/02/03 (333/440/500 cameras, one shared intrinsics block, nearly every
    point a separator): measured 1.5 %, 0.2 %, 1.5 % above LM (earlier defaults: 2.2 %, -, 5.1 %)."""
    ratio = _ratio_to_lm(problem_from_scene(load_scene(path)), num_clusters=3)
    assert ratio <= 1.03, ratio


@pytest.mark.slow
def test_ddlm_within_5_percent_of_lm_on_ladybug_with_17_clusters(ladybug_problem):
    """DeepLM's setting (16 blocks + separators, 20 epochs) on 49 cameras: 3 cameras a block and
    71 % of the points separators. Measured: 2.9 % above LM (the paper's method: 3.3 %; sbax's
    defaults without the acceleration: 8.5 %)."""
    ratio = _ratio_to_lm(ladybug_problem, num_clusters=17)
    assert ratio <= 1.05, ratio


@pytest.mark.slow
def test_global_reinit_close_to_lm_on_ladybug(ladybug_problem):
    """Two blocks + separators and the rigid block descriptors (Eq. 5), 20 epochs. Measured: 0.3 %
    above LM (earlier defaults: 1.4 %)."""
    ratio = _ratio_to_lm(ladybug_problem, num_clusters=3, global_reinit=True)
    assert ratio <= 1.01, ratio


def test_held_points_pair_only_with_themselves_in_the_schur_complement(ladybug_problem):
    """A block's separator points are held constant: SchurStructure leaves out the camera pairs
    only they link, and the elimination skips their products (all zero): the same step as with
    the full pattern (the reference: the structure built as if no point were held)."""
    from sbax.linear_solvers.schur import SparseSchurSolver

    m = _minimizer(ladybug_problem, num_clusters=5)
    part = m.partition(1)
    blocks = m.graph.residual_blocks(part)
    free = {name: lab == 0 for name, lab in part.labels.items()}
    sub, free_local, _ = extract(ladybug_problem, ladybug_problem.values(), free,
                                 [np.flatnonzero(rb == 0) for rb in blocks])
    points = sub.parameter_groups[sub.eliminate]
    lin = Evaluator(sub).linearize(sub.values())
    damping = {n: 1e-2 * v.clamp_min(1e-6) for n, v in lin.jacobian_column_norms_squared().items()}
    held = SparseSchurSolver(sub)
    mask, points.constant_mask = points.constant_mask, None
    try:
        full = SparseSchurSolver(sub)
    finally:
        points.constant_mask = mask
    assert held.structure.point_held.sum() == points.num_blocks - free_local[sub.eliminate].size > 0
    assert full.structure.point_held is None and held.structure.num_blocks_s < full.structure.num_blocks_s
    step, _ = held.solve(lin, damping)
    ref, _ = full.solve(lin, damping)
    for name in ref:
        assert torch.allclose(step[name], ref[name], rtol=1e-9, atol=1e-12 * float(ref[name].abs().max()))
    assert float(step[sub.eliminate][~torch.from_numpy(held.structure.point_held)].abs().max()) > 0
    assert float(step[sub.eliminate][torch.from_numpy(held.structure.point_held)].abs().max()) == 0
