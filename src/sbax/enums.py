"""The option values a person names: the ``StrEnum``\\s the options and the command line share.

They live here, in a module that imports nothing, so that :mod:`sbax.arguments` can take the
command line's ``choices`` from them without loading torch (``sbax --help`` and ``sbax info``
import no solver). Each is re-exported by the module of its component (``sbax.options.Method``,
``sbax.linear_solvers.LinearSolverType``, ...), as Ceres keeps its option enums in ``types.h``.
"""

from __future__ import annotations

from enum import StrEnum


class Method(StrEnum):
    LM = "lm"
    DOGLEG = "dogleg"
    STBA = "stba"
    DDLM = "ddlm"  # DeepLM's stochastic domain decomposition
    SGD = "sgd"  # first-order baselines (torch.optim), DeepLM Fig. 8
    RMSPROP = "rmsprop"
    ADAM = "adam"


class TrustRegionStrategyType(StrEnum):
    LEVENBERG_MARQUARDT = "levenberg-marquardt"
    DOGLEG = "dogleg"


class DoglegType(StrEnum):
    TRADITIONAL = "traditional"
    SUBSPACE = "subspace"


class StepAcceptance(StrEnum):
    MODEL_RATIO = "model-ratio"  # Ceres: valid only if the model decreases; accept when ρ > min_relative_decrease
    COST_DECREASE = "cost-decrease"  # STBA Algorithm 1: accept any step that lowers the cost


class DampingRule(StrEnum):
    CERES = "ceres"  # μ ← μ / max(1/3, 1 − (2ρ − 1)³) on success; μ ← μ/v, v ← 2v on failure
    STBA_PAPER = "stba-paper"  # λ ← λ/3 on any decrease, λ ← 3λ otherwise (STBA, Algorithm 1)


class LinearSolverType(StrEnum):
    DENSE = "dense"
    SPARSE_SCHUR = "sparse-schur"
    ITERATIVE_SCHUR = "iterative-schur"
    CG = "cg"
    # JᵀJ + D assembled sparse and factored whole (Ceres's SPARSE_NORMAL_CHOLESKY): problems with
    # nothing to eliminate (sbax.linear_solvers.sparse_cholesky)
    SPARSE_CHOLESKY = "sparse-cholesky"
    # STBA's cluster-diagonal Schur solver (sbax.linear_solvers.cluster_schur); it needs a
    # clustering every iteration, so STBA's plan builds it with its driver.
    CLUSTER_SCHUR = "cluster-schur"


class PreconditionerType(StrEnum):
    IDENTITY = "identity"
    JACOBI = "jacobi"
    SCHUR_JACOBI = "schur-jacobi"
    CLUSTER_JACOBI = "cluster-jacobi"


class OrderingType(StrEnum):
    AMD = "amd"
    METIS = "metis"
    NESDIS = "nesdis"
    NATURAL = "natural"
    DEFAULT = "default"  # CHOLMOD's own choice


class RotationUpdate(StrEnum):
    ADDITIVE = "additive"  # ω + δ, as BAL and Ceres's bundle_adjuster
    MANIFOLD = "manifold"  # Log(Exp(ω) Exp(δ))


class ClusteringType(StrEnum):
    STOCHASTIC = "stochastic"  # SGC, a new draw every iteration (STBA)
    FIXED = "fixed"  # one SGC draw for the whole solve (STBA-fixed)
    LOUVAIN = "louvain"  # greedy Louvain, deterministic (NSGC)
    KMEANS = "kmeans"  # k-means on camera centres, new random start every iteration
    NCUT = "ncut"  # normalised cut of a new random graph every iteration


class EdgeWeighting(StrEnum):
    COVISIBLE = "covisible"  # number of common points (STBA, Sec. 4.4)
    JACCARD = "jaccard"  # common / union (the public STBA code)


class DescriptorType(StrEnum):
    RIGID = "rigid"
    SIMILARITY = "similarity"


class SeparatorRule(StrEnum):
    POINTS = "points"  # the cluster group stays in blocks; a variable seen from two blocks is a separator
    PAPER = "paper"  # DeepLM Sec. 3.4: one random end of every edge between two blocks


class ClusterSolveType(StrEnum):
    DENSE = "dense"  # dense Cholesky per cluster, batched by size (large clusters: CHOLMOD)
    CHOLMOD = "cholmod"  # all clusters in one sparse CHOLMOD factorisation of the block-diagonal S'


class ClusterPrecision(StrEnum):
    """The floating-point type STBA's dense cluster matrices S'_k are stored and factored in; the
    right-hand sides, the steps, the model decrease and the costs are float64 either way."""

    FLOAT64 = "float64"
    FLOAT32 = "float32"  # half the buffer's bytes; a cluster whose float32 Cholesky fails is done in float64


class StepModel(StrEnum):
    SPLIT = "split"  # the split system the step minimises (Eq. 7 without the constraints)
    FULL = "full"  # the unsplit Gauss–Newton model of J, as for LM


class TwoLevelFrom(StrEnum):
    START = "start"  # the two-level step from the first iteration
    # the paper's split step while every step is accepted, the two-level step from the first
    # rejected one on: far from the solution (λ large, the split system nearly exact) the split
    # step is as good and costs about half
    FIRST_REJECTION = "first-rejection"
    # the split step while it achieves at least ``min_split_efficiency`` of LM's model decrease (a
    # lower bound measured at each step: ClusterSchurSolver.split_step_efficiency), the two-level
    # step (which starts from the split one, in the same iteration) from the first step that does not
    ADAPTIVE = "adaptive"


class ReclusterRule(StrEnum):
    EVERY_ITERATION = "every-iteration"  # Algorithm 1: a new clustering at the top of every iteration
    AFTER_REJECTION = "after-rejection"  # keep the clustering while steps succeed, redraw after a rejection
    # public code (StochasticBAProblem::Solve): a new clustering with each new linearisation, i.e.
    # after an accepted step; a rejected step is retried on the same clustering with a larger λ
    AFTER_SUCCESS = "after-success"
