"""Numba kernels for the Schur complement of bundle adjustment (points eliminated).

For point p with observations i ∈ O_p, W_i [R, D] the Jacobian of residual i with respect
to its camera-side blocks (concatenated over arguments) and V_i [R, e] with respect to the
point:

    C_p = Σ_i V_iᵀ V_i + diag(d_p),     E_i = W_iᵀ V_i,     F_i = E_i C_p⁻¹
    S  += Σ_i W_iᵀ W_i − Σ_{i, j ∈ O_p} F_i E_jᵀ,     b += Σ_i F_i (V_iᵀ r_i summed over O_p)

S is stored as upper-triangular blocks in one flat array; ``pair_slot[k, a, b]`` gives the
offset of the block that pair k's argument combination (a, b) adds to (−1: skip, covered by
its transpose). Points are split into ``num_chunks`` ranges, each accumulating into its own
copy of S, so that threads never write the same memory; the copies are summed at the end.

The Jacobian blocks W and V may be float32 (mixed-precision storage, ``EvaluatorOptions.jacobian_dtype``):
every read of them is widened to float64 (``np.float64(W[...])``, exact, a no-op for float64
blocks) before it multiplies, and every accumulator and output here is float64. A kernel given
float32 blocks therefore returns, bit for bit, what it returns given those blocks widened.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sbax.kernels.jit import njit


@njit(parallel=True)
def schur_eliminate(
    W, V, r, ptr, order, pair_ptr, pair_slot, blk, arg_off, arg_dim, damp_e,
    f_scalar, num_f_scalars, flat_size, num_chunks, max_track, point_order,
):
    """Returns (S_flat [flat_size], rhs_f [num_f_scalars], Cinv [n, e, e], g_e [n, e], ok).

    W [q, R, D], V [q, R, e], r [q, R]; ptr [n+1] and order [q]: observations of point p are
    order[ptr[p]:ptr[p+1]]; pair_ptr [n+1]: pairs of point p are pair_ptr[p]:pair_ptr[p+1],
    enumerated (i, j) with i <= j in that order; blk [q, A] camera-side block ids; arg_off,
    arg_dim [A]: column range of argument a in W (a block id comparison decides
    transposition); f_scalar [q, A]:
    scalar offset of each block; damp_e [n, e]; point_order [n]: the order points are visited in
    (points that share cameras close together keep the blocks of S they update in cache).
    """
    n = ptr.shape[0] - 1
    e = V.shape[2]
    D = W.shape[2]
    R = W.shape[1]
    A = arg_off.shape[0]
    S_parts = np.zeros((num_chunks, flat_size))
    rhs_parts = np.zeros((num_chunks, num_f_scalars))
    Cinv_all = np.zeros((n, e, e))
    ge_all = np.zeros((n, e))
    ok_parts = np.ones(num_chunks, dtype=np.bool_)
    for chunk in nb.prange(num_chunks):
        p0 = (n * chunk) // num_chunks
        p1 = (n * (chunk + 1)) // num_chunks
        S = S_parts[chunk]
        rhs = rhs_parts[chunk]
        E = np.empty((max_track, D, e))
        F = np.empty((max_track, D, e))
        X = np.empty((D, D))
        C = np.empty((e, e))
        L = np.empty((e, e))
        Ci = np.empty((e, e))
        ge = np.empty(e)
        for pp in range(p0, p1):
            p = point_order[pp]
            s0 = ptr[p]
            t = ptr[p + 1] - s0
            for a in range(e):
                ge[a] = 0.0
                for b in range(e):
                    C[a, b] = 0.0
                C[a, a] = damp_e[p, a]
            for k in range(t):
                i = order[s0 + k]
                for a in range(e):
                    acc = 0.0
                    for rr in range(R):
                        acc += np.float64(V[i, rr, a]) * r[i, rr]
                    ge[a] += acc
                    for b in range(e):
                        acc = 0.0
                        for rr in range(R):
                            acc += np.float64(V[i, rr, a]) * np.float64(V[i, rr, b])
                        C[a, b] += acc
                for c in range(D):
                    for b in range(e):
                        acc = 0.0
                        for rr in range(R):
                            acc += np.float64(W[i, rr, c]) * np.float64(V[i, rr, b])
                        E[k, c, b] = acc
            # C^-1 by Cholesky (C is SPD when the point is constrained or damped).
            if not _spd_inverse(C, L, Ci):
                ok_parts[chunk] = False
            for a in range(e):
                ge_all[p, a] = ge[a]
                for b in range(e):
                    Cinv_all[p, a, b] = Ci[a, b]
            for k in range(t):
                for c in range(D):
                    for b in range(e):
                        acc = 0.0
                        for a in range(e):
                            acc += E[k, c, a] * Ci[a, b]
                        F[k, c, b] = acc
                i = order[s0 + k]
                # rhs += F_i ge, scattered to the blocks of residual i
                for aa in range(A):
                    base = f_scalar[i, aa]
                    for c in range(arg_dim[aa]):
                        acc = 0.0
                        for b in range(e):
                            acc += F[k, arg_off[aa] + c, b] * ge[b]
                        rhs[base + c] += acc
            # pairs (k1 <= k2)
            pk = pair_ptr[p]
            for k1 in range(t):
                i = order[s0 + k1]
                for k2 in range(k1, t):
                    j = order[s0 + k2]
                    for aa in range(A):
                        for bb in range(A):
                            slot = pair_slot[pk, aa, bb]
                            if slot < 0:
                                continue
                            row = blk[i, aa]
                            col = blk[j, bb]
                            da = arg_dim[aa]
                            db = arg_dim[bb]
                            oa = arg_off[aa]
                            ob = arg_off[bb]
                            # X = (W_i^T W_j if i == j) - F_i E_j^T, [da, db]
                            for x in range(da):
                                for y in range(db):
                                    acc = 0.0
                                    for b in range(e):
                                        acc -= F[k1, oa + x, b] * E[k2, ob + y, b]
                                    X[x, y] = acc
                            if k1 == k2:
                                for rr in range(R):
                                    for x in range(da):
                                        wx = np.float64(W[i, rr, oa + x])
                                        for y in range(db):
                                            X[x, y] += wx * np.float64(W[j, rr, ob + y])
                            if row < col:
                                for x in range(da):
                                    for y in range(db):
                                        S[slot + x * db + y] += X[x, y]
                            elif row > col:
                                for x in range(da):
                                    for y in range(db):
                                        S[slot + y * da + x] += X[x, y]
                            elif k1 == k2:
                                for x in range(da):
                                    for y in range(db):
                                        S[slot + x * db + y] += X[x, y]
                            else:
                                for x in range(da):
                                    for y in range(db):
                                        S[slot + x * db + y] += X[x, y] + X[y, x]
                    pk += 1
    S_total = np.zeros(flat_size)
    rhs_total = np.zeros(num_f_scalars)
    ok = True
    for chunk in range(num_chunks):
        S_total += S_parts[chunk]
        rhs_total += rhs_parts[chunk]
        ok = ok and ok_parts[chunk]
    return S_total, rhs_total, Cinv_all, ge_all, ok


@nb.njit(inline="always")
def _block_slot(row_ptr, col_idx, row, col):
    """Index of block (row, col) in a block-CSR structure with sorted columns (binary search)."""
    lo = row_ptr[row]
    hi = row_ptr[row + 1]
    while lo < hi:
        mid = (lo + hi) >> 1
        if col_idx[mid] < col:
            lo = mid + 1
        else:
            hi = mid
    return lo


@nb.njit(inline="always")
def _spd_inverse(C, L, out):
    """out = C⁻¹ through the Cholesky factor L (scratch); False (out = 0) if C is not SPD."""
    e = C.shape[0]
    for a in range(e):
        for b in range(e):
            L[a, b] = 0.0
            out[a, b] = 0.0
    for j in range(e):
        s = C[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, e):
            s2 = C[i, j]
            for k in range(j):
                s2 -= L[i, k] * L[j, k]
            L[i, j] = s2 / L[j, j]
    # out = L^-T L^-1: solve column by column.
    for col in range(e):
        for i in range(e):
            s = 1.0 if i == col else 0.0
            for k in range(i):
                s -= L[i, k] * out[k, col]
            out[i, col] = s / L[i, i]
        for i in range(e - 1, -1, -1):
            s = out[i, col]
            for k in range(i + 1, e):
                s -= L[k, i] * out[k, col]
            out[i, col] = s / L[i, i]
    return True


@nb.njit(inline="always")
def _accumulate_point(W, V, r, order, s0, t, Et, C, g):
    """One (virtual) point's observations ``order[s0:s0+t]``: C = Σ V_iᵀV_i [3, 3] (no damping),
    g = Σ V_iᵀr_i [3] and Et[k] = (W_kᵀV_k)ᵀ [3, D] per observation k."""
    R = W.shape[1]
    D = W.shape[2]
    c00 = 0.0
    c01 = 0.0
    c02 = 0.0
    c11 = 0.0
    c12 = 0.0
    c22 = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for k in range(t):
        i = order[s0 + k]
        for rr in range(R):
            v0 = np.float64(V[i, rr, 0])
            v1 = np.float64(V[i, rr, 1])
            v2 = np.float64(V[i, rr, 2])
            rv = r[i, rr]
            g0 += v0 * rv
            g1 += v1 * rv
            g2 += v2 * rv
            c00 += v0 * v0
            c01 += v0 * v1
            c02 += v0 * v2
            c11 += v1 * v1
            c12 += v1 * v2
            c22 += v2 * v2
        for b in range(3):
            for c in range(D):
                Et[k, b, c] = 0.0
        for rr in range(R):
            for b in range(3):
                vb = np.float64(V[i, rr, b])
                for c in range(D):
                    Et[k, b, c] += np.float64(W[i, rr, c]) * vb
    C[0, 0] = c00
    C[0, 1] = c01
    C[0, 2] = c02
    C[1, 0] = c01
    C[1, 1] = c11
    C[1, 2] = c12
    C[2, 0] = c02
    C[2, 1] = c12
    C[2, 2] = c22
    g[0] = g0
    g[1] = g1
    g[2] = g2


@nb.njit(inline="always")
def _point_factors(Et, Ci, t, Ft):
    """Ft[k] = (E_k Ci)ᵀ [3, D] for a point's t observations."""
    D = Et.shape[2]
    for k in range(t):
        for c in range(D):
            e0 = Et[k, 0, c]
            e1 = Et[k, 1, c]
            e2 = Et[k, 2, c]
            Ft[k, 0, c] = e0 * Ci[0, 0] + e1 * Ci[1, 0] + e2 * Ci[2, 0]
            Ft[k, 1, c] = e0 * Ci[0, 1] + e1 * Ci[1, 1] + e2 * Ci[2, 1]
            Ft[k, 2, c] = e0 * Ci[0, 2] + e1 * Ci[1, 2] + e2 * Ci[2, 2]


@nb.njit(inline="always")
def _eliminate_point(Et, Ci, g, order, s0, t, rhs_base, rhs_stride, Ft, rhs):
    """Ft[k] = (E_k C⁻¹)ᵀ [3, D] per observation and rhs[rhs_base[i]·rhs_stride + c] += (E_i C⁻¹ g)_c."""
    D = Et.shape[2]
    _point_factors(Et, Ci, t, Ft)
    w0 = Ci[0, 0] * g[0] + Ci[0, 1] * g[1] + Ci[0, 2] * g[2]
    w1 = Ci[1, 0] * g[0] + Ci[1, 1] * g[1] + Ci[1, 2] * g[2]
    w2 = Ci[2, 0] * g[0] + Ci[2, 1] * g[1] + Ci[2, 2] * g[2]
    for k in range(t):
        base = rhs_base[order[s0 + k]] * rhs_stride
        for c in range(D):
            rhs[base + c] += Et[k, 0, c] * w0 + Et[k, 1, c] * w1 + Et[k, 2, c] * w2


@nb.njit(inline="always")
def _block_update(S, blk, ld, f0v, f1v, f2v, e0v, e1v, e2v, W, i, add_wtw):
    """S[blk + x·ld + y] −= Σ_b f_b[x] e_b[y] (F Eᵀ, F and E given by their three columns): one
    D × D block of a matrix with leading dimension ``ld``. With ``add_wtw`` (a camera's diagonal
    block) it also adds (W_iᵀW_i)[x, y], each row read and written once."""
    R = W.shape[1]
    D = e0v.shape[0]
    for x in range(D):
        f0 = f0v[x]
        f1 = f1v[x]
        f2 = f2v[x]
        row = S[blk + x * ld : blk + x * ld + D]
        for y in range(D):
            row[y] -= f0 * e0v[y] + f1 * e1v[y] + f2 * e2v[y]
        if add_wtw:
            for rr in range(R):
                wr = W[i, rr]
                wx = np.float64(wr[x])
                for y in range(D):
                    row[y] += wx * np.float64(wr[y])

@njit(parallel=True, fastmath={"contract", "reassoc"})
def schur_eliminate_ba(W, V, r, ptr, order, row_ptr, col_idx, blk, damp_e, f_scalar, num_f_scalars, flat_size,
                       num_chunks, max_track, point_order, ge_in, use_ge_in, scalar_csr=False, point_held=None):
    """The same as :func:`schur_eliminate` for one camera-side argument and 3-d points.

    S is stored as the upper block triangle in block-CSR order (``row_ptr``, sorted ``col_idx``);
    each pair's block is found by binary search in its row. Block k of block-row b is at offset
    k·D², row-major (leading dimension D); with ``scalar_csr`` the same values are laid out as
    the scalar CSR of those blocks instead: scalar row b·D + y holds the y-th rows of block-row
    b's blocks one after the other, so block k starts at row_ptr[b]·D² + (k − row_ptr[b])·D with
    leading dimension (row_ptr[b+1] − row_ptr[b])·D. Read as CSC, that array is a matrix whose
    lower triangle is S's (the upper halves of the diagonal blocks come along), which is what a
    Cholesky that reads one triangle takes as is: no gather, no second copy.
    Observations of each point must be ordered by camera (``order``), so that for k1 < k2
    block (cam_i, cam_j) is in the upper triangle and rows are written contiguously.
    With ``use_ge_in`` the point gradients ``ge_in [n, 3]`` replace Σ Vᵀr in the right-hand side
    (STBA's corrected gradient).
    ``point_held`` (bool [n], optional): points held constant (their blocks V are zero, as the
    evaluator zeroes a constant entry's column), whose observations pair only with themselves: the
    products with their other observations are zero, so they are skipped and S need not hold the
    camera pairs only such a point links (a ddlm block's separator points).
    """
    n = ptr.shape[0] - 1
    D = W.shape[2]
    S_out = np.zeros(flat_size)  # chunk 0's and the sum; the other chunks' copies are freed on return
    S_rest = np.zeros((max(num_chunks - 1, 0), flat_size))
    rhs_parts = np.zeros((num_chunks, num_f_scalars))
    Cinv_all = np.zeros((n, 3, 3))
    ge_all = np.zeros((n, 3))
    ok_parts = np.ones(num_chunks, dtype=np.bool_)
    for chunk in nb.prange(num_chunks):
        p0 = (n * chunk) // num_chunks
        p1 = (n * (chunk + 1)) // num_chunks
        S = S_out if chunk == 0 else S_rest[chunk - 1]
        rhs = rhs_parts[chunk]
        Et = np.empty((max_track, 3, D))  # E_i transposed: [b, c]
        Ft = np.empty((max_track, 3, D))  # F_i transposed
        C = np.empty((3, 3))
        L = np.empty((3, 3))
        Ci = np.empty((3, 3))
        g = np.empty(3)
        rhs_base = f_scalar[:, 0]
        for pp in range(p0, p1):
            p = point_order[pp]
            s0 = ptr[p]
            t = ptr[p + 1] - s0
            _accumulate_point(W, V, r, order, s0, t, Et, C, g)
            for a in range(3):
                C[a, a] += damp_e[p, a]
            if not _spd_inverse(C, L, Ci):
                ok_parts[chunk] = False
            for a in range(3):
                for b in range(3):
                    Cinv_all[p, a, b] = Ci[a, b]
            if use_ge_in:
                for a in range(3):
                    g[a] = ge_in[p, a]
            for a in range(3):
                ge_all[p, a] = g[a]
            _eliminate_point(Et, Ci, g, order, s0, t, rhs_base, 1, Ft, rhs)
            held = False
            if point_held is not None:
                held = point_held[p]
            for k1 in range(t):
                i = order[s0 + k1]
                f0v = Ft[k1, 0]
                f1v = Ft[k1, 1]
                f2v = Ft[k1, 2]
                for k2 in range(k1, k1 + 1 if held else t):
                    j = order[s0 + k2]
                    row = blk[i, 0]
                    col = blk[j, 0]
                    b = min(row, col)
                    k = _block_slot(row_ptr, col_idx, b, max(row, col))
                    if scalar_csr:
                        slot = row_ptr[b] * D * D + (k - row_ptr[b]) * D
                        ld = (row_ptr[b + 1] - row_ptr[b]) * D
                    else:
                        slot = k * D * D
                        ld = D
                    if k1 == k2:
                        _block_update(S, slot, ld, f0v, f1v, f2v, Et[k2, 0], Et[k2, 1], Et[k2, 2], W, i, True)
                    elif row < col:
                        _block_update(S, slot, ld, f0v, f1v, f2v, Et[k2, 0], Et[k2, 1], Et[k2, 2], W, i, False)
                    else:
                        # row > col (observations not ordered by camera) or a duplicate observation (row == col)
                        for x in range(D):
                            f0 = Ft[k1, 0, x]
                            f1 = Ft[k1, 1, x]
                            f2 = Ft[k1, 2, x]
                            for y in range(D):
                                v = f0 * Et[k2, 0, y] + f1 * Et[k2, 1, y] + f2 * Et[k2, 2, y]
                                if row > col:
                                    S[slot + y * ld + x] -= v
                                else:
                                    S[slot + x * ld + y] -= v
                                    S[slot + y * ld + x] -= v
    ok = True
    for chunk in range(num_chunks):
        ok = ok and ok_parts[chunk]
    for chunk in range(1, num_chunks):
        S_out += S_rest[chunk - 1]
        rhs_parts[0] += rhs_parts[chunk]
    return S_out, rhs_parts[0], Cinv_all, ge_all, ok


@nb.njit(inline="always")
def _chunk_range(n, chunk, num_chunks):
    """Chunk ``chunk``'s share [p0, p1) of n items split into ``num_chunks`` near-equal ranges."""
    return (n * chunk) // num_chunks, (n * (chunk + 1)) // num_chunks


@nb.njit(inline="always")
def _summed(parts):
    """parts[0] += every other chunk's copy; returns parts[0]."""
    out = parts[0]
    for chunk in range(1, parts.shape[0]):
        out += parts[chunk]
    return out


@njit(parallel=True, fastmath={"contract", "reassoc"})
def implicit_schur_apply(W, V, Cinv, ptr, order, cam, damp_f, x, num_chunks, max_track):
    """y = (B + diag(damp_f)) x − E C⁻¹ Eᵀ x through the Jacobian blocks, for one camera-side
    argument and 3-d points (the iterative Schur product, Agarwal et al. 2010).

    W [q, R, D], V [q, R, 3], Cinv [n, 3, 3]; observations of point p are order[ptr[p]:ptr[p+1]];
    cam [q] camera block of each observation; damp_f, x [m, D]. Each chunk of points accumulates
    into its own copy of y.
    """
    n = ptr.shape[0] - 1
    m, D = x.shape
    R = W.shape[1]
    parts = np.zeros((num_chunks, m, D))
    for chunk in nb.prange(num_chunks):
        p0, p1 = _chunk_range(n, chunk, num_chunks)
        y = parts[chunk]
        u = np.empty((max_track, R))
        for p in range(p0, p1):
            s0 = ptr[p]
            t = ptr[p + 1] - s0
            z0 = 0.0
            z1 = 0.0
            z2 = 0.0
            for k in range(t):
                i = order[s0 + k]
                c = cam[i]
                for rr in range(R):
                    acc = 0.0
                    for col in range(D):
                        acc += np.float64(W[i, rr, col]) * x[c, col]
                    u[k, rr] = acc
                    z0 += np.float64(V[i, rr, 0]) * acc
                    z1 += np.float64(V[i, rr, 1]) * acc
                    z2 += np.float64(V[i, rr, 2]) * acc
            v0 = Cinv[p, 0, 0] * z0 + Cinv[p, 0, 1] * z1 + Cinv[p, 0, 2] * z2
            v1 = Cinv[p, 1, 0] * z0 + Cinv[p, 1, 1] * z1 + Cinv[p, 1, 2] * z2
            v2 = Cinv[p, 2, 0] * z0 + Cinv[p, 2, 1] * z1 + Cinv[p, 2, 2] * z2
            for k in range(t):
                i = order[s0 + k]
                c = cam[i]
                for rr in range(R):
                    w = u[k, rr] - (np.float64(V[i, rr, 0]) * v0 + np.float64(V[i, rr, 1]) * v1
                                    + np.float64(V[i, rr, 2]) * v2)
                    for col in range(D):
                        y[c, col] += np.float64(W[i, rr, col]) * w
    out = _summed(parts)
    for c in range(m):
        for col in range(D):
            out[c, col] += damp_f[c, col] * x[c, col]
    return out


@njit(parallel=True, fastmath={"contract", "reassoc"})
def camera_diagonal_blocks(W, V, Cinv, cam, pt, num_cameras, with_schur, num_chunks):
    """Diagonal camera blocks of B = Σ W_iᵀW_i, and with ``with_schur`` of S = B − Σ_i E_i C_p⁻¹ E_iᵀ
    (E_i = W_iᵀ V_i; the Schur-Jacobi preconditioner), for one camera-side argument and 3-d points.

    W [q, R, D], V [q, R, 3], Cinv [n, 3, 3], cam, pt [q]. Returns [num_cameras, D, D].
    """
    q = W.shape[0]
    R = W.shape[1]
    D = W.shape[2]
    parts = np.zeros((num_chunks, num_cameras, D, D))
    for chunk in nb.prange(num_chunks):
        a0 = (q * chunk) // num_chunks
        a1 = (q * (chunk + 1)) // num_chunks
        out = parts[chunk]
        E = np.empty((D, 3))
        F = np.empty((D, 3))
        for i in range(a0, a1):
            c = cam[i]
            blk = out[c]
            for rr in range(R):
                wi = W[i, rr]
                for x in range(D):
                    wx = np.float64(wi[x])
                    row = blk[x]
                    for y in range(D):
                        row[y] += wx * np.float64(wi[y])
            if with_schur:
                p = pt[i]
                for x in range(D):
                    for b in range(3):
                        acc = 0.0
                        for rr in range(R):
                            acc += np.float64(W[i, rr, x]) * np.float64(V[i, rr, b])
                        E[x, b] = acc
                for x in range(D):
                    for b in range(3):
                        F[x, b] = E[x, 0] * Cinv[p, 0, b] + E[x, 1] * Cinv[p, 1, b] + E[x, 2] * Cinv[p, 2, b]
                for x in range(D):
                    row = blk[x]
                    f0 = F[x, 0]
                    f1 = F[x, 1]
                    f2 = F[x, 2]
                    for y in range(D):
                        row[y] -= f0 * E[y, 0] + f1 * E[y, 1] + f2 * E[y, 2]
    total = parts[0]
    for chunk in range(1, num_chunks):
        total += parts[chunk]
    return total


@njit(parallel=True, fastmath={"contract", "reassoc"})
def implicit_schur_rhs(W, V, Cinv, ptr, order, cam, g_f, g_e, num_chunks):
    """−g_f + E C⁻¹ g_e, the iterative Schur system's right-hand side, for one camera-side argument
    and 3-d points: for each point u = C_p⁻¹ g_e[p], and each of its observations i adds
    W_iᵀ (V_i u) to camera cam[i]. Each chunk of points accumulates into its own copy; no [q, ·]
    array is made."""
    n = ptr.shape[0] - 1
    m, D = g_f.shape
    R = W.shape[1]
    parts = np.zeros((num_chunks, m, D))
    for chunk in nb.prange(num_chunks):
        p0, p1 = _chunk_range(n, chunk, num_chunks)
        y = parts[chunk]
        for p in range(p0, p1):
            u0 = Cinv[p, 0, 0] * g_e[p, 0] + Cinv[p, 0, 1] * g_e[p, 1] + Cinv[p, 0, 2] * g_e[p, 2]
            u1 = Cinv[p, 1, 0] * g_e[p, 0] + Cinv[p, 1, 1] * g_e[p, 1] + Cinv[p, 1, 2] * g_e[p, 2]
            u2 = Cinv[p, 2, 0] * g_e[p, 0] + Cinv[p, 2, 1] * g_e[p, 1] + Cinv[p, 2, 2] * g_e[p, 2]
            for k in range(ptr[p], ptr[p + 1]):
                i = order[k]
                c = cam[i]
                for rr in range(R):
                    w = np.float64(V[i, rr, 0]) * u0 + np.float64(V[i, rr, 1]) * u1 + np.float64(V[i, rr, 2]) * u2
                    for col in range(D):
                        y[c, col] += np.float64(W[i, rr, col]) * w
    out = _summed(parts)
    for c in range(m):
        for col in range(D):
            out[c, col] -= g_f[c, col]
    return out

