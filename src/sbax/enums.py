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
