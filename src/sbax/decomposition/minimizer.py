"""Stochastic domain decomposition (Huang et al., "DeepLM", CVPR 2021, Sec. 3.3–3.4).

Each epoch e:

1. draw a clustering of the variable graph (a new one every epoch, or one fixed draw for
   Ours-B-Fixed) and derive blocks and separators (:mod:`sbax.decomposition.partition`);
2. separators: one LM step on the separators with the blocks fixed (Eq. 4 with c = 1), or,
   with global reinitialisation, one LM step on the separators jointly with one descriptor
   per block (Eq. 5: BA's rigid or similarity transform, or a user's
   :class:`~sbax.decomposition.descriptors.Descriptor`), after which every block is moved by
   its descriptor;
3. blocks: one LM step on every block with the separators fixed, all blocks in parallel
   through an :class:`~sbax.execution.Executor` — no residual touches two blocks, so the
   block problems are independent and together decrease the cost exactly as their sum says.

Every step is an ordinary trust-region step on an ordinary sub-problem
(:mod:`sbax.decomposition.subproblem`), so each step is monotone and the epoch's cost never
increases. A sub-problem takes ``inner_iterations`` accepted LM steps (the paper: one); a
rejected step shrinks its radius and is tried again, at most ``inner_retries`` times per
sub-problem and epoch (the paper: a rejected step is the epoch's step, which leaves the block
where it was). The radius of the next epoch's separator (and block) steps starts from where
this epoch's ended (the geometric mean over the blocks), so the inner LM keeps its damping
across epochs as a global LM would.

4. acceleration (not in the paper): the epoch's result is extrapolated along the last
   ``acceleration_depth`` epochs' displacements by a secant least-squares step, kept only
   when it lowers the cost (:mod:`sbax.decomposition.acceleration`).

Why the defaults differ from the paper, as measured (docs/ddlm.md): on BA
most points are separators (58–73 % of them on every scene measured, 16 blocks), so an epoch
is block coordinate descent between the cameras and the points they see, and the cost falls
by a steady factor per epoch (Ladybug-49, 17 clusters: 0.94 per epoch near the end, 8.5 %
above LM after 20 epochs); a secant step over the last two epochs cuts that crawl short
(2.9 % above). And with one shared radius a block whose step is rejected at it makes no
progress at all, epoch after epoch (a 21-camera cut of Ladybug, 2 blocks: one block rejected
in 18 of 20 epochs, 15 % above LM); retrying the rejected step within the epoch fixes it
(0.04 % above). ``DecompositionOptions.deeplm_paper()`` is the paper's method.

Epochs stop at ``max_num_epochs`` or when the epoch's relative cost change is at most
``function_tolerance`` and every sub-problem has settled (a step accepted, or every retry
rejected): CONVERGENCE, as Ceres's function tolerance.

Separator problems without a descriptor split further: separator variables that share no
residual (in BA: the points, once the cameras are fixed) are independent, so they are
solved as independent chunks of at most ``max_separator_residuals`` residuals. Peak memory
is therefore bounded by the largest block and the largest chunk, not by the whole problem.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components

from sbax.chunking import MIN_PARALLEL_DDLM_RESIDUALS, threads_for
from sbax.clustering import ClusteringType, ModularityType, StochasticClusteringOptions, stochastic_graph_clustering
from sbax.decomposition.acceleration import SecantHistory
from sbax.decomposition.descriptors import DESCRIPTOR_GROUP, BlockDescriptor, DescriptorType, make_descriptor
from sbax.decomposition.partition import SEPARATOR, Partition, SeparatorRule, VariableGraph
from sbax.decomposition.subproblem import SubproblemTask, extract, solve_subproblem, threads
from sbax.execution import Executor, LocalExecutor
from sbax.minimizers.state import TrustRegionState
from sbax.summary import (
    STOPPED_BY_CALLBACK,
    IterationSummary,
    SolverSummary,
    TerminationType,
    build_summary,
    function_tolerance_reached,
    gradient_tolerance_reached,
    initial_cost_not_finite,
    max_iterations_reached,
    max_time_reached,
    notify,
)
from sbax.timing import PhaseTimes

log = logging.getLogger(__name__)

GRADIENT_CHUNK = 1 << 17  # residuals per Jacobian chunk of the whole problem's gradient


#: The clusterings ddlm draws, in the shared vocabulary (:class:`~sbax.clustering.ClusteringType`):
#: ``stochastic``, a new clustering every epoch (Ours-B, Ours-BG); ``fixed``, one for all epochs
#: (Ours-B-Fixed, Ours-BG-Fixed). Both are the seeded SGC with DeepLM's modularity.
DECOMPOSITION_CLUSTERINGS = (ClusteringType.STOCHASTIC, ClusteringType.FIXED)
#: Deprecated: ddlm's clustering is a :class:`~sbax.clustering.ClusteringType` (the same values).
DecompositionClustering = ClusteringType


@dataclass(frozen=True, kw_only=True)
class DecompositionOptions:
    """Controls the epochs. ``num_clusters`` counts the separators as one cluster, as the paper
    does (17 clusters = 16 blocks + separators); ``max_cluster_size`` bounds a block instead."""

    num_clusters: int | None = 17
    max_cluster_size: int | None = None  # largest block, in variables of the cluster group
    clustering: ClusteringType = ClusteringType.STOCHASTIC  # one of DECOMPOSITION_CLUSTERINGS
    beta: float = 10.0  # Eq. 16 of STBA, with DeepLM's modularity
    max_block_imbalance: float = 1.5  # with num_clusters: a block holds at most this × the mean
    global_reinit: bool = False  # Eq. 5 (Ours-BG)
    descriptor: DescriptorType | BlockDescriptor = DescriptorType.RIGID  # BA's, or a user's sbax.Descriptor
    max_num_epochs: int = 20
    separator_rule: SeparatorRule = SeparatorRule.POINTS  # PAPER: one random end of every cut edge (Sec. 3.4)
    inner_iterations: int = 1  # accepted LM steps per sub-problem and epoch (paper: one step)
    inner_retries: int = 3  # rejected inner steps tried again per sub-problem and epoch (paper: 0)
    acceleration_depth: int = 2  # epochs spanning the secant extrapolation (0: none, as the paper)
    function_tolerance: float = 1e-6  # stop when |Δcost| / cost of an epoch is below this
    cluster_group: str | None = None  # default: the cameras in BA
    max_separator_residuals: int = 1 << 18  # a chunk costs about what LM costs per residual (~1 KB); from 2^17 on its solve runs on every thread
    seed: int | None = None  # deprecated alias of SolverOptions.seed (None: that one, as a solve's plan sets it)

    def __post_init__(self):
        object.__setattr__(self, "clustering", ClusteringType(self.clustering))
        if not isinstance(self.descriptor, BlockDescriptor):
            object.__setattr__(self, "descriptor", DescriptorType(self.descriptor))
        object.__setattr__(self, "separator_rule", SeparatorRule(self.separator_rule))

    @classmethod
    def deeplm_paper(cls, **overrides) -> "DecompositionOptions":
        """DeepLM as published: the paper's separator rule, one LM step per sub-problem and epoch
        whether it is accepted or not, no acceleration; 17 clusters, 20 epochs."""
        base = dict(separator_rule=SeparatorRule.PAPER, inner_iterations=1, inner_retries=0, acceleration_depth=0)
        base.update(overrides)
        return cls(**base)

    def validate(self) -> None:
        if self.clustering not in DECOMPOSITION_CLUSTERINGS:
            raise ValueError(f"clustering must be one of {[str(c) for c in DECOMPOSITION_CLUSTERINGS]}, "
                             f"got {self.clustering!r}")
        if self.num_clusters is not None and (int(self.num_clusters) != self.num_clusters or self.num_clusters < 2):
            raise ValueError(f"num_clusters must be an integer >= 2 (blocks + separators), got {self.num_clusters!r}")
        if self.max_cluster_size is not None and (int(self.max_cluster_size) != self.max_cluster_size or self.max_cluster_size < 1):
            raise ValueError(f"max_cluster_size must be a positive integer, got {self.max_cluster_size!r}")
        if self.num_clusters is None and self.max_cluster_size is None:
            raise ValueError("give num_clusters or max_cluster_size")
        if not self.max_block_imbalance >= 1.0:
            raise ValueError(f"max_block_imbalance must be >= 1, got {self.max_block_imbalance}")
        if not (self.beta >= 0 and math.isfinite(self.beta)):
            raise ValueError(f"beta must be finite and >= 0, got {self.beta}")
        if self.max_num_epochs < 1:
            raise ValueError(f"max_num_epochs must be >= 1, got {self.max_num_epochs}")
        for name in ("inner_iterations", "inner_retries", "acceleration_depth"):
            value = getattr(self, name)
            if int(value) != value or value < (1 if name == "inner_iterations" else 0):
                raise ValueError(f"{name} must be an integer >= {1 if name == 'inner_iterations' else 0}, got {value!r}")
        if self.global_reinit and self.separator_rule == SeparatorRule.PAPER and not isinstance(self.descriptor, BlockDescriptor):
            raise ValueError("global_reinit with BA's descriptor needs separator_rule='points': it moves a block's points, "
                             "and a residual between a separator camera and a block point has no descriptor")
        if self.function_tolerance < 0:
            raise ValueError(f"function_tolerance must be >= 0, got {self.function_tolerance}")
        if self.max_separator_residuals < 1:
            raise ValueError(f"max_separator_residuals must be >= 1, got {self.max_separator_residuals}")
        if self.seed is not None and (int(self.seed) != self.seed or self.seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer, got {self.seed}")

    def clustering_options(self, num_nodes: int) -> StochasticClusteringOptions:
        if self.num_clusters is not None:
            blocks = self.num_clusters - 1
            gamma = self.max_cluster_size or max(1, math.ceil(self.max_block_imbalance * num_nodes / blocks))
        else:
            blocks, gamma = None, self.max_cluster_size
        return StochasticClusteringOptions(max_cluster_size=gamma, num_clusters=blocks, beta=self.beta,
                                           modularity=ModularityType.DEEPLM)


def _geometric_mean(xs) -> float:
    xs = [x for x in xs if x > 0 and math.isfinite(x)]
    return math.exp(sum(math.log(x) for x in xs) / len(xs)) if xs else float("nan")


class DomainDecompositionMinimizer:
    """Runs the epochs on a problem; ``options`` is a :class:`~sbax.solver.SolverOptions`.

    >>> # see sbax.solver.solve(problem, SolverOptions(method="ddlm")) for the usual entry point
    """

    def __init__(self, problem, options, executor: Executor | None = None, callbacks=None):
        self.problem = problem
        self.options = options
        self.dd: DecompositionOptions = options.decomposition
        self.dd.validate()
        # the plan derives the seed from SolverOptions.seed (sbax.plans.with_derived_options)
        self.seed: int = options.seed if self.dd.seed is None else self.dd.seed
        self.executor = executor or LocalExecutor(1)
        self.callbacks = list(callbacks or [])
        self.graph = VariableGraph(problem, self.dd.cluster_group)
        self.cluster_options = self.dd.clustering_options(self.graph.graph.num_nodes)
        # Inner steps are judged by the epochs: a sub-problem's own function and parameter
        # tolerances would discard a small but real step (Ceres checks them before accepting).
        self.inner = replace(options, trust_region=replace(
            options.trust_region, max_num_iterations=self.dd.inner_iterations + self.dd.inner_retries,
            function_tolerance=0.0, parameter_tolerance=0.0, gradient_tolerance=0.0))  # the epoch loop decides when to stop
        self.descriptor = None
        if self.dd.global_reinit:
            self.descriptor = make_descriptor(self.dd.descriptor, problem, self.graph.cluster_group)
        self.times = PhaseTimes()
        # the whole-problem passes (chunks of CHUNK residuals) on every thread when they are large
        self.pass_threads = threads_for(problem.num_residuals, options.execution.num_threads,
                                        parallel_from=MIN_PARALLEL_DDLM_RESIDUALS)
        self._fixed_labels: np.ndarray | None = None

    # -- partition ----------------------------------------------------------------------
    def cluster_labels(self, epoch: int) -> np.ndarray:
        """Labels of the cluster group for this epoch (seeded by ``[seed, epoch]``)."""
        if self.dd.clustering == ClusteringType.FIXED:
            if self._fixed_labels is None:
                self._fixed_labels = stochastic_graph_clustering(self.graph.graph, self.cluster_options,
                                                                 np.random.default_rng([self.seed]))
            return self._fixed_labels
        return stochastic_graph_clustering(self.graph.graph, self.cluster_options, np.random.default_rng([self.seed, epoch]))

    def partition(self, epoch: int) -> Partition:
        labels = self.cluster_labels(epoch)
        return self.graph.partition(labels, np.random.default_rng([self.seed, epoch, 1]), self.dd.separator_rule)

    # -- steps --------------------------------------------------------------------------
    def _task(self, problem, values, free, rows, radius):
        sub = extract(problem, values, free, rows)
        if sub is None:
            return None
        sub_problem, free_local, free_global = sub
        num_threads = threads_for(sub_problem.num_residuals, self.options.execution.num_threads,
                                  parallel_from=MIN_PARALLEL_DDLM_RESIDUALS, num_workers=self.executor.num_workers)
        return SubproblemTask(sub_problem, self.inner, radius, free_local, free_global,
                              accepted_steps=self.dd.inner_iterations, num_threads=num_threads)

    def _run(self, tasks, values):
        results = self.executor.map(solve_subproblem, tasks)
        out = dict(values)
        changed = set()
        for res in results:
            for name, ids in res.global_ids.items():
                if name not in changed:
                    out[name] = out[name].clone()
                    changed.add(name)
                out[name][torch.as_tensor(ids, device=out[name].device)] = res.values[name]
        return out, results

    def _separator_chunks(self, partition: Partition) -> list[list[np.ndarray]]:
        """Per chunk, per residual group, the residual rows of independent separator pieces."""
        g = self.graph
        flat = np.concatenate([partition.labels[name] for name in g.offsets])
        is_sep = flat == SEPARATOR
        n = g.num_variables
        us, vs, rows_of, firsts = [], [], [], []
        for k, rv in enumerate(g.residual_vars):
            sep = is_sep[rv]
            touching = np.flatnonzero(sep.any(1))
            rows_of.append(touching)
            sub = rv[touching]
            ssub = sep[touching]
            first = np.where(ssub, sub, -1).max(1)  # one separator of each row
            firsts.append(first)
            if rv.shape[1] >= 2 and touching.size:
                for j in range(rv.shape[1]):
                    both = ssub[:, j] & (sub[:, j] != first)
                    us.append(first[both])
                    vs.append(sub[both, j])
        u = np.concatenate(us) if us else np.zeros(0, np.int64)
        v = np.concatenate(vs) if vs else np.zeros(0, np.int64)
        if u.size:
            adj = sp.coo_matrix((np.ones(u.size), (u, v)), shape=(n, n))
            _, comp = connected_components(adj, directed=False)
        else:  # no row links two separators (cameras are never separators): every separator is its own piece
            comp = np.arange(n)
        # Rows per component (by one of their separator variables), packed into chunks.
        row_comp = [comp[first] for first in firsts]
        counts = np.bincount(np.concatenate(row_comp), minlength=n) if row_comp else np.zeros(n, np.int64)
        comps = np.flatnonzero(counts)
        chunk_of_comp = np.zeros(n, np.int64)
        cum = np.cumsum(counts[comps])
        chunk_of_comp[comps] = (cum - 1) // self.dd.max_separator_residuals
        num_chunks = int(chunk_of_comp[comps].max()) + 1 if comps.size else 0
        if num_chunks <= 1:
            return [rows_of] if num_chunks else []
        chunks = [[] for _ in range(num_chunks)]
        for rows, rc in zip(rows_of, row_comp):  # each group's rows split by chunk in one stable sort
            chunk = chunk_of_comp[rc]
            order = np.argsort(chunk, kind="stable")
            bounds = np.searchsorted(chunk[order], np.arange(num_chunks + 1))
            for c in range(num_chunks):
                chunks[c].append(rows[order[bounds[c]:bounds[c + 1]]])
        return chunks

    def separator_step(self, values, partition: Partition, radius: float):
        free = {name: lab == SEPARATOR for name, lab in partition.labels.items()}
        if self.descriptor is not None:
            aug, aug_values, afree, rows = self.descriptor.augmented_problem(self.problem, values, partition)
            task = self._task(aug, aug_values, afree, rows, radius)
            if task is None:
                return values, []
            new, results = self._run([task], aug_values)
            descriptors = new.pop(DESCRIPTOR_GROUP)
            return self.descriptor.apply(new, partition, descriptors), results
        tasks = (t for rows in self._separator_chunks(partition)
                 if (t := self._task(self.problem, values, free, rows, radius)) is not None)
        return self._run(tasks, values)

    def block_step(self, values, partition: Partition, radius: float):
        blocks = self.graph.residual_blocks(partition)

        def tasks():  # each sub-problem built when a worker takes it, dropped when its result is back
            for b in range(partition.num_blocks):
                free = {name: lab == b for name, lab in partition.labels.items()}
                task = self._task(self.problem, values, free, [np.flatnonzero(rb == b) for rb in blocks], radius)
                if task is not None:
                    yield task

        return self._run(tasks(), values)

    # -- the loop -----------------------------------------------------------------------
    def _gradient_norm(self, values) -> float:
        """The whole problem's gradient max norm (Ceres's): for BA by the fused pass that stores no
        Jacobian block (:meth:`sbax.evaluator.Evaluator.gradient`), else one chunk's Jacobian (2¹⁷
        residuals: about 25 MB for BA) alive at a time."""
        from sbax.evaluator import Evaluator, EvaluatorOptions
        from sbax.minimizers.trust_region import gradient_max_norm

        with self.times.phase("gradient_evaluation"), threads(self.pass_threads):
            g = Evaluator(self.problem, EvaluatorOptions(chunk_size=GRADIENT_CHUNK), num_threads=self.pass_threads).gradient(values)
            return gradient_max_norm(self.problem, values, g)

    def minimize(self, values: dict[str, torch.Tensor], state: TrustRegionState | None = None, *, setup_s: float = 0.0
                 ) -> tuple[dict[str, torch.Tensor], SolverSummary]:
        """Runs the epochs from ``values``. ``state``: none (the epochs are not resumable);
        ``setup_s``: time already spent preparing the solve, counted in every reported time."""
        if state is not None:
            raise ValueError("domain decomposition has no resumable state")
        # The epochs' own work (partitions, sub-problem extraction, the secant step's small
        # solves) is many small operations: one thread (sbax.chunking); a sub-problem
        # large enough for threads to pay sets its own count (threads_for), and so do the passes
        # over the whole problem (its cost, the secant residuals, the gradient).
        with threads(1):
            return self._minimize(values, setup_s)

    def _minimize(self, values: dict[str, torch.Tensor], setup_s: float) -> tuple[dict[str, torch.Tensor], SolverSummary]:
        dd, tr = self.dd, self.options.trust_region
        start = time.perf_counter() - setup_s
        x = dict(values)
        secant = SecantHistory(self.problem, dd.acceleration_depth)
        with self.times.phase("residual_evaluation"), threads(self.pass_threads):
            cost = secant.cost(x)
        initial_cost = cost
        records = [IterationSummary(0, cost, cumulative_time_s=time.perf_counter() - start,
                                    iteration_time_s=time.perf_counter() - start)]

        def finish(termination, message):
            return x, build_summary(termination, message, initial_cost=initial_cost, final_cost=cost, records=records,
                                    phase_times=self.times.to_dict(), total_time_s=time.perf_counter() - start,
                                    problem=self.problem,
                                    usable=math.isfinite(cost) and all(bool(torch.isfinite(v).all()) for v in x.values()))

        if not math.isfinite(cost):
            return finish(TerminationType.FAILURE, initial_cost_not_finite(cost))
        grad_norm = records[0].gradient_max_norm = self._gradient_norm(x)
        if not notify(self.callbacks, records[0]):
            return finish(TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK)
        if grad_norm <= tr.gradient_tolerance:
            return finish(TerminationType.CONVERGENCE, gradient_tolerance_reached(grad_norm, tr.gradient_tolerance))
        sep_radius = block_radius = tr.initial_trust_region_radius
        for epoch in range(1, dd.max_num_epochs + 1):
            elapsed = time.perf_counter() - start
            if elapsed >= tr.max_solver_time_in_seconds:
                return finish(TerminationType.NO_CONVERGENCE, max_time_reached(elapsed, tr.max_solver_time_in_seconds))
            t0 = time.perf_counter()
            secant.push(x)
            with self.times.phase("clustering"):
                partition = self.partition(epoch)
            with self.times.phase("separators"):
                x, sep_results = self.separator_step(x, partition, sep_radius)
            with self.times.phase("blocks"):
                x, block_results = self.block_step(x, partition, block_radius)
            sep_radius = _geometric_mean(r.radius for r in sep_results) if sep_results else sep_radius
            block_radius = _geometric_mean(r.radius for r in block_results) if block_results else block_radius
            sep_radius, block_radius = (min(r, tr.max_trust_region_radius) if math.isfinite(r) else tr.initial_trust_region_radius
                                        for r in (sep_radius, block_radius))
            # The epoch's cost, and with acceleration the secant step over the last epochs.
            with self.times.phase("acceleration" if secant.iterates else "residual_evaluation"), threads(self.pass_threads):
                x, new_cost, _ = secant.extrapolate(x)
            change = cost - new_cost
            cost = new_cost
            grad_norm = self._gradient_norm(x)
            record = IterationSummary(
                epoch, cost, cost_change=change, trust_region_radius=block_radius,
                linear_solver_iterations=len(sep_results) + len(block_results),
                iteration_time_s=time.perf_counter() - t0, cumulative_time_s=time.perf_counter() - start,
                step_is_successful=change > 0, num_clusters=partition.num_blocks + 1, gradient_max_norm=grad_norm,
            )
            records.append(record)
            log.debug("epoch %d: %d blocks, %d separators, cost %.6e", epoch, partition.num_blocks,
                      partition.num_separators(), cost)
            if not notify(self.callbacks, record):
                return finish(TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK)
            # Only an epoch whose sub-problems have all settled says anything about convergence: a
            # step rejected without a retry has shrunk its radius and tries again next epoch (as a
            # rejected LM step does); one rejected again after its retries has nowhere left to go.
            if grad_norm <= tr.gradient_tolerance:
                return finish(TerminationType.CONVERGENCE, gradient_tolerance_reached(grad_norm, tr.gradient_tolerance))
            settled = all(r.successful or r.num_iterations > 1 for r in sep_results + block_results)
            if settled and change <= dd.function_tolerance * cost:
                return finish(TerminationType.CONVERGENCE, function_tolerance_reached(change, cost, dd.function_tolerance))
        return finish(TerminationType.NO_CONVERGENCE, max_iterations_reached(dd.max_num_epochs, "epochs"))
