"""The trust-region loop, written once (Ceres ``trust_region_minimizer.cc`` semantics).

At x with residuals r and Jacobian J the strategy proposes Δ; the model decrease is
m = −(r + ½ JΔ)ᵀ(JΔ) (or the decrease of the model the linear solver says its step minimises,
``LinearSolverSummary.model_cost_change``: STBA's split model) and the step quality
ρ = (F(x) − F(x ⊞ Δ)) / m. A step is invalid
when the linear solver fails, Δ is not finite or m ≤ 0 (the radius shrinks; more than
``max_num_consecutive_invalid_steps`` in a row ends the solve with FAILURE). Otherwise, in
Ceres's order: the parameter tolerance ‖Δx‖ ≤ (‖x‖ + ε_p) ε_p and the function tolerance
|ΔF| ≤ ε_f F end the solve at x; ρ > ``min_relative_decrease`` accepts the step, after
which the gradient tolerance ‖x − (x ⊞ −g)‖∞ ≤ ε_g is checked. Iteration and time limits
give NO_CONVERGENCE. The loop is monotone, so the point it returns is the best seen.

At the top of every iteration the loop's whole state is a :class:`TrustRegionState`; the
``state_callbacks`` see it (a checkpoint writer keeps it), and ``minimize(values, state=...)``
continues from one to the same result as the unbroken solve. Ctrl-C ends the solve with
USER_INTERRUPT and the best point reached. In the main thread the loop takes SIGINT (and a
SIGTERM the program treats as Ctrl-C, as the command line does) over while it runs: the first
one is noted and the solve ends at the top of the next iteration (never in the middle of a
compiled kernel, where an exception cannot be raised cleanly); a second one raises
KeyboardInterrupt at once. A KeyboardInterrupt raised inside an iteration (another
thread's handler, a callback) ends it the same way; ``self.state`` then is the state at the
top of the interrupted iteration, from which a resumed solve repeats it exactly.

Levenberg–Marquardt, Dog-leg and STBA are strategies / linear solvers of this one loop.
"""

from __future__ import annotations

import logging
import math
import operator
import signal
import threading
import time
from typing import Any, Callable

import torch

from sbax.evaluator import rows_dot
from sbax.hostmath import all_finite, floats, host, max_abs, sum_of_products
from sbax.minimizers.options import StepAcceptance, TrustRegionOptions, TrustRegionStrategyType
from sbax.minimizers.state import TrustRegionState
from sbax.minimizers.strategies import DoglegStrategy, LevenbergMarquardtStrategy, TrustRegionStrategy
from sbax.problem import Problem
from sbax.protocols import EvaluatorLike, LinearSolverLike
from sbax.summary import (
    STOPPED_BY_CALLBACK,
    Callback,
    IterationSummary,
    SolverSummary,
    TerminationType,
    build_summary,
    function_tolerance_reached,
    gradient_tolerance_reached,
    initial_cost_not_finite,
    max_iterations_reached,
    max_time_reached,
    notify,
)
from sbax.timing import PhaseTimes

log = logging.getLogger(__name__)

__all__ = ["Callback", "IterationHook", "StateCallback", "TrustRegionMinimizer", "gradient_max_norm"]
StateCallback = Callable[[TrustRegionState], None]  # sees the state at the top of each iteration
# Before each iteration's step: (iteration about to run, the state at its top, the trust-region
# radius) -> the radius to use (None: unchanged). STBA's clustering is such a hook.
IterationHook = Callable[[int, "TrustRegionState | None", float], "float | None"]


class _DeferredInterrupt:
    """While active (main thread only), the first SIGINT sets ``requested``; a second one raises
    KeyboardInterrupt at once. SIGTERM is treated the same where the program asked for it to
    act as Ctrl-C (its handler is ``signal.default_int_handler`` or has ``acts_as_interrupt``
    set, as the command line's has). The previous handlers are restored on exit."""

    def __init__(self):
        self.requested = False
        self.signal_name = "SIGINT"
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name
        log.warning("%s received: the solve ends after this iteration (Ctrl-C to stop at once)", self.signal_name)

    def install(self) -> _DeferredInterrupt:
        """Takes SIGINT (and SIGTERM, see above) over if this is the main thread and nobody else has."""
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                handler = signal.getsignal(signum)
                if handler is signal.default_int_handler or getattr(handler, "acts_as_interrupt", False):
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def restore(self) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}


def _interrupted(exc: BaseException | None) -> bool:
    """True if ``exc`` is, or was caused by, a KeyboardInterrupt (numba reports one that lands
    inside a compiled call as a SystemError whose cause is the interrupt)."""
    seen = 0
    while exc is not None and seen < 16:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def _plus(problem, values, step):
    out = {}
    for name, group in problem.parameter_groups.items():
        out[name] = group.manifold.plus(values[name], step[name]) if name in step else values[name]
    return out


def _model_cost_change(lin, step) -> float:
    """The linear model's decrease −(r + ½ y)·y with y = J Δ, as Ceres computes it, summed as
    −(r·y + ½ y·y) per group with no [q, R] temporary beside y, and y dropped on return (not kept
    to the next iteration)."""
    total = 0.0
    for gl, y in zip(lin.groups, lin.j(step)):
        total -= float(rows_dot(gl.residuals, y)) + 0.5 * float(rows_dot(y, y))
    return total


def _norm(d) -> float:
    total = 0.0
    for v in d.values():
        small = sum_of_products(v, v)  # a small problem's on the host (see sbax.hostmath)
        total += small if small is not None else float((v * v).sum())
    return math.sqrt(total)


def _distance(a, b) -> float:
    """‖a − b‖ of two points held as dicts of tensors with the same keys (Ceres's step norm)."""
    total = 0.0
    for n, v in a.items():
        fx, fy = floats(v), floats(b[n])
        if fx is not None and fy is not None:
            total += sum(d * d for d in map(operator.sub, fx, fy))
            continue
        x, y = host(v), host(b[n])
        if x is not None and y is not None:
            d = x - y
            total += float(d @ d)
        else:
            d = v - b[n]
            total += float((d * d).sum())
    return math.sqrt(total)


def _all_finite(d) -> bool:
    for v in d.values():
        ok = all_finite(v)
        if not (ok if ok is not None else bool(torch.isfinite(v).all())):
            return False
    return True


def gradient_max_norm(problem, values, g) -> float:
    """Ceres's gradient norm ‖x − (x ⊞ −g)‖∞ (= ‖g‖∞ for Euclidean groups), the quantity the
    gradient tolerance bounds; ``g`` per parameter group, in its tangent space."""
    worst = 0.0
    for name, group in problem.parameter_groups.items():
        if name not in g or not g[name].numel():
            continue
        if group.manifold.is_euclidean:
            small = max_abs(g[name])
            worst = max(worst, small if small is not None else float(g[name].abs().max()))
        else:
            moved = group.manifold.plus(values[name], -g[name])
            worst = max(worst, float((values[name] - moved).abs().max()))
    return worst

class TrustRegionMinimizer:
    """Runs the loop on a problem with an evaluator and a linear solver.

    >>> # see sbax.solver.solve for the usual entry point
    """

    def __init__(self, problem: Problem, evaluator: EvaluatorLike, linear_solver: LinearSolverLike,
                 options: TrustRegionOptions, callbacks: list[Callback] | None = None,
                 before_iteration: IterationHook | None = None, state_callbacks: list[StateCallback] | None = None,
                 components: dict | None = None):
        """``components``: name -> object with ``state_dict()`` / ``load_state_dict(d)`` whose
        memory across iterations belongs in the state (STBA's clusterer)."""
        options.validate()
        self.problem = problem
        self.evaluator = evaluator
        self.linear_solver = linear_solver
        self.options = options
        self.callbacks = list(callbacks or [])
        self.before_iteration = before_iteration
        self.state_callbacks = list(state_callbacks or [])
        self.components = dict(components or {})
        self.state: TrustRegionState | None = None
        self.strategy: TrustRegionStrategy
        if options.strategy == TrustRegionStrategyType.DOGLEG:
            self.strategy = DoglegStrategy(options, linear_solver)
        else:
            self.strategy = LevenbergMarquardtStrategy(options, linear_solver)
        self.times = PhaseTimes()

    def _device(self):
        if self._device_cache is None:
            self._device_cache = next(iter(self.problem.parameter_groups.values())).values.device
        return self._device_cache

    _device_cache: torch.device | None = None

    def _cost(self, values) -> float:
        with self.times.phase("residual_evaluation", self._device()):
            return float(self.evaluator.cost(values))

    def _linearize(self, values):
        with self.times.phase("jacobian_evaluation", self._device()):
            return self.evaluator.linearize(values)

    def _gradient_norm(self, values, lin) -> float:
        return gradient_max_norm(self.problem, values, lin.gradient)

    def _notify(self, record: IterationSummary) -> bool:
        return notify(self.callbacks, record)

    def _snapshot(self, iteration, x, cost, initial_cost, scaling, invalid_steps, records, elapsed) -> TrustRegionState:
        """The state at the top of an iteration; tells the state callbacks."""
        self.state = TrustRegionState(
            iteration=iteration, values=x, cost=cost, initial_cost=initial_cost, scaling=scaling,
            strategy=self.strategy.state_dict(), num_consecutive_invalid_steps=invalid_steps, records=list(records),
            elapsed_s=elapsed, phase_times=self.times.to_dict(),
            components={name: c.state_dict() for name, c in self.components.items()},
        )
        for cb in self.state_callbacks:
            cb(self.state)
        return self.state

    def minimize(self, values: dict[str, torch.Tensor], state: TrustRegionState | None = None, *, setup_s: float = 0.0
                 ) -> tuple[dict[str, torch.Tensor], SolverSummary]:
        """Runs the loop from ``values``, or continues from ``state`` (``values`` is then ignored).

        ``setup_s``: time already spent preparing this solve (the linear solver's structure, STBA's
        camera graph), counted in every reported time as Ceres counts its preprocessor. The loop
        records no autograd graph (a residual function's Jacobian pass turns it on for itself)."""
        with torch.no_grad():
            return self._minimize(values, state, setup_s)

    def _minimize(self, values, state, setup_s):
        o = self.options
        start = time.perf_counter() - setup_s
        elapsed_before = state.elapsed_s if state is not None else 0.0

        def now() -> float:
            return elapsed_before + time.perf_counter() - start

        records: list[IterationSummary] = []

        def finish(termination, message, x, cost, initial_cost):
            return x, build_summary(termination, message, initial_cost=initial_cost, final_cost=cost, records=records,
                                    phase_times=self.times.to_dict(), total_time_s=now(), problem=self.problem,
                                    usable=math.isfinite(cost) and _all_finite(x))

        if state is None:
            x = dict(values)
            cost = self._cost(x)
            initial_cost = cost
            if not math.isfinite(cost):
                records.append(IterationSummary(0, cost, step_is_successful=False, step_is_valid=False))
                return finish(TerminationType.FAILURE, initial_cost_not_finite(cost), x, cost, initial_cost)
            lin = self._linearize(x)
            if o.jacobi_scaling:
                cn = lin.jacobian_column_norms_squared()
                scaling = {n: 1.0 / (1.0 + torch.sqrt(v)) for n, v in cn.items()}
            else:
                scaling = {n: torch.ones_like(v) for n, v in x.items()}
            grad_norm = self._gradient_norm(x, lin)
            record = IterationSummary(0, cost, gradient_max_norm=grad_norm, trust_region_radius=self.strategy.radius,
                                      cumulative_time_s=now(), iteration_time_s=now())
            records.append(record)
            if not self._notify(record):
                return finish(TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK, x, cost, initial_cost)
            if grad_norm <= o.gradient_tolerance:
                return finish(TerminationType.CONVERGENCE, gradient_tolerance_reached(grad_norm, o.gradient_tolerance),
                              x, cost, initial_cost)
            invalid_steps = 0
            iteration = 0
        else:
            x, cost, initial_cost = dict(state.values), state.cost, state.initial_cost
            scaling = dict(state.scaling)
            records.extend(state.records)
            invalid_steps, iteration = state.num_consecutive_invalid_steps, state.iteration
            self.strategy.load_state_dict(state.strategy)
            for name, component in self.components.items():
                component.load_state_dict(state.components.get(name, {}))
            self.times.restore(state.phase_times)
            lin = self._linearize(x)
            grad_norm = self._gradient_norm(x, lin)
        x_norm = _norm(x)
        successful_steps = 0  # in this call (a resumed solve counts its own)
        by_cost = StepAcceptance(o.step_acceptance) == StepAcceptance.COST_DECREASE

        def close(record, successful: bool, iter_start: float) -> bool:
            """Completes an iteration's record, stores it and tells the callbacks; False: a callback said stop."""
            record.step_is_successful = successful
            record.gradient_max_norm = grad_norm
            record.iteration_time_s = time.perf_counter() - iter_start
            record.cumulative_time_s = now()
            records.append(record)
            return self._notify(record)

        interrupt = _DeferredInterrupt().install()
        try:
            while True:
                self._snapshot(iteration, x, cost, initial_cost, scaling, invalid_steps, records, now())
                if interrupt.requested:
                    return finish(TerminationType.USER_INTERRUPT,
                                  f"Interrupted ({interrupt.signal_name}) after iteration {iteration}; "
                                  "the best point reached is kept.",
                                  x, cost, initial_cost)
                if iteration >= o.max_num_iterations:
                    return finish(TerminationType.NO_CONVERGENCE, max_iterations_reached(iteration), x, cost,
                                  initial_cost)
                elapsed = now()
                if elapsed >= o.max_solver_time_in_seconds:
                    return finish(TerminationType.NO_CONVERGENCE,
                                  max_time_reached(elapsed, o.max_solver_time_in_seconds), x, cost, initial_cost)
                iteration += 1
                iter_start = time.perf_counter()
                if self.before_iteration is not None:
                    radius = self.before_iteration(iteration, self.state, self.strategy.radius)
                    if radius is not None:
                        self.strategy.radius = radius
                radius_before = self.strategy.radius
                result = None  # the last step freed before the next one is computed
                with self.times.phase("linear_solver", self._device()):
                    result = self.strategy.compute_step(lin, scaling)
                step = result.step
                linear_iterations = result.linear_summary.num_iterations if result.linear_summary else 0
                record = IterationSummary(iteration, cost, trust_region_radius=radius_before,
                                          linear_solver_iterations=linear_iterations,
                                          num_clusters=self.linear_solver.num_clusters)
                model_change = float("nan")
                own_model = result.linear_summary.model_cost_change if result.linear_summary else None
                if step is not None and _all_finite(step):
                    if own_model is not None:  # the step minimises another model (STBA's split system)
                        model_change = float(own_model)
                    else:
                        model_change = _model_cost_change(lin, step)
                valid = step is not None and math.isfinite(model_change) and (model_change > 0.0 or by_cost)
                if not valid:
                    invalid_steps += 1
                    self.strategy.step_is_invalid()
                    record.trust_region_radius = self.strategy.radius
                    record.step_is_valid = False
                    if not close(record, False, iter_start):
                        return finish(TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK, x, cost, initial_cost)
                    if invalid_steps > o.max_num_consecutive_invalid_steps:
                        why = result.linear_summary.message if result.linear_summary else "no step"
                        return finish(TerminationType.FAILURE,
                                      "Number of consecutive invalid steps more than "
                                      "max_num_consecutive_invalid_steps: "
                                      f"{o.max_num_consecutive_invalid_steps} ({why})", x, cost, initial_cost)
                    continue
                invalid_steps = 0
                candidate = _plus(self.problem, x, step)
                candidate_cost = self._cost(candidate)
                step_norm = _distance(candidate, x)
                record.step_norm = step_norm
                cost_change = cost - candidate_cost
                record.cost_change = cost_change
                # Parameter tolerance, then function tolerance, both before accepting (as Ceres).
                ptol = o.parameter_tolerance * (x_norm + o.parameter_tolerance)
                if step_norm <= ptol:
                    close(record, False, iter_start)
                    return finish(TerminationType.CONVERGENCE,
                                  "Parameter tolerance reached. Relative step_norm: "
                                  f"{step_norm / (x_norm + o.parameter_tolerance):.6e} <= {o.parameter_tolerance:.6e}.",
                                  x, cost, initial_cost)
                if math.isfinite(candidate_cost) and abs(cost_change) <= o.function_tolerance * cost:
                    close(record, False, iter_start)
                    return finish(TerminationType.CONVERGENCE,
                                  function_tolerance_reached(cost_change, cost, o.function_tolerance), x, cost,
                                  initial_cost)
                if not math.isfinite(candidate_cost):
                    rho = -math.inf
                elif model_change > 0.0:
                    rho = cost_change / model_change
                else:  # only with COST_DECREASE: the model does not decrease, so the ratio says nothing
                    rho = math.copysign(1.0, cost_change) if cost_change != 0 else 0.0
                record.relative_decrease = rho
                if by_cost:
                    success = math.isfinite(candidate_cost) and cost_change > 0.0 and _all_finite(candidate)
                else:
                    success = math.isfinite(candidate_cost) and rho > o.min_relative_decrease and _all_finite(candidate)
                if success:
                    x, cost = candidate, candidate_cost  # one store: an interrupt sees the old point or the new one
                    x_norm = _norm(x)
                    self.strategy.step_accepted(rho)
                    lin = None  # the old Jacobian freed before the new one is built: one alive at a time
                    successful_steps += 1
                    if o.max_num_successful_steps is not None and successful_steps >= o.max_num_successful_steps:
                        record.cost = cost
                        record.trust_region_radius = self.strategy.radius
                        grad_norm = math.nan  # not linearized at the last point: nobody reads its Jacobian
                        close(record, True, iter_start)
                        return finish(TerminationType.NO_CONVERGENCE,
                                      max_iterations_reached(successful_steps, "successful steps"), x, cost,
                                      initial_cost)
                    lin = self._linearize(x)
                    grad_norm = self._gradient_norm(x, lin)
                else:
                    self.strategy.step_rejected(rho)
                record.cost = cost
                record.trust_region_radius = self.strategy.radius  # at the end of the iteration, as Ceres reports it
                if not close(record, success, iter_start):
                    return finish(TerminationType.USER_SUCCESS, STOPPED_BY_CALLBACK, x, cost, initial_cost)
                if success and grad_norm <= o.gradient_tolerance:
                    return finish(TerminationType.CONVERGENCE,
                                  gradient_tolerance_reached(grad_norm, o.gradient_tolerance), x, cost, initial_cost)
                if self.strategy.radius < o.min_trust_region_radius:
                    return finish(TerminationType.CONVERGENCE,
                                  "Minimum trust region radius reached. Trust region radius: "
                                  f"{self.strategy.radius:.6e} <= {o.min_trust_region_radius:.6e}", x, cost,
                                  initial_cost)
        except (KeyboardInterrupt, SystemError) as exc:
            if not _interrupted(exc):
                raise
            return finish(TerminationType.USER_INTERRUPT,
                          f"Interrupted ({interrupt.signal_name}) in iteration {iteration}; "
                          "the best point reached is kept.",
                          x, cost, initial_cost)
        finally:
            interrupt.restore()
