"""Numba kernels for the Jacobian products of :class:`sbax.evaluator.Linearization` (CPU).

One argument of one residual group at a time: J [q, R, D] (residual i's block for the
parameter block ``idx[i]``). The torch code in the evaluator (``index_add_`` of ``einsum``
products) is the reference and the CUDA path; these are the same sums without the
[q, D] temporaries, in parallel over chunks of residuals. A scatter-add chunk writes its own
copy of the output, and the copies are summed, so no two threads write the same memory.

J may be stored narrower than y, x and the output (float32 blocks in a float64 solve): each
entry of J is widened to the output's dtype before it multiplies (``dtype.type(J[...])``, a
no-op where the dtypes agree), so the sums are float64 sums of the rounded blocks.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sbax.kernels.jit import njit


@njit(fastmath={"contract", "reassoc"})
def scatter_jt_add(J, y, idx, out):
    """out[idx[i]] += J_iᵀ y_i in place, serially: for many small chunks of residuals (a chunked
    gradient), where :func:`scatter_jt`'s per-call copies of the whole output would dominate."""
    q = J.shape[0]
    R = J.shape[1]
    D = J.shape[2]
    for i in range(q):
        k = idx[i]
        for rr in range(R):
            yr = y[i, rr]
            for d in range(D):
                out[k, d] += out.dtype.type(J[i, rr, d]) * yr


@njit(parallel=True, fastmath={"contract", "reassoc"})
def scatter_jt(J, y, idx, num_blocks, squared, num_chunks):
    """out[k] = Σ_{i: idx[i] = k} J_iᵀ y_i, or with ``squared`` Σ_i Σ_r J_i[r, :]² (diag(JᵀJ));
    returns out [num_blocks, D] in y's dtype."""
    q = J.shape[0]
    R = J.shape[1]
    D = J.shape[2]
    parts = np.zeros((num_chunks, num_blocks, D), dtype=y.dtype)
    for c in nb.prange(num_chunks):
        out = parts[c]
        for i in range((q * c) // num_chunks, (q * (c + 1)) // num_chunks):
            k = idx[i]
            for rr in range(R):
                yr = y[i, rr]
                for d in range(D):
                    v = parts.dtype.type(J[i, rr, d])
                    out[k, d] += v * v if squared else v * yr
    for c in range(1, num_chunks):
        parts[0] += parts[c]
    return parts[0]


@njit(parallel=True)
def zero_constant_columns(J, idx, mask):
    """J[i, :, c] = 0 where ``mask[idx[i], c]`` (the constant entries of residual i's parameter block),
    in place: the masked product ``J * ~mask[idx]`` without its [q, D] mask, its widened copy and a new J."""
    q, R, D = J.shape
    for i in nb.prange(q):
        k = idx[i]
        for d in range(D):
            if mask[k, d]:
                for rr in range(R):
                    J[i, rr, d] = 0.0


@njit(parallel=True, fastmath={"contract", "reassoc"})
def gather_j(J, x, idx, y):
    """y_i += J_i x[idx[i]] for every residual i (y [q, R], x [num_blocks, D])."""
    q = J.shape[0]
    R = J.shape[1]
    D = J.shape[2]
    for i in nb.prange(q):
        k = idx[i]
        for rr in range(R):
            s = 0.0
            for d in range(D):
                s += x.dtype.type(J[i, rr, d]) * x[k, d]
            y[i, rr] += s


@njit(parallel=True)  # no fastmath: the products and sums in the order written, on every CPU
def rows_dot(a, b, chunk):
    """Σ_i Σ_r a[i, r] b[i, r] of two [q, R] arrays, in float64: row by row in order within each
    ``chunk`` rows, the chunks' sums then added in order. The chunks are fixed (not one per thread),
    so the sum is the same whatever the threads; nothing of size q is allocated."""
    q = a.shape[0]
    R = a.shape[1]
    n = (q + chunk - 1) // chunk
    parts = np.zeros(n)
    for c in nb.prange(n):
        s = 0.0
        for i in range(c * chunk, min(q, (c + 1) * chunk)):
            row = 0.0
            for r in range(R):
                row += a[i, r] * b[i, r]
            s += row
        parts[c] = s
    total = 0.0
    for c in range(n):
        total += parts[c]
    return total
