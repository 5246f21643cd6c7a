"""Benchmark metrics on result records (plain dicts, as written to ``results.jsonl``).

A *record* is one run of one solver on one problem::

    {"problem": str, "solver": str, "status": "ok" | "failed" | "timeout" | "diverged" | "unavailable",
     "report": {"initial_cost", "final_cost", "num_observations", "iterations": [{"iteration", "cost",
                "time_s", "iteration_time_s", ...}], "num_iterations", "total_time_s", "peak_rss_mb", ...} | None}

* MSE = 2 · final_cost / num_observations = Σ‖r‖² / observations (cost = ½ Σ‖r‖²).
* F* (per problem) = the lowest final cost over the runs whose status is ``ok``; the solver
  that reached it is the *reference*. Failed, diverged and timed-out runs never set F*.
* F₀ (per problem) = the initial cost (the same for every solver up to rounding; the
  reference run's figure is used).
* time to τ = the first cumulative ``time_s`` at which a run's cost is ≤ F* + τ (F₀ − F*);
  ``inf`` if it never gets there (and for every run that is not ``ok``).
* median per-iteration time = the median of ``iteration_time_s`` over the iterations after
  iteration 0 (iteration 0 is the initial evaluation, not a step).
* Dolan–Moré performance profiles (Dolan & Moré, Math. Program. 91, 2002):
  ρ_s(α) = |{p : t_{p,s} ≤ α · min_s' t_{p,s'}}| / |P|; a problem no solver solved counts in
  |P| and is solved by nobody.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence

__all__ = [
    "TAUS", "STATUSES", "mse", "finite", "reference_costs", "current_costs", "time_to_tau", "median_iteration_time",
    "run_metrics", "problem_metrics", "performance_profile", "profile_ratios",
]  # fmt: skip

TAUS = (0.1, 0.01, 0.001)
STATUSES = ("ok", "failed", "timeout", "diverged", "unavailable")
INF = math.inf


def finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def as_float(x) -> float:
    """JSON stores non-finite floats as strings ("nan", "inf"); turn them back into floats."""
    if x is None:
        return math.nan
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def mse(final_cost, num_observations) -> float:
    """Σ‖r‖² / observations = 2 · cost / observations (NaN when either is missing)."""
    c = as_float(final_cost)
    if not num_observations:
        return math.nan
    return 2.0 * c / float(num_observations)


def _ok(record: Mapping) -> bool:
    rep = record.get("report") or {}
    return record.get("status") == "ok" and finite(as_float(rep.get("final_cost")))


def reference_costs(records: Iterable[Mapping]) -> dict[str, dict]:
    """Per problem: ``{"fstar", "f0", "solver"}`` from the ``ok`` run with the lowest final cost.

    Ties go to the run listed first. Problems without any ``ok`` run are absent.
    """
    out: dict[str, dict] = {}
    for r in records:
        if not _ok(r):
            continue
        rep = r["report"]
        fc = as_float(rep["final_cost"])
        best = out.get(r["problem"])
        if best is None or fc < best["fstar"]:
            out[r["problem"]] = {"fstar": fc, "f0": as_float(rep.get("initial_cost")), "solver": r["solver"]}
    return out


def current_costs(iterations: Sequence[Mapping]) -> list[float]:
    """The cost of the current (accepted) point after each listed iteration.

    sbax lists the unchanged current cost for a rejected step; Ceres lists the rejected
    *candidate's* cost (which can be huge). Both become the last accepted cost here.
    """
    out, current = [], math.nan
    for it in iterations:
        c = as_float(it.get("cost"))
        if it.get("step_is_successful", True) is not False or not math.isfinite(current):
            current = c
        out.append(current)
    return out


def time_to_tau(iterations: Sequence[Mapping], f0: float, fstar: float, tau: float) -> float:
    """First cumulative ``time_s`` at which ``cost <= fstar + tau * (f0 - fstar)``; ``inf`` if never.

    The cost is that of the current point (:func:`current_costs`: a rejected step does not
    count, whatever its candidate cost); iteration 0 counts, so a run that starts at F* takes
    its initial time.
    """
    target = fstar + tau * (f0 - fstar)
    for it, c in zip(iterations, current_costs(iterations)):
        if math.isfinite(c) and c <= target:
            return as_float(it.get("time_s"))
    return INF


def median_iteration_time(iterations: Sequence[Mapping]) -> float:
    """Median ``iteration_time_s`` over the iterations numbered ≥ 1 (NaN if there are none)."""
    times = [as_float(it.get("iteration_time_s")) for it in iterations if int(it.get("iteration", 0)) >= 1]
    times = [t for t in times if math.isfinite(t)]
    return statistics.median(times) if times else math.nan


def run_metrics(record: Mapping, ref: Mapping | None, taus: Sequence[float] = TAUS) -> dict:
    """The metrics of one run given its problem's reference (``reference_costs()[problem]``)."""
    rep = record.get("report") or {}
    its = rep.get("iterations") or []
    ok = _ok(record)
    m = {
        "problem": record.get("problem"),
        "solver": record.get("solver"),
        "status": record.get("status"),
        "termination_type": rep.get("termination_type"),
        "final_cost": as_float(rep.get("final_cost")),
        "initial_cost": as_float(rep.get("initial_cost")),
        "mse": mse(rep.get("final_cost"), rep.get("num_observations")),
        "num_iterations": rep.get("num_iterations"),
        "total_time_s": as_float(rep.get("total_time_s")),
        "median_iteration_time_s": median_iteration_time(its),
        "peak_rss_mb": as_float(rep.get("peak_rss_mb")),
        "time_to_tau": {},
    }
    repeats = record.get("repeat_iterations") or [its]  # repeats of the pair: the median over them
    for tau in taus:
        if ok and ref is not None:
            m["time_to_tau"][tau] = statistics.median(time_to_tau(r, ref["f0"], ref["fstar"], tau) for r in repeats)
        else:
            m["time_to_tau"][tau] = INF
    return m


def problem_metrics(records: Sequence[Mapping], taus: Sequence[float] = TAUS) -> tuple[dict, dict]:
    """``(refs, metrics)``: ``refs[problem]`` from :func:`reference_costs`, ``metrics[(problem, solver)]``.

    When a (problem, solver) pair appears more than once (repeats), the last record wins
    here; :func:`sbax.bench.report` shows the repeat spread separately.
    """
    refs = reference_costs(records)
    out = {}
    for r in records:
        out[(r["problem"], r["solver"])] = run_metrics(r, refs.get(r["problem"]), taus)
    return refs, out


def profile_ratios(times: Mapping[str, Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """``r[p][s] = t[p][s] / min_s t[p][s]`` (``inf`` where t is inf or no solver finished)."""
    out = {}
    for p, row in times.items():
        vals = [t for t in row.values() if finite(t) and t >= 0]
        best = min(vals) if vals else INF
        out[p] = {}
        for s, t in row.items():
            if not (finite(t) and math.isfinite(best)):
                out[p][s] = INF
            elif best <= 0.0:
                out[p][s] = 1.0 if t <= 0.0 else INF
            else:
                out[p][s] = t / best
    return out


def performance_profile(times: Mapping[str, Mapping[str, float]], alphas: Sequence[float]) -> dict[str, list[float]]:
    """Dolan–Moré ρ_s(α) for each solver: the fraction of problems with ``t_ps <= α min_s t_ps``.

    ``times[problem][solver]``; a solver missing from a problem's row counts as ``inf`` there.
    """
    problems = list(times)
    solvers = sorted({s for row in times.values() for s in row})
    full = {p: {s: times[p].get(s, INF) for s in solvers} for p in problems}
    ratios = profile_ratios(full)
    n = len(problems)
    out = {}
    for s in solvers:
        rs = [ratios[p][s] for p in problems]
        out[s] = [sum(1 for r in rs if r <= a * (1 + 1e-12)) / n if n else 0.0 for a in alphas]
    return out
