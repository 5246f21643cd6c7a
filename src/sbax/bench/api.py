"""``sbax bench --suite api``: small problems through the Python API against SciPy's ``least_squares``.

Problems (:data:`PROBLEMS`):

* ``rosenbrock-2d`` — the classic r(x) = (10 (x₁ − x₀²), 1 − x₀) from (−1.2, 1);
* ``rosenbrock-extended-N`` — the extended Rosenbrock function of N variables (Moré, Garbow &
  Hillstrom 1981, problem 21): residuals (10 (x_{2i+1} − x_{2i}²), 1 − x_{2i}) for each pair,
  from (−1.2, 1, −1.2, 1, …); N/2 uncoupled 2-d valleys in one problem, its Jacobian sparse
  (SciPy gets that pattern as ``jac_sparsity``). The *chained* form (10 (x_{i+1} − x_i²), 1 − x_i)
  for every i is left out: from this start both solvers need hundreds of iterations (SciPy 1013
  Jacobian evaluations, 7.5 s, at N = 1000), which measures the valley, not the per-call cost;
* ``pose-graph`` — ``examples/pose_graph.py``'s problem (400 poses, the first fixed; SciPy's
  unknowns are the other 399 poses), with ``jac_sparsity`` from the edges.

sbax solves each with ``sbax.solve(problem, SolverOptions(...))`` (LM; residuals as torch code,
Jacobians by autodiff, the linear solver the API picks, reported as used); SciPy with
``least_squares(fun, x0, method="trf", jac="2-point", jac_sparsity=…, x_scale="jac")`` on the same
residuals in NumPy (a SciPy user gives the function; the sparse problems get their pattern;
``x_scale="jac"`` is SciPy's counterpart of the Jacobi scaling sbax's LM uses — without it SciPy
takes 990 iterations and 18 s on the pose graph and stops at a higher cost). The same
stopping tolerances for both (:data:`TOLERANCES`: ftol / xtol / gtol with SciPy's meaning, which
is sbax's — Ceres's — function, parameter and gradient tolerance: |Δcost| ≤ ftol·cost,
‖Δx‖ ≤ xtol (xtol + ‖x‖), ‖g‖∞ ≤ gtol).

All problems run in one fresh child process (so the imports of torch, sbax and SciPy are outside
every clock, and both solvers see the same machine state), the two solvers alternating, one
solve call after the other: the first call of each (in-process first use: sbax's first solve of a
problem kind, SciPy's first ``least_squares``) is reported apart, then the median of ``repeats``
more. Times are the wall time of the solve call alone (``sbax.solve`` / ``least_squares``); the
problem's construction (sbax's ``Problem``, SciPy's sparsity pattern) is outside it for both.
Results are appended to ``<output-dir>/api.jsonl``, the table written to ``<output-dir>/api.md``
and to the ``api`` section of ``BENCHMARKS.md``.
"""

from __future__ import annotations

import datetime as _dt
import importlib.util
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

PROBLEMS = ("rosenbrock-2d", "rosenbrock-extended-1000", "pose-graph")
#: ftol, xtol, gtol — the same numbers for both solvers
TOLERANCES = {"ftol": 1e-8, "xtol": 1e-8, "gtol": 1e-10}
MAX_ITERATIONS = 200
DEFAULT_REPEATS = 7


# --------------------------------------------------------------------------------------------
# The problems, each as (sbax Problem, SciPy fun, x0, jac_sparsity)


def _chain_size(name: str) -> int:
    if name == "rosenbrock-2d":
        return 2
    if name.startswith("rosenbrock-extended-"):
        n = int(name.rsplit("-", 1)[1])
        if n >= 4 and n % 2 == 0:
            return n
    raise ValueError(name)
    raise ValueError(name)


def rosenbrock_problems(n: int):
    """The (extended, for n > 2) Rosenbrock function of ``n`` variables for both solvers: the sbax
    problem, SciPy's residual function, its start and its Jacobian pattern (None for n = 2)."""
    import numpy as np
    import scipy.sparse as sp
    import torch

    import sbax

    x0 = np.tile([-1.2, 1.0], (n + 1) // 2)[:n].astype(np.float64)
    problem = sbax.Problem()
    if n == 2:
        problem.add_variable("x", torch.tensor(x0[None, :]))
        problem.add_residuals(lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], 1), [("x", [0])], name="rosenbrock")

        def fun(x):
            return np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])

        return problem, fun, x0, None
    problem.add_variable("x", torch.tensor(x0.reshape(-1, 2)))  # one [x_2i, x_2i+1] block per pair
    pairs = np.arange(n // 2)
    problem.add_residuals(lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], 1), [("x", pairs)], name="rosenbrock")

    def fun(x):
        out = np.empty(n)
        out[0::2] = 10 * (x[1::2] - x[0::2] ** 2)
        out[1::2] = 1 - x[0::2]
        return out

    rows = np.concatenate([2 * pairs, 2 * pairs, 2 * pairs + 1])
    cols = np.concatenate([2 * pairs, 2 * pairs + 1, 2 * pairs])
    sparsity = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    return problem, fun, x0, sparsity


def load_pose_graph_example():
    """``examples/pose_graph.py`` of this checkout as a module (None where it is not there)."""
    from sbax.bench.records import project_root

    path = project_root() / "examples" / "pose_graph.py"
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("sbax_example_pose_graph", path)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def pose_graph_problems(num_poses: int = 400, seed: int = 0):
    """The example's pose graph for both solvers; SciPy's unknowns are poses 1… (pose 0 fixed)."""
    import numpy as np
    import scipy.sparse as sp

    example = load_pose_graph_example()
    if example is None:
        raise FileNotFoundError("examples/pose_graph.py is not beside the package (run from a checkout)")
    problem = example.build_problem(num_poses, seed=seed)
    _, edges, measured, start = example.synthetic_loop(num_poses, seed=seed)
    e = edges.numpy()
    m = measured.numpy()
    first = start[0].numpy()
    x0 = start[1:].numpy().reshape(-1).copy()

    def fun(x):
        poses = np.concatenate([first, x]).reshape(-1, 3)
        pi, pj = poses[e[:, 0]], poses[e[:, 1]]
        c, s = np.cos(pi[:, 2]), np.sin(pi[:, 2])
        dx, dy = pj[:, 0] - pi[:, 0], pj[:, 1] - pi[:, 1]
        angle = pj[:, 2] - pi[:, 2] - m[:, 2]
        wrapped = np.arctan2(np.sin(angle), np.cos(angle))
        return np.stack([(c * dx + s * dy - m[:, 0]) / m[:, 3], (-s * dx + c * dy - m[:, 1]) / m[:, 3], wrapped / m[:, 4]], 1).reshape(-1)

    q = e.shape[0]
    rows, cols = [], []
    for end in (0, 1):
        free = e[:, end] > 0
        for k in range(3):
            for d in range(3):
                rows.append(3 * np.flatnonzero(free) + k)
                cols.append(3 * (e[free, end] - 1) + d)
    r, c = np.concatenate(rows), np.concatenate(cols)
    sparsity = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(3 * q, x0.size))
    sparsity.data[:] = 1.0
    return problem, fun, x0, sparsity


def _num_poses(name: str) -> int:
    """``pose-graph`` is the example's 400 poses; ``pose-graph-N`` has N (the tests' small ones)."""
    if name == "pose-graph":
        return 400
    if name.startswith("pose-graph-") and name.rsplit("-", 1)[1].isdigit() and int(name.rsplit("-", 1)[1]) >= 8:
        return int(name.rsplit("-", 1)[1])
    raise ValueError(name)


def make_problems(name: str):
    if name.startswith("pose-graph"):
        return pose_graph_problems(_num_poses(name))
    return rosenbrock_problems(_chain_size(name))


def _check_name(name: str) -> None:
    if name.startswith("pose-graph"):
        _num_poses(name)
    else:
        _chain_size(name)


# --------------------------------------------------------------------------------------------
# The measurement (in the child process)


def sbax_options(max_iterations: int = MAX_ITERATIONS):
    import sbax
    from sbax.minimizers import TrustRegionOptions

    t = TOLERANCES
    return sbax.SolverOptions(method="lm", trust_region=TrustRegionOptions(
        max_num_iterations=max_iterations, function_tolerance=t["ftol"], parameter_tolerance=t["xtol"],
        gradient_tolerance=t["gtol"]))


def _time_sbax(problem, options) -> dict:
    import sbax

    t0 = time.perf_counter()
    _, summary = sbax.solve(problem, options)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "iterations": summary.num_iterations, "final_cost": summary.final_cost,
            "termination": str(summary.termination_type), "linear_solver": summary.options_used.get("linear_solver")}


#: SciPy's two scalings: ``x_scale="jac"`` (its Jacobi scaling, the counterpart of sbax's) and its default 1
SCIPY_VARIANTS = {"scipy-jac": "jac", "scipy": 1.0}


def _time_scipy(fun, x0, sparsity, x_scale="jac", max_iterations: int = MAX_ITERATIONS) -> dict:
    from scipy.optimize import least_squares

    t = TOLERANCES
    t0 = time.perf_counter()
    r = least_squares(fun, x0, method="trf", jac="2-point", jac_sparsity=sparsity, x_scale=x_scale, ftol=t["ftol"], xtol=t["xtol"],
                      gtol=t["gtol"], max_nfev=max_iterations * 10)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "iterations": int(r.njev or 0), "function_evaluations": int(r.nfev), "final_cost": float(r.cost),
            "termination": f"status {r.status}: {r.message}", "tr_solver": "lsmr" if sparsity is not None else "exact"}


def measure(names=PROBLEMS, repeats: int = DEFAULT_REPEATS, threads: int = 2) -> list[dict]:
    """Times every problem with sbax and both SciPy variants in this process, alternating (see
    the module's docstring). Each record: per solver the first call, the median of the rest, the
    iterations and the final cost; ``ratio_<variant>`` = sbax's median / that SciPy variant's."""
    import torch

    from sbax.solver import set_threads

    set_threads(threads)
    out = []
    for name in names:
        problem, fun, x0, sparsity = make_problems(name)
        options = sbax_options()
        runs: dict[str, list[dict]] = {"sbax": [], **{v: [] for v in SCIPY_VARIANTS}}
        for _ in range(repeats + 1):  # alternating: all see the same machine state
            runs["sbax"].append(_time_sbax(problem, options))
            for variant, x_scale in SCIPY_VARIANTS.items():
                runs[variant].append(_time_scipy(fun, x0, sparsity, x_scale))
        rec: dict = {"problem": name, "num_parameters": int(x0.size), "num_residuals": int(fun(x0).size), "repeats": repeats,
                     "threads": threads, "torch": torch.__version__, "solvers": {}}
        for solver, rs in runs.items():
            rest = rs[1:] or rs
            median = statistics.median(r["wall_s"] for r in rest)
            rec["solvers"][solver] = {**rest[-1], "first_call_s": rs[0]["wall_s"], "median_s": median,
                                      "per_iteration_s": median / max(1, rest[-1]["iterations"]), "times_s": [r["wall_s"] for r in rest]}
        sb = rec["solvers"]["sbax"]
        for variant in SCIPY_VARIANTS:
            sc = rec["solvers"][variant]
            rec[f"ratio_{variant}"] = sb["median_s"] / sc["median_s"]
            rec[f"ratio_first_call_{variant}"] = sb["first_call_s"] / sc["first_call_s"]
        out.append(rec)
    return out


# --------------------------------------------------------------------------------------------
# The suite (in the bench process)


def _run_child(names, repeats: int, threads: int, timeout_s: float) -> list[dict] | dict:
    env = dict(os.environ)
    from sbax.bench.records import thread_variables

    env.update(thread_variables(threads))
    env.pop("SBAX_NO_NUMBA", None)
    cmd = [sys.executable, "-m", "sbax.bench.api", "--worker", ",".join(names), str(repeats), str(threads)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "error": f"killed after {timeout_s:g} s", "command": cmd}
    if p.returncode != 0:
        return {"status": "failed", "error": f"exit status {p.returncode}: {p.stderr.strip()[-1500:]}", "command": cmd}
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return {"status": "failed", "error": f"no result: {p.stdout[-500:]} {p.stderr[-1000:]}", "command": cmd}


def run_api(out: Path, *, benchmarks_md: bool = True, command: str | None = None, report_only: bool = False, log=print,
            repeats: int | None = None, problems=PROBLEMS, threads: int = 2, timeout_s: float = 900.0) -> int:
    """Runs the suite into ``out`` (``api.jsonl``, ``api.md``, ``suite-api.json``) and, with
    ``benchmarks_md``, the ``api`` section of ``BENCHMARKS.md``; returns an exit status."""
    from sbax.bench import report as rep
    from sbax.bench.records import (
        append_jsonl,
        clean,
        git_info,
        load_results,
        loadavg,
        machine_info,
        project_root,
        thread_env,
    )

    for name in problems:
        try:
            _check_name(name)
        except ValueError:
            log(f"sbax bench: unknown problem {name!r}; problems: {', '.join(PROBLEMS)} (also rosenbrock-extended-N for an even N >= 4, pose-graph-N for N >= 8 poses)")
            return 2
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "api.jsonl"
    meta_path = out / "suite-api.json"
    if report_only:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"suite": "api", "command": command}
    else:
        n_rep = int(repeats or DEFAULT_REPEATS)
        t_start = time.perf_counter()
        started = _dt.datetime.now(_dt.timezone.utc)
        run_id = started.strftime("%Y%m%dT%H%M%S.%fZ")
        with thread_env(threads):
            machine, git = machine_info(), git_info()
        log(f"sbax bench --suite api: {', '.join(problems)}, {n_rep} repeats after the first call, one process -> {out}")
        res = _run_child(list(problems), n_rep, threads, timeout_s)
        if isinstance(res, dict):
            log(f"  {res['status']}: {res['error']}")
            res = [{"problem": name, **res} for name in problems]
        for rec in res:
            rec = {"suite": "api", "run_id": run_id, "status": rec.get("status", "ok"), **rec, "machine": machine, "git": git}
            append_jsonl(results, rec)
            if rec["status"] == "ok":
                s = rec["solvers"]
                log(f"  {rec['problem']:<26s} sbax {s['sbax']['median_s']:.4f} s ({s['sbax']['iterations']} it)  "
                    + "  ".join(f"{_LABELS[v]} {s[v]['median_s']:.4f} s ({s[v]['iterations']} it, sbax / this {rec['ratio_' + v]:.2f}×)"
                                for v in SCIPY_VARIANTS))
        meta = {"suite": "api", "run_id": run_id, "command": command, "started": started.isoformat(timespec="seconds"),
                "elapsed_s": time.perf_counter() - t_start, "timing_repeats": n_rep, "threads": threads,
                "tolerances": TOLERANCES, "max_iterations": MAX_ITERATIONS, "machine": machine, "git": git,
                "load_average_end": loadavg()}  # fmt: skip
        _write(meta_path, json.dumps(clean(meta), indent=1))
    recs = [r for r in load_results(results) if r.get("run_id") == meta.get("run_id")] or load_results(results)
    _write(out / "api.md", render_api(recs, meta))
    log(f"wrote {out / 'api.md'}")
    if benchmarks_md:
        rep.update_benchmarks_md(project_root() / "BENCHMARKS.md", "api", render_api(recs, meta, heading_level=2))
        log(f"updated {project_root() / 'BENCHMARKS.md'} (section api)")
    return 0


def _write(path: Path, text: str) -> None:
    from sbax.bench.records import write_text

    write_text(path, text)


_LABELS = {"sbax": "sbax", "scipy-jac": "SciPy x_scale=\"jac\"", "scipy": "SciPy x_scale=1"}
COLUMNS = ["problem", "free parameters", "residuals", "solver", "linear solver", "iterations", "final cost",
           "first call (s)", "median (s)", "median per iteration (ms)", "sbax / this (median)", "sbax / this (first call)"]


def render_api(records, meta, heading_level: int = 1) -> str:
    from sbax.bench.report import fmt, header_lines, table

    h = "#" * heading_level
    t = meta.get("tolerances") or TOLERANCES
    lines = [f"{h} Small problems through the API against SciPy (`api`)", ""]
    lines += header_lines(meta, records)
    lines.append(f"* Timing: the wall time of the solve call alone (`sbax.solve(problem, options)` against "
                 f"`scipy.optimize.least_squares(fun, x0, method=\"trf\", jac=\"2-point\", jac_sparsity=…, x_scale=…)`), in one "
                 f"fresh process, the three alternating; the imports of torch, sbax and SciPy are outside every clock, as is the "
                 f"problem's construction. \"first call\": each solver's first solve of that problem in the process; "
                 f"\"median\": the median of the {meta.get('timing_repeats', '?')} calls after it")
    lines.append(f"* Stopping, the same for all: ftol {t['ftol']:g}, xtol {t['xtol']:g}, gtol {t['gtol']:g} (SciPy's names; "
                 f"sbax's function, parameter and gradient tolerance, which mean the same), at most "
                 f"{meta.get('max_iterations', MAX_ITERATIONS)} sbax iterations; sbax LM (Ceres's trust-region rules, Jacobi "
                 f"scaling, autodiff Jacobians); SciPy trf with finite differences (`jac_sparsity` and LSMR where sparse), "
                 f"once with `x_scale=\"jac\"` (its Jacobi scaling, like sbax's) and once with its default `x_scale=1`. "
                 f"SciPy's iterations are its Jacobian evaluations")
    lines.append("")
    rows = []
    for r in records:
        if r.get("status") != "ok":
            rows.append([r.get("problem"), "–", "–", "–", "–", "–", f"**{r.get('status')}**", "–", "–", "–", "–", "–"])
            continue
        for solver in ("sbax", *SCIPY_VARIANTS):
            s = r["solvers"][solver]
            ratio = ["", ""] if solver == "sbax" else [fmt(r[f"ratio_{solver}"], 3) + "×", fmt(r[f"ratio_first_call_{solver}"], 3) + "×"]
            rows.append([r["problem"] if solver == "sbax" else "", str(r["num_parameters"]), str(r["num_residuals"]), _LABELS[solver],
                         str(s.get("linear_solver") or s.get("tr_solver")), str(s["iterations"]), f"{s['final_cost']:.9e}",
                         fmt(s["first_call_s"], 4), fmt(s["median_s"], 4), fmt(1e3 * s["per_iteration_s"], 3), *ratio])
    lines.append(table(COLUMNS, rows, left=5))
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        recs = measure(sys.argv[2].split(","), int(sys.argv[3]), int(sys.argv[4]))
        print(json.dumps([{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()} for r in recs]))
        sys.exit(0)
    print("usage: python -m sbax.bench.api --worker PROBLEM[,PROBLEM...] REPEATS THREADS", file=sys.stderr)
    sys.exit(2)
