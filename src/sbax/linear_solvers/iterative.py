"""Iterative solvers: preconditioned conjugate gradients on the implicit reduced camera
system (iterative Schur) and on the full normal equations (DeepLM's solver).

Implicit Schur (Agarwal et al., "Bundle Adjustment in the Large", 2010): S is never formed;
S x = (B + D_f) x − E C⁻¹ Eᵀ x is evaluated through the Jacobian blocks, two passes over
the observations per product. Preconditioners: Jacobi (block diagonal of B + D_f),
Schur-Jacobi (block diagonal of S), cluster-Jacobi (Kushal & Agarwal, CVPR 2012: the
diagonal blocks of S restricted to clusters of cameras that see many points in common).

Stopping follows Ceres's conjugate gradients: with Q(x) = ½ xᵀ A x − bᵀ x, stop at
iteration i once i (Q_i − Q_{i−1}) / Q_i < η (Nash & Sofer's truncated-Newton rule; η is
the LM strategy's forcing sequence, 0.1 by default), or when ‖r‖ reaches zero, or after
``max_num_iterations``.

All of it is torch, so it runs on CPU and CUDA alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sbax.chunking import MIN_PARALLEL_PCG_POINTS, num_chunks
from sbax.evaluator import j_rows, jt_rows_into, widened
from sbax.linear_solvers.base import (
    LinearSolver,
    LinearSolverOptions,
    LinearSolverSummary,
    LinearSolverTermination,
    PreconditionerType,
    dot,
)


@dataclass
class PCGResult:
    x: dict
    iterations: int
    termination: LinearSolverTermination
    message: str


def pcg(apply_A, b: dict, apply_M, *, eta: float, max_iterations: int, min_iterations: int = 0,
        r_tolerance: float = 0.0) -> PCGResult:
    """Preconditioned CG on dicts of tensors, with Ceres's η-based stopping and, as Ceres's
    ``r_tolerance``, stopping once ‖r‖ ≤ r_tolerance ‖b‖."""
    x = {n: torch.zeros_like(v) for n, v in b.items()}
    r = {n: v.clone() for n, v in b.items()}
    norm_b = float(torch.sqrt(dot(b, b)))
    if norm_b == 0.0:
        return PCGResult(x, 0, LinearSolverTermination.SUCCESS, "zero right-hand side")
    z = apply_M(r)
    p = {n: v.clone() for n, v in z.items()}
    rz = dot(r, z)
    Q0 = 0.0
    for it in range(1, max_iterations + 1):
        Ap = apply_A(p)
        pAp = dot(p, Ap)
        if not (float(pAp) > 0.0) or not np.isfinite(float(pAp)):
            if it == 1:
                return PCGResult(x, it, LinearSolverTermination.FAILURE,
                                 f"matrix is not positive definite (pᵀAp = {float(pAp):.3e})")
            return PCGResult(x, it, LinearSolverTermination.SUCCESS, "stopped at loss of positive curvature")
        alpha = rz / pAp
        for n in x:
            x[n].add_(alpha * p[n])
            r[n].sub_(alpha * Ap[n])
        # Q(x) = -½ xᵀ(b + r) for A x = b - r
        Q1 = -0.5 * float(dot(x, {n: b[n] + r[n] for n in b}))
        zeta = it * (Q1 - Q0) / Q1 if Q1 != 0 else 0.0
        if eta > 0 and zeta < eta and it >= min_iterations:
            return PCGResult(x, it, LinearSolverTermination.SUCCESS,
                             f"iteration {it}: i (Q_i - Q_i-1)/Q_i = {zeta:.3e} < eta = {eta:.1e}")
        Q0 = Q1
        norm_r = float(torch.sqrt(dot(r, r)))
        if norm_r <= r_tolerance * norm_b and it >= min_iterations:
            return PCGResult(x, it, LinearSolverTermination.SUCCESS,
                             f"iteration {it}: |r| = {norm_r:.3e} <= {r_tolerance:.1e} |b|")
        z = apply_M(r)
        rz_new = dot(r, z)
        beta = rz_new / rz
        rz = rz_new
        for n in p:
            p[n] = z[n] + beta * p[n]
    return PCGResult(x, max_iterations, LinearSolverTermination.NO_CONVERGENCE,
                     f"reached max_num_iterations = {max_iterations}")


def _block_inverse(blocks: torch.Tensor, diag: torch.Tensor) -> torch.Tensor:
    """(blocks + diag(diag))⁻¹ batched, [k, d, d]; singular blocks fall back to the diagonal."""
    A = blocks + torch.diag_embed(diag)
    L, info = torch.linalg.cholesky_ex(A)
    inv = torch.cholesky_inverse(L)
    bad = info != 0
    if bad.any():
        d = torch.clamp(A[bad].diagonal(dim1=-2, dim2=-1), min=1e-300)
        inv[bad] = torch.diag_embed(1.0 / d)
    return inv


def _apply_blocks(inv: dict, r: dict) -> dict:
    return {n: torch.einsum("kab,kb->ka", inv[n], r[n]) for n in r}


class ImplicitSchur:
    """Products with S = B + D_f − E C⁻¹ Eᵀ through the Jacobian blocks (one residual group);
    the compiled product splits the points as :mod:`sbax.chunking` says for ``num_threads``."""

    def __init__(self, problem, lin, damping, *, num_threads: int, order_ptr=None):
        """``order_ptr`` (:func:`point_order`): the observations ordered by point; with it, where the
        numba kernels serve (:meth:`_kernel_applies`), the point blocks, the products, the right-hand side
        and the back substitution run compiled, point by point, with no [q, ·] temporary (the point
        blocks and the back substitution are STBA's kernels, :mod:`sbax.kernels.cluster`)."""
        self.num_threads = num_threads
        e_name = problem.eliminate
        if e_name is None:
            raise ValueError("iterative Schur needs an eliminated parameter group")
        if len(lin.groups) != 1:
            raise ValueError("iterative Schur supports one residual group; use --linear-solver cg")
        self.e_name = e_name
        self.gl = lin.groups[0]
        rg = self.gl.group
        self.rg = rg
        self.e_pos = rg.arguments.index(e_name)
        self.f_pos = [k for k, a in enumerate(rg.arguments) if a != e_name]
        self.f_names = [n for n in problem.parameter_groups if n != e_name]
        self.damping = damping
        # The products' dtype: the parameters'. The blocks may be stored narrower (float32 storage in a
        # float64 solve): every product below widens them as it reads them (sbax.evaluator.j_rows, jt_rows_into).
        self.dtype = dt = damping[e_name].dtype
        V = self.gl.jacobians[self.e_pos]
        self.V = V
        e_idx = rg.indices[self.e_pos]
        self.e_idx = e_idx
        self.lin = lin
        if order_ptr is not None and self._kernel_applies():
            from sbax.kernels.cluster import physical_point_inverses

            order, ptr, _ = order_ptr
            Cinv, self.ok = physical_point_inverses(V.contiguous().numpy(), order, ptr, damping[e_name].contiguous().numpy())
            self.Cinv = torch.from_numpy(Cinv)
            self.compiled(order_ptr)
            return
        ge = problem.parameter_groups[e_name]
        C = torch.zeros(ge.num_blocks, ge.block_size, ge.block_size, dtype=dt, device=V.device)
        if V.dtype == dt:
            C.index_add_(0, e_idx, V.transpose(1, 2) @ V)
        else:  # chunk by chunk, widened: no [q, e, e] temporary
            for a in range(0, V.shape[0], self.CHUNK):
                Vc = V[a:a + self.CHUNK].to(dt)
                C.index_add_(0, e_idx[a:a + self.CHUNK], Vc.transpose(1, 2) @ Vc)
        C = C + torch.diag_embed(damping[e_name])
        L, info = torch.linalg.cholesky_ex(C)
        self.ok = bool((info == 0).all())
        self.Cinv = torch.cholesky_inverse(L)

    def _chunks(self, num_points: int) -> int:
        return num_chunks(num_points, self.num_threads, parallel_from=MIN_PARALLEL_PCG_POINTS)

    def _jf(self, x):
        y = torch.zeros_like(self.gl.residuals)
        for k in self.f_pos:
            y += j_rows(self.gl.jacobians[k], x[self.rg.arguments[k]], self.rg.indices[k])
        return y

    def _jft(self, y):
        out = {n: torch.zeros_like(self.damping[n]) for n in self.f_names}
        for k in self.f_pos:
            arg = self.rg.arguments[k]
            jt_rows_into(out[arg], self.rg.indices[k], self.gl.jacobians[k], y, num_threads=self.num_threads)
        return out

    def _c_inv_vt(self, y):
        z = torch.zeros(self.Cinv.shape[0], self.Cinv.shape[1], dtype=y.dtype, device=y.device)
        jt_rows_into(z, self.e_idx, self.V, y, num_threads=self.num_threads)
        return torch.einsum("nab,nb->na", self.Cinv, z)

    def _kernel_applies(self) -> bool:
        """The numba kernels serve: CPU, float64 products (blocks stored in float64 or float32, which
        they widen), one camera-side argument, 3-d points."""
        from sbax import kernels

        return (len(self.f_pos) == 1 and self.V.shape[2] == 3 and kernels.use_kernels(self.V)
                and self.dtype == torch.float64 and self.V.dtype in (torch.float32, torch.float64)
                and self.gl.jacobians[self.f_pos[0]].dtype in (torch.float32, torch.float64))

    def compiled(self, order_ptr):
        """Switches ``apply``, ``rhs`` and ``back_substitute`` to the numba kernels where they serve
        (:meth:`_kernel_applies`); ``order_ptr`` from :func:`point_order`."""
        if not self._kernel_applies():
            return self
        from sbax.kernels.cluster import point_back_substitute
        from sbax.kernels.schur import implicit_schur_apply, implicit_schur_rhs

        order, ptr, max_track = order_ptr
        name = self.rg.arguments[self.f_pos[0]]
        W = self.gl.jacobians[self.f_pos[0]].contiguous().numpy()
        V = self.V.contiguous().numpy()
        Cinv = self.Cinv.contiguous().numpy()
        cam = self.rg.indices[self.f_pos[0]].numpy()
        damp = self.damping[name].contiguous().numpy()
        damp_e = self.damping[self.e_name].contiguous().numpy()
        chunks = self._chunks(Cinv.shape[0])
        g, e_name = self.lin.gradient, self.e_name  # the closures below hold no reference to self (no cycle)

        def apply(x):
            y = implicit_schur_apply(W, V, Cinv, ptr, order, cam, damp, x[name].contiguous().numpy(), chunks, max_track)
            return {name: torch.from_numpy(y)}

        def rhs():
            return {name: torch.from_numpy(implicit_schur_rhs(
                W, V, Cinv, ptr, order, cam, g[name].contiguous().numpy(), g[e_name].contiguous().numpy(), chunks))}

        def back_substitute(df):  # STBA's Eq. 15 kernel: C_p rebuilt point by point, no [q, ·] array
            out = np.empty((Cinv.shape[0], 3))
            point_back_substitute(W, V, order, ptr, cam, damp_e, g[e_name].contiguous().numpy(),
                                  df[name].contiguous().numpy(), out)
            return torch.from_numpy(out)

        self.apply, self.rhs, self.back_substitute = apply, rhs, back_substitute
        return self

    def apply(self, x):
        y = self._jf(x)
        u = self._c_inv_vt(y)
        v = j_rows(self.V, u, self.e_idx)
        out = self._jft(y - v)
        return {n: out[n] + self.damping[n] * x[n] for n in out}

    def rhs(self):
        """−g_f + E C⁻¹ g_e."""
        g = self.lin.gradient
        ge = g[self.e_name]
        u = torch.einsum("nab,nb->na", self.Cinv, ge)
        v = j_rows(self.V, u, self.e_idx)
        Ecg = self._jft(v)
        return {n: -g[n] + Ecg[n] for n in self.f_names}

    def back_substitute(self, df):
        y = self._jf(df)
        z = torch.zeros_like(self.lin.gradient[self.e_name])
        jt_rows_into(z, self.e_idx, self.V, y, num_threads=self.num_threads)
        return torch.einsum("nab,nb->na", self.Cinv, -self.lin.gradient[self.e_name] - z)

    CHUNK = 1 << 17  # residuals per chunk of the [q, d, d] products below (bounded temporaries)

    def _compiled_blocks(self, with_schur: bool):
        """The camera diagonal blocks from the numba kernel, or None when it does not apply."""
        if not self._kernel_applies():
            return None
        from sbax.kernels.schur import camera_diagonal_blocks

        k = self.f_pos[0]
        name = self.rg.arguments[k]
        m = self.lin.problem.parameter_groups[name].num_blocks
        q = self.V.shape[0]
        blocks = camera_diagonal_blocks(
            self.gl.jacobians[k].contiguous().numpy(), self.V.contiguous().numpy(), self.Cinv.contiguous().numpy(),
            self.rg.indices[k].numpy(), self.e_idx.numpy(), m, with_schur, 2 if q > 100_000 else 1,
        )
        return {name: torch.from_numpy(blocks)}

    def block_diagonal_b(self):
        compiled = self._compiled_blocks(False)
        if compiled is not None:
            return compiled
        out = {n: None for n in self.f_names}
        for n in self.f_names:
            g = self.lin.problem.parameter_groups[n]
            out[n] = torch.zeros(g.num_blocks, g.block_size, g.block_size, dtype=g.values.dtype, device=g.values.device)
        for k in self.f_pos:
            J = self.gl.jacobians[k]
            idx = self.rg.indices[k]
            for a in range(0, J.shape[0], self.CHUNK):
                Jc = widened(J[a : a + self.CHUNK], out[self.rg.arguments[k]])
                out[self.rg.arguments[k]].index_add_(0, idx[a : a + self.CHUNK], Jc.transpose(1, 2) @ Jc)
        return out

    def block_diagonal_s(self):
        """Diagonal blocks of S: B_cc − Σ_{i in c} E_i C⁻¹ E_iᵀ (duplicate observations of a point in one
        camera are ignored)."""
        compiled = self._compiled_blocks(True)
        if compiled is not None:
            return compiled
        out = self.block_diagonal_b()
        for k in self.f_pos:
            J = self.gl.jacobians[k]
            idx = self.rg.indices[k]
            for a in range(0, J.shape[0], self.CHUNK):
                b = a + self.CHUNK
                E = widened(J[a:b], self.Cinv).transpose(1, 2) @ widened(self.V[a:b], self.Cinv)  # [chunk, d, e]
                out[self.rg.arguments[k]].index_add_(0, idx[a:b], -(E @ self.Cinv[self.e_idx[a:b]] @ E.transpose(1, 2)))
        return out


def camera_clusters(rg, f_arg_pos: int, e_pos: int, num_blocks: int, cluster_size: int) -> np.ndarray:
    """Greedy clusters of camera blocks by co-visibility (for cluster-Jacobi): cameras are
    visited in order and each joins the open cluster it shares most points with."""
    cams = rg.indices[f_arg_pos].cpu().numpy()
    pts = rg.indices[e_pos].cpu().numpy()
    import scipy.sparse as sp

    M = sp.csr_matrix((np.ones(cams.shape[0]), (cams, pts)), shape=(num_blocks, int(pts.max()) + 1 if pts.size else 1))
    M.data[:] = 1.0
    G = (M @ M.T).tocsr()
    label = np.full(num_blocks, -1, dtype=np.int64)
    sizes: list[int] = []
    for c in np.argsort(-np.asarray(G.sum(1)).ravel(), kind="stable"):
        if label[c] >= 0:
            continue
        label[c] = len(sizes)
        sizes.append(1)
        row = G.getrow(c)
        order = row.indices[np.argsort(-row.data, kind="stable")]
        for nb in order:
            if sizes[-1] >= cluster_size:
                break
            if label[nb] < 0:
                label[nb] = label[c]
                sizes[-1] += 1
    return label


def point_order(e_idx: np.ndarray, num_points: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(order, ptr, longest track): the observations of point p are order[ptr[p]:ptr[p+1]], in their
    original order (a stable sort), as the compiled Schur kernels read them."""
    order = np.argsort(e_idx, kind="stable").astype(np.int32 if e_idx.shape[0] < 2**31 else np.int64)
    counts = np.bincount(e_idx, minlength=num_points)
    ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return order, ptr, int(counts.max()) if counts.size else 1


class IterativeSchurSolver(LinearSolver):
    """PCG on the implicit reduced camera system."""

    def __init__(self, problem, options: LinearSolverOptions | None = None):
        self.options = options or LinearSolverOptions()
        self.problem = problem
        self.used = f"pcg/{self.options.preconditioner}"
        self._clusters = None
        self._order = None

    def _point_order(self, lin):
        """The observations ordered by point (:func:`point_order`), made at the first solve and kept."""
        if self._order is None:
            e_name = self.problem.eliminate
            if e_name is None or len(lin.groups) != 1 or e_name not in lin.groups[0].group.arguments:
                return None  # ImplicitSchur refuses these with its own message
            rg = lin.groups[0].group
            e_idx = rg.indices[rg.arguments.index(e_name)].cpu().numpy()
            self._order = point_order(e_idx, self.problem.parameter_groups[e_name].num_blocks)
        return self._order

    def solve(self, lin, damping, eta: float = 0.1):
        S_op = ImplicitSchur(self.problem, lin, damping, num_threads=self.options.num_threads,
                             order_ptr=self._point_order(lin))
        if not S_op.ok:
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, 0,
                                             "a point block C_p is not positive definite")
        kind = self.options.preconditioner
        if kind == PreconditionerType.IDENTITY:
            apply_M = lambda r: r  # noqa: E731
        elif kind == PreconditionerType.JACOBI:
            blocks = S_op.block_diagonal_b()
            inv = {n: _block_inverse(blocks[n], damping[n]) for n in blocks}
            apply_M = lambda r: _apply_blocks(inv, r)  # noqa: E731
        elif kind == PreconditionerType.CLUSTER_JACOBI and len(S_op.f_pos) == 1:
            apply_M = self._cluster_jacobi(S_op, damping)
        else:  # Schur-Jacobi (and cluster-Jacobi with several camera-side arguments)
            blocks = S_op.block_diagonal_s()
            inv = {n: _block_inverse(blocks[n], damping[n]) for n in blocks}
            apply_M = lambda r: _apply_blocks(inv, r)  # noqa: E731
        res = pcg(S_op.apply, S_op.rhs(), apply_M, eta=eta, max_iterations=self.options.max_num_iterations,
                  min_iterations=self.options.min_num_iterations, r_tolerance=self.options.r_tolerance)
        if res.termination == LinearSolverTermination.FAILURE:
            return None, LinearSolverSummary(res.termination, res.iterations, res.message)
        step = dict(res.x)
        step[S_op.e_name] = S_op.back_substitute(res.x)
        if not all(torch.isfinite(v).all() for v in step.values()):
            return None, LinearSolverSummary(LinearSolverTermination.FAILURE, res.iterations,
                                             "PCG produced non-finite values")
        return step, LinearSolverSummary(res.termination, res.iterations, res.message)

    def _cluster_jacobi(self, S_op: ImplicitSchur, damping):
        """S restricted to clusters of cameras (Kushal & Agarwal's cluster-Jacobi), factored per cluster.

        The within-cluster blocks are B_aa + D_a on the diagonal and −Σ_p E_ap C_p⁻¹ E_bpᵀ over
        pairs of observations of one point from cameras a, b of the same cluster.
        """
        from sbax.linear_solvers.schur import observation_pairs

        rg = S_op.rg
        fk = S_op.f_pos[0]
        name = rg.arguments[fk]
        g = self.problem.parameter_groups[name]
        d, dev = g.block_size, g.values.device
        cams_np = rg.indices[fk].cpu().numpy()
        if self._clusters is None:
            label = camera_clusters(rg, fk, S_op.e_pos, g.num_blocks, self.options.cluster_size)
            num_clusters = int(label.max()) + 1
            counts = np.bincount(label, minlength=num_clusters)
            slot = np.zeros(g.num_blocks, dtype=np.int64)
            order = np.argsort(label, kind="stable")
            starts = np.concatenate([[0], np.cumsum(counts)])[:-1]
            slot[order] = np.arange(g.num_blocks) - np.repeat(starts, counts)
            _, _, _, oi, oj = observation_pairs(rg.indices[S_op.e_pos].cpu().numpy(),
                                                self.problem.parameter_groups[S_op.e_name].num_blocks)
            keep = (label[cams_np[oi]] == label[cams_np[oj]])
            self._clusters = tuple(torch.as_tensor(a, device=dev)
                                   for a in (label, slot, oi[keep], oj[keep])) + (int(counts.max()),)
        label, slot, oi, oj, size = self._clusters
        num_clusters = int(label.max()) + 1
        J = widened(S_op.gl.jacobians[fk], S_op.Cinv)  # float32 storage: a float64 copy, as large as E below
        E = J.transpose(1, 2) @ widened(S_op.V, S_op.Cinv)  # [q, d, e]
        F = E @ S_op.Cinv[S_op.e_idx]
        blocks = -(F[oi] @ E[oj].transpose(1, 2))  # [P', d, d]
        ci = torch.as_tensor(cams_np, device=dev)[oi]
        cj = torch.as_tensor(cams_np, device=dev)[oj]
        dense = torch.zeros(num_clusters, size, size, d, d, dtype=J.dtype, device=dev)
        flat = dense.view(num_clusters * size * size, d, d)
        pos = (label[ci] * size + slot[ci]) * size + slot[cj]
        flat.index_add_(0, pos, blocks)
        off = oi != oj
        pos_t = (label[cj[off]] * size + slot[cj[off]]) * size + slot[ci[off]]
        flat.index_add_(0, pos_t, blocks[off].transpose(1, 2))
        B = S_op.block_diagonal_b()[name] + torch.diag_embed(damping[name])
        flat.index_add_(0, (label * size + slot) * size + slot, B)
        dense = dense.permute(0, 1, 3, 2, 4).reshape(num_clusters, size * d, size * d)
        # Unused slots of smaller clusters get the identity so every factorisation is defined.
        used = torch.zeros(num_clusters, size, dtype=torch.bool, device=dev)
        used[label, slot] = True
        pad = (~used).repeat_interleave(d, dim=1).to(dense.dtype)
        dense = dense + torch.diag_embed(pad)
        L, info = torch.linalg.cholesky_ex(dense)
        inv = torch.cholesky_inverse(L)

        def apply(r):
            out = dict(r)
            rv = torch.zeros(num_clusters, size, d, dtype=r[name].dtype, device=dev)
            rv[label, slot] = r[name]
            z = torch.einsum("cij,cj->ci", inv, rv.view(num_clusters, size * d)).view(num_clusters, size, d)
            out[name] = z[label, slot]
            return out

        return apply


class ConjugateGradientsSolver(LinearSolver):
    """PCG on the full damped normal equations with a block-Jacobi preconditioner (DeepLM's solver)."""

    used = "pcg/block-jacobi"

    def __init__(self, problem, options: LinearSolverOptions | None = None):
        self.options = options or LinearSolverOptions()
        self.problem = problem

    def solve(self, lin, damping, eta: float = 0.1):
        def apply_A(x):
            y = lin.jt(lin.j(x))
            return {n: y[n] + damping[n] * x[n] for n in y}

        blocks = lin.block_diagonal()
        inv = {n: _block_inverse(blocks[n], damping[n]) for n in blocks}
        b = {n: -v for n, v in lin.gradient.items()}
        res = pcg(apply_A, b, lambda r: _apply_blocks(inv, r), eta=eta, max_iterations=self.options.max_num_iterations,
                  min_iterations=self.options.min_num_iterations, r_tolerance=self.options.r_tolerance)
        if res.termination == LinearSolverTermination.FAILURE:
            return None, LinearSolverSummary(res.termination, res.iterations, res.message)
        return res.x, LinearSolverSummary(res.termination, res.iterations, res.message)
