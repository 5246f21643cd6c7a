"""What a solve reports: per-iteration records and the Ceres-style solver summary.

The three loops (the trust-region loop, domain decomposition's epochs, the first-order
baselines) share what is not their algorithm: :func:`notify` is the one callback rule (every
callback sees every record, including iteration 0; if any returns False the solve ends with
USER_SUCCESS after that record), the termination messages (:func:`gradient_tolerance_reached`,
... — Ceres's wording, with the numbers) and :func:`build_summary`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Callable, Iterable


class TerminationType(StrEnum):
    CONVERGENCE = "CONVERGENCE"  # a tolerance was reached
    NO_CONVERGENCE = "NO_CONVERGENCE"  # iteration or time limit
    FAILURE = "FAILURE"  # too many invalid steps, or a non-finite initial cost
    USER_SUCCESS = "USER_SUCCESS"  # stopped by a callback; the best state is kept
    USER_INTERRUPT = "USER_INTERRUPT"  # Ctrl-C (SIGINT); the best state reached is kept


@dataclass
class IterationSummary:
    iteration: int
    cost: float
    cost_change: float = 0.0
    gradient_max_norm: float = 0.0
    step_norm: float = 0.0
    relative_decrease: float = 0.0  # tr_ratio
    trust_region_radius: float = 0.0
    linear_solver_iterations: int = 0
    iteration_time_s: float = 0.0
    cumulative_time_s: float = 0.0
    step_is_successful: bool = True
    step_is_valid: bool = True
    num_clusters: int | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["time_s"] = self.cumulative_time_s
        return d


TABLE_HEADER = (
    "iter      cost      cost_change  |gradient|   |step|    tr_ratio  tr_radius "
    " ls_iter  iter_time  total_time  clusters"
)


def format_iteration(it: IterationSummary) -> str:
    clusters = "-" if it.num_clusters is None else str(it.num_clusters)
    return (
        f"{it.iteration:4d}  {it.cost:.6e}  {it.cost_change: .2e}  {it.gradient_max_norm:.2e}  {it.step_norm:.2e}"
        f"  {it.relative_decrease: .2e}  {it.trust_region_radius:.2e}  {it.linear_solver_iterations:7d}"
        f"  {it.iteration_time_s:.2e}  {it.cumulative_time_s:.2e}  {clusters:>8s}"
    )


@dataclass
class SolverSummary:
    termination_type: TerminationType
    message: str
    initial_cost: float
    final_cost: float
    iterations: list[IterationSummary] = field(default_factory=list)
    options_given: dict[str, Any] = field(default_factory=dict)
    options_used: dict[str, Any] = field(default_factory=dict)
    phase_times: dict[str, dict[str, float]] = field(default_factory=dict)
    total_time_s: float = 0.0
    num_residuals: int = 0
    num_parameters: int = 0
    problem_info: dict[str, Any] = field(default_factory=dict)  # num_cameras, num_points, num_observations
    usable: bool = True

    @property
    def num_iterations(self) -> int:
        """Steps tried (Ceres's iteration count less its iteration 0)."""
        return max(0, len(self.iterations) - 1)

    @property
    def num_successful_steps(self) -> int:
        return sum(1 for it in self.iterations[1:] if it.step_is_successful)

    @property
    def num_unsuccessful_steps(self) -> int:
        return self.num_iterations - self.num_successful_steps

    def brief_report(self) -> str:
        return (
            f"sbax: {self.termination_type}, initial cost {self.initial_cost:.9e}, final cost {self.final_cost:.9e}, "
            f"{self.num_iterations} iterations, {self.total_time_s:.3f} s"
        )

    def full_report(self) -> str:
        lines = ["", "Solver Summary (sbax)", ""]
        info = dict(self.problem_info)
        for key in ("num_cameras", "num_points", "num_observations"):
            if key in info:
                lines.append(f"{key:<28s}{info[key]:>14d}")
        lines.append(f"{'num_parameters':<28s}{self.num_parameters:>14d}")
        lines.append(f"{'num_residuals':<28s}{self.num_residuals:>14d}")
        lines.append("")
        lines.append(f"{'':<28s}{'Given':>22s}{'Used':>22s}")
        for key in sorted(set(self.options_given) | set(self.options_used)):
            given = str(self.options_given.get(key, "-"))
            used = str(self.options_used.get(key, given))
            lines.append(f"{key:<28s}{given:>22s}{used:>22s}")
        lines.append("")
        lines.append("Cost:")
        lines.append(f"{'Initial':<28s}{self.initial_cost:>22.9e}")
        lines.append(f"{'Final':<28s}{self.final_cost:>22.9e}")
        lines.append(f"{'Change':<28s}{self.initial_cost - self.final_cost:>22.9e}")
        lines.append("")
        lines.append(f"{'Minimizer iterations':<28s}{self.num_iterations:>14d}")
        lines.append(f"{'Successful steps':<28s}{self.num_successful_steps:>14d}")
        lines.append(f"{'Unsuccessful steps':<28s}{self.num_unsuccessful_steps:>14d}")
        lines.append("")
        lines.append(f"{'Time (in seconds):':<28s}{'time':>14s}{'calls':>10s}")
        for name, entry in self.phase_times.items():
            lines.append(f"  {name:<26s}{entry['time_s']:>14.4f}{int(entry['calls']):>10d}")
        lines.append(f"{'Total':<28s}{self.total_time_s:>14.4f}")
        lines.append("")
        lines.append(f"Termination: {self.termination_type} ({self.message})")
        if not self.usable:
            lines.append("The solution is NOT usable (non-finite cost or parameters).")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return str(v)
            return v

        d = {
            "initial_cost": clean(self.initial_cost),
            "final_cost": clean(self.final_cost),
            "termination_type": str(self.termination_type),
            "message": self.message,
            "num_iterations": self.num_iterations,
            "num_successful_steps": self.num_successful_steps,
            "num_unsuccessful_steps": self.num_unsuccessful_steps,
            "total_time_s": self.total_time_s,
            "num_residuals": self.num_residuals,
            "num_parameters": self.num_parameters,
            "usable": self.usable,
            "options_given": {k: str(v) for k, v in self.options_given.items()},
            "options_used": {k: str(v) for k, v in self.options_used.items()},
            "phase_times": self.phase_times,
            "iterations": [{k: clean(v) for k, v in it.to_dict().items()} for it in self.iterations],
        }
        d.update(self.problem_info)
        return d


# --------------------------------------------------------------------------------------------
# Shared by the loops: the callback rule, the termination messages, the summary.

Callback = Callable[[IterationSummary], "bool | None"]  # return False to stop (USER_SUCCESS)

STOPPED_BY_CALLBACK = "Stopped by a callback."


def notify(callbacks: Iterable[Callback], record: IterationSummary) -> bool:
    """Tells every callback about ``record`` (all of them, always); False when any returned False."""
    keep_going = True
    for cb in callbacks:
        if cb(record) is False:
            keep_going = False
    return keep_going


def gradient_tolerance_reached(norm: float, tolerance: float) -> str:
    return f"Gradient tolerance reached. Gradient max norm: {norm:.6e} <= {tolerance:.6e}"


def function_tolerance_reached(cost_change: float, cost: float, tolerance: float) -> str:
    return ("Function tolerance reached. |cost_change|/cost: "
            f"{abs(cost_change) / max(cost, 1e-300):.6e} <= {tolerance:.6e}")


def max_iterations_reached(count: int, unit: str = "iterations") -> str:
    return f"Maximum number of {unit} reached. Number of {unit}: {count}."


def max_time_reached(elapsed_s: float, limit_s: float) -> str:
    return f"Maximum solver time reached. Total solver time: {elapsed_s:.3f} >= {limit_s:.3f}."


def initial_cost_not_finite(cost: float) -> str:
    return f"Initial cost is not finite: {cost}"


def build_summary(termination: TerminationType, message: str, *, initial_cost: float, final_cost: float,
                  records: list[IterationSummary], phase_times: dict[str, dict[str, float]], total_time_s: float,
                  problem, usable: bool) -> SolverSummary:
    """The summary of a finished loop (``problem``: for its residual and parameter counts)."""
    return SolverSummary(
        termination_type=termination, message=message, initial_cost=initial_cost, final_cost=final_cost,
        iterations=records, phase_times=phase_times, total_time_s=total_time_s,
        num_residuals=problem.num_residuals, num_parameters=problem.num_parameters, usable=usable,
    )
