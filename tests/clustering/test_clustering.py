"""Camera graph, stochastic graph clustering and the baselines of STBA Appendix B."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from sbax.clustering import (
    CameraGraph,
    Clusterer,
    ClusteringOptions,
    ClusteringType,
    FixedClustering,
    StochasticClusteringOptions,
    camera_graph,
    clustering_stats,
    contract,
    kmeans_clustering,
    louvain_clustering,
    modularity,
    normalized_cut_clustering,
    one_cluster,
    singleton_clustering,
    stochastic_graph_clustering,
)

# --------------------------------------------------------------------------------------------
# Fixtures and references


def planted_partition(num_communities=4, size=30, p_in=0.5, p_out=0.02, seed=0):
    """Dense inside communities, sparse across. As in camera graphs (many common points inside
    a community, few across), inside edges are heavier: weight 1 + Poisson(6) inside and
    1 + Poisson(1) across. (Bottom-up merging sees only edge weights on its first round, so
    with weights unrelated to the communities it misplaces a few low-degree nodes.) Returns
    the graph, the true labels and camera centres (community centre + small noise)."""
    rng = np.random.default_rng(seed)
    n = num_communities * size
    truth = np.repeat(np.arange(num_communities), size)
    i, j = np.triu_indices(n, k=1)
    inside = truth[i] == truth[j]
    keep = rng.random(i.size) < np.where(inside, p_in, p_out)
    weights = 1.0 + rng.poisson(np.where(inside[keep], 6.0, 1.0))
    graph = CameraGraph.from_edges(n, np.stack([i[keep], j[keep]], axis=1), weights)
    centres = 20.0 * rng.standard_normal((num_communities, 3))[truth] + rng.standard_normal((n, 3))
    return graph, truth, centres


def adjusted_rand(a: np.ndarray, b: np.ndarray) -> float:
    ai = np.unique(a, return_inverse=True)[1]
    bi = np.unique(b, return_inverse=True)[1]
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1.0)

    def pairs(x):
        return (x * (x - 1) / 2).sum()

    sum_ij, sa, sb, total = pairs(table), pairs(table.sum(1)), pairs(table.sum(0)), a.size * (a.size - 1) / 2
    expected = sa * sb / total
    return float((sum_ij - expected) / ((sa + sb) / 2 - expected))


def assert_partition(labels: np.ndarray, num_nodes: int, gamma: int | None = None):
    assert labels.shape == (num_nodes,)
    assert labels.dtype == np.int64
    k = int(labels.max()) + 1
    assert np.array_equal(np.unique(labels), np.arange(k)), "labels must be exactly 0..k-1"
    if gamma is not None:
        assert np.bincount(labels).max() <= gamma


def brute_gains(graph: CameraGraph, labels: np.ndarray) -> np.ndarray:
    """ΔQ (STBA) of merging each pair of adjacent clusters, from a dense modularity."""
    cluster_graph, _, _ = contract(graph, labels)
    base = modularity(graph, labels)
    gains = []
    for a, b in cluster_graph.edges:
        merged = np.where(labels == b, a, labels)
        gains.append(modularity(graph, np.unique(merged, return_inverse=True)[1]) - base)
    return np.array(gains)


GRAPH, TRUTH, CENTRES = planted_partition()
SGC = StochasticClusteringOptions()


def run_method(method: str, gamma, seed: int = 0, graph=GRAPH, centres=CENTRES) -> np.ndarray:
    rng = np.random.default_rng(seed)
    opts = dataclasses.replace(SGC, max_cluster_size=gamma)
    if method == "sgc":
        return stochastic_graph_clustering(graph, opts, rng)
    if method == "sgc-local":
        return stochastic_graph_clustering(graph, dataclasses.replace(opts, local_softmax=True), rng)
    if method == "sgc-deeplm":
        return stochastic_graph_clustering(graph, dataclasses.replace(opts, modularity="deeplm"), rng)
    if method == "sgc-paper":
        return stochastic_graph_clustering(graph, dataclasses.replace(opts, gain_scale="paper"), rng)
    if method == "sgc-public":
        return stochastic_graph_clustering(graph, dataclasses.replace(opts, gain_scale="public-code"), rng)
    if method == "sgc-complementary":
        previous = stochastic_graph_clustering(graph, opts, rng)
        return stochastic_graph_clustering(graph, opts, rng, previous_labels=previous, complementary=True)
    if method == "louvain":
        return louvain_clustering(graph, gamma)
    if method == "kmeans":
        return kmeans_clustering(centres, gamma, rng)
    if method == "ncut":
        return normalized_cut_clustering(graph, gamma, rng)
    raise AssertionError(method)


METHODS = ["sgc", "sgc-local", "sgc-deeplm", "sgc-paper", "sgc-public", "sgc-complementary", "louvain", "kmeans",
           "ncut"]

# --------------------------------------------------------------------------------------------
# The camera graph


def test_camera_graph_matches_brute_force_count():
    rng = np.random.default_rng(3)
    num_cameras, num_points = 9, 40
    cam = rng.integers(0, num_cameras, 150)
    pt = rng.integers(0, num_points, 150)
    cam, pt = np.concatenate([cam, cam[:10]]), np.concatenate([pt, pt[:10]])  # repeated observations
    seen = [set(pt[cam == c].tolist()) for c in range(num_cameras)]
    expected = {(i, j): len(seen[i] & seen[j]) for i, j in itertools.combinations(range(num_cameras), 2)
                if seen[i] & seen[j]}
    g = camera_graph(cam, pt, num_cameras)
    assert g.edges.dtype == np.int64 and g.weights.dtype == np.float64
    assert np.all(g.edges[:, 0] < g.edges[:, 1])
    assert {tuple(e): w for e, w in zip(g.edges.tolist(), g.weights.tolist())} == expected

    jac = camera_graph(cam, pt, num_cameras, weighting="jaccard")
    assert np.array_equal(jac.edges, g.edges)
    assert np.all((jac.weights > 0) & (jac.weights <= 1))
    for (i, j), w in zip(jac.edges.tolist(), jac.weights.tolist()):
        assert w == pytest.approx(len(seen[i] & seen[j]) / len(seen[i] | seen[j]))


def test_camera_graph_equals_sparse_product():
    rng = np.random.default_rng(4)
    num_cameras, num_points, q = 60, 2000, 9000
    cam, pt = rng.integers(0, num_cameras, q), rng.integers(0, num_points, q)
    m = sp.csr_matrix((np.ones(q), (cam, pt)), shape=(num_cameras, num_points))
    m.data[:] = 1.0
    ref = sp.triu(m @ m.T, k=1).tocoo()
    order = np.lexsort((ref.col, ref.row))
    g = camera_graph(cam, pt, num_cameras + 3)  # three isolated cameras at the end
    assert g.num_nodes == num_cameras + 3
    assert np.array_equal(g.edges, np.stack([ref.row[order], ref.col[order]], axis=1))
    assert np.array_equal(g.weights, ref.data[order])
    assert np.all(g.strengths()[num_cameras:] == 0)


def test_camera_graph_rejects_bad_input():
    with pytest.raises(ValueError, match="same length"):
        camera_graph(np.array([0, 1]), np.array([0]), 2)
    with pytest.raises(ValueError, match="camera_index"):
        camera_graph(np.array([0, 5]), np.array([0, 0]), 2)
    with pytest.raises(ValueError, match="weighting"):
        camera_graph(np.array([0, 1]), np.array([0, 0]), 2, weighting="cosine")
    empty = camera_graph(np.zeros(0, np.int64), np.zeros(0, np.int64), 4)
    assert empty.num_nodes == 4 and empty.num_edges == 0


def test_graph_canonicalisation_and_validation():
    g = CameraGraph.from_edges(4, np.array([[2, 1], [1, 2], [0, 3], [3, 3]]), np.array([1.0, 2.0, 0.5, 9.0]))
    assert g.edges.tolist() == [[0, 3], [1, 2]] and g.weights.tolist() == [0.5, 3.0]
    with pytest.raises(ValueError, match="i < j"):
        CameraGraph(3, np.array([[1, 0]]), np.array([1.0]))
    with pytest.raises(ValueError, match="weights"):
        CameraGraph(3, np.array([[0, 1]]), np.array([-1.0]))


def test_modularity_matches_dense_definition():
    a = GRAPH.adjacency().toarray()
    k = a.sum(1)
    s2 = a.sum()  # 2s
    labels = np.random.default_rng(0).integers(0, 5, GRAPH.num_nodes)
    same = labels[:, None] == labels[None, :]
    q = ((a - np.outer(k, k) / s2) * same).sum() / s2
    assert modularity(GRAPH, labels) == pytest.approx(q)
    assert modularity(GRAPH, labels, kind="deeplm") == pytest.approx((a * same).sum() / s2)


# --------------------------------------------------------------------------------------------
# Every method: a valid partition within Γ


@pytest.mark.parametrize("gamma", [1, 5, 25])
@pytest.mark.parametrize("method", METHODS)
def test_partition_within_max_cluster_size(method, gamma):
    labels = run_method(method, gamma)
    assert_partition(labels, GRAPH.num_nodes, gamma)
    if gamma == 1:
        assert np.array_equal(labels, np.arange(GRAPH.num_nodes))


def test_extremes():
    assert np.array_equal(singleton_clustering(5), np.arange(5))
    assert np.array_equal(one_cluster(5), np.zeros(5))
    assert_partition(one_cluster(7), 7)


@pytest.mark.parametrize("local", [False, True])
def test_unbounded_sgc_merges_until_no_positive_gain(local):
    opts = StochasticClusteringOptions(max_cluster_size=None, local_softmax=local, positive_gain_only=True)
    labels = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(1))
    assert_partition(labels, GRAPH.num_nodes)
    assert labels.max() + 1 < GRAPH.num_nodes
    gains = brute_gains(GRAPH, labels)
    assert np.all(gains <= 1e-12), f"a merge with ΔQ = {gains.max():.3g} > 0 was left"


def test_sgc_merges_until_no_neighbouring_pair_fits_in_gamma():
    """The paper's only stopping rule is the size (Sec. 4.4; Eq. 16 gives negative gains a positive
    probability): every pair of neighbouring clusters left would exceed Γ together."""
    for gamma in (5, 30, 200):
        labels = stochastic_graph_clustering(GRAPH, StochasticClusteringOptions(max_cluster_size=gamma),
                                             np.random.default_rng(2))
        assert_partition(labels, GRAPH.num_nodes, gamma)
        sizes = np.bincount(labels)
        u, v = labels[GRAPH.edges[:, 0]], labels[GRAPH.edges[:, 1]]
        cut = u != v
        assert np.all(sizes[u[cut]] + sizes[v[cut]] > gamma)
    assert np.all(stochastic_graph_clustering(GRAPH, StochasticClusteringOptions(max_cluster_size=None),
                                              np.random.default_rng(0)) == 0)
    local = stochastic_graph_clustering(GRAPH,
                                        StochasticClusteringOptions(max_cluster_size=None, positive_gain_only=True),
                                        np.random.default_rng(0))
    assert local.max() + 1 >= 4  # Louvain's stop keeps the planted communities apart


def test_unbounded_deeplm_merges_a_connected_graph_into_one_cluster():
    opts = StochasticClusteringOptions(max_cluster_size=0, modularity="deeplm")
    labels = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(0))
    assert np.all(labels == 0)


def test_num_clusters_stops_merging():
    opts = StochasticClusteringOptions(max_cluster_size=None, modularity="deeplm", num_clusters=6)
    for local in (False, True):
        labels = stochastic_graph_clustering(GRAPH, dataclasses.replace(opts, local_softmax=local),
                                             np.random.default_rng(0))
        assert labels.max() + 1 == 6
    labels = stochastic_graph_clustering(GRAPH, StochasticClusteringOptions(num_clusters=10), np.random.default_rng(0))
    assert labels.max() + 1 >= 10


@pytest.mark.parametrize("beta", [10.0, 100.0])
@pytest.mark.parametrize("local", [False, True])
def test_sgc_recovers_planted_communities(local, beta):
    opts = StochasticClusteringOptions(max_cluster_size=None, beta=beta, local_softmax=local, positive_gain_only=True)
    for seed in range(3):
        labels = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(seed))
        assert adjusted_rand(labels, TRUTH) >= 0.9


def test_sgc_is_seeded():
    opts = StochasticClusteringOptions(max_cluster_size=10)
    a = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(7))
    b = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(7))
    c = stochastic_graph_clustering(GRAPH, opts, np.random.default_rng(8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_complementary_clustering_binds_cut_edges():
    """With singletons before, every edge was cut: the heaviest one is bound first."""
    g = CameraGraph.from_edges(6, np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]]),
                               np.array([1.0, 2.0, 9.0, 2.0, 1.0]))
    opts = StochasticClusteringOptions(max_cluster_size=2)
    for seed in range(5):
        labels = stochastic_graph_clustering(g, opts, np.random.default_rng(seed),
                                             previous_labels=np.arange(6), complementary=True)
        assert labels[2] == labels[3]
        assert_partition(labels, 6, 2)
    # The pairs a clustering cut are inside the next complementary one.
    previous = np.array([0, 0, 1, 1, 2, 2])  # cuts (1, 2) and (3, 4)
    labels = stochastic_graph_clustering(g, opts, np.random.default_rng(0), previous_labels=previous,
                                         complementary=True)
    assert labels[1] == labels[2] and labels[3] == labels[4]


def test_sgc_handles_degenerate_graphs():
    opts = StochasticClusteringOptions()
    rng = np.random.default_rng(0)
    no_edges = CameraGraph(5, np.zeros((0, 2), np.int64), np.zeros(0))
    assert np.array_equal(stochastic_graph_clustering(no_edges, opts, rng), np.arange(5))
    assert stochastic_graph_clustering(CameraGraph(0, np.zeros((0, 2), np.int64), np.zeros(0)), opts, rng).size == 0
    # two components: clusters never straddle them
    g = CameraGraph.from_edges(6, np.array([[0, 1], [1, 2], [3, 4], [4, 5]]))
    labels = stochastic_graph_clustering(g, dataclasses.replace(opts, max_cluster_size=None, modularity="deeplm"), rng)
    assert labels.tolist() == [0, 0, 0, 1, 1, 1]


def test_options_validation_names_the_field():
    with pytest.raises(ValueError, match="beta"):
        StochasticClusteringOptions(beta=-1.0).validate()
    with pytest.raises(ValueError, match="max_cluster_size"):
        StochasticClusteringOptions(max_cluster_size=-3).validate()
    with pytest.raises(ValueError, match="num_clusters"):
        StochasticClusteringOptions(num_clusters=0).validate()
    with pytest.raises(ValueError, match="modularity"):
        StochasticClusteringOptions(modularity="newman")
    with pytest.raises(ValueError, match="gain_scale"):
        StochasticClusteringOptions(gain_scale="huge")


# --------------------------------------------------------------------------------------------
# Baselines


def test_louvain_is_deterministic_and_finds_the_communities():
    a = louvain_clustering(GRAPH, None)
    assert np.array_equal(a, louvain_clustering(GRAPH, None))
    assert adjusted_rand(a, TRUTH) >= 0.9
    assert np.all(brute_gains(GRAPH, a) <= 1e-12)
    capped = louvain_clustering(GRAPH, 12)
    assert np.array_equal(capped, louvain_clustering(GRAPH, 12))
    assert np.bincount(capped).max() <= 12


def test_kmeans_respects_gamma_and_cluster_count():
    for gamma in (7, 30, 1000):
        labels = kmeans_clustering(CENTRES, gamma, np.random.default_rng(0))
        assert_partition(labels, CENTRES.shape[0], gamma)
    labels = kmeans_clustering(CENTRES, None, np.random.default_rng(0), num_clusters=4)
    assert labels.max() + 1 <= 4
    one = kmeans_clustering(CENTRES, None, np.random.default_rng(0))
    assert np.all(one == 0)
    a = kmeans_clustering(CENTRES, 10, np.random.default_rng(1))
    assert np.array_equal(a, kmeans_clustering(CENTRES, 10, np.random.default_rng(1)))


def test_ncut_respects_gamma_on_awkward_graphs():
    rng = np.random.default_rng(0)
    for gamma in (2, 7, 40):
        labels = normalized_cut_clustering(GRAPH, gamma, rng)
        assert_partition(labels, GRAPH.num_nodes, gamma)
        labels = normalized_cut_clustering(GRAPH, gamma, rng, randomize=False)
        assert_partition(labels, GRAPH.num_nodes, gamma)
    empty = CameraGraph(5, np.zeros((0, 2), np.int64), np.zeros(0))
    assert_partition(normalized_cut_clustering(empty, 2, rng), 5, 2)
    pair = CameraGraph.from_edges(2, np.array([[0, 1]]))
    assert_partition(normalized_cut_clustering(pair, 1, rng), 2, 1)
    big, _, _ = planted_partition(num_communities=3, size=200, p_in=0.1, p_out=0.002, seed=2)  # eigsh path
    labels = normalized_cut_clustering(big, 150, rng, randomize=False)
    assert_partition(labels, big.num_nodes, 150)
    labels = normalized_cut_clustering(GRAPH, 30, rng, randomize=False)
    assert adjusted_rand(labels, TRUTH) >= 0.9


def test_fixed_clustering():
    fixed = FixedClustering(np.array([3, 3, 7, 9]))
    assert fixed.next(0).tolist() == [0, 0, 1, 2]
    assert fixed.next(5) is fixed.next(0)
    with pytest.raises(ValueError):
        fixed.next(0)[0] = 1


# --------------------------------------------------------------------------------------------
# The per-iteration Clusterer


def test_clusterer_draws_per_iteration():
    options = ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10))
    clusterer = Clusterer(options, GRAPH, seed=3)
    first = clusterer.next(0)
    assert clusterer.next(0) is first  # the same iteration asked twice
    second = clusterer.next(1)
    assert not np.array_equal(first, second)
    again = Clusterer(options, GRAPH, seed=3)
    assert np.array_equal(again.next(1), second)  # depends on (seed, iteration) only


@pytest.mark.parametrize("kind", ["fixed", "louvain"])
def test_clusterer_fixed_methods_return_one_clustering(kind):
    options = ClusteringOptions(clustering_type=kind, stochastic=StochasticClusteringOptions(max_cluster_size=10))
    clusterer = Clusterer(options, GRAPH, seed=0)
    labels = clusterer.next(0)
    assert_partition(labels, GRAPH.num_nodes, 10)
    assert np.array_equal(clusterer.next(1), labels) and np.array_equal(clusterer.next(9), labels)
    assert not clusterer.is_stochastic


@pytest.mark.parametrize("kind", ["kmeans", "ncut"])
def test_clusterer_stochastic_baselines(kind):
    options = ClusteringOptions(clustering_type=kind, stochastic=StochasticClusteringOptions(max_cluster_size=10))
    clusterer = Clusterer(options, GRAPH, CENTRES, seed=0)
    a, b = clusterer.next(0), clusterer.next(1)
    assert_partition(a, GRAPH.num_nodes, 10)
    assert_partition(b, GRAPH.num_nodes, 10)
    assert clusterer.is_stochastic


def test_clusterer_complementary_and_errors():
    options = ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=8), complementary=True)
    clusterer = Clusterer(options, GRAPH, seed=0)
    for t in range(3):
        assert_partition(clusterer.next(t), GRAPH.num_nodes, 8)
    with pytest.raises(ValueError, match="centres"):
        Clusterer(ClusteringOptions(clustering_type=ClusteringType.KMEANS), GRAPH)
    with pytest.raises(ValueError, match="graph"):
        Clusterer(ClusteringOptions(), None)
    with pytest.raises(ValueError, match="iteration"):
        Clusterer(ClusteringOptions(), GRAPH).next(-1)


# --------------------------------------------------------------------------------------------
# Speed smoke test (not timed: speed targets live in the benchmark suite)


def test_sgc_runs_on_a_few_thousand_cameras():
    rng = np.random.default_rng(0)
    n = 3000
    centre = rng.integers(0, n, 30 * n)
    other = np.clip(centre + rng.integers(-25, 26, centre.size), 0, n - 1)
    g = CameraGraph.from_edges(n, np.stack([centre, other], axis=1))
    for local in (False, True):
        labels = stochastic_graph_clustering(g, StochasticClusteringOptions(local_softmax=local),
                                             np.random.default_rng(1))
        assert_partition(labels, n, 100)
        stats = clustering_stats(g, labels)
        assert stats.num_clusters < n and 0 <= stats.cut_weight_fraction < 1
