"""Dense Cholesky of the full damped normal equations: the reference every other solver is
tested against. Only for small problems (the matrix has (Σ k d)² entries)."""

from __future__ import annotations

import torch

from sbax.evaluator import widened
from sbax.linear_solvers.base import LinearSolver, LinearSolverSummary, LinearSolverTermination, TangentLayout


def normal_positions(problem, layout: TangentLayout) -> list[list[list[torch.Tensor]]]:
    """Per residual group and argument pair (a, b): where the entries of J_aᵀ J_b ``[q, d_a, d_b]``
    land in the flattened ``[n, n]`` matrix (they depend only on the index arrays)."""
    out = []
    for rg in problem.residual_groups:
        cols = [layout.scalar_index(arg, idx) for arg, idx in zip(rg.arguments, rg.indices)]
        out.append([[(ca[:, :, None] * layout.size + cb[:, None, :]).reshape(-1) for cb in cols] for ca in cols])
    return out


def dense_normal_matrix(lin, layout: TangentLayout, positions=None) -> torch.Tensor:
    """JᵀJ as a dense matrix, assembled block by block (vectorised); ``positions`` from
    :func:`normal_positions` (computed here when not given)."""
    first = next(iter(lin.problem.parameter_groups.values())).values
    H = torch.zeros(layout.size, layout.size, dtype=first.dtype, device=first.device)
    flat = H.view(-1)
    if positions is None:
        positions = normal_positions(lin.problem, layout)
    for gl, pos in zip(lin.groups, positions):
        Js = [widened(J, H) for J in gl.jacobians]  # float32 storage: widened to the matrix's dtype
        for a, Ja in enumerate(Js):
            for b, Jb in enumerate(Js):
                blocks = Ja.transpose(1, 2) @ Jb  # [q, da, db]
                flat.index_add_(0, pos[a][b], blocks.reshape(-1))
    return H


class DenseSolver(LinearSolver):
    used = "dense-cholesky"

    def __init__(self, problem, options=None):
        self.layout = TangentLayout(problem)
        self.positions = normal_positions(problem, self.layout)

    def solve(self, lin, damping, eta: float = 0.1):
        H = dense_normal_matrix(lin, self.layout, self.positions)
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
