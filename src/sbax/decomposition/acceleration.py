"""Secant extrapolation over epochs: the crawl of alternating sub-problems, cut short.

An epoch of the domain decomposition is a map x ↦ M(x): the separators move with the blocks
fixed, then the blocks with the separators fixed. On bundle adjustment this is block
coordinate descent between strongly coupled variables (most points are separators, so the
cameras move with most of their points held, and the points then follow): the error falls by
a steady factor per epoch, the well-known slow convergence of alternating least squares.
When the factor is close to one, consecutive epochs move in nearly the same direction, and
the iteration can be accelerated as alternating least squares is (N-GMRES, De Sterck 2012;
Anderson acceleration): after the epoch has produced x̄ = M(x_e), look for the best point in
the affine span of x̄ and the last ``depth`` iterates x_{e−i},

    x̂ = x̄ + Σ_i β_i (x̄ − x_{e−i}),

with the residuals modelled by their own secants, r(x̂) ≈ r̄ + Σ_i β_i (r̄ − r_{e−i})
(r̄ − r_{e−i} ≈ J (x̄ − x_{e−i})). The β minimise ‖r̄ + A β‖², A = [r̄ − r_{e−i}]_i: a
``depth`` × ``depth`` least-squares problem whose normal equations AᵀA, Aᵀr̄ are summed
chunk by chunk, so no residual vector of the whole problem is ever held. x̂ is kept only if
its true cost is lower than x̄'s (else x̂ with β halved once), so the epochs stay monotone.
The price per epoch is one residual evaluation of the whole problem (x̄'s, which gives the
epoch's cost the loop needs anyway) and one or two of a trial point, all without Jacobians:
the residuals of the earlier iterates were evaluated when they were reached (as x̄ or as the
trial point kept) and :class:`SecantHistory` keeps them, so they are not evaluated again
(sequential-3000, 3.1M observations: two passes of about 0.4 s fewer per epoch); the memory,
``depth`` copies of the parameters and at most ``depth`` + 1 of the weighted residuals (50 MB
each at 3.1M observations).

With robust losses the residuals are weighted by √(ρ(s)/s), s = ‖r‖², so that ½‖r̃‖² is
the cost being minimised. This is not in DeepLM (Huang et al., CVPR 2021), which runs the
epochs unaccelerated (``DecompositionOptions(acceleration_depth=0)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sbax.evaluator import half_sum_of_squares
from sbax.problem import Problem

# Residuals evaluated at once: 2^18 BA residuals are 4 MB per point evaluated, a few alive at once;
# fewer chunks are fewer small calls (2^16 took 48 chunks × 3 points per epoch at 3M observations).
CHUNK = 1 << 18


def _weighted(rg, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(r̃ flattened, ½ Σ ρ) for one chunk of one residual group; ½ Σ ‖r‖² as the evaluator sums it
    (:func:`sbax.evaluator.half_sum_of_squares`: one compiled pass, not two torch reductions)."""
    if rg.loss.is_trivial:
        return r.reshape(-1), half_sum_of_squares(r)
    s = (r * r).sum(1)
    rho = rg.loss.evaluate(s)[0]
    w = torch.sqrt(torch.where(s > 0, rho / torch.where(s > 0, s, torch.ones_like(s)), torch.ones_like(s)))
    return (w[:, None] * r).reshape(-1), 0.5 * rho.sum()


def _chunk_residuals(problem: Problem, values_list: list[dict[str, torch.Tensor]]):
    """Yields, chunk by chunk, ``[(r̃, ½ Σ ρ) at each of values_list]``."""
    for rg in problem.residual_groups:
        for a in range(0, rg.num_residuals, CHUNK):
            b = min(rg.num_residuals, a + CHUNK)
            data = None if rg.data is None else rg.data[a:b]
            idx = [i[a:b] for i in rg.indices]
            # the function reads the parameter tables in place where it can (the compiled
            # reprojection kernels): the same residuals as from the gathered rows, without the gathers
            indexed = getattr(rg.function, "evaluate_indexed", None)
            out = []
            for values in values_list:
                found = None if indexed is None else indexed([values[arg] for arg in rg.arguments], idx, data, False)
                r = (found if found is not None else
                     rg.function.evaluate([values[arg][i] for arg, i in zip(rg.arguments, idx)], data, False))[0]
                out.append(_weighted(rg, r))
            yield out


def chunked_cost(problem: Problem, values: dict[str, torch.Tensor]) -> float:
    """½ Σ ρ(‖r‖²), chunk by chunk (never more than ``CHUNK`` residuals alive)."""
    return float(sum(float(chunk[0][1]) for chunk in _chunk_residuals(problem, [values])))


def chunked_residuals(problem: Problem, values: dict[str, torch.Tensor]) -> tuple[list[torch.Tensor], float]:
    """The weighted residuals r̃ at ``values``, one flat tensor per chunk of :func:`chunked_cost`,
    and the cost as :func:`chunked_cost` sums it (the same value)."""
    chunks, total = [], 0.0
    for chunk in _chunk_residuals(problem, [values]):
        r, c = chunk[0]
        chunks.append(r)
        total += float(c)
    return chunks, total


@dataclass
class SecantStep:
    """What one extrapolation did: the cost of x̄, the β tried and whether x̂ was kept."""

    cost: float  # of x̄, the epoch's own result
    beta: list[float]
    accepted: bool
    num_cost_evaluations: int
    residuals: list[torch.Tensor] | None = None  # r̃ at the point returned, per chunk (when asked for)


def secant_extrapolation(problem: Problem, x: dict[str, torch.Tensor], history: list[dict[str, torch.Tensor]],
                         history_residuals: list[list[torch.Tensor] | None] | None = None, *,
                         keep_residuals: bool = False) -> tuple[dict[str, torch.Tensor], float, SecantStep]:
    """The extrapolated point and its cost (or ``x`` and its cost when extrapolating does not
    lower it); costs as :func:`chunked_cost`. ``history``: the previous iterates, newest first
    (may be empty: then only the cost of ``x`` is computed).

    ``history_residuals``: per iterate of ``history``, its r̃ chunks (:func:`chunked_residuals`,
    or ``SecantStep.residuals`` of the call that returned it), or None to evaluate them here;
    the residual function gives every row the same value wherever it is evaluated, so the β and
    the point are the same either way, to the bit. The list is emptied once the normal equations
    are summed, so that residuals the caller no longer holds are freed before the trial point's
    are evaluated. ``keep_residuals``: ``SecantStep.residuals`` holds r̃ at the point returned.

    >>> import torch
    >>> from sbax.problem import Problem
    >>> from sbax.residuals import AutodiffResidual
    >>> p = Problem()
    >>> _ = p.add_parameter_group("x", torch.zeros(1, 1, dtype=torch.float64))
    >>> _ = p.add_residual_group("r", AutodiffResidual(lambda x: x - 1, residual_dim=1, argument_dims=(1,)), ["x"], [torch.zeros(1, dtype=torch.int64)])
    >>> x_new, cost, step = secant_extrapolation(p, {"x": torch.full((1, 1), 0.5, dtype=torch.float64)},
    ...                                          [{"x": torch.zeros(1, 1, dtype=torch.float64)}])
    >>> round(float(x_new["x"]), 12), step.accepted  # linear residuals: the secant lands on the minimum
    (1.0, True)
    """
    m = len(history)
    known = list(history_residuals) if history_residuals is not None else [None] * m
    if history_residuals is not None:
        history_residuals.clear()
    missing = [i for i in range(m) if known[i] is None]
    dtype = torch.float64
    G = torch.zeros(m, m, dtype=dtype)
    rhs = torch.zeros(m, dtype=dtype)
    total = 0.0
    kept = [] if keep_residuals else None
    for k, chunk in enumerate(_chunk_residuals(problem, [x, *(history[i] for i in missing)])):
        r_bar, c = chunk[0]
        total += float(c)
        if kept is not None:
            kept.append(r_bar)
        if m:
            evaluated = dict(zip(missing, (r for r, _ in chunk[1:])))
            A = torch.stack([r_bar - (evaluated[i] if i in evaluated else known[i][k]) for i in range(m)], 1).to(dtype)
            G += (A.T @ A).cpu()
            rhs += (A.T @ r_bar.to(dtype)).cpu()
    known = None  # the earlier iterates' residuals: only the caller's references keep them now
    cost = total
    if m == 0 or not math.isfinite(cost):
        return x, cost, SecantStep(cost, [], False, 0, kept)
    # Least squares by the pseudo-inverse: directions may be (nearly) parallel.
    scale = G.diagonal().clamp_min(1e-300).sqrt()
    Gs = G / scale[:, None] / scale[None, :]
    beta = -(torch.linalg.pinv(Gs, rtol=1e-10, hermitian=True) @ (rhs / scale)) / scale
    if not bool(torch.isfinite(beta).all()):
        return x, cost, SecantStep(cost, [], False, 0, kept)
    evaluations = 0
    for _ in range(2):
        trial = {name: v + sum(float(b) * (v - h[name]) for b, h in zip(beta, history)) for name, v in x.items()}
        if keep_residuals:
            trial_residuals, trial_cost = chunked_residuals(problem, trial)
        else:
            trial_residuals, trial_cost = None, chunked_cost(problem, trial)
        evaluations += 1
        if math.isfinite(trial_cost) and trial_cost < cost:
            return trial, trial_cost, SecantStep(cost, beta.tolist(), True, evaluations, trial_residuals)
        trial_residuals = None
        beta = 0.5 * beta
    return x, cost, SecantStep(cost, beta.tolist(), False, evaluations, kept)


class SecantHistory:
    """The iterates at the start of the last ``depth`` epochs, newest first, with their weighted
    residuals, and the secant step over them: each point's residuals are evaluated once, when it
    is reached (the loop's start point, an epoch's x̄ or the trial point kept), not again in the
    ``depth`` epochs that extrapolate along it. ``depth`` 0: no step, only the epoch's cost.

    >>> # DomainDecompositionMinimizer: cost(x0) once, then per epoch push(x) and extrapolate(x̄)
    """

    def __init__(self, problem: Problem, depth: int):
        self.problem = problem
        self.depth = depth
        self.iterates: list[tuple[dict[str, torch.Tensor], list[torch.Tensor] | None]] = []  # newest first
        self._current: list[torch.Tensor] | None = None  # r̃ at the point last returned

    def cost(self, x: dict[str, torch.Tensor]) -> float:
        """The cost at the loop's start point, its residuals kept for the first :meth:`push`."""
        if not self.depth:
            return chunked_cost(self.problem, x)
        self._current, cost = chunked_residuals(self.problem, x)
        return cost

    def push(self, x: dict[str, torch.Tensor]) -> None:
        """An epoch starts at ``x``, the point :meth:`cost` or :meth:`extrapolate` returned last."""
        if self.depth:
            self.iterates = [(x, self._current), *self.iterates][:self.depth]
            self._current = None

    def extrapolate(self, x: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], float, SecantStep]:
        """:func:`secant_extrapolation` of the epoch's result ``x`` over the iterates pushed."""
        history = [v for v, _ in self.iterates]
        residuals = [r for _, r in self.iterates]
        if self.depth and len(self.iterates) == self.depth:  # the oldest leaves at the next push: freed once its part is summed
            self.iterates[-1] = (self.iterates[-1][0], None)
        new, cost, step = secant_extrapolation(self.problem, x, history, residuals, keep_residuals=bool(self.depth))
        self._current, step.residuals = step.residuals, None
        return new, cost, step
