"""The two-level STBA step: the cluster solves plus a coarse correction through the exact system.

Why. STBA's cluster-diagonal reduced camera system S' (Zhou et al., ECCV 2020, Eq. 10) comes from
the split problem, a relaxation of the real one: for any camera step, the virtual copies of a
point can follow each cluster's cameras separately, so ΔcᵀS'Δc ≤ ΔcᵀSΔc, S' ≤ S (S the exact
damped reduced camera system of LM). Where the clusters are small this is far from equality: each
cluster with its own copies of the points is a bundle adjustment of its own, with its own gauge
(a similarity: 7 directions) and soft modes that only the damping λ·diag holds. The split step
S'⁻¹b' then moves the clusters against each other, as far as the damping lets it. Measured on
Ladybug-49 with Γ = 10 (6 clusters) at λ = 1e-4: the generalised eigenvalues μ of S v = μ S' v
reach 4 × 10³ (32 above 100), and the STBA step has a cosine of 0.1–0.3 with LM's and is 2–10×
longer; half the steps increase the model and are rejected, and STBA ends 13 % above LM's
final cost after 100 iterations (``docs/stba.md``).

What. The split step is kept as the cluster-local part of a two-level (additive Schwarz) method
whose coarse space holds, per cluster k,

* the cluster's own split step Δc_k (so that its length is chosen by the exact model), and
* the ``num_vectors`` generalised eigenvectors of S_kk z = μ S'_k z with the largest μ, where
  S_kk is the diagonal block of the exact S for cluster k's cameras (its points eliminated with
  all their observations, the other cameras held) and S'_k the split one: the directions in which
  the split system underestimates the curvature most (the GenEO coarse space of domain
  decomposition, Spillane et al., Numer. Math. 2014, with S_kk and S'_k in the roles of the
  Dirichlet and Neumann matrices).

The camera step is the minimiser of the exact damped reduced model
m(Δc) = −bᵀΔc + ½ ΔcᵀSΔc over the span U of these vectors (a Galerkin step: UᵀSU a = Uᵀb,
Δc = U a), and the point step Eq. 15 follows as before. Only products of S with U are needed:
the cluster blocks S_kk U_k densely, and the coupling between clusters through the physical
points that several clusters see (:func:`sbax.kernels.cluster.coarse_cross_terms`), each a
3 × 3 point block. So the model decrease of the step is never below that of the best multiple of
each cluster's split step, every step decreases the model (no step is invalid on the model), and
with one cluster the correction is empty (STBA is LM). Parameters that several cameras share
(COLMAP intrinsics, :class:`SharedColumns`) join the span with their coupling S'⁻¹S_cs per
cluster. Measured on the same problem: after 100 iterations 0.16–0.39 % above LM's final cost
over three seeds (16 vectors per cluster), every step valid.

Cost per iteration, on top of the split step: the cluster blocks S_kk (one more pass of the
cluster kernel), one dense symmetric eigenproblem per cluster of size D·|cluster|, the coupling
over the points seen by several clusters, and a dense solve of size K · (1 + num_vectors).
Measured on Ladybug-49, Γ = 10: the linear solve 26 ms against 9 ms for the split step; on a
600-camera synthetic scene with Γ = 100: about 3.5× the split step's iteration, but within 0.3 %
of LM's final cost after 5 iterations where the split step is 7 % above after 15. Clusters solved
through CHOLMOD (above ``max_dense_cluster_size``) turn it off.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.linalg as sla
import torch

from sbax.chunking import num_chunks


def _symmetric(lower: np.ndarray) -> np.ndarray:
    return np.tril(lower) + np.tril(lower, -1).T


# Above this size the coarse vectors come from a few subspace iterations instead of the full
# eigenproblem: at Γ = 100 (900 × 900 for 9-parameter cameras) the dense eigensolver and its two
# full triangular solves took about 60 % of an iteration, and the Galerkin step needs a good
# span of the top directions, not exact eigenvectors (measured in docs/stba.md, section 2).
FULL_EIGENPROBLEM_MAX_SIZE = 192
SUBSPACE_OVERSAMPLING = 8
SUBSPACE_ITERATIONS = 3


def _top_generalised_eigenvectors(A: np.ndarray, B_lower: np.ndarray, count: int, *, seed: int = 0,
                                  iterations: int = SUBSPACE_ITERATIONS) -> np.ndarray | None:
    """The ``count`` eigenvectors of A z = μ B z with the largest μ > 1 (B given by its lower
    triangle, positive definite; float32 storage is widened), as columns with zᵀBz = 1; None if B is
    not positive definite.
    Through B = LLᵀ and the symmetric matrix M = L⁻¹AL⁻ᵀ (torch: measured faster than LAPACK's
    generalised drivers through SciPy at these sizes): its full eigendecomposition up to
    :data:`FULL_EIGENPROBLEM_MAX_SIZE`, above it ``iterations`` steps of subspace iteration
    Y ← M Y on ``count`` + :data:`SUBSPACE_OVERSAMPLING` columns (a seeded Gaussian start, so the
    result is deterministic) and the Rayleigh–Ritz vectors of the last subspace: 4·d²·p flops
    per step instead of ~11·d³. The μ of BA clusters spread over decades (docs/stba.md), so the
    top directions converge in a few steps."""
    # a view where B is float64: the factor is the only copy
    L, info = torch.linalg.cholesky_ex(torch.from_numpy(B_lower).to(torch.float64))
    if int(info) != 0:
        return None
    At = torch.from_numpy(A)
    d = A.shape[0]
    p = min(d, count + SUBSPACE_OVERSAMPLING)
    if d <= FULL_EIGENPROBLEM_MAX_SIZE or 2 * p >= d:
        X = torch.linalg.solve_triangular(L, At, upper=False)
        M = torch.linalg.solve_triangular(L, X.mT, upper=False)
        mu, Y = torch.linalg.eigh(0.5 * (M + M.mT))
    else:
        def apply_M(Q):  # L⁻¹ A L⁻ᵀ Q
            return torch.linalg.solve_triangular(L, At @ torch.linalg.solve_triangular(L.mT, Q, upper=True), upper=False)

        gen = torch.Generator().manual_seed(int(seed))
        Q = torch.linalg.qr(torch.randn(d, p, generator=gen, dtype=At.dtype))[0]
        for _ in range(max(1, int(iterations))):
            Q = torch.linalg.qr(apply_M(Q))[0]
        MQ = apply_M(Q)
        T = Q.mT @ MQ
        mu, W = torch.linalg.eigh(0.5 * (T + T.mT))
        Y = Q @ W
    keep = mu[-count:] > 1.0 + 1e-6  # μ = 1: the split system is exact in that direction
    Z = torch.linalg.solve_triangular(L.mT, Y[:, -count:][:, keep], upper=True)
    return Z.numpy()


def _split_structure(solver):
    """Virtual points grouped by physical point, for the points seen by more than one cluster;
    the cluster of every virtual point; whether each cluster has such points."""
    vpoint = solver.vpoint
    counts = np.bincount(vpoint, minlength=solver.num_points)
    split = np.flatnonzero(counts[vpoint] > 1)
    pv_idx = split[np.argsort(vpoint[split], kind="stable")].astype(np.int64)
    sizes = counts[counts > 1]
    pv_ptr = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    vcluster = solver.cluster_of_camera[solver.cam[solver.order[solver.vptr[:-1]]]].astype(np.int64)
    has_split = np.zeros(solver.num_clusters, dtype=bool)
    has_split[vcluster[split]] = True
    return pv_ptr, pv_idx, vcluster, has_split


def _galerkin_solve(G: np.ndarray, r: np.ndarray) -> np.ndarray:
    """a with G a = r for a positive semi-definite G: Cholesky of the diagonally scaled matrix,
    least squares where it is singular; coordinates with a zero column (empty vectors) are 0."""
    scale = np.sqrt(np.maximum(np.diag(G), 0.0))
    use = scale > 1e-12 * max(scale.max(initial=0.0), 1e-300)
    Gs = G[np.ix_(use, use)] / scale[use][:, None] / scale[use][None, :]
    rs = r[use] / scale[use]
    try:
        a = sla.cho_solve(sla.cho_factor(Gs, lower=True, check_finite=False), rs, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        a = np.linalg.lstsq(Gs, rs, rcond=1e-12)[0]
    coef = np.zeros(G.shape[0])
    coef[use] = a / scale[use]
    return coef


def _orthonormal_columns(U: np.ndarray, S: np.ndarray, width: int) -> np.ndarray:
    """A basis of span(U) orthonormal in the S-inner product (UᵀSU = I), without the directions U
    does not really span (with U's columns scaled to unit S-norm, eigenvalues of UᵀSU below 1e-10
    of the largest: the split step, the eigenvectors and the coupling columns can be nearly
    dependent), padded with zero columns to
    ``width``. It keeps the Galerkin matrix's cluster blocks the identity, so that the coarse
    solve is well conditioned whatever the vectors."""
    M = U.T @ S @ U
    norm = np.sqrt(np.maximum(np.diag(M), 0.0))
    nonzero = norm > 0
    U, norm = U[:, nonzero] / norm[nonzero], norm[nonzero]
    w, Q = np.linalg.eigh(M[np.ix_(nonzero, nonzero)] / norm[:, None] / norm[None, :])  # unit diagonal: scale-free
    keep = w > 1e-10 * max(w.max(initial=0.0), 1e-300)
    out = np.zeros((U.shape[0], width))
    out[:, : int(keep.sum())] = U @ (Q[:, keep] / np.sqrt(w[keep]))
    return out


def _clusters(solver, batch: int | None = None):
    """(cluster index, group, position in the group, its camera scalar rows) of every dense cluster
    (of ``solver.batches[batch]`` only, if given)."""
    k = 0
    for g, (_, count, _, scal, dims) in enumerate(solver.groups):
        for j in range(count):
            if batch is None or k in solver.batches[batch].clusters:
                yield k, g, j, scal[j, : int(dims[j])]
            k += 1


class ExactBlocks:
    """The exact reduced system's diagonal cluster blocks S_kk, kept beside the split S'_k in the
    solver's dense buffer: each cluster matrix is row-major with S'_k in its upper block triangle
    (the lower triangle LAPACK reads column-major), so its lower block triangle is free and holds
    S_kk's off-diagonal blocks; S_kk's diagonal blocks are in ``diag [m, D, D]``. No second set of
    dense cluster matrices (130 MB at 2000 cameras and Γ = 100). Only the clusters of the batch in
    the buffer can be read."""

    def __init__(self, solver, diag: np.ndarray):
        self.solver, self.diag = solver, diag

    def cluster(self, g: int, j: int) -> np.ndarray:
        """S_kk [d, d] (full, symmetric) of cluster ``j`` of size class ``g``."""
        solver, D = self.solver, self.solver.D
        off, _, P, scal, dims = solver.groups[g]
        N, d = P * D, int(dims[j])
        B = solver._dense_buffer[off + j * N * N : off + (j + 1) * N * N].reshape(N, N)[:d, :d]
        full = np.empty((d, d))
        for r in range(0, d, D):  # block row by block row: the blocks left of the diagonal, mirrored
            full[r : r + D, :r] = B[r : r + D, :r]
            full[:r, r : r + D] = B[r : r + D, :r].T
            full[r : r + D, r : r + D] = self.diag[scal[j, r] // D]
        return full


def _exact_correction(solver, x, Cpi: np.ndarray, batch: int, diag: np.ndarray, rhs: np.ndarray) -> None:
    """Turns the split matrices S'_k of ``solver.batches[batch]``, in the buffer, into S_kk beside
    them (:class:`ExactBlocks`, diagonal blocks into ``diag``) and adds the exact E C⁻¹ g_p of
    their cameras to ``rhs``."""
    from sbax.kernels.cluster import cluster_exact_correction, mirror_cluster_blocks

    D, bt = solver.D, solver.batches[batch]
    S = solver._dense_buffer[: bt.size]
    offsets, sizes, lds, cams = [], [], [], []
    for g in bt.groups:
        off, count, P, scal, dims = solver.groups[g]
        N = P * D
        offsets.append(off + np.arange(count, dtype=np.int64) * N * N)
        sizes.append((dims // D).astype(np.int64))
        lds.append(np.full(count, N, dtype=np.int64))
        cams.extend(scal[j, : int(dims[j]) : D] // D for j in range(count))
    if cams:
        mirror_cluster_blocks(S, np.concatenate(offsets), np.concatenate(sizes), np.concatenate(lds), D, diag,
                              np.concatenate(cams).astype(np.int64))
    vsplit = np.bincount(solver.vpoint, minlength=solver.num_points)[solver.vpoint] > 1
    with numba.parallel_chunksize(1):  # as the assembly's chunks
        cluster_exact_correction(x["W"], x["V"], x["r"], solver.order, solver.vptr, solver.vpoint, solver.cam,
                                 vsplit, x["damp_p"], x["cn_p"], x["g_p"], solver.correct, Cpi,
                                 solver.cam_base, solver.cam_block, solver.cam_ld, bt.chunk_ptr,
                                 solver.max_track, S, diag, rhs)


def exact_cluster_system(solver, x, Cpi: np.ndarray | None = None, *, assembled: bool = False, batch: int = 0):
    """(C_p⁻¹ [n, 3, 3], the exact cluster blocks S_kk (:class:`ExactBlocks`) of
    ``solver.batches[batch]``, the exact right-hand side b = −g_c + E C⁻¹ g_p [m·D], exact on that
    batch's cameras: on all of them where there is one batch) of the current inputs ``x``, or None
    if a point block C_p is not positive definite. ``assembled``: the solver's dense buffer holds
    that batch's split cluster matrices S' of the same inputs (after its solve; else they are
    assembled here): S_kk differs from S'_k only by the points that several clusters see
    (:func:`cluster_exact_correction`), and is written into the buffer's free triangle."""
    from sbax.kernels.cluster import physical_point_inverses

    m, D = solver.num_cameras, solver.D
    if Cpi is None:
        Cpi, ok = physical_point_inverses(x["V"], solver.phys_order, solver.phys_ptr, x["damp_p"])
        if not ok:
            return None
    if not assembled:
        if solver._assemble_batch(x, batch, np.zeros(m * D)) is None:
            return None
    diag = np.empty((m, D, D))
    rhs = np.zeros(m * D)
    _exact_correction(solver, x, Cpi, batch, diag, rhs)
    return Cpi, ExactBlocks(solver, diag), rhs - x["g_c"].reshape(-1)


def coarse_matrix(solver, x, Ucam: np.ndarray, Se: ExactBlocks, Cpi: np.ndarray, orthonormal: bool = False) -> np.ndarray:
    """UᵀSU [K·nc, K·nc] of the exact reduced camera system S for the coarse vectors ``Ucam``
    [m·D, nc] (each camera's rows of its cluster's nc vectors; cluster k's are columns
    k·nc … k·nc + nc − 1 of U): the cluster blocks densely, the coupling through the points that
    several clusters see by :func:`sbax.kernels.cluster.coarse_cross_terms`. ``orthonormal``: the
    vectors are S-orthonormal per cluster (zero columns aside), so the cluster blocks are known."""
    from sbax.kernels.cluster import coarse_cross_terms

    m, D, K = solver.num_cameras, solver.D, solver.num_clusters
    nc = Ucam.shape[1]
    G = np.zeros((K * nc, K * nc))
    for k, g, j, rows in _clusters(solver):
        U = Ucam[rows]
        if orthonormal:
            G[k * nc : (k + 1) * nc, k * nc : (k + 1) * nc] = np.diag((U != 0).any(axis=0).astype(float))
        else:
            G[k * nc : (k + 1) * nc, k * nc : (k + 1) * nc] = U.T @ Se.cluster(g, j) @ U
    pv_ptr, pv_idx, vcluster, _ = _split_structure(solver)
    threads = solver.options.num_threads
    chunks = num_chunks(pv_ptr.size - 1, threads, parallel_from=0, per_thread=4)
    # a [K·nc, K·nc] matrix per thread at a time (2 MB each at 30 clusters), not per chunk
    coarse_cross_terms(x["W"], x["V"], solver.order, solver.vptr, solver.vpoint, solver.cam, vcluster, Ucam.reshape(m, D, nc),
                       np.arange(K, dtype=np.int64) * nc, Cpi, pv_ptr, pv_idx, chunks, threads, G)
    return G


class SharedColumns:
    """The exact reduced system's part for the free parameters of the groups that several cameras
    share (COLMAP / libmv intrinsics): S_ss, its coupling S_cs to the cameras and b_s, points
    eliminated with all their observations. For a reduced coordinate e_j (points eliminated),
    S e_j is the camera and shared part of H ẽ_j, H = JᵀJ + D_λ, with ẽ_j = (e_j, −C⁻¹ E_pᵀ e_j);
    b = −(g + H u₀)_reduced with u₀ = (0, −C⁻¹ g_p): a few Jacobian products per free parameter.

    Solved as a group of its own (``own_step``: S_ss Δs = b_s, the cameras' step held) next to the
    split step, or as coarse columns of the two-level step, coupled exactly to the cameras."""

    def __init__(self, solver, lin, damping, Cpi: np.ndarray):
        self.solver, self.lin, self.damping = solver, lin, damping
        self.Cpi = torch.from_numpy(Cpi).to(lin.cost.device, lin.cost.dtype)
        groups = solver.problem.parameter_groups
        self.index = {}
        for n in solver.shared:
            mask = groups[n].constant_mask
            flat = torch.arange(groups[n].values.numel(), device=lin.cost.device)
            self.index[n] = flat if mask is None else flat[~mask.reshape(-1)]
        e = solver.e_name
        g = lin.gradient
        u0 = lin.zeros_like_parameters()
        u0[e] = -self._point_solve(g[e])
        Hu0 = self._H(u0)
        self.b_s = self._gather({n: -(g[n] + Hu0[n]) for n in solver.shared})
        self.b_c = (-(g[solver.c_name] + Hu0[solver.c_name])).reshape(-1).cpu().numpy()  # = the exact camera b
        cols_c, cols_s = [], []
        for n in solver.shared:
            for f in self.index[n].tolist():
                w = lin.zeros_like_parameters()
                w[n].view(-1)[f] = 1.0
                w[e] = -self._point_solve(lin.jt(lin.j(w))[e])
                Hw = self._H(w)
                cols_c.append(Hw[solver.c_name].reshape(-1))
                cols_s.append(torch.from_numpy(self._gather(Hw)))
        self.S_cs = torch.stack(cols_c, 1).cpu().numpy()  # [m·D, n_s]
        S_ss = torch.stack(cols_s, 1).cpu().numpy()
        self.S_ss = 0.5 * (S_ss + S_ss.T)

    @property
    def size(self) -> int:
        return self.S_ss.shape[0]

    def _point_solve(self, y: torch.Tensor) -> torch.Tensor:
        return torch.einsum("pab,pb->pa", self.Cpi, y)

    def _H(self, w: dict) -> dict:
        out = self.lin.jt(self.lin.j(w))
        return {n: out[n] + self.damping[n] * w[n] for n in out}

    def _gather(self, d: dict) -> np.ndarray:
        return torch.cat([d[n].reshape(-1)[self.index[n]] for n in self.solver.shared]).cpu().numpy()

    def own_step(self) -> tuple[np.ndarray | None, str]:
        """Δs of S_ss Δs = b_s (the shared group as a cluster of its own)."""
        try:
            return sla.cho_solve(sla.cho_factor(self.S_ss, lower=True, check_finite=False), self.b_s, check_finite=False), ""
        except (np.linalg.LinAlgError, ValueError):
            return None, "the shared parameters' reduced system is not positive definite"

    def _as_groups(self, ds: np.ndarray, dev, dtype) -> dict:
        out, o = {}, 0
        for n in self.solver.shared:
            t = torch.zeros_like(self.lin.problem.parameter_groups[n].values, device=dev, dtype=dtype)
            k = self.index[n].numel()
            t.view(-1)[self.index[n]] = torch.from_numpy(ds[o : o + k]).to(dev, dtype)
            out[n], o = t, o + k
        return out

    def unflatten(self, ds: np.ndarray, dev, dtype) -> dict:
        return self._as_groups(ds, dev, dtype)

    def camera_products(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(S_cc V [m·D, k], S_sc V [n_s, k]) for camera vectors V [m·D, k] of the exact reduced
        system (points eliminated), each by two Jacobian products and their transposes."""
        lin, e, c = self.lin, self.solver.e_name, self.solver.c_name
        shape = lin.problem.parameter_groups[c].values.shape
        out_c, out_s = [], []
        for v in V.T:
            w = lin.zeros_like_parameters()
            w[c] = torch.from_numpy(np.ascontiguousarray(v)).to(lin.cost.device, lin.cost.dtype).reshape(shape)
            w[e] = -self._point_solve(lin.jt(lin.j(w))[e])
            Hw = self._H(w)
            out_c.append(Hw[c].reshape(-1).cpu().numpy())
            out_s.append(self._gather(Hw))
        return np.stack(out_c, 1), np.stack(out_s, 1)

    def galerkin_step(self, V: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """(Δc, Δs, why): the minimiser of the exact reduced model over span(V) [m·D, k] for the
        cameras and all the shared coordinates. With V = [split step, S'⁻¹ S_cs] and one cluster
        (S' = S_cc) the span holds the exact solution, so STBA with Γ = ∞ is LM."""
        SV, SsV = self.camera_products(V)
        G = np.block([[V.T @ SV, SsV.T], [SsV, self.S_ss]])
        r = np.concatenate([V.T @ self.b_c, self.b_s])
        coef = _galerkin_solve(G, r)
        k = V.shape[1]
        dc, ds = V @ coef[:k], coef[k:]
        if not (np.all(np.isfinite(dc)) and np.all(np.isfinite(ds))):
            return None, None, "non-finite step"
        return dc, ds, ""

    def point_coupling(self, ds: np.ndarray) -> np.ndarray:
        """E_sᵀ Δs per point [n, 3]: the shared step's term in the point step (Eq. 15)."""
        lin = self.lin
        w = lin.zeros_like_parameters()
        w.update(self._as_groups(ds, lin.cost.device, lin.cost.dtype))
        return lin.jt(lin.j(w))[self.solver.e_name].detach().to("cpu", torch.float64).numpy()


class TwoLevelSpace:
    """The coarse space of the two-level step (module docstring), built batch by batch of the
    solver's dense clusters (:class:`~sbax.linear_solvers.cluster_schur.DenseBatch`) while each
    batch's split matrices S'_k are in the solver's buffer, so that the split step and the coarse
    vectors of a batch come from one assembly: :meth:`correct_batch` before each batch's split
    solve, :meth:`add_batch` after it, then :meth:`step`.

    ``x``: the solver's inputs (``_inputs``); ``free [m·D]`` (bool) the camera coordinates that are
    not held constant; ``Cpi`` the points' C_p⁻¹; ``shared``: the shared parameters, whose coupling
    S'⁻¹S_cs (the columns after the first of the solve's X) joins each cluster's coarse vectors."""

    def __init__(self, solver, x, num_vectors: int, free: np.ndarray | None, Cpi: np.ndarray,
                 shared: SharedColumns | None = None):
        m, D = solver.num_cameras, solver.D
        self.solver, self.x, self.num_vectors, self.free, self.Cpi, self.shared = solver, x, int(num_vectors), free, Cpi, shared
        self.has_split = _split_structure(solver)[3]
        self.ns = 0 if shared is None else shared.size
        self.nc = 1 + self.num_vectors + self.ns
        self.Ucam = np.zeros((m * D, self.nc))
        self.diag = np.empty((m, D, D))
        self.rhs = np.zeros(m * D)  # E C⁻¹ g_p, exact, batch by batch

    def correct_batch(self, batch: int) -> None:
        """The exact blocks S_kk of the clusters of ``solver.batches[batch]`` beside their split
        matrices in the buffer (:class:`ExactBlocks`; the triangles a factorisation of S'_k does not
        read) and their cameras' exact E C⁻¹ g_p."""
        _exact_correction(self.solver, self.x, self.Cpi, batch, self.diag, self.rhs)

    def add_batch(self, batch: int, X: np.ndarray) -> str:
        """The coarse vectors of the clusters of ``solver.batches[batch]``, whose split matrices and
        exact blocks (:meth:`correct_batch`) are in the buffer, from the rows of X [m·D, 1 + n_s]
        (the split step, the coupling) of their cameras; returns "" or why the space cannot be formed."""
        solver, nc, ns, num_vectors = self.solver, self.nc, self.ns, self.num_vectors
        Se = ExactBlocks(solver, self.diag)
        fine_S = solver._dense_matrices(solver._dense_buffer[: solver.batches[batch].size], batch)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # small dense problems: one thread is fastest (measured; more oversubscribe a busy machine)
        try:
            for k, g, j, rows in _clusters(solver, batch):
                d = rows.size
                Sk = Se.cluster(g, j)
                U = np.zeros((d, nc))
                U[:, 0] = X[rows, 0]
                if self.has_split[k] and num_vectors > 0:
                    # S'_k as the split solve factored it: float64 where its float32 factorisation failed
                    B = solver._float64_clusters.get((g, j), fine_S[g][j])[:d, :d]
                    Z = _top_generalised_eigenvectors(Sk, B, min(num_vectors, d), seed=k)
                    if Z is None and B.dtype != np.float64:  # not positive definite in float32 storage
                        Z = _top_generalised_eigenvectors(Sk, solver.float64_cluster(self.x, g, j)[:d, :d],
                                                          min(num_vectors, d), seed=k)
                    if Z is None:
                        return "a cluster's reduced camera system is not positive definite"
                    U[:, 1 : 1 + Z.shape[1]] = Z
                if ns:
                    U[:, nc - ns :] = X[rows, 1:]
                if self.free is not None:
                    U[~self.free[rows]] = 0.0
                self.Ucam[rows] = _orthonormal_columns(U, Sk, nc)
        finally:
            torch.set_num_threads(threads)
        return ""

    def step(self) -> tuple[np.ndarray | None, np.ndarray | None, str]:
        """(Δc [m·D], Δs or None, why): the Galerkin step over the space, once every batch is added."""
        solver, nc, ns, shared, Ucam = self.solver, self.nc, self.ns, self.shared, self.Ucam
        D, K = solver.D, solver.num_clusters
        lab_scalar = np.repeat(solver.cluster_of_camera, D)

        def project(v: np.ndarray) -> np.ndarray:  # Uᵀv for a camera vector v: cluster k's vectors act on its rows only
            out = np.zeros((K, nc))
            np.add.at(out, lab_scalar, Ucam * v[:, None])
            return out.reshape(-1)

        G = coarse_matrix(solver, self.x, Ucam, ExactBlocks(solver, self.diag), self.Cpi, orthonormal=True)
        r = project(self.rhs - self.x["g_c"].reshape(-1))
        if ns:
            cross = np.stack([project(shared.S_cs[:, j]) for j in range(ns)], 1)
            G = np.block([[G, cross], [cross.T, shared.S_ss]])
            r = np.concatenate([r, shared.b_s])
        coef = _galerkin_solve(G, r)
        out = np.einsum("sc,sc->s", Ucam, coef[: K * nc].reshape(K, nc)[lab_scalar])
        ds = coef[K * nc :] if ns else None
        if not np.all(np.isfinite(out)) or (ds is not None and not np.all(np.isfinite(ds))):
            return None, None, "non-finite two-level step"
        return out, ds, ""


def two_level_camera_step(solver, x, dc: np.ndarray, num_vectors: int, free: np.ndarray | None = None, *,
                          Cpi: np.ndarray | None = None, shared: SharedColumns | None = None,
                          coupling: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """The camera step [m·D] of the two-level method from the split step ``dc`` (module docstring),
    and the shared parameters' step (None without ``shared``), coupled to it exactly.

    ``solver`` is a :class:`~sbax.linear_solvers.cluster_schur.ClusterSchurSolver` that has solved
    the split systems of the inputs ``x`` (``_inputs``): the batch of clusters whose matrices are
    still in its buffer is used as it is, the others are assembled again (the solver builds the
    space during its split solve instead, :class:`TwoLevelSpace`, where it knows that the split
    step is not taken). ``free [m·D]`` (bool): the camera coordinates that are not held constant;
    ``Cpi`` the points' C_p⁻¹ if already computed; ``coupling [m·D, n_s]`` = S'⁻¹ S_cs, whose
    cluster parts join each cluster's coarse vectors (with one cluster the span then holds LM's
    step). Returns ``(None, None, why)`` where the exact system cannot be formed (a point block not
    positive definite)."""
    from sbax.kernels.cluster import physical_point_inverses

    m, D = solver.num_cameras, solver.D
    if Cpi is None:
        Cpi, ok = physical_point_inverses(x["V"], solver.phys_order, solver.phys_ptr, x["damp_p"])
        if not ok:
            return None, None, "a point block C_p is not positive definite"
    space = TwoLevelSpace(solver, x, num_vectors, free, Cpi, shared)
    X = dc[:, None] if coupling is None or coupling.shape[1] == 0 else np.concatenate([dc[:, None], coupling], axis=1)
    held = solver._buffer_batch
    for batch in ([held] if held is not None else []) + [b for b in range(len(solver.batches)) if b != held]:
        if batch != held and solver._assemble_batch(x, batch, np.zeros(m * D)) is None:
            return None, None, "a virtual point block is not positive definite"
        space.correct_batch(batch)
        why = space.add_batch(batch, X)
        if why:
            return None, None, why
    return space.step()
