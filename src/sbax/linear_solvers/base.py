"""Linear solvers for the damped normal equations (JᵀJ + diag(d)) Δ = −g.

Every solver takes a :class:`~sbax.evaluator.Linearization`, the damping diagonal ``d``
(one ``[k, d]`` tensor per parameter group, in the problem's own tangent coordinates) and
per-call options, and returns the step (one tensor per group) and a summary.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import cast

import torch

from sbax.enums import LinearSolverType as LinearSolverType
from sbax.enums import OrderingType as OrderingType
from sbax.enums import PreconditionerType as PreconditionerType


class LinearSolverTermination(StrEnum):
    SUCCESS = "SUCCESS"
    NO_CONVERGENCE = "NO_CONVERGENCE"
    FAILURE = "FAILURE"  # e.g. not positive definite: the step is invalid


@dataclass(frozen=True, kw_only=True)
class LinearSolverOptions:
    """Options fixed for the life of a linear solver."""

    type: LinearSolverType = LinearSolverType.SPARSE_SCHUR
    preconditioner: PreconditionerType = PreconditionerType.SCHUR_JACOBI
    ordering: OrderingType = OrderingType.DEFAULT  # a banded S in its own order (schur.banded), else CHOLMOD tries AMD and METIS
    sparse_library: str = "cholmod"  # cholmod | scipy
    min_num_iterations: int = 0  # PCG
    max_num_iterations: int = 500  # PCG, Ceres's max_linear_solver_iterations
    r_tolerance: float = 0.0  # PCG: also stop once |r| <= r_tolerance |b| (Ceres's r_tolerance)
    # A solve's plan sets this from ExecutionOptions.num_threads, its one owner (give it here only
    # to a linear solver used on its own): the chunks of the kernels (sbax.chunking).
    num_threads: int = 2
    cluster_size: int = 16  # cameras per cluster for the cluster-Jacobi preconditioner
    seed: int | None = None  # deprecated alias of SolverOptions.seed (None: that one, as a solve's plan sets it)

    def validate(self) -> None:
        LinearSolverType(self.type)
        PreconditionerType(self.preconditioner)
        OrderingType(self.ordering)
        if self.sparse_library not in ("cholmod", "scipy"):
            raise ValueError(f"sparse_library must be cholmod or scipy, got {self.sparse_library!r}")
        if self.max_num_iterations < 1:
            raise ValueError(f"max_num_iterations must be >= 1, got {self.max_num_iterations}")
        if self.min_num_iterations < 0 or self.min_num_iterations > self.max_num_iterations:
            raise ValueError(f"min_num_iterations must be in [0, max_num_iterations], got {self.min_num_iterations}")
        if self.num_threads < 1:
            raise ValueError(f"num_threads must be >= 1, got {self.num_threads}")
        if self.cluster_size < 1:
            raise ValueError(f"cluster_size must be >= 1, got {self.cluster_size}")


@dataclass
class LinearSolverSummary:
    termination: LinearSolverTermination
    num_iterations: int = 1
    message: str = ""
    # The decrease of the quadratic model the step minimises, when that is not the Gauss–Newton
    # model of J (STBA's split model); the trust-region loop then judges the step against it.
    model_cost_change: float | None = None


class LinearSolver:
    """Base class: ``solve(linearization, damping, eta) -> (step, summary)``."""

    #: what the solver actually used (e.g. "cholmod" or "scipy" after a fallback)
    used: str = ""
    #: the clusters the system was split into (STBA's cluster-diagonal solvers), else None
    num_clusters: int | None = None

    def solve(self, lin, damping: dict[str, torch.Tensor], eta: float = 0.1):
        raise NotImplementedError

    def used_options(self) -> dict[str, object]:
        """What this solver ran with, for the summary's options used (after the solve)."""
        return {"sparse_library": self.used} if self.used else {}


class TangentLayout:
    """Flattens per-group tangent tensors into one vector and back (group order of the problem)."""

    def __init__(self, problem, names=None):
        self.names = list(names if names is not None else problem.parameter_groups)
        self.shapes = {n: tuple(problem.parameter_groups[n].values.shape) for n in self.names}
        self.offsets = {}
        total = 0
        for n in self.names:
            self.offsets[n] = total
            k, d = self.shapes[n]
            total += k * d
        self.size = total

    def flatten(self, parts: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([parts[n].reshape(-1) for n in self.names])

    def unflatten(self, vec: torch.Tensor) -> dict[str, torch.Tensor]:
        out = {}
        for n in self.names:
            k, d = self.shapes[n]
            o = self.offsets[n]
            out[n] = vec[o : o + k * d].reshape(k, d)
        return out

    def unflatten_numpy(self, vec) -> dict[str, torch.Tensor]:
        """:meth:`unflatten` of a NumPy vector: CPU tensors that share its memory (NumPy's slicing
        and reshaping cost less than torch's on the small vectors this is for)."""
        out = {}
        for n in self.names:
            k, d = self.shapes[n]
            o = self.offsets[n]
            out[n] = torch.from_numpy(vec[o : o + k * d].reshape(k, d))
        return out

    def scalar_index(self, name: str, idx: torch.Tensor) -> torch.Tensor:
        """[q, d] scalar columns of blocks ``idx`` of group ``name``."""
        k, d = self.shapes[name]
        return self.offsets[name] + idx[:, None] * d + torch.arange(d, device=idx.device)


def dot(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> torch.Tensor:
    """aᵀb of two vectors held as dicts of tensors with the same keys and shapes."""
    return cast(torch.Tensor, sum((a[n] * b[n]).sum() for n in a))
