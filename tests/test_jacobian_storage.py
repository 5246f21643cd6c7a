"""Mixed precision: Jacobian blocks stored in float32 in a float64 solve (``EvaluatorOptions.jacobian_dtype``).

The stored blocks are float32; every product that reads them widens each entry to float64 first,
so a product from float32 storage equals the same product from the float64 blocks rounded to
float32 (held here to 1e-12 relative: the same float64 arithmetic, up to the kernels' summation
order). The solve itself reaches the float64 solve's cost to a stated tolerance, not exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sbax.ba import BundleAdjustmentOptions, problem_from_scene
from sbax.evaluator import Evaluator, EvaluatorOptions, j_rows, jt_rows_into
from sbax.io.bal import read_bal
from sbax.linear_solvers import LinearSolverOptions
from sbax.linear_solvers.iterative import ImplicitSchur, IterativeSchurSolver
from sbax.linear_solvers.schur import SchurStructure, eliminate
from sbax.minimizers import TrustRegionOptions
from sbax.solver import SolverOptions, solve
from tests.conftest import LADYBUG_SUBSET, require

F32 = EvaluatorOptions(jacobian_dtype=torch.float32)
RTOL = 1e-12


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(float(np.abs(b).max()), 1e-300)
    assert float(np.abs(a - b).max()) <= rtol * scale, float(np.abs(a - b).max()) / scale


@pytest.fixture(scope="module")
def linearizations():
    """(problem, values, float32-storage linearization, float64 linearization with its blocks rounded)."""
    problem = problem_from_scene(read_bal(require(LADYBUG_SUBSET)))
    values = {n: g.values for n, g in problem.parameter_groups.items()}
    narrow = Evaluator(problem, F32).linearize(values)
    rounded = Evaluator(problem).linearize(values)
    for gl in rounded.groups:
        gl.jacobians = [J.to(torch.float32).to(torch.float64) for J in gl.jacobians]
    return problem, values, narrow, rounded


def test_stored_blocks_are_float32_and_the_rest_float64(linearizations):
    problem, values, narrow, _ = linearizations
    wide = Evaluator(problem).linearize(values)
    gl = narrow.groups[0]
    assert [J.dtype for J in gl.jacobians] == [torch.float32, torch.float32]
    assert [J.shape for J in gl.jacobians] == [J.shape for J in wide.groups[0].jacobians]
    assert gl.residuals.dtype == narrow.cost.dtype == torch.float64
    # the cost never reads the stored blocks (reading float32 ones would move it by ~1e-8); 1e-14, not
    # bit for bit, as the chunked case below: another CPU or thread count may sum in another order
    assert float(narrow.cost) == pytest.approx(float(wide.cost), rel=1e-14)
    assert torch.equal(gl.residuals, wide.groups[0].residuals)
    for J, Jw in zip(gl.jacobians, wide.groups[0].jacobians):
        assert torch.equal(J, Jw.to(torch.float32))
    assert all(v.dtype == torch.float64 for v in narrow.gradient.values())


@pytest.mark.parametrize("ba", [dict(loss="huber:1"), dict(fixed_cameras=(0, 3)),
                                dict(rotation_update="manifold")], ids=["huber", "fixed-cameras", "manifold"])
def test_blocks_narrowed_after_their_corrections(ba):
    """Where something is applied to the blocks after evaluation (a robust loss's correction, constant
    entries, a plus-Jacobian) they are evaluated wide chunk by chunk and narrowed as stored: the
    float64 blocks rounded, and the same residuals and cost."""
    from sbax.losses import parse_loss

    scene = read_bal(require(LADYBUG_SUBSET))
    options = BundleAdjustmentOptions(**{**ba, **({"loss": parse_loss(ba["loss"])} if "loss" in ba else {})})
    problem = problem_from_scene(scene, options)
    values = {n: g.values for n, g in problem.parameter_groups.items()}
    evaluator = Evaluator(problem, F32)
    evaluator.NARROW_CHUNK = 4000  # several chunks
    narrow, wide = evaluator.linearize(values), Evaluator(problem).linearize(values)
    assert float(narrow.cost) == pytest.approx(float(wide.cost), rel=1e-14)
    _close(narrow.groups[0].residuals, wide.groups[0].residuals, rtol=1e-15)
    for J, Jw in zip(narrow.groups[0].jacobians, wide.groups[0].jacobians):
        assert J.dtype == torch.float32 and torch.equal(J, Jw.to(torch.float32))


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "torch"])
def test_linearization_products_accumulate_in_float64(linearizations, compiled):
    _, values, narrow, rounded = linearizations
    narrow.use_compiled = rounded.use_compiled = compiled
    narrow._gradient = narrow._column_norms = rounded._gradient = rounded._column_norms = None
    try:
        gen = torch.Generator().manual_seed(0)
        x = {n: torch.randn(v.shape, dtype=torch.float64, generator=gen) for n, v in values.items()}
        y = [torch.randn(gl.residuals.shape, dtype=torch.float64, generator=gen) for gl in narrow.groups]
        _close(narrow.j(x)[0], rounded.j(x)[0])
        for product in ("jt", "gradient", "jacobian_column_norms_squared", "block_diagonal"):
            got = narrow.jt(y) if product == "jt" else getattr(narrow, product)
            want = rounded.jt(y) if product == "jt" else getattr(rounded, product)
            got, want = (got() if callable(got) else got), (want() if callable(want) else want)
            for n in want:
                assert got[n].dtype == torch.float64, (product, n)
                _close(got[n], want[n])
    finally:
        narrow.use_compiled = rounded.use_compiled = True


def test_schur_complement_from_float32_storage(linearizations):
    problem, values, narrow, rounded = linearizations
    damping = {n: torch.full_like(v, 1e-2) for n, v in values.items()}
    for scalar_csr in (True, False):
        structure = SchurStructure(problem, scalar_csr=scalar_csr)
        for got, want in zip(eliminate(structure, narrow, damping)[:4], eliminate(structure, rounded, damping)[:4]):
            assert got.dtype == np.float64
            _close(got, want)


@pytest.mark.parametrize("compiled", [True, False], ids=["numba", "torch"])
def test_implicit_schur_products_from_float32_storage(linearizations, compiled):
    problem, values, narrow, rounded = linearizations
    damping = {n: torch.full_like(v, 1e-2) for n, v in values.items()}
    solver = IterativeSchurSolver(problem)
    ops = [ImplicitSchur(problem, lin, damping, num_threads=2, order_ptr=solver._point_order(lin) if compiled else None)
           for lin in (narrow, rounded)]
    x = {"cameras": torch.randn(values["cameras"].shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))}
    got, want = ops
    _close(got.Cinv, want.Cinv)
    _close(got.apply(x)["cameras"], want.apply(x)["cameras"])
    _close(got.rhs()["cameras"], want.rhs()["cameras"])
    _close(got.back_substitute(x), want.back_substitute(x))
    _close(got.block_diagonal_s()["cameras"], want.block_diagonal_s()["cameras"])
    _close(got.block_diagonal_b()["cameras"], want.block_diagonal_b()["cameras"])


@pytest.mark.parametrize("q", [1001, 5003], ids=["torch", "numba"])
def test_row_products_of_float32_blocks_equal_those_of_the_widened_blocks(q):
    """j_rows and jt_rows_into on float32 blocks (torch in chunks below COMPILED_MIN_ROWS rows, the
    compiled kernels above) against torch's float64 products of the widened blocks."""
    gen = torch.Generator().manual_seed(2)
    J = torch.randn(q, 2, 9, generator=gen).to(torch.float32)
    x = torch.randn(50, 9, dtype=torch.float64, generator=gen)
    y = torch.randn(q, 2, dtype=torch.float64, generator=gen)
    idx = torch.randint(0, 50, (q,), generator=gen)
    got = j_rows(J, x, idx, chunk=100)
    assert got.dtype == torch.float64
    _close(got, torch.einsum("qrd,qd->qr", J.to(torch.float64), x[idx]))
    out = torch.zeros(50, 9, dtype=torch.float64)
    jt_rows_into(out, idx, J, y, num_threads=2)
    _close(out, torch.zeros(50, 9, dtype=torch.float64).index_add_(0, idx, torch.einsum("qrd,qr->qd", J.double(), y)))


@pytest.mark.parametrize("linear_solver", ["iterative-schur", "sparse-schur"])
def test_float32_storage_solve_reaches_the_float64_cost(ladybug_subset, linear_solver):
    """15 LM iterations on the 49-camera subset: the final costs agree to 1e-6 relative."""
    scene = read_bal(ladybug_subset)
    base = SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=15),
                         linear_solver=LinearSolverOptions(type=linear_solver))
    _, wide = solve(problem_from_scene(scene), base)
    _, narrow = solve(problem_from_scene(scene), SolverOptions(**{**base.__dict__, "evaluator": F32}))
    assert narrow.initial_cost == pytest.approx(wide.initial_cost, rel=1e-14)
    assert narrow.final_cost == pytest.approx(wide.final_cost, rel=1e-6)
    assert narrow.final_cost < 0.05 * narrow.initial_cost


@pytest.mark.parametrize("path", [dict(), dict(correct=True), dict(max_dense_cluster_size=1), dict(cluster_solve="cholmod"),
                                  dict(coarse_vectors=8), dict(batched=True)],
                         ids=["dense", "corrected", "mixed", "cholmod", "two-level", "batched"])
def test_stba_cluster_step_from_float32_storage(linearizations, path):
    """STBA's cluster kernels read float32 blocks as they are (no float64 copy of them) and compute
    in float64: the step, split or two-level, equals the one from the float64 blocks rounded to float32."""
    from sbax.linear_solvers.cluster_schur import ClusterSchurSolver
    from sbax.linear_solvers.schur import jacobian_host

    problem, _, narrow, rounded = linearizations
    assert jacobian_host(narrow.groups[0].jacobians[0]).dtype == np.float32  # no widened copy
    cn = rounded.jacobian_column_norms_squared()
    damping = {k: torch.clamp(v, 1e-6, 1e32) * 0.1 for k, v in cn.items()}
    labels = np.arange(problem.parameter_groups["cameras"].num_blocks) % 7
    steps = []
    for lin in (narrow, rounded):
        kw = {k: v for k, v in path.items() if k != "correct"}
        solver = ClusterSchurSolver(problem, **kw)
        solver.set_clustering(labels)
        solver.correct = path.get("correct", False)
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS", summary.message
        steps.append(step)
    for k in steps[1]:
        _close(steps[0][k], steps[1][k], rtol=1e-10)


@pytest.mark.parametrize("method", ["stba", "ddlm"])
def test_float32_storage_runs_stba_and_ddlm(ladybug_subset, method):
    """STBA (its kernels read the float32 blocks) and ddlm (its sub-problems take the same
    evaluator options): 3 iterations / epochs end at the float64 storage's cost to 1e-6."""
    scene = read_bal(ladybug_subset)
    from sbax.decomposition import DecompositionOptions

    base = SolverOptions(method=method, trust_region=TrustRegionOptions(max_num_iterations=3),
                         decomposition=DecompositionOptions(max_num_epochs=2))
    _, wide = solve(problem_from_scene(scene), base)
    _, narrow = solve(problem_from_scene(scene), SolverOptions(**{**base.__dict__, "evaluator": F32}))
    assert narrow.final_cost == pytest.approx(wide.final_cost, rel=1e-6)
    assert narrow.final_cost < narrow.initial_cost


def test_storage_wider_than_the_parameters_is_refused(ladybug_subset):
    problem = problem_from_scene(read_bal(ladybug_subset), BundleAdjustmentOptions(dtype=torch.float32))
    with pytest.raises(ValueError, match="jacobian_dtype"):
        Evaluator(problem, EvaluatorOptions(jacobian_dtype=torch.float64))
    with pytest.raises(ValueError, match="jacobian_dtype"):
        EvaluatorOptions(jacobian_dtype=torch.float16).validate()
    # the same dtype as the parameters: nothing narrowed
    assert Evaluator(problem, EvaluatorOptions(jacobian_dtype=torch.float32)).storage_dtype is None
