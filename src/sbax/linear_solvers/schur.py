"""Sparse Schur: eliminate the points, factor the reduced camera system with CHOLMOD.

With the camera-side unknowns f and the eliminated unknowns e (points), the damped normal
equations are [[B, E], [Eᵀ, C]] [Δf; Δe] = −[g_f; g_e] with block-diagonal C. Then
S Δf = −g_f + E C⁻¹ g_e with S = B − E C⁻¹ Eᵀ (the reduced camera system, Lourakis &
Argyros's SBA; Agarwal et al., "Bundle Adjustment in the Large", 2010), and
Δe = C⁻¹ (−g_e − Eᵀ Δf).

The block structure of S depends only on which cameras share points, so it is analysed
once (:class:`SchurStructure`): the pairs of observations of each point, the block of S
each pair adds to, and the permutation from the block storage to CHOLMOD's compressed
columns. Each iteration then runs one compiled elimination kernel
(:mod:`sbax.kernels.schur`), one numeric CHOLMOD factorisation (supernodal, with the
symbolic analysis — AMD or METIS ordering — done once), and a vectorised
back-substitution. Without scikit-sparse the solve falls back to SciPy's sparse LU, with a
logged warning and ``used = "scipy"`` in the summary.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import scipy.sparse as sp
import torch

from sbax.chunking import MIN_PARALLEL_POINTS, num_chunks
from sbax.evaluator import j_rows, jt_rows_into
from sbax.linear_solvers.base import (
    LinearSolver,
    LinearSolverOptions,
    LinearSolverSummary,
    LinearSolverTermination,
    OrderingType,
    TangentLayout,
)

log = logging.getLogger(__name__)

try:
    from sksparse import cholmod as _cholmod

    HAVE_CHOLMOD = True
except ImportError:  # pragma: no cover - depends on the machine
    _cholmod = None
    HAVE_CHOLMOD = False


@functools.lru_cache(maxsize=1)
def _warn_no_cholmod() -> None:
    """Once a process: the fallback, and how to get CHOLMOD."""
    log.warning("scikit-sparse (CHOLMOD) is not installed: sparse solves fall back to SciPy's sparse LU (slower); "
                "install it with: apt-get install libsuitesparse-dev && pip install 'sbax[cholmod]'")


def sparse_library_used(options) -> str:
    """The sparse library a solver with ``options`` uses: "cholmod" where asked for and installed,
    else "scipy" (with the one warning where CHOLMOD was asked for)."""
    if options.sparse_library == "cholmod" and not HAVE_CHOLMOD:
        _warn_no_cholmod()
    return "cholmod" if (HAVE_CHOLMOD and options.sparse_library == "cholmod") else "scipy"


def observation_pairs(e_idx: np.ndarray, num_points: int, secondary: np.ndarray | None = None):
    """All pairs (i, j) of observations of the same point, i before j or i = j, vectorised.

    Returns ``order`` (observations sorted by point), ``ptr [n+1]`` (point p's observations are
    ``order[ptr[p]:ptr[p+1]]``, ordered by ``secondary`` within a point when given), ``pair_ptr [n+1]``
    and the pairs' observation ids ``obs_i``, ``obs_j`` (point p's pairs are
    ``pair_ptr[p]:pair_ptr[p+1]``, row-major upper triangle).
    """
    if secondary is None:
        order = np.argsort(e_idx, kind="stable").astype(np.int64)
    else:
        order = np.lexsort((secondary, e_idx)).astype(np.int64)
    counts = np.bincount(e_idx, minlength=num_points).astype(np.int64)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pair_counts = counts * (counts + 1) // 2
    pair_ptr = np.concatenate([[0], np.cumsum(pair_counts)]).astype(np.int64)
    P = int(pair_ptr[-1])
    point_of_pair = np.repeat(np.arange(num_points), pair_counts)
    t = counts[point_of_pair]
    local = np.arange(P) - pair_ptr[point_of_pair]
    # Row k1 of the upper triangle (with diagonal) of a t x t matrix starts at k1 (2t - k1 + 1) / 2.
    k1 = np.floor(((2 * t + 1) - np.sqrt((2.0 * t + 1) ** 2 - 8.0 * local)) / 2).astype(np.int64)
    start = k1 * (2 * t - k1 + 1) // 2
    k1 = np.where(start > local, k1 - 1, k1)
    nxt = (k1 + 1) * (2 * t - k1) // 2
    k1 = np.where(local >= nxt, k1 + 1, k1)
    start = k1 * (2 * t - k1 + 1) // 2
    k2 = local - start + k1
    base = ptr[point_of_pair]
    return order, ptr, pair_ptr, order[base + k1], order[base + k2]


def _coo_gather(lo, hi, flat_off, block_dim, block_scalar, nf):
    """CSC structure of the symmetric S and, per entry, its position in the flat block storage
    (any block sizes)."""
    rows, cols, src = [], [], []
    for dl in np.unique(block_dim[lo]):
        for dh in np.unique(block_dim[hi]):
            sel = np.nonzero((block_dim[lo] == dl) & (block_dim[hi] == dh))[0]
            if sel.size == 0:
                continue
            x = np.repeat(np.arange(dl), dh)
            y = np.tile(np.arange(dh), dl)
            r_ = block_scalar[lo[sel]][:, None] + x[None, :]
            c_ = block_scalar[hi[sel]][:, None] + y[None, :]
            s_ = flat_off[sel][:, None] + (x * dh + y)[None, :]
            rows.append(r_.ravel())
            cols.append(c_.ravel())
            src.append(s_.ravel())
            off_diag = lo[sel] != hi[sel]
            if off_diag.any():
                rows.append(c_[off_diag].ravel())
                cols.append(r_[off_diag].ravel())
                src.append(s_[off_diag].ravel())
    rows, cols, src = np.concatenate(rows), np.concatenate(cols), np.concatenate(src)
    order = np.lexsort((rows, cols))
    indptr = np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=nf))]).astype(np.int32)
    return src[order], rows[order].astype(np.int32), indptr


def symmetric_block_csc(row_ptr, col, d, num_blocks):
    """CSC structure of the full symmetric matrix whose upper block triangle (uniform d x d blocks,
    diagonal blocks included) is stored in block-CSR order, built directly with NumPy.

    Returns (perm, indices, indptr): CSC entry t holds flat value perm[t] of the block storage
    (block k at offset k·d², row-major); lower blocks read their upper twin transposed.
    """
    nbu = col.shape[0]
    rows_u = np.repeat(np.arange(num_blocks, dtype=np.int64), np.diff(row_ptr))
    cols_u = col.astype(np.int64)
    strict = rows_u != cols_u
    R = np.concatenate([rows_u, cols_u[strict]])
    C = np.concatenate([cols_u, rows_u[strict]])
    K = np.concatenate([np.arange(nbu, dtype=np.int64), np.nonzero(strict)[0]])
    T = np.concatenate([np.zeros(nbu, dtype=bool), np.ones(int(strict.sum()), dtype=bool)])
    order = np.lexsort((R, C))
    R, C, K, T = R[order], C[order], K[order], T[order]
    ncol = np.bincount(C, minlength=num_blocks).astype(np.int64)
    cstart = np.concatenate([[0], np.cumsum(ncol)])[:-1]
    rank = np.arange(R.shape[0], dtype=np.int64) - cstart[C]
    y = np.arange(d, dtype=np.int64)[None, :, None]
    x = np.arange(d, dtype=np.int64)[None, None, :]
    pos = (cstart[C] * d * d)[:, None, None] + y * (ncol[C] * d)[:, None, None] + (rank * d)[:, None, None] + x
    within = np.where(T[:, None, None], y * d + x, x * d + y)
    src = (K * d * d)[:, None, None] + within
    total = R.shape[0] * d * d
    perm = np.empty(total, dtype=np.int64)
    indices = np.empty(total, dtype=np.int32)
    perm[pos.ravel()] = src.ravel()
    indices[pos.ravel()] = np.broadcast_to(R[:, None, None] * d + x, pos.shape).ravel()
    col_starts = (cstart * d * d)[:, None] + y[0, :, 0][None, :] * (ncol * d)[:, None]
    indptr = np.concatenate([col_starts.ravel(), [total]]).astype(np.int32)
    return perm, indices, indptr


def upper_scalar_csr(row_ptr, col, d, num_blocks, compiled: bool | None = None):
    """Structure of the scalar-CSR layout that ``schur_eliminate_ba(..., scalar_csr=True)`` writes:
    uniform d × d blocks of the upper block triangle (diagonal blocks whole) in block-CSR order
    (``row_ptr``, sorted ``col``). Returns (indptr, indices, diag_pos): the scalar row pointers
    and column indices of that layout, and each scalar diagonal entry's position in it.

    Read as CSC (:func:`lower_triangle_matrix`), column j of the array lists the rows of S's
    column j from the diagonal block down, so its lower triangle is S's: a factorisation that
    reads the lower triangle (CHOLMOD) takes it with no gather and no second copy."""
    row_ptr = np.asarray(row_ptr, dtype=np.int64)
    nb = np.diff(row_ptr)  # blocks per block-row
    y = np.arange(d, dtype=np.int64)
    starts = (row_ptr[:-1] * d * d)[:, None] + y[None, :] * (nb * d)[:, None]  # [num_blocks, d]
    total = int(row_ptr[-1]) * d * d
    index_type = np.int32 if total < np.iinfo(np.int32).max else np.int64
    indptr = np.concatenate([starts.ravel(), [total]]).astype(index_type)
    # Entry (block k, y, x) holds column col[k]·d + x; a row repeats its blocks' columns for each y.
    indices = np.empty(total, dtype=np.int32 if num_blocks * d < np.iinfo(np.int32).max else np.int64)
    if compiled is None:
        from sbax.kernels import HAVE_NUMBA

        compiled = HAVE_NUMBA
    if compiled:  # one pass that writes them in order (sbax.kernels.structure), the same array
        from sbax.kernels.structure import upper_scalar_csr_indices

        upper_scalar_csr_indices(row_ptr, np.ascontiguousarray(col, dtype=np.int64), d, indices)
    else:
        block_cols = (np.asarray(col, dtype=np.int64)[:, None] * d + y[None, :])  # [blocks, d]: the x run of block k
        rows_of = np.repeat(np.arange(num_blocks, dtype=np.int64), nb)
        for yy in range(d):  # d passes over the blocks, each a vectorised scatter
            in_row = np.arange(col.size, dtype=np.int64) - row_ptr[rows_of]  # each block's place in its row
            pos = starts[rows_of, yy][:, None] + in_row[:, None] * d + y[None, :]
            indices[pos.ravel()] = block_cols.ravel()
    if num_blocks and not np.array_equal(np.asarray(col)[row_ptr[:-1]], np.arange(num_blocks)):
        raise ValueError("upper_scalar_csr: every block-row must start with its diagonal block")
    diag_pos = starts.ravel() + np.tile(y, num_blocks)  # the diagonal block is its row's first
    return indptr, indices, diag_pos


def lower_triangle_matrix(values, indptr, indices, n) -> sp.csc_matrix:
    """The scalar-CSR array of :func:`upper_scalar_csr` as an n × n CSC matrix whose lower
    triangle is S (no copy of ``values``)."""
    A = sp.csc_matrix((values, indices, indptr), shape=(n, n), copy=False)
    A.has_sorted_indices = True
    return A


#: The natural order is kept where the envelope of S's lower block triangle (each block column from its
#: diagonal block to its last non-zero block) is within this factor of S's own blocks: a factorisation in
#: the natural order fills only inside the envelope, so no ordering could save more than that fraction
#: of the factor, and none is looked for. A sequential scene's cameras, in their order, are such a band
#: (sequential-3000: envelope 1.05× S's entries; CHOLMOD's analysis 400 -> 168 ms and its factorisation
#: 670 -> 330 ms with the same fill, in larger supernodes; a ddlm block of it 1.00×, 44 -> 30 ms); a
#: community scene's are not, and keep CHOLMOD's own choice.
BANDED_ENVELOPE = 1.1


def banded(row_ptr, col) -> bool:
    """Is the upper block triangle in block-CSR (``row_ptr``, sorted ``col``: row i's blocks from its
    diagonal on) a band whose envelope is within :data:`BANDED_ENVELOPE` of its blocks? (Row i of the
    upper triangle is block column i of the lower one; its envelope runs from i to its last block.)"""
    row_ptr = np.asarray(row_ptr)
    n = row_ptr.shape[0] - 1
    if n <= 0 or not len(col):
        return False
    filled = row_ptr[1:] > row_ptr[:-1]
    last = np.asarray(col)[row_ptr[1:][filled] - 1]
    envelope = int((last - np.flatnonzero(filled) + 1).sum())
    return envelope <= BANDED_ENVELOPE * len(col)


def _compact_structure(e_idx, cam, num_points: int, num_cams: int, held, compiled: bool | None = None):
    """``(order, ptr, block_row_ptr, block_col)`` of the compact path: the observations by point
    (then camera, then their own order), each point's run in that order, and the block-CSR rows of
    S's upper block triangle (the diagonal, and the cameras j > i that share with camera i a point not
    ``held`` constant), sorted. By the kernels of :mod:`sbax.kernels.structure` where numba is there
    (``compiled`` None), else, and with ``compiled=False``, by NumPy's lexsort and SciPy's M Mᵀ:
    the reference the tests hold the kernels to."""
    from sbax.kernels import HAVE_NUMBA

    e_idx = np.ascontiguousarray(e_idx, dtype=np.int64)
    cam = np.ascontiguousarray(cam, dtype=np.int64)
    if compiled is None:
        compiled = HAVE_NUMBA
    if compiled:
        from sbax.kernels.structure import camera_pair_rows, point_major_order

        order, ptr, by_cam, cam_ptr = point_major_order(e_idx, cam, num_points, num_cams)
        mask = held if held is not None else np.zeros(num_points, dtype=bool)
        row_ptr, col = camera_pair_rows(order, ptr, by_cam, cam_ptr, cam, e_idx, mask, num_cams)
        return order, ptr, row_ptr, col
    order = np.lexsort((cam, e_idx)).astype(np.int64)
    counts = np.bincount(e_idx, minlength=num_points).astype(np.int64)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    pc, pt = cam, e_idx
    if held is not None:
        paired = ~held[e_idx]
        pc, pt = pc[paired], pt[paired]
    M = sp.csr_matrix((np.ones(pt.shape[0]), (pc, pt)), shape=(num_cams, num_points))
    G = sp.triu(M @ M.T + sp.identity(num_cams, format="csr"), format="csr")
    G.sort_indices()
    return order, ptr, G.indptr.astype(np.int64), G.indices.astype(np.int64)


class SchurStructure:
    """The symbolic part of the Schur complement of one problem (built once).

    With ``scalar_csr`` (the CHOLMOD path) S is kept in the layout of :func:`upper_scalar_csr`
    where the problem allows it (one camera-side argument, 3-d points) and :meth:`matrix` is a
    view of the kernel's output; otherwise :meth:`matrix` gathers the full symmetric matrix."""

    def __init__(self, problem, scalar_csr: bool = False):
        e_name = problem.eliminate
        if e_name is None:
            raise ValueError("Schur solvers need an eliminated parameter group (Problem.set_eliminated_group)")
        touching = [rg for rg in problem.residual_groups if e_name in rg.arguments]
        if len(touching) != 1 or len(problem.residual_groups) != 1:
            raise ValueError(
                "the Schur solvers support one residual group that uses the eliminated group "
                f"{e_name!r}; this problem has {len(problem.residual_groups)} residual "
                "groups. Use --linear-solver cg or dense"
            )
        rg = touching[0]
        if rg.arguments.count(e_name) != 1:
            raise ValueError(f"residual group {rg.name!r} uses {e_name!r} more than once")
        self.e_name = e_name
        self.residual_group = rg
        self.e_pos = rg.arguments.index(e_name)
        self.f_pos = [k for k, a in enumerate(rg.arguments) if a != e_name]
        self.f_args = [rg.arguments[k] for k in self.f_pos]
        groups = problem.parameter_groups
        self.f_names = [n for n in groups if n != e_name]
        self.layout = TangentLayout(problem, self.f_names)
        self.e_dim = groups[e_name].block_size
        self.num_points = groups[e_name].num_blocks
        block_offset, off = {}, 0
        for n in self.f_names:
            block_offset[n] = off
            off += groups[n].num_blocks
        self.num_f_blocks = off
        block_dim = np.concatenate([np.full(groups[n].num_blocks, groups[n].block_size)
                                    for n in self.f_names]).astype(np.int64)
        block_scalar = np.concatenate([[0], np.cumsum(block_dim)])[:-1]
        self.block_dim, self.block_scalar = block_dim, block_scalar

        idx = [rg.indices[k].cpu().numpy() for k in range(len(rg.arguments))]
        e_idx = idx[self.e_pos]
        q = e_idx.shape[0]
        A = len(self.f_pos)
        self.arg_dim = np.array([groups[a].block_size for a in self.f_args], dtype=np.int64)
        self.arg_off = np.concatenate([[0], np.cumsum(self.arg_dim)])[:-1].astype(np.int64)
        self.blk = np.stack([block_offset[a] + idx[k] for a, k in zip(self.f_args, self.f_pos)], 1).astype(np.int64)
        self.f_scalar = block_scalar[self.blk]

        NB = self.num_f_blocks
        diag_keys = np.arange(NB, dtype=np.int64) * (NB + 1)
        # The compact path (one camera-side argument, 3-d points): the kernel finds each pair's block
        # by a binary search in the block-CSR rows of S, so no per-pair table is stored.
        self.compact = A == 1 and self.e_dim == 3
        # Points held constant as a whole (a ddlm block's separator points): on the compact path their
        # observations pair only with themselves (their products with the others are zero), so S has no
        # block for a camera pair that only such points link (sequential-3000, 16 blocks: 10 % of a
        # block's pairs skipped, its step 4.5 % faster, S as before; Ladybug-49: a sparser S).
        self.point_held = None
        mask = groups[e_name].constant_mask
        if self.compact and mask is not None:
            held = mask.all(1).cpu().numpy()
            self.point_held = held if held.any() else None
        if self.compact:
            self.order, self.ptr, self.block_row_ptr, self.block_col = _compact_structure(
                e_idx, self.blk[:, 0], self.num_points, NB, self.point_held)
            counts = np.diff(self.ptr)
            self.pair_ptr = self.pair_slot = None
            rows_of = np.repeat(np.arange(NB, dtype=np.int64), np.diff(self.block_row_ptr))
            uniq = rows_of * NB + self.block_col
            pairs = counts * (counts + 1) // 2
            P = int(pairs.sum() if self.point_held is None else np.where(self.point_held, counts, pairs).sum())
        else:
            self.order, self.ptr, self.pair_ptr, obs_i, obs_j = observation_pairs(e_idx, self.num_points,
                                                                                  self.blk[:, 0] if A else None)
            counts = np.diff(self.ptr)
            P = int(self.pair_ptr[-1])
            same = obs_i == obs_j
            keys = np.empty((P, A, A), dtype=np.int64)
            valid = np.ones((P, A, A), dtype=bool)
            for a in range(A):
                for b in range(A):
                    row = self.blk[obs_i, a]
                    col = self.blk[obs_j, b]
                    valid[:, a, b] = ~(same & (row > col))
                    keys[:, a, b] = np.minimum(row, col) * NB + np.maximum(row, col)
            del obs_i, obs_j, same
            all_keys = np.concatenate([keys[valid], diag_keys])
            uniq, inverse = np.unique(all_keys, return_inverse=True)
        self.max_track = int(counts.max()) if q else 1
        # Visit points in the order of their first camera block: consecutive points then update
        # nearby blocks of S, which stay in cache (S is far larger than the cache on big problems).
        first = np.full(self.num_points, np.iinfo(np.int64).max, dtype=np.int64)
        if q and A:
            np.minimum.at(first, e_idx, self.blk[:, 0])
        self.point_order = np.argsort(first, kind="stable").astype(np.int64)
        lo, hi = uniq // NB, uniq % NB
        sizes = block_dim[lo] * block_dim[hi]
        flat_off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self.flat_size = int(flat_off[-1])
        if not self.compact:
            slots = np.full((P, A, A), -1, dtype=np.int64)
            slots[valid] = flat_off[:-1][inverse[: int(valid.sum())]]
            self.pair_slot = slots
        self.num_pairs = P
        self.num_blocks_s = int(uniq.shape[0])

        nf = int(block_scalar[-1] + block_dim[-1]) if NB else 0
        self.num_f_scalars = nf
        self.scalar_csr = bool(scalar_csr and self.compact and NB)
        if self.scalar_csr:  # the kernel writes S as the scalar CSR of its upper block triangle
            d = int(block_dim[0])
            self.csr_indptr, self.csr_indices, self.diag_pos = upper_scalar_csr(self.block_row_ptr, self.block_col,
                                                                                d, NB)
            # In the CSC view a diagonal block's lower half reads the kernel's upper half (element (y, x)
            # lands at (x, y)); the kernel computes the two halves separately, so they differ in their
            # last bits. Swapping the strict halves after the elimination hands CHOLMOD the same
            # values as the full symmetric gather did: the same factorisation bit for bit.
            yy, xx = np.triu_indices(d, 1)
            start = (self.block_row_ptr[:-1] * d * d)[:, None]
            ld = (np.diff(self.block_row_ptr) * d)[:, None]
            self.diag_upper = (start + yy[None, :] * ld + xx[None, :]).ravel()
            self.diag_lower = (start + xx[None, :] * ld + yy[None, :]).ravel()
            return
        # Scalar CSC of the full symmetric S, as a gather from the flat block storage.
        if self.compact and NB:
            self.csc_perm, self.csc_indices, self.csc_indptr = symmetric_block_csc(
                self.block_row_ptr, self.block_col, int(block_dim[0]), NB)
        else:
            self.csc_perm, self.csc_indices, self.csc_indptr = _coo_gather(lo, hi, flat_off, block_dim,
                                                                           block_scalar, nf)
        # Flat positions of the scalar diagonal, in the layout's scalar order.
        diag_slot = flat_off[:-1][np.searchsorted(uniq, diag_keys)]
        within = np.concatenate([np.arange(d) * (d + 1) for d in block_dim]) if NB else np.zeros(0, np.int64)
        self.diag_pos = np.repeat(diag_slot, block_dim) + within

    def matrix(self, flat: np.ndarray) -> sp.csc_matrix:
        """S from the kernel's output: with ``scalar_csr`` a CSC view whose lower triangle is S (what
        CHOLMOD reads), else the full symmetric matrix (a gather)."""
        if self.scalar_csr:
            return lower_triangle_matrix(flat, self.csr_indptr, self.csr_indices, self.num_f_scalars)
        return sp.csc_matrix((flat[self.csc_perm], self.csc_indices, self.csc_indptr), shape=(self.num_f_scalars,) * 2)


_KERNEL_BLOCK_DTYPES = (torch.float32, torch.float64)


def float64_host(t: torch.Tensor) -> np.ndarray:
    """A tensor as a contiguous float64 CPU array (a copy only where it is not one already)."""
    return t.detach().to("cpu", torch.float64).contiguous().numpy()


def jacobian_host(J: torch.Tensor) -> np.ndarray:
    """Stored Jacobian blocks as the compiled kernels read them: a contiguous CPU array in their own
    dtype where that is float64 or float32 (float32 storage, ``--jacobian-dtype float32``: the kernels
    widen every entry they read and compute in float64, the same numbers as from a float64 copy of
    the rounded blocks, without that copy), else a float64 copy."""
    return J.detach().to("cpu").contiguous().numpy() if J.dtype in _KERNEL_BLOCK_DTYPES else float64_host(J)


def eliminate(structure: SchurStructure, lin, damping, num_threads: int = 2):
    """Runs the elimination kernel. Returns (S_flat, rhs, Cinv [n, e, e], g_e [n, e], ok) in NumPy."""
    from sbax.kernels.schur import schur_eliminate, schur_eliminate_ba

    gl = lin.groups[0]
    # CHOLMOD runs on the CPU in float64: tensors on another device or in float32 are copied. The
    # Jacobian blocks go to the kernel as stored (float64 or float32: it widens every entry it reads).
    host = float64_host
    W = jacobian_host(gl.jacobians[structure.f_pos[0]] if len(structure.f_pos) == 1
                      else torch.cat([gl.jacobians[k] for k in structure.f_pos], -1))
    V = jacobian_host(gl.jacobians[structure.e_pos])
    r = host(gl.residuals)
    damp_e = host(damping[structure.e_name])
    chunks = num_chunks(structure.num_points, num_threads, parallel_from=MIN_PARALLEL_POINTS)
    if structure.compact:
        S, rhs, Cinv, ge, ok = schur_eliminate_ba(
            W, V, r, structure.ptr, structure.order, structure.block_row_ptr, structure.block_col, structure.blk,
            damp_e, structure.f_scalar, structure.num_f_scalars, structure.flat_size, chunks, structure.max_track,
            structure.point_order, np.zeros((1, 3)), False, structure.scalar_csr, structure.point_held,
        )
    else:
        S, rhs, Cinv, ge, ok = schur_eliminate(
            W, V, r, structure.ptr, structure.order, structure.pair_ptr, structure.pair_slot, structure.blk,
            structure.arg_off, structure.arg_dim, damp_e, structure.f_scalar, structure.num_f_scalars,
            structure.flat_size, chunks, structure.max_track, structure.point_order,
        )
    if structure.scalar_csr:
        S[structure.diag_upper], S[structure.diag_lower] = S[structure.diag_lower], S[structure.diag_upper]
    S[structure.diag_pos] += host(structure.layout.flatten(damping))
    rhs -= host(structure.layout.flatten(lin.gradient))
    return S, rhs, Cinv, ge, ok


def back_substitute(structure: SchurStructure, lin, df: dict[str, torch.Tensor], Cinv: torch.Tensor, g_e: torch.Tensor):
    """Δe = C⁻¹ (−g_e − Eᵀ Δf), vectorised."""
    gl = lin.groups[0]
    rg = structure.residual_group
    y = torch.zeros_like(gl.residuals)  # the blocks may be stored narrower: j_rows and jt_rows_into widen them
    for k in structure.f_pos:
        y += j_rows(gl.jacobians[k], df[rg.arguments[k]], rg.indices[k])
    z = torch.zeros_like(g_e)
    jt_rows_into(z, rg.indices[structure.e_pos], gl.jacobians[structure.e_pos], y, num_threads=lin.num_threads)
    return torch.einsum("nab,nb->na", Cinv, -g_e - z)


class SparseSchurSolver(LinearSolver):
    """Exact Schur complement + sparse Cholesky (CHOLMOD supernodal)."""

    def __init__(self, problem, options: LinearSolverOptions | None = None):
        self.options = options or LinearSolverOptions()
        self.factor = None
        self.used = sparse_library_used(self.options)
        # CHOLMOD reads the lower triangle: it gets the kernel's output as is (no gathered copy)
        self.structure = SchurStructure(problem, scalar_csr=self.used == "cholmod")

    #: The ordering CHOLMOD's analysis was given (set with the first factorisation)
    ordering_used: str | None = None

    def _factorize(self, A: sp.csc_matrix):
        if self.used == "cholmod":
            if self.factor is None:
                st = self.structure
                ordering = OrderingType(self.options.ordering).value
                if ordering == OrderingType.DEFAULT and st.compact and banded(st.block_row_ptr, st.block_col):
                    ordering = OrderingType.NATURAL.value
                self.ordering_used = ordering
                self.factor = _cholmod.analyze(A, mode="supernodal", ordering_method=ordering)
            self.factor.cholesky_inplace(A)
            return self.factor
        from scipy.sparse.linalg import splu

        return splu(A.tocsc())

    def solve(self, lin, damping, eta: float = 0.1):
        st = self.structure
        dev = lin.cost.device
        S, rhs, Cinv, ge, ok = eliminate(st, lin, damping, self.options.num_threads)
        if not ok:
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1,
                                             "a point block C_p is not positive definite")
        A = st.matrix(S)
        try:
            factor = self._factorize(A)
            x = factor(rhs) if self.used == "cholmod" else factor.solve(rhs)
        except Exception as exc:  # CholmodNotPositiveDefiniteError, singular LU
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1, f"factorisation failed: {exc}")
        x = np.asarray(x).reshape(-1)
        if not np.all(np.isfinite(x)):
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1,
                                             "factorisation produced non-finite values")
        dtype = lin.cost.dtype
        df = st.layout.unflatten(torch.from_numpy(x).to(dev, dtype))
        de = back_substitute(st, lin, df, torch.from_numpy(Cinv).to(dev, dtype), torch.from_numpy(ge).to(dev, dtype))
        step = dict(df)
        step[st.e_name] = de
        return step, LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, f"sparse Schur ({self.used})")
