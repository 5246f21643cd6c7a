"""First-order baselines: torch.optim's SGD, RMSProp and Adam on the same objective (DeepLM Fig. 8).

The objective is the solver's own ½ Σ ρ(‖r_i‖²); its gradient g = Jᵀ r comes from the same
:class:`~sbax.evaluator.Linearization` the LM solvers use (robust-corrected, constant entries
zero), and is handed to the torch optimiser as ``.grad``. The optimiser updates the
parameters in their own coordinates (for the BAL angle-axis, as additive updates do); a
parameter group on a non-Euclidean manifold is updated in its ambient coordinates too.
Iterations stop at ``max_num_iterations`` or the time limit; the best point seen is
returned, so a diverging optimiser still reports an honest cost.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import StrEnum

import torch

from sbax.minimizers.state import TrustRegionState
from sbax.summary import (
    STOPPED_BY_CALLBACK,
    IterationSummary,
    SolverSummary,
    TerminationType,
    build_summary,
    max_iterations_reached,
    max_time_reached,
    notify,
)
from sbax.timing import PhaseTimes


class FirstOrderType(StrEnum):
    SGD = "sgd"
    RMSPROP = "rmsprop"
    ADAM = "adam"


@dataclass(frozen=True, kw_only=True)
class FirstOrderOptions:
    learning_rate: float = 1e-3
    momentum: float = 0.9  # SGD and RMSProp

    def validate(self) -> None:
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"learning_rate must be finite and > 0, got {self.learning_rate}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")


def _optimizer(kind: FirstOrderType, params, o: FirstOrderOptions):
    if kind == FirstOrderType.SGD:
        return torch.optim.SGD(params, lr=o.learning_rate, momentum=o.momentum)
    if kind == FirstOrderType.RMSPROP:
        return torch.optim.RMSprop(params, lr=o.learning_rate, momentum=o.momentum)
    return torch.optim.Adam(params, lr=o.learning_rate)


class FirstOrderMinimizer:
    """``minimize(values)`` with one torch optimiser; the summary has one record per step."""

    def __init__(self, problem, evaluator, kind: FirstOrderType | str, options: FirstOrderOptions,
                 max_num_iterations: int, max_solver_time_in_seconds: float = math.inf, callbacks=None):
        options.validate()
        self.problem = problem
        self.evaluator = evaluator
        self.kind = FirstOrderType(kind)
        self.options = options
        self.max_num_iterations = max_num_iterations
        self.max_time = max_solver_time_in_seconds
        self.callbacks = list(callbacks or [])
        self.times = PhaseTimes()

    def minimize(self, values: dict[str, torch.Tensor], state: TrustRegionState | None = None, *, setup_s: float = 0.0
                 ) -> tuple[dict[str, torch.Tensor], SolverSummary]:
        """Runs the optimiser from ``values``; ``setup_s`` (time spent preparing) counts in every reported time."""
        if state is not None:
            raise ValueError("the first-order methods have no resumable state")
        start = time.perf_counter() - setup_s
        params = {n: v.detach().clone() for n, v in values.items()}
        opt = _optimizer(self.kind, list(params.values()), self.options)
        best, best_cost = dict(params), math.inf
        records = []
        initial_cost = math.nan
        termination, message = TerminationType.NO_CONVERGENCE, max_iterations_reached(self.max_num_iterations)
        for it in range(self.max_num_iterations + 1):
            with self.times.phase("jacobian_evaluation"):
                lin = self.evaluator.linearize(params)
            cost = float(lin.cost)
            if it == 0:
                initial_cost = cost
            if math.isfinite(cost) and cost < best_cost:
                best, best_cost = {n: p.clone() for n, p in params.items()}, cost
            grad = lin.gradient
            record = IterationSummary(it, cost,
                                      gradient_max_norm=max(float(g.abs().max()) for g in grad.values() if g.numel()),
                                      step_is_successful=math.isfinite(cost),
                                      cumulative_time_s=time.perf_counter() - start)
            records.append(record)
            if not notify(self.callbacks, record):
                termination, message = TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK
                break
            if not math.isfinite(cost):
                termination, message = TerminationType.FAILURE, f"The cost is not finite at iteration {it}: {cost}"
                break
            if it == self.max_num_iterations:
                break
            elapsed = time.perf_counter() - start
            if elapsed >= self.max_time:
                termination, message = TerminationType.NO_CONVERGENCE, max_time_reached(elapsed, self.max_time)
                break
            for n, p in params.items():
                p.grad = grad[n]
            with self.times.phase("update"):
                opt.step()
        best_record_cost = best_cost if math.isfinite(best_cost) else records[-1].cost
        return best, build_summary(termination, message, initial_cost=initial_cost, final_cost=best_record_cost,
                                   records=records, phase_times=self.times.to_dict(),
                                   total_time_s=time.perf_counter() - start, problem=self.problem,
                                   usable=math.isfinite(best_cost))
