"""Numba kernels for STBA's cluster-diagonal reduced camera system (one camera argument, 3-d points).

Virtual point v (one physical point p's observations inside one camera cluster) has the
observations ``order[vptr[v]:vptr[v+1]]``, sorted by camera. With W_i [R, D] and V_i [R, 3]
the camera and point Jacobian blocks of observation i:

    C_v = Σ_i V_iᵀ V_i + diag(d_v),  E_i = W_iᵀ V_i,  F_i = E_i C_v⁻¹,
    S_c += Σ_i W_iᵀ W_i − Σ_{i, j ∈ v} F_i E_jᵀ,    b_c += Σ_i F_i g_v,

where c is the cluster of v. The damping d_v of a virtual point is its share of the physical
point's: d_v = d_p · diag(C_v⁰) / diag(C_p⁰) (λ times its own diag(J'ᵀJ'), STBA Eq. 7), and with
the steepest-descent correction (STBA Sec. 4.3, diag(H_λ) ≈ H_λ) its gradient is
g_v = (diag(C_v⁰) + d_v) · g_p / (diag(C_p⁰) + d_p); otherwise g_v = Σ_i V_iᵀ r_i.

Every cluster's S_c is a row-major [N, N] matrix (N = D · P, P its padded number of cameras)
in the flat array ``S``, at offset ``cam_base[k]`` for each of its cameras k, camera k being
block row ``cam_block[k]`` and ``cam_ld[k]`` = N the leading dimension. Only the upper block
triangle is written, the diagonal blocks in full: read column-major, that is the lower
triangle LAPACK's Cholesky reads, so the matrices go to it as views, without a copy. (Rows of
the upper triangle keep a virtual point's updates to the block row of its first camera
together: measured 15 % faster than writing the lower triangle.) A chunk
of virtual points covers whole clusters, so the chunks run in parallel without sharing any
memory they write; each first zeroes its own clusters' matrices (``S[zero_ptr[k]:zero_ptr[k+1]]``),
so the buffer can be reused from one iteration to the next.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sbax.kernels.jit import njit
from sbax.kernels.schur import _accumulate_point, _block_update, _eliminate_point, _point_factors, _spd_inverse


@nb.njit(inline="always")
def _damp_virtual_point(C, g, damp_p, cn_p, g_p, p, correct):
    """Virtual point v of physical point p: C_v += diag(d_v) with d_v = d_p · diag(C_v⁰) / diag(C_p⁰),
    and with the steepest-descent correction g_v = (diag(C_v⁰) + d_v) · g_p / (diag(C_p⁰) + d_p)."""
    for a in range(3):
        cn = C[a, a]
        d = damp_p[p, a] * cn / cn_p[p, a] if cn_p[p, a] > 0.0 else damp_p[p, a]
        if correct:
            h = cn_p[p, a] + damp_p[p, a]
            g[a] = (cn + d) * g_p[p, a] / h if h > 0.0 else 0.0
        C[a, a] = cn + d


@nb.njit(inline="always")
def _cluster_pair_updates(S, W, Et, Ft, order, s0, t, cam, cam_base, cam_block, cam_ld, add_wtw):
    """S_c −= F_i E_jᵀ for every pair of the (virtual) point's t observations, in its cluster's
    matrix (the upper block triangle, row-major; see the module docstring); the diagonal blocks
    also get W_iᵀW_i with ``add_wtw``."""
    D = W.shape[2]
    for k1 in range(t):
        i = order[s0 + k1]
        ci = cam[i]
        mat = cam_base[ci]
        N = cam_ld[ci]
        bi = cam_block[ci]
        f0v = Ft[k1, 0]
        f1v = Ft[k1, 1]
        f2v = Ft[k1, 2]
        # diagonal block: W_iᵀW_i − F_i E_iᵀ, in full
        _block_update(S, mat + bi * D * N + bi * D, N, f0v, f1v, f2v, Et[k1, 0], Et[k1, 1], Et[k1, 2], W, i, add_wtw)
        for k2 in range(k1 + 1, t):
            bj = cam_block[cam[order[s0 + k2]]]
            if bj > bi:
                # upper block (block row of camera i, block column of camera j) = −F_i E_jᵀ
                _block_update(S, mat + bi * D * N + bj * D, N, f0v, f1v, f2v, Et[k2, 0], Et[k2, 1], Et[k2, 2], W, i, False)
            else:
                # bj < bi (observations not sorted by camera) or a repeated observation (bj == bi):
                # the block (j, i) = −E_j F_iᵀ
                blk = mat + bj * D * N + bi * D
                for y in range(D):
                    for x in range(D):
                        val = Ft[k1, 0, x] * Et[k2, 0, y] + Ft[k1, 1, x] * Et[k2, 1, y] + Ft[k1, 2, x] * Et[k2, 2, y]
                        S[blk + y * N + x] -= val
                        if bj == bi:
                            S[blk + x * N + y] -= val


@njit(parallel=True, fastmath={"contract", "reassoc"})
def cluster_schur_eliminate(W, V, r, order, vptr, vpoint, cam, damp_p, cn_p, g_p, correct,
                            cam_base, cam_block, cam_ld, chunk_ptr, zero_ptr, max_track, S, rhs):
    """Accumulates the dense per-cluster S_c into ``S`` and E C⁻¹ g into ``rhs [m·D]`` (camera
    scalar order). Virtual points ``chunk_ptr[k]:chunk_ptr[k+1]`` form chunk k. Returns False if
    a virtual point block C_v is not positive definite.

    W [q, R, D], V [q, R, 3], r [q, R]; order [q], vptr [nv+1], vpoint [nv], cam [q];
    damp_p, cn_p, g_p [n, 3]: the physical points' damping, diag(Σ VᵀV) and gradient;
    """
    D = W.shape[2]
    num_chunks = chunk_ptr.shape[0] - 1
    ok_parts = np.ones(max(num_chunks, 1), dtype=np.bool_)
    for c in nb.prange(num_chunks):
        chunk = num_chunks - 1 - c  # the last first: the clusters come by size, and dynamically scheduled chunks end together
        v0 = chunk_ptr[chunk]
        v1 = chunk_ptr[chunk + 1]
        for z in range(zero_ptr[chunk], zero_ptr[chunk + 1]):
            S[z] = 0.0
        Et = np.empty((max_track, 3, D))
        Ft = np.empty((max_track, 3, D))
        C = np.empty((3, 3))
        L = np.empty((3, 3))
        Ci = np.empty((3, 3))
        g = np.empty(3)
        for v in range(v0, v1):
            s0 = vptr[v]
            t = vptr[v + 1] - s0
            p = vpoint[v]
            _accumulate_point(W, V, r, order, s0, t, Et, C, g)
            _damp_virtual_point(C, g, damp_p, cn_p, g_p, p, correct)
            if not _spd_inverse(C, L, Ci):
                ok_parts[chunk] = False
            _eliminate_point(Et, Ci, g, order, s0, t, cam, D, Ft, rhs)
            _cluster_pair_updates(S, W, Et, Ft, order, s0, t, cam, cam_base, cam_block, cam_ld, True)
    ok = True
    for chunk in range(num_chunks):
        ok = ok and ok_parts[chunk]
    return ok


@njit(parallel=True, fastmath={"contract", "reassoc"})
def point_back_substitute(W, V, order, ptr, cam, damp_p, g_p, dc, out):
    """STBA Eq. 15 (= Eq. 6): Δp = C_p⁻¹ (−g_p − Σ_i V_iᵀ W_i Δc_cam(i)) with the full, unsplit
    C_p = Σ_i V_iᵀ V_i + diag(d_p). Point p's observations are ``order[ptr[p]:ptr[p+1]]``.

    W [q, R, D], V [q, R, 3], cam [q], damp_p, g_p [n, 3], dc [m, D]; writes out [n, 3].
    Returns False if a C_p is not positive definite.
    """
    n = ptr.shape[0] - 1
    R = W.shape[1]
    D = W.shape[2]
    bad = np.zeros(n, dtype=np.bool_)
    for p in nb.prange(n):
        C = np.zeros((3, 3))
        L = np.empty((3, 3))
        Ci = np.empty((3, 3))
        z = np.zeros(3)
        for a in range(3):
            C[a, a] = damp_p[p, a]
        for k in range(ptr[p], ptr[p + 1]):
            i = order[k]
            c = cam[i]
            for rr in range(R):
                u = 0.0
                for col in range(D):
                    u += np.float64(W[i, rr, col]) * dc[c, col]
                for a in range(3):
                    va = np.float64(V[i, rr, a])  # widened: float32 storage multiplies in float64 (a no-op for float64)
                    z[a] += va * u
                    for b in range(3):
                        C[a, b] += va * np.float64(V[i, rr, b])
        if not _spd_inverse(C, L, Ci):
            bad[p] = True
        for a in range(3):
            acc = 0.0
            for b in range(3):
                acc -= Ci[a, b] * (g_p[p, b] + z[b])
            out[p, a] = acc
    return not bad.any()


@njit(parallel=True, fastmath={"contract", "reassoc"})
def split_model_terms(W, V, r, order, vptr, vpoint, cam, damp_p, cn_p, g_p, correct, dc, num_chunks):
    """The virtual points' part of the split model's decrease at the camera step ``dc [m, D]``.

    Per virtual point (numbered as for :func:`cluster_schur_eliminate`) the step of the split
    system is Δp'_v = C_v⁻¹ (−g_v − Σ_i V_iᵀ W_i Δc_cam(i)); returns (Σ_v g_vᵀ Δp'_v,
    Σ_v Δp'_vᵀ diag(d_v) Δp'_v), with g_v and d_v exactly as in the elimination.
    """
    nv = vptr.shape[0] - 1
    R = W.shape[1]
    D = W.shape[2]
    gdp = np.zeros(num_chunks)
    ddp = np.zeros(num_chunks)
    for chunk in nb.prange(num_chunks):
        C = np.empty((3, 3))
        L = np.empty((3, 3))
        Ci = np.empty((3, 3))
        g = np.empty(3)
        z = np.empty(3)
        d = np.empty(3)
        for v in range((nv * chunk) // num_chunks, (nv * (chunk + 1)) // num_chunks):
            p = vpoint[v]
            for a in range(3):
                g[a] = 0.0
                z[a] = 0.0
                for b in range(3):
                    C[a, b] = 0.0
            for k in range(vptr[v], vptr[v + 1]):
                i = order[k]
                c = cam[i]
                for rr in range(R):
                    u = 0.0
                    for col in range(D):
                        u += W[i, rr, col] * dc[c, col]
                    for a in range(3):
                        va = V[i, rr, a]
                        z[a] += va * u
                        g[a] += va * r[i, rr]
                        for b in range(3):
                            C[a, b] += va * V[i, rr, b]
            for a in range(3):
                cn = C[a, a]
                d[a] = damp_p[p, a] * cn / cn_p[p, a] if cn_p[p, a] > 0.0 else damp_p[p, a]
                if correct:
                    h = cn_p[p, a] + damp_p[p, a]
                    g[a] = (cn + d[a]) * g_p[p, a] / h if h > 0.0 else 0.0
                C[a, a] = cn + d[a]
            if not _spd_inverse(C, L, Ci):
                continue
            for a in range(3):
                dpa = 0.0
                for b in range(3):
                    dpa -= Ci[a, b] * (g[b] + z[b])
                gdp[chunk] += g[a] * dpa
                ddp[chunk] += d[a] * dpa * dpa
    return gdp.sum(), ddp.sum()



# ------------------------------------------------------------------------------------------------
# The two-level step (sbax.linear_solvers.cluster_coarse): the exact reduced camera system's
# cluster blocks, and its coupling between clusters projected on a few vectors per cluster.


@njit(parallel=True, fastmath={"contract", "reassoc"})
def physical_point_inverses(V, order, ptr, damp_p):
    """C_p⁻¹ [n, 3, 3] of the full, unsplit point blocks C_p = Σ_i V_iᵀ V_i + diag(d_p), point p's
    observations being ``order[ptr[p]:ptr[p+1]]``, and False if a C_p is not positive definite."""
    n = ptr.shape[0] - 1
    R = V.shape[1]
    out = np.zeros((n, 3, 3))
    bad = np.zeros(n, dtype=np.bool_)
    for p in nb.prange(n):
        C = np.zeros((3, 3))
        L = np.empty((3, 3))
        Ci = np.empty((3, 3))
        for a in range(3):
            C[a, a] = damp_p[p, a]
        for k in range(ptr[p], ptr[p + 1]):
            i = order[k]
            for rr in range(R):
                for a in range(3):
                    va = np.float64(V[i, rr, a])  # widened, as in point_back_substitute
                    for b in range(3):
                        C[a, b] += va * np.float64(V[i, rr, b])
        if not _spd_inverse(C, L, Ci):
            bad[p] = True
        for a in range(3):
            for b in range(3):
                out[p, a, b] = Ci[a, b]
    return out, not bad.any()


@nb.njit(inline="always")
def _exact_pair_updates(S, diag, Et, Ft, order, s0, t, cam, cam_base, cam_block, cam_ld):
    """S_kk −= F_i E_jᵀ for every pair of the (virtual) point's t observations, where S_kk is kept
    beside its cluster's S'_k: the off-diagonal blocks in the lower block triangle of the same
    row-major matrix (which S'_k leaves free, see the module docstring), block (j, i) for
    i < j, and the diagonal blocks in ``diag [m, D, D]``."""
    D = Et.shape[2]
    for k1 in range(t):
        ci = cam[order[s0 + k1]]
        mat = cam_base[ci]
        N = cam_ld[ci]
        bi = cam_block[ci]
        for k2 in range(k1, t):
            bj = cam_block[cam[order[s0 + k2]]]
            if bj == bi:  # the diagonal block (k1 = k2; k1 ≠ k2 is a repeated observation: both halves)
                for x in range(D):
                    for y in range(D):
                        val = Ft[k1, 0, x] * Et[k2, 0, y] + Ft[k1, 1, x] * Et[k2, 1, y] + Ft[k1, 2, x] * Et[k2, 2, y]
                        diag[ci, x, y] -= val
                        if k2 != k1:
                            diag[ci, y, x] -= val
            elif bj > bi:  # block (j, i) = −E_j F_iᵀ, row-major below the diagonal
                blk = mat + bj * D * N + bi * D
                for x in range(D):
                    for y in range(D):
                        S[blk + y * N + x] -= Ft[k1, 0, x] * Et[k2, 0, y] + Ft[k1, 1, x] * Et[k2, 1, y] + Ft[k1, 2, x] * Et[k2, 2, y]
            else:  # observations not sorted by camera: block (i, j) = −F_i E_jᵀ
                blk = mat + bi * D * N + bj * D
                for x in range(D):
                    for y in range(D):
                        S[blk + x * N + y] -= Ft[k1, 0, x] * Et[k2, 0, y] + Ft[k1, 1, x] * Et[k2, 1, y] + Ft[k1, 2, x] * Et[k2, 2, y]


@njit(parallel=True)
def mirror_cluster_blocks(S, mat_off, sizes, ld, D, diag, cams):
    """Starts S_kk at S'_k for every dense cluster k (``mat_off[k]``, ``sizes[k]`` cameras, leading
    dimension ``ld[k]``; its cameras ``cams[c0[k]:…]`` in local order, flattened): the upper block
    triangle copied, transposed, into the lower one, the diagonal blocks into ``diag [m, D, D]``."""
    K = mat_off.shape[0]
    c0 = np.zeros(K + 1, dtype=np.int64)
    for k in range(K):
        c0[k + 1] = c0[k] + sizes[k]
    for k in nb.prange(K):
        base = mat_off[k]
        N = ld[k]
        for bi in range(sizes[k]):
            cam = cams[c0[k] + bi]
            for x in range(D):
                for y in range(D):
                    diag[cam, x, y] = S[base + (bi * D + x) * N + bi * D + y]
            for bj in range(bi + 1, sizes[k]):
                for x in range(D):
                    for y in range(D):
                        S[base + (bj * D + y) * N + bi * D + x] = S[base + (bi * D + x) * N + bj * D + y]


@njit(parallel=True, fastmath={"contract", "reassoc"})
def cluster_exact_correction(W, V, r, order, vptr, vpoint, cam, vsplit, damp_p, cn_p, g_p, correct, Cpi, cam_base, cam_block,
                             cam_ld, chunk_ptr, max_track, S, diag, rhs):
    """Turns copies of the split cluster matrices (:func:`mirror_cluster_blocks`: in the lower block
    triangle of ``S``, the diagonal blocks in ``diag``; as :func:`cluster_schur_eliminate` left them,
    same chunks, damping included) into the diagonal cluster blocks
    S_kk = B_k − Σ_p E_pk C_p⁻¹ E_pkᵀ of the exact reduced camera system, and adds to ``rhs`` the
    exact Σ_i E_i C_p⁻¹ g_p over all observations (``Cpi [n, 3, 3]``: the physical points' damped
    C_p⁻¹).

    A virtual point that is its physical point's only copy has C_v = C_p and g_v = g_p, so its
    term is already exact; only the split ones (``vsplit [nv]``) add E_v (C_v⁻¹ − C_p⁻¹) E_vᵀ,
    with C_v and g_v formed as in :func:`cluster_schur_eliminate` (``damp_p``, ``cn_p``,
    ``correct``). Measured on a 2000-camera sequential scene at Γ = 100: a third of the time of
    a full second pass over every pair of observations."""
    D = W.shape[2]
    num_chunks = chunk_ptr.shape[0] - 1
    for c in nb.prange(num_chunks):
        chunk = num_chunks - 1 - c  # the last first, as in cluster_schur_eliminate
        Et = np.empty((max_track, 3, D))
        Ft = np.empty((max_track, 3, D))
        C = np.empty((3, 3))
        L = np.empty((3, 3))
        Cvi = np.empty((3, 3))
        Ci = np.empty((3, 3))
        g = np.empty(3)
        gp = np.empty(3)
        for v in range(chunk_ptr[chunk], chunk_ptr[chunk + 1]):
            s0 = vptr[v]
            t = vptr[v + 1] - s0
            p = vpoint[v]
            _accumulate_point(W, V, r, order, s0, t, Et, C, g)
            for a in range(3):
                gp[a] = g_p[p, a]
                for b in range(3):
                    Ci[a, b] = Cpi[p, a, b]
            if not vsplit[v]:
                _eliminate_point(Et, Ci, gp, order, s0, t, cam, D, Ft, rhs)  # the rhs term only
                continue
            _damp_virtual_point(C, g, damp_p, cn_p, g_p, p, correct)
            _spd_inverse(C, L, Cvi)  # positive definite: the split pass factored the same matrix
            _eliminate_point(Et, Ci, gp, order, s0, t, cam, D, Ft, rhs)
            for a in range(3):
                for b in range(3):
                    Ci[a, b] -= Cvi[a, b]  # C_p⁻¹ − C_v⁻¹: the block update subtracts E (C_p⁻¹ − C_v⁻¹) Eᵀ
            _point_factors(Et, Ci, t, Ft)
            _exact_pair_updates(S, diag, Et, Ft, order, s0, t, cam, cam_base, cam_block, cam_ld)


@njit(parallel=True, fastmath={"contract", "reassoc"})
def coarse_cross_terms(W, V, order, vptr, vpoint, cam, vcluster, Ucam, col_off, Cpi, pv_ptr, pv_idx, num_chunks, num_parts, G):
    """Adds the coupling between clusters of the exact reduced camera system, projected on the
    coarse vectors, to ``G [nU, nU]``: G_kl −= Σ_p Y_pkᵀ C_p⁻¹ Y_pl for k ≠ l, where
    Y_pk = Σ_{i ∈ p, cam(i) ∈ k} V_iᵀ W_i U_k[cam(i)] [3, nc] is virtual point (p, k)'s image of
    cluster k's vectors. ``Ucam [m, D, nc]`` holds each camera's rows of its cluster's vectors,
    cluster k's columns being ``col_off[k]:col_off[k]+nc``; the virtual points of the split physical
    point j are ``pv_idx[pv_ptr[j]:pv_ptr[j+1]]`` (numbered as ``vptr``, of clusters ``vcluster``
    and physical points ``vpoint``).

    Each of the ``num_chunks`` chunks sums into a [nU, nU] matrix of its own, ``num_parts`` chunks
    at a time (one per thread: that many matrices exist at once), added up in chunk order, so the
    sum does not depend on ``num_parts``."""
    R = W.shape[1]
    D = W.shape[2]
    nc = Ucam.shape[2]
    nU = G.shape[0]
    ns = pv_ptr.shape[0] - 1
    P = max(1, min(num_parts, num_chunks))
    parts = np.empty((P, nU, nU))
    out = np.zeros((nU, nU))
    for first in range(0, num_chunks, P):
        count = min(P, num_chunks - first)
        for part in nb.prange(count):
            chunk = first + part
            Gc = parts[part]
            Gc[:] = 0.0
            tmax = 1
            for j in range((ns * chunk) // num_chunks, (ns * (chunk + 1)) // num_chunks):
                tmax = max(tmax, pv_ptr[j + 1] - pv_ptr[j])
            Y = np.zeros((tmax, 3, nc))
            CY = np.zeros((3, nc))
            for j in range((ns * chunk) // num_chunks, (ns * (chunk + 1)) // num_chunks):
                a0 = pv_ptr[j]
                t = pv_ptr[j + 1] - a0
                for a in range(t):
                    v = pv_idx[a0 + a]
                    for b in range(3):
                        for c in range(nc):
                            Y[a, b, c] = 0.0
                    for k in range(vptr[v], vptr[v + 1]):
                        i = order[k]
                        ci = cam[i]
                        for rr in range(R):
                            for c in range(nc):
                                u = 0.0
                                for d in range(D):
                                    u += W[i, rr, d] * Ucam[ci, d, c]
                                for b in range(3):
                                    Y[a, b, c] += V[i, rr, b] * u
                p_phys = vpoint[pv_idx[a0]]
                for a in range(t):
                    ka = vcluster[pv_idx[a0 + a]]
                    for b in range(3):
                        for c in range(nc):
                            CY[b, c] = Cpi[p_phys, b, 0] * Y[a, 0, c] + Cpi[p_phys, b, 1] * Y[a, 1, c] + Cpi[p_phys, b, 2] * Y[a, 2, c]
                    for a2 in range(t):
                        kb = vcluster[pv_idx[a0 + a2]]
                        if a2 == a or kb == ka:
                            continue
                        for c2 in range(nc):
                            row = Gc[col_off[kb] + c2, col_off[ka] : col_off[ka] + nc]
                            y0 = Y[a2, 0, c2]
                            y1 = Y[a2, 1, c2]
                            y2 = Y[a2, 2, c2]
                            for c in range(nc):
                                row[c] -= y0 * CY[0, c] + y1 * CY[1, c] + y2 * CY[2, c]
        for part in range(count):
            out += parts[part]
    G += out
