"""``sbax bench --suite evals``: residual + Jacobian evaluations per second.

For each problem (Ladybug-49 when present, and the ≈1M-observation synthetic
``sequential-1000``) and each evaluation path

* ``analytic-numba`` — the analytic Jacobians through the compiled numba kernel
  (``ReprojectionError.evaluate(..., jacobians=True)``, as ``Evaluator.linearize`` uses it);
* ``analytic-torch`` — the same analytic Jacobians in plain torch (``SBAX_NO_NUMBA=1``);
* ``autodiff`` — DeepLM's backward Jacobian network on the differentiable residual
  (``sbax.residuals.autodiff_of(function)``);

a fresh process (2 threads) loads the problem, runs one warm-up (numba compilation, allocator
warm-up) and then times ``Evaluator.linearize`` (residuals + Jacobian blocks, gathered and
concatenated as the solver gets them) and ``Evaluator.residuals`` ``repeats`` times; the
median is reported as milliseconds per evaluation and observations per second. The Ceres
figure is ``jacobian_evaluation_time_s / number of Jacobian evaluations`` (and the same for
residual-only evaluations) from a 10-iteration Ceres SPARSE_SCHUR run on the same file
(Ceres autodiff, 2 threads). Results are appended to ``<output-dir>/evals.jsonl``, the
tables written to ``<output-dir>/evals.md`` and to the ``evals`` section of ``BENCHMARKS.md``.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from sbax.io._text import atomic_output

PROBLEMS = ("ladybug-49", "sequential-1000")
VARIANTS = ("analytic-numba", "analytic-torch", "autodiff")
_DESCRIPTIONS = {
    "analytic-numba": "analytic Jacobians, numba kernel",
    "analytic-torch": "analytic Jacobians, plain torch (SBAX_NO_NUMBA=1)",
    "autodiff": "autodiff (backward Jacobian network, torch)",
    "ceres": "Ceres autodiff (Jacobian & residual evaluation)",
}


def _worker(path: str, variant: str, repeats: int, threads: int) -> dict:
    """Runs in the child process: time linearize / residuals on one problem."""
    import torch

    from sbax import kernels
    from sbax.ba import problem_from_scene
    from sbax.evaluator import Evaluator
    from sbax.io.formats import load_scene
    from sbax.residuals import autodiff_of

    torch.set_num_threads(threads)
    try:
        import numba

        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    except ImportError:
        pass
    if variant == "analytic-torch":
        kernels.HAVE_NUMBA = False
    t0 = time.perf_counter()
    scene = load_scene(path)
    problem = problem_from_scene(scene)
    load_s = time.perf_counter() - t0
    if variant == "autodiff":
        for rg in problem.residual_groups:
            rg.function = autodiff_of(rg.function)
    ev = Evaluator(problem)
    values = problem.values()
    t0 = time.perf_counter()
    lin = ev.linearize(values)
    warmup_s = time.perf_counter() - t0
    cost = float(lin.cost)
    del lin
    ev.residuals(values)
    lin_times, res_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        lin = ev.linearize(values)
        lin_times.append(time.perf_counter() - t0)
        del lin
        t0 = time.perf_counter()
        ev.residuals(values)
        res_times.append(time.perf_counter() - t0)
    from sbax.memory import peak_rss_mb

    return {
        "num_observations": scene.num_observations, "num_cameras": scene.num_cameras, "num_points": scene.num_points,
        "cost": cost, "load_s": load_s, "warmup_s": warmup_s, "linearize_times_s": lin_times, "residual_times_s": res_times,
        "have_numba": bool(kernels.HAVE_NUMBA), "torch": torch.__version__, "peak_rss_mb": peak_rss_mb(),
    }  # fmt: skip


def _run_worker(path: str, variant: str, repeats: int, threads: int, timeout_s: float) -> dict:
    env = dict(os.environ)
    from sbax.bench.records import thread_variables

    env.update(thread_variables(threads))
    if variant == "analytic-torch":
        env["SBAX_NO_NUMBA"] = "1"
    else:
        env.pop("SBAX_NO_NUMBA", None)
    cmd = [sys.executable, "-m", "sbax.bench.evals", "--worker", path, variant, str(repeats), str(threads)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "error": f"killed after {timeout_s:g} s", "command": cmd}
    if p.returncode != 0:
        return {"status": "failed", "error": f"exit status {p.returncode}: {p.stderr.strip()[-1500:]}", "command": cmd}
    try:
        res = json.loads(p.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return {"status": "failed", "error": f"no result: {p.stdout[-500:]} {p.stderr[-1000:]}", "command": cmd}
    lin = statistics.median(res["linearize_times_s"])
    resid = statistics.median(res["residual_times_s"])
    n = res["num_observations"]
    res.update({"status": "ok", "command": cmd, "ms_per_evaluation": 1e3 * lin, "observations_per_s": n / lin,
                "evaluations_per_s": 1.0 / lin, "residual_ms_per_evaluation": 1e3 * resid,
                "residual_observations_per_s": n / resid})  # fmt: skip
    return res


def _run_ceres_eval(path: str, threads: int, timeout_s: float) -> dict:
    from sbax.bench.ceres import ceres_available, ceres_evaluations, run_ceres

    if not ceres_available():
        return {"status": "unavailable", "error": "needs cmake, a C++ compiler and libceres-dev"}
    try:
        r = run_ceres(path, linear_solver="sparse_schur", max_iterations=10, threads=threads, timeout_s=timeout_s)
    except TimeoutError as exc:
        return {"status": "timeout", "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return {"status": "failed", "error": str(exc)[-1500:]}
    counts = ceres_evaluations(r.get("full_report", ""))
    nj = counts.get("num_jacobian_evaluations") or r.get("num_successful_steps")
    nr = counts.get("num_residual_evaluations")
    n = r["num_observations"]
    out = {"status": "ok", "num_observations": n, "num_cameras": r["num_cameras"], "num_points": r["num_points"],
           "jacobian_evaluation_time_s": r["jacobian_evaluation_time_s"], "num_jacobian_evaluations": nj,
           "residual_evaluation_time_s": r["residual_evaluation_time_s"], "num_residual_evaluations": nr,
           "ceres_version": r.get("ceres_version"), "command": r.get("command"), "peak_rss_mb": r.get("peak_rss_mb")}  # fmt: skip
    if nj:
        per = r["jacobian_evaluation_time_s"] / nj
        out.update({"ms_per_evaluation": 1e3 * per, "observations_per_s": n / per if per > 0 else math.inf, "evaluations_per_s": 1 / per if per > 0 else math.inf})
    if nr:
        per = r["residual_evaluation_time_s"] / nr
        out.update({"residual_ms_per_evaluation": 1e3 * per, "residual_observations_per_s": n / per if per > 0 else math.inf})
    return out


def _write_text(path: Path, text: str) -> None:
    """``text`` into ``path`` through a temporary file beside it, renamed over it."""
    with atomic_output(path, make_parents=False) as tmp:
        tmp.write_text(text)


def run_evals(out: Path, *, benchmarks_md: bool = True, command: str | None = None, report_only: bool = False,
              log=print, repeats: int | None = None, problems=PROBLEMS, threads: int = 2, timeout_s: float = 900.0,
              data_dir=None) -> int:  # fmt: skip
    from sbax.bench import report as rep
    from sbax.bench.paths import data_root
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
    from sbax.bench.specs import PROBLEMS as SPECS
    from sbax.bench.specs import prepare_problems

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "evals.jsonl"
    meta_path = out / "suite-evals.json"
    if report_only:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"suite": "evals", "command": command}
    else:
        n_rep = int(repeats or 5)
        t_start = time.perf_counter()
        started = _dt.datetime.now(_dt.timezone.utc)
        run_id = started.strftime("%Y%m%dT%H%M%S.%fZ")
        ceres_bin = None
        try:
            from sbax.bench.ceres import build_ceres_driver, ceres_available

            if ceres_available():
                ceres_bin = build_ceres_driver()
        except RuntimeError as exc:
            log(f"Ceres driver unavailable: {exc}")
        with thread_env(threads):
            machine, git = machine_info(ceres_bin), git_info()
        ready, skipped = prepare_problems(problems, SPECS, out / "data", log, bal_dir=data_root(data_dir))
        for name, info in ready.items():
            for variant in (*VARIANTS, "ceres"):
                if variant == "ceres":
                    with thread_env(threads):
                        res = _run_ceres_eval(info["path"], threads, timeout_s)
                else:
                    res = _run_worker(info["path"], variant, n_rep, threads, timeout_s)
                rec = {"suite": "evals", "run_id": run_id, "problem": name, "variant": variant, "repeats": n_rep,
                       "threads": threads, **res, "machine": machine, "git": git}  # fmt: skip
                append_jsonl(results, rec)
                if res.get("status") == "ok":
                    log(f"  {variant:<15s} {res['ms_per_evaluation']:9.2f} ms / evaluation  {res['observations_per_s'] / 1e6:7.2f} M obs/s")
                else:
                    log(f"  {variant:<15s} {res.get('status')}: {res.get('error')}")
        meta = {"suite": "evals", "run_id": run_id, "command": command, "started": started.isoformat(timespec="seconds"),
                "elapsed_s": time.perf_counter() - t_start, "timing_repeats": n_rep, "threads": threads, "skipped_problems": skipped,
                "machine": machine, "git": git, "load_average_end": loadavg()}  # fmt: skip
        _write_text(meta_path, json.dumps(clean(meta), indent=1))
    recs = [r for r in load_results(results) if r.get("run_id") == meta.get("run_id")] or load_results(results)
    text = render_evals(recs, meta)
    _write_text(out / "evals.md", text)
    log(f"wrote {out / 'evals.md'}")
    if benchmarks_md:
        rep.update_benchmarks_md(project_root() / "BENCHMARKS.md", "evals", render_evals(recs, meta, heading_level=2))
        log(f"updated {project_root() / 'BENCHMARKS.md'} (section evals)")
    return 0


def render_evals(records, meta, heading_level: int = 1) -> str:
    from sbax.bench.report import fmt, header_lines, table

    h = "#" * heading_level
    lines = [f"{h} Evaluation micro-benchmark (`evals`): residual + Jacobian evaluations per second", ""]
    lines += header_lines(meta, records)
    lines.append(f"* Timing: median of {meta.get('timing_repeats', '?')} evaluations after one warm-up, {meta.get('threads', 2)} threads, "
                 "each path in a fresh process")  # fmt: skip
    lines.append("")
    latest = {}
    for r in records:
        latest[(r.get("problem"), r.get("variant"))] = r
    problems = list(dict.fromkeys(r.get("problem") for r in records))
    rows = []
    for p in problems:
        base = latest.get((p, "analytic-numba"), {})
        for v in (*VARIANTS, "ceres"):
            r = latest.get((p, v))
            if r is None:
                continue
            if r.get("status") != "ok":
                rows.append([p, f"`{v}`", _DESCRIPTIONS[v], "–", f"**{r.get('status')}**", "–", "–", "–", "–"])
                continue
            rel = (r["ms_per_evaluation"] / base["ms_per_evaluation"]) if base.get("status") == "ok" else math.nan
            rows.append([
                p, f"`{v}`", _DESCRIPTIONS[v], r.get("num_observations"), fmt(r["ms_per_evaluation"], 4),
                fmt(r["observations_per_s"] / 1e6, 4), fmt(rel, 3) + "×" if math.isfinite(rel) else "–",
                fmt(r.get("residual_ms_per_evaluation", math.nan), 4), fmt(r.get("peak_rss_mb", math.nan), 4),
            ])  # fmt: skip
    lines.append(table(["problem", "path", "what", "observations", "ms / residual+Jacobian evaluation", "M observations / s",
                         "time vs numba", "ms / residual-only evaluation", "peak MB"], rows, left=3))  # fmt: skip
    lines.append("")
    lines.append(
        "sbax: `Evaluator.linearize` (residuals and Jacobian blocks for every observation, gathered and concatenated as "
        "the solver receives them) and `Evaluator.residuals`. Ceres: `jacobian_evaluation_time_s` / number of "
        "Jacobian & residual evaluations (and residual-only likewise) from a 10-iteration SPARSE_SCHUR solve of the "
        "same file (so it includes Ceres's writing of the block-sparse Jacobian). Peak MB: the measuring process's VmHWM."
    )
    skipped = meta.get("skipped_problems") or {}
    if skipped:
        lines.append("")
        lines.append("Skipped: " + "; ".join(f"`{k}` ({v})" for k, v in skipped.items()))
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))))
        sys.exit(0)
    print("usage: python -m sbax.bench.evals --worker PATH VARIANT REPEATS THREADS", file=sys.stderr)
    sys.exit(2)
