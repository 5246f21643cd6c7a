"""Stochastic graph clustering (SGC): STBA's random constraint sampler (Zhou et al.,
"Stochastic Bundle Adjustment for Efficient and Scalable 3D Reconstruction", ECCV 2020,
Sec. 4.4), also used by DeepLM's stochastic domain decomposition (Huang et al., CVPR 2021,
Sec. 3.4).

Bottom-up: every node starts as its own cluster. Two neighbouring clusters ``x, y`` (joined by
between-cluster weight ``w_xy``, with strengths ``K_x = Σ_{i∈x} k_i`` and total edge weight
``s``) are joined at random with the probability of Eq. 16,

    Prob(N_x ∪ N_y) = exp(β ΔQ(N_x, N_y)) / Σ_ij exp(β ΔQ(N_i, N_j)),                   (16)

where ΔQ is the gain of the modularity ``Q`` of Sec. 4.4 (see :mod:`sbax.clustering.graph`)
on merging the two clusters:

    ΔQ_stba(x, y)   = (1/s) (w_xy − K_x K_y / 2s)      (Q = Σ_c W_c/s − (K_c/2s)²)
    ΔQ_deeplm(x, y) = w_xy / s                          (Q = Σ_c W_c/s, DeepLM Sec. 3.4)

A pair is a candidate if ``|x| + |y| ≤ Γ`` (the maximum cluster size): (16) gives every
neighbouring pair a positive probability, however negative its ΔQ, and the paper's only
stopping rule is the size ("we stop joining clusters if their sizes exceed Γ"), so merging goes
on until no two neighbouring clusters fit together within Γ, or ``num_clusters`` clusters
remain. This is what the paper's Table 1 shows: about one cluster per 50–100 cameras at
Γ = 100 on every data set, large or small (e.g. 6 clusters for 472 images, 20 for 1400).
``positive_gain_only`` keeps only the pairs with ``ΔQ > 0`` (Louvain's rule: merging ends at a
local maximum of the modularity, with cluster sizes set by the graph, not by Γ; e.g. 3–4
clusters of 12–16 cameras on Ladybug-49 whatever Γ).

The temperature. Read literally, ΔQ is of order ``w_xy / s ≈ 1/|E|``, so on any real camera
graph β ΔQ ≪ 1 for β = 10 (the paper's value, Sec. 5.1) and (16) draws the candidates almost
uniformly: on the 5000-camera synthetic scene that clustering keeps only 14 % of the edge
weight inside clusters (Q ≈ 0.12, against 0.47 for greedy Louvain), which contradicts the
paper's "more likely to join if it leads to a larger modularity increment" and its Fig. 4.
The public code also rescales (below), by a factor that depends on the weights' units. The
default here, ``gain_scale = mean-edge``, measures ΔQ in units of the mean between-cluster
edge weight ``w̄`` of the current round, logit ``= β s ΔQ / w̄ = β (w_xy − K_x K_y/2s) / w̄``:
scale-free in the weights and in the graph size, the same for covisible counts and Jaccard
weights. On that scene β = 10 then gives Q ≈ 0.40 with 42 % of the weight inside, and
clusterings that still differ from draw to draw (29 % of the weight is inside in none of
six draws, against 50 % for Louvain); β = 1 gives Q ≈ 0.29 and β = 0.3 Q ≈ 0.17.
``gain_scale = paper`` is (16) as written; ``public-code`` is the code's
``β f (w_xy − K_x K_y / 2s)`` with ``f = (#clusters + #cluster edges) / (#nodes + #edges)``,
i.e. ``β f s ΔQ``, which was tuned with Jaccard weights in (0, 1].

Implementation. Drawing one pair from (16), merging and redrawing costs O(E) per merge. We
draw many merges per round instead, as the sequential draw would while the merged clusters
sit the round out: add independent Gumbel noise to each candidate's logit and sort the
candidates by it. By the Gumbel-max trick the first pair is a draw from (16), and the order
is that of successive draws without replacement (Gumbel-top-k). Walking the order and
accepting a pair when neither cluster has merged yet this round (a greedy matching, compiled
with numba) is the sequential process in which, after ``x ∪ y``, every pair touching ``x``
or ``y`` waits for the next round. Merging disjoint pairs leaves the other pairs' ΔQ
unchanged, so every accepted pair's ΔQ is exact. The matched clusters are contracted
(between-cluster weights summed, in O(E)) and the next round starts on the smaller graph.
Each round merges at least one pair and in practice nearly a perfect matching, so about
``log₂ Γ`` rounds suffice (8 rounds, 0.4 s for 13.7k cameras and 2M edges).

Options taken from the public STBA code (``Louvain::StochasticMerge``):

* ``local_softmax``: each cluster draws its own move from a softmax over joining each
  neighbouring candidate and staying where it is (logit 0, the gain of not moving), instead
  of the global draw (16). As in the code's local moves, many clusters may join the same
  one in a round: the drawn joins are applied in a random order with a union-find, each
  only if the joined cluster stays within Γ (the gains are those of the round's start).
* ``complementary``: before the draw, the pairs of nodes whose edge the previous clustering
  cut are merged first, heaviest edge first, each node at most once (a greedy matching of the
  cut edges, ``Louvain::Merge(initial_pairs)``). Those constraints are then surely sampled
  this iteration, so over two iterations every edge tends to be inside a cluster once.

All randomness comes from the ``numpy.random.Generator`` passed in.

>>> from sbax.clustering.graph import CameraGraph
>>> g = CameraGraph.from_edges(4, np.array([[0, 1], [2, 3], [1, 2]]), np.array([5.0, 5.0, 1.0]))
>>> labels = stochastic_graph_clustering(g, StochasticClusteringOptions(max_cluster_size=2),
...                                      np.random.default_rng(0))
>>> labels.tolist()
[0, 0, 1, 1]
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from sbax.clustering.graph import CameraGraph, resolve_max_cluster_size, sum_parallel_edges, validate_labels
from sbax.kernels.jit import njit

__all__ = ["GainScale", "ModularityType", "StochasticClusteringOptions", "stochastic_graph_clustering"]

logger = logging.getLogger(__name__)


class ModularityType(StrEnum):
    STBA = "stba"  # Newman–Girvan modularity (STBA Sec. 4.4)
    DEEPLM = "deeplm"  # weight inside clusters / total (DeepLM Sec. 3.4)


class GainScale(StrEnum):
    MEAN_EDGE = "mean-edge"  # logit β s ΔQ / w̄: ΔQ in units of the mean between-cluster edge
    PAPER = "paper"  # logit β ΔQ, Eq. 16 as written
    PUBLIC_CODE = "public-code"  # logit β f s ΔQ, the public STBA code


@dataclass(frozen=True, kw_only=True)
class StochasticClusteringOptions:
    """Controls :func:`stochastic_graph_clustering`. Γ = 100 and β = 10 are the STBA paper's
    (Sec. 5.1); ``gain_scale`` says what β multiplies (see the module docstring)."""

    max_cluster_size: int | None = 100  # Γ; None or 0 mean ∞
    beta: float = 10.0  # β of Eq. 16; larger is greedier (see gain_scale)
    modularity: ModularityType = ModularityType.STBA
    local_softmax: bool = False  # public code: per-cluster softmax instead of the global draw (16)
    num_clusters: int | None = None  # stop merging when this many clusters remain (DeepLM's blocks)
    gain_scale: GainScale = GainScale.MEAN_EDGE
    positive_gain_only: bool = False  # True: only merges with ΔQ > 0 (stop at a local modularity maximum)

    def __post_init__(self):
        for name, kind in (("modularity", ModularityType), ("gain_scale", GainScale)):
            value = getattr(self, name)
            if value not in set(kind):
                raise ValueError(f"{name} must be one of {[str(k) for k in kind]}, got {value!r}")
            object.__setattr__(self, name, kind(value))

    def validate(self) -> None:
        resolve_max_cluster_size(self.max_cluster_size, 0)
        if not (self.beta >= 0 and np.isfinite(self.beta)):
            raise ValueError(f"beta must be finite and >= 0, got {self.beta}")
        if self.num_clusters is not None and (int(self.num_clusters) != self.num_clusters or self.num_clusters < 1):
            raise ValueError(f"num_clusters must be a positive integer or None, got {self.num_clusters!r}")


@njit()
def _greedy_matching(a, b, order, num_nodes, max_pairs):  # pragma: no cover - compiled
    """Pairs ``order[t]`` (indices into a, b) accepted in order while both ends are free."""
    matched = np.zeros(num_nodes, np.bool_)
    out = np.empty(min(order.size, max(max_pairs, 0)), np.int64)
    count = 0
    for t in range(order.size):
        if count >= max_pairs:
            break
        e = order[t]
        x, y = a[e], b[e]
        if matched[x] or matched[y]:
            continue
        matched[x] = True
        matched[y] = True
        out[count] = e
        count += 1
    return out[:count]


@njit()
def _best_partner(src, key, stay_key):  # pragma: no cover - compiled
    """Per node, the directed edge of largest key if it beats the node's stay key, else -1."""
    best = np.full(stay_key.size, -1, np.int64)
    best_key = stay_key.copy()
    for e in range(src.size):
        x = src[e]
        if key[e] > best_key[x]:
            best_key[x] = key[e]
            best[x] = e
    return best


@njit()
def _join_proposals(px, py, size, gamma, max_joins):  # pragma: no cover - compiled
    """Applies the joins ``px[t] → py[t]`` in order with a union-find, skipping those that
    would exceed Γ; returns the root cluster of every cluster."""
    parent = np.arange(size.size)
    csize = size.copy()
    joins = 0
    for t in range(px.size):
        if joins >= max_joins:
            break
        a, b = px[t], py[t]
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a == b or csize[a] + csize[b] > gamma:
            continue
        parent[a] = b
        csize[b] += csize[a]
        joins += 1
    for i in range(parent.size):
        r = i
        while parent[r] != r:
            r = parent[r]
        parent[i] = r
    return parent


class _ClusterGraph:
    """The contracted graph of the current round: cluster sizes, strengths and edges."""

    def __init__(self, graph: CameraGraph):
        self.labels = np.arange(graph.num_nodes, dtype=np.int64)  # node -> cluster
        self.size = np.ones(graph.num_nodes, np.int64)
        self.strength = graph.strengths()
        self.u, self.v = graph.edges[:, 0].copy(), graph.edges[:, 1].copy()
        self.w = graph.weights.copy()

    @property
    def num_clusters(self) -> int:
        return int(self.size.size)

    def merge(self, root: np.ndarray) -> None:
        """Joins every cluster ``c`` into cluster ``root[c]`` (roots map to themselves) and
        contracts the graph."""
        k = self.num_clusters
        is_root = root == np.arange(k)
        mapping = (np.cumsum(is_root) - 1)[root]
        k_new = int(is_root.sum())
        self.labels = mapping[self.labels]
        self.size = np.bincount(mapping, self.size, k_new).astype(np.int64)
        self.strength = np.bincount(mapping, self.strength, k_new)
        self.u, self.v, self.w = sum_parallel_edges(mapping[self.u], mapping[self.v], self.w, k_new, sort=False)

    def merge_pairs(self, pa: np.ndarray, pb: np.ndarray) -> None:
        """Joins the disjoint cluster pairs ``(pa[t], pb[t])``."""
        root = np.arange(self.num_clusters)
        root[pb] = pa
        self.merge(root)


def _gain(cg: _ClusterGraph, s: float, modularity: ModularityType) -> np.ndarray:
    if modularity == ModularityType.DEEPLM:
        return cg.w / s
    return (cg.w - cg.strength[cg.u] * cg.strength[cg.v] / (2.0 * s)) / s


def _complementary_pairs(graph: CameraGraph, previous_labels: np.ndarray, gamma: int, max_pairs: int,
                         rng: np.random.Generator) -> np.ndarray:
    """Edges cut by ``previous_labels``, matched greedily heaviest first (ties at random)."""
    prev = validate_labels(previous_labels, graph.num_nodes)
    cut = np.flatnonzero(prev[graph.edges[:, 0]] != prev[graph.edges[:, 1]])
    if cut.size == 0 or gamma < 2 or max_pairs <= 0:
        return np.zeros(0, np.int64)
    order = cut[np.lexsort((rng.random(cut.size), -graph.weights[cut]))]
    return _greedy_matching(graph.edges[:, 0], graph.edges[:, 1], order, graph.num_nodes, max_pairs)


def stochastic_graph_clustering(graph: CameraGraph, options: StochasticClusteringOptions, rng: np.random.Generator, *,
                                previous_labels: np.ndarray | None = None, complementary: bool = False) -> np.ndarray:
    """Draws one clustering of ``graph``; returns labels [num_nodes] in 0..k-1.

    ``complementary=True`` with the ``previous_labels`` of the last clustering first merges
    the pairs of nodes whose edge that clustering cut (see the module docstring).
    """
    options.validate()
    n = graph.num_nodes
    gamma = resolve_max_cluster_size(options.max_cluster_size, n)
    target = options.num_clusters or 1
    s = graph.total_weight
    cg = _ClusterGraph(graph)
    if n == 0 or s == 0 or gamma == 1:
        return cg.labels

    if complementary and previous_labels is not None:
        pairs = _complementary_pairs(graph, previous_labels, gamma, n - target, rng)
        if pairs.size:
            cg.merge_pairs(graph.edges[pairs, 0], graph.edges[pairs, 1])

    base_size = n + graph.num_edges
    rounds = 0
    max_rounds = 4 * n + 16  # each round merges a pair except, rarely, a local-softmax round
    while rounds < max_rounds:
        k = cg.num_clusters
        max_pairs = k - target
        if max_pairs <= 0 or cg.w.size == 0:
            break
        dq = _gain(cg, s, options.modularity)
        fits = cg.size[cg.u] + cg.size[cg.v] <= gamma
        candidates = np.flatnonzero((dq > 0) & fits if options.positive_gain_only else fits)
        if candidates.size == 0:
            break
        rounds += 1
        if options.gain_scale == GainScale.MEAN_EDGE:
            scale = options.beta * s * cg.w.size / cg.w.sum()
        elif options.gain_scale == GainScale.PUBLIC_CODE:
            scale = options.beta * s * (k + cg.w.size) / base_size
        else:
            scale = options.beta
        logit = scale * dq[candidates]
        if not options.local_softmax:
            key = logit + rng.gumbel(size=candidates.size)
            accepted = _greedy_matching(cg.u, cg.v, candidates[np.argsort(-key)], k, max_pairs)
            if accepted.size:
                cg.merge_pairs(cg.u[accepted], cg.v[accepted])
        else:
            src = np.concatenate([cg.u[candidates], cg.v[candidates]])
            dst = np.concatenate([cg.v[candidates], cg.u[candidates]])
            key = np.concatenate([logit, logit]) + rng.gumbel(size=src.size)
            best = _best_partner(src, key, rng.gumbel(size=k))  # staying alone has logit 0
            proposer = np.flatnonzero(best >= 0)
            proposer = proposer[rng.permutation(proposer.size)]
            root = _join_proposals(proposer, dst[best[proposer]], cg.size, gamma, max_pairs)
            if np.any(root != np.arange(k)):
                cg.merge(root)
    logger.debug("SGC: %d nodes -> %d clusters in %d rounds", n, cg.num_clusters, rounds)
    return cg.labels
