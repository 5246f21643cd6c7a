"""Residual functions and DeepLM's backward Jacobian network.

A residual function maps gathered arguments ``args[j] [q, d_j]`` (row i holds the
parameter block that residual i uses for argument j) and constants ``data [q, c]`` to
residuals ``[q, r]``. On request it returns one Jacobian block ``[q, r, d_j]`` per argument.

``AutodiffResidual`` gets those blocks for any torch function with DeepLM's backward
Jacobian network (Huang et al., CVPR 2021, Sec. 3.2): the gathered arguments y (the
"indexed variables") are leaves of their own, so residual i depends only on row i of each
y_j; one backward pass of Σ_i r_i[k] per residual dimension k then yields ∂r_i[k]/∂y_j[i]
for every i at once — r passes in all, O(q r d) time and memory, no dense Jacobian.
Work is chunked over residuals so that memory stays bounded.
"""

from __future__ import annotations

from typing import Callable, Protocol, Sequence

import torch


class ResidualFunction(Protocol):
    residual_dim: int
    argument_dims: tuple[int, ...]

    def evaluate(
        self, args: Sequence[torch.Tensor], data: torch.Tensor | None, jacobians: bool = False
    ) -> tuple[torch.Tensor, list[torch.Tensor] | None]: ...


class AutodiffResidual:
    """Wraps ``fn(*args, data) -> [q, r]`` written in torch; Jacobians by the backward Jacobian network.

    >>> import torch
    >>> f = AutodiffResidual(lambda x, y, data: x * y - data, residual_dim=2, argument_dims=(2, 2))
    >>> x = torch.tensor([[1.0, 2.0]], dtype=torch.float64); y = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    >>> r, (jx, jy) = f.evaluate([x, y], torch.zeros(1, 2, dtype=torch.float64), jacobians=True)
    >>> jx[0].tolist()
    [[3.0, 0.0], [0.0, 4.0]]
    """

    def __init__(
        self,
        fn: Callable[..., torch.Tensor],
        *,
        residual_dim: int,
        argument_dims: Sequence[int],
        chunk_size: int = 1 << 20,
    ):
        if residual_dim <= 0:
            raise ValueError(f"residual_dim must be > 0, got {residual_dim}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        self.fn = fn
        self.residual_dim = int(residual_dim)
        self.argument_dims = tuple(int(d) for d in argument_dims)
        self.chunk_size = int(chunk_size)

    #: The Jacobian blocks returned are new tensors (the backward passes' own): the evaluator may write into them.
    owns_jacobians = True

    def __repr__(self) -> str:
        return f"AutodiffResidual({getattr(self.fn, '__name__', 'fn')}, residual_dim={self.residual_dim})"

    def _call(self, args, data):
        return self.fn(*args, data) if data is not None else self.fn(*args)

    # Up to this many rows × residual dimensions the r backward passes are one: see _evaluate_replicated.
    REPLICATED_MAX_ROWS = 4096

    def evaluate(self, args, data, jacobians: bool = False):
        if not jacobians:
            if not torch.is_grad_enabled():  # the trust-region loop runs without autograd
                return self._call(args, data), None
            with torch.no_grad():
                return self._call(args, data), None
        q = args[0].shape[0]
        if self.residual_dim > 1 and 0 < q * self.residual_dim <= self.REPLICATED_MAX_ROWS and self._replicate is not False:
            out = self._evaluate_replicated(args, data)
            if out is not None:
                return out
        residuals, blocks = [], [[] for _ in args]
        for start in range(0, max(q, 1), self.chunk_size):
            stop = min(q, start + self.chunk_size)
            ys = [a[start:stop].detach().clone().requires_grad_(True) for a in args]
            chunk_data = data[start:stop] if data is not None else None
            with torch.enable_grad():
                r = self._call(ys, chunk_data)
                if r.shape != (stop - start, self.residual_dim):
                    raise ValueError(f"residual function returned shape {tuple(r.shape)}, expected "
                                     f"{(stop - start, self.residual_dim)}")
                per_dim = []
                for k in range(self.residual_dim):
                    grads = torch.autograd.grad(
                        r[:, k].sum(), ys, retain_graph=k + 1 < self.residual_dim, allow_unused=True
                    )
                    per_dim.append([torch.zeros_like(y) if g is None else g for g, y in zip(grads, ys)])
            residuals.append(r.detach())
            for j in range(len(ys)):
                blocks[j].append(torch.stack([per_dim[k][j] for k in range(self.residual_dim)], 1))
        return torch.cat(residuals), [torch.cat(b) for b in blocks]

    # None: not tried yet; False: the function does not take replicated rows (it holds per-row
    # tensors of its own), so every call makes one backward pass per residual dimension.
    _replicate: bool | None = None

    def _evaluate_replicated(self, args, data):
        """Small inputs: the rows stacked r times (copy k for residual dimension k), one forward
        and one backward pass of Σ_k Σ_i r[k q + i, k]. Row i of copy k only reaches r[k q + i],
        so the gradient of copy k is ∂r_i[k]/∂y_i, the same numbers as the pass for dimension k —
        for ~1 µs of arithmetic, one pass of the autograd engine (~150 µs) instead of r. (Bit for
        bit with arithmetic; torch's vectorised sin, cos, atan2 may round the last rows of an
        array by their scalar tail, so those can differ from the other path in the last bit.)
        None when the function does not accept the stacked rows (then never again)."""
        try:
            forward = self._replicated_forward(args, data)
            out = self._replicated_backward(*forward)
        except (RuntimeError, ValueError, IndexError):
            self._replicate = False
            return None
        self._replicate = True
        return out

    def evaluate_deferred(self, args, data):
        """The residuals now and their Jacobian blocks on request: ``(r, finish)`` where ``finish()``
        returns what ``evaluate(args, data, jacobians=True)`` would, from this call's forward pass (the
        replicated one, its graph kept), so a point whose cost is taken and that is then linearized
        (a trust-region step that is accepted) runs the function once, not twice. None where the
        replicated pass does not apply or is not known to work (the first Jacobian pass finds out)."""
        R, q = self.residual_dim, args[0].shape[0]
        if self._replicate is not True or not (R > 1 and 0 < q * R <= self.REPLICATED_MAX_ROWS):
            return None
        try:
            forward = self._replicated_forward(args, data)
        except (RuntimeError, ValueError, IndexError):
            return None
        return forward[0][:q].detach(), lambda: self._replicated_backward(*forward)

    def _replicated_forward(self, args, data):
        """The stacked rows (leaves that record a graph) and the function's residuals of them."""
        R = self.residual_dim
        # the copies by ``torch.cat`` (a few µs; ``Tensor.repeat`` costs ~30 µs on a small tensor)
        ys = [torch.cat([a.detach()] * R).requires_grad_(True) for a in args]
        stacked = torch.cat([data] * R) if data is not None else None
        with torch.enable_grad():
            r = self._call(ys, stacked)
        if r.shape != (R * args[0].shape[0], R):
            raise ValueError(r.shape)
        return r, ys

    def _replicated_backward(self, r, ys):
        """(residuals, Jacobian blocks) from :meth:`_replicated_forward`'s output: the one backward pass."""
        R = self.residual_dim
        q = r.shape[0] // R
        grads = _engine_backward(r, self._seed(r), ys)
        if grads is None:  # copy k's dimension k, summed: a scalar output, through autograd.grad
            with torch.enable_grad():
                picked = r.view(R, q, R).diagonal(dim1=0, dim2=2).sum()
            grads = _grad_of_scalar(picked, ys)
        blocks = [torch.zeros(q, R, y.shape[1], dtype=y.dtype, device=y.device) if g is None else g.view(R, q, -1).transpose(0, 1).contiguous()
                  for g, y in zip(grads, ys)]
        return r[:q].detach(), blocks

    # the one-hot seed of the last replicated pass (its shape, dtype and device are the key)
    _seed_cache: torch.Tensor | None = None

    def _seed(self, r: torch.Tensor) -> torch.Tensor:
        """The backward pass's seed for the stacked residuals ``r [R q, R]``: 1 at row k q + i, column
        k (copy k's dimension k), else 0 — the gradient that the sum of those entries would pass back."""
        seed = self._seed_cache
        if seed is None or seed.shape != r.shape or seed.dtype != r.dtype or seed.device != r.device:
            R = r.shape[1]
            seed = torch.zeros(R, r.shape[0] // R, R, dtype=r.dtype, device=r.device)
            seed[torch.arange(R), :, torch.arange(R)] = 1
            self._seed_cache = seed = seed.view(r.shape)
        return seed


def _engine_backward(out: torch.Tensor, seed: torch.Tensor, inputs: list[torch.Tensor]):
    """The gradients of Σ seed ∘ out with respect to ``inputs`` (None for an input ``out`` does not
    use), by the autograd engine's own call with ``seed`` as the output's gradient: no graph nodes
    for a picked sum, ~30 % of a small residual's Jacobian pass. (``torch.autograd.grad`` with
    ``grad_outputs`` checks the seed's shape with torch.fx's symbolic shapes, whose first import
    costs ~0.8 s and sympy; the engine checks it itself.) None where that call is not there
    (another torch) or for tensor subclasses: the caller then takes the picked sum's gradient."""
    engine = getattr(getattr(torch.autograd, "Variable", None), "_execution_engine", None)
    if engine is None or type(out) is not torch.Tensor or not all(type(t) is torch.Tensor for t in inputs):
        return None
    try:
        return engine.run_backward((out,), (seed,), False, False, tuple(inputs), True, False)
    except TypeError:  # another signature
        return None


def _grad_of_scalar(out: torch.Tensor, inputs: list[torch.Tensor]):
    """``torch.autograd.grad(out, inputs, allow_unused=True)`` of a scalar ``out``: the autograd
    engine's own call (:func:`_engine_backward` with a seed of one), as ``grad`` makes it after its
    checks of the arguments (~75 µs on a 2-core EPYC, a fifth of a small residual's whole Jacobian
    pass); ``grad`` itself for tensor subclasses (whose ``__torch_function__`` it honours) and where
    that call is not there (another torch)."""
    grads = _engine_backward(out, torch.ones_like(out), inputs)
    return grads if grads is not None else torch.autograd.grad(out, inputs, allow_unused=True)


def autodiff_of(function) -> AutodiffResidual:
    """The autodiff twin of an analytic residual function that has a differentiable ``residual``."""
    return AutodiffResidual(
        lambda *a: function.residual(a[:-1], a[-1]), residual_dim=function.residual_dim,
        argument_dims=function.argument_dims
    )
