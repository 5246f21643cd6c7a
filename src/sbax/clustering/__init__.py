"""Camera (or variable) graph clustering for STBA and DeepLM-style domain decomposition.

:func:`camera_graph` builds the co-visibility graph; :func:`stochastic_graph_clustering` is
the seeded SGC of STBA Sec. 4.4 (and DeepLM Sec. 3.4); :mod:`sbax.clustering.baselines`
holds the clusterings of STBA's Appendix B. A :class:`Clusterer` is what a solver's loop
calls once per iteration: a new clustering each call for the stochastic methods
(``stochastic``, ``kmeans``, ``ncut``), the same one every call for ``fixed`` (one SGC draw)
and ``louvain`` (NSGC).

Iteration ``t`` draws from the Generator seeded with ``[seed, t]``, so a clustering depends
only on the seed and the iteration number, not on how often the loop asked before; asking
twice for the same iteration returns the same labels. (With ``complementary=True`` it also
depends on the previous clustering returned.)

>>> import numpy as np
>>> g = CameraGraph.from_edges(4, np.array([[0, 1], [2, 3], [1, 2]]), np.array([5.0, 5.0, 1.0]))
>>> clusterer = Clusterer(ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=2)), g, seed=0)
>>> clusterer.next(0).tolist()
[0, 0, 1, 1]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbax.clustering.baselines import (
    FixedClustering,
    kmeans_clustering,
    louvain_clustering,
    normalized_cut_clustering,
    one_cluster,
    singleton_clustering,
)
from sbax.clustering.graph import (
    CameraGraph,
    ClusteringStats,
    EdgeWeighting,
    camera_graph,
    clustering_stats,
    contract,
    modularity,
)
from sbax.clustering.stochastic import (
    GainScale,
    ModularityType,
    StochasticClusteringOptions,
    stochastic_graph_clustering,
)
from sbax.enums import ClusteringType as ClusteringType

__all__ = [
    "CameraGraph",
    "Clusterer",
    "ClusteringOptions",
    "ClusteringStats",
    "ClusteringType",
    "EdgeWeighting",
    "FixedClustering",
    "GainScale",
    "ModularityType",
    "StochasticClusteringOptions",
    "camera_graph",
    "clustering_stats",
    "contract",
    "kmeans_clustering",
    "louvain_clustering",
    "modularity",
    "normalized_cut_clustering",
    "one_cluster",
    "singleton_clustering",
    "stochastic_graph_clustering",
]


_STOCHASTIC_TYPES = (ClusteringType.STOCHASTIC, ClusteringType.KMEANS, ClusteringType.NCUT)


@dataclass(frozen=True, kw_only=True)
class ClusteringOptions:
    """Which clustering a solver draws each iteration. Γ (``max_cluster_size``) and the
    cluster count (``num_clusters``) are those of ``stochastic`` and apply to every method."""

    clustering_type: ClusteringType = ClusteringType.STOCHASTIC
    stochastic: StochasticClusteringOptions = StochasticClusteringOptions()
    complementary: bool = False  # public STBA code: first merge the pairs the last clustering cut
    edge_weighting: EdgeWeighting = EdgeWeighting.COVISIBLE  # jaccard: the public STBA code's weights
    kmeans_max_num_iterations: int = 50

    def __post_init__(self):
        object.__setattr__(self, "clustering_type", ClusteringType(self.clustering_type))
        if self.edge_weighting not in set(EdgeWeighting):
            raise ValueError(f"edge_weighting must be one of {[str(w) for w in EdgeWeighting]}, got {self.edge_weighting!r}")
        object.__setattr__(self, "edge_weighting", EdgeWeighting(self.edge_weighting))

    @property
    def max_cluster_size(self) -> int | None:
        return self.stochastic.max_cluster_size

    @property
    def num_clusters(self) -> int | None:
        return self.stochastic.num_clusters

    def validate(self) -> None:
        self.stochastic.validate()
        if self.kmeans_max_num_iterations < 1:
            raise ValueError(f"kmeans_max_num_iterations must be >= 1, got {self.kmeans_max_num_iterations}")


class Clusterer:
    """Draws the clustering of each solver iteration: ``next(iteration) -> labels [m]``.

    ``graph`` is needed by every method but ``kmeans``, ``centres [m, 3]`` (camera centres) by
    ``kmeans`` only.
    """

    def __init__(self, options: ClusteringOptions, graph: CameraGraph | None = None,
                 centres: np.ndarray | None = None, *, seed: int = 0):
        options.validate()
        kind = options.clustering_type
        if kind == ClusteringType.KMEANS:
            if centres is None:
                raise ValueError("centres are required for clustering_type=kmeans")
            centres = np.asarray(centres, dtype=np.float64)
            if graph is not None and centres.shape[0] != graph.num_nodes:
                raise ValueError(f"centres has {centres.shape[0]} rows but the graph {graph.num_nodes} nodes")
        elif graph is None:
            raise ValueError(f"a graph is required for clustering_type={kind}")
        if int(seed) != seed:
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.options = options
        self.graph = graph
        self.centres = centres
        self.seed = int(seed)
        self.num_nodes = graph.num_nodes if graph is not None else centres.shape[0]
        self._labels: np.ndarray | None = None
        self._iteration: int | None = None

    @property
    def labels(self) -> np.ndarray | None:
        """The clustering returned last (None before the first call)."""
        return self._labels

    @property
    def is_stochastic(self) -> bool:
        return self.options.clustering_type in _STOCHASTIC_TYPES

    def state_dict(self) -> dict:
        """The memory across iterations (the clustering returned last and its iteration), for a
        checkpoint; the draws themselves depend only on the seed and the iteration number."""
        labels = None if self._labels is None else self._labels.tolist()
        return {"labels": labels, "iteration": self._iteration}

    def load_state_dict(self, state: dict) -> None:
        labels = state.get("labels")
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int64)
            if labels.shape != (self.num_nodes,):
                raise ValueError(f"the saved clustering has {labels.shape[0]} labels, the graph {self.num_nodes} nodes")
            labels.setflags(write=False)
        self._labels, self._iteration = labels, state.get("iteration")

    def rng(self, iteration: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, iteration])

    def next(self, iteration: int) -> np.ndarray:
        """Labels [m] in 0..k-1 for this iteration (``iteration >= 0``)."""
        if iteration < 0:
            raise ValueError(f"iteration must be >= 0, got {iteration}")
        if self._labels is not None and (iteration == self._iteration or not self.is_stochastic):
            return self._labels
        labels = self._draw(iteration)
        labels.setflags(write=False)
        self._labels, self._iteration = labels, iteration
        return labels

    def _draw(self, iteration: int) -> np.ndarray:
        o, kind = self.options, self.options.clustering_type
        if kind == ClusteringType.STOCHASTIC:
            return stochastic_graph_clustering(self.graph, o.stochastic, self.rng(iteration),
                                               previous_labels=self._labels, complementary=o.complementary)
        if kind == ClusteringType.FIXED:
            return stochastic_graph_clustering(self.graph, o.stochastic, np.random.default_rng([self.seed]))
        if kind == ClusteringType.LOUVAIN:
            return louvain_clustering(self.graph, o.max_cluster_size)
        if kind == ClusteringType.KMEANS:
            return kmeans_clustering(self.centres, o.max_cluster_size, self.rng(iteration),
                                     num_clusters=o.num_clusters, max_num_iterations=o.kmeans_max_num_iterations)
        return normalized_cut_clustering(self.graph, o.max_cluster_size, self.rng(iteration))
