"""Robust loss functions ρ(s) of the squared residual norm s = ‖r‖², as in Ceres.

Each returns ``(ρ, ρ′, ρ″)``; the cost of a residual block is ½ ρ(s). The solver applies
them to the Jacobian with the Triggs correction (Triggs et al., "Bundle Adjustment — A
Modern Synthesis", 2000, Sec. 4.3; Ceres ``internal/ceres/corrector.cc``): with
α = 1 − √(1 + 2 s ρ″/ρ′) the corrected residual is √ρ′/(1 − α) · r and the corrected
Jacobian √ρ′ (I − α r rᵀ/‖r‖²) J, so that the Gauss–Newton model of the robustified cost
has the right gradient and curvature along r. Where ρ″ ≤ 0 (the usual case for robust
losses past their scale) the correction is the plain √ρ′ scaling, exactly as Ceres does.

>>> import torch
>>> rho, d1, d2 = HuberLoss(1.0).evaluate(torch.tensor([0.25, 4.0], dtype=torch.float64))
>>> rho.tolist()
[0.25, 3.0]
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import torch


class LossFunction:
    """ρ(s) with its first and second derivatives, elementwise over ``s``."""

    name = "trivial"

    def evaluate(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    @property
    def is_trivial(self) -> bool:
        return False


@dataclass(frozen=True)
class TrivialLoss(LossFunction):
    """ρ(s) = s: plain least squares."""

    name = "trivial"

    def evaluate(self, s):
        return s, torch.ones_like(s), torch.zeros_like(s)

    @property
    def is_trivial(self) -> bool:
        return True

    def __str__(self) -> str:
        return "trivial"


@dataclass(frozen=True)
class HuberLoss(LossFunction):
    """ρ(s) = s for s ≤ a², 2a√s − a² beyond."""

    scale: float
    name = "huber"

    def evaluate(self, s):
        a, b = self.scale, self.scale**2
        inside = s <= b
        root = torch.sqrt(torch.where(inside, torch.ones_like(s), s))
        rho = torch.where(inside, s, 2.0 * a * root - b)
        rho1 = torch.where(inside, torch.ones_like(s), a / root)
        rho2 = torch.where(inside, torch.zeros_like(s), -0.5 * rho1 / torch.where(inside, torch.ones_like(s), s))
        return rho, rho1, rho2

    def __str__(self) -> str:
        return f"huber:{self.scale:g}"


@dataclass(frozen=True)
class CauchyLoss(LossFunction):
    """ρ(s) = a² log(1 + s/a²)."""

    scale: float
    name = "cauchy"

    def evaluate(self, s):
        b = self.scale**2
        c = 1.0 / b
        inv = 1.0 / (1.0 + s * c)
        return b * torch.log1p(s * c), inv, -c * inv * inv

    def __str__(self) -> str:
        return f"cauchy:{self.scale:g}"


@dataclass(frozen=True)
class SoftLOneLoss(LossFunction):
    """ρ(s) = 2a² (√(1 + s/a²) − 1)."""

    scale: float
    name = "soft_l1"

    def evaluate(self, s):
        b = self.scale**2
        c = 1.0 / b
        sum_ = 1.0 + s * c
        tmp = torch.sqrt(sum_)
        return 2.0 * b * (tmp - 1.0), 1.0 / tmp, -(c * 0.5) / (sum_ * tmp)

    def __str__(self) -> str:
        return f"soft_l1:{self.scale:g}"


@dataclass(frozen=True)
class TukeyLoss(LossFunction):
    """ρ(s) = a²/3 (1 − (1 − s/a²)³) for s ≤ a², a²/3 beyond (Ceres's TukeyLoss)."""

    scale: float
    name = "tukey"

    def evaluate(self, s):
        b = self.scale**2
        inside = s <= b
        value = 1.0 - s / b
        rho = torch.where(inside, b / 3.0 * (1.0 - value**3), torch.full_like(s, b / 3.0))
        rho1 = torch.where(inside, value * value, torch.zeros_like(s))
        rho2 = torch.where(inside, -2.0 / b * value, torch.zeros_like(s))
        return rho, rho1, rho2

    def __str__(self) -> str:
        return f"tukey:{self.scale:g}"


_LOSSES = {"huber": HuberLoss, "cauchy": CauchyLoss, "soft_l1": SoftLOneLoss, "softl1": SoftLOneLoss,
           "tukey": TukeyLoss}


def parse_loss(spec: str) -> LossFunction:
    """Parses ``trivial``, ``huber:S``, ``cauchy:S``, ``soft_l1:S`` or ``tukey:S``."""
    spec = spec.strip().lower()
    if spec in ("trivial", "none", "squared", "l2"):
        return TrivialLoss()
    name, _, scale = spec.partition(":")
    if name not in _LOSSES:
        raise ValueError(f"unknown loss {spec!r}: expected trivial, huber:S, cauchy:S, soft_l1:S or tukey:S")
    try:
        value = float(scale) if scale else 1.0
    except ValueError:
        raise ValueError(f"loss scale must be a number, got {scale!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise ValueError(f"loss scale must be a finite number > 0, got {scale!r}")
    if not sys.float_info.min <= value * value < math.inf:  # the losses work with scale²
        raise ValueError(f"loss scale {scale!r} is out of range: its square must be a normal float "
                         f"({math.sqrt(sys.float_info.min):.1e} <= S <= {math.sqrt(sys.float_info.max):.1e})")
    return _LOSSES[name](value)


def triggs_correction(sq_norm: torch.Tensor, rho1: torch.Tensor, rho2: torch.Tensor):
    """Returns ``(sqrt_rho1, residual_scaling, alpha_sq_norm)`` per residual block (Ceres's Corrector).

    Corrected residual: ``residual_scaling * r``; corrected Jacobian:
    ``sqrt_rho1 * (J - alpha_sq_norm * r (rᵀ J))``.
    """
    sqrt_rho1 = torch.sqrt(torch.clamp(rho1, min=0.0))
    use = (sq_norm > 0) & (rho2 > 0)
    safe_rho1 = torch.where(use, rho1, torch.ones_like(rho1))
    safe_sq = torch.where(use, sq_norm, torch.ones_like(sq_norm))
    alpha = 1.0 - torch.sqrt(1.0 + 2.0 * safe_sq * rho2 / safe_rho1)
    residual_scaling = torch.where(use, sqrt_rho1 / (1.0 - alpha), sqrt_rho1)
    alpha_sq_norm = torch.where(use, alpha / safe_sq, torch.zeros_like(sq_norm))
    return sqrt_rho1, residual_scaling, alpha_sq_norm
