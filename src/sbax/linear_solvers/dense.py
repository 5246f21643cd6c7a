"""Dense Cholesky of the full damped normal equations: the reference every other solver is
tested against. Only for small problems (the matrix has (Σ k d)² entries)."""

from __future__ import annotations

import torch

from sbax.linear_solvers.base import LinearSolver, LinearSolverSummary, LinearSolverTermination, TangentLayout


def dense_normal_matrix(lin, layout: TangentLayout) -> torch.Tensor:
    """JᵀJ as a dense matrix, assembled block by block (vectorised)."""
    first = next(iter(lin.problem.parameter_groups.values())).values
    H = torch.zeros(layout.size, layout.size, dtype=first.dtype, device=first.device)
    flat = H.view(-1)
    for gl in lin.groups:
        cols = [layout.scalar_index(arg, idx) for arg, idx in zip(gl.group.arguments, gl.group.indices)]
        for a, (Ja, ca) in enumerate(zip(gl.jacobians, cols)):
            for b, (Jb, cb) in enumerate(zip(gl.jacobians, cols)):
                blocks = Ja.transpose(1, 2) @ Jb  # [q, da, db]
                pos = ca[:, :, None] * layout.size + cb[:, None, :]
                flat.index_add_(0, pos.reshape(-1), blocks.reshape(-1))
    return H


class DenseSolver(LinearSolver):
    used = "dense-cholesky"

    def __init__(self, problem, options=None):
        self.layout = TangentLayout(problem)

    def solve(self, lin, damping, eta: float = 0.1):
        H = dense_normal_matrix(lin, self.layout)
        H.diagonal().add_(self.layout.flatten(damping))
        g = self.layout.flatten(lin.gradient)
        L, info = torch.linalg.cholesky_ex(H)
        if int(info) != 0:
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1,
                                             f"dense Cholesky failed: leading minor {int(info)} not positive")
        x = torch.cholesky_solve(-g[:, None], L)[:, 0]
        if not torch.isfinite(x).all():
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1,
                                             "dense solve produced non-finite values")
        return self.layout.unflatten(x), LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, "dense Cholesky")
