"""STBA's cluster-diagonal reduced camera system (Zhou et al., ECCV 2020, Sec. 4.1–4.2).

Given a clustering of the cameras, every physical point p is split into one virtual point
per cluster that sees it (point splitting), and the virtual points of one cluster are bound
together (point binding). Cameras of different clusters then share no (virtual) point, so

    S' = B − E' C'⁻¹ E'ᵀ   is block-diagonal by cluster (Eq. 10),    S'_i Δc_i = b_i (Eq. 13),

with C'_v = Σ_{i ∈ v} V_iᵀ V_i + λ diag(Σ_{i ∈ v} V_iᵀ V_i) per virtual point v (the damping
D' of the split problem) and b' = −g_c + E' C'⁻¹ g'_p. The point step then comes from the
full, unsplit point system (Eq. 15 = Eq. 6): Δp = C⁻¹ (−g_p − Eᵀ Δc).

Steepest-descent correction (Sec. 4.3): the split problem's exact right-hand side is
−(J'ᵀf + Aᵀν) with ν = −(A H⁻¹ Aᵀ)⁻¹ A H⁻¹ J'ᵀf for the equality constraints A Δx' = 0 between
virtual copies of a point. With H ≈ diag(H_λ) = h, the constraint rows of one physical point
only tie its own virtual points, and the projection has a closed form, per coordinate:
g'_v = h_v Σ_u g_u / Σ_u h_u over the virtual points u of the same physical point (any basis
of the constraints gives the same Aᵀν). Since the virtual gradients and the virtual diagonals
add up to the physical ones, Σ_u g_u = g_p and Σ_u h_u = diag(C_p) + d_p, so the kernel forms
g'_v from the physical point's numbers directly. Camera gradients are unchanged. It is
applied when λ ≥ ``min_lambda_for_correction`` (0.1, as the paper); STBA* is without it.

How the clusters are solved (``cluster_solve``):

* ``dense`` (default; the paper's "dense LLᵀ factorization ... due to the dense connectivity
  inside camera clusters", Sec. 5.1): one compiled kernel writes each cluster's S'_i straight
  into a column-major dense matrix in one buffer kept from iteration to iteration
  (:mod:`sbax.kernels.cluster`, in parallel over chunks of whole clusters). The clusters go in
  batches (:class:`DenseBatch`; by default one of all clusters, ``dense_batch_bytes`` for smaller
  ones) that take the buffer in turn: each batch is assembled, factored and, for the two-level
  step, given its coarse vectors before the next, so the buffer holds one batch, not all
  clusters' matrices. The clusters are
  grouped by size (on CUDA sizes above 16 are rounded up by at most 1/16, the padding rows set
  to the identity, so that each size class is one batch) and handed as zero-copy views to
  :func:`solve_cluster_systems`, a pure function of plain arrays: on CUDA one batched
  ``torch.linalg.cholesky_ex`` per group; on the CPU one call per cluster at its own size,
  each using all of torch's threads (measured faster than batched calls or a thread pool of
  single-threaded ones). Nothing of the factorisation is shared
  between iterations, so a new clustering costs nothing extra.
  Clusters of more than ``max_dense_cluster_size`` cameras (Γ = ∞: one cluster of all
  cameras) go to the ``cholmod`` path instead.
* ``cholmod``: the block-diagonal S' of those clusters as one sparse matrix, factored by
  CHOLMOD (supernodal); its symbolic analysis is kept while the clustering of those cameras
  does not change (Γ = ∞: once per solve).

Precision (``cluster_precision``; STBA's default float32, this class's float64): the dense
cluster matrices can be stored, assembled (float64 arithmetic, each update rounded to the
float32 entry) and factored in float32, half the buffer's bytes; the right-hand sides, the
solutions, the point step, the model decrease and the costs stay float64. The step then moves by
about κ·2⁻²⁴ (κ of the Jacobi-scaled S'_k), which LM's acceptance test, in float64, absorbs
(measured in ``docs/stba.md``, section 6). A cluster whose float32 Cholesky fails is assembled
again alone in float64 and solved so (:meth:`ClusterSchurSolver.float64_cluster`), so float32
fails nowhere float64 succeeds. One cluster stays float64.

With a single cluster (Γ = ∞) the virtual points are the physical ones and the step is
exactly LM's.

The step taken (``coarse_vectors``): None is the paper's split step above. A number (STBA's
default, 16) is the two-level step of :mod:`sbax.linear_solvers.cluster_coarse`: the split step
of each cluster and that many vectors per cluster where the split system is furthest from the
exact one, combined by the exact reduced model (the split step alone overshoots with small
clusters, S' ≤ S; see ``docs/stba.md``). Its step decreases the model in every iteration.

Problems with several camera-side arguments (COLMAP / libmv: ``poses`` and ``intrinsics``): the
argument with the most blocks is clustered; the others, shared by several cameras, are held
where constant (``--fix-intrinsics``) and otherwise solved as a group of their own, their
coupling to the cameras through the exact reduced system (:class:`~sbax.linear_solvers.
cluster_coarse.SharedColumns`); with one cluster that step is LM's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
import torch

from sbax import chunking
from sbax.enums import ClusterPrecision as ClusterPrecision
from sbax.enums import ClusterSolveType as ClusterSolveType
from sbax.enums import StepModel as StepModel
from sbax.linear_solvers.base import (
    LinearSolver,
    LinearSolverOptions,
    LinearSolverSummary,
    LinearSolverTermination,
    TangentLayout,
)
from sbax.linear_solvers.schur import HAVE_CHOLMOD, _cholmod, float64_host, jacobian_host, symmetric_block_csc

MAX_SHARED_PARAMETERS = 64  # free parameters of the groups that cameras share (a few Jacobian products each per step)
# The dense clusters can be assembled and used in batches whose matrices fill at most this many
# bytes (and at least two clusters per thread): one buffer of that size instead of all clusters'
# matrices at once (96 MB at 2000 cameras and Γ = 100). 0, the default: one batch of all clusters,
# since batches cost time: at 1.1M observations, 16 MiB batches peak 70 MB lower and take 10-25 %
# longer per linear solve (an assembly per batch, and a second one for the batches not in the
# buffer when the split step is tried and not taken); ``--stba-batch-mb`` sets it.
DENSE_BATCH_BYTES = 0
BATCH_CLUSTERS_PER_THREAD = 2  # at least this many clusters per thread in a batch
# Steps of iterative refinement (residual in float64, against the stored float32 matrix) after a
# float32 cluster solve; none by default: the step's error is the float32 rounding of the stored
# matrix, which refinement against that matrix cannot remove (measured on the 1800-point Ladybug
# subset: the step's distance to float64's 1.45e-6 → 1.24e-6 at λ = 0.1, 2.8e-4 → 2.7e-4 at λ = 1e-4).
CLUSTER_REFINEMENT_STEPS = 0


@dataclass(frozen=True, eq=False)
class DenseBatch:
    """Consecutive dense clusters whose matrices S'_k are assembled, factored and used together, at
    their offsets from the start of the solver's one buffer (positions below are into it)."""

    groups: range  # their size classes: indices into ClusterSchurSolver.groups
    clusters: range  # their clusters, in processing order
    size: int  # floats of their matrices
    chunk_ptr: np.ndarray  # the kernel's chunks of whole clusters: virtual points chunk_ptr[c]:chunk_ptr[c+1]
    zero_ptr: np.ndarray  # the part of the buffer chunk c zeroes: zero_ptr[c]:zero_ptr[c+1]
    diag_index: np.ndarray  # the diagonal entries of their cameras
    diag_scalar: np.ndarray  # the camera scalar of each of these entries
    pad_index: np.ndarray  # the diagonal entries of padding rows (set to 1)



def padded_cluster_size(size: np.ndarray) -> np.ndarray:
    """The batch size class of clusters of ``size`` cameras: exact up to 16, above rounded up to
    a multiple of 2^(⌊log₂ size⌋ − 4) (at most 1/16 more rows, ≤ 20 % more Cholesky work)."""
    size = np.asarray(size, dtype=np.int64)
    step = np.where(size > 16, 2 ** np.maximum(np.floor(np.log2(np.maximum(size, 1))).astype(np.int64) - 4, 0), 1)
    return -(-size // step) * step


def batch_starts(nbytes: np.ndarray, max_bytes: int, min_count: int) -> list[int]:
    """The first cluster of each batch of consecutive clusters of ``nbytes`` bytes each: as few
    batches as hold at most ``max_bytes`` each (0: no limit) where each has ``min_count`` clusters
    or more, the largest batch as small as that number allows (a greedy cut under a bisected
    capacity, from the last cluster back: the clusters come by size, the largest last, and too few
    left at the front, small ones, join the next batch).

    >>> batch_starts(np.array([1, 1, 1, 1, 2, 2, 2, 2]), 4, 2)
    [0, 4, 6]
    """
    K, total = len(nbytes), int(np.sum(nbytes))
    if K == 0:
        return [0]
    num = max(1, min(-(-total // max_bytes) if max_bytes else 1, K // max(min_count, 1)))

    def greedy(cap: float) -> list[int]:
        starts, used, count = [], 0, 0
        for k in range(K - 1, -1, -1):  # a loop over the clusters
            if count >= min_count and used + nbytes[k] > cap:
                starts.append(k + 1)
                used, count = 0, 0
            used, count = used + int(nbytes[k]), count + 1
        if count < min_count and starts:
            starts.pop()  # too few clusters left for a batch of their own
        return [0] + starts[::-1]

    lo, hi = max(float(np.max(nbytes)), total / num) - 1.0, float(total)
    while hi - lo > 1.0:  # the smallest capacity that the greedy cut fits into ``num`` batches
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if len(greedy(mid)) <= num else (mid, hi)
    return greedy(hi)


def _lower_symmetric_product(A: torch.Tensor, X: torch.Tensor, work: torch.Tensor) -> torch.Tensor:
    """A X in float64 for the symmetric matrices A [..., d, d] given by their lower triangles
    (float32 or float64; the strict upper triangle is not read) and X [..., d, k] float64;
    ``work`` (float64, A's shape) holds A widened."""
    work.copy_(A)
    work.tril_()
    return work @ X + work.mT @ X - torch.diagonal(work, dim1=-2, dim2=-1)[..., None] * X


def solve_cluster_systems(S_groups: list[np.ndarray], b_groups: list[np.ndarray], *, dims: list[np.ndarray] | None = None,
                          device: str | torch.device = "cpu", batched: bool | None = None, refinement_steps: int = 0,
                          fallback=None) -> tuple[list[np.ndarray], bool]:
    """Solves S_k x_k = b_k for every cluster k by dense Cholesky.

    ``S_groups[g]`` is [n_g, d_g, d_g] (float64 or float32; only the lower triangle is read),
    ``b_groups[g]`` is [n_g, d_g] (or [n_g, d_g, k]: k right-hand sides; float64); ``dims[g][j]``
    (default d_g) is the size of cluster j's own system, the leading block of its padded matrix (the
    rest of the solution is zero). Returns the solutions (shaped as ``b_groups``, float64) and False
    if a matrix was not positive definite or a solution not finite. A pure function of plain arrays,
    so it can run anywhere (a worker process, another machine). ``batched`` (default: on CUDA) makes
    each group one batched call on the padded matrices (padding rows must be the identity);
    otherwise each cluster is one call on its exact leading block, which is faster on the CPU.

    A float32 matrix is factored in float32 and its triangular solves run on the right-hand side
    rounded to float32; then ``refinement_steps`` steps of iterative refinement
    x ← x + S⁻¹(b − S x), the residual b − S x formed in float64 from the stored matrix. Where a
    float32 factorisation fails (not positive definite in float32 rounding), that cluster is
    factored and solved in float64 instead, of ``fallback(g, j)`` (its [d_g, d_g] matrix in
    float64, lower triangle read; e.g. assembled again in float64) if given, else of its stored
    matrix widened: so a float32 matrix fails only where float64 does too.

    >>> S = np.array([[[4.0, 0.0], [2.0, 3.0]]]); b = np.array([[2.0, 1.0]])
    >>> x, ok = solve_cluster_systems([S], [b])
    >>> np.round(x[0], 6).tolist(), ok
    ([[0.5, 0.0]], True)
    """
    device = torch.device(device)
    batched = device.type != "cpu" if batched is None else batched
    xs, good = [], True
    dtype = S_groups[0].dtype if S_groups else np.dtype(np.float64)
    if any(S.dtype != dtype for S in S_groups) or dtype not in (np.float32, np.float64):
        raise ValueError(f"the cluster matrices must all be float64 or all float32, got {sorted({str(S.dtype) for S in S_groups})}")
    low = dtype == np.float32
    tdtype = torch.float32 if low else torch.float64
    refine = int(refinement_steps) if low else 0

    def widened(g: int, j: int, S_j: torch.Tensor) -> torch.Tensor:  # the float64 matrix of a float32 failure
        return torch.from_numpy(np.asarray(fallback(g, j), dtype=np.float64)) if fallback is not None else S_j.to(torch.float64)

    # One factor buffer for all clusters (they are factored one after the other): few fresh pages.
    size = max((S.shape[1] ** 2 for S in S_groups), default=0)
    L_buf = None if batched else torch.empty(size, dtype=tdtype)
    work_buf = torch.empty(size if refine and not batched else 0, dtype=torch.float64)
    for g, (S_np, b_np) in enumerate(zip(S_groups, b_groups)):
        S, b = torch.from_numpy(S_np), torch.from_numpy(np.asarray(b_np, dtype=np.float64))
        many = b.dim() == 3  # several right-hand sides [n_g, d_g, k]
        if batched:
            Sd, B = S.to(device), (b if many else b[..., None]).to(device)
            L, info = torch.linalg.cholesky_ex(Sd)
            x = torch.cholesky_solve(B.to(tdtype), L).to(torch.float64)
            for _ in range(refine):
                work = torch.empty(Sd.shape, dtype=torch.float64, device=device)
                x += torch.cholesky_solve((B - _lower_symmetric_product(Sd, x, work)).to(tdtype), L).to(torch.float64)
            if low:
                for j in torch.nonzero(info).reshape(-1).tolist():  # float32 failures, in float64
                    L64, info64 = torch.linalg.cholesky_ex(widened(g, j, S[j]).to(device))
                    x[j] = torch.cholesky_solve(B[j], L64)
                    info[j] = info64
            x = x if many else x[..., 0]
            good = good and bool((info == 0).all()) and bool(torch.isfinite(x).all())
            xs.append(x.cpu().numpy())
            continue
        x = torch.zeros(b.shape, dtype=torch.float64)
        info = torch.empty((), dtype=torch.int32)
        for j in range(S.shape[0]):
            d = int(dims[g][j]) if dims is not None else S.shape[1]
            A = S[j, :d, :d]
            B = b[j, :d] if many else b[j, :d, None]
            L = L_buf[: d * d].view(d, d).mT  # column-major, as LAPACK writes it
            torch.linalg.cholesky_ex(A, out=(L, info))
            if low and int(info) != 0:  # not positive definite in float32: this cluster in float64
                L64, info64 = torch.linalg.cholesky_ex(widened(g, j, S[j])[:d, :d])
                good = good and int(info64) == 0
                z = torch.cholesky_solve(B, L64)
            else:
                good = good and int(info) == 0
                # two triangular solves: measured 4x faster than cholesky_solve at these sizes on the CPU
                z = torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, B.to(tdtype), upper=False),
                                                  upper=True).to(torch.float64)
                for _ in range(refine):
                    r = (B - _lower_symmetric_product(A, z, work_buf[: d * d].view(d, d))).to(tdtype)
                    z += torch.linalg.solve_triangular(L.mT, torch.linalg.solve_triangular(L, r, upper=False),
                                                       upper=True).to(torch.float64)
            x[j, :d] = z if many else z[:, 0]
        good = good and bool(torch.isfinite(x).all())
        xs.append(x.numpy())
    return xs, good


class ClusterSchurSolver(LinearSolver):
    """Cluster-diagonal Schur solver; call :meth:`set_clustering` before each solve.

    >>> # solver = ClusterSchurSolver(problem); solver.set_clustering(labels); step, summary = solver.solve(lin, damping)
    """

    def __init__(self, problem, options: LinearSolverOptions | None = None, *,
                 cluster_solve: ClusterSolveType | str = ClusterSolveType.DENSE, max_dense_cluster_size: int = 256,
                 model: StepModel | str = StepModel.FULL, batched: bool | None = None, coarse_vectors: int | None = None,
                 dense_batch_bytes: int | None = None, cluster_precision: ClusterPrecision | str = ClusterPrecision.FLOAT64,
                 refinement_steps: int = CLUSTER_REFINEMENT_STEPS):
        """``batched``: pad the clusters to size classes and factor each class in one batched call
        (default: when the problem lives on CUDA). ``coarse_vectors``: None for the split step of the
        paper; a number for the two-level step with that many coarse vectors per cluster besides
        the cluster's own split step (:mod:`sbax.linear_solvers.cluster_coarse`).
        ``dense_batch_bytes``: the dense clusters' matrices are assembled and used in batches of
        at most about this many bytes (:class:`DenseBatch`; default :data:`DENSE_BATCH_BYTES`; 0: all
        at once); the step does not depend on it. ``cluster_precision``: the dense cluster matrices
        stored and factored in float64 or float32 (:func:`solve_cluster_systems`; everything else
        stays float64; one cluster stays float64, so that it is LM's step exactly; float64 by default
        here, the exact reference, float32 by STBA's default), ``refinement_steps`` steps of iterative
        refinement after a float32 solve (default :data:`CLUSTER_REFINEMENT_STEPS`)."""
        self.options = options or LinearSolverOptions()
        self.model = StepModel(model)
        self.cluster_solve = ClusterSolveType(cluster_solve)
        if max_dense_cluster_size < 1:
            raise ValueError(f"max_dense_cluster_size must be >= 1, got {max_dense_cluster_size}")
        self.max_dense = int(max_dense_cluster_size)
        if dense_batch_bytes is not None and dense_batch_bytes < 0:
            raise ValueError(f"dense_batch_bytes must be None or >= 0, got {dense_batch_bytes}")
        self.dense_batch_bytes = DENSE_BATCH_BYTES if dense_batch_bytes is None else int(dense_batch_bytes)
        if cluster_precision not in set(ClusterPrecision):
            raise ValueError(f"cluster_precision must be one of {[str(k) for k in ClusterPrecision]}, got {cluster_precision!r}")
        self.cluster_precision = ClusterPrecision(cluster_precision)
        self.cluster_dtype = np.dtype(np.float64)  # of the current clustering's matrices (set by _prepare)
        self.used_float32 = False  # a solve has factored float32 cluster matrices
        if refinement_steps < 0:
            raise ValueError(f"refinement_steps must be >= 0, got {refinement_steps}")
        self.refinement_steps = int(refinement_steps)
        self.num_precision_fallbacks = 0  # float32 cluster factorisations that failed and were done in float64
        if coarse_vectors is not None and coarse_vectors < 0:
            raise ValueError(f"coarse_vectors must be None or >= 0, got {coarse_vectors}")
        self.coarse_vectors = coarse_vectors
        e_name = problem.eliminate
        if e_name is None or len(problem.residual_groups) != 1:
            raise ValueError("STBA needs one residual group and an eliminated (point) group (BAL-style problems)")
        rg = problem.residual_groups[0]
        args = [a for a in rg.arguments if a != e_name]
        if e_name not in rg.arguments or not args or len(set(rg.arguments)) != len(rg.arguments) \
                or problem.parameter_groups[e_name].block_size != 3:
            raise ValueError("STBA needs residuals of 3-d points and camera-side arguments, each group once (BA problems)")
        self.problem = problem
        self.batched = problem.parameter_groups[e_name].values.device.type == "cuda" if batched is None else bool(batched)
        # The clustered group is the camera-side argument with the most blocks (BAL cameras, COLMAP
        # poses); the others (COLMAP / libmv intrinsics, shared by the images of one camera) are solved
        # as a group of their own, and ignored where they are held constant.
        c_name = max(args, key=lambda a: (problem.parameter_groups[a].num_blocks, -args.index(a)))
        self.shared = [a for a in args if a != c_name and problem.parameter_groups[a].num_free > 0]
        num_shared = sum(problem.parameter_groups[a].num_free for a in self.shared)
        if num_shared > MAX_SHARED_PARAMETERS:
            raise ValueError(f"STBA solves the parameters that cameras share ({', '.join(self.shared)}) as one dense group, "
                             f"at most {MAX_SHARED_PARAMETERS}; this problem has {num_shared} (hold them constant, e.g. "
                             "--fix-intrinsics, or solve with --method lm)")
        self.e_name, self.c_name = e_name, c_name
        self.residual_group = rg
        self.e_pos, self.c_pos = rg.arguments.index(e_name), rg.arguments.index(self.c_name)
        self.layout = TangentLayout(problem, [self.c_name])
        self.num_cameras = problem.parameter_groups[self.c_name].num_blocks
        self.num_points = problem.parameter_groups[e_name].num_blocks
        self.D = problem.parameter_groups[self.c_name].block_size
        # Per-observation arrays, the solver's largest after its cluster matrices: the camera and
        # point indices are the problem's own (a view, no copy, where they are int64 on the CPU),
        # the orders and offsets it adds are int32 where they fit (half the bytes; the kernels take either).
        self.cam = np.asarray(rg.indices[self.c_pos].cpu().numpy(), dtype=np.int64)
        self.pt = np.asarray(rg.indices[self.e_pos].cpu().numpy(), dtype=np.int64)
        q = self.cam.shape[0]
        self.index_dtype = np.int32 if max(q, self.num_points, self.num_cameras * self.D) < 2**31 - 1 else np.int64
        # Physical points' observations (for the point step), sorted by camera within a point.
        self.phys_order = np.lexsort((self.cam, self.pt)).astype(self.index_dtype)
        self.phys_ptr = np.concatenate([[0], np.cumsum(np.bincount(self.pt, minlength=self.num_points))]).astype(self.index_dtype)
        self.used = "dense" if self.cluster_solve == ClusterSolveType.DENSE else ("cholmod" if HAVE_CHOLMOD else "scipy")
        self.correct = False  # apply the steepest-descent correction in the next solve
        # With the two-level step: take the split step instead where its efficiency bound reaches this (None: never).
        self.min_split_efficiency: float | None = None
        self.last_split_efficiency = float("nan")
        self._sparse_key = None
        self._sparse_cache = None
        self._dense_buffer = np.zeros(0)  # the dense clusters' matrices, reused across iterations
        self._float64_clusters = {}  # (group, position) -> the float64 matrix of a float32 failure, for the batch in the buffer
        mask = problem.parameter_groups[self.c_name].constant_mask
        self.free = None if mask is None else ~mask.cpu().numpy().reshape(-1)
        # One cluster until told otherwise; prepared on first use (the loop sets a clustering first).
        self.labels = np.zeros(self.num_cameras, dtype=np.int64)
        self.num_clusters = 1
        self._prepared = False

    # ----------------------------------------------------------------------------------------
    # Structure of one clustering

    def set_clustering(self, labels: np.ndarray) -> None:
        labels = np.asarray(labels, dtype=np.int64)
        if labels.shape != (self.num_cameras,):
            raise ValueError(f"labels must have one entry per camera ({self.num_cameras}), got {labels.shape}")
        if labels.size and labels.min() < 0:
            raise ValueError("labels must be >= 0")
        self.labels = labels
        self._prepare()

    def _ensure_prepared(self) -> None:
        if not self._prepared:
            self._prepare()

    def _prepare(self) -> None:
        """Virtual points, the dense storage of each cluster's S'_i and the sparse remainder."""
        m, n, q = self.num_cameras, self.num_points, self.cam.shape[0]
        sizes = np.bincount(self.labels, minlength=int(self.labels.max()) + 1 if m else 0)
        present = np.flatnonzero(sizes)
        K = present.size
        self.num_clusters = int(K)
        sizes = sizes[present]
        compact = np.full(int(self.labels.max()) + 1 if m else 0, -1, dtype=np.int64)
        compact[present] = np.arange(K)
        lab = compact[self.labels]
        dense = sizes <= (self.max_dense if self.cluster_solve == ClusterSolveType.DENSE else 0)
        # Size classes (padding) only where the clusters are batched (CUDA); the CPU factors each at its size.
        padded = np.where(dense, padded_cluster_size(sizes), sizes) if self.batched else sizes
        # Processing order of the clusters: the dense ones by size class, then the sparse ones.
        corder = np.lexsort((np.arange(K), padded, ~dense))
        rank = np.empty(K, dtype=np.int64)
        rank[corder] = np.arange(K)
        lab = rank[lab]  # cluster of each camera, in processing order
        sizes, padded, dense = sizes[corder], padded[corder], dense[corder]
        self.num_dense_clusters = Kd = int(dense.sum())
        cam_sorted = np.argsort(lab, kind="stable")  # cameras by cluster, ascending ids inside
        cstart = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        loc = np.empty(m, dtype=np.int64)
        loc[cam_sorted] = np.arange(m) - cstart[lab[cam_sorted]]
        self.cluster_of_camera, self.local_index = lab, loc
        self.cluster_cameras = cam_sorted
        self.cluster_start = cstart

        # Virtual points: observations sorted by (cluster, point, camera). Built every iteration
        # beside the Jacobian and the cluster matrices, so the temporaries are freed as soon as used.
        idt = self.index_dtype
        self.order = None  # the previous clustering's, freed before this one's is built
        lab_obs = lab[self.cam]
        if K * max(n, 1) * max(m, 1) < 2**62:
            key = (lab_obs * n + self.pt) * m + self.cam
            order = np.argsort(key, kind="stable").astype(idt)
            del key
        else:  # pragma: no cover - astronomically large problems
            order = np.lexsort((self.cam, self.pt, lab_obs)).astype(idt)
        vkey = lab_obs[order] * n + self.pt[order]
        new = np.ones(q, dtype=bool)
        new[1:] = vkey[1:] != vkey[:-1]
        del vkey
        starts = np.flatnonzero(new)
        self.order = order
        self.vptr = np.concatenate([starts, [q]]).astype(idt)
        nv = starts.size
        self.num_virtual = int(nv)
        del new
        self.vpoint = self.pt[order[starts]].astype(idt)
        vlab = lab_obs[order[starts]]
        del lab_obs
        cluster_vptr = np.searchsorted(vlab, np.arange(K + 1)).astype(np.int64)
        counts = np.diff(self.vptr)
        self.max_track = int(counts.max()) if nv else 1
        # float32 where asked for and there are several clusters: one cluster is LM's reduced camera
        # system, kept in float64 so that STBA with one cluster (Γ = ∞) is LM exactly
        low = self.cluster_precision == ClusterPrecision.FLOAT32 and K > 1
        self.cluster_dtype = np.dtype(np.float32 if low else np.float64)
        self._prepare_dense(sizes[:Kd], padded[:Kd], lab, loc, cam_sorted, cstart, cluster_vptr)
        self.sparse_vptr0 = int(cluster_vptr[Kd]) if K else 0
        self._prepare_sparse(lab, Kd, cam_sorted, cstart)
        self._prepared = True

    def _prepare_dense(self, sizes, padded, lab, loc, cam_sorted, cstart, cluster_vptr) -> None:
        """The dense clusters' storage (clusters ``0 … Kd−1`` in processing order, of ``sizes``
        cameras, ``padded`` to their size class): batches of consecutive clusters, each as many as
        fill ``dense_batch_bytes`` (at least two per thread), laid out from the start of the one
        buffer they share in turn; inside a batch, cluster k is [D P_k, D P_k] at its offset, its
        upper triangle written row-major = its lower triangle column-major (see the kernel). The
        kernels' chunks are the clusters, one each, handed out to the threads one at a time from
        the largest (the last) down: with a few clusters per batch, equal-work chunks of several
        clusters cannot keep two threads equally busy."""
        m, D, Kd = self.num_cameras, self.D, sizes.size
        threads = self.options.num_threads
        a = np.arange(D)
        floats = (D * padded) ** 2
        first = batch_starts(self.cluster_dtype.itemsize * floats, self.dense_batch_bytes, BATCH_CLUSTERS_PER_THREAD * threads) + [Kd] if Kd else [0]
        mat_off = np.zeros(Kd, dtype=np.int64)  # each cluster's offset in its batch
        for k0, k1 in zip(first[:-1], first[1:]):
            mat_off[k0:k1] = np.concatenate([[0], np.cumsum(floats[k0 : k1 - 1])])
        is_dense_cam = lab < Kd
        dense_lab = lab[is_dense_cam]
        self.cam_base = np.zeros(m, dtype=np.int64)
        self.cam_base[is_dense_cam] = mat_off[dense_lab]
        self.cam_ld = np.zeros(m, dtype=np.int64)
        self.cam_ld[is_dense_cam] = D * padded[dense_lab]
        self.cam_block = loc.astype(np.int64)
        self.groups, self.batches = [], []
        self.group_first = []  # the first cluster (in processing order) of each size class
        for k0, k1 in zip(first[:-1], first[1:]):
            end = int(mat_off[k1 - 1] + floats[k1 - 1])
            local = np.append(mat_off[k0:k1], end)
            bounds = np.arange(k1 - k0 + 1)  # one chunk per cluster
            cams = cam_sorted[cstart[k0] : cstart[k1]]
            diag_index = (self.cam_base[cams][:, None] + (loc[cams][:, None] * D + a) * (self.cam_ld[cams][:, None] + 1)).ravel()
            # Size classes of equal padded size: one batched factorisation each (on CUDA).
            g0, pad_index, k = len(self.groups), [], k0
            while k < k1:
                kn = k + int(np.searchsorted(padded[k:k1], padded[k], side="right"))
                P = int(padded[k])
                members = np.full((kn - k, P), -1, dtype=np.int64)
                for j, c in enumerate(range(k, kn)):  # a loop over the clusters of one size class
                    members[j, : sizes[c]] = cam_sorted[cstart[c] : cstart[c + 1]]
                    pb = np.arange(sizes[c], P)
                    pad_index.append(mat_off[c] + ((pb[:, None] * D + a) * (P * D + 1)).ravel())
                scal = np.where(members[:, :, None] >= 0, members[:, :, None] * D + a, m * D).reshape(kn - k, P * D)
                self.groups.append((int(mat_off[k]), kn - k, P, scal, D * sizes[k:kn]))
                self.group_first.append(k)
                k = kn
            self.batches.append(DenseBatch(
                groups=range(g0, len(self.groups)), clusters=range(k0, k1), size=end,
                chunk_ptr=cluster_vptr[k0 + bounds].astype(np.int64), zero_ptr=local[bounds].astype(np.int64),
                diag_index=diag_index, diag_scalar=(cams[:, None] * D + a).ravel(),
                pad_index=np.concatenate(pad_index).ravel() if pad_index else np.zeros(0, np.int64)))
        self.dense_size = max((b.size for b in self.batches), default=0)  # floats of the buffer in use
        self._buffer_batch = None  # the batch whose matrices are in the buffer

    def _prepare_sparse(self, lab, Kd, cam_sorted, cstart) -> None:
        """The block-CSR structure of the clusters solved by CHOLMOD (kept while they do not change)."""
        m, D = self.num_cameras, self.D
        self.sparse_cams = cam_sorted[cstart[Kd]:]
        if self.sparse_cams.size == 0:
            self._sparse = None
            return
        key = (self.sparse_cams.tobytes(), lab[self.sparse_cams].tobytes())
        if key == self._sparse_key:
            self._sparse = self._sparse_cache
            return
        ms = self.sparse_cams.size
        sub = np.full(m, -1, dtype=np.int64)
        sub[self.sparse_cams] = np.arange(ms)
        v0, q0 = self.sparse_vptr0, int(self.vptr[self.sparse_vptr0])
        order = self.order[q0:]
        ptr = (self.vptr[v0:] - q0).astype(np.int64)
        nvs = ptr.size - 1
        vloc = np.repeat(np.arange(nvs), np.diff(ptr))
        M = sp.csr_matrix((np.ones(order.size), (sub[self.cam[order]], vloc)), shape=(ms, nvs))
        G = sp.triu(M @ M.T + sp.identity(ms, format="csr"), format="csr")
        G.sort_indices()
        row_ptr, col = G.indptr.astype(np.int64), G.indices.astype(np.int64)
        blk = sub[self.cam][:, None].copy()
        diag_pos = np.repeat(row_ptr[:-1] * D * D, D) + np.tile(np.arange(D) * (D + 1), ms)
        self._sparse = dict(sub=sub, order=order, ptr=ptr, row_ptr=row_ptr, col=col, blk=blk, f_scalar=blk * D,
                            flat_size=int(col.size) * D * D, csc=symmetric_block_csc(row_ptr, col, D, ms), diag_pos=diag_pos,
                            scalars=(self.sparse_cams[:, None] * D + np.arange(D)).ravel(), factor=None)
        self._sparse_key, self._sparse_cache = key, self._sparse

    # ----------------------------------------------------------------------------------------
    # One solve

    def _inputs(self, lin, damping):
        host = float64_host
        gl = lin.groups[0]
        cn = lin.jacobian_column_norms_squared()
        return dict(W=jacobian_host(gl.jacobians[self.c_pos]), V=jacobian_host(gl.jacobians[self.e_pos]), r=host(gl.residuals),
                    damp_c=host(damping[self.c_name]), damp_p=host(damping[self.e_name]), cn_p=host(cn[self.e_name]),
                    g_c=host(lin.gradient[self.c_name]), g_p=host(lin.gradient[self.e_name]))

    def _assemble_batch(self, x, batch: int, rhs: np.ndarray) -> np.ndarray | None:
        """The dense cluster matrices of ``batches[batch]`` into the buffer (returned: the flat part
        in use) and their cameras' E C⁻¹ g added to ``rhs [m·D]``; None if a C_v is not SPD."""
        from sbax.kernels.cluster import cluster_schur_eliminate

        self._ensure_prepared()
        if self._dense_buffer.size < self.dense_size or self._dense_buffer.dtype != self.cluster_dtype:
            # grown with headroom: the next clusterings differ a little
            self._dense_buffer = np.empty(self.dense_size + self.dense_size // 4, dtype=self.cluster_dtype)
        bt = self.batches[batch]
        S = self._dense_buffer[: bt.size]  # zeroed by the kernel, chunk by chunk
        self._buffer_batch = batch
        self._float64_clusters = {}
        self.used_float32 = self.used_float32 or self.cluster_dtype == np.float32
        with numba.parallel_chunksize(1):  # the chunks handed out one at a time, the largest first (see the kernel)
            ok = cluster_schur_eliminate(x["W"], x["V"], x["r"], self.order, self.vptr, self.vpoint, self.cam, x["damp_p"],
                                         x["cn_p"], x["g_p"], self.correct, self.cam_base, self.cam_block, self.cam_ld,
                                         bt.chunk_ptr, bt.zero_ptr, self.max_track, S, rhs)
        if not ok:
            self._buffer_batch = None
            return None
        S[bt.diag_index] += x["damp_c"].reshape(-1)[bt.diag_scalar]
        S[bt.pad_index] = 1.0
        return S

    def float64_cluster(self, x, g: int, j: int) -> np.ndarray:
        """Cluster ``j`` of size class ``g`` (of the batch in the buffer) assembled again, alone, in
        float64: its [D P_g, D P_g] matrix as :meth:`_dense_matrices` gives it (lower triangle
        filled, damped, padding rows the identity). For a cluster whose float32 factorisation
        failed; kept for the two-level step's use of the same batch."""
        from sbax.kernels.cluster import cluster_schur_eliminate

        if (g, j) in self._float64_clusters:
            return self._float64_clusters[g, j]
        m, D = self.num_cameras, self.D
        off, _, P, _, dims = self.groups[g]
        N, c = P * D, self.group_first[g] + j
        bt = self.batches[self._buffer_batch]
        local = c - bt.clusters.start  # the kernel's chunk of this cluster in its batch
        base = off + j * N * N
        S = np.empty(N * N)
        cams = self.cluster_cameras[self.cluster_start[c] : self.cluster_start[c + 1]]
        with numba.parallel_chunksize(1):
            cluster_schur_eliminate(x["W"], x["V"], x["r"], self.order, self.vptr, self.vpoint, self.cam, x["damp_p"],
                                    x["cn_p"], x["g_p"], self.correct, self.cam_base - base, self.cam_block, self.cam_ld,
                                    bt.chunk_ptr[local : local + 2], np.array([0, N * N], dtype=np.int64), self.max_track,
                                    S, np.zeros(m * D))
        rows = (self.local_index[cams][:, None] * D + np.arange(D)).ravel()
        S[rows * (N + 1)] += x["damp_c"].reshape(-1)[(cams[:, None] * D + np.arange(D)).ravel()]
        pad = np.arange(int(dims[j]), N)
        S[pad * (N + 1)] = 1.0
        self._float64_clusters[g, j] = out = S.reshape(N, N).T
        self.num_precision_fallbacks += 1
        return out

    def release_buffer(self) -> None:
        """Frees the dense clusters' buffer (made again by the next assembly)."""
        self._dense_buffer = np.zeros(0, dtype=self.cluster_dtype)
        self._buffer_batch = None
        self._float64_clusters = {}

    def _sparse_system(self, x, rhs):
        """The clusters above ``max_dense_cluster_size`` through the block-CSR Schur kernel."""
        from sbax.kernels.schur import schur_eliminate_ba

        sp_ = self._sparse
        v0 = self.sparse_vptr0
        order, ptr = sp_["order"], sp_["ptr"]
        V = x["V"]
        Vo = V[order].astype(np.float64, copy=False)  # float32 storage: the sums in float64, as the kernels' are
        vv = np.einsum("qrd,qrd->qd", Vo, Vo)
        del Vo
        cn_v = np.add.reduceat(vv, ptr[:-1], axis=0)
        vp = self.vpoint[v0:]
        cn_p, damp_p = x["cn_p"][vp], x["damp_p"][vp]
        with np.errstate(divide="ignore", invalid="ignore"):
            damp_v = np.where(cn_p > 0, damp_p * cn_v / np.where(cn_p > 0, cn_p, 1.0), damp_p)
            ge = (cn_v + damp_v) * np.where(cn_p + damp_p > 0, x["g_p"][vp] / (cn_p + damp_p), 0.0) if self.correct else np.zeros((1, 3))
        ms = self.sparse_cams.size
        chunks = chunking.num_chunks(ptr.size, self.options.num_threads, parallel_from=chunking.MIN_PARALLEL_POINTS)
        Ssp, rsp, _, _, ok = schur_eliminate_ba(
            x["W"], V, x["r"], ptr, order, sp_["row_ptr"], sp_["col"], sp_["blk"], damp_v, sp_["f_scalar"], ms * self.D,
            sp_["flat_size"], chunks, self.max_track, np.arange(ptr.size - 1, dtype=np.int64), ge, self.correct,
        )
        if not ok:
            return None
        Ssp[sp_["diag_pos"]] += x["damp_c"].reshape(-1)[sp_["scalars"]]
        rhs[sp_["scalars"]] += rsp
        perm, indices, indptr = sp_["csc"]
        return sp.csc_matrix((Ssp[perm], indices, indptr), shape=(ms * self.D,) * 2)

    def _dense_matrices(self, S, batch: int = 0) -> dict[int, np.ndarray]:
        """The dense clusters of ``batches[batch]`` as [n_g, D P_g, D P_g] matrices per size class g
        (keyed by its index in ``groups``) with the lower triangle filled: column-major views of
        ``S``, the buffer holding that batch (the kernel writes the upper triangle row-major)."""
        D = self.D
        out = {}
        for g in self.batches[batch].groups:
            off, count, P, _, _ = self.groups[g]
            out[g] = S[off : off + count * (P * D) ** 2].reshape(count, P * D, P * D).transpose(0, 2, 1)
        return out

    def reduced_camera_system(self, lin, damping):
        """(S' as a full symmetric SciPy CSC matrix over all cameras, b'), or None if a block is not SPD.

        For inspection and tests; :meth:`solve` never forms it.
        """
        x = self._inputs(lin, damping)
        m, D = self.num_cameras, self.D
        rhs = np.zeros(m * D)
        rows, cols, vals = [], [], []
        for batch in range(len(self.batches)):
            S = self._assemble_batch(x, batch, rhs)
            if S is None:
                return None
            for g, blocks in self._dense_matrices(S, batch).items():
                _, count, _, scal, _ = self.groups[g]
                full = np.tril(blocks) + np.transpose(np.tril(blocks, -1), (0, 2, 1))
                keep = scal < m * D
                for j in range(count):
                    idx = scal[j][keep[j]]
                    sub = full[j][np.ix_(keep[j], keep[j])]
                    rows.append(np.repeat(idx, idx.size))
                    cols.append(np.tile(idx, idx.size))
                    vals.append(sub.ravel().astype(np.float64))
        if self._sparse is not None:
            A = self._sparse_system(x, rhs)
            if A is None:
                return None
            coo = A.tocoo()
            s = self._sparse["scalars"]
            rows.append(s[coo.row])
            cols.append(s[coo.col])
            vals.append(coo.data)
        rhs -= x["g_c"].reshape(-1)
        full = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m * D,) * 2)
        return full, rhs

    @property
    def vid(self) -> np.ndarray:
        """The virtual point of each observation [q] (made when asked: the kernels go by ``order``)."""
        vid = np.empty(self.cam.shape[0], dtype=np.int64)
        vid[self.order] = np.repeat(np.arange(self.num_virtual), np.diff(self.vptr))
        return vid

    def corrected_point_gradient(self, V, r, cn_v, damp_v):
        """Σ Vᵀr per virtual point after the steepest-descent correction, from the projection of the
        module docstring (the reference for the kernel's closed form)."""
        g_v = np.zeros((self.num_virtual, 3))
        np.add.at(g_v, self.vid, np.einsum("qre,qr->qe", V, r))
        h_v = cn_v + damp_v  # diag(H_λ) of the split problem
        g_sum = np.zeros((self.num_points, 3))
        h_sum = np.zeros((self.num_points, 3))
        np.add.at(g_sum, self.vpoint, g_v)
        np.add.at(h_sum, self.vpoint, h_v)
        return h_v * (g_sum[self.vpoint] / h_sum[self.vpoint])

    def camera_step(self, x, device: str | torch.device = "cpu") -> tuple[np.ndarray | None, str]:
        """The camera step Δc [m·D] of the cluster systems S'_i Δc_i = b_i from the inputs ``x``
        (plain arrays, as :meth:`_inputs` makes them), or ``(None, why)``. The distributed solver
        runs it on each shard of clusters."""
        X, why = self.cluster_solve_many(x, device)
        return (None, why) if X is None else (X[:, 0], "")

    def cluster_solve_many(self, x, device: str | torch.device = "cpu", extra: np.ndarray | None = None,
                           space=None) -> tuple[np.ndarray | None, str]:
        """[m·D, 1 + k]: the camera step (column 0) and S'⁻¹ applied to the k columns of ``extra``
        [m·D, k] by the same factorisations, or ``(None, why)``. The dense clusters go batch by
        batch (:class:`DenseBatch`). ``space`` (a :class:`~sbax.linear_solvers.cluster_coarse.
        TwoLevelSpace`), if given, gets each batch while its matrices are in the buffer: its exact
        blocks (``space.correct_batch(batch)``, compiled kernels, beside the split matrices) before
        the batch's factorisations, its coarse vectors (``space.add_batch(batch, X)``, torch) after,
        so that the compiled kernels and torch's threads take turns once per batch."""
        m, D = self.num_cameras, self.D
        g_c = x["g_c"].reshape(-1)
        width = 1 if extra is None else 1 + extra.shape[1]
        rhs_ext = np.zeros(m * D + 1)  # the last row: where padding rows gather from (zero)
        rhs = rhs_ext[:-1]
        extra_ext = None if extra is None else np.concatenate([extra, np.zeros((1, extra.shape[1]))])
        X_ext = np.zeros((m * D + 1, width))
        X = X_ext[:-1]
        for batch, bt in enumerate(self.batches):
            S = self._assemble_batch(x, batch, rhs)
            if S is None:
                return None, "a virtual point block is not positive definite"
            if space is not None:
                space.correct_batch(batch)  # the lower triangles the factorisations do not read
            rhs[bt.diag_scalar] -= g_c[bt.diag_scalar]
            S_groups = self._dense_matrices(S, batch)
            b_groups = []
            for g in bt.groups:
                scal = self.groups[g][3]
                b_groups.append(rhs_ext[scal][..., None] if extra_ext is None
                                else np.concatenate([rhs_ext[scal][..., None], extra_ext[scal]], axis=2))
            xs, ok = solve_cluster_systems(list(S_groups.values()), b_groups, dims=[self.groups[g][4] for g in bt.groups],
                                           device=device, batched=self.batched, refinement_steps=self.refinement_steps,
                                           fallback=lambda i, j, bt=bt: self.float64_cluster(x, bt.groups[i], j))
            if not ok:
                return None, "a cluster's reduced camera system is not positive definite"
            for g, xg in zip(bt.groups, xs):
                X_ext[self.groups[g][3]] = xg
            if space is not None:
                why = space.add_batch(batch, X)
                if why:
                    return None, why
        if self._sparse is not None:
            A = self._sparse_system(x, rhs)
            if A is None:
                return None, "a virtual point block is not positive definite"
            scalars = self._sparse["scalars"]
            rhs[scalars] -= g_c[scalars]
            b = rhs[scalars, None] if extra is None else np.concatenate([rhs[scalars, None], extra[scalars]], axis=1)
            try:
                xs = self._sparse_solve(A, b)
            except Exception as exc:  # CholmodNotPositiveDefiniteError, singular LU
                return None, f"factorisation failed: {exc}"
            X[scalars] = xs.reshape(-1, width)
        if not np.all(np.isfinite(X)):
            return None, "non-finite cluster step"
        return X, ""

    def solve(self, lin, damping, eta: float = 0.1):
        from sbax.kernels.cluster import physical_point_inverses
        from sbax.linear_solvers.cluster_coarse import SharedColumns, TwoLevelSpace, two_level_camera_step

        fail = lambda why: (None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1, why))  # noqa: E731
        x = self._inputs(lin, damping)
        two_level = self.uses_two_level
        shared, ds, Cpi = None, None, None
        if two_level or self.shared:
            Cpi, ok = physical_point_inverses(x["V"], self.phys_order, self.phys_ptr, x["damp_p"])
            if not ok:
                return fail("a point block C_p is not positive definite")
            shared = SharedColumns(self, lin, damping, Cpi) if self.shared else None
        # The split step is tried first where it is nearly as good as LM's on the full model (its bound below).
        try_split = two_level and shared is None and self.min_split_efficiency is not None
        # Otherwise the two-level step's coarse space is built batch by batch during the split solve,
        # from the same assembly of each batch's cluster matrices.
        space = TwoLevelSpace(self, x, self.coarse_vectors, self.free, Cpi, shared) if two_level and not try_split else None
        # The shared parameters' coupling to the cameras goes through the cluster systems too (S'⁻¹S_cs).
        X, why = self.cluster_solve_many(x, lin.cost.device if lin.cost.device.type == "cuda" else "cpu",
                                         None if shared is None else shared.S_cs,
                                         space=space)
        if X is None:
            return fail(why)
        dc, Y = X[:, 0], X[:, 1:]
        if try_split:
            taken = self._efficient_split_step(lin, damping, x, dc)
            if taken is not None:
                return taken
            dc, ds, why = two_level_camera_step(self, x, dc, self.coarse_vectors, self.free, Cpi=Cpi)
        elif space is not None:
            dc, ds, why = space.step()
        elif shared is not None:
            dc, ds, why = shared.galerkin_step(np.concatenate([dc[:, None], Y], axis=1))
        if dc is None:
            return fail(why)
        g_p = x["g_p"] if ds is None else x["g_p"] + shared.point_coupling(ds)
        step = self._full_step(lin, x, dc, g_p, ds, shared)
        if step is None:
            return fail("a point block C_p is not positive definite")
        # The two-level (or shared-group) step minimises the full model over its subspace: ρ is measured against that.
        split_step = not two_level and shared is None
        model = self.split_model_cost_change(x, dc) if self.model == StepModel.SPLIT and split_step else None
        return step, LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, f"{self.num_clusters} clusters", model_cost_change=model)

    def _full_step(self, lin, x, dc, g_p, ds=None, shared=None):
        """The step of every group from the camera step ``dc`` (and the shared groups' ``ds``): the
        points by Eq. 15; None if a point block C_p is not positive definite."""
        from sbax.kernels.cluster import point_back_substitute

        m, D = self.num_cameras, self.D
        dp = np.empty((self.num_points, 3))
        if not point_back_substitute(x["W"], x["V"], self.phys_order, self.phys_ptr, self.cam, x["damp_p"], g_p,
                                     dc.reshape(m, D), dp):
            return None
        dev, dtype = lin.cost.device, lin.cost.dtype
        step = self.layout.unflatten(torch.from_numpy(dc).to(dev, dtype))
        step[self.e_name] = torch.from_numpy(dp).to(dev, dtype)
        if shared is not None:
            step.update(shared.unflatten(ds, dev, dtype))
        for n, group in self.problem.parameter_groups.items():  # groups held constant (or not in the residuals)
            if n not in step:
                step[n] = torch.zeros_like(group.values, device=dev, dtype=dtype)
        return step

    def split_step_efficiency(self, lin, damping, x, dc, step) -> tuple[float, float]:
        """(η, the step's decrease of the undamped full model) for the split step ``step`` (camera
        part ``dc``, points by Eq. 15).

        η = m_λ(Δ) / m'_λ(Δ'), the decrease of LM's damped model at the step over the split model's
        at its own minimiser Δ'. The split problem is the full one with each point copied per cluster
        (the copies' gradients and damping summing to the point's), so the full model is the split
        one on the subspace where the copies agree, and min m' ≤ min m: where positive, η is a lower
        bound on the fraction of LM's model decrease (same λ) that the step achieves (≤ 0: the step
        raises LM's model)."""
        from sbax.kernels.cluster import split_model_terms

        m, D = self.num_cameras, self.D
        chunks = chunking.num_chunks(self.num_virtual, self.options.num_threads,
                                     parallel_from=chunking.MIN_PARALLEL_POINTS, per_thread=4)
        gdp, _ = split_model_terms(x["W"], x["V"], x["r"], self.order, self.vptr, self.vpoint, self.cam, x["damp_p"],
                                   x["cn_p"], x["g_p"], self.correct, dc.reshape(m, D), chunks)
        split_decrease = -0.5 * (float(x["g_c"].reshape(-1) @ dc) + gdp)
        Js = lin.j(step)
        flat = lambda t: t.reshape(-1)  # noqa: E731  # dot products: no residual-sized temporaries beside J Δ
        g_step = float(sum(torch.dot(flat(gl.residuals), flat(y)) for gl, y in zip(lin.groups, Js)))
        curvature = float(sum(torch.dot(flat(y), flat(y)) for y in Js))
        del Js
        damped = float(sum((damping[n] * step[n] ** 2).sum() for n in damping if n in step))
        undamped = -(g_step + 0.5 * curvature)
        return ((undamped - 0.5 * damped) / split_decrease if split_decrease > 0 else 0.0), undamped

    def _efficient_split_step(self, lin, damping, x, dc):
        """(step, summary) of the split step when its efficiency bound η ≥ ``min_split_efficiency``, else None."""
        step = self._full_step(lin, x, dc, x["g_p"])
        if step is None:
            return None
        eta, undamped = self.split_step_efficiency(lin, damping, x, dc, step)
        self.last_split_efficiency = eta
        if not eta >= self.min_split_efficiency:
            return None
        return step, LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, f"{self.num_clusters} clusters (split step, η = {eta:.3f})",
                                         model_cost_change=undamped)

    @property
    def uses_two_level(self) -> bool:
        """Whether the next solve takes the two-level step: asked for, several clusters (or shared
        parameters), all solved densely."""
        self._ensure_prepared()
        return (self.coarse_vectors is not None and (self.num_clusters > 1 or bool(self.shared)) and self._sparse is None
                and bool(self.groups))

    def split_model_cost_change(self, x, dc) -> float:
        """The decrease −(g'ᵀΔ' + ½ ‖J'Δ'‖²) of the split model (Eq. 7, undamped, as Ceres's model cost
        change) at its minimiser Δ' = (Δc, Δp'), which is ½ (−g'ᵀΔ' + Δ'ᵀ D'_λ Δ') since H'_λ Δ' = −g'."""
        from sbax.kernels.cluster import split_model_terms

        m, D = self.num_cameras, self.D
        chunks = chunking.num_chunks(self.num_virtual, self.options.num_threads,
                                     parallel_from=chunking.MIN_PARALLEL_POINTS, per_thread=4)
        gdp, ddp = split_model_terms(x["W"], x["V"], x["r"], self.order, self.vptr, self.vpoint, self.cam, x["damp_p"],
                                     x["cn_p"], x["g_p"], self.correct, dc.reshape(m, D), chunks)
        gdc = float(x["g_c"].reshape(-1) @ dc)
        ddc = float((x["damp_c"].reshape(-1) * dc * dc).sum())
        return 0.5 * (-(gdc + gdp) + ddc + ddp)

    def _sparse_solve(self, A, b):
        sp_ = self._sparse
        if HAVE_CHOLMOD:
            if sp_["factor"] is None:
                sp_["factor"] = _cholmod.analyze(A, mode="supernodal", ordering_method="amd")
            sp_["factor"].cholesky_inplace(A)
            return np.asarray(sp_["factor"](b)).reshape(-1)
        from scipy.sparse.linalg import splu

        return splu(A).solve(b)
