"""STBA: the trust-region loop with the cluster-diagonal linear solver (Zhou et al., ECCV 2020).

Every iteration (Algorithm 1) draws a new clustering of the camera graph (stochastic graph
clustering, Sec. 4.4, or one of the Appendix B baselines), hands it to
:class:`~sbax.linear_solvers.cluster_schur.ClusterSchurSolver`, and switches on the
steepest-descent correction when λ = 1/μ ≥ ``StbaOptions.min_lambda_for_correction`` (Sec. 4.3). The rest —
step acceptance, damping updates, tolerances — is the baseline loop unchanged, so with one
cluster (Γ = ∞) STBA is LM exactly.

Two departures from the paper, both measured (``docs/stba.md``, ``scripts/stba_ablation.py``):
the step is the two-level one (``StbaOptions.coarse_vectors``; None gives the paper's split step),
and while there are several clusters λ is held at or above ``StbaOptions.min_lambda`` (1e-6): the
cluster systems of the split problem have gauge directions that only λ holds, and below that
they lose positive definiteness in floating point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sbax.clustering import Clusterer, ClusteringOptions, camera_graph
from sbax.enums import ClusterPrecision as ClusterPrecision
from sbax.enums import ReclusterRule as ReclusterRule
from sbax.enums import TwoLevelFrom as TwoLevelFrom
from sbax.linear_solvers.cluster_schur import ClusterSchurSolver, ClusterSolveType, StepModel
from sbax.minimizers.state import TrustRegionState
from sbax.rotation import rotation_matrix


@dataclass(frozen=True, kw_only=True)
class StbaOptions:
    """STBA's own options (the clustering has its own, :class:`~sbax.clustering.ClusteringOptions`)."""

    correction: bool = True  # the steepest-descent correction (False: STBA*)
    seed: int | None = None  # deprecated alias of SolverOptions.seed (None: that one, as a solve's plan sets it)
    cluster_solve: ClusterSolveType = ClusterSolveType.DENSE  # dense Cholesky per cluster, or one CHOLMOD factorisation
    max_dense_cluster_size: int = 256  # larger clusters (e.g. Γ = ∞) are factored by CHOLMOD
    # The dense clusters' matrices in batches of at most this many MiB sharing one buffer (0: all at
    # once, the fastest; see sbax.linear_solvers.cluster_schur.DENSE_BATCH_BYTES): memory for time.
    dense_batch_mb: float = 0.0
    # The dense clusters' matrices S'_k stored and factored in float32 (half the buffer; the
    # right-hand sides, steps and costs stay float64; a float32 failure is redone in float64; one
    # cluster stays float64, so that Γ = ∞ is LM exactly) or float64. float32 measured as accurate,
    # lighter and a little faster (docs/stba.md, section 6).
    cluster_precision: ClusterPrecision = ClusterPrecision.FLOAT32
    model: StepModel = StepModel.FULL  # which quadratic model the step quality ρ is measured against
    recluster: ReclusterRule = ReclusterRule.EVERY_ITERATION
    # The two-level step (sbax.linear_solvers.cluster_coarse): this many coarse vectors per cluster
    # besides its own split step; None: the paper's split step alone.
    coarse_vectors: int | None = 16
    two_level_from: TwoLevelFrom = TwoLevelFrom.ADAPTIVE
    min_split_efficiency: float = 0.99  # ``TwoLevelFrom.ADAPTIVE``: the split step's bound η at or above this
    # λ = 1/μ is held at or above this while there are several clusters (the cluster systems of the
    # split problem have gauge directions that only λ holds; measured: see the two-level module).
    min_lambda: float = 1e-6
    min_lambda_for_correction: float = 0.1  # the steepest-descent correction when λ >= this (Sec. 4.3)

    def __post_init__(self):
        if self.cluster_solve not in set(ClusterSolveType):
            raise ValueError(f"cluster_solve must be one of {[str(k) for k in ClusterSolveType]}, got {self.cluster_solve!r}")
        object.__setattr__(self, "cluster_solve", ClusterSolveType(self.cluster_solve))
        if self.recluster not in set(ReclusterRule):
            raise ValueError(f"recluster must be one of {[str(k) for k in ReclusterRule]}, got {self.recluster!r}")
        object.__setattr__(self, "recluster", ReclusterRule(self.recluster))
        if self.two_level_from not in set(TwoLevelFrom):
            raise ValueError(f"two_level_from must be one of {[str(k) for k in TwoLevelFrom]}, got {self.two_level_from!r}")
        object.__setattr__(self, "two_level_from", TwoLevelFrom(self.two_level_from))
        if self.model not in set(StepModel):
            raise ValueError(f"model must be one of {[str(k) for k in StepModel]}, got {self.model!r}")
        object.__setattr__(self, "model", StepModel(self.model))
        if self.cluster_precision not in set(ClusterPrecision):
            raise ValueError(f"cluster_precision must be one of {[str(k) for k in ClusterPrecision]}, "
                             f"got {self.cluster_precision!r}")
        object.__setattr__(self, "cluster_precision", ClusterPrecision(self.cluster_precision))

    def validate(self) -> None:
        if self.seed is not None and (int(self.seed) != self.seed or self.seed < 0):
            raise ValueError(f"seed must be None or a non-negative integer, got {self.seed}")
        if self.max_dense_cluster_size < 1:
            raise ValueError(f"max_dense_cluster_size must be >= 1, got {self.max_dense_cluster_size}")
        if not self.dense_batch_mb >= 0:
            raise ValueError(f"dense_batch_mb must be >= 0, got {self.dense_batch_mb}")
        if self.coarse_vectors is not None and (int(self.coarse_vectors) != self.coarse_vectors or self.coarse_vectors < 0):
            raise ValueError(f"coarse_vectors must be None or a non-negative integer, got {self.coarse_vectors}")
        if not 0.0 <= self.min_split_efficiency <= 1.0:
            raise ValueError(f"min_split_efficiency must be in [0, 1], got {self.min_split_efficiency}")
        if not self.min_lambda >= 0:
            raise ValueError(f"min_lambda must be >= 0, got {self.min_lambda}")
        if not self.min_lambda_for_correction >= 0:
            raise ValueError(f"min_lambda_for_correction must be >= 0, got {self.min_lambda_for_correction}")


def camera_centres(problem, name: str) -> np.ndarray:
    """C = −Rᵀ t for a camera group whose first six columns are angle-axis and translation."""
    v = problem.parameter_groups[name].values.detach().to("cpu", torch.float64)
    R = rotation_matrix(v[:, :3])
    return (-(R.transpose(1, 2) @ v[:, 3:6, None])[..., 0]).numpy()


class StbaDriver:
    """Owns the clusterer and the cluster-diagonal solver; :meth:`before_iteration` is the loop's hook.

    ``holds_radius``: hold λ = 1/radius at or above ``StbaOptions.min_lambda`` while there are several
    clusters (the plan sets it for the Levenberg–Marquardt strategy, whose radius is 1/λ)."""

    def __init__(self, problem, clustering: ClusteringOptions, stba: StbaOptions, linear_options, solver=None, *,
                 holds_radius: bool = True):
        """``solver``: a cluster-diagonal solver with ClusterSchurSolver's interface (the distributed
        one); by default a :class:`ClusterSchurSolver` of ``problem``."""
        stba.validate()
        self.solver = solver if solver is not None else ClusterSchurSolver(
            problem, linear_options, cluster_solve=stba.cluster_solve, max_dense_cluster_size=stba.max_dense_cluster_size,
            model=stba.model, coarse_vectors=stba.coarse_vectors, dense_batch_bytes=int(stba.dense_batch_mb * 2**20),
            cluster_precision=stba.cluster_precision)
        cam_group = self.solver.c_name
        num = self.solver.num_cameras
        graph = camera_graph(self.solver.cam, self.solver.pt, num, weighting=clustering.edge_weighting)
        centres = camera_centres(problem, cam_group) if problem.parameter_groups[cam_group].block_size >= 6 else None
        # Γ = ∞ is one cluster of all cameras (STBA Appendix B), where STBA is exactly LM.
        self.single = not clustering.max_cluster_size
        self.clusterer = None if self.single else Clusterer(clustering, graph, centres, seed=stba.seed or 0)
        self.num_cameras = num
        self.stba = stba
        self.holds_radius = holds_radius
        self.split_steps_over = False  # TwoLevelFrom.ADAPTIVE: a split step fell short of the efficiency bound

    def state_dict(self) -> dict:
        """The clusterer's memory across iterations and whether the split steps are over (a
        checkpoint's ``components["clustering"]``)."""
        state = {} if self.clusterer is None else self.clusterer.state_dict()
        return {**state, "split_steps_over": self.split_steps_over} if self.split_steps_over else state

    def load_state_dict(self, state: dict) -> None:
        state = dict(state)
        self.split_steps_over = bool(state.pop("split_steps_over", False))
        if self.clusterer is not None and state:
            self.clusterer.load_state_dict(state)

    def used_options(self) -> dict[str, object]:
        """What this component ran with, for the summary's options used."""
        used: dict[str, object] = {"linear_solver": "cluster-schur"}
        if self.solver.used:
            used["sparse_library"] = self.solver.used
        if getattr(self.solver, "cluster_precision", None) == ClusterPrecision.FLOAT32:
            fallbacks = self.solver.num_precision_fallbacks
            used["stba_precision"] = ("float64 (one cluster: LM's reduced camera system)" if not self.solver.used_float32
                                      else "float32" + (f" ({fallbacks} cluster factorisations in float64: not positive "
                                                        "definite in float32)" if fallbacks else ""))
        return used

    def before_iteration(self, iteration: int, state: TrustRegionState | None, radius: float) -> float:
        """The loop's hook: draws (or keeps) this iteration's clustering from what ``state`` (the
        loop's state at the top of the iteration) records; returns the trust-region radius to use."""
        records = state.records if state is not None else []
        if self.single:
            if self.solver.num_clusters != 1:
                self.solver.set_clustering(np.zeros(self.num_cameras, dtype=np.int64))
        elif self.clusterer is not None:
            last = records[-1] if len(records) > 1 else None
            rule = self.stba.recluster
            keep = (rule != ReclusterRule.EVERY_ITERATION and last is not None and self.clusterer.labels is not None
                    and last.step_is_successful == (rule == ReclusterRule.AFTER_REJECTION))
            if not keep:
                self.solver.set_clustering(self.clusterer.next(iteration))
        if self.stba.coarse_vectors is not None and self.stba.two_level_from == TwoLevelFrom.FIRST_REJECTION:
            rejected = any(not r.step_is_successful for r in records[1:])
            self.solver.coarse_vectors = self.stba.coarse_vectors if rejected else None
        if self.stba.coarse_vectors is not None and self.stba.two_level_from == TwoLevelFrom.ADAPTIVE:
            # the split step was last tried, and fell short: the two-level step from now on
            self.split_steps_over = self.split_steps_over or self.solver.last_split_efficiency < self.stba.min_split_efficiency
            self.solver.min_split_efficiency = None if self.split_steps_over else self.stba.min_split_efficiency
        else:
            self.solver.min_split_efficiency = None
        if not self.single and self.stba.min_lambda > 0 and self.holds_radius:
            radius = min(radius, 1.0 / self.stba.min_lambda)
        lam = 1.0 / radius
        self.solver.correct = self.stba.correction and lam >= self.stba.min_lambda_for_correction
        return radius
