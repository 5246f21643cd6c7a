"""The clusterings STBA compares SGC against (Zhou et al., ECCV 2020, Appendix B), and the two
extremes of the maximum cluster size Γ.

* **NSGC** — :func:`louvain_clustering`: the deterministic greedy Louvain algorithm
  (Blondel et al., 2008) with clusters capped at Γ nodes. Local moves: nodes in index order
  leave their cluster and join the neighbouring cluster ``C`` of largest gain
  ``k_{i,C} − Σ_C k_i / 2s`` (``k_{i,C}`` the weight from ``i`` to ``C``, ``Σ_C`` the strength
  of ``C`` without ``i``; this is ``s`` times the modularity gain), if it beats staying and
  ``|C| + |i| ≤ Γ``; sweeps repeat until no node moves. Then the clusters are contracted into
  nodes and the moves repeat on the smaller graph, until a level moves nothing.
* **KMeans** — :func:`kmeans_clustering`: Lloyd's algorithm on the camera centres with
  ``k = ⌈m / Γ⌉`` means initialised at ``k`` random distinct centres (the randomness the
  appendix asks for); clusters still larger than Γ are then cut along their principal axis
  into ``⌈|c| / Γ⌉`` equal slabs.
* **NCut** — :func:`normalized_cut_clustering`: each edge is kept with probability
  ``w_e / max w`` ("proportional to the edge weights"), keeping its weight, and the random
  graph is cut top-down by recursive spectral bisection (Shi & Malik, 2000): a component with
  more than Γ nodes is split at the sweep cut of smallest normalised cut
  ``cut/vol(A) + cut/vol(B)`` along ``D^{-1/2} v₂``, ``v₂`` the second eigenvector of
  ``D^{-1/2} W D^{-1/2}``; disconnected parts split into their components first. With
  long-tailed covisible counts ``w_e / max w`` is small for most edges, so the random graph
  falls apart into many small components (≈ 280 clusters of mean size 18 for Γ = 100 on the
  5000-camera synthetic scene, against ≈ 90 with Jaccard weights).
* **STBA-fixed** — :class:`FixedClustering`: one clustering, drawn once, every iteration.
* Γ = 1 — :func:`singleton_clustering`; Γ = ∞ — :func:`one_cluster` (STBA becomes LM).

>>> from sbax.clustering.graph import CameraGraph
>>> g = CameraGraph.from_edges(4, np.array([[0, 1], [2, 3], [1, 2]]), np.array([5.0, 5.0, 1.0]))
>>> louvain_clustering(g, None).tolist()
[0, 0, 1, 1]
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.sparse.linalg import ArpackError, ArpackNoConvergence, eigsh

from sbax.clustering.graph import CameraGraph, resolve_max_cluster_size, sum_parallel_edges, validate_labels
from sbax.kernels.jit import njit

__all__ = [
    "FixedClustering",
    "kmeans_clustering",
    "louvain_clustering",
    "normalized_cut_clustering",
    "one_cluster",
    "singleton_clustering",
]

logger = logging.getLogger(__name__)

_DENSE_EIGEN_LIMIT = 400  # nodes: below this the spectral split uses a dense eigensolver
_KMEANS_CHUNK = 4_000_000  # distance entries computed at once


def singleton_clustering(num_nodes: int) -> np.ndarray:
    """Γ = 1: every camera is its own cluster."""
    return np.arange(num_nodes, dtype=np.int64)


def one_cluster(num_nodes: int) -> np.ndarray:
    """Γ = ∞: all cameras in one cluster."""
    return np.zeros(num_nodes, dtype=np.int64)


def _compact(labels: np.ndarray) -> np.ndarray:
    return np.unique(labels, return_inverse=True)[1].astype(np.int64).reshape(-1)


# --------------------------------------------------------------------------------------------
# Louvain (NSGC)


@njit()
def _louvain_moves(indptr, indices, data, strength, size, s, gamma, max_sweeps):  # pragma: no cover - compiled
    n = strength.size
    comm = np.arange(n)
    total = strength.copy()
    csize = size.copy()
    weight_to = np.zeros(n)
    touched = np.empty(n, np.int64)
    moved_any = False
    for _ in range(max_sweeps):
        moved = 0
        for i in range(n):
            ci = comm[i]
            nt = 0
            for p in range(indptr[i], indptr[i + 1]):
                c = comm[indices[p]]
                if weight_to[c] == 0.0:
                    touched[nt] = c
                    nt += 1
                weight_to[c] += data[p]
            total[ci] -= strength[i]
            csize[ci] -= size[i]
            best = ci
            best_gain = weight_to[ci] - total[ci] * strength[i] / (2.0 * s)
            for t in range(nt):
                c = touched[t]
                if c == ci or csize[c] + size[i] > gamma:
                    continue
                g = weight_to[c] - total[c] * strength[i] / (2.0 * s)
                if g > best_gain + 1e-12 * s:
                    best, best_gain = c, g
            comm[i] = best
            total[best] += strength[i]
            csize[best] += size[i]
            for t in range(nt):
                weight_to[touched[t]] = 0.0
            if best != ci:
                moved += 1
        if moved == 0:
            break
        moved_any = True
    return comm, moved_any


def louvain_clustering(graph: CameraGraph, max_cluster_size: int | None, *, max_num_levels: int = 32,
                       max_num_sweeps: int = 64) -> np.ndarray:
    """NSGC: greedy, deterministic Louvain with clusters of at most Γ nodes (None/0: ∞)."""
    n = graph.num_nodes
    gamma = resolve_max_cluster_size(max_cluster_size, n)
    labels = np.arange(n, dtype=np.int64)
    s = graph.total_weight
    if n == 0 or s == 0 or gamma == 1:
        return labels
    size = np.ones(n, np.int64)
    strength = graph.strengths()
    u, v, w = graph.edges[:, 0], graph.edges[:, 1], graph.weights
    k = n
    for _ in range(max_num_levels):
        if u.size == 0:
            break
        adj = sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([u, v]), np.concatenate([v, u]))), shape=(k, k))
        comm, moved = _louvain_moves(adj.indptr.astype(np.int64), adj.indices.astype(np.int64), adj.data,
                                     strength, size, s, gamma, max_num_sweeps)
        if not moved:
            break
        mapping = _compact(comm)
        k = int(mapping.max()) + 1
        labels = mapping[labels]
        size = np.bincount(mapping, size, k).astype(np.int64)
        strength = np.bincount(mapping, strength, k)
        u, v, w = sum_parallel_edges(mapping[u], mapping[v], w, k, sort=False)
    return labels


# --------------------------------------------------------------------------------------------
# k-means on camera centres


def _nearest(x: np.ndarray, means: np.ndarray) -> np.ndarray:
    out = np.empty(x.shape[0], np.int64)
    mm = np.einsum("kd,kd->k", means, means)
    step = max(1, _KMEANS_CHUNK // max(means.shape[0], 1))
    for lo in range(0, x.shape[0], step):
        d = mm[None, :] - 2.0 * x[lo:lo + step] @ means.T
        out[lo:lo + step] = np.argmin(d, axis=1)
    return out


def _split_oversized(x: np.ndarray, labels: np.ndarray, gamma: int) -> np.ndarray:
    """Cuts every cluster of more than Γ points along its principal axis into equal slabs."""
    sizes = np.bincount(labels)
    next_label = sizes.size
    labels = labels.copy()
    for c in np.flatnonzero(sizes > gamma):  # one pass per oversized cluster, vectorised inside
        members = np.flatnonzero(labels == c)
        y = x[members] - x[members].mean(axis=0)
        axis = np.linalg.svd(y, full_matrices=False)[2][0]
        rank = np.empty(members.size, np.int64)
        rank[np.argsort(y @ axis, kind="stable")] = np.arange(members.size)
        parts = -(-members.size // gamma)
        slab = rank * parts // members.size
        labels[members] = np.where(slab == 0, c, next_label + slab - 1)
        next_label += parts - 1
    return labels


def kmeans_clustering(centres: np.ndarray, max_cluster_size: int | None, rng: np.random.Generator, *,
                      num_clusters: int | None = None, max_num_iterations: int = 50) -> np.ndarray:
    """KMeans baseline: ``k = num_clusters`` or ``⌈m / Γ⌉`` means started at random centres,
    Lloyd iterations until the assignment is stable, then oversized clusters split."""
    x = np.asarray(centres, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"centres must be an array [m, d], got shape {x.shape}")
    m = x.shape[0]
    gamma = resolve_max_cluster_size(max_cluster_size, m)
    if num_clusters is not None and (int(num_clusters) != num_clusters or num_clusters < 1):
        raise ValueError(f"num_clusters must be a positive integer or None, got {num_clusters!r}")
    if m == 0:
        return np.zeros(0, np.int64)
    if gamma == 1:
        return singleton_clustering(m)
    k = min(m, int(num_clusters) if num_clusters is not None else -(-m // gamma))
    means = x[rng.choice(m, size=k, replace=False)]
    labels = _nearest(x, means)
    for _ in range(max_num_iterations):
        counts = np.bincount(labels, minlength=k)
        sums = np.stack([np.bincount(labels, x[:, d], k) for d in range(x.shape[1])], axis=1)
        nonempty = counts > 0
        means = np.where(nonempty[:, None], sums / np.maximum(counts, 1)[:, None], means)
        new = _nearest(x, means)
        if np.array_equal(new, labels):
            break
        labels = new
    return _compact(_split_oversized(x, _compact(labels), gamma))


# --------------------------------------------------------------------------------------------
# Normalised cut on a randomised graph


def _fiedler(adj: sp.csr_matrix, degree: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """``D^{-1/2} v₂`` for a connected graph, or None when no eigensolver succeeds."""
    n = adj.shape[0]
    dinv = 1.0 / np.sqrt(degree)
    a = sp.diags(dinv) @ adj @ sp.diags(dinv)
    if n <= _DENSE_EIGEN_LIMIT:
        vecs = np.linalg.eigh(a.toarray())[1]
        return dinv * vecs[:, -2]
    try:
        vals, vecs = eigsh(a, k=2, which="LA", v0=rng.standard_normal(n), tol=1e-6, maxiter=20 * n)
        return dinv * vecs[:, np.argsort(vals)[0]]
    except (ArpackNoConvergence, ArpackError) as exc:
        logger.debug("eigsh did not converge on %d nodes (%s)", n, exc)
        return None


def _sweep_split(adj: sp.csr_matrix, degree: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Boolean mask of the side A of the prefix cut of ``argsort(y)`` with the smallest
    normalised cut, among prefixes holding between a quarter and three quarters of the nodes."""
    n = y.size
    order = np.argsort(y, kind="stable")
    pos = np.empty(n, np.int64)
    pos[order] = np.arange(n)
    coo = sp.triu(adj, k=1).tocoo()
    lo, hi = np.minimum(pos[coo.row], pos[coo.col]), np.maximum(pos[coo.row], pos[coo.col])
    diff = np.bincount(lo + 1, coo.data, n + 1) - np.bincount(hi + 1, coo.data, n + 1)
    cut = np.cumsum(diff)[1:n]  # cut[t-1]: edges crossing A = order[:t]
    vol_a = np.cumsum(degree[order])[: n - 1]
    vol = degree.sum()
    ncut = cut / vol_a + cut / np.maximum(vol - vol_a, 1e-300)
    t_min, t_max = max(1, n // 4), max(1, min(n - 1, (3 * n) // 4))
    t = t_min + int(np.argmin(ncut[t_min - 1:t_max]))
    mask = np.zeros(n, bool)
    mask[order[:t]] = True
    return mask


def normalized_cut_clustering(graph: CameraGraph, max_cluster_size: int | None, rng: np.random.Generator, *,
                              randomize: bool = True) -> np.ndarray:
    """NCut baseline: recursive spectral bisection of the randomised graph until every
    cluster has at most Γ nodes (``randomize=False`` cuts the graph itself)."""
    n = graph.num_nodes
    gamma = resolve_max_cluster_size(max_cluster_size, n)
    if gamma == 1 or n == 0:
        return singleton_clustering(n)
    w = graph.weights
    keep = rng.random(w.size) < w / w.max() if (randomize and w.size) else np.ones(w.size, bool)
    g = CameraGraph(n, graph.edges[keep], w[keep])
    adj = g.adjacency()
    labels = np.zeros(n, np.int64)
    next_label = 0
    stack = [np.arange(n, dtype=np.int64)]
    while stack:  # one entry per cluster of the recursion; the work inside is vectorised
        idx = stack.pop()
        if idx.size <= gamma:
            labels[idx] = next_label
            next_label += 1
            continue
        sub = adj[idx][:, idx].tocsr()
        ncomp, comp = connected_components(sub, directed=False)
        if ncomp > 1:
            order = np.argsort(comp, kind="stable")
            bounds = np.flatnonzero(np.diff(comp[order])) + 1
            stack.extend(np.split(idx[order], bounds))
            continue
        degree = np.asarray(sub.sum(axis=1)).reshape(-1)
        y = _fiedler(sub, degree, rng)
        if y is None:  # graceful fallback: breadth-first order from a random node
            y = np.empty(idx.size)
            y[breadth_first_order(sub, int(rng.integers(idx.size)), directed=False, return_predecessors=False)] = \
                np.arange(idx.size)
        mask = _sweep_split(sub, degree, y)
        stack.append(idx[~mask])
        stack.append(idx[mask])
    return _compact(labels)


# --------------------------------------------------------------------------------------------
# STBA-fixed


@dataclass(frozen=True, eq=False)
class FixedClustering:
    """A clustering drawn once and returned at every iteration (STBA-fixed, NSGC).

    >>> fixed = FixedClustering(np.array([0, 0, 1]))
    >>> fixed.next(0).tolist() == fixed.next(7).tolist() == [0, 0, 1]
    True
    """

    labels: np.ndarray

    def __post_init__(self):
        labels = np.asarray(self.labels)
        if labels.ndim != 1:
            raise ValueError(f"labels must be a 1-d array, got shape {labels.shape}")
        labels = _compact(validate_labels(labels, labels.size))
        labels.setflags(write=False)
        object.__setattr__(self, "labels", labels)

    def next(self, iteration: int) -> np.ndarray:
        return self.labels
