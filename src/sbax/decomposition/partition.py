"""The variable graph and its partition into blocks and separators (DeepLM Sec. 3.3–3.4).

DeepLM's variable graph has one node per variable and an edge between two variables that
appear in a common residual. It is segmented into C clusters: the separators (label −1
here) and C − 1 blocks (labels 0…B−1), so that *no residual touches two different blocks*.
Then every block can be optimised in parallel with the separators fixed, and the separators
with the blocks fixed.

Which variables are clustered. We cluster one parameter group, the *cluster group*: for
bundle adjustment the cameras (the group that is not eliminated), for a problem with one
group that group. Its graph has the direct edges (two of its variables in one residual) and,
through the eliminated group (points in BA), the co-visibility edges weighted by the number
of shared points (:func:`~sbax.clustering.camera_graph`). Clustering is the seeded
stochastic clustering of :mod:`sbax.clustering.stochastic` with DeepLM's modularity (the
weight inside clusters), under a maximum block size or a number of blocks.

Separators, in three passes, all seeded (``SeparatorRule.POINTS``, the default):

1. the paper's rule on the cluster group: for every edge between two blocks (in a random
   order), when both ends are still in blocks, one end chosen at random moves to the
   separators;
2. every other variable (points in BA) joins the block of its clustered neighbours when they
   all lie in one block (separators ignored), and becomes a separator otherwise, or when it
   has no clustered neighbour in a block;
3. the paper's rule again over all residuals, for any pair of arguments still in two
   different blocks (residuals between two points, or three-argument residuals).

For BA this makes the points seen from two blocks the separators and keeps every camera in a
block. ``SeparatorRule.PAPER`` is the paper's rule on the whole variable graph instead: pass 2
gives every other variable the block of one of its clustered neighbours, drawn at random (one
incidence, so a block with more of its observations is likelier), and pass 3 then moves one
random end of every edge between two blocks — cameras as well as points — to the separators.
On BA's camera–point graph this covers the cut edges with their ends, and with the dense
co-visibility of real problems nearly every camera becomes a separator (Ladybug-49: 44 to 49
of 49 cameras; synthetic scenes of 300 cameras: 243 to 300), so the separator step holds 91 to
100 % of the residuals, the memory of the whole problem, and moves the cameras with almost
every point fixed while the block step moves the points: resection–intersection. With 2 blocks
it converged more slowly than the default on every problem measured; with 16 it converges well,
at that memory (docs/ddlm.md). Both rules
are tested against the invariant (no residual between two blocks).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbax.clustering import CameraGraph, camera_graph
from sbax.clustering.graph import sum_parallel_edges
from sbax.enums import SeparatorRule as SeparatorRule
from sbax.kernels.jit import njit

SEPARATOR = -1


@njit()
def _cut_pairs(labels, u, v, order, coin):  # pragma: no cover - compiled
    """The paper's rule: for each pair (in ``order``) whose ends lie in two blocks, move one end."""
    for k in range(order.shape[0]):
        e = order[k]
        a, b = u[e], v[e]
        la, lb = labels[a], labels[b]
        if la >= 0 and lb >= 0 and la != lb:
            if coin[k] < 0.5:
                labels[a] = -1
            else:
                labels[b] = -1


@njit()
def _any_cut(labels, u, v):  # pragma: no cover - compiled
    """True when some pair (u[k], v[k]) has its ends in two different blocks."""
    for k in range(u.shape[0]):
        la, lb = labels[u[k]], labels[v[k]]
        if la >= 0 and lb >= 0 and la != lb:
            return True
    return False


@njit()
def _attach(labels, cluster_var, other_var, out):  # pragma: no cover - compiled
    """Accumulates into ``out`` (−2: no clustered neighbour in a block yet) the label of each
    attached variable: the one block of its clustered neighbours, or −1 for two blocks."""
    for k in range(cluster_var.shape[0]):
        lab = labels[cluster_var[k]]
        if lab < 0:
            continue
        o = other_var[k]
        if out[o] == -2:
            out[o] = lab
        elif out[o] != lab:
            out[o] = -1


@njit()
def _attach_one(labels, cluster_var, other_var, order, out):  # pragma: no cover - compiled
    """Each attached variable still unlabelled (−2) takes the block of its clustered neighbour
    in the first of its incidences in ``order`` that lies in a block."""
    for k in range(order.shape[0]):
        e = order[k]
        lab = labels[cluster_var[e]]
        if lab < 0:
            continue
        o = other_var[e]
        if out[o] == -2:
            out[o] = lab


@dataclass(frozen=True)
class Partition:
    """Labels per parameter group: −1 separator, 0…num_blocks−1 a block."""

    labels: dict[str, np.ndarray]
    num_blocks: int

    def num_separators(self) -> int:
        return int(sum((lab == SEPARATOR).sum() for lab in self.labels.values()))

class VariableGraph:
    """The structure of a problem that the partition needs, built once (indices on the CPU).

    >>> import torch
    >>> from sbax.problem import Problem
    >>> from sbax.residuals import AutodiffResidual
    >>> p = Problem()
    >>> _ = p.add_parameter_group("x", torch.zeros(4, 1, dtype=torch.float64))
    >>> f = AutodiffResidual(lambda a, b: a - b, residual_dim=1, argument_dims=(1, 1))
    >>> _ = p.add_residual_group("chain", f, ["x", "x"], [torch.arange(3), torch.arange(1, 4)])
    >>> g = VariableGraph(p)
    >>> g.cluster_group, g.graph.num_edges
    ('x', 3)
    """

    def __init__(self, problem, cluster_group: str | None = None):
        groups = problem.parameter_groups
        if cluster_group is None:
            cluster_group = default_cluster_group(problem)
        if cluster_group not in groups:
            raise ValueError(f"cluster_group {cluster_group!r} is not a parameter group of the problem")
        self.cluster_group = cluster_group
        self.group_sizes = {name: g.num_blocks for name, g in groups.items()}
        self.offsets = {}
        total = 0
        for name, size in self.group_sizes.items():
            self.offsets[name] = total
            total += size
        self.num_variables = total
        # Global variable ids of every residual's arguments, per residual group: [q, k], int32 where
        # they fit (the decomposition's largest whole-problem array: 2 ids per BA observation).
        self.id_dtype = np.int32 if total < 2**31 - 1 else np.int64
        self.residual_vars = [
            np.stack([(rg.indices[j].cpu().numpy() + self.offsets[arg]).astype(self.id_dtype)
                      for j, arg in enumerate(rg.arguments)], 1)
            if rg.num_residuals else np.zeros((0, len(rg.arguments)), self.id_dtype)
            for rg in problem.residual_groups
        ]
        m = self.group_sizes[cluster_group]
        us, vs, ws = [], [], []
        direct_u, direct_v = [], []
        for rg in problem.residual_groups:
            cpos = [j for j, a in enumerate(rg.arguments) if a == cluster_group]
            opos = [j for j, a in enumerate(rg.arguments) if a != cluster_group]
            idx = [i.cpu().numpy() for i in rg.indices]
            for a in range(len(cpos)):
                for b in range(a + 1, len(cpos)):
                    lo = np.minimum(idx[cpos[a]], idx[cpos[b]])
                    hi = np.maximum(idx[cpos[a]], idx[cpos[b]])
                    keep = lo != hi
                    direct_u.append(lo[keep])
                    direct_v.append(hi[keep])
            for c in cpos:
                for o in opos:
                    arg = rg.arguments[o]
                    if arg == problem.eliminate and rg.num_residuals:
                        g = camera_graph(idx[c], idx[o], m)
                        us.append(g.edges[:, 0])
                        vs.append(g.edges[:, 1])
                        ws.append(g.weights)
        if direct_u:
            du, dv = np.concatenate(direct_u), np.concatenate(direct_v)
        else:
            du = dv = np.zeros(0, np.int64)
        self.direct_pairs = np.stack([du, dv], 1) if du.size else np.zeros((0, 2), np.int64)
        us.append(du)
        vs.append(dv)
        ws.append(np.ones(du.size))
        u, v, w = np.concatenate(us), np.concatenate(vs), np.concatenate(ws)
        if u.size:
            u, v, w = sum_parallel_edges(u.astype(np.int64), v.astype(np.int64), w.astype(np.float64), m)
            self.graph = CameraGraph(m, np.stack([u, v], 1), w)
        else:
            self.graph = CameraGraph(m, np.zeros((0, 2), np.int64), np.zeros(0))
        # (clustered, other) argument positions per residual group: the incidences of pass 2, read
        # from residual_vars when needed rather than stored twice.
        self.incidence_positions = [
            [(c, o) for c in range(len(rg.arguments)) if rg.arguments[c] == cluster_group
             for o in range(len(rg.arguments)) if rg.arguments[o] != cluster_group]
            for rg in problem.residual_groups
        ]

    def partition(self, cluster_labels: np.ndarray, rng: np.random.Generator,
                  rule: SeparatorRule = SeparatorRule.POINTS) -> Partition:
        """Blocks from the cluster group's labels (0…B−1), separators by the three passes above."""
        rule = SeparatorRule(rule)
        cluster_labels = np.asarray(cluster_labels, dtype=np.int64)
        m = self.group_sizes[self.cluster_group]
        if cluster_labels.shape != (m,):
            raise ValueError(f"cluster_labels must be [{m}], got {cluster_labels.shape}")
        num_blocks = int(cluster_labels.max()) + 1 if m else 0
        labels = np.full(self.num_variables, SEPARATOR, np.int64)
        off = self.offsets[self.cluster_group]
        cl = cluster_labels.copy()
        d = self.direct_pairs
        if d.shape[0]:
            _cut_pairs(cl, d[:, 0], d[:, 1], rng.permutation(d.shape[0]), rng.random(d.shape[0]))
        labels[off:off + m] = cl
        attached = np.full(self.num_variables, -2, np.int64)
        for rv, positions in zip(self.residual_vars, self.incidence_positions):
            for c, o in positions:
                if rule == SeparatorRule.PAPER:
                    _attach_one(cl, rv[:, c] - off, rv[:, o], rng.permutation(rv.shape[0]), attached)
                else:
                    _attach(cl, rv[:, c] - off, rv[:, o], attached)
        attached[attached == -2] = SEPARATOR
        is_other = np.ones(self.num_variables, bool)
        is_other[off:off + m] = False
        labels[is_other] = attached[is_other]
        # Pass 3 draws an order and coins for every residual (sequential-3000: 60 ms); with the default
        # rule on BA no pair is left to cut, and as the generator is not used after this pass, skipping
        # the draws when nothing is cut gives the same partition.
        pairs = [(rv[:, a], rv[:, b]) for rv in self.residual_vars
                 for a in range(rv.shape[1]) for b in range(a + 1, rv.shape[1])]
        if any(_any_cut(labels, u, v) for u, v in pairs):
            for u, v in pairs:
                q = u.shape[0]
                _cut_pairs(labels, u, v, rng.permutation(q), rng.random(q))
        out = {name: labels[o:o + self.group_sizes[name]].copy() for name, o in self.offsets.items()}
        return Partition(out, num_blocks)

    def residual_blocks(self, partition: Partition) -> list[np.ndarray]:
        """Per residual group, the block each residual belongs to (−1: it touches only separators)."""
        flat = np.concatenate([partition.labels[name] for name in self.offsets]).astype(np.int32)  # labels < blocks
        out = []
        for rv in self.residual_vars:
            block = np.full(rv.shape[0], SEPARATOR, np.int32)
            for j in range(rv.shape[1]):  # one argument at a time: no [q, k] temporary
                np.maximum(block, flat[rv[:, j]], out=block)
            out.append(block)
        return out


def default_cluster_group(problem) -> str:
    """The cameras in BA (the largest group that is not eliminated); the only group otherwise."""
    names = [n for n in problem.parameter_groups if n != problem.eliminate]
    if not names:
        raise ValueError("the problem has no parameter group to cluster")
    return max(names, key=lambda n: problem.parameter_groups[n].num_blocks)


def check_partition(graph: VariableGraph, partition: Partition) -> int:
    """Number of residuals that touch two different blocks (0 for a valid partition)."""
    flat = np.concatenate([partition.labels[name] for name in graph.offsets])
    bad = 0
    for rv in graph.residual_vars:
        lab = flat[rv]
        hi = lab.max(1)
        lo = np.where(lab >= 0, lab, hi[:, None]).min(1)
        bad += int(((hi >= 0) & (lo != hi)).sum())
    return bad
