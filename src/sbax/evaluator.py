"""The evaluator: cost, robust-corrected residuals and Jacobian blocks, gradient.

Cost = ½ Σ ρ(‖r_i‖²). ``linearize`` returns, for every residual group, the corrected
residuals ``[q, r]`` and one Jacobian block ``[q, r, d_j]`` per argument, in tangent space
(multiplied by the manifold's plus-Jacobian) with constant columns zeroed, together with
the gradient g = Jᵀ r per parameter group. The minimiser never sees how the Jacobian is
stored; the linear solvers use the products on :class:`Linearization`. Evaluation is
chunked over residuals so that memory stays bounded.

Mixed precision (``EvaluatorOptions.jacobian_dtype = torch.float32`` with float64 parameters):
the stored Jacobian blocks, the largest arrays of an iteration, are rounded to float32 as they
are stored; everything else (parameters, residuals, cost, gradient, the products' results, the
reduced camera system and its factorisation) stays float64. Every product that reads a stored
block widens it to float64 before it multiplies, so the products are the float64 products of
the rounded blocks (see ``docs/memory.md`` for what it saves and what it costs in accuracy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sbax.chunking import num_chunks
from sbax.hostmath import sum_of_products
from sbax.kernels import use_kernels
from sbax.losses import triggs_correction
from sbax.manifolds import Manifold
from sbax.problem import Problem, ResidualGroup

#: The dtypes the Jacobian blocks may be stored in.
JACOBIAN_DTYPES = (torch.float32, torch.float64)


@dataclass(frozen=True, kw_only=True)
class EvaluatorOptions:
    chunk_size: int = 1 << 22  # residuals per evaluation chunk
    # dtype the linearization stores its Jacobian blocks in; None: the parameters' dtype. float32
    # with float64 parameters is mixed precision (module docstring): half the memory of the blocks.
    jacobian_dtype: torch.dtype | None = None

    def validate(self) -> None:
        if self.chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {self.chunk_size}")
        if self.jacobian_dtype is not None and self.jacobian_dtype not in JACOBIAN_DTYPES:
            raise ValueError(f"jacobian_dtype must be torch.float32, torch.float64 or None, got {self.jacobian_dtype}")


@dataclass
class GroupLinearization:
    group: ResidualGroup
    residuals: torch.Tensor  # [q, r], corrected
    jacobians: list[torch.Tensor]  # per argument [q, r, d_j], corrected, tangent, masked


class Linearization:
    """J and r at one point, block-sparse by residual group and argument. The compiled products
    split their rows into chunks for ``num_threads`` threads (:mod:`sbax.chunking`)."""

    def __init__(self, problem: Problem, groups: list[GroupLinearization], cost: torch.Tensor, *,
                 num_threads: int = 1):
        self.problem = problem
        self.num_threads = num_threads
        self.groups = groups
        self.cost = cost
        self._gradient: dict[str, torch.Tensor] | None = None
        self._column_norms: dict[str, torch.Tensor] | None = None
        # Groups held constant as a whole (the cameras of a ddlm separator problem): their Jacobian
        # blocks are zero, so the products skip them (their share of every product is zero).
        self.frozen = frozenset(n for n, g in problem.parameter_groups.items()
                                if g.constant_mask is not None and bool(g.constant_mask.all()))

    def _moving(self, gl: GroupLinearization):
        """(argument, indices, Jacobian) of one residual group, without the frozen groups."""
        return [(a, i, J) for a, i, J in zip(gl.group.arguments, gl.group.indices, gl.jacobians) if a not in self.frozen]

    def zeros_like_parameters(self) -> dict[str, torch.Tensor]:
        return {n: torch.zeros_like(g.values) for n, g in self.problem.parameter_groups.items()}

    # Products run over residuals in chunks so that their temporaries stay bounded.
    CHUNK = 1 << 18

    def _ranges(self, q: int):
        for a in range(0, q, self.CHUNK):
            yield a, min(q, a + self.CHUNK)

    # The compiled kernels (sbax.kernels.products) serve CPU tensors; False: the torch reference.
    use_compiled = True

    def _compiled(self, *tensors) -> bool:
        return self.use_compiled and use_kernels(*tensors) and all(t.dtype in (torch.float32, torch.float64) for t in tensors)

    def _scatter_jt(self, out, idx, J, y, squared: bool) -> None:
        """out += Jᵀ y (or diag(JᵀJ) with ``squared``) for one argument's block column."""
        scatter_jt_into(out, idx, J, y, squared, compiled=self.use_compiled, chunk=self.CHUNK,
                        num_threads=self.num_threads)

    def jt(self, ys: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """Jᵀ y for ``ys`` = one ``[q, r]`` per residual group."""
        out = self.zeros_like_parameters()
        for gl, y in zip(self.groups, ys):
            for arg, idx, J in self._moving(gl):
                self._scatter_jt(out[arg], idx, J, y, False)
        return out

    def j(self, x: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """J x, one ``[q, r]`` per residual group."""
        outs = []
        for gl in self.groups:
            if gl.residuals.shape[0] < min(COMPILED_MIN_ROWS, self.CHUNK):
                # one chunk, torch: the sum of the arguments' products (0 + a is a: no zeros to add to)
                y = None
                for arg, idx, J in self._moving(gl):
                    part = torch.einsum("qrd,qd->qr", widened(J, x[arg]), x[arg][idx])
                    y = part if y is None else y + part
                outs.append(torch.zeros_like(gl.residuals) if y is None else y)
                continue
            y = torch.zeros_like(gl.residuals)
            for arg, idx, J in self._moving(gl):
                if idx.shape[0] >= COMPILED_MIN_ROWS and self._compiled(J, x[arg], y):
                    from sbax.kernels.products import gather_j

                    gather_j(_host(J), _host(x[arg]), _host(idx), y.numpy())
                    continue
                for a, b in self._ranges(idx.shape[0]):
                    y[a:b] += torch.einsum("qrd,qd->qr", widened(J[a:b], y), x[arg][idx[a:b]])
            outs.append(y)
        return outs

    @property
    def gradient(self) -> dict[str, torch.Tensor]:
        if self._gradient is None:
            self._gradient = self.jt([gl.residuals for gl in self.groups])
        return self._gradient

    def jacobian_column_norms_squared(self) -> dict[str, torch.Tensor]:
        """diag(JᵀJ) per parameter group, ``[k, d]`` (computed once per linearization)."""
        if self._column_norms is None:
            out = self.zeros_like_parameters()
            for gl in self.groups:
                for arg, idx, J in self._moving(gl):
                    self._scatter_jt(out[arg], idx, J, gl.residuals, True)
            self._column_norms = out
        return self._column_norms

    def block_diagonal(self) -> dict[str, torch.Tensor]:
        """The diagonal blocks of JᵀJ per parameter group, ``[k, d, d]``."""
        out = {n: torch.zeros(g.num_blocks, g.block_size, g.block_size, dtype=g.values.dtype, device=g.values.device)
               for n, g in self.problem.parameter_groups.items()}
        for gl in self.groups:
            for arg, idx, J in self._moving(gl):
                for a, b in self._ranges(idx.shape[0]):
                    Jc = widened(J[a:b], out[arg])
                    out[arg].index_add_(0, idx[a:b], Jc.transpose(1, 2) @ Jc)
        return out


class DenseLinearization(Linearization):
    """A small problem's J as one dense ``[rows, parameters]`` NumPy array (CPU only), built once:
    its products are one matrix call each instead of a torch call per block column, which on a
    problem of a few parameters costs more than the arithmetic. The blocks stay in ``groups``
    for what reads them (the Schur solvers' ``block_diagonal``). ``columns`` is a
    :class:`DenseColumns` of the problem; the dense solver takes ``J`` itself."""

    def __init__(self, problem: Problem, groups: list[GroupLinearization], cost: torch.Tensor, *,
                 columns: DenseColumns, num_threads: int = 1):
        super().__init__(problem, groups, cost, num_threads=num_threads)
        self.columns = columns
        self.J = columns.assemble(groups)
        r = [gl.residuals.reshape(-1).numpy() for gl in groups]
        self.r = r[0] if len(r) == 1 else np.concatenate(r) if r else np.zeros(0)

    def _split(self, y: np.ndarray) -> list[torch.Tensor]:
        out, start = [], 0
        for gl in self.groups:
            n = gl.residuals.numel()
            out.append(torch.from_numpy(y[start:start + n]).view(gl.residuals.shape))
            start += n
        return out

    def j(self, x: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        return self._split(self.J @ self.columns.layout.flatten(x).numpy())

    def jt(self, ys: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        y = np.concatenate([t.reshape(-1).numpy() for t in ys]) if ys else np.zeros(0)
        return self.columns.layout.unflatten_numpy(self.J.T @ y)

    @property
    def gradient(self) -> dict[str, torch.Tensor]:
        if self._gradient is None:
            self._gradient = self.columns.layout.unflatten_numpy(self.J.T @ self.r)
        return self._gradient

    def jacobian_column_norms_squared(self) -> dict[str, torch.Tensor]:
        if self._column_norms is None:
            self._column_norms = self.columns.layout.unflatten_numpy(np.einsum("ij,ij->j", self.J, self.J))
        return self._column_norms


class DenseColumns:
    """Where each residual group's Jacobian blocks land in a dense J: rows in group order (row
    ``i r + k`` of a group is residual i's dimension k), columns as the dense solver's
    :class:`~sbax.linear_solvers.base.TangentLayout`. Computed once per problem."""

    # up to this many entries (8 MB in float64) a dense J is built; above, the blocks alone
    MAX_ENTRIES = 1 << 20

    def __init__(self, problem: Problem):
        from sbax.linear_solvers.base import TangentLayout

        self.layout = TangentLayout(problem)
        # per group and argument: the positions in the flattened (row-major) J of its block's
        # entries [q, r, d], in their order
        self.rows, self.places = 0, []
        for rg in problem.residual_groups:
            q, r = rg.num_residuals, rg.function.residual_dim
            rows = (self.rows + np.arange(q * r)).reshape(q, r)
            self.places.append([(rows[:, :, None] * self.layout.size + self._columns(arg, idx)[:, None, :]).reshape(-1)
                                for arg, idx in zip(rg.arguments, rg.indices)])
            self.rows += q * r

    def _columns(self, name: str, idx: torch.Tensor) -> np.ndarray:
        """``layout.scalar_index(name, idx)`` in NumPy (the same integers, without torch's calls)."""
        _, d = self.layout.shapes[name]
        return self.layout.offsets[name] + idx.numpy()[:, None] * d + np.arange(d)

    @classmethod
    def fits(cls, problem: Problem) -> bool:
        """A CPU problem small enough for a dense J."""
        rows = sum(rg.num_residuals * rg.function.residual_dim for rg in problem.residual_groups)
        return (rows * problem.num_parameters <= cls.MAX_ENTRIES
                and all(g.values.device.type == "cpu" for g in problem.parameter_groups.values()))

    def assemble(self, groups: list[GroupLinearization]) -> np.ndarray:
        dtype = groups[0].residuals.numpy().dtype if groups else np.float64
        J = np.zeros((self.rows, self.layout.size), dtype=dtype)
        flat = J.reshape(-1)  # a view: J's entries in row-major order
        for gl, places in zip(groups, self.places):
            for where, block in zip(places, gl.jacobians):
                flat[where] += _host(block).reshape(-1)  # one argument's positions are distinct
        return J


# Below this many residual rows the torch reference serves J x and Jᵀ y: a parallel numba kernel
# costs a thread-pool launch per call (measured 7–15 ms on a busy 2-core machine, ~70 % of a
# 2-parameter Rosenbrock solve), torch's einsum + index_add_ a few microseconds.
COMPILED_MIN_ROWS = 4096


def scatter_jt_into(out, idx, J, y, squared: bool, *, compiled: bool = True, chunk: int = 1 << 18,
                    num_threads: int = 1) -> None:
    """out[idx[i]] += J_iᵀ y_i (or the squared column norms with ``squared``): the compiled kernel
    for CPU tensors of at least ``COMPILED_MIN_ROWS`` rows, its rows chunked for ``num_threads``
    (:mod:`sbax.chunking`, at least ``COMPILED_MIN_ROWS`` rows a chunk), else the torch reference (``einsum`` + ``index_add_``, ``chunk`` rows at a time)."""
    if (compiled and idx.shape[0] >= COMPILED_MIN_ROWS and use_kernels(J, y, out)
            and all(t.dtype in (torch.float32, torch.float64) for t in (J, y, out))):
        from sbax.kernels.products import scatter_jt

        # chunks of at least COMPILED_MIN_ROWS rows: a small problem sums in one order whatever the
        # threads (a solve and a minimizer built by hand with another thread count agree to the bit)
        chunks = num_chunks(idx.shape[0] // COMPILED_MIN_ROWS, num_threads, parallel_from=1)
        out += torch.from_numpy(scatter_jt(_host(J), _host(y), _host(idx), out.shape[0], squared, chunks))
        return
    for a in range(0, idx.shape[0], chunk):
        b = min(idx.shape[0], a + chunk)
        Jc = widened(J[a:b], out)
        prod = torch.einsum("qrd,qrd->qd", Jc, Jc) if squared else torch.einsum("qrd,qr->qd", Jc, y[a:b])
        out.index_add_(0, idx[a:b], prod)


def _in_order(rg: ResidualGroup, values) -> tuple[bool, ...]:
    """Per argument of ``rg``: are its indices 0, 1, …, k − 1 for a group of k blocks (residual i
    uses block i, as in a Rosenbrock chain or a prior per pose)? Then the gathered argument is
    the values array itself, and the evaluation skips a gather. Found once per group."""
    found = getattr(rg, "_in_order", None)
    if found is None:
        found = tuple(idx.shape[0] == values[arg].shape[0]
                      and bool(torch.equal(idx, torch.arange(idx.shape[0], device=idx.device)))
                      for arg, idx in zip(rg.arguments, rg.indices))
        rg._in_order = found  # type: ignore[attr-defined]
    return found


def widened(J: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A stored Jacobian block (or a chunk of one) in ``like``'s dtype: ``J`` itself where it has it,
    else a widened copy (float32 storage read by a float64 product: the copy is exact)."""
    return J if J.dtype == like.dtype else J.to(like.dtype)


def j_rows(J: torch.Tensor, x: torch.Tensor, idx: torch.Tensor, *, chunk: int = 1 << 18) -> torch.Tensor:
    """J_i x[idx[i]] for every residual i, ``[q, R]`` in x's dtype: the compiled kernel for CPU tensors
    of at least ``COMPILED_MIN_ROWS`` rows (no ``[q, d]`` gather of x: 223 MB for BA's cameras at 3.1M
    observations, and a third of LM's back-substitution); else, blocks in x's dtype, torch's ``einsum``
    on the gathered rows (the reference, and the CUDA path); blocks stored narrower (float32), torch
    ``chunk`` rows at a time, each chunk widened: no wide copy of a whole block."""
    compiled = idx.shape[0] >= COMPILED_MIN_ROWS and use_kernels(J, x) and x.dtype in (torch.float32, torch.float64)
    if J.dtype == x.dtype and not compiled:
        return torch.einsum("qrd,qd->qr", J, x[idx])
    y = torch.zeros(J.shape[0], J.shape[1], dtype=x.dtype, device=x.device)
    if compiled:
        from sbax.kernels.products import gather_j

        gather_j(_host(J), _host(x), _host(idx), y.numpy())
        return y
    for a in range(0, idx.shape[0], chunk):
        b = min(idx.shape[0], a + chunk)
        y[a:b] = torch.einsum("qrd,qd->qr", J[a:b].to(x.dtype), x[idx[a:b]])
    return y


def jt_rows_into(out: torch.Tensor, idx: torch.Tensor, J: torch.Tensor, y: torch.Tensor, *,
                 num_threads: int = 1) -> None:
    """out[idx[i]] += J_iᵀ y_i by :func:`scatter_jt_into`: the compiled kernel for CPU tensors of at least
    ``COMPILED_MIN_ROWS`` rows (no ``[q, d]`` product array), else ``index_add_`` of torch's ``einsum``
    chunk by chunk (the reference, and the CUDA path), each chunk widened where the blocks are stored narrower."""
    scatter_jt_into(out, idx, J, y, False, num_threads=num_threads)


ROWS_CHUNK = 1 << 16


def rows_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Σ_i a_i·b_i of two ``[q, R]`` arrays (a 0-d tensor), ``ROWS_CHUNK`` rows at a time: the products of
    one chunk exist at once, not a third [q, R] array (17 MB at 1.1M observations, at the peak of an LM
    iteration). Elementwise and summed in a fixed order (no BLAS, whose sum depends on the memory's
    alignment): the same rows give the same sum, run after run. CPU arrays of ``COMPILED_MIN_ROWS``
    rows or more: a compiled kernel's one pass (:func:`sbax.kernels.products.rows_dot`, the same
    order of sums on every CPU and thread count), no temporaries; torch's reductions, one parallel
    region per chunk, slow down badly on a loaded machine (1 s for 1.1M rows with 2 threads at a
    load of 5, against 2 ms)."""
    if (a.shape[0] >= COMPILED_MIN_ROWS and a.dtype == b.dtype and a.dtype in (torch.float32, torch.float64)
            and a.dim() == 2 and use_kernels(a, b)):
        from sbax.kernels.products import rows_dot as compiled

        return torch.tensor(compiled(_host(a), _host(b), ROWS_CHUNK), dtype=a.dtype)
    small = sum_of_products(a, b)  # a small problem's: on the host, no torch call
    if small is not None:
        return torch.scalar_tensor(small, dtype=a.dtype)
    if a.shape[0] <= ROWS_CHUNK:  # one chunk: the arrays themselves (no slices)
        return (a * b).sum(1).sum()
    total = None
    for s in range(0, a.shape[0], ROWS_CHUNK):
        part = (a[s:s + ROWS_CHUNK] * b[s:s + ROWS_CHUNK]).sum(1).sum()
        total = part if total is None else total + part
    return total if total is not None else a.new_zeros(())


def half_sum_of_squares(r: torch.Tensor) -> torch.Tensor:
    """½ Σ_i ‖r_i‖² of ``r [q, R]``, as :func:`rows_dot` sums it."""
    small = sum_of_products(r, r)
    if small is not None:
        return torch.scalar_tensor(0.5 * small, dtype=r.dtype)
    return 0.5 * rows_dot(r, r)


def _group_cost(rg: ResidualGroup, r: torch.Tensor) -> torch.Tensor:
    """½ Σ ρ(‖r_i‖²) of one chunk of a group's raw residuals ``r``."""
    return half_sum_of_squares(r) if rg.loss.is_trivial else 0.5 * rg.loss.evaluate((r * r).sum(1))[0].sum()


def _owns_jacobians(rg: ResidualGroup) -> bool:
    """Are the Jacobian blocks ``rg``'s function returns new tensors, the caller's to write into (its
    ``owns_jacobians``)? False for a function that does not say so: it may return blocks it keeps."""
    return getattr(rg.function, "owns_jacobians", False) is True


def _host(t: torch.Tensor):
    """A CPU tensor as a contiguous NumPy array (no copy when it already is one)."""
    return t.detach().contiguous().numpy()


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts)


class Evaluator:
    """Evaluates a problem at given parameter values (a dict of ``[k, d]`` tensors)."""

    def __init__(self, problem: Problem, options: EvaluatorOptions | None = None, *, num_threads: int = 1,
                 dense: bool = False):
        """``dense``: linearize into a :class:`DenseLinearization` where the problem fits one
        (:meth:`DenseColumns.fits`; the plan asks for it with the dense solver)."""
        self.problem = problem
        self.options = options or EvaluatorOptions()
        self.num_threads = num_threads  # the solve's threads, for the chunks of the products (sbax.chunking)
        self.options.validate()
        self.columns = DenseColumns(problem) if dense and DenseColumns.fits(problem) else None
        # The dtype the Jacobian blocks are narrowed to as they are stored (None: kept as evaluated).
        self.storage_dtype = None
        stored = self.options.jacobian_dtype
        if stored is not None and problem.parameter_groups and stored != self._dtype():
            if torch.finfo(stored).bits > torch.finfo(self._dtype()).bits:
                raise ValueError(f"jacobian_dtype {stored} is wider than the parameters' {self._dtype()}: "
                                 "the blocks are evaluated in the parameters' dtype")
            self.storage_dtype = stored

    # Rows per evaluation chunk where the blocks are narrowed as they are stored: the chunk's blocks in
    # the parameters' dtype are the one wide copy alive (2^17 BA rows: 25 MB in float64).
    NARROW_CHUNK = 1 << 17

    def _chunks(self, q: int, narrow: bool = False):
        size = min(self.options.chunk_size, self.NARROW_CHUNK) if narrow else self.options.chunk_size
        for start in range(0, q, size):
            yield start, min(q, start + size)

    def residuals(self, values: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """Raw (uncorrected) residuals per residual group."""
        out = []
        for rg in self.problem.residual_groups:
            q = rg.num_residuals
            if 0 < q <= self.options.chunk_size:  # one chunk
                out.append(self._evaluate_chunk(rg, values, 0, q, False)[0])
                continue
            parts = []
            for a, b in self._chunks(q):
                parts.append(self._evaluate_chunk(rg, values, a, b, False)[0])
            out.append(_cat(parts) if parts else torch.zeros(0, rg.function.residual_dim, dtype=self._dtype()))
        return out

    @staticmethod
    def _evaluate_chunk(rg, values, a, b, jacobians, narrow=None):
        """Residuals (and Jacobians) of rows a:b: from the tables in place when the function can; with
        ``narrow`` (see :meth:`_linearize_narrow_direct`) the function stores the blocks in that dtype itself,
        or returns None."""
        whole = a == 0 and b == rg.num_residuals  # one chunk: the arrays themselves, no slices
        data = None if rg.data is None else rg.data if whole else rg.data[a:b]
        indices = rg.indices if whole else [idx[a:b] for idx in rg.indices]
        fast = getattr(rg.function, "evaluate_indexed", None)
        if narrow is not None:
            return fast([values[arg] for arg in rg.arguments], indices, data, jacobians, jacobian_dtype=narrow)
        if fast is not None:
            out = fast([values[arg] for arg in rg.arguments], indices, data, jacobians)
            if out is not None:
                return out
        if whole:  # an argument whose rows are its group's blocks in order is the values themselves
            args = [values[arg] if same else values[arg][idx]
                    for arg, idx, same in zip(rg.arguments, indices, _in_order(rg, values))]
        else:
            args = [values[arg][idx] for arg, idx in zip(rg.arguments, indices)]
        return rg.function.evaluate(args, data, jacobians)

    def _linearize_narrow_direct(self, rg, values):
        """(GroupLinearization, its cost) with the blocks stored narrowed by the residual function itself,
        so no wide copy of them exists; None where that does not apply: the function cannot
        (``writes_narrow_jacobians``, its compiled kernel serving these tensors), or something is applied
        to the blocks after evaluation (a robust loss's correction, a plus-Jacobian, constant entries).
        The same chunks and sums as :meth:`linearize`'s trivial-loss path: the same residuals and cost."""
        groups = [self.problem.parameter_groups[a] for a in rg.arguments]
        if not (getattr(rg.function, "writes_narrow_jacobians", False) and rg.loss.is_trivial
                and all(g.constant_mask is None and type(g.manifold).plus_jacobian is Manifold.plus_jacobian
                        for g in groups)):
            return None
        res_parts, jac_parts, total = [], [[] for _ in rg.arguments], None
        for a, b in self._chunks(rg.num_residuals):
            out = self._evaluate_chunk(rg, values, a, b, True, self.storage_dtype)
            if out is None:  # the kernel does not serve these tensors (it serves all chunks or none)
                return None
            r, Js = out
            part = half_sum_of_squares(r)
            total = part if total is None else total + part
            for parts, J in zip(jac_parts, Js):
                parts.append(J)
            res_parts.append(r)
        if total is None:
            return None
        return GroupLinearization(rg, _cat(res_parts), [_cat(p) for p in jac_parts]), total

    def _dtype(self):
        return next(iter(self.problem.parameter_groups.values())).values.dtype

    def cost(self, values: dict[str, torch.Tensor]) -> torch.Tensor:
        """½ Σ ρ(‖r‖²) as a 0-d tensor (NaN or Inf if any residual is not finite), chunk by chunk as
        :meth:`linearize` sums it (the same value), without the whole residual vector. On a small
        problem the forward pass keeps what its Jacobian pass needs (:meth:`_deferred_cost`)."""
        self._deferred = None
        if self.defer_jacobians:
            total = self._deferred_cost(values)
            if total is not None:
                return total
        total = None  # 0 + x is x: the first part starts the sum (one addition less per call)
        for rg in self.problem.residual_groups:
            for a, b in self._chunks(rg.num_residuals):
                r = self._evaluate_chunk(rg, values, a, b, False)[0]
                part = _group_cost(rg, r)
                total = part if total is None else total + part
        if total is None:
            return torch.zeros((), dtype=self._dtype(), device=next(iter(values.values())).device)
        return total

    # The cost's forward pass kept for the Jacobian pass of the same point (see _deferred_cost):
    # (the values' tensors and their versions, one ``finish`` per residual group), or None.
    _deferred: tuple | None = None

    @property
    def defer_jacobians(self) -> bool:
        """Does :meth:`cost` keep its forward pass for :meth:`linearize`? Where the problem is small
        (every group one chunk that its function's replicated pass takes, blocks stored as evaluated):
        there the function's calls are most of an iteration, and an accepted step's point is then
        evaluated once instead of twice; a rejected step's forward pass only records its small graph."""
        found = self._defer
        if found is None:
            groups = self.problem.residual_groups
            found = self._defer = bool(groups) and self.storage_dtype is None and all(
                hasattr(rg.function, "evaluate_deferred") and getattr(rg.function, "evaluate_indexed", None) is None
                and 0 < rg.num_residuals * rg.function.residual_dim <= getattr(rg.function, "REPLICATED_MAX_ROWS", 0)
                and rg.num_residuals <= self.options.chunk_size for rg in groups)
        return found

    _defer: bool | None = None

    def _deferred_cost(self, values) -> torch.Tensor | None:
        """The cost of ``values`` from forward passes whose graphs are kept, so that :meth:`linearize`
        of the same ``values`` (the same tensors, unmodified) runs only the backward passes; None
        where a group's function does not offer it yet (then the plain forward passes)."""
        finishes, total = [], None
        for rg in self.problem.residual_groups:
            args = [values[arg] if same else values[arg][idx]
                    for arg, idx, same in zip(rg.arguments, rg.indices, _in_order(rg, values))]
            out = rg.function.evaluate_deferred(args, rg.data)
            if out is None:
                return None
            r, finish = out
            finishes.append(finish)
            part = _group_cost(rg, r)
            total = part if total is None else total + part
        self._deferred = (tuple((t, t._version) for t in values.values()), finishes)
        return total

    def _take_deferred(self, values) -> list | None:
        """The kept Jacobian passes if they are of ``values`` (the same tensors, none modified since), else None; forgotten either way."""
        deferred, self._deferred = self._deferred, None
        if deferred is None:
            return None
        kept, finishes = deferred
        if len(kept) != len(values) or any(t is not v or t._version != version for (t, version), v in zip(kept, values.values())):
            return None
        return finishes

    def _tangent(self, arg: str, values, idx: torch.Tensor, J: torch.Tensor, owned: bool = False) -> torch.Tensor:
        """A chunk's Jacobian block for argument ``arg`` (rows ``idx``) in its group's tangent
        space, with the constant entries' columns zeroed. ``owned``: ``J`` is the caller's to write
        into (the residual function's ``owns_jacobians``), so the columns are zeroed in place by the
        compiled kernel where it serves them (a ddlm block's held points: a third of its Jacobian
        pass when masked by a product)."""
        group = self.problem.parameter_groups[arg]
        plus_jac = group.manifold.plus_jacobian(values[arg])
        if plus_jac is not None:
            J, owned = J @ plus_jac[idx], True
        mask = group.constant_mask
        if mask is None:
            return J
        if (owned and idx.shape[0] >= COMPILED_MIN_ROWS and J.dtype in (torch.float32, torch.float64) and J.is_contiguous()
                and use_kernels(J, idx, mask)):  # below, the product: a parallel kernel's launch costs more
            from sbax.kernels.products import zero_constant_columns

            zero_constant_columns(J.numpy(), _host(idx), _host(mask))
            return J
        return J * (~mask[idx])[:, None, :].to(J.dtype)

    def gradient(self, values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """g = Σ ρ'(s) Jᵀ r per parameter group, in each group's tangent space (constant entries 0),
        chunk by chunk: only one chunk's Jacobian is alive at a time. The same vector as
        ``linearize(values).gradient``, without the whole problem's Jacobian."""
        out = {name: torch.zeros_like(values[name]) for name in self.problem.parameter_groups}
        for rg in self.problem.residual_groups:
            if self._fused_gradient(rg, values, out):
                continue
            for a, b in self._chunks(rg.num_residuals):
                r, Js = self._evaluate_chunk(rg, values, a, b, True)
                if not rg.loss.is_trivial:
                    r = rg.loss.evaluate((r * r).sum(1))[1][:, None] * r  # ∂(½ρ(‖r‖²))/∂r = ρ'(s) r
                for arg, idx, J in zip(rg.arguments, rg.indices, Js):
                    J = self._tangent(arg, values, idx[a:b], J, _owns_jacobians(rg))
                    if use_kernels(J, r, out[arg]) and J.dtype == r.dtype == out[arg].dtype:
                        from sbax.kernels.products import scatter_jt_add

                        scatter_jt_add(_host(J), _host(r), _host(idx[a:b]), out[arg].numpy())
                    else:
                        scatter_jt_into(out[arg], idx[a:b], J, r, False, compiled=False)
        return out

    def _fused_gradient(self, rg, values, out) -> bool:
        """Adds group ``rg``'s Jᵀ r to ``out`` by its function's fused pass (``gradient_indexed``: each
        observation's blocks multiplied into the gradient as they are computed, none stored), where it
        has one and it applies: a trivial loss, arguments whose tangent is their own coordinates (no
        plus-Jacobian), CPU float64 tables. Constant entries get 0 afterwards, as the blocks' zeroed
        columns would give them. False: nothing added, the chunked pass is the caller's."""
        fused = getattr(rg.function, "gradient_indexed", None)
        groups = [self.problem.parameter_groups[a] for a in rg.arguments]
        if (fused is None or not rg.loss.is_trivial or len(set(rg.arguments)) != len(rg.arguments)
                or any(type(g.manifold).plus_jacobian is not Manifold.plus_jacobian for g in groups)
                or not all(out[a].dtype == torch.float64 and out[a].is_cpu and out[a].is_contiguous() for a in rg.arguments)):
            return False
        parts = [out[a].numpy() for a in rg.arguments]
        if fused([values[a] for a in rg.arguments], rg.indices, rg.data, parts, num_chunks=max(1, self.num_threads)) is None:
            return False
        for a, g in zip(rg.arguments, groups):
            if g.constant_mask is not None:
                out[a][g.constant_mask] = 0.0
        return True

    def linearize(self, values: dict[str, torch.Tensor]) -> Linearization:
        narrow = self.storage_dtype
        groups = []
        total = None  # as in cost(): the first part starts the sum
        deferred = self._take_deferred(values)  # the cost's forward passes of these values, one per group
        for g, rg in enumerate(self.problem.residual_groups):
            res_parts, jac_parts = [], [[] for _ in rg.arguments]
            direct = self._linearize_narrow_direct(rg, values) if narrow is not None else None
            if direct is not None:
                gl, part = direct
                groups.append(gl)
                total = part if total is None else total + part
                continue
            stored = [None] * len(rg.arguments)  # narrowed storage: each argument's whole block, chunk by chunk
            for a, b in self._chunks(rg.num_residuals, narrow is not None):
                r, Js = deferred[g]() if deferred is not None else self._evaluate_chunk(rg, values, a, b, True)
                if rg.loss.is_trivial:
                    part = half_sum_of_squares(r)
                else:
                    s = (r * r).sum(1)
                    rho, rho1, rho2 = rg.loss.evaluate(s)
                    part = 0.5 * rho.sum()
                    sqrt_rho1, scaling, alpha_sq = triggs_correction(s, rho1, rho2)
                    Js = [sqrt_rho1[:, None, None] * (J - alpha_sq[:, None, None] * r[:, :, None] * torch.einsum("qr,qrd->qd", r, J)[:, None, :]) for J in Js]
                    r = scaling[:, None] * r
                total = part if total is None else total + part
                owned = _owns_jacobians(rg) or not rg.loss.is_trivial  # the loss's correction made new blocks
                for k, (arg, idx, J) in enumerate(zip(rg.arguments, rg.indices, Js)):
                    J = self._tangent(arg, values, idx[a:b], J, owned)
                    if narrow is None:
                        jac_parts[k].append(J)
                        continue
                    if stored[k] is None:
                        stored[k] = torch.empty((rg.num_residuals, *J.shape[1:]), dtype=narrow, device=J.device)
                    stored[k][a:b] = J  # rounded to the storage dtype
                res_parts.append(r)
            jacobians = [_cat(p) for p in jac_parts] if narrow is None else stored
            groups.append(GroupLinearization(rg, _cat(res_parts), jacobians))
        if total is None:
            total = torch.zeros((), dtype=self._dtype(), device=next(iter(values.values())).device)
        if self.columns is not None:
            return DenseLinearization(self.problem, groups, total, columns=self.columns, num_threads=self.num_threads)
        return Linearization(self.problem, groups, total, num_threads=self.num_threads)
