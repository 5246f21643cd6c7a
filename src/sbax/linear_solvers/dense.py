"""Dense Cholesky of the full damped normal equations: the reference every other solver is
tested against. Only for small problems (the matrix has (Σ k d)² entries)."""

from __future__ import annotations

import math
import weakref

import numpy as np
import torch
from scipy.linalg import get_lapack_funcs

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
    """(JᵀJ + D) Δ = −g by Cholesky of the dense matrix. JᵀJ and g are built once per
    linearization: a rejected step's retry at the same point only changes D. On the CPU the
    factorisation and the model decrease are NumPy's (a few microseconds on the small systems
    this solver is for, where each torch call costs more than the arithmetic); elsewhere torch's."""

    used = "dense-cholesky"

    def __init__(self, problem, options=None):
        self.problem = problem
        self.layout = TangentLayout(problem)

    # where JᵀJ's blocks land (normal_positions), found on the first use: a linearization that
    # has a dense J (DenseLinearization, on the CPU) never needs it
    _positions: list | None = None

    @property
    def positions(self) -> list:
        if self._positions is None:
            self._positions = normal_positions(self.problem, self.layout)
        return self._positions

    # False: torch's factorisation on the CPU too (the CUDA path, which the tests hold NumPy's to)
    use_numpy = True

    # (weak reference to the linearization, JᵀJ, g): weak, so the loop still frees the old
    # Jacobian before it builds the next one
    _normal: tuple | None = None

    def _normal_equations(self, lin):
        cached = self._normal
        if cached is None or cached[0]() is not lin:
            J = getattr(lin, "J", None) if self.use_numpy else None  # a DenseLinearization's (this layout's columns)
            if J is not None:
                H, g = J.T @ J, J.T @ lin.r
            else:
                H = dense_normal_matrix(lin, self.layout, self.positions)
                g = self.layout.flatten(lin.gradient)
                if H.device.type == "cpu" and self.use_numpy:
                    H, g = H.numpy(), g.numpy()
            cached = self._normal = (weakref.ref(lin), H, g)
        return cached[1], cached[2]

    def solve(self, lin, damping, eta: float = 0.1):
        H, g = self._normal_equations(lin)
        if isinstance(H, np.ndarray):
            names = self.layout.names
            d = (damping[names[0]].numpy().reshape(-1) if len(names) == 1
                 else np.concatenate([damping[n].numpy().reshape(-1) for n in names]))
            return self._solve_numpy(H, g, d)
        d = self.layout.flatten(damping)
        A = H.clone()
        A.diagonal().add_(d)
        L, info = torch.linalg.cholesky_ex(A)
        if int(info) != 0:
            return None, _not_positive(int(info))
        x = torch.cholesky_solve(-g[:, None], L)[:, 0]
        if not torch.isfinite(x).all():
            return None, _not_finite()
        return self.layout.unflatten(x), LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, "dense Cholesky")

    # LAPACK's potrf / potrs for one dtype, found once (the two calls are a few microseconds on
    # these small systems; NumPy's cholesky and solve wrappers cost ~10x that each)
    _lapack: tuple | None = None

    def _solve_numpy(self, H, g, d):
        A = H.copy()
        A.flat[:: A.shape[0] + 1] += d  # H + diag(d)
        if self._lapack is None or self._lapack[0] is not A.dtype:
            self._lapack = (A.dtype, *get_lapack_funcs(("potrf", "potrs"), (A,)))
        _, potrf, potrs = self._lapack
        # A is symmetric, so its C-ordered array read in Fortran order is A itself: no copy
        L, info = potrf(A.T, lower=1, overwrite_a=1, clean=0)
        if info != 0:
            return None, _not_positive(info if info > 0 else None)
        x, info = potrs(L, -g, lower=1) if g.size else (-g, 0)
        if info != 0:
            return None, _not_finite()
        # the model decrease −(gᵀΔ + ½ ΔᵀJᵀJΔ), here where JᵀJ is at hand (the loop's J Δ is a pass over J);
        # an entry of Δ that is not finite makes it not finite, so only then is Δ itself checked
        model = -float(g @ x + 0.5 * (x @ (H @ x)))
        if not math.isfinite(model) and not np.isfinite(x).all():
            return None, _not_finite()
        return (self.layout.unflatten_numpy(x),
                LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, "dense Cholesky", model_cost_change=model))


def _not_positive(minor: int | None) -> LinearSolverSummary:
    where = f": leading minor {minor} not positive" if minor is not None else ": the matrix is not positive definite"
    return LinearSolverSummary(LinearSolverTermination.FAILURE, 1, "dense Cholesky failed" + where)


def _not_finite() -> LinearSolverSummary:
    return LinearSolverSummary(LinearSolverTermination.FAILURE, 1, "dense solve produced non-finite values")
