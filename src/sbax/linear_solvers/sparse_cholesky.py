"""Sparse Cholesky of the full damped normal equations (Ceres's ``SPARSE_NORMAL_CHOLESKY``).

For a problem with nothing to eliminate (a pose graph, a chained Rosenbrock function) the damped
normal equations (JᵀJ + diag(d)) Δ = −g are sparse: entry (u, v) of JᵀJ is non-zero only where
one residual uses both scalar parameters u and v. That pattern depends only on the index arrays,
so it is found once (:class:`NormalStructure`): every entry of every block product J_aᵀ J_b of a
residual row is given its position in the lower triangle's compressed columns. Each iteration
then forms the block products (one batched matmul per argument pair), adds them into those
positions (one ``bincount``), adds the damping on the diagonal and runs one numeric CHOLMOD
factorisation (the symbolic analysis, with its fill-reducing ordering, done once). Without
scikit-sparse, SciPy's sparse LU solves the same matrix (``used = "scipy"``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from sbax.evaluator import widened
from sbax.linear_solvers.base import (
    LinearSolver,
    LinearSolverOptions,
    LinearSolverSummary,
    LinearSolverTermination,
    OrderingType,
    TangentLayout,
)
from sbax.linear_solvers.schur import _cholmod, sparse_library_used


class NormalStructure:
    """The lower triangle of JᵀJ's pattern, in CSC, and where each block entry adds into it.

    ``pairs``: per (residual group, argument a, argument b) the flat indices of the entries of
    the ``[q, d_a, d_b]`` block products that lie in the lower triangle; ``inverse``: their
    positions in the CSC value array (concatenated in the order of ``pairs``); ``diagonal``:
    the position of each scalar parameter's diagonal entry."""

    def __init__(self, problem):
        self.layout = layout = TangentLayout(problem)
        n = layout.size
        keys, self.pairs = [], []
        for g, rg in enumerate(problem.residual_groups):
            cols = [layout.scalar_index(arg, idx.cpu()).numpy().astype(np.int64) for arg, idx in zip(rg.arguments, rg.indices)]
            for a, ca in enumerate(cols):
                for b, cb in enumerate(cols):
                    rows = np.broadcast_to(ca[:, :, None], (ca.shape[0], ca.shape[1], cb.shape[1])).reshape(-1)
                    columns = np.broadcast_to(cb[:, None, :], (cb.shape[0], ca.shape[1], cb.shape[1])).reshape(-1)
                    lower = np.flatnonzero(rows >= columns)
                    self.pairs.append((g, a, b, torch.from_numpy(lower)))
                    keys.append(columns[lower] * n + rows[lower])
        diagonal_keys = np.arange(n, dtype=np.int64) * (n + 1)  # every diagonal, used or not (the damping)
        unique, inverse = np.unique(np.concatenate([*keys, diagonal_keys]), return_inverse=True)
        num_entries = sum(k.shape[0] for k in keys)
        self.inverse = inverse[:num_entries]
        self.diagonal = inverse[num_entries:]
        self.nnz = unique.shape[0]
        self.indices = (unique % n).astype(np.int32)
        self.indptr = np.searchsorted(unique // n, np.arange(n + 1)).astype(np.int32)
        self.size = n

    def matrix(self, lin, damping) -> sp.csc_matrix:
        """The lower triangle of JᵀJ + diag(d) at ``lin`` as an n × n CSC matrix."""
        parts = []
        for g, a, b, lower in self.pairs:
            gl = lin.groups[g]
            Ja, Jb = (widened(J, gl.residuals) for J in (gl.jacobians[a], gl.jacobians[b]))  # float32 storage: widened
            blocks = Ja.transpose(1, 2) @ Jb  # [q, d_a, d_b]
            parts.append(blocks.reshape(-1)[lower.to(blocks.device)])
        entries = torch.cat(parts).detach().cpu().to(torch.float64).numpy() if parts else np.zeros(0)
        values = np.bincount(self.inverse, weights=entries, minlength=self.nnz)
        values[self.diagonal] += self.layout.flatten(damping).detach().cpu().to(torch.float64).numpy()
        A = sp.csc_matrix((values, self.indices, self.indptr), shape=(self.size, self.size), copy=False)
        A.has_sorted_indices = True
        return A


class SparseCholeskySolver(LinearSolver):
    """JᵀJ + diag(d) assembled sparse and factored with CHOLMOD (SciPy's LU without it)."""

    def __init__(self, problem, options: LinearSolverOptions | None = None):
        self.options = options or LinearSolverOptions()
        self.factor = None
        self.used = sparse_library_used(self.options)
        self.structure = NormalStructure(problem)

    def _solve(self, A: sp.csc_matrix, rhs: np.ndarray) -> np.ndarray:
        if self.used == "cholmod":
            if self.factor is None:
                self.factor = _cholmod.analyze(A, ordering_method=OrderingType(self.options.ordering).value)
            self.factor.cholesky_inplace(A)
            return self.factor(rhs)
        from scipy.sparse.linalg import splu

        full = (A + A.T - sp.diags(A.diagonal())).tocsc()
        return splu(full).solve(rhs)

    def solve(self, lin, damping, eta: float = 0.1):
        st = self.structure
        A = st.matrix(lin, damping)
        rhs = -st.layout.flatten(lin.gradient).detach().cpu().to(torch.float64).numpy()
        try:
            x = np.asarray(self._solve(A, rhs)).reshape(-1)
        except Exception as exc:  # CholmodNotPositiveDefiniteError, a singular LU
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1, f"factorisation failed: {exc}")
        if not np.all(np.isfinite(x)):
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 1, "factorisation produced non-finite values")
        step = st.layout.unflatten(torch.from_numpy(x).to(lin.cost.device, lin.cost.dtype))
        return step, LinearSolverSummary(LinearSolverTermination.SUCCESS, 1, f"sparse Cholesky ({self.used})")
