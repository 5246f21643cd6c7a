"""Trust-region strategies: Levenberg–Marquardt and Dog-leg, with Ceres's semantics.

Both work on the Jacobi-scaled problem: J̃ = J S with S = diag(1 / (1 + ‖J_col‖)) fixed at
the first iteration, as Ceres does. With D̃² = clamp(diag(J̃ᵀJ̃), min_lm_diagonal,
max_lm_diagonal):

* LM (Moré 1978; Ceres ``levenberg_marquardt_strategy.cc``) solves
  (J̃ᵀJ̃ + D̃²/μ) y = −J̃ᵀr, i.e. (JᵀJ + S⁻² D̃²/μ) Δ = −g for Δ = S y — the linear solvers
  get that damping diagonal in the problem's own coordinates. μ is the trust-region
  radius: μ ← μ / max(1/3, 1 − (2ρ − 1)³) and v ← 2 after a successful step,
  μ ← μ / v and v ← 2v after an unsuccessful or invalid one.
* Dog-leg (Powell; Ceres ``dogleg_strategy.cc``) works in z = D̃ y: the Cauchy point −α ĝ
  with ĝ = D̃⁻¹ J̃ᵀ r and α = ‖ĝ‖² / ‖J̃ D̃⁻¹ ĝ‖², the Gauss–Newton step from the solver with a
  tiny damping μ D̃² (μ from 1e-8, ×10 while the solve fails), then either the traditional
  dog-leg path or the minimiser of the model over span{ĝ, GN} inside ‖z‖ ≤ radius
  (subspace). Radius ×½ when ρ < 0.25, max(radius, 3‖z‖) when ρ > 0.75; a rejected step
  halves it and reuses the Cauchy and Gauss–Newton steps.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, replace

import numpy as np
import torch

from sbax.hostmath import SMALL
from sbax.linear_solvers.base import LinearSolverSummary, LinearSolverTermination, dot
from sbax.minimizers.options import DampingRule, DoglegType, TrustRegionOptions


@dataclass
class StepResult:
    step: dict[str, torch.Tensor] | None  # Δ in the problem's coordinates; None when invalid
    linear_summary: LinearSolverSummary


class TrustRegionStrategy:
    def __init__(self, options: TrustRegionOptions, linear_solver):
        self.options = options
        self.linear_solver = linear_solver
        self.radius = options.initial_trust_region_radius

    def compute_step(self, lin, scaling) -> StepResult:
        raise NotImplementedError

    def step_accepted(self, rho: float) -> None: ...
    def step_rejected(self, rho: float) -> None: ...

    def state_dict(self) -> dict[str, float | bool]:
        """What the strategy carries from one iteration to the next (for a checkpoint)."""
        return {"radius": self.radius}

    def load_state_dict(self, state: dict[str, float | bool]) -> None:
        self.radius = float(state["radius"])

    def step_is_invalid(self) -> None:
        self.step_rejected(0.0)

    def _scaled_diagonal(self, lin, scaling, squared=None):
        """D̃² = clamp(S² diag(JᵀJ)); ``squared``: S² when the caller has it."""
        cn = lin.jacobian_column_norms_squared()
        o = self.options
        if squared is None:
            squared = {n: scaling[n] ** 2 for n in cn}
        return {n: torch.clamp(cn[n] * squared[n], o.min_lm_diagonal, o.max_lm_diagonal) for n in cn}


def _small(t: torch.Tensor) -> bool:
    """Up to :data:`sbax.hostmath.SMALL` entries a CPU tensor's elementwise arithmetic here is NumPy's
    (the same IEEE operations, so the same numbers): a torch call costs more than such a small array's."""
    return t.numel() <= SMALL and t.is_cpu


def _unit_damping(cn: torch.Tensor, s: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """S⁻² clamp(S² diag(JᵀJ), lo, hi) of one parameter group (S: its Jacobi scaling)."""
    if _small(cn) and s.is_cpu and cn.dtype == s.dtype:
        c, q = cn.numpy(), s.numpy()
        squared = q * q  # torch's s ** 2 is s * s
        return torch.from_numpy(np.minimum(np.maximum(c * squared, lo), hi) / squared)
    squared = s ** 2
    return torch.clamp(cn * squared, lo, hi) / squared


class LevenbergMarquardtStrategy(TrustRegionStrategy):
    def __init__(self, options, linear_solver):
        super().__init__(options, linear_solver)
        self.decrease_factor = 2.0

    def compute_step(self, lin, scaling) -> StepResult:
        # S⁻² D̃² depends only on the linearization (S is fixed): a rejected step's retry, at
        # the same point with a smaller radius, divides the same diagonal by the new radius.
        cached = self._unit_damping
        if cached is None or cached[0]() is not lin or cached[1] is not scaling:
            o = self.options
            cn = lin.jacobian_column_norms_squared()
            unit = {n: _unit_damping(cn[n], scaling[n], o.min_lm_diagonal, o.max_lm_diagonal) for n in cn}
            # a weak reference: the loop frees the old Jacobian before it builds the next one
            self._unit_damping = cached = (weakref.ref(lin), scaling, unit)
        radius = self.radius
        damping = {n: torch.from_numpy(d.numpy() / radius) if _small(d) else d / radius for n, d in cached[2].items()}
        step, summary = self.linear_solver.solve(lin, damping, eta=self.options.eta)
        return StepResult(step, summary)

    # (weak reference to the linearization, scaling, S⁻² D̃²) of the last step, identity-compared
    _unit_damping: tuple | None = None

    def state_dict(self) -> dict[str, float | bool]:
        return {"radius": self.radius, "decrease_factor": self.decrease_factor}

    def load_state_dict(self, state: dict[str, float | bool]) -> None:
        self.radius = float(state["radius"])
        self.decrease_factor = float(state["decrease_factor"])

    @property
    def lam(self) -> float:
        return 1.0 / self.radius

    def step_accepted(self, rho: float) -> None:
        o = self.options
        if o.damping_rule == DampingRule.STBA_PAPER:
            self.radius = min(o.max_trust_region_radius, self.radius * 3.0)
            return
        self.radius = self.radius / max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        self.radius = min(o.max_trust_region_radius, self.radius)
        self.decrease_factor = 2.0

    def step_rejected(self, rho: float) -> None:
        if self.options.damping_rule == DampingRule.STBA_PAPER:
            self.radius = self.radius / 3.0
            return
        self.radius = self.radius / self.decrease_factor
        self.decrease_factor *= 2.0


class DoglegStrategy(TrustRegionStrategy):
    min_mu = 1e-8
    max_mu = 1.0
    mu_increase_factor = 10.0
    increase_threshold = 0.75
    decrease_threshold = 0.25

    def __init__(self, options, linear_solver):
        super().__init__(options, linear_solver)
        self.mu = self.min_mu
        self.mu_at_prepare = self.min_mu  # μ when the cached Cauchy / Gauss–Newton steps were computed
        self.reuse = False
        self._cache = None
        self.step_norm = 0.0

    def state_dict(self) -> dict[str, float | bool]:
        return {"radius": self.radius, "mu": self.mu, "mu_at_prepare": self.mu_at_prepare, "reuse": self.reuse}

    def load_state_dict(self, state: dict[str, float | bool]) -> None:
        """A reused step is recomputed from the μ it was first computed with (the cache is not
        stored): the recomputation is deterministic and leaves μ as it was."""
        self.radius = float(state["radius"])
        self.reuse = bool(state["reuse"])
        self.mu_at_prepare = float(state["mu_at_prepare"])
        self.mu = self.mu_at_prepare if self.reuse else float(state["mu"])
        self._cache = None

    def _prepare(self, lin, scaling):
        """Cauchy point and Gauss–Newton step in z = D̃ y coordinates."""
        self.mu_at_prepare = self.mu
        D2 = self._scaled_diagonal(lin, scaling)
        D = {n: torch.sqrt(v) for n, v in D2.items()}
        g = lin.gradient
        g_hat = {n: scaling[n] * g[n] / D[n] for n in g}  # D̃⁻¹ J̃ᵀ r
        # α = ‖ĝ‖² / ‖J̃ D̃⁻¹ ĝ‖², with J̃ D̃⁻¹ ĝ = J (S D̃⁻¹ ĝ)
        Jg = lin.j({n: scaling[n] * g_hat[n] / D[n] for n in g})
        jg2 = float(sum((y * y).sum() for y in Jg))
        g2 = float(dot(g_hat, g_hat))
        alpha = g2 / jg2 if jg2 > 0 else 0.0
        gn, summary = None, None
        while self.mu <= self.max_mu:
            damping = {n: self.mu * D2[n] / scaling[n] ** 2 for n in D2}
            step, summary = self.linear_solver.solve(lin, damping, eta=self.options.eta)
            if step is not None and summary.termination != LinearSolverTermination.FAILURE:
                gn = {n: D[n] * step[n] / scaling[n] for n in step}  # z = D̃ S⁻¹ Δ
                break
            self.mu *= self.mu_increase_factor
        if gn is not None:
            self.mu = max(self.min_mu, 2.0 * self.mu / self.mu_increase_factor)
        self._cache = (D, g_hat, alpha, gn, summary, weakref.ref(lin))  # weak: the old Jacobian is freed on success

    def compute_step(self, lin, scaling) -> StepResult:
        if not (self.reuse and self._cache is not None and self._cache[5]() is lin):
            self._prepare(lin, scaling)
        self.reuse = False
        D, g_hat, alpha, gn, summary, _ = self._cache
        if gn is None:
            return StepResult(None, summary)
        if self.options.dogleg_type == DoglegType.SUBSPACE:
            z = self._subspace_step(lin, scaling, D, g_hat, gn)
        else:
            z = self._traditional_step(g_hat, alpha, gn)
        self.step_norm = float(torch.sqrt(dot(z, z)))
        # the step is a point of the dog-leg path, not the solver's own solution: the loop judges
        # it against the model of J, so whatever model decrease the solver gave for its step goes
        if summary.model_cost_change is not None:
            summary = replace(summary, model_cost_change=None)
        return StepResult({n: scaling[n] * z[n] / D[n] for n in z}, summary)

    def _traditional_step(self, g, alpha, gn):
        radius = self.radius
        g_norm = float(torch.sqrt(dot(g, g)))
        gn_norm = float(torch.sqrt(dot(gn, gn)))
        if gn_norm <= radius:
            return gn
        if g_norm * alpha >= radius:
            return {n: -(radius / g_norm) * g[n] for n in g}
        a = {n: -alpha * g[n] for n in g}
        b = gn
        b_dot_a = float(dot(b, a))
        a2 = float(dot(a, a))
        b_minus_a2 = a2 - 2.0 * b_dot_a + float(dot(b, b))
        c = b_dot_a - a2
        d = math.sqrt(c * c + b_minus_a2 * (radius * radius - a2))
        beta = (d - c) / b_minus_a2 if c <= 0 else (radius * radius - a2) / (d + c)
        return {n: (-alpha * (1.0 - beta)) * g[n] + beta * gn[n] for n in g}

    def _subspace_step(self, lin, scaling, D, g, gn):
        """Minimise m(z) = ĝᵀz + ½ zᵀ H z over z ∈ span{ĝ, GN}, ‖z‖ ≤ radius (H = D̃⁻¹ J̃ᵀJ̃ D̃⁻¹)."""
        g_norm = float(torch.sqrt(dot(g, g)))
        y1 = {n: g[n] / g_norm for n in g}
        proj = float(dot(gn, y1))
        w = {n: gn[n] - proj * y1[n] for n in gn}
        w_norm = float(torch.sqrt(dot(w, w)))
        basis = [y1]
        if w_norm > 1e-12 * max(1.0, float(torch.sqrt(dot(gn, gn)))):
            basis.append({n: w[n] / w_norm for n in w})
        k = len(basis)
        Jb = [lin.j({n: scaling[n] * y[n] / D[n] for n in y}) for y in basis]
        H = torch.zeros(k, k, dtype=torch.float64)
        for i in range(k):
            for j in range(k):
                H[i, j] = float(sum((a * b).sum() for a, b in zip(Jb[i], Jb[j])))
        gs = torch.tensor([float(dot(g, y)) for y in basis], dtype=torch.float64)
        coef = _trust_region_2d(H, gs, self.radius)
        return {n: sum(float(coef[i]) * basis[i][n] for i in range(k)) for n in g}

    def step_accepted(self, rho: float) -> None:
        if rho < self.decrease_threshold:
            self.radius *= 0.5
        if rho > self.increase_threshold:
            self.radius = max(self.radius, 3.0 * self.step_norm)
        self.radius = min(self.options.max_trust_region_radius, self.radius)
        self.reuse = False

    def step_rejected(self, rho: float) -> None:
        self.radius *= 0.5
        self.reuse = True

    def step_is_invalid(self) -> None:
        self.step_rejected(0.0)
        self.reuse = False
        self.mu = min(self.max_mu, self.mu * self.mu_increase_factor)


def _trust_region_2d(H: torch.Tensor, g: torch.Tensor, radius: float) -> torch.Tensor:
    """argmin gᵀc + ½ cᵀHc subject to ‖c‖ ≤ radius for a 1x1 or 2x2 PSD H (secular equation by bisection)."""
    evals, evecs = torch.linalg.eigh(H)
    gt = evecs.T @ g

    def c_of(lam):
        return -(evecs @ (gt / (evals + lam)))

    if float(evals.min()) > 0:
        c = c_of(0.0)
        if float(c.norm()) <= radius:
            return c
    lo = max(0.0, -float(evals.min())) + 1e-300
    hi = lo + float(g.norm()) / radius + float(evals.abs().max()) + 1.0
    while float(c_of(hi).norm()) > radius:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(c_of(mid).norm()) > radius:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return c_of(hi)
