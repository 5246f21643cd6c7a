"""Options of the trust-region loop (Ceres's names and defaults)."""

from __future__ import annotations

from dataclasses import dataclass

from sbax.enums import DampingRule as DampingRule
from sbax.enums import DoglegType as DoglegType
from sbax.enums import StepAcceptance as StepAcceptance
from sbax.enums import TrustRegionStrategyType as TrustRegionStrategyType


@dataclass(frozen=True, kw_only=True)
class TrustRegionOptions:
    """Controls the trust-region loop. Defaults are Ceres's."""

    strategy: TrustRegionStrategyType = TrustRegionStrategyType.LEVENBERG_MARQUARDT
    dogleg_type: DoglegType = DoglegType.TRADITIONAL
    damping_rule: DampingRule = DampingRule.CERES
    step_acceptance: StepAcceptance = StepAcceptance.MODEL_RATIO
    initial_trust_region_radius: float = 1e4  # 1/λ₀
    max_trust_region_radius: float = 1e16
    min_trust_region_radius: float = 1e-32
    min_relative_decrease: float = 1e-3
    min_lm_diagonal: float = 1e-6
    max_lm_diagonal: float = 1e32
    max_num_consecutive_invalid_steps: int = 5
    max_num_iterations: int = 50
    # stop after this many accepted steps, before linearizing at the last (ddlm's sub-problems,
    # which take K steps each and whose Jacobian at the end nobody reads); None: no limit
    max_num_successful_steps: int | None = None
    max_solver_time_in_seconds: float = 1e9
    function_tolerance: float = 1e-6  # stop when |Δcost| <= function_tolerance · cost
    gradient_tolerance: float = 1e-10  # stop when ‖x − (x ⊞ −g)‖∞ <= gradient_tolerance
    parameter_tolerance: float = 1e-8  # stop when ‖Δx‖ <= (‖x‖ + parameter_tolerance) · parameter_tolerance
    jacobi_scaling: bool = True
    eta: float = 1e-1  # forcing sequence for the iterative linear solvers

    @classmethod
    def ceres_defaults(cls, **overrides) -> "TrustRegionOptions":
        return cls(**overrides)

    @classmethod
    def stba_paper(cls, **overrides) -> "TrustRegionOptions":
        """Algorithm 1 of the STBA paper: λ₀ = 1e-4, ×3 / ÷3, any decrease accepted, 100 iterations, ε = 1e-6."""
        base: dict[str, object] = dict(
            damping_rule=DampingRule.STBA_PAPER, step_acceptance=StepAcceptance.COST_DECREASE,
            initial_trust_region_radius=1e4, min_relative_decrease=0.0,
            max_num_iterations=100, function_tolerance=1e-6, gradient_tolerance=1e-6, parameter_tolerance=1e-6,
        )
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]  # the fields' own types, checked by validate()

    def validate(self) -> None:
        TrustRegionStrategyType(self.strategy)
        DoglegType(self.dogleg_type)
        DampingRule(self.damping_rule)
        StepAcceptance(self.step_acceptance)
        for name in ("initial_trust_region_radius", "max_trust_region_radius", "min_lm_diagonal", "max_lm_diagonal"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.initial_trust_region_radius > self.max_trust_region_radius:
            raise ValueError("initial_trust_region_radius must be <= max_trust_region_radius")
        if self.min_lm_diagonal > self.max_lm_diagonal:
            raise ValueError("min_lm_diagonal must be <= max_lm_diagonal")
        if self.max_num_iterations < 0:
            raise ValueError(f"max_num_iterations must be >= 0, got {self.max_num_iterations}")
        if self.max_num_successful_steps is not None and self.max_num_successful_steps < 1:
            raise ValueError(f"max_num_successful_steps must be >= 1 or None, got {self.max_num_successful_steps}")
        if self.max_num_consecutive_invalid_steps < 0:
            raise ValueError("max_num_consecutive_invalid_steps must be >= 0")
        for name in ("function_tolerance", "gradient_tolerance", "parameter_tolerance", "max_solver_time_in_seconds",
                     "min_relative_decrease"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.eta <= 1:
            raise ValueError(f"eta must be in (0, 1], got {self.eta}")
