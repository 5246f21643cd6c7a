"""Distributed STBA: the observations sharded over Ray actors, the trust-region loop on the driver.

The cameras are split once into S shards by a coarse partition of the camera graph
(:func:`camera_partition`: seeded SGC down to S clusters, packed by observation count), and
every observation goes to the shard of its camera. Shard s holds its observations, the
cameras it owns and a local numbering of the points it sees; points seen from several shards
appear in each. At a linearisation point x every shard evaluates its residuals r_s and
Jacobian blocks W_s (cameras) and V_s (points), keeps them, and returns only sums:

    F_s = ½ Σ ρ(‖r‖²),   g_c,s = W_sᵀ r_s,   diag(W_sᵀW_s),
    g_p,s = V_sᵀ r_s,   diag(V_sᵀV_s),   C_p,s = Σ_{i ∈ s, p(i) = p} V_iᵀ V_i   (one 3 × 3 per point).

A camera belongs to one shard, so its pieces are complete there; the point pieces are added
up across shards on the driver (g_p = Σ_s g_p,s, C_p = Σ_s C_p,s, ...). No process ever holds
the whole Jacobian: the driver holds vectors and 3 × 3 point blocks, each shard its own rows.

The STBA step (:mod:`sbax.linear_solvers.cluster_schur`) needs each cluster's reduced camera
system S'_i = B_i − E'_i C'⁻¹ E'_iᵀ, and a virtual point (a point's observations inside one
cluster) needs only its own observations plus its physical point's damping d_p, diag(C_p) and
gradient g_p. The clusterings are therefore drawn so that no cluster crosses a shard (the
clustering of the iteration intersected with the shard partition, :class:`PartitionedClusterer`);
each shard then forms and solves its own clusters' systems (``ClusterSchurSolver.camera_step``,
the batched dense Cholesky), which spreads the cluster solves over the workers, and returns its
cameras' step Δc_s and z_p,s = Σ_{i ∈ s} V_iᵀ W_i Δc. The driver completes the point step of the
unsplit system (STBA Eq. 15),

    Δp = −(C_p + diag(d_p))⁻¹ (g_p + Σ_s z_p,s),

and the model decrease the loop judges the step by is a sum over shards as well (the full
Gauss–Newton model −Σ_s (r_s + ½ J_s Δ)ᵀ J_s Δ, or the split model's terms). The
trust-region loop (:class:`~sbax.minimizers.TrustRegionMinimizer`) is the unchanged one: it
sees a :class:`ShardedEvaluator` and a :class:`ShardedClusterSchurSolver`.

With one shard this is exactly local STBA. With S shards it is local STBA whose clusters are
additionally cut at the shard boundaries (with Γ = ∞: one cluster per shard) — the same
method on the clustering the distribution allows; the tests hold the distributed solve to
the local solve on that clustering, iteration by iteration.

Fault tolerance: an actor that dies is restarted by Ray (``max_restarts``) and the call is
retried (``max_task_retries``). Every call carries the linearisation key and the shard's
values (as an object-store reference), so a restarted actor that has lost its Jacobian
re-linearises at the same point first: the solve continues with the same numbers.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field

import numpy as np
import torch

from sbax.clustering import ModularityType, StochasticClusteringOptions, camera_graph, stochastic_graph_clustering
from sbax.evaluator import EvaluatorOptions, widened
from sbax.linear_solvers.base import LinearSolver, LinearSolverOptions, LinearSolverSummary, LinearSolverTermination
from sbax.linear_solvers.cluster_schur import ClusterSchurSolver, ClusterSolveType, StepModel
from sbax.linear_solvers.schur import float64_host, jacobian_host
from sbax.minimizers.stba import StbaDriver
from sbax.problem import Problem

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------------
# The partition


PIECES_PER_SHARD = 4  # SGC pieces per shard: enough to balance the observations, few enough to cut few tracks


def camera_partition(camera_index: np.ndarray, point_index: np.ndarray, num_cameras: int, num_shards: int, *,
                     seed: int = 0) -> np.ndarray:
    """Shard of every camera [m] in 0..S−1: SGC of the camera graph down to 4S pieces of at most
    ⌈m/4S⌉ cameras, packed into S shards by observation count (largest piece first, into the
    lightest shard)."""
    num_shards = max(1, min(int(num_shards), int(num_cameras)))
    if num_shards == 1:
        return np.zeros(num_cameras, dtype=np.int64)
    graph = camera_graph(camera_index, point_index, num_cameras)
    pieces = min(num_cameras, PIECES_PER_SHARD * num_shards)
    options = StochasticClusteringOptions(max_cluster_size=math.ceil(num_cameras / pieces), num_clusters=pieces,
                                          modularity=ModularityType.DEEPLM)
    labels = stochastic_graph_clustering(graph, options, np.random.default_rng([seed, 0x5AD]))
    load = np.bincount(labels, weights=np.bincount(camera_index, minlength=num_cameras).astype(np.float64))
    shard_of_cluster = np.empty(load.size, dtype=np.int64)
    bins = np.zeros(num_shards)
    for c in np.argsort(-load, kind="stable"):  # a loop over the few clusters, not over observations
        b = int(np.argmin(bins))
        shard_of_cluster[c] = b
        bins[b] += load[c]
    return shard_of_cluster[labels]


def refine_labels(labels: np.ndarray, shard_of_camera: np.ndarray) -> np.ndarray:
    """The clusters of ``labels`` cut at the shard boundaries, numbered 0..k−1."""
    key = np.asarray(labels, dtype=np.int64) * (int(shard_of_camera.max()) + 1) + shard_of_camera
    _, refined = np.unique(key, return_inverse=True)
    return refined.reshape(-1).astype(np.int64)


class PartitionedClusterer:
    """A :class:`~sbax.clustering.Clusterer` (or none: Γ = ∞) whose clusterings are cut at the shards."""

    def __init__(self, inner, shard_of_camera: np.ndarray):
        self.inner = inner
        self.shard_of_camera = np.asarray(shard_of_camera, dtype=np.int64)
        self._labels: np.ndarray | None = None

    @property
    def labels(self) -> np.ndarray | None:
        if self.inner is not None and self.inner.labels is not None and self._labels is None:
            self._labels = refine_labels(self.inner.labels, self.shard_of_camera)
        return self._labels

    def next(self, iteration: int) -> np.ndarray:
        base = self.inner.next(iteration) if self.inner is not None else np.zeros_like(self.shard_of_camera)
        self._labels = refine_labels(base, self.shard_of_camera)
        return self._labels

    def state_dict(self) -> dict:
        return {} if self.inner is None else self.inner.state_dict()

    def load_state_dict(self, state: dict) -> None:
        if self.inner is not None:
            self.inner.load_state_dict(state)
        self._labels = None


class PartitionedStbaDriver(StbaDriver):
    """STBA's per-iteration hook with every clustering cut at a fixed camera partition.

    With ``solver`` the distributed :class:`ShardedClusterSchurSolver`; with the default (a local
    :class:`ClusterSchurSolver`) it is the local reference the distributed solve must equal.
    """

    def __init__(self, problem, clustering, stba, linear_options, shard_of_camera: np.ndarray, solver=None, *,
                 holds_radius: bool = True):
        super().__init__(problem, clustering, stba, linear_options, solver=solver, holds_radius=holds_radius)
        self.clusterer = PartitionedClusterer(self.clusterer, shard_of_camera)
        self.single = False  # even Γ = ∞ is one cluster per shard


# ------------------------------------------------------------------------------------------------
# One shard: what its actor is built from, and the actor's body


@dataclass
class ShardData:
    """Plain arrays and the residual's objects: all a shard actor needs to build its sub-problem."""

    camera_group: str
    point_group: str
    camera_shape: tuple[int, int]
    num_points: int
    camera_mask: np.ndarray | None
    point_mask: np.ndarray | None
    camera_manifold: object
    point_manifold: object
    residual_name: str
    function: object
    arguments: tuple[str, ...]
    camera_index: np.ndarray  # [q_s] local camera of each observation
    point_index: np.ndarray  # [q_s] local point of each observation
    data: np.ndarray | None  # [q_s, c]
    loss: object
    dtype: torch.dtype


@dataclass(frozen=True, kw_only=True)
class ShardOptions:
    """Fixed for the life of a shard actor."""

    evaluator: EvaluatorOptions = field(default_factory=EvaluatorOptions)
    linear_solver: LinearSolverOptions = field(default_factory=LinearSolverOptions)
    cluster_solve: ClusterSolveType = ClusterSolveType.DENSE
    max_dense_cluster_size: int = 256
    model: StepModel = StepModel.FULL
    cluster_precision: str = "float64"  # StbaOptions.cluster_precision
    num_threads: int = 1


def _copy_tensor(a) -> torch.Tensor:
    return torch.from_numpy(np.array(a, copy=True))  # writable; object-store buffers are read-only


def _resolve(box):
    """A shard's values from their one-item box: the dict itself, or (Ray) its object-store
    reference, fetched only when needed (Ray does not resolve a reference inside a list)."""
    values = box[0]
    if not isinstance(values, dict):
        import ray

        values = ray.get(values)
    return values


class ShardWorker:
    """The body of a shard actor (a plain class: Ray wraps it; the tests also run it in-process)."""

    def __init__(self, data: ShardData, options: ShardOptions):
        from sbax.evaluator import Evaluator
        from sbax.memory import release_library_pages_once

        release_library_pages_once()  # the CUDA libraries' pages the actor's torch import mapped
        self.pid = os.getpid()
        if options.num_threads:
            from sbax.distributed.runtime import set_worker_threads

            set_worker_threads(options.num_threads)
        p = Problem()
        m_s, d = data.camera_shape
        p.add_parameter_group(data.camera_group, torch.zeros(m_s, d, dtype=data.dtype),
                              constant_mask=None if data.camera_mask is None else _copy_tensor(data.camera_mask),
                              manifold=data.camera_manifold)
        p.add_parameter_group(data.point_group, torch.zeros(data.num_points, 3, dtype=data.dtype),
                              constant_mask=None if data.point_mask is None else _copy_tensor(data.point_mask),
                              manifold=data.point_manifold)
        index_of = {data.camera_group: _copy_tensor(data.camera_index),
                    data.point_group: _copy_tensor(data.point_index)}
        p.add_residual_group(data.residual_name, data.function, data.arguments, [index_of[a] for a in data.arguments],
                             data=None if data.data is None else _copy_tensor(data.data), loss=data.loss)
        p.set_eliminated_group(data.point_group)
        self.problem = p
        self.c_name, self.e_name = data.camera_group, data.point_group
        self.c_pos, self.e_pos = data.arguments.index(self.c_name), data.arguments.index(self.e_name)
        self.point_index = index_of[self.e_name]
        self.evaluator = Evaluator(p, options.evaluator, num_threads=options.linear_solver.num_threads)
        self.solver = ClusterSchurSolver(p, options.linear_solver, cluster_solve=options.cluster_solve,
                                         max_dense_cluster_size=options.max_dense_cluster_size, model=options.model,
                                         cluster_precision=options.cluster_precision)
        self.key = None
        self.lin = None
        self._labels_key = None

    def get_pid(self) -> int:
        return self.pid

    def get_node(self) -> str:
        """The Ray node id this worker runs on ("" outside Ray)."""
        import sys

        ray = sys.modules.get("ray")
        return ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else ""

    def _values(self, values: dict) -> dict[str, torch.Tensor]:
        return {name: _copy_tensor(v) for name, v in values.items()}

    def cost(self, box) -> float:
        return float(self.evaluator.cost(self._values(_resolve(box))))

    def _linearize(self, key, box) -> None:
        self.lin = self.evaluator.linearize(self._values(_resolve(box)))
        self.key = key

    def _ensure(self, key, box) -> None:
        if self.key != key:  # a restarted actor, or one that missed the linearisation: same point again
            self._linearize(key, box)

    def linearize(self, key, box) -> dict[str, np.ndarray | float]:
        """Linearises at the shard's values and returns the sums of the module docstring."""
        self._linearize(key, box)
        lin = self.lin
        V = lin.groups[0].jacobians[self.e_pos]
        dt = lin.groups[0].residuals.dtype  # the blocks may be stored narrower (float32): widened chunk by chunk
        C = torch.zeros(self.problem.parameter_groups[self.e_name].num_blocks, 3, 3, dtype=dt)
        step = lin.CHUNK
        for a in range(0, V.shape[0], step):  # chunks of residuals, as the linearisation's own products
            Vc = widened(V[a:a + step], C)
            C.index_add_(0, self.point_index[a:a + step], Vc.transpose(1, 2) @ Vc)
        g, cn = lin.gradient, lin.jacobian_column_norms_squared()
        return {"cost": float(lin.cost), "g_c": g[self.c_name].numpy(), "g_p": g[self.e_name].numpy(),
                "cn_c": cn[self.c_name].numpy(), "cn_p": cn[self.e_name].numpy(), "C_p": C.numpy()}

    def step(self, key, box, labels: np.ndarray, damp_c: np.ndarray, point_terms: np.ndarray, correct: bool) -> dict:
        """The shard's clusters solved: Δc of its cameras and z_p = Σ Vᵀ W Δc of its points.

        ``point_terms`` [n_s, 9] = (d_p, diag(C_p), g_p) of the physical points, summed over all shards."""
        self._ensure(key, box)
        labels = np.asarray(labels, dtype=np.int64)
        if self._labels_key != labels.tobytes():
            self.solver.set_clustering(labels)
            self._labels_key = labels.tobytes()
        self.solver.correct = bool(correct)
        lin = self.lin
        gl = lin.groups[0]
        host = float64_host
        point_terms = np.asarray(point_terms, dtype=np.float64)
        x = dict(W=jacobian_host(gl.jacobians[self.c_pos]), V=jacobian_host(gl.jacobians[self.e_pos]), r=host(gl.residuals),
                 damp_c=np.asarray(damp_c, dtype=np.float64), damp_p=np.ascontiguousarray(point_terms[:, 0:3]),
                 cn_p=np.ascontiguousarray(point_terms[:, 3:6]), g_p=np.ascontiguousarray(point_terms[:, 6:9]),
                 g_c=host(lin.gradient[self.c_name]))
        dc, why = self.solver.camera_step(x)
        if dc is None:
            return {"ok": False, "why": why}
        m_s, D = self.solver.num_cameras, self.solver.D
        dc_t = torch.from_numpy(dc.reshape(m_s, D)).to(gl.residuals.dtype)
        zero_p = torch.zeros(self.problem.parameter_groups[self.e_name].values.shape, dtype=gl.residuals.dtype)
        u = lin.j({self.c_name: dc_t, self.e_name: zero_p})
        z = lin.jt(u)[self.e_name]
        out = {"ok": True, "why": "", "dc": dc.reshape(m_s, D), "z_p": z.numpy(),
               "num_clusters": self.solver.num_clusters}
        if self.solver.model == StepModel.SPLIT:
            out["split_model"] = self.solver.split_model_cost_change(x, dc)
        return out

    def model_change(self, key, box, dc: np.ndarray, dp: np.ndarray) -> float:
        """−(r + ½ JΔ)ᵀ JΔ over the shard's observations (the Gauss–Newton model decrease)."""
        self._ensure(key, box)
        lin = self.lin
        dtype = lin.groups[0].residuals.dtype
        y = lin.j({self.c_name: torch.from_numpy(np.array(dc)).to(dtype),
                   self.e_name: torch.from_numpy(np.array(dp)).to(dtype)})
        return -float(sum(((gl.residuals + 0.5 * yy) * yy).sum() for gl, yy in zip(lin.groups, y)))


# ------------------------------------------------------------------------------------------------
# Where the shard workers live: this process (tests) or Ray actors


class LocalShards:
    """The shard workers as objects of this process (for tests and for one-machine debugging)."""

    def __init__(self, datas: list[ShardData], options: ShardOptions):
        self.workers = [ShardWorker(d, options) for d in datas]

    def put(self, obj):
        return [obj]  # boxed as the Ray backend boxes its references

    def call(self, method: str, args: list[tuple]) -> list:
        return [getattr(w, method)(*a) for w, a in zip(self.workers, args)]

    def pids(self) -> list[int]:
        return [w.get_pid() for w in self.workers]

    def close(self) -> None:
        self.workers = []


class RayShards:
    """One Ray actor per shard, spread over the nodes; restarted (and its call retried) if it dies.

    Every wait is bounded (:func:`sbax.distributed.runtime.wait_results`): the actors' start by
    ``start_timeout_s``, each call by ``task_timeout_s`` (None: no limit); an actor that dies
    more than ``max_restarts`` times is an :class:`~sbax.errors.ExecutionError`."""

    def __init__(self, datas: list[ShardData], options: ShardOptions, *, cpus_per_shard: int = 1, max_restarts: int = 4,
                 start_timeout_s: float | None = None, task_timeout_s: float | None = None):
        from sbax.distributed.runtime import DEFAULT_START_TIMEOUT_S, import_ray, register_torch

        self.ray = ray = import_ray()
        register_torch()
        self.max_restarts = int(max_restarts)
        self.task_timeout_s = task_timeout_s
        actor = ray.remote(num_cpus=cpus_per_shard, max_restarts=max_restarts,
                           max_task_retries=max_restarts)(ShardWorker)
        # The references are kept: a restarted actor is built again from the same objects.
        self._data = [ray.put(d) for d in datas]
        self.actors = [actor.options(scheduling_strategy="SPREAD").remote(ref, options) for ref in self._data]
        try:  # wait until every actor is up, so that its start is not timed as an evaluation
            self._get([a.get_pid.remote() for a in self.actors], "the start of the shard actors",
                      start_timeout_s or DEFAULT_START_TIMEOUT_S)
        except BaseException:
            self.close()
            raise

    def _get(self, refs: list, what: str, timeout_s: float | None) -> list:
        from sbax.distributed.runtime import wait_results

        return wait_results(refs, what=f"--executor ray: {what}", task_timeout_s=timeout_s, retries=self.max_restarts)

    def put(self, obj):
        return [self.ray.put(obj)]  # boxed: fetched by the actor only when it needs it

    def call(self, method: str, args: list[tuple]) -> list:
        return self._get([getattr(a, method).remote(*arg) for a, arg in zip(self.actors, args)],
                         f"the shard actors' {method}", self.task_timeout_s)

    def pids(self) -> list[int]:
        return self._get([a.get_pid.remote() for a in self.actors], "the shard actors' get_pid", self.task_timeout_s)

    def nodes(self) -> list[str]:
        """The Ray node of every shard's actor."""
        return self._get([a.get_node.remote() for a in self.actors], "the shard actors' get_node", self.task_timeout_s)

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a, no_restart=True)
        self.actors, self._data = [], []


# ------------------------------------------------------------------------------------------------
# The driver's side: evaluator, linearisation, linear solver


@dataclass
class Shard:
    """The driver's bookkeeping of one shard: which cameras, points and observations it holds."""

    cameras: np.ndarray  # [m_s] global camera ids, ascending
    points: np.ndarray  # [n_s] global point ids, ascending
    num_observations: int


def make_shards(problem: Problem, shard_of_camera: np.ndarray) -> tuple[list[Shard], list[ShardData]]:
    """Splits the observations of a BA-shaped problem (one residual group: a camera argument and
    a 3-d eliminated point argument) by the shard of their camera."""
    e_name = problem.eliminate
    if e_name is None or len(problem.residual_groups) != 1:
        raise ValueError("distributed STBA needs one residual group and an eliminated "
                         "(point) group (BAL-style problems)")
    rg = problem.residual_groups[0]
    others = [n for n in problem.parameter_groups if n != e_name]
    if len(rg.arguments) != 2 or e_name not in rg.arguments or len(others) != 1 or others[0] not in rg.arguments:
        raise ValueError("distributed STBA needs one camera-side argument per residual and 3-d points "
                         "(BAL-style problems)")
    c_name = others[0]
    cg, pg = problem.parameter_groups[c_name], problem.parameter_groups[e_name]
    cam = rg.indices[rg.arguments.index(c_name)].cpu().numpy()
    pt = rg.indices[rg.arguments.index(e_name)].cpu().numpy()
    num_shards = int(shard_of_camera.max()) + 1 if shard_of_camera.size else 1
    obs_shard = shard_of_camera[cam]
    order = np.argsort(obs_shard, kind="stable")
    bounds = np.searchsorted(obs_shard[order], np.arange(num_shards + 1))
    local_cam = np.empty(cg.num_blocks, dtype=np.int64)
    data_np = None if rg.data is None else rg.data.detach().cpu().numpy()
    cmask = None if cg.constant_mask is None else cg.constant_mask.cpu().numpy()
    pmask = None if pg.constant_mask is None else pg.constant_mask.cpu().numpy()
    shards, datas = [], []
    for s in range(num_shards):  # a loop over the shards
        rows = order[bounds[s]:bounds[s + 1]]
        cams = np.flatnonzero(shard_of_camera == s)
        local_cam[cams] = np.arange(cams.size)
        mark = np.zeros(pg.num_blocks, dtype=bool)
        mark[pt[rows]] = True
        pts = np.flatnonzero(mark)
        local_pt = np.cumsum(mark, dtype=np.int64) - 1
        shards.append(Shard(cams, pts, int(rows.size)))
        datas.append(ShardData(
            camera_group=c_name, point_group=e_name, camera_shape=(int(cams.size), cg.block_size),
            num_points=int(pts.size),
            camera_mask=None if cmask is None else cmask[cams], point_mask=None if pmask is None else pmask[pts],
            camera_manifold=cg.manifold, point_manifold=pg.manifold, residual_name=rg.name, function=rg.function,
            arguments=tuple(rg.arguments), camera_index=local_cam[cam[rows]], point_index=local_pt[pt[rows]],
            data=None if data_np is None else data_np[rows], loss=rg.loss, dtype=cg.values.dtype))
    return shards, datas


class ShardedLinearization:
    """The driver's view of J at one point: the reduced vectors and point blocks, not J itself.

    It offers what the trust-region loop and the LM strategy read (``cost``, ``gradient``,
    ``jacobian_column_norms_squared()``); products with J happen on the shards, through the
    :class:`ShardedClusterSchurSolver`.
    """

    def __init__(self, problem, key: int, boxes: list, cost: torch.Tensor, gradient: dict, column_norms: dict,
                 point_blocks: torch.Tensor):
        self.problem = problem
        self.key = key
        self.boxes = boxes
        self.cost = cost
        self.gradient = gradient
        self._column_norms = column_norms
        self.point_blocks = point_blocks  # [n, 3, 3] Σ_i V_iᵀ V_i over all shards

    def jacobian_column_norms_squared(self) -> dict[str, torch.Tensor]:
        return self._column_norms

    def zeros_like_parameters(self) -> dict[str, torch.Tensor]:
        return {n: torch.zeros_like(g.values) for n, g in self.problem.parameter_groups.items()}


class ShardedEvaluator:
    """Evaluator of a problem whose observations live on shard workers (see the module docstring)."""

    def __init__(self, problem: Problem, shards: list[Shard], backend):
        self.problem = problem
        self.shards = shards
        self.backend = backend
        self.e_name = problem.eliminate
        self.c_name = next(n for n in problem.parameter_groups if n != self.e_name)
        self._cams = [torch.from_numpy(s.cameras) for s in shards]
        self._pts = [torch.from_numpy(s.points) for s in shards]
        self._key = 0

    def _boxes(self, values) -> list:
        cams = values[self.c_name].detach().cpu().numpy()
        pts = values[self.e_name].detach().cpu().numpy()
        return [self.backend.put({self.c_name: cams[s.cameras], self.e_name: pts[s.points]}) for s in self.shards]

    def cost(self, values) -> torch.Tensor:
        costs = self.backend.call("cost", [(b,) for b in self._boxes(values)])
        return torch.tensor(math.fsum(costs), dtype=values[self.c_name].dtype)

    def linearize(self, values) -> ShardedLinearization:
        self._key += 1
        boxes = self._boxes(values)
        parts = self.backend.call("linearize", [(self._key, b) for b in boxes])
        c, e = self.problem.parameter_groups[self.c_name], self.problem.parameter_groups[self.e_name]
        dtype = c.values.dtype
        g = {self.c_name: torch.zeros_like(c.values), self.e_name: torch.zeros_like(e.values)}
        cn = {self.c_name: torch.zeros_like(c.values), self.e_name: torch.zeros_like(e.values)}
        C = torch.zeros(e.num_blocks, 3, 3, dtype=dtype)
        for part, cams, pts in zip(parts, self._cams, self._pts):
            g[self.c_name][cams] = _copy_tensor(part["g_c"]).to(dtype)
            cn[self.c_name][cams] = _copy_tensor(part["cn_c"]).to(dtype)
            g[self.e_name].index_add_(0, pts, _copy_tensor(part["g_p"]).to(dtype))
            cn[self.e_name].index_add_(0, pts, _copy_tensor(part["cn_p"]).to(dtype))
            C.index_add_(0, pts, _copy_tensor(part["C_p"]).to(dtype))
        cost = torch.tensor(math.fsum(p["cost"] for p in parts), dtype=dtype)
        return ShardedLinearization(self.problem, self._key, boxes, cost, g, cn, C)


class ShardedClusterSchurSolver(LinearSolver):
    """STBA's cluster-diagonal solver over shard workers; clusterings must not cross shards.

    Interface of :class:`~sbax.linear_solvers.cluster_schur.ClusterSchurSolver` as the STBA
    driver uses it: ``set_clustering(labels)``, ``correct``, ``num_clusters``, ``cam``/``pt``
    (for the camera graph), ``c_name``, ``num_cameras``. It takes the split step only (the
    two-level step is local), so the adaptive rule's split steps never end here.
    """

    min_split_efficiency: float | None = None
    last_split_efficiency = float("inf")

    def __init__(self, problem: Problem, evaluator: ShardedEvaluator, shard_of_camera: np.ndarray, *,
                 model: StepModel | str = StepModel.FULL):
        self.problem = problem
        self.evaluator = evaluator
        self.model = StepModel(model)
        self.c_name, self.e_name = evaluator.c_name, evaluator.e_name
        rg = problem.residual_groups[0]
        self.cam = rg.indices[rg.arguments.index(self.c_name)].cpu().numpy().astype(np.int64)
        self.pt = rg.indices[rg.arguments.index(self.e_name)].cpu().numpy().astype(np.int64)
        self.num_cameras = problem.parameter_groups[self.c_name].num_blocks
        self.shard_of_camera = np.asarray(shard_of_camera, dtype=np.int64)
        self.labels = self.shard_of_camera.copy()
        self.num_clusters = int(self.shard_of_camera.max()) + 1 if self.num_cameras else 0
        self.correct = False
        self.used = "dense"

    def set_clustering(self, labels: np.ndarray) -> None:
        labels = np.asarray(labels, dtype=np.int64)
        if labels.shape != (self.num_cameras,):
            raise ValueError(f"labels must have one entry per camera ({self.num_cameras}), got {labels.shape}")
        pairs = np.unique(labels * (int(self.shard_of_camera.max()) + 1) + self.shard_of_camera)
        crossing = np.bincount(pairs // (int(self.shard_of_camera.max()) + 1)) > 1
        if crossing.any():
            raise ValueError(f"{int(crossing.sum())} clusters cross a shard boundary; cut them first (refine_labels)")
        self.labels = labels
        self.num_clusters = int(np.unique(labels).size)

    def solve(self, lin: ShardedLinearization, damping, eta: float = 0.1):
        def fail(why):
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1, why)

        ev = self.evaluator
        dtype = lin.cost.dtype
        g_p = lin.gradient[self.e_name]
        point_terms = torch.cat([damping[self.e_name], lin.jacobian_column_norms_squared()[self.e_name], g_p], 1)
        point_terms = point_terms.detach().to(torch.float64).numpy()
        damp_c = damping[self.c_name].detach().to(torch.float64).numpy()
        args = [(lin.key, box, self.labels[s.cameras], damp_c[s.cameras], point_terms[s.points], self.correct)
                for s, box in zip(ev.shards, lin.boxes)]
        parts = ev.backend.call("step", args)
        bad = [p["why"] for p in parts if not p["ok"]]
        if bad:
            return fail(bad[0])
        dc = torch.zeros_like(self.problem.parameter_groups[self.c_name].values)
        z = torch.zeros_like(g_p)
        for part, cams, pts in zip(parts, ev._cams, ev._pts):
            dc[cams] = _copy_tensor(part["dc"]).to(dtype)
            z.index_add_(0, pts, _copy_tensor(part["z_p"]).to(dtype))
        # Eq. 15 on the driver: the unsplit point blocks, reduced over the shards.
        C = lin.point_blocks + torch.diag_embed(damping[self.e_name])
        L, info = torch.linalg.cholesky_ex(C)
        if bool((info != 0).any()):
            return fail("a point block C_p is not positive definite")
        dp = -torch.cholesky_solve((g_p + z)[..., None], L)[..., 0]
        if not (bool(torch.isfinite(dc).all()) and bool(torch.isfinite(dp).all())):
            return fail("non-finite cluster step")
        if self.model == StepModel.SPLIT:
            model = math.fsum(p["split_model"] for p in parts)
        else:
            dp_np = dp.numpy()
            tasks = [(lin.key, box, dc[cams].numpy(), dp_np[s.points])
                     for s, box, cams in zip(ev.shards, lin.boxes, ev._cams)]
            model = math.fsum(ev.backend.call("model_change", tasks))
        step = {self.c_name: dc, self.e_name: dp}
        return step, LinearSolverSummary(LinearSolverTermination.SUCCESS, 1,
                                         f"{self.num_clusters} clusters over {len(ev.shards)} shards",
                                         model_cost_change=model)


# ------------------------------------------------------------------------------------------------
# The entry point


@dataclass
class DistributedStba:
    """The pieces of one distributed STBA solve (built by :func:`build_distributed_stba`)."""

    shard_of_camera: np.ndarray
    shards: list[Shard]
    backend: object
    evaluator: ShardedEvaluator
    solver: ShardedClusterSchurSolver
    driver: PartitionedStbaDriver

    def close(self) -> None:
        self.backend.close()

    def used_options(self) -> dict[str, object]:
        """What the sharded solve ran with, for the summary's options used."""
        return {"linear_solver": "cluster-schur",
                "executor": "ray" if isinstance(self.backend, RayShards) else "local-shards",
                "num_shards": len(self.shards), "sparse_library": self.solver.used,
                "stba_step": "split"}  # the two-level step (sbax.linear_solvers.cluster_coarse) is local only


def build_distributed_stba(problem: Problem, options, num_shards: int, *, backend: str = "ray",
                           cpus_per_shard: int = 1) -> DistributedStba:
    """Partitions the cameras, starts one worker per shard (``backend`` ``ray`` or ``local``) and
    builds the evaluator, solver and STBA driver; ``options`` is a :class:`~sbax.solver.SolverOptions`.
    STBA's plan (:mod:`sbax.plans`) runs the trust-region loop with them."""
    from sbax.minimizers import TrustRegionStrategyType

    if options.trust_region.strategy != TrustRegionStrategyType.LEVENBERG_MARQUARDT:
        raise ValueError("distributed STBA runs the Levenberg–Marquardt strategy "
                         "(Dog-leg needs products with J on the driver)")
    rg = problem.residual_groups[0] if problem.residual_groups else None
    if problem.eliminate is None or rg is None:
        raise ValueError("distributed STBA needs a BAL-style problem (one residual group, eliminated points)")
    e_name = problem.eliminate
    c_name = next((n for n in problem.parameter_groups if n != e_name), None)
    if c_name is None or c_name not in rg.arguments:
        raise ValueError("distributed STBA needs a BAL-style problem (one camera-side argument per residual)")
    cam = rg.indices[rg.arguments.index(c_name)].cpu().numpy()
    pt = rg.indices[rg.arguments.index(e_name)].cpu().numpy()
    m = problem.parameter_groups[c_name].num_blocks
    seed = options.seed if options.stba.seed is None else options.stba.seed  # derived by the plan
    shard_of_camera = camera_partition(cam, pt, m, num_shards, seed=seed)
    shards, datas = make_shards(problem, shard_of_camera)
    ls = options.linear_solver
    shard_options = ShardOptions(evaluator=options.evaluator, linear_solver=LinearSolverOptions(
        type=ls.type, num_threads=cpus_per_shard, seed=ls.seed), cluster_solve=options.stba.cluster_solve,
        max_dense_cluster_size=options.stba.max_dense_cluster_size, model=options.stba.model,
        cluster_precision=str(options.stba.cluster_precision),
        num_threads=cpus_per_shard if backend == "ray" else 0)
    if backend == "ray":
        ex = options.execution
        workers = RayShards(datas, shard_options, cpus_per_shard=cpus_per_shard, start_timeout_s=ex.start_timeout_s,
                            task_timeout_s=ex.task_timeout_s)
    elif backend == "local":
        workers = LocalShards(datas, shard_options)
    else:
        raise ValueError(f"backend must be ray or local, got {backend!r}")
    del datas
    evaluator = ShardedEvaluator(problem, shards, workers)
    solver = ShardedClusterSchurSolver(problem, evaluator, shard_of_camera, model=options.stba.model)
    driver = PartitionedStbaDriver(problem, options.clustering, options.stba, options.linear_solver, shard_of_camera,
                                   solver=solver)
    log.info("distributed STBA: %d shards, %s observations each", len(shards), [s.num_observations for s in shards])
    return DistributedStba(shard_of_camera, shards, workers, evaluator, solver, driver)
