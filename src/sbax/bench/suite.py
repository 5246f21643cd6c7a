"""Named, seeded benchmark suites: problems × solvers, each run in its own process.

A *suite* (:data:`SUITES`) names problems (:data:`PROBLEMS`) and solvers (:data:`SOLVERS`) and
the settings every solver shares: loss (trivial), Ceres's default tolerances
(function 1e-6, gradient 1e-10, parameter 1e-8), a maximum number of iterations, a solver
time limit (``max_solver_time_in_seconds``, the same for sbax and Ceres) and a hard
wall-clock timeout per run after which the process is killed, and 2 threads. The BLAS
thread variables (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``) are set
to the same thread count for every child process.

Problems are real BAL files (read in place from ``--data-dir``, ``$SBAX_BAL_DATA`` or
``../shared/data/bal`` beside the project: :mod:`sbax.bench.paths`; a suite skips them, and says
so, when they are absent) or synthetic
scenes made with ``sbax synth`` and perturbed with ``sbax perturb`` (Gaussian noise on the
points and the camera centres, as in the STBA experiments). Synthetic data is cached under
``<output-dir>/data/<problem>.txt`` with a ``<problem>.json`` key file: it is regenerated
only when the key (the synth spec and the perturbation) changes, and it regenerates
bit-identically because every step is seeded.

Solvers are a registry name → how to run it. An ``sbax`` solver is ``sbax solve`` with extra
arguments (``--method stba`` ...): if this checkout's ``sbax solve`` does not accept them yet
the solver is reported as ``unavailable`` (with argparse's message), never dropped. A
``ceres`` solver is :func:`sbax.bench.ceres.run_ceres` with its options; it is
``unavailable`` when cmake / libceres-dev are missing. To add a solver::

    register_solver(SolverSpec("sbax-stba", "sbax", sbax_args=("--method", "stba"), description=...))

and name it in a suite's ``solvers``.

The registries live in :mod:`sbax.bench.specs`, the records' helpers (JSON lines, machine and
git facts) in :mod:`sbax.bench.records`.

Each run appends one JSON object to ``<output-dir>/results.jsonl`` (see :func:`run_one`):
problem, solver, status (ok | failed | timeout | diverged | unavailable), error, the run's
report normalised across solvers, the command line, machine info, versions and git commit.
``status`` is ``diverged`` when the final cost is above the initial cost or not finite,
``failed`` when the process exits with an error or the solver terminates with FAILURE,
``timeout`` when the hard timeout killed it. :func:`run_suite` then writes ``report.md``,
``profiles.png`` and ``convergence-<problem>.png`` (see :mod:`sbax.bench.report`) and, unless
told not to, the suite's section of ``BENCHMARKS.md`` at the repository root (the PNGs are
copied to ``docs/bench/``).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from sbax.bench import ablation as _ablation
from sbax.bench import memory_sweep as _memory
from sbax.bench.ceres import ceres_evaluations
from sbax.bench.paths import data_root
from sbax.bench.records import (
    append_jsonl,
    clean,
    display,
    git_info,
    load_results,
    loadavg,
    machine_info,
    project_root,
    sbax_command,
    tail,
    thread_env,
    thread_variables,
    to_float,
    write_text,
)
from sbax.bench.specs import (
    PROBLEMS,
    RATIO_PAIRS,
    SOLVERS,
    SUITES,
    ProblemSpec,
    SolverSpec,
    SuiteSpec,
    prepare_problem,
    prepare_problems,
    register_problem,
    register_solver,
    warm_up_kernels,
)

__all__ = [
    "ProblemSpec", "SolverSpec", "SuiteSpec", "PROBLEMS", "SOLVERS", "SUITES", "RATIO_PAIRS",
    "register_solver", "register_problem", "prepare_problem", "run_one", "run_suite",
    "machine_info", "git_info", "load_results", "data_root",
]  # fmt: skip

CERES_DEFAULT_TOLERANCES = {"function_tolerance": 1e-6, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-8}


# --------------------------------------------------------------------------------------------
# Problems


# --------------------------------------------------------------------------------------------
# Machine info


# --------------------------------------------------------------------------------------------
# Data


# --------------------------------------------------------------------------------------------
# Runs


def _common_settings(suite: SuiteSpec, timeout_s: float | None, max_iterations: int | None) -> dict:
    return {
        "loss": suite.loss, "max_iterations": int(max_iterations or suite.max_iterations), "threads": suite.threads,
        "max_solver_time_s": suite.max_solver_time_s, "timeout_s": float(timeout_s or suite.timeout_s),
        **CERES_DEFAULT_TOLERANCES,
    }  # fmt: skip


def _sbax_argv(solver: SolverSpec, path: str, settings: dict, report_json: str) -> list[str]:
    return [
        "solve", path, *solver.sbax_args, "--loss", settings["loss"], "--max-iterations", str(settings["max_iterations"]),
        "--function-tolerance", repr(settings["function_tolerance"]), "--gradient-tolerance", repr(settings["gradient_tolerance"]),
        "--parameter-tolerance", repr(settings["parameter_tolerance"]), "--max-time", repr(float(settings["max_solver_time_s"])),
        "--threads", str(settings["threads"]), "--seed", "0", "--report-json", report_json, "--verbose", "0",
    ]  # fmt: skip


def sbax_unavailable(solver: SolverSpec) -> str | None:
    """Why ``sbax solve`` would reject this solver's arguments (argparse's message), or None."""
    from sbax.arguments import solve_parser

    parser = solve_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            parser.parse_args(["PATH", *solver.sbax_args])
    except SystemExit:
        lines = [ln for ln in err.getvalue().strip().splitlines() if ln.strip()]
        return lines[-1] if lines else "sbax solve rejects these arguments"
    return None


def _normalise_sbax(rep: dict) -> dict:
    its = [
        {"iteration": it.get("iteration"), "cost": it.get("cost"), "time_s": it.get("time_s", it.get("cumulative_time_s")),
         "iteration_time_s": it.get("iteration_time_s"), "step_is_successful": it.get("step_is_successful"),
         "linear_solver_iterations": it.get("linear_solver_iterations")}
        for it in rep.get("iterations", [])
    ]  # fmt: skip
    keys = ("initial_cost", "final_cost", "termination_type", "message", "num_successful_steps", "num_unsuccessful_steps",
            "total_time_s", "peak_rss_mb", "num_cameras", "num_points", "num_observations", "phase_times", "usable",
            "options_used")  # fmt: skip
    out = {k: rep.get(k) for k in keys}
    out["num_iterations"] = rep.get("num_iterations", max(0, len(its) - 1))
    out["num_iterations_reported"] = rep.get("num_iterations")
    out["iterations"] = its
    return out


def _normalise_ceres(rep: dict) -> dict:
    """Ceres's record in sbax's shape. Ceres lists a rejected step with its *candidate's* cost;
    here ``cost`` is the current (accepted) cost, as sbax lists it, and ``candidate_cost``
    keeps Ceres's figure."""
    its, current = [], None
    for it in rep.get("iterations", []):
        ok = it.get("step_is_successful", True)
        if ok or current is None:
            current = it.get("cost")
        row = {"iteration": it.get("iteration"), "cost": current, "time_s": it.get("time_s", it.get("cumulative_time_in_seconds")),
               "iteration_time_s": it.get("iteration_time_in_seconds"), "step_is_successful": ok,
               "linear_solver_iterations": it.get("linear_solver_iterations")}  # fmt: skip
        if not ok:
            row["candidate_cost"] = it.get("cost")
        its.append(row)
    keys = ("initial_cost", "final_cost", "termination_type", "message", "num_successful_steps", "num_unsuccessful_steps",
            "total_time_s", "peak_rss_mb", "wait4_maxrss_mb", "num_cameras", "num_points", "num_observations",
            "minimizer_time_s", "linear_solver_time_s", "jacobian_evaluation_time_s", "residual_evaluation_time_s",
            "preprocessor_time_s", "ceres_version", "linear_solver", "preconditioner", "trust_region", "threads")  # fmt: skip
    out = {k: rep.get(k) for k in keys}
    out["num_iterations"] = max(0, len(its) - 1)  # steps after iteration 0, as sbax counts
    out["num_iterations_reported"] = rep.get("num_iterations")  # Ceres's own count (iteration 0 included)
    out["iterations"] = its
    out.update(ceres_evaluations(rep.get("full_report", "")))
    out["brief_report"] = rep.get("brief_report")
    return out


def _classify(report: dict) -> tuple[str, str | None]:
    f0, f1 = to_float(report.get("initial_cost")), to_float(report.get("final_cost"))
    if report.get("termination_type") == "FAILURE":
        return "failed", f"solver FAILURE: {report.get('message')}"
    if not math.isfinite(f1):
        return "diverged", f"final cost is not finite ({report.get('final_cost')})"
    if math.isfinite(f0) and f1 > f0:
        return "diverged", f"final cost {f1:.6e} > initial cost {f0:.6e}"
    return "ok", None


def _run_sbax(solver: SolverSpec, path: str, settings: dict, env: dict) -> dict:
    why = sbax_unavailable(solver)
    argv_preview = [*sbax_command(), *_sbax_argv(solver, path, settings, "REPORT.json")]
    if why is not None:
        return {"status": "unavailable", "error": f"sbax solve does not accept {' '.join(solver.sbax_args)}: {why}",
                "command": argv_preview, "report": None}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="sbax-bench-") as tmp:
        report_json = os.path.join(tmp, "report.json")
        cmd = [*sbax_command(), *_sbax_argv(solver, path, settings, report_json)]
        t0 = time.perf_counter()
        try:
            with open(os.path.join(tmp, "out"), "w+") as out, open(os.path.join(tmp, "err"), "w+") as err:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env, start_new_session=True)
                try:
                    rc = proc.wait(timeout=settings["timeout_s"])
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, 9)  # its own session: the child and anything it started
                    proc.wait()
                    return {"status": "timeout", "error": f"killed after {settings['timeout_s']:g} s (wall-clock timeout)",
                            "command": cmd, "report": None, "wall_time_s": time.perf_counter() - t0}  # fmt: skip
                err.seek(0)
                stderr = err.read()
        except OSError as exc:
            return {"status": "failed", "error": f"could not start sbax: {exc}", "command": cmd, "report": None}
        wall = time.perf_counter() - t0
        report = None
        if os.path.isfile(report_json):
            try:
                report = _normalise_sbax(json.loads(Path(report_json).read_text()))
            except (json.JSONDecodeError, OSError) as exc:
                return {"status": "failed", "error": f"unreadable report: {exc}", "command": cmd, "report": None, "wall_time_s": wall}
    if report is None:
        status = "unavailable" if rc == 2 and ("invalid choice" in stderr or "unrecognized arguments" in stderr) else "failed"
        return {"status": status, "error": f"exit status {rc}: {tail(stderr)}", "command": cmd, "report": None, "wall_time_s": wall}
    status, error = _classify(report)
    if rc != 0 and status == "ok":
        status, error = "failed", f"exit status {rc}: {tail(stderr)}"
    return {"status": status, "error": error, "command": cmd, "report": report, "wall_time_s": wall}


def _run_ceres(solver: SolverSpec, path: str, settings: dict, ceres_state: dict) -> dict:
    from sbax.bench.ceres import run_ceres
    from sbax.errors import SbaxInputError

    if ceres_state.get("unavailable"):
        return {"status": "unavailable", "error": ceres_state["unavailable"], "command": None, "report": None}
    opts = dict(solver.ceres_options)
    t0 = time.perf_counter()
    try:
        rep = run_ceres(
            path, **opts, loss=settings["loss"], max_iterations=settings["max_iterations"],
            function_tolerance=settings["function_tolerance"], gradient_tolerance=settings["gradient_tolerance"],
            parameter_tolerance=settings["parameter_tolerance"], threads=settings["threads"],
            timeout_s=settings["timeout_s"], max_solver_time_s=float(settings["max_solver_time_s"]),
        )  # fmt: skip
    except TimeoutError as exc:
        return {"status": "timeout", "error": str(exc), "command": None, "report": None, "wall_time_s": time.perf_counter() - t0}
    except (SbaxInputError, RuntimeError, ValueError, OSError) as exc:
        return {"status": "failed", "error": tail(str(exc)), "command": None, "report": None, "wall_time_s": time.perf_counter() - t0}
    report = _normalise_ceres(rep)
    status, error = _classify(report)
    return {"status": status, "error": error, "command": rep.get("command"), "report": report, "wall_time_s": rep.get("wall_time_s")}


ONE_CLUSTER_LABEL = "lm (one cluster)"


def _one_cluster(report: dict | None) -> bool:
    """An STBA run whose every clustering was one cluster is LM, and is labelled so in every table
    and profile (Γ at least the number of cameras)."""
    counts = [it.get("num_clusters") for it in (report or {}).get("iterations") or []]
    counts = [c for c in counts if c is not None]
    return bool(counts) and max(counts) <= 1


def run_one(problem: str, solver_name: str, path: str, settings: dict, *, env: dict, ceres_state: dict) -> dict:
    """Runs one solver on one problem file; returns the (not yet annotated) record."""
    solver = SOLVERS.get(solver_name)
    if solver is None:
        return {"problem": problem, "solver": solver_name, "status": "unavailable", "error": f"unknown solver {solver_name!r}",
                "report": None, "command": None}  # fmt: skip
    if solver.backend == "sbax":
        res = _run_sbax(solver, path, settings, env)
    else:
        res = _run_ceres(solver, path, settings, ceres_state)
    cmd = res.get("command")
    if _one_cluster(res.get("report")):
        solver_name = f"{solver_name}={ONE_CLUSTER_LABEL}"
    return {
        "problem": problem, "solver": solver_name, "status": res["status"], "error": res.get("error"),
        "backend": solver.backend, "solver_description": solver.description,
        "command": cmd, "command_str": display(cmd) if cmd else None, "wall_time_s": res.get("wall_time_s"),
        "report": res.get("report"),
    }  # fmt: skip


# --------------------------------------------------------------------------------------------
# The suite


def _select(names: list[str] | None, default: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(names) if names else default


def run_suite(
    suite: str,
    output_dir: str | os.PathLike,
    *,
    problems: list[str] | None = None,
    solvers: list[str] | None = None,
    repeats: int | None = None,
    timeout_s: float | None = None,
    max_iterations: int | None = None,
    report_only: bool = False,
    benchmarks_md: bool = True,
    command: str | None = None,
    data_dir: str | os.PathLike | None = None,
    log=print,
) -> int:
    """Runs a named suite into ``output_dir`` and writes its reports; returns an exit status.
    The real BAL files are read from ``data_dir`` (default: :func:`~sbax.bench.paths.data_root`).

    0 when every run produced a record (whatever its status), 2 for an unknown suite,
    problem or solver. ``report_only`` rebuilds the tables and plots from the existing
    ``results.jsonl`` without running anything. ``evals`` is the micro-benchmark suite
    (:mod:`sbax.bench.evals`), ``api`` small problems through the API against SciPy
    (:mod:`sbax.bench.api`).
    """
    out = Path(output_dir).resolve()
    if command is None:
        command = display([*sbax_command(), "bench", "--suite", suite, "--output-dir", str(output_dir)])
    if suite == "evals":
        from sbax.bench.evals import PROBLEMS as EVAL_PROBLEMS
        from sbax.bench.evals import run_evals

        unknown = [p for p in (problems or []) if p not in PROBLEMS]
        if unknown:
            log(f"sbax bench: unknown problem: {', '.join(unknown)}; problems: {', '.join(PROBLEMS)}")
            return 2
        return run_evals(out, benchmarks_md=benchmarks_md, command=command, report_only=report_only, log=log, data_dir=data_dir,
                         repeats=repeats, problems=tuple(problems or EVAL_PROBLEMS),
                         timeout_s=float(timeout_s or 900.0))  # fmt: skip
    if suite == "api":
        from sbax.bench.api import PROBLEMS as API_PROBLEMS
        from sbax.bench.api import run_api

        return run_api(out, benchmarks_md=benchmarks_md, command=command, report_only=report_only, log=log, repeats=repeats,
                       problems=tuple(problems or API_PROBLEMS), timeout_s=float(timeout_s or 900.0))
    if suite not in SUITES:
        log(f"sbax bench: unknown suite {suite!r}; suites: {', '.join([*SUITES, 'evals', 'api'])}")
        return 2
    spec = SUITES[suite]
    chosen_problems = _select(problems, spec.problems)
    chosen_solvers = _select(solvers, spec.solvers)
    unknown = [p for p in chosen_problems if p not in PROBLEMS] + [s for s in chosen_solvers if s not in SOLVERS]
    if unknown:
        log(f"sbax bench: unknown problem/solver: {', '.join(unknown)}; problems: {', '.join(PROBLEMS)}; solvers: {', '.join(SOLVERS)}")
        return 2
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    meta_path = out / f"suite-{suite}.json"
    if report_only:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"suite": suite, "command": command}
        return _write_reports(spec, out, meta, benchmarks_md, log)

    t_start = time.perf_counter()
    started = _dt.datetime.now(_dt.timezone.utc)
    run_id = started.strftime("%Y%m%dT%H%M%S.%fZ")
    settings = _common_settings(spec, timeout_s, max_iterations)
    n_repeats = int(repeats or spec.repeats)
    env = dict(os.environ)
    env.update(thread_variables(settings["threads"]))
    env.pop("SBAX_NO_NUMBA", None)

    # Ceres: build once, up front (its build time counts in the suite's time).
    ceres_state: dict = {}
    ceres_binary = None
    if any(SOLVERS[s].backend == "ceres" for s in chosen_solvers):
        from sbax.bench.ceres import build_ceres_driver, ceres_available

        if not ceres_available():
            ceres_state["unavailable"] = "Ceres peer unavailable: needs cmake, a C++ compiler and libceres-dev"
        else:
            t0 = time.perf_counter()
            try:
                ceres_binary = build_ceres_driver()
                ceres_state["build_time_s"] = time.perf_counter() - t0
            except RuntimeError as exc:
                ceres_state["unavailable"] = f"building the Ceres driver failed: {tail(str(exc), 600)}"
    with thread_env(settings["threads"]):  # run_ceres's driver inherits these
        return _run_suite_body(spec, suite, out, results, meta_path, run_id, started, t_start, settings, n_repeats, env,
                               ceres_state, ceres_binary, chosen_problems, chosen_solvers, command, benchmarks_md, log,
                               bal_dir=data_root(data_dir))  # fmt: skip


def _run_suite_body(spec, suite, out, results, meta_path, run_id, started, t_start, settings, n_repeats, env,
                    ceres_state, ceres_binary, chosen_problems, chosen_solvers, command, benchmarks_md, log, *,
                    bal_dir) -> int:  # fmt: skip
    machine = machine_info(ceres_binary)
    git = git_info()
    log(f"sbax bench --suite {suite}: {len(chosen_problems)} problems x {len(chosen_solvers)} solvers -> {out}")
    problem_info, skipped = prepare_problems(chosen_problems, PROBLEMS, out / "data", log, bal_dir=bal_dir)
    if problem_info and any(SOLVERS[s].backend != "ceres" for s in chosen_solvers):
        warm_up_kernels(env, log)
    process = None
    if suite == "memory":  # the commands that solve nothing, measured before the runs
        process = _memory.process_costs(sbax_command(), bal_dir / str(PROBLEMS["ladybug-49"].bal_path), env)
    n_records = 0
    for name, info in problem_info.items():
        for solver in chosen_solvers:
            for rep_i in range(n_repeats):
                rec = run_one(name, solver, info["path"], settings, env=env, ceres_state=ceres_state)
                rec.update({
                    "suite": suite, "run_id": run_id, "repeat": rep_i, "settings": settings,
                    "problem_info": {k: v for k, v in info.items() if k != "commands"} | {"description": PROBLEMS[name].description},
                    "machine": machine, "git": git, "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                })  # fmt: skip
                append_jsonl(results, rec)
                n_records += 1
                log(_one_line(rec))
    elapsed = time.perf_counter() - t_start
    meta = {
        "suite": suite, "description": spec.description, "run_id": run_id, "command": command,
        "quality_reference": spec.quality_reference, "speedups": [[t, list(peers)] for t, peers in spec.speedups],
        "started": started.isoformat(timespec="seconds"), "elapsed_s": elapsed, "settings": settings,
        "repeats": n_repeats, "problems": list(chosen_problems), "solvers": list(chosen_solvers),
        "skipped_problems": skipped, "problem_info": problem_info, "machine": machine, "git": git, "process": process,
        "ceres_build_time_s": ceres_state.get("build_time_s"), "ceres_unavailable": ceres_state.get("unavailable"),
        "load_average_end": loadavg(),
    }  # fmt: skip
    write_text(meta_path, json.dumps(clean(meta), indent=1))
    rc = _write_reports(spec, out, meta, benchmarks_md, log)
    log(f"sbax bench --suite {suite}: {n_records} runs in {elapsed:.0f} s (reports written in {time.perf_counter() - t_start - elapsed:.0f} s)")
    return rc


def _one_line(rec: dict) -> str:
    rep = rec.get("report") or {}
    if rep:
        n = rep.get("num_observations") or 0
        mse = 2 * to_float(rep.get("final_cost")) / n if n else math.nan
        return (f"  {rec['solver']:<26s} {rec['status']:<11s} MSE {mse:.4g}  {rep.get('num_iterations')} it  "
                f"{to_float(rep.get('total_time_s')):.2f} s  {to_float(rep.get('peak_rss_mb')):.0f} MB  {rep.get('termination_type')}")  # fmt: skip
    return f"  {rec['solver']:<26s} {rec['status']:<11s} {rec.get('error') or ''}"[:300]


def _copy(src, dest: Path) -> None:
    from sbax.io._text import atomic_output

    with atomic_output(dest) as tmp:
        shutil.copyfile(src, tmp)


def _write_reports(spec: SuiteSpec, out: Path, meta: dict, benchmarks_md: bool, log) -> int:
    from sbax.bench import report

    records = report.latest_records(load_results(out / "results.jsonl"), spec.name)
    if not records:
        log(f"sbax bench: no results for suite {spec.name} in {out / 'results.jsonl'}")
    pngs = report.write_plots(records, out, meta)
    text = report.render_report(records, meta, [Path(p).name for p in pngs], RATIO_PAIRS)
    if spec.name == "memory":
        text += "\n" + _memory.render(records, [Path(p).name for p in _memory.plot(records, out)], meta.get("process"))
    write_text(out / "report.md", text)
    log(f"wrote {out / 'report.md'}")
    if benchmarks_md:
        docs = project_root() / "docs" / "bench"
        docs.mkdir(parents=True, exist_ok=True)

        def published(paths) -> list[str]:
            """The figures copied into docs/bench (as <suite>-<name>), as paths from the project root."""
            out_paths = []
            for p in paths:
                dest = docs / f"{spec.name}-{Path(p).name}"
                _copy(p, dest)
                out_paths.append(str(dest.relative_to(project_root())))
            return out_paths

        section = report.render_report(records, meta, published(pngs), RATIO_PAIRS,
                                       heading_level=2, for_benchmarks_md=True)  # fmt: skip
        if spec.name == "stba-ablation":
            section += "\n" + _ablation.render(records, published(_ablation.plot(records, out)))
        if spec.name == "memory":
            section += "\n" + _memory.render(records, published(_memory.plot(records, out)), meta.get("process"))
        report.update_benchmarks_md(project_root() / "BENCHMARKS.md", spec.name, section)
        log(f"updated {project_root() / 'BENCHMARKS.md'} (section {spec.name}) and {docs}")
    return 0
