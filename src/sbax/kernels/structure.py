"""Numba kernels for the symbolic part of the Schur complement (:class:`sbax.linear_solvers.schur.SchurStructure`).

The structure is built once per problem for LM, but once per sub-problem for ddlm's blocks
(some 17 per epoch): there NumPy's ``lexsort`` of the observations and SciPy's ``M Mᵀ`` for the
camera pairs were most of the structure's time. These kernels compute the same arrays in passes
linear in the observations (counting sorts, and one sweep over each camera's points with a marker
array); the NumPy code in ``SchurStructure`` is the reference that the tests hold them to.
"""

from __future__ import annotations

import numpy as np

from sbax.kernels.jit import njit


@njit()
def _stable_by(keys, num_keys, order):
    """``order`` (indices into ``keys``) sorted stably by ``keys``, by counting: ``(sorted, ptr)`` with key
    k's run at ``ptr[k]:ptr[k + 1]``."""
    ptr = np.zeros(num_keys + 1, np.int64)
    for s in range(order.shape[0]):
        ptr[keys[order[s]] + 1] += 1
    for k in range(num_keys):
        ptr[k + 1] += ptr[k]
    fill = ptr[:-1].copy()
    out = np.empty(order.shape[0], np.int64)
    for s in range(order.shape[0]):
        i = order[s]
        out[fill[keys[i]]] = i
        fill[keys[i]] += 1
    return out, ptr


@njit()
def point_major_order(e_idx, cam, num_points, num_cams):
    """``(order, ptr, by_cam, cam_ptr)``: ``order`` = ``np.lexsort((cam, e_idx))`` (the observations by
    point, then camera, then their own order) by two stable counting sorts; ``ptr`` [points + 1] the
    start of each point's run in ``order``; ``by_cam`` the observations by camera (stable) and
    ``cam_ptr`` [cameras + 1] the start of each camera's run in it."""
    by_cam, cam_ptr = _stable_by(cam, num_cams, np.arange(e_idx.shape[0]))
    order, ptr = _stable_by(e_idx, num_points, by_cam)  # in camera order: each point's run sorted by camera
    return order, ptr, by_cam, cam_ptr


#: Up to this many cameras the pairs are marked in a dense cameras × cameras table (16 MB at most).
DENSE_PAIR_CAMERAS = 4096


@njit()
def camera_pair_rows(order, ptr, by_cam, cam_ptr, cam, e_idx, held, num_cams, dense_cameras=DENSE_PAIR_CAMERAS):
    """The block-CSR rows of S's upper block triangle: ``(row_ptr, col)`` with, in row i, i itself
    and every camera j > i that shares with i a point not held constant (``held`` [points] bool),
    in increasing order — ``sp.triu(M Mᵀ + I)`` of the camera-by-point incidence M of those points,
    sorted. Each point's cameras are sorted in ``order``, so a pair (i, j > i) is an observation's
    camera and one after it in its point's run. Up to ``dense_cameras`` cameras the pairs are marked
    in a dense table, read row by row (a ddlm block, a few hundred cameras); above it each camera's
    row is gathered with a marker array, in two sweeps (count, fill)."""
    q = e_idx.shape[0]
    point_cam = np.empty(q, np.int64)  # the cameras in point-major order (contiguous per point)
    for s in range(q):
        point_cam[s] = cam[order[s]]
    row_ptr = np.zeros(num_cams + 1, np.int64)
    if num_cams <= dense_cameras:
        linked = np.zeros((num_cams, num_cams), np.bool_)
        for p in range(ptr.shape[0] - 1):
            if held[p]:
                continue
            for s in range(ptr[p], ptr[p + 1]):
                a = point_cam[s]
                for t in range(s + 1, ptr[p + 1]):
                    linked[a, point_cam[t]] = True
        for i in range(num_cams):
            linked[i, i] = True
            n = 0
            for j in range(i, num_cams):
                n += linked[i, j]
            row_ptr[i + 1] = row_ptr[i] + n
        col = np.empty(row_ptr[num_cams], np.int64)
        for i in range(num_cams):
            w = row_ptr[i]
            for j in range(i, num_cams):
                if linked[i, j]:
                    col[w] = j
                    w += 1
        return row_ptr, col
    place = np.empty(q, np.int64)  # each observation's place in ``order``
    for s in range(q):
        place[order[s]] = s
    mark = np.full(num_cams, -1, np.int64)
    col = np.empty(0, np.int64)
    for sweep in range(2):
        if sweep:
            col = np.empty(row_ptr[num_cams], np.int64)
            mark[:] = -1
        for i in range(num_cams):
            w = row_ptr[i]
            if sweep:
                col[w] = i
            w += 1
            for k in range(cam_ptr[i], cam_ptr[i + 1]):
                o = by_cam[k]
                p = e_idx[o]
                if held[p]:
                    continue
                for s in range(place[o] + 1, ptr[p + 1]):
                    j = point_cam[s]
                    if j > i and mark[j] != i:
                        mark[j] = i
                        if sweep:
                            col[w] = j
                        w += 1
            if sweep:
                col[row_ptr[i] + 1:w] = np.sort(col[row_ptr[i] + 1:w])
            else:
                row_ptr[i + 1] = w  # the counts' running sum: row i + 1 starts where row i ends
    return row_ptr, col


@njit()
def upper_scalar_csr_indices(row_ptr, col, d, indices):
    """The column indices of :func:`sbax.linear_solvers.schur.upper_scalar_csr`'s layout, written into
    ``indices`` [blocks · d²]: block-row R's scalar row y lists, block by block, the columns
    col[k] · d + x (x < d) of its blocks k."""
    for R in range(row_ptr.shape[0] - 1):
        nb = row_ptr[R + 1] - row_ptr[R]
        base = row_ptr[R] * d * d
        for y in range(d):
            w = base + y * nb * d
            for k in range(row_ptr[R], row_ptr[R + 1]):
                c = col[k] * d
                for x in range(d):
                    indices[w] = c + x
                    w += 1
