"""Every linear solver's step equals the dense reference step (small real problems)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sbax.ba import BundleAdjustmentOptions, problem_from_scene
from sbax.evaluator import Evaluator
from sbax.io.bal import read_bal
from sbax.io.colmap import read_colmap
from sbax.linear_solvers import DenseSolver, LinearSolverOptions, make_linear_solver
from tests.conftest import DATA, LADYBUG_SUBSET, TINY

SOLVERS = [
    LinearSolverOptions(type="sparse-schur"),
    LinearSolverOptions(type="sparse-schur", sparse_library="scipy"),
    LinearSolverOptions(type="sparse-schur", ordering="metis"),
    LinearSolverOptions(type="iterative-schur", preconditioner="jacobi", r_tolerance=1e-14, max_num_iterations=5000),
    LinearSolverOptions(type="iterative-schur", preconditioner="schur-jacobi", r_tolerance=1e-14,
                        max_num_iterations=5000),
    LinearSolverOptions(type="iterative-schur", preconditioner="cluster-jacobi", cluster_size=8, r_tolerance=1e-14,
                        max_num_iterations=5000),
    LinearSolverOptions(type="cg", r_tolerance=1e-14, max_num_iterations=20000),
    LinearSolverOptions(type="sparse-cholesky"),
    LinearSolverOptions(type="sparse-cholesky", sparse_library="scipy"),
]
PROBLEMS = [p for p in TINY if "1-1" not in p.name] + [LADYBUG_SUBSET]


def _damping(lin, lam):
    cn = lin.jacobian_column_norms_squared()
    return {k: torch.clamp(v, 1e-6, 1e32) * lam for k, v in cn.items()}


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.name)
@pytest.mark.parametrize("lam", [1e-4, 1.0])
@pytest.mark.parametrize("options", SOLVERS,
                         ids=lambda o: f"{o.type}-{o.preconditioner}-{o.sparse_library}-{o.ordering}")
def test_step_equals_dense(path, lam, options):
    if not path.exists():
        pytest.skip("data not present")
    problem = problem_from_scene(read_bal(path))
    lin = Evaluator(problem).linearize(problem.values())
    damping = _damping(lin, lam)
    ref, _ = DenseSolver(problem).solve(lin, damping)
    step, summary = make_linear_solver(problem, options).solve(lin, damping, eta=0.0)
    assert step is not None, summary
    num = torch.sqrt(sum(((step[k] - ref[k]) ** 2).sum() for k in ref))
    den = torch.sqrt(sum((ref[k] ** 2).sum() for k in ref))
    assert float(num / den) <= 1e-8, summary


def test_sparse_cholesky_equals_dense_on_a_pose_graph():
    """Nothing eliminated, one group used twice by each residual, the first pose constant."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))
    import pose_graph

    problem = pose_graph.build_problem(60)
    lin = Evaluator(problem).linearize(problem.values())
    for lam in (1e-4, 1.0):
        damping = _damping(lin, lam)
        ref, _ = DenseSolver(problem).solve(lin, damping)
        for library in ("cholmod", "scipy"):
            step, summary = make_linear_solver(problem, LinearSolverOptions(type="sparse-cholesky", sparse_library=library)).solve(lin, damping)
            assert step is not None, summary
            torch.testing.assert_close(step["poses"], ref["poses"], rtol=1e-9, atol=1e-12)


def test_shared_intrinsics_schur_equals_dense():
    """COLMAP: poses and intrinsics shared across images are both on the camera side of the Schur complement."""
    folder = DATA / "colmap" / "crane_mast_8imgs"
    if not folder.exists():
        pytest.skip("data not present")
    problem = problem_from_scene(read_colmap(folder), BundleAdjustmentOptions(refine_principal_point=True))
    lin = Evaluator(problem).linearize(problem.values())
    damping = _damping(lin, 1e-3)
    ref, _ = DenseSolver(problem).solve(lin, damping)
    for options in SOLVERS[:2] + [SOLVERS[4]]:
        step, summary = make_linear_solver(problem, options).solve(lin, damping, eta=0.0)
        num = torch.sqrt(sum(((step[k] - ref[k]) ** 2).sum() for k in ref))
        den = torch.sqrt(sum((ref[k] ** 2).sum() for k in ref))
        assert float(num / den) <= 1e-8, (options.type, summary)


def _random_upper_blocks(nb: int, d: int, density: float, seed: int):
    """A random upper block triangle in block-CSR order (diagonal blocks present and symmetric) and
    the dense symmetric matrix it stands for: (row_ptr, col, blocks [k, d, d], rows of the blocks, dense)."""
    import numpy as np
    import scipy.sparse as sp

    U = sp.triu(sp.random(nb, nb, density=density, random_state=seed + 3) + sp.identity(nb), format="csr")
    U.sort_indices()
    row_ptr, col = U.indptr.astype(np.int64), U.indices.astype(np.int64)
    blocks = np.random.default_rng(seed).normal(size=(col.size, d, d))
    rows = np.repeat(np.arange(nb), np.diff(row_ptr))
    blocks[rows == col] = blocks[rows == col] + blocks[rows == col].transpose(0, 2, 1)  # symmetric diagonal blocks
    dense = np.zeros((nb * d, nb * d))
    for k, (i, j) in enumerate(zip(rows, col)):
        dense[i * d:(i + 1) * d, j * d:(j + 1) * d] = blocks[k]
        dense[j * d:(j + 1) * d, i * d:(i + 1) * d] = blocks[k].T
    return row_ptr, col, blocks, rows, dense


def test_symmetric_block_csc_matches_a_dense_assembly():
    """The CSC gather of the block storage reproduces the full symmetric matrix."""
    import numpy as np
    import scipy.sparse as sp

    from sbax.linear_solvers.schur import symmetric_block_csc

    nb, d = 40, 3
    row_ptr, col, blocks, _, dense = _random_upper_blocks(nb, d, 0.2, 0)
    perm, indices, indptr = symmetric_block_csc(row_ptr, col, d, nb)
    A = sp.csc_matrix((blocks.reshape(-1)[perm], indices, indptr), shape=dense.shape)
    assert np.array_equal(A.toarray(), dense)


@pytest.mark.parametrize("num_threads", [1, 2])
def test_scalar_csr_layout_is_the_block_layout_rearranged(ladybug_subset, num_threads):
    """The CHOLMOD path's S (the kernel writing the scalar CSR of the upper block triangle, read
    as the lower triangle) holds exactly the values of the block layout's full matrix, its
    diagonal where ``diag_pos`` says, and no gathered copy."""
    import numpy as np
    import scipy.sparse as sp

    from sbax.linear_solvers.schur import SchurStructure, eliminate

    problem = problem_from_scene(read_bal(ladybug_subset))
    lin = Evaluator(problem).linearize(problem.values())
    damping = _damping(lin, 1e-2)
    blocks, csr = SchurStructure(problem), SchurStructure(problem, scalar_csr=True)
    assert csr.scalar_csr and not blocks.scalar_csr and not hasattr(csr, "csc_perm")
    S_b, rhs_b, *_ = eliminate(blocks, lin, damping, num_threads)
    S_c, rhs_c, *_ = eliminate(csr, lin, damping, num_threads)
    assert S_c.size == S_b.size  # the same values, rearranged
    np.testing.assert_array_equal(rhs_c, rhs_b)
    full = blocks.matrix(S_b)
    view = csr.matrix(S_c)
    assert np.shares_memory(view.data, S_c)
    # the lower triangle CHOLMOD reads holds the same values, bit for bit, as the full gather's
    np.testing.assert_array_equal(sp.tril(view).toarray(), sp.tril(full).toarray())
    np.testing.assert_array_equal(S_c[csr.diag_pos], S_b[blocks.diag_pos])
    np.testing.assert_array_equal(S_c[csr.diag_pos], full.diagonal())


def test_upper_scalar_csr_against_a_dense_assembly():
    import numpy as np
    import scipy.sparse as sp

    from sbax.linear_solvers.schur import lower_triangle_matrix, upper_scalar_csr

    nb, d = 30, 4
    row_ptr, col, blocks, rows, dense = _random_upper_blocks(nb, d, 0.25, 1)
    indptr, indices, diag_pos = upper_scalar_csr(row_ptr, col, d, nb)
    values = np.empty(col.size * d * d)  # the layout, written block by block as the kernel does
    for k, b in enumerate(rows):
        start, ld = row_ptr[b] * d * d + (k - row_ptr[b]) * d, (row_ptr[b + 1] - row_ptr[b]) * d
        for y in range(d):
            values[start + y * ld : start + y * ld + d] = blocks[k, y]
    A = lower_triangle_matrix(values, indptr, indices, nb * d)
    assert np.array_equal(sp.tril(A).toarray(), np.tril(dense))
    assert np.array_equal(values[diag_pos], np.diag(dense))
    with pytest.raises(ValueError, match="diagonal block"):
        upper_scalar_csr(row_ptr, np.roll(col, 1), d, nb)
    reference = upper_scalar_csr(row_ptr, col, d, nb, compiled=False)  # NumPy's scatter: the same arrays
    for got, want in zip((indptr, indices, diag_pos), reference):
        assert got.dtype == want.dtype and np.array_equal(got, want)


def _observations(num_cams: int, num_points: int, q: int, seed: int):
    """Random observations (point, camera), some cameras seen twice by a point, some points held."""
    rng = np.random.default_rng(seed)
    e_idx = rng.integers(0, num_points, q)
    cam = np.minimum(rng.geometric(0.05, q) + e_idx % num_cams, num_cams - 1)  # banded, as a sequence
    held = rng.random(num_points) < 0.2
    return e_idx.astype(np.int64), cam.astype(np.int64), held


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_compact_structure_equals_the_reference(seed):
    """The kernels' observation order, point runs and camera-pair rows (both the dense table and
    the marker sweeps) are NumPy's lexsort and SciPy's triu(M Mᵀ + I), with and without held points."""
    from sbax.kernels import HAVE_NUMBA
    from sbax.linear_solvers.schur import _compact_structure

    if not HAVE_NUMBA:
        pytest.skip("numba is not importable: only the reference path exists")
    from sbax.kernels.structure import camera_pair_rows, point_major_order

    num_cams, num_points = (7, 40, 300)[seed], (30, 500, 4000)[seed]
    e_idx, cam, held = _observations(num_cams, num_points, 8 * num_points, seed)
    for mask in (held, None):
        want = _compact_structure(e_idx, cam, num_points, num_cams, mask, compiled=False)
        got = _compact_structure(e_idx, cam, num_points, num_cams, mask, compiled=True)
        for g, w in zip(got, want):
            assert g.dtype == w.dtype and np.array_equal(g, w)
        order, ptr, by_cam, cam_ptr = point_major_order(e_idx, cam, num_points, num_cams)
        swept = camera_pair_rows(order, ptr, by_cam, cam_ptr, cam, e_idx,
                                 mask if mask is not None else np.zeros(num_points, dtype=bool), num_cams, 0)
        assert np.array_equal(swept[0], want[2]) and np.array_equal(swept[1], want[3])


@pytest.mark.parametrize("lam", [1e-4, 1.0])
def test_compiled_implicit_schur_equals_torch(ladybug_subset, lam):
    """The iterative Schur operator with the observations ordered by point (numba: point blocks, product,
    right-hand side, back substitution, no [q, ·] temporaries) against torch's on the same linearization."""
    from sbax.linear_solvers.iterative import ImplicitSchur, IterativeSchurSolver

    problem = problem_from_scene(read_bal(ladybug_subset))
    lin = Evaluator(problem).linearize(problem.values())
    damping = _damping(lin, lam)
    order = IterativeSchurSolver(problem)._point_order(lin)
    fast = ImplicitSchur(problem, lin, damping, num_threads=2, order_ptr=order)
    ref = ImplicitSchur(problem, lin, damping, num_threads=2)
    assert fast.ok and ref.ok and fast.apply != ref.apply

    def close(a, b):
        assert float((a - b).norm() / b.norm()) <= 1e-12

    close(fast.Cinv, ref.Cinv)
    x = {"cameras": torch.randn(problem.parameter_groups["cameras"].values.shape, dtype=torch.float64,
                                generator=torch.Generator().manual_seed(3))}
    close(fast.apply(x)["cameras"], ref.apply(x)["cameras"])
    close(fast.rhs()["cameras"], ref.rhs()["cameras"])
    close(fast.back_substitute(x), ref.back_substitute(x))


def test_compiled_point_blocks_report_a_singular_point():
    """A point seen once, undamped, has a rank-2 block: the compiled path reports it as torch's does."""
    from sbax.kernels.cluster import physical_point_inverses

    V = torch.randn(3, 2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4)).numpy()
    order, ptr = np.array([0, 1, 2]), np.array([0, 2, 3])  # point 0: two observations, point 1: one
    damp = np.zeros((2, 3))
    Cinv, ok = physical_point_inverses(V, order, ptr, damp)
    assert not ok
    Cinv, ok = physical_point_inverses(V, order, ptr, damp + 1e-3)
    C0 = V[0].T @ V[0] + V[1].T @ V[1] + 1e-3 * np.eye(3)
    assert ok and np.allclose(Cinv[0] @ C0, np.eye(3), atol=1e-9)


def test_iterative_schur_keeps_no_linearization_alive(ladybug_subset):
    """The compiled operator's closures hold no cycle: once a step is solved, dropping the linearization
    frees it at once (without the cycle collector), so an LM iteration never holds two Jacobians."""
    import gc
    import weakref

    problem = problem_from_scene(read_bal(ladybug_subset))
    solver = make_linear_solver(problem, LinearSolverOptions(type="iterative-schur", preconditioner="schur-jacobi"))
    lin = Evaluator(problem).linearize(problem.values())
    step, summary = solver.solve(lin, _damping(lin, 1e-2))
    assert step is not None, summary
    gone = weakref.ref(lin)
    gc.disable()
    try:
        del lin
        assert gone() is None
    finally:
        gc.enable()


def test_banded_structure_rule():
    """The envelope rule: a band (every row's blocks next to its diagonal) is banded, a structure with
    far links is not, and the measure is that of the lower triangle's columns."""
    from sbax.linear_solvers.schur import banded

    def rows(blocks_per_row: list[list[int]]):
        return np.cumsum([0] + [len(b) for b in blocks_per_row]), np.concatenate([np.array(b) for b in blocks_per_row])

    assert banded(*rows([[0, 1, 2], [1, 2, 3], [2, 3], [3]]))  # envelope = its 9 blocks
    assert not banded(*rows([[0, 3], [1], [2], [3]]))  # 4 + 1 + 1 + 1 = 7 against 5 blocks
    assert banded(*rows([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 8], [8, 9], [9, 11], [10], [11]]))
    assert not banded(np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64))


@pytest.mark.parametrize("kind", ["sequential", "community"])
def test_a_banded_reduced_system_is_factored_in_its_natural_order(kind):
    """A sequential scene's reduced camera system is a band: CHOLMOD factors it in the natural order
    (no analysis of an ordering); a community scene's is not and keeps CHOLMOD's choice. The step is
    the one AMD's ordering gives, to rounding."""
    from sbax.linear_solvers.schur import banded
    from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene

    scene = perturb_scene(generate_scene(SynthSpec(kind=SceneKind(kind), num_cameras=60, num_points=3000, seed=1)),
                          point_sigma=0.05, camera_sigma=0.05, seed=1)
    problem = problem_from_scene(scene)
    lin = Evaluator(problem).linearize(problem.values())
    damping = _damping(lin, 1e-3)
    chosen = make_linear_solver(problem, LinearSolverOptions())
    amd = make_linear_solver(problem, LinearSolverOptions(ordering="amd"))
    step, summary = chosen.solve(lin, damping)
    ref, _ = amd.solve(lin, damping)
    st = chosen.structure
    assert banded(st.block_row_ptr, st.block_col) == (kind == "sequential")
    assert chosen.ordering_used == ("natural" if kind == "sequential" else "default") and amd.ordering_used == "amd"
    for name in ref:
        torch.testing.assert_close(step[name], ref[name], rtol=1e-9, atol=1e-12)
