"""STBA's cluster-diagonal reduced camera system against the explicitly split system built densely."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.evaluator import Evaluator
from sbax.io.bal import read_bal
from sbax.linear_solvers.base import LinearSolverOptions
from sbax.linear_solvers.cluster_schur import ClusterSchurSolver, padded_cluster_size, solve_cluster_systems
from sbax.linear_solvers.schur import SparseSchurSolver
from tests.conftest import DATA

TINY = DATA / "tiny" / "dubrovnik-3-7-pre.txt"


def _setup(path, lam=1e-3):
    problem = problem_from_scene(read_bal(path))
    lin = Evaluator(problem).linearize(problem.values())
    cn = lin.jacobian_column_norms_squared()
    damping = {k: torch.clamp(v, 1e-6, 1e32) * lam for k, v in cn.items()}
    return problem, lin, damping


def _dense_split_system(problem, lin, damping, labels, corrected_gradient=None):
    """Builds J' = [J_c, J'_p] with one virtual point per (point, cluster), H' = J'ᵀJ' + D', and its Schur complement.

    ``corrected_gradient`` [nv, 3] replaces the virtual points' gradient (the steepest-descent correction)."""
    rg = problem.residual_groups[0]
    cam, pt = (i.numpy() for i in rg.indices)
    Jc, Jp = (J.numpy() for J in lin.groups[0].jacobians)
    r = lin.groups[0].residuals.numpy()
    m = problem.parameter_groups["cameras"].num_blocks
    keys = pt * (labels.max() + 1) + labels[cam]
    uniq, vid = np.unique(keys, return_inverse=True)
    nv = uniq.size
    q = cam.size
    J = np.zeros((2 * q, 9 * m + 3 * nv))
    for i in range(q):  # tiny problem: an explicit loop is the clearest reference
        J[2 * i : 2 * i + 2, 9 * cam[i] : 9 * cam[i] + 9] = Jc[i]
        J[2 * i : 2 * i + 2, 9 * m + 3 * vid[i] : 9 * m + 3 * vid[i] + 3] = Jp[i]
    H = J.T @ J
    g = J.T @ r.reshape(-1)
    d_cam = damping["cameras"].numpy().reshape(-1)
    cn_p = lin.jacobian_column_norms_squared()["points"].numpy()
    d_pt = damping["points"].numpy()
    phys = uniq // (labels.max() + 1)
    cn_v = np.diag(H)[9 * m :].reshape(nv, 3)
    d_v = d_pt[phys] * cn_v / cn_p[phys]
    H[np.arange(9 * m), np.arange(9 * m)] += d_cam
    H[9 * m + np.arange(3 * nv), 9 * m + np.arange(3 * nv)] += d_v.reshape(-1)
    B, E, C = H[: 9 * m, : 9 * m], H[: 9 * m, 9 * m :], H[9 * m :, 9 * m :]
    if corrected_gradient is not None:
        g[9 * m :] = corrected_gradient.reshape(-1)
    S = B - E @ np.linalg.solve(C, E.T)
    b = -g[: 9 * m] + E @ np.linalg.solve(C, g[9 * m :])
    return S, b


# dense: every cluster by dense Cholesky; max_dense_cluster_size=1: the 2- and 3-camera clusters
# through the CHOLMOD path beside dense singletons; cholmod: every cluster through CHOLMOD.
SOLVE_PATHS = [dict(), dict(max_dense_cluster_size=1), dict(cluster_solve="cholmod"),
               dict(batched=True)]  # batched: the CUDA path


@pytest.mark.parametrize("path", SOLVE_PATHS, ids=["dense", "mixed", "cholmod", "batched"])
@pytest.mark.parametrize("labels", [np.array([0, 1, 2]), np.array([0, 0, 1]), np.array([0, 0, 0]), np.array([4, 1, 4])],
                         ids=str)
def test_cluster_blocks_equal_dense_split_system(labels, path):
    if not TINY.exists():
        pytest.skip("data not present")
    problem, lin, damping = _setup(TINY)
    solver = ClusterSchurSolver(problem, **path)
    solver.set_clustering(labels)
    A, b = solver.reduced_camera_system(lin, damping)
    S_ref, b_ref = _dense_split_system(problem, lin, damping, labels)
    assert np.allclose(A.toarray(), S_ref, rtol=1e-10, atol=1e-8 * np.abs(S_ref).max())
    assert np.allclose(b, b_ref, rtol=1e-10, atol=1e-10 * np.abs(b_ref).max())
    # Blocks between different clusters are exactly zero.
    dense = A.toarray()
    for i in range(3):
        for j in range(3):
            if labels[i] != labels[j]:
                assert not dense[9 * i : 9 * i + 9, 9 * j : 9 * j + 9].any()


@pytest.mark.parametrize("path", SOLVE_PATHS[::2], ids=["dense", "cholmod"])
def test_one_cluster_is_the_exact_schur_step(ladybug_subset, path):
    problem, lin, damping = _setup(ladybug_subset)
    ref, _ = SparseSchurSolver(problem).solve(lin, damping)
    step, _ = ClusterSchurSolver(problem, **path).solve(lin, damping)
    for k in ref:
        assert float((step[k] - ref[k]).norm() / ref[k].norm()) <= 1e-10


@pytest.mark.parametrize("correct", [False, True], ids=["plain", "corrected"])
def test_solve_paths_agree_on_a_real_clustering(ladybug_subset, correct):
    """Dense batched Cholesky (clusters of several size classes, padded) and CHOLMOD give the same step,
    and the step solves the dense split system (Eq. 13) with the point step of Eq. 15."""
    problem, lin, damping = _setup(ladybug_subset, lam=0.3)
    labels = np.where(np.arange(49) < 40, np.arange(49) % 7,
                      np.arange(49) - 33)  # 7 clusters of 5-6 cameras, 9 singletons
    steps = []
    for path in SOLVE_PATHS:
        solver = ClusterSchurSolver(problem, **path)
        solver.set_clustering(labels)
        solver.correct = correct
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS" and solver.num_clusters == 16
        steps.append(step)
    for step in steps[1:]:
        for k in step:
            assert float((step[k] - steps[0][k]).norm() / steps[0][k].norm()) <= 1e-9
    A, b = solver.reduced_camera_system(lin, damping)
    dc = steps[0]["cameras"].numpy().reshape(-1)
    assert np.linalg.norm(A @ dc - b) <= 1e-9 * np.linalg.norm(b)
    # Eq. 15: the point step minimises the full damped model for that camera step.
    _, de_ref = _point_step_reference(problem, lin, damping, steps[0]["cameras"])
    assert torch.allclose(steps[0]["points"], de_ref, rtol=1e-9, atol=1e-12)



def test_padded_size_classes_give_the_same_step(ladybug_subset):
    """A 35-camera cluster is padded to 36 where clusters are batched by size class (the CUDA
    path, run here on the CPU); the step equals the unpadded per-cluster one and CHOLMOD's."""
    problem, lin, damping = _setup(ladybug_subset, lam=0.3)
    labels = np.where(np.arange(49) < 35, 0, 1 + np.arange(49) % 2)
    steps = []
    for path in (dict(), dict(batched=True), dict(cluster_solve="cholmod")):
        solver = ClusterSchurSolver(problem, **path)
        solver.set_clustering(labels)
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS" and solver.num_clusters == 3
        sizes = [g[2] for g in solver.groups]
        if path.get("batched"):
            assert 36 in sizes and sum(len(b.pad_index) for b in solver.batches) == 9  # one padding camera, its 9 diagonal entries
        elif not path:
            assert 35 in sizes and sum(len(b.pad_index) for b in solver.batches) == 0
        steps.append(step)
    for step in steps[1:]:
        for k in step:
            assert float((step[k] - steps[0][k]).norm() / steps[0][k].norm()) <= 1e-9

def _point_step_reference(problem, lin, damping, dc):
    rg = problem.residual_groups[0]
    cam, pt = rg.indices
    Jc, Jp = lin.groups[0].jacobians
    n = problem.parameter_groups["points"].num_blocks
    C = (torch.zeros(n, 3, 3, dtype=torch.float64).index_add_(0, pt, Jp.transpose(1, 2) @ Jp)
         + torch.diag_embed(damping["points"]))
    y = torch.einsum("qrd,qd->qr", Jc, dc[cam])
    z = torch.zeros(n, 3, dtype=torch.float64).index_add_(0, pt, torch.einsum("qre,qr->qe", Jp, y))
    return C, torch.linalg.solve(C, -lin.gradient["points"] - z)


@pytest.mark.parametrize("path", SOLVE_PATHS, ids=["dense", "mixed", "cholmod", "batched"])
def test_corrected_right_hand_side_equals_dense_split_system(path):
    """The kernel's closed-form correction gives the b' of the split system with g' = g − Aᵀν (Eq. 9)."""
    if not TINY.exists():
        pytest.skip("data not present")
    problem, lin, damping = _setup(TINY, lam=0.5)
    labels = np.array([0, 1, 1])
    solver = ClusterSchurSolver(problem, **path)
    solver.set_clustering(labels)
    solver.correct = True
    V = lin.groups[0].jacobians[1].numpy()
    r = lin.groups[0].residuals.numpy()
    cn_v = np.zeros((solver.num_virtual, 3))
    np.add.at(cn_v, solver.vid, np.einsum("qrd,qrd->qd", V, V))
    cn_p = lin.jacobian_column_norms_squared()["points"].numpy()[solver.vpoint]
    damp_v = damping["points"].numpy()[solver.vpoint] * cn_v / cn_p
    # the reference numbering of virtual points is np.unique's (point, cluster) order
    camera_of_vpoint = problem.residual_groups[0].indices[0].numpy()[solver.order[solver.vptr[:-1]]]
    keys = solver.vpoint * (labels.max() + 1) + labels[camera_of_vpoint]
    g_ref = solver.corrected_point_gradient(V, r, cn_v, damp_v)[np.argsort(keys)]
    A, b = solver.reduced_camera_system(lin, damping)
    S_ref, b_ref = _dense_split_system(problem, lin, damping, labels, corrected_gradient=g_ref)
    assert np.allclose(A.toarray(), S_ref, rtol=1e-10, atol=1e-8 * np.abs(S_ref).max())
    assert np.allclose(b, b_ref, rtol=1e-10, atol=1e-10 * np.abs(b_ref).max())
    solver.correct = False
    _, b_plain = solver.reduced_camera_system(lin, damping)
    assert not np.allclose(b_plain, b_ref, rtol=1e-6)  # the correction changed the right-hand side


def test_batched_dense_solve_and_size_classes():
    rng = np.random.default_rng(0)
    S_groups, b_groups = [], []
    for count, d in [(3, 9), (2, 18), (1, 27)]:
        A = rng.standard_normal((count, d, d))
        S = A @ np.transpose(A, (0, 2, 1)) + d * np.eye(d)
        S_groups.append(np.tril(S) + np.triu(rng.standard_normal((count, d, d)), 1))  # the upper triangle is never read
        b_groups.append(rng.standard_normal((count, d)))
    xs, ok = solve_cluster_systems(S_groups, b_groups)
    assert ok
    for S, b, x in zip(S_groups, b_groups, xs):
        full = np.tril(S) + np.transpose(np.tril(S, -1), (0, 2, 1))
        assert np.allclose(np.einsum("kij,kj->ki", full, x), b, rtol=1e-10, atol=1e-10)
    # Each cluster's own system is the leading block of its padded matrix: the rest is never read.
    dims = [np.array([9, 6, 3]), np.array([18, 12]), np.array([27])]
    xs, ok = solve_cluster_systems(S_groups, b_groups, dims=dims)
    assert ok
    for S, b, x, dg in zip(S_groups, b_groups, xs, dims):
        for j, d in enumerate(dg):
            full = np.tril(S[j, :d, :d]) + np.tril(S[j, :d, :d], -1).T
            assert np.allclose(full @ x[j, :d], b[j, :d], rtol=1e-10, atol=1e-10)
            assert not x[j, d:].any()
    bad = [-np.eye(9)[None]]
    assert solve_cluster_systems(bad, [np.ones((1, 9))])[1] is False
    assert padded_cluster_size(np.array([1, 16, 17, 33, 100, 101, 129])).tolist() == [1, 16, 17, 34, 100, 104, 136]


def test_correction_equals_dense_eq9_with_diagonal_h():
    """Aᵀν from Eq. 9 with H_λ ≈ diag(H_λ), evaluated densely with an explicit constraint matrix A."""
    if not TINY.exists():
        pytest.skip("data not present")
    problem, lin, damping = _setup(TINY, lam=0.5)
    labels = np.array([0, 1, 2])
    solver = ClusterSchurSolver(problem)
    solver.set_clustering(labels)
    rg = problem.residual_groups[0]
    cam, pt = (i.numpy() for i in rg.indices)
    V = lin.groups[0].jacobians[1].numpy()
    r = lin.groups[0].residuals.numpy()
    nv = solver.num_virtual
    cn_v = np.zeros((nv, 3))
    np.add.at(cn_v, solver.vid, np.einsum("qrd,qrd->qd", V, V))
    cn_p = lin.jacobian_column_norms_squared()["points"].numpy()[solver.vpoint]
    damp_v = damping["points"].numpy()[solver.vpoint] * cn_v / cn_p
    ours = solver.corrected_point_gradient(V, r, cn_v, damp_v)
    # Dense: virtual-point gradient g (= J'ᵀf, point part), h = diag(H_λ), A with e_s − e_t rows per point.
    g = np.zeros((nv, 3))
    np.add.at(g, solver.vid, np.einsum("qre,qr->qe", V, r))
    g, h = g.reshape(-1), (cn_v + damp_v).reshape(-1)
    rows = []
    for p in np.unique(solver.vpoint):
        vs = np.nonzero(solver.vpoint == p)[0]
        for a, b in zip(vs[:-1], vs[1:]):
            for c in range(3):
                row = np.zeros(3 * nv)
                row[3 * a + c], row[3 * b + c] = 1.0, -1.0
                rows.append(row)
    A = np.array(rows)
    Hinv = np.diag(1.0 / h)
    nu = np.linalg.solve(A @ Hinv @ A.T, A @ Hinv @ g)
    corrected = g - A.T @ nu
    assert np.allclose(ours.reshape(-1), corrected, rtol=1e-10, atol=1e-12 * np.abs(g).max())
    # The corrected steps H⁻¹ g' agree across the virtual copies of each point.
    y = (corrected / h).reshape(nv, 3)
    for p in np.unique(solver.vpoint):
        vs = np.nonzero(solver.vpoint == p)[0]
        assert np.allclose(y[vs], y[vs[0]], rtol=1e-10)


# ------------------------------------------------------------------------------------------------
# The two-level step (sbax.linear_solvers.cluster_coarse)

LABELS_7 = np.arange(49) % 7  # 7 clusters of 7 cameras, interleaved: most points are seen by several clusters


def _exact_system(problem, lin, damping):
    """The exact damped reduced camera system (one cluster is LM's Schur complement)."""
    one = ClusterSchurSolver(problem)
    one.set_clustering(np.zeros(problem.parameter_groups["cameras"].num_blocks, dtype=np.int64))
    S, b = one.reduced_camera_system(lin, damping)
    return S.toarray(), b


def _clustered(problem, lin, damping, labels, **kw):
    solver = ClusterSchurSolver(problem, **kw)
    solver.set_clustering(labels)
    return solver, solver._inputs(lin, damping)


def test_exact_cluster_blocks_and_right_hand_side(ladybug_subset):
    """The two-level step's S_kk are the diagonal blocks of the exact S and its b is LM's."""
    from sbax.linear_solvers.cluster_coarse import _clusters, _symmetric, exact_cluster_system

    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    S, b = _exact_system(problem, lin, damping)
    solver, x = _clustered(problem, lin, damping, LABELS_7)
    Sp = solver.reduced_camera_system(lin, damping)[0].toarray()
    _, Se, b_exact = exact_cluster_system(solver, x)
    assert np.allclose(b_exact, b, rtol=1e-10, atol=1e-10 * np.abs(b).max())
    fine = solver._dense_matrices(solver._dense_buffer[: solver.dense_size])
    seen = 0
    for k, g, j, rows in _clusters(solver):
        Sk = Se.cluster(g, j)
        # S'_k, in the same matrix, is left as it was
        assert np.allclose(_symmetric(fine[g][j, : rows.size, : rows.size]), Sp[np.ix_(rows, rows)], rtol=1e-14, atol=0)
        ref = S[np.ix_(rows, rows)]
        assert np.allclose(Sk, ref, rtol=1e-10, atol=1e-9 * np.abs(ref).max())
        seen += rows.size
    assert seen == 49 * 9


def test_coarse_matrix_is_the_projection_of_the_exact_system(ladybug_subset):
    """UᵀSU from the cluster blocks and the coupling through shared points equals the dense product."""
    from sbax.linear_solvers.cluster_coarse import coarse_matrix, exact_cluster_system

    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    S, _ = _exact_system(problem, lin, damping)
    solver, x = _clustered(problem, lin, damping, LABELS_7)
    Cpi, Se, _ = exact_cluster_system(solver, x)
    nc = 3
    Ucam = np.random.default_rng(0).standard_normal((49 * 9, nc))
    G = coarse_matrix(solver, x, Ucam, Se, Cpi)
    lab = np.repeat(solver.cluster_of_camera, 9)
    U = np.zeros((49 * 9, 7 * nc))
    for s in range(49 * 9):
        U[s, lab[s] * nc : lab[s] * nc + nc] = Ucam[s]
    ref = U.T @ S @ U
    assert np.allclose(G, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("lam", [1e-4, 1e-1])
def test_subspace_coarse_vectors_give_the_exact_eigenvectors_step(ladybug_subset, lam, monkeypatch):
    """Above FULL_EIGENPROBLEM_MAX_SIZE the coarse vectors come from subspace iteration: on a
    35-camera cluster (315 × 315) the step's model decrease is that of the exact eigenvectors'
    step to 1 %, and at small λ (μ spread over decades) the leading Ritz vector is the top
    eigenvector of (S_kk, S'_k)."""
    from sbax.linear_solvers import cluster_coarse
    from sbax.linear_solvers.cluster_coarse import _clusters, _symmetric, _top_generalised_eigenvectors

    problem, lin, damping = _setup(ladybug_subset, lam=lam)
    labels = np.where(np.arange(49) < 35, 0, 1 + np.arange(49) % 2)
    S, b = _exact_system(problem, lin, damping)
    decrease = {}
    for limit in (192, 10**6):
        monkeypatch.setattr(cluster_coarse, "FULL_EIGENPROBLEM_MAX_SIZE", limit)
        solver, x = _clustered(problem, lin, damping, labels, coarse_vectors=8)
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS"
        decrease[limit] = _reduced_model(S, b, step["cameras"].numpy().reshape(-1))
    assert decrease[192] > 0.99 * decrease[10**6]
    if lam > 1e-3:
        return  # μ all below 2 here: the split system is nearly exact and the Ritz vectors need not converge
    monkeypatch.setattr(cluster_coarse, "FULL_EIGENPROBLEM_MAX_SIZE", 192)
    solver, x = _clustered(problem, lin, damping, labels)
    solver.solve(lin, damping)
    _, Se, _ = cluster_coarse.exact_cluster_system(solver, x, assembled=True)
    fine = solver._dense_matrices(solver._dense_buffer[: solver.dense_size])
    k, g, j, rows = next(c for c in _clusters(solver) if c[3].size == 315)
    A, B = Se.cluster(g, j), _symmetric(fine[g][j, :315, :315])
    Z = _top_generalised_eigenvectors(A, fine[g][j, :315, :315], 8)
    assert Z.shape[1] >= 1
    mu_ref = np.linalg.eigvals(np.linalg.solve(B, A)).real.max()
    z = Z[:, -1]
    mu = (z @ A @ z) / (z @ B @ z)
    assert mu == pytest.approx(mu_ref, rel=1e-6)
    assert np.linalg.norm(A @ z - mu * B @ z) <= 1e-3 * np.linalg.norm(A @ z)


def _reduced_model(S, b, dc):
    return float(b @ dc - 0.5 * dc @ S @ dc)  # decrease of −bᵀΔc + ½ ΔcᵀSΔc


@pytest.mark.parametrize("batched", [False, True],
                         ids=["cpu", "batched"])  # batched: the CUDA path's padded size classes
@pytest.mark.parametrize("lam", [1e-4, 1e-1])
def test_two_level_step_is_the_galerkin_step_of_its_coarse_space(ladybug_subset, lam, batched, monkeypatch):
    """The camera step minimises the exact reduced model over each cluster's split step and the top
    generalised eigenvectors of (S_kk, S'_k), as a dense reference with SciPy finds it; it decreases
    the model more than the split step or any multiple of it, and the points follow by Eq. 15.
    (Exact eigenvectors at every size here; the subspace iteration above the size limit is held
    to them by ``test_subspace_coarse_vectors_...``.)"""
    import scipy.linalg as sla

    from sbax.linear_solvers import cluster_coarse

    monkeypatch.setattr(cluster_coarse, "FULL_EIGENPROBLEM_MAX_SIZE", 10**6)
    problem, lin, damping = _setup(ladybug_subset, lam=lam)
    # batched: a 35-camera cluster padded to the size class 36, beside two of 7
    labels = np.where(np.arange(49) < 35, 0, 1 + np.arange(49) % 2) if batched else LABELS_7
    S, b = _exact_system(problem, lin, damping)
    plain, _ = _clustered(problem, lin, damping, labels)
    fine, _ = plain.solve(lin, damping)
    solver, _ = _clustered(problem, lin, damping, labels, coarse_vectors=8, batched=batched)
    assert not batched or 36 in [g[2] for g in solver.groups]
    step, summary = solver.solve(lin, damping)
    assert summary.termination == "SUCCESS" and summary.model_cost_change is None
    dc = step["cameras"].numpy().reshape(-1)
    # dense reference
    Sp = plain.reduced_camera_system(lin, damping)[0].toarray()
    dfine = fine["cameras"].numpy().reshape(-1)
    basis = []
    for k in np.unique(labels):
        rows = np.flatnonzero(np.repeat(labels == k, 9))
        u = np.zeros(49 * 9)
        u[rows] = dfine[rows]
        basis.append(u)
        mu, Z = sla.eigh(S[np.ix_(rows, rows)], Sp[np.ix_(rows, rows)])
        for z in Z[:, -8:].T:
            u = np.zeros(49 * 9)
            u[rows] = z
            basis.append(u)
    U = np.stack(basis, 1)
    ref = U @ np.linalg.solve(U.T @ S @ U, U.T @ b)
    assert np.linalg.norm(dc - ref) <= 1e-6 * np.linalg.norm(ref)
    best_multiple = (b @ dfine) ** 2 / (2 * dfine @ S @ dfine)
    assert _reduced_model(S, b, dc) > max(best_multiple, _reduced_model(S, b, dfine), 0.0)
    _, dp_ref = _point_step_reference(problem, lin, damping, step["cameras"])
    assert torch.allclose(step["points"], dp_ref, rtol=1e-9, atol=1e-12)


def test_two_level_step_keeps_constant_camera_parameters(ladybug_subset):
    from sbax.ba import BundleAdjustmentOptions

    problem = problem_from_scene(read_bal(ladybug_subset), BundleAdjustmentOptions(refine_intrinsics=False))
    lin = Evaluator(problem).linearize(problem.values())
    damping = {k: torch.clamp(v, 1e-6, 1e32) * 1e-3 for k, v in lin.jacobian_column_norms_squared().items()}
    solver, _ = _clustered(problem, lin, damping, LABELS_7, coarse_vectors=16)
    step, summary = solver.solve(lin, damping)
    assert summary.termination == "SUCCESS" and solver.uses_two_level
    assert not step["cameras"][:, 6:].any() and step["cameras"][:, :6].abs().max() > 0


@pytest.mark.parametrize("correct", [False, True], ids=["plain", "corrected"])
@pytest.mark.parametrize("lam", [1e-4, 1e-2, 1.0])
def test_split_step_efficiency_is_a_lower_bound_on_its_share_of_lm(ladybug_subset, lam, correct):
    """η (``split_step_efficiency``) has the sign of the share of LM's damped model decrease that the
    split step really achieves (the exact reduced model, densely, plus the points' own decrease)
    and, where positive, never exceeds it; the share never exceeds 1;
    its second number is the step's undamped model decrease as the loop computes it from J."""
    from sbax.kernels.cluster import physical_point_inverses

    problem, lin, damping = _setup(ladybug_subset, lam=lam)
    S, b = _exact_system(problem, lin, damping)
    solver, x = _clustered(problem, lin, damping, LABELS_7)
    # the full model's decrease = the reduced model's + the points' own, ½ Σ g_pᵀ C_p⁻¹ g_p
    Cpi, _ = physical_point_inverses(x["V"], solver.phys_order, solver.phys_ptr, x["damp_p"])
    points_alone = 0.5 * float(np.einsum("pa,pab,pb->", x["g_p"], Cpi, x["g_p"]))
    lm = 0.5 * b @ np.linalg.solve(S, b) + points_alone
    solver.correct = correct
    step, _ = solver.solve(lin, damping)
    dc = step["cameras"].numpy().reshape(-1)
    share = (_reduced_model(S, b, dc) + points_alone) / lm
    eta, undamped = solver.split_step_efficiency(lin, damping, x, dc, step)
    assert share <= 1.0 + 1e-9 and np.sign(eta) == np.sign(share)
    if share > 0:  # a step that raises the model has η ≤ 0, above its share (a larger denominator)
        assert eta <= share + 1e-9
    Js = lin.j(step)
    ref = -float(sum(((gl.residuals + 0.5 * y) * y).sum() for gl, y in zip(lin.groups, Js)))
    assert undamped == pytest.approx(ref, rel=1e-10)


def test_split_step_efficiency_of_one_cluster_is_one(ladybug_subset):
    """With one cluster the split problem is the real one: η = 1 and the step is LM's."""
    problem, lin, damping = _setup(ladybug_subset, lam=1e-3)
    solver, x = _clustered(problem, lin, damping, np.zeros(49, dtype=np.int64))
    step, _ = solver.solve(lin, damping)
    eta, _ = solver.split_step_efficiency(lin, damping, x, step["cameras"].numpy().reshape(-1), step)
    assert eta == pytest.approx(1.0, abs=1e-8)


def test_adaptive_rule_takes_the_split_step_only_where_the_bound_allows(ladybug_subset):
    """``min_split_efficiency``: the split step where η reaches it (with its own model change), else
    the two-level step of the same iteration, which then decreases the exact model more."""
    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    S, b = _exact_system(problem, lin, damping)
    decrease = {}
    for threshold, split in ((0.0, True), (1.0, False)):
        solver, _ = _clustered(problem, lin, damping, LABELS_7, coarse_vectors=4)
        solver.min_split_efficiency = threshold
        step, summary = solver.solve(lin, damping)
        assert ("split step" in summary.message) == split
        assert (summary.model_cost_change is not None) == split
        assert np.isfinite(solver.last_split_efficiency)
        decrease[split] = _reduced_model(S, b, step["cameras"].numpy().reshape(-1))
    assert decrease[False] > decrease[True] > 0.0


def test_batch_starts_cut_by_bytes_with_enough_clusters_each():
    """Batches of consecutive clusters: as few as the byte limit allows, each with at least
    ``min_count`` clusters (a few left at the front join the next batch), the largest as small as
    that number of batches allows."""
    from sbax.linear_solvers.cluster_schur import batch_starts

    assert batch_starts(np.array([1, 1, 1, 1, 2, 2, 2, 2]), 4, 2) == [0, 4, 6]
    assert batch_starts(np.array([1, 1, 1, 1, 2, 2, 2, 2]), 0, 2) == [0]  # no limit: one batch
    assert batch_starts(np.array([9, 9, 9]), 1, 2) == [0]  # too few clusters for two batches
    assert batch_starts(np.array([5, 1, 1, 1, 1, 1]), 5, 1) == [0, 1]
    assert batch_starts(np.zeros(0, dtype=np.int64), 4, 2) == [0]


@pytest.mark.parametrize("mode", ["split", "two-level", "split-tried"])
def test_batched_clusters_give_the_same_step(ladybug_subset, mode):
    """The dense clusters assembled and used a few at a time (one thread: batches of two clusters)
    give the same step, bit for bit, as all at once: the split step, the two-level step built
    batch by batch during the split solve, and the two-level step after a split step tried and
    not taken (the batches assembled again, the one still in the buffer first)."""
    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    options = LinearSolverOptions(num_threads=1)
    steps, num_batches = [], []
    for limit in (0, 1):
        solver = ClusterSchurSolver(problem, options, coarse_vectors=None if mode == "split" else 8, dense_batch_bytes=limit)
        solver.set_clustering(LABELS_7)
        solver.min_split_efficiency = 1.1 if mode == "split-tried" else None  # η ≤ 1: never taken
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS"
        steps.append(step)
        num_batches.append(len(solver.batches))
    assert num_batches == [1, 3]  # 7 clusters: 3 + 2 + 2
    for k in steps[0]:
        assert torch.equal(steps[0][k], steps[1][k])


def test_batched_reduced_camera_system_is_the_same(ladybug_subset):
    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    systems = []
    for limit in (0, 1):
        solver = ClusterSchurSolver(problem, LinearSolverOptions(num_threads=1), dense_batch_bytes=limit)
        solver.set_clustering(LABELS_7)
        systems.append(solver.reduced_camera_system(lin, damping))
    assert (systems[0][0] != systems[1][0]).nnz == 0
    assert np.array_equal(systems[0][1], systems[1][1])


# ------------------------------------------------------------------------------------------------
# float32 cluster matrices (--stba-precision float32)

U32 = 2.0**-24  # float32's unit roundoff


def _scaled_condition(A, labels):
    """The largest 2-norm condition number of the clusters' Jacobi-scaled split systems, and their largest size."""
    kappa, size = 0.0, 0
    for k in np.unique(labels):
        rows = np.flatnonzero(np.repeat(labels == k, 9))
        Sk = A[np.ix_(rows, rows)]
        s = 1.0 / np.sqrt(np.diag(Sk))
        kappa, size = max(kappa, np.linalg.cond(Sk * s[:, None] * s[None, :])), max(size, rows.size)
    return kappa, size


@pytest.mark.parametrize("coarse_vectors", [None, 8], ids=["split", "two-level"])
@pytest.mark.parametrize("lam", [1e-1, 1e-4])
def test_float32_cluster_matrices_agree_with_float64_within_their_rounding(ladybug_subset, lam, coarse_vectors):
    """S'_k stored and factored in float32 (the CPU path, and the CUDA path's batched torch calls
    run here on the CPU) gives float64's step up to the rounding of S'_k: the assembly's and the
    Cholesky's backward errors are a few multiples of d·u·‖S'_k‖ (d the cluster's size, u = 2⁻²⁴),
    so to first order the step moves by at most d·u·κ of the Jacobi-scaled S'_k (measured: 0.1–0.4
    κ·u, and κ = 56 at λ = 0.1, 4.4e4 at λ = 1e-4). Half-precision arithmetic anywhere would exceed
    it (u = 2⁻¹¹). The fast path and the reference agree to the same bound, and the points follow
    from the float32 camera step by Eq. 15 in float64."""
    problem, lin, damping = _setup(ladybug_subset, lam=lam)
    steps = {}
    for precision, batched in (("float64", False), ("float32", False), ("float32", True)):
        solver = ClusterSchurSolver(problem, LinearSolverOptions(num_threads=1), coarse_vectors=coarse_vectors,
                                    cluster_precision=precision, batched=batched)
        solver.set_clustering(LABELS_7)
        step, summary = solver.solve(lin, damping)
        assert summary.termination == "SUCCESS" and solver.num_precision_fallbacks == 0
        assert solver._dense_buffer.dtype == np.dtype(precision)
        steps[precision, batched] = step
        if precision == "float64":
            kappa, size = _scaled_condition(solver.reduced_camera_system(lin, damping)[0].toarray(), LABELS_7)
    bound = size * U32 * kappa
    assert bound < 0.2  # the comparison means something
    ref = steps["float64", False]
    for key in (("float32", False), ("float32", True)):
        err = float((steps[key]["cameras"] - ref["cameras"]).norm() / ref["cameras"].norm())
        assert 0.0 < err <= bound, (key, err, bound)  # > 0: it did run in float32
        _, dp = _point_step_reference(problem, lin, damping, steps[key]["cameras"])
        assert torch.allclose(steps[key]["points"], dp, rtol=1e-9, atol=1e-12)
    fast, reference = steps["float32", False]["cameras"], steps["float32", True]["cameras"]
    assert float((fast - reference).norm() / reference.norm()) <= bound


def _nearly_singular_spd(d, smallest, seed=0):
    rng = np.random.default_rng(seed)
    Q = np.linalg.qr(rng.standard_normal((d, d)))[0]
    return (Q * np.geomspace(1.0, smallest, d)) @ Q.T


def test_float32_factorisation_falls_back_to_float64():
    """A matrix positive definite in float64 whose float32 Cholesky fails (κ = 1e10, beyond
    1/u₃₂) is solved in float64, from ``fallback``'s float64 matrix where given: the solution is
    float64's, on both paths; without a fallback its stored float32 matrix is widened."""
    S64 = _nearly_singular_spd(12, 1e-10)
    S32 = S64.astype(np.float32)
    assert int(torch.linalg.cholesky_ex(torch.from_numpy(S32)).info) != 0  # the float32 factorisation does fail
    b = np.random.default_rng(1).standard_normal((1, 12))
    ref = np.linalg.solve(S64, b[0])
    calls = []

    def fallback(g, j):
        calls.append((g, j))
        return S64

    for batched in (False, True):
        calls.clear()
        xs, ok = solve_cluster_systems([S32[None]], [b], batched=batched, fallback=fallback)
        assert ok and calls == [(0, 0)]
        assert np.allclose(xs[0][0], ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
        xs, ok = solve_cluster_systems([S32[None]], [b], batched=batched)  # no fallback: the stored matrix in float64
        stored = np.linalg.eigvalsh(S32.astype(np.float64)).min() > 0
        assert ok == stored


def test_iterative_refinement_reduces_the_residual_against_the_stored_matrix():
    """One step of refinement (residual in float64) takes a float32 solve from ~κu to ~(κu)² of
    the stored matrix's solution; float64 matrices are not refined."""
    S32 = _nearly_singular_spd(30, 1e-4, seed=2).astype(np.float32)
    A = S32.astype(np.float64)
    b = np.random.default_rng(3).standard_normal((1, 30))
    ref = np.linalg.solve(A, b[0])
    for batched in (False, True):
        errs = [np.linalg.norm(solve_cluster_systems([S32[None]], [b], batched=batched, refinement_steps=k)[0][0][0] - ref)
                for k in (0, 1)]
        assert errs[1] <= 0.05 * errs[0], errs
    x0 = solve_cluster_systems([A[None]], [b])[0][0]
    assert np.array_equal(x0, solve_cluster_systems([A[None]], [b], refinement_steps=1)[0][0])


@pytest.mark.parametrize("coarse_vectors", [None, 8], ids=["split", "two-level"])
def test_clusters_whose_float32_cholesky_fails_are_assembled_again_in_float64(ladybug_subset, monkeypatch, coarse_vectors):
    """Where every float32 factorisation fails (forced here), each cluster is assembled again alone
    in float64 and solved in float64: the split step is float64's to the bit (the same kernel on the
    same cluster, the same right-hand side), the two-level step (whose exact blocks S_kk stay in
    float32 storage) within float32 rounding, and the failures are counted."""
    problem, lin, damping = _setup(ladybug_subset, lam=1e-2)
    real = torch.linalg.cholesky_ex

    def fails_in_float32(A, *args, out=None, **kw):
        res = real(A, *args, out=out, **kw) if out is not None else real(A, *args, **kw)
        info = out[1] if out is not None else res[1]
        if A.dtype == torch.float32:
            info.fill_(1)
        return res

    ref_solver = ClusterSchurSolver(problem, coarse_vectors=coarse_vectors)
    ref_solver.set_clustering(LABELS_7)
    ref, _ = ref_solver.solve(lin, damping)
    monkeypatch.setattr(torch.linalg, "cholesky_ex", fails_in_float32)
    solver = ClusterSchurSolver(problem, coarse_vectors=coarse_vectors, cluster_precision="float32")
    solver.set_clustering(LABELS_7)
    step, summary = solver.solve(lin, damping)
    assert summary.termination == "SUCCESS"
    assert solver.num_precision_fallbacks == 7
    for k in ref:
        if coarse_vectors is None:
            assert torch.equal(step[k], ref[k])
        else:
            assert float((step[k] - ref[k]).norm() / ref[k].norm()) <= 1e-4
