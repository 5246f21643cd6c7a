"""DeepLM's stochastic domain decomposition: partition invariants, sub-problems, descriptors,
the ball chain, and ddlm on real BA data against LM."""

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
    VariableGraph,
    check_partition,
    extract,
)
from sbax.decomposition.descriptors import DESCRIPTOR_GROUP, TransformedReprojection
from sbax.evaluator import Evaluator
from sbax.execution import LocalExecutor, make_executor
from sbax.io.formats import load_scene
from sbax.residuals import autodiff_of
from sbax.solver import SolverOptions, solve
from tests.conftest import LADYBUG, require

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))
import ball_chain  # noqa: E402


@pytest.fixture(scope="module")
def ladybug_problem():
    return problem_from_scene(load_scene(require(LADYBUG)))


def _minimizer(problem, **dd):
    return DomainDecompositionMinimizer(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(**dd)))


# -- partition ---------------------------------------------------------------------------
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
@pytest.mark.slow
@pytest.mark.parametrize("global_reinit, epochs, within", [(False, 20, 0.03), (True, 60, 0.01)])
def test_ddlm_close_to_lm_on_ladybug(ladybug_problem, global_reinit, epochs, within):
    """Two blocks + separators (49 cameras: DeepLM's 16 blocks would leave 3 cameras a block, the
    regime where the paper's Fig. 10b shows the loss rising). Measured: 1.7 % above LM after the
    paper's 20 epochs without reinitialisation; with it 1.4 % after 20 and 0.94 % after 53 epochs."""
    _, lm = solve(ladybug_problem)
    o = SolverOptions(method="ddlm", decomposition=DecompositionOptions(
        num_clusters=3, global_reinit=global_reinit, max_num_epochs=epochs))
    _, dd = solve(ladybug_problem, o)
    assert dd.final_cost <= (1 + within) * lm.final_cost, (dd.final_cost, lm.final_cost)


@pytest.mark.slow
def test_ddlm_close_to_lm_on_the_ladybug_subset(ladybug_subset):
    problem = problem_from_scene(load_scene(ladybug_subset))
    _, lm = solve(problem)
    _, dd = solve(problem, SolverOptions(method="ddlm", decomposition=DecompositionOptions(num_clusters=3)))
    assert dd.final_cost <= 1.03 * lm.final_cost, (dd.final_cost, lm.final_cost)
