"""A small problem's dense J (``DenseLinearization``) against the block products of
``Linearization``, and the dense solver's NumPy path against its torch (CUDA) path."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

import sbax
from sbax.evaluator import DenseColumns, DenseLinearization, Evaluator, Linearization
from sbax.linear_solvers import DenseSolver
from sbax.losses import HuberLoss

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import pose_graph  # noqa: E402


def _problems():
    """A pose graph (one group used twice by every residual, the first pose constant), the same
    with a Huber loss (corrected blocks), and a Rosenbrock chain (indices 0..k-1)."""
    plain = pose_graph.build_problem(12)
    robust = pose_graph.build_problem(12)
    robust.residual_groups[0].loss = HuberLoss(0.5)
    chain = sbax.Problem()
    chain.add_variable("x", torch.tensor([[-1.2, 1.0], [0.3, -0.7], [2.0, 1.5]], dtype=torch.float64))
    chain.add_residuals(lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], 1), [("x", [0, 1, 2])])
    return {"pose-graph": plain, "pose-graph-huber": robust, "rosenbrock-chain": chain}


def _close(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["pose-graph", "pose-graph-huber", "rosenbrock-chain"])
def test_dense_products_equal_the_block_products(name):
    problem = _problems()[name]
    values = {n: v + 0.05 * torch.randn_like(v, generator=torch.Generator().manual_seed(1)) if v.is_floating_point()
              else v for n, v in problem.values().items()}
    blocks = Evaluator(problem).linearize(values)
    dense = Evaluator(problem, dense=True).linearize(values)
    assert type(blocks) is Linearization and isinstance(dense, DenseLinearization)
    assert dense.J.shape == (sum(gl.residuals.numel() for gl in blocks.groups), problem.num_parameters)
    _close(dense.gradient, blocks.gradient)
    _close(dense.jacobian_column_norms_squared(), blocks.jacobian_column_norms_squared())
    gen = torch.Generator().manual_seed(2)
    x = {n: torch.randn(g.values.shape, dtype=torch.float64, generator=gen) for n, g in problem.parameter_groups.items()}
    for got, want in zip(dense.j(x), blocks.j(x)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    ys = [torch.randn(gl.residuals.shape, dtype=torch.float64, generator=gen) for gl in blocks.groups]
    _close(dense.jt(ys), blocks.jt(ys))


def _numpy_and_torch_steps(problem):
    """(the dense linearization, the NumPy solve's step and summary, the torch-path solver, its step) at
    the problem's values, with LM's damping at λ = 1e-3."""
    lin = Evaluator(problem, dense=True).linearize(problem.values())
    damping = {k: torch.clamp(v, 1e-6, 1e32) * 1e-3 for k, v in lin.jacobian_column_norms_squared().items()}
    step, summary = DenseSolver(problem).solve(lin, damping)
    reference = DenseSolver(problem)
    reference.use_numpy = False
    ref, _ = reference.solve(Evaluator(problem).linearize(problem.values()), damping)
    return lin, step, summary, reference, ref


@pytest.mark.parametrize("name", ["pose-graph", "pose-graph-huber", "rosenbrock-chain"])
def test_the_numpy_dense_solve_equals_the_torch_one(name):
    problem = _problems()[name]
    lin, step, summary, reference, ref = _numpy_and_torch_steps(problem)
    assert isinstance(reference._normal[1], torch.Tensor)  # the torch path really ran
    _close(step, ref)
    # its model decrease is the loop's −(r + ½ JΔ)ᵀ JΔ
    Js = lin.j(step)
    loop_model = -float(sum(((gl.residuals + 0.5 * y) * y).sum() for gl, y in zip(lin.groups, Js)))
    assert summary.model_cost_change == pytest.approx(loop_model, rel=1e-10)


def test_a_retried_step_reuses_the_normal_matrix_and_the_old_one_is_freed():
    import gc
    import weakref

    problem = _problems()["rosenbrock-chain"]
    solver = DenseSolver(problem)
    lin = Evaluator(problem, dense=True).linearize(problem.values())
    damping = {k: torch.ones_like(v) for k, v in lin.jacobian_column_norms_squared().items()}
    solver.solve(lin, damping)
    H = solver._normal[1]
    solver.solve(lin, {k: 2 * v for k, v in damping.items()})
    assert solver._normal[1] is H  # the same point: JᵀJ not rebuilt
    gone = weakref.ref(lin)
    del lin
    gc.collect()
    assert gone() is None  # the solver's cache does not keep the linearization alive


def test_large_problems_keep_the_blocks():
    problem = pose_graph.build_problem(12)
    rows = sum(rg.num_residuals * rg.function.residual_dim for rg in problem.residual_groups)
    assert DenseColumns.fits(problem)
    old = DenseColumns.MAX_ENTRIES
    try:
        DenseColumns.MAX_ENTRIES = rows * problem.num_parameters - 1
        assert type(Evaluator(problem, dense=True).linearize(problem.values())) is Linearization
    finally:
        DenseColumns.MAX_ENTRIES = old


def test_the_lapack_solve_reports_a_matrix_that_is_not_positive_definite():
    problem = _problems()["rosenbrock-chain"]
    lin = Evaluator(problem, dense=True).linearize(problem.values())
    solver = DenseSolver(problem)
    damping = {k: -10.0 * torch.ones_like(v) - v for k, v in lin.jacobian_column_norms_squared().items()}
    step, summary = solver.solve(lin, damping)
    assert step is None and summary.termination == "FAILURE" and "leading minor" in summary.message
    # the same solver still solves a good system after it (the LAPACK routines are kept per dtype)
    step, summary = solver.solve(lin, {k: torch.ones_like(v) for k, v in damping.items()})
    assert step is not None and summary.termination == "SUCCESS"


def test_float32_problems_take_the_single_precision_routines():
    problem = _problems()["rosenbrock-chain"].to(dtype=torch.float32)
    _, step, _, _, ref = _numpy_and_torch_steps(problem)
    assert step["x"].dtype == torch.float32
    torch.testing.assert_close(step["x"], ref["x"], rtol=1e-4, atol=1e-5)


def test_unflatten_numpy_is_unflatten():
    import numpy as np

    from sbax.linear_solvers.base import TangentLayout

    problem = pose_graph.build_problem(5)
    layout = TangentLayout(problem)
    vec = np.arange(layout.size, dtype=np.float64)
    _close(layout.unflatten_numpy(vec), layout.unflatten(torch.from_numpy(vec)))


def test_a_solve_from_values_that_require_grad_leaves_no_graph():
    """The loop runs without autograd: values that require grad give the same solve, and the
    values it returns carry no graph."""
    problem = _problems()["rosenbrock-chain"]
    _, plain = sbax.solve(problem)
    problem.parameter_groups["x"].values = problem.parameter_groups["x"].values.clone().requires_grad_(True)
    values, summary = sbax.solve(problem)
    assert values["x"].grad_fn is None
    assert summary.num_iterations == plain.num_iterations
    assert summary.final_cost == pytest.approx(plain.final_cost, rel=1e-12, abs=1e-300)


def _perturbed(problem, seed):
    gen = torch.Generator().manual_seed(seed)
    return {n: v + 0.05 * torch.randn(v.shape, dtype=v.dtype, generator=gen) for n, v in problem.values().items()}


def _same_linearization(a, b) -> None:
    """Two linearizations by the same replicated pass of the same rows: equal to the bit on any CPU."""
    assert float(a.cost) == float(b.cost)
    for ga, gb in zip(a.groups, b.groups):
        assert torch.equal(ga.residuals, gb.residuals)
        for ja, jb in zip(ga.jacobians, gb.jacobians):
            assert torch.equal(ja, jb)


@pytest.mark.parametrize("name", ["pose-graph", "pose-graph-huber", "rosenbrock-chain"])
def test_a_cost_kept_for_the_jacobian_pass_gives_the_same_linearization(name):
    """The cost's forward pass kept for the Jacobian pass of the same point (a small problem's accepted
    step) gives the linearization a fresh evaluator gives, bit for bit; one of other values, or of
    values modified in place since, is not used."""
    problem = _problems()[name]
    ev = Evaluator(problem, dense=True)
    assert ev.defer_jacobians
    ev.linearize(problem.values())  # the first Jacobian pass finds that the replicated pass works
    a, b = _perturbed(problem, 1), _perturbed(problem, 2)
    # the kept pass is the replicated rows' (as the Jacobian pass evaluates them): the plain pass's cost to
    # rounding (vectorised sin and cos may round an array's tail rows apart on another CPU)
    assert float(ev.cost(a)) == pytest.approx(float(Evaluator(problem).cost(a)), rel=1e-13)
    assert ev._deferred is not None
    _same_linearization(ev.linearize(a), Evaluator(problem, dense=True).linearize(a))
    ev.cost(a)
    _same_linearization(ev.linearize(b), Evaluator(problem, dense=True).linearize(b))  # another point
    ev.cost(b)
    next(iter(b.values())).add_(0.01)  # modified in place after its cost was taken
    assert ev._take_deferred(b) is None
    ev.cost(b)
    _same_linearization(ev.linearize(b), Evaluator(problem, dense=True).linearize(b))


def test_a_small_solve_calls_the_function_once_per_point(monkeypatch):
    """Rosenbrock through the API: every point is evaluated once (an accepted step's point is not
    evaluated again for its Jacobian), and the iterations are those of the solve without it."""
    def solve():
        problem = _problems()["rosenbrock-chain"]
        fn = problem.residual_groups[0].function
        calls, inner = [0], fn.fn

        def counted(*args):
            calls[0] += 1
            return inner(*args)

        fn.fn = counted
        _, summary = sbax.solve(problem, sbax.SolverOptions(method="lm"))
        return calls[0], summary

    calls, summary = solve()
    monkeypatch.setattr(Evaluator, "defer_jacobians", property(lambda self: False))
    plain_calls, plain = solve()
    steps = [it for it in summary.iterations if it.iteration > 0]
    assert calls == 2 + sum(it.step_is_valid for it in steps)  # the start's cost and Jacobian pass, then one per step
    assert plain_calls == calls + sum(it.step_is_successful for it in steps)
    assert [it.cost for it in summary.iterations] == pytest.approx([it.cost for it in plain.iterations], rel=1e-13)
    assert summary.final_cost == pytest.approx(plain.final_cost, rel=1e-12, abs=1e-30)
