"""What the trust-region loop needs from its parts, and nothing more (``typing.Protocol``).

The loop (:class:`~sbax.minimizers.trust_region.TrustRegionMinimizer`) evaluates the cost at a
point and linearises there (:class:`EvaluatorLike`); from a linearisation it reads the gradient,
the Jacobian's column norms (Jacobi scaling) and products J·Δ with the residuals of each group
(the model decrease) (:class:`LinearizationLike`); a linear solver returns a step for the damped
system and says how many clusters it split it into, if any (:class:`LinearSolverLike`). The local
:class:`~sbax.evaluator.Evaluator` and the sharded one of :mod:`sbax.distributed.stba` are both
evaluators in this sense, every :class:`~sbax.linear_solvers.base.LinearSolver` a linear solver.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import torch

from sbax.linear_solvers.base import LinearSolverSummary

Values = dict[str, torch.Tensor]


class ResidualBlockLike(Protocol):
    residuals: torch.Tensor  # [q, r] of one residual group at the linearisation point


class LinearizationLike(Protocol):
    @property
    def groups(self) -> Sequence[ResidualBlockLike]: ...

    @property
    def gradient(self) -> Values: ...

    def jacobian_column_norms_squared(self) -> Values: ...

    def j(self, x: Values) -> list[torch.Tensor]: ...


class EvaluatorLike(Protocol):
    def cost(self, values: Values) -> torch.Tensor | float: ...

    def linearize(self, values: Values) -> LinearizationLike: ...


class LinearSolverLike(Protocol):
    num_clusters: int | None  # the clusters of a cluster-diagonal solver (STBA), else None

    def solve(self, lin, damping: Values, eta: float = 0.1) -> tuple[Values | None, LinearSolverSummary]: ...
