"""The camera graph of a bundle-adjustment problem, and the partition statistics shared by
every clustering.

Nodes are cameras; an edge joins two cameras that see a common point. With the sparse
camera-point incidence matrix ``M`` (``M[c, p] = 1`` when camera ``c`` observes point ``p``),
the number of points covisible by cameras ``i`` and ``j`` is ``(M Mᵀ)[i, j]``, and the number of
points seen by camera ``i`` is its diagonal entry ``|P_i|``. Two weightings:

* ``covisible`` (STBA, Sec. 4.4): ``w_ij = |P_i ∩ P_j|``, the number of virtual-point pairs
  that binding ``i`` and ``j`` into one cluster merges;
* ``jaccard`` (the public STBA code, ``StochasticBAProblem::InitializeCluster``):
  ``w_ij = |P_i ∩ P_j| / |P_i ∪ P_j| = c_ij / (|P_i| + |P_j| − c_ij)``, in (0, 1].

The graph is stored once per undirected edge, ``i < j``, without self-loops. The same
structure serves DeepLM's variable graph (any nodes, any positive weights), built with
:meth:`CameraGraph.from_edges`.

Modularity (Newman & Girvan; Blondel et al. 2008, the ``[7]`` of STBA) of a partition with
clusters ``c``, total edge weight ``s = Σ_e w_e`` and node strength ``k_i = Σ_j w_ij``:

    Q = Σ_c [ W_c / s − (K_c / 2s)² ],   W_c = Σ_{e inside c} w_e,   K_c = Σ_{i ∈ c} k_i,

which is STBA's ``Q = 1/(2s) Σ_ij δ(ν_i, ν_j)(w_ij − k_i k_j / 2s)`` with the sum over all
ordered node pairs, as in [7] and the public code's ``Louvain::Modularity``. DeepLM's variant
(Sec. 3.4) is the fraction of edge weight inside clusters, ``Q = Σ_c W_c / s``.

>>> g = camera_graph(np.array([0, 1, 1, 2]), np.array([0, 0, 1, 1]), 3)
>>> g.edges.tolist(), g.weights.tolist()
([[0, 1], [1, 2]], [1.0, 1.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
import scipy.sparse as sp

from sbax.enums import EdgeWeighting as EdgeWeighting
from sbax.kernels.jit import njit

__all__ = [
    "CameraGraph",
    "ClusteringStats",
    "EdgeWeighting",
    "camera_graph",
    "clustering_stats",
    "contract",
    "modularity",
    "resolve_max_cluster_size",
    "validate_labels",
]


@dataclass(frozen=True, eq=False)
class CameraGraph:
    """An undirected weighted graph: ``edges [E, 2]`` int64 with ``i < j`` (each pair once, no
    self-loops), ``weights [E]`` float64 > 0.

    >>> g = CameraGraph.from_edges(3, np.array([[1, 0], [0, 1], [2, 1]]))
    >>> g.edges.tolist(), g.weights.tolist()
    ([[0, 1], [1, 2]], [2.0, 1.0])
    """

    num_nodes: int
    edges: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        if self.num_nodes < 0:
            raise ValueError(f"num_nodes must be >= 0, got {self.num_nodes}")
        e, w = self.edges, self.weights
        if e.ndim != 2 or e.shape[1] != 2 or e.dtype != np.int64:
            raise ValueError(f"edges must be an int64 array [E, 2], got {e.dtype} {e.shape}")
        if w.shape != (e.shape[0],) or w.dtype != np.float64:
            raise ValueError(f"weights must be a float64 array [{e.shape[0]}], got {w.dtype} {w.shape}")
        if e.size and (e[:, 0].min() < 0 or e[:, 1].max() >= self.num_nodes):
            raise ValueError(f"edges must index nodes in [0, {self.num_nodes})")
        if np.any(e[:, 0] >= e[:, 1]):
            raise ValueError("edges must satisfy i < j (no self-loops); use CameraGraph.from_edges to canonicalise")
        if w.size and not (np.all(np.isfinite(w)) and w.min() > 0):
            raise ValueError("weights must be finite and > 0")

    @classmethod
    def from_edges(cls, num_nodes: int, edges: np.ndarray, weights: np.ndarray | None = None) -> "CameraGraph":
        """Canonicalises any edge list: orders each pair, drops self-loops, sums parallel edges
        (weight 1 each when ``weights`` is None) and drops non-positive totals."""
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        w = np.ones(edges.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != edges.shape[0]:
            raise ValueError(f"weights must have one entry per edge ({edges.shape[0]}), got {w.shape[0]}")
        u, v, w = sum_parallel_edges(edges[:, 0], edges[:, 1], w, num_nodes)
        keep = w > 0
        return cls(num_nodes, np.stack([u[keep], v[keep]], axis=1), w[keep])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def total_weight(self) -> float:
        """s = Σ_e w_e."""
        return float(self.weights.sum())

    def strengths(self) -> np.ndarray:
        """k_i = Σ_j w_ij, [num_nodes]."""
        n = self.num_nodes
        return np.bincount(self.edges[:, 0], self.weights, n) + np.bincount(self.edges[:, 1], self.weights, n)

    def adjacency(self) -> sp.csr_matrix:
        """The symmetric weighted adjacency matrix, CSR [num_nodes, num_nodes]."""
        n, (u, v), w = self.num_nodes, self.edges.T, self.weights
        return sp.csr_matrix((np.concatenate([w, w]), (np.concatenate([u, v]), np.concatenate([v, u]))), shape=(n, n))


@njit()
def _sum_parallel(u, v, w, num_nodes):  # pragma: no cover - compiled
    """Counting sort of the edges by ``lo = min(u, v)``, then per row a dense slot marker
    sums the parallel edges (columns in first-seen order)."""
    ptr = np.zeros(num_nodes + 1, np.int64)
    for t in range(u.size):
        if u[t] != v[t]:
            ptr[min(u[t], v[t]) + 1] += 1
    for i in range(num_nodes):
        ptr[i + 1] += ptr[i]
    fill = ptr[:-1].copy()
    col = np.empty(ptr[-1], np.int64)
    val = np.empty(ptr[-1], np.float64)
    for t in range(u.size):
        if u[t] != v[t]:
            lo, hi = min(u[t], v[t]), max(u[t], v[t])
            col[fill[lo]] = hi
            val[fill[lo]] = w[t]
            fill[lo] += 1
    slot = np.full(num_nodes, -1, np.int64)
    out_lo = np.empty(col.size, np.int64)
    out_hi = np.empty(col.size, np.int64)
    out_w = np.empty(col.size, np.float64)
    e = 0
    for i in range(num_nodes):
        row = e
        for t in range(ptr[i], ptr[i + 1]):
            j = col[t]
            if slot[j] < row:
                slot[j] = e
                out_lo[e] = i
                out_hi[e] = j
                out_w[e] = val[t]
                e += 1
            else:
                out_w[slot[j]] += val[t]
    return out_lo[:e], out_hi[:e], out_w[:e]


def sum_parallel_edges(u: np.ndarray, v: np.ndarray, w: np.ndarray, num_nodes: int, *, sort: bool = True):
    """Canonical edge list of a multigraph: pairs ordered ``lo < hi``, self-loops dropped and
    parallel edges summed, in O(E + num_nodes) (the contraction step of the clusterings).
    Returns ``(lo, hi, w)`` grouped by ``lo`` ascending; within a group ``hi`` is ascending
    when ``sort`` (one more sort of the keys), else in first-seen order."""
    lo, hi, w = _sum_parallel(np.asarray(u, np.int64), np.asarray(v, np.int64), np.asarray(w, np.float64),
                              int(num_nodes))
    if sort and lo.size:
        order = np.argsort(lo * max(int(num_nodes), 1) + hi, kind="stable")  # rows already grouped
        lo, hi, w = lo[order], hi[order], w[order]
    return lo, hi, w


@njit()
def _incidence(camera_index, point_index, num_cameras, num_points):  # pragma: no cover - compiled
    """The binary incidence matrix ``M`` twice, by counting sort. Camera-major: ``cam_pts``
    (points of camera ``c`` at ``cam_ptr[c]:cam_ptr[c+1]``, a repeated pair kept once);
    point-major: ``pt_cams`` (cameras of each point, ascending). ``pos[t]`` is where the
    camera of camera-major entry ``t`` sits in its point's list, so the cameras after it are
    ``pt_cams[pos[t] + 1 : pt_ptr[p + 1]]``."""
    q = camera_index.size
    cam_ptr = np.zeros(num_cameras + 1, np.int64)
    for t in range(q):
        cam_ptr[camera_index[t] + 1] += 1
    for c in range(num_cameras):
        cam_ptr[c + 1] += cam_ptr[c]
    fill = cam_ptr[:-1].copy()
    cam_pts = np.empty(q, np.int64)
    for t in range(q):
        c = camera_index[t]
        cam_pts[fill[c]] = point_index[t]
        fill[c] += 1
    mark = np.full(num_points, -1, np.int64)
    n = 0
    for c in range(num_cameras):  # drop repeated (camera, point) pairs in place
        start = n
        for t in range(cam_ptr[c], cam_ptr[c + 1]):
            p = cam_pts[t]
            if mark[p] != c:
                mark[p] = c
                cam_pts[n] = p
                n += 1
        cam_ptr[c] = start
    cam_ptr[num_cameras] = n
    cam_pts = cam_pts[:n]
    pt_ptr = np.zeros(num_points + 1, np.int64)
    for t in range(n):
        pt_ptr[cam_pts[t] + 1] += 1
    for p in range(num_points):
        pt_ptr[p + 1] += pt_ptr[p]
    fill = pt_ptr[:-1].copy()
    pt_cams = np.empty(n, np.int32)
    pos = np.empty(n, np.int64)
    for c in range(num_cameras):
        for t in range(cam_ptr[c], cam_ptr[c + 1]):
            p = cam_pts[t]
            pt_cams[fill[p]] = c
            pos[t] = fill[p]
            fill[p] += 1
    return cam_ptr, cam_pts, pos, pt_ptr, pt_cams


@njit(parallel=True)
def _covisible_counts(cam_ptr, pos, end, pt_cams, num_cameras, num_chunks):  # pragma: no cover - compiled
    """The strict upper triangle of ``M Mᵀ`` as CSR (``indptr``, ``nbr``, ``cnt``; columns in
    first-seen order): Gustavson's row-by-row product, row ``i`` visiting only the cameras
    after ``i`` in each of its points' lists. A symbolic pass sizes the rows, a numeric pass
    fills them; chunks of rows run in parallel, each with its own dense marker of length m."""
    deg = np.zeros(num_cameras, np.int64)
    bounds = np.linspace(0, num_cameras, num_chunks + 1).astype(np.int64)
    for chunk in nb.prange(num_chunks):
        mark = np.full(num_cameras, -1, np.int64)
        for i in range(bounds[chunk], bounds[chunk + 1]):
            d = 0
            for t in range(cam_ptr[i], cam_ptr[i + 1]):
                for s in range(pos[t] + 1, end[t]):
                    j = pt_cams[s]
                    if mark[j] != i:
                        mark[j] = i
                        d += 1
            deg[i] = d
    indptr = np.zeros(num_cameras + 1, np.int64)
    for i in range(num_cameras):
        indptr[i + 1] = indptr[i] + deg[i]
    nbr = np.empty(indptr[-1], np.int64)
    cnt = np.empty(indptr[-1], np.float64)
    for chunk in nb.prange(num_chunks):
        slot = np.full(num_cameras, -1, np.int64)
        for i in range(bounds[chunk], bounds[chunk + 1]):
            row = indptr[i]
            e = row
            for t in range(cam_ptr[i], cam_ptr[i + 1]):
                for s in range(pos[t] + 1, end[t]):
                    j = pt_cams[s]
                    if slot[j] < row:  # first time j is met in row i
                        slot[j] = e
                        nbr[e] = j
                        cnt[e] = 1.0
                        e += 1
                    else:
                        cnt[slot[j]] += 1.0
    return indptr, nbr, cnt


def camera_graph(camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int, *,
                 weighting: EdgeWeighting | str = EdgeWeighting.COVISIBLE) -> CameraGraph:
    """The camera co-visibility graph of observations ``(camera_index[q], point_index[q])``.

    Edge weight ``|P_i ∩ P_j|`` (``covisible``) or ``|P_i ∩ P_j| / |P_i ∪ P_j|`` (``jaccard``):
    the off-diagonal entries of ``M Mᵀ`` for the binary camera-point incidence matrix ``M``;
    repeated observations of a point by one camera count once. Cameras that share no point
    are isolated nodes. Computed by a compiled sparse product (the same result as
    ``scipy.sparse.triu(M @ M.T, 1)``, 1.6–2× faster on two cores, in parallel over camera rows);
    its cost is ``Σ_p L_p²/2`` for track lengths ``L_p``.
    """
    if weighting not in set(EdgeWeighting):
        raise ValueError(f"weighting must be one of {[str(w) for w in EdgeWeighting]}, got {weighting!r}")
    weighting = EdgeWeighting(weighting)
    cam = np.asarray(camera_index).reshape(-1)
    pt = np.asarray(point_index).reshape(-1)
    if cam.shape != pt.shape:
        raise ValueError(f"camera_index and point_index must have the same length, got {cam.size} and {pt.size}")
    if num_cameras < 0:
        raise ValueError(f"num_cameras must be >= 0, got {num_cameras}")
    if cam.size and (cam.min() < 0 or cam.max() >= num_cameras):
        raise ValueError(f"camera_index must lie in [0, num_cameras={num_cameras})")
    if pt.size and pt.min() < 0:
        raise ValueError("point_index must be >= 0")
    if cam.size == 0:
        return CameraGraph(num_cameras, np.zeros((0, 2), np.int64), np.zeros(0))
    if num_cameras >= 2**31 - 1:
        raise ValueError(f"num_cameras must be < 2**31 - 1, got {num_cameras}")
    num_points = int(pt.max()) + 1
    cam_ptr, cam_pts, pos, pt_ptr, pt_cams = _incidence(cam.astype(np.int64), pt.astype(np.int64),
                                                        num_cameras, num_points)
    num_chunks = max(1, min(num_cameras, 256))
    indptr, nbr, cnt = _covisible_counts(cam_ptr, pos, pt_ptr[cam_pts + 1], pt_cams, num_cameras, num_chunks)
    rows = np.repeat(np.arange(num_cameras, dtype=np.int64), np.diff(indptr))
    order = np.argsort(rows * num_cameras + nbr, kind="stable")  # columns ascending in each row
    rows, nbr, cnt = rows[order], nbr[order], cnt[order]
    if weighting == EdgeWeighting.JACCARD:
        seen = np.diff(cam_ptr).astype(np.float64)  # |P_i|
        cnt = cnt / (seen[rows] + seen[nbr] - cnt)
    return CameraGraph(num_cameras, np.stack([rows, nbr], axis=1), cnt)


def resolve_max_cluster_size(max_cluster_size: int | None, num_nodes: int, name: str = "max_cluster_size") -> int:
    """Γ as a finite integer: ``None`` or 0 mean ∞ (returned as ``max(num_nodes, 1)``)."""
    if max_cluster_size is None or max_cluster_size == 0:
        return max(num_nodes, 1)
    if isinstance(max_cluster_size, bool) or int(max_cluster_size) != max_cluster_size or max_cluster_size < 0:
        raise ValueError(f"{name} must be a positive integer, 0 or None (∞), got {max_cluster_size!r}")
    return int(max_cluster_size)


def validate_labels(labels: np.ndarray, num_nodes: int) -> np.ndarray:
    """Labels as int64 [num_nodes]; raises ValueError if the shape or a value is wrong."""
    labels = np.asarray(labels)
    if labels.shape != (num_nodes,) or (labels.size and labels.min() < 0):
        raise ValueError(f"labels must be non-negative integers [{num_nodes}], got shape {labels.shape}")
    return labels.astype(np.int64, copy=False)


def contract(graph: CameraGraph, labels: np.ndarray) -> tuple[CameraGraph, np.ndarray, np.ndarray]:
    """The cluster graph of ``labels`` (compact, 0..k-1): one node per cluster, edge weights
    summed over the edges between two clusters. Returns ``(cluster_graph, sizes [k],
    internal_weights [k])``."""
    labels = validate_labels(labels, graph.num_nodes)
    k = int(labels.max()) + 1 if labels.size else 0
    a, b = labels[graph.edges[:, 0]], labels[graph.edges[:, 1]]
    inside = a == b
    internal = np.bincount(a[inside], graph.weights[inside], k)
    u, v, w = sum_parallel_edges(a, b, graph.weights, k)
    return CameraGraph(k, np.stack([u, v], axis=1), w), np.bincount(labels, minlength=k), internal


def modularity(graph: CameraGraph, labels: np.ndarray, kind: str = "stba") -> float:
    """Q of the partition ``labels`` (see the module docstring); ``kind`` is ``"stba"``
    (Newman–Girvan, STBA Sec. 4.4) or ``"deeplm"`` (internal weight fraction, DeepLM Sec. 3.4)."""
    labels = validate_labels(labels, graph.num_nodes)
    s = graph.total_weight
    if s == 0:
        return 0.0
    k = int(labels.max()) + 1
    a, b = labels[graph.edges[:, 0]], labels[graph.edges[:, 1]]
    internal = graph.weights[a == b].sum() / s
    if kind == "deeplm":
        return float(internal)
    if kind != "stba":
        raise ValueError(f"kind must be 'stba' or 'deeplm', got {kind!r}")
    strength = np.bincount(labels, graph.strengths(), k)
    return float(internal - np.sum((strength / (2 * s)) ** 2))


@dataclass(frozen=True)
class ClusteringStats:
    """What a log line or summary reports about one clustering."""

    num_clusters: int
    max_cluster_size: int
    mean_cluster_size: float
    modularity: float
    cut_weight_fraction: float  # share of edge weight between clusters (constraints dropped)
    cut_edge_fraction: float  # share of edges between clusters

    def __str__(self) -> str:
        return (f"{self.num_clusters} clusters (max size {self.max_cluster_size}, mean {self.mean_cluster_size:.1f}), "
                f"Q = {self.modularity:.4f}, cut weight {self.cut_weight_fraction:.3f}")


def clustering_stats(graph: CameraGraph, labels: np.ndarray) -> ClusteringStats:
    labels = validate_labels(labels, graph.num_nodes)
    sizes = np.bincount(labels)
    sizes = sizes[sizes > 0]
    cut = labels[graph.edges[:, 0]] != labels[graph.edges[:, 1]]
    s = graph.total_weight
    return ClusteringStats(
        num_clusters=int(sizes.size),
        max_cluster_size=int(sizes.max()) if sizes.size else 0,
        mean_cluster_size=float(sizes.mean()) if sizes.size else math.nan,
        modularity=modularity(graph, labels),
        cut_weight_fraction=float(graph.weights[cut].sum() / s) if s > 0 else 0.0,
        cut_edge_fraction=float(cut.mean()) if cut.size else 0.0,
    )
