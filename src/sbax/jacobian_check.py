"""Compare analytic Jacobians, autodiff (backward Jacobian network) and central finite
differences in the tangent space, residual group by residual group."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sbax.problem import Problem
from sbax.residuals import autodiff_of


@dataclass
class JacobianComparison:
    group: str
    argument: str
    analytic_vs_autodiff: float  # max |a − b| / max |b|
    analytic_vs_finite_differences: float
    autodiff_vs_finite_differences: float


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    scale = float(b.abs().max())
    return float((a - b).abs().max()) / (scale if scale > 0 else 1.0)


def compare_jacobians(problem: Problem, *, max_residuals: int = 2000, step: float = 1e-6,
                      seed: int = 0) -> list[JacobianComparison]:
    """Checks every residual group on a seeded sample of at most ``max_residuals`` residuals.

    Finite differences are central, with a step relative to each parameter's magnitude,
    taken through the group's manifold (x ⊞ ±h e_k), so all three are tangent-space Jacobians.
    """
    gen = torch.Generator().manual_seed(seed)
    out = []
    values = problem.values()
    for rg in problem.residual_groups:
        q = rg.num_residuals
        sample = torch.randperm(q, generator=gen)[: min(q, max_residuals)].sort().values
        args = [values[a][i[sample]] for a, i in zip(rg.arguments, rg.indices)]
        data = None if rg.data is None else rg.data[sample]
        _, J_analytic = rg.function.evaluate(args, data, True)
        if hasattr(rg.function, "residual"):
            _, J_auto = autodiff_of(rg.function).evaluate(args, data, True)
        else:
            J_auto = J_analytic  # the function is itself autodiff
        for k, (arg, idx) in enumerate(zip(rg.arguments, rg.indices)):
            group = problem.parameter_groups[arg]
            block = args[k]
            d = block.shape[1]
            plus_jac = group.manifold.plus_jacobian(block)
            Ja = J_analytic[k] if plus_jac is None else J_analytic[k] @ plus_jac
            Jd = J_auto[k] if plus_jac is None else J_auto[k] @ plus_jac
            fd = torch.zeros_like(Ja)
            for c in range(d):
                h = step * torch.clamp(block[:, c].abs(), min=1.0)
                delta = torch.zeros_like(block)
                delta[:, c] = h
                plus = [a if j != k else group.manifold.plus(block, delta) for j, a in enumerate(args)]
                minus = [a if j != k else group.manifold.plus(block, -delta) for j, a in enumerate(args)]
                rp, _ = rg.function.evaluate(plus, data, False)
                rm, _ = rg.function.evaluate(minus, data, False)
                fd[:, :, c] = (rp - rm) / (2.0 * h[:, None])
            out.append(JacobianComparison(rg.name, arg, _relative(Ja, Jd), _relative(Ja, fd), _relative(Jd, fd)))
    return out
