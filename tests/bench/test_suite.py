"""The benchmark suite: metrics on hand-made numbers, reports of failures, a tiny end-to-end run."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from sbax.bench import metrics, report
from sbax.bench.suite import (
    PROBLEMS,
    SUITES,
    SolverSpec,
    _classify,
    load_results,
    prepare_problem,
    run_one,
    run_suite,
    sbax_unavailable,
)  # fmt: skip

INF = math.inf
HAVE_CERES = shutil.which("cmake") is not None and Path("/usr/include/ceres/ceres.h").is_file()


def _its(rows):
    return [{"iteration": i, "cost": c, "time_s": t, "iteration_time_s": dt} for i, (c, t, dt) in enumerate(rows)]


def _rec(problem, solver, status="ok", f0=100.0, rows=((100.0, 0.5, 0.5), (10.0, 1.0, 0.5)), n=10, error=None, **rep):
    report_ = None
    if rows is not None:
        report_ = {"initial_cost": f0, "final_cost": rows[-1][0], "num_observations": n, "iterations": _its(rows),
                   "num_iterations": len(rows) - 1, "total_time_s": rows[-1][1], "peak_rss_mb": 100.0,
                   "termination_type": "CONVERGENCE", "message": "", **rep}  # fmt: skip
    return {"problem": problem, "solver": solver, "status": status, "error": error, "report": report_, "run_id": "r1",
            "suite": "t"}


# ---------------------------------------------------------------------------------- metrics


def test_time_to_tau_on_hand_made_iterations():
    its = _its([(100.0, 0.5, 0.5), (50.0, 1.0, 0.5), (10.5, 2.0, 1.0), (10.05, 3.0, 1.0), (10.0, 4.0, 1.0)])
    # F0 = 100, F* = 10: targets 19, 10.9 and 10.09.
    assert metrics.time_to_tau(its, 100.0, 10.0, 0.1) == 2.0
    assert metrics.time_to_tau(its, 100.0, 10.0, 0.01) == 2.0
    assert metrics.time_to_tau(its, 100.0, 10.0, 0.001) == 3.0
    assert metrics.time_to_tau(its, 100.0, 5.0, 0.001) == INF  # never within 0.095 of 5
    assert metrics.time_to_tau(its, 100.0, 100.0, 0.1) == 0.5  # already there at iteration 0
    assert metrics.time_to_tau([{"iteration": 0, "cost": "nan", "time_s": 1.0}], 1.0, 0.0, 0.1) == INF
    # Ceres lists a rejected step with its candidate's cost: it is not where the run is
    rejected = [{"iteration": 0, "cost": 100.0, "time_s": 0.1},
                {"iteration": 1, "cost": 1e30, "time_s": 0.2, "step_is_successful": False},
                {"iteration": 2, "cost": 5.0, "time_s": 0.3, "step_is_successful": False},
                {"iteration": 3, "cost": 10.0, "time_s": 0.4, "step_is_successful": True}]  # fmt: skip
    assert metrics.current_costs(rejected) == [100.0, 100.0, 100.0, 10.0]
    assert metrics.time_to_tau(rejected, 100.0, 10.0, 0.01) == 0.4


def test_mse_median_iteration_time_and_reference():
    assert metrics.mse(5.0, 10) == 1.0
    assert math.isnan(metrics.mse(5.0, 0)) and math.isnan(metrics.mse("nan", 3))
    its = _its([(9.0, 10.0, 10.0), (8.0, 11.0, 1.0), (7.0, 13.0, 2.0), (6.0, 20.0, 7.0)])
    assert metrics.median_iteration_time(its) == 2.0  # iteration 0 (10 s) excluded
    recs = [
        _rec("p", "a", rows=((100.0, 1.0, 1.0), (12.0, 2.0, 1.0))),
        _rec("p", "b", rows=((100.0, 1.0, 1.0), (11.0, 3.0, 2.0))),
        _rec("p", "c", status="failed", rows=((100.0, 1.0, 1.0), (1.0, 3.0, 2.0))),  # never the reference
        _rec("p", "d", status="timeout", rows=None),
        _rec("q", "a", status="diverged", rows=((100.0, 1.0, 1.0), (200.0, 2.0, 1.0))),
    ]
    refs = metrics.reference_costs(recs)
    assert refs == {"p": {"fstar": 11.0, "f0": 100.0, "solver": "b"}}
    _, m = metrics.problem_metrics(recs)
    assert m[("p", "a")]["mse"] == pytest.approx(2.4)
    assert m[("p", "a")]["time_to_tau"][0.1] == 2.0  # 12 <= 11 + 8.9
    assert m[("p", "a")]["time_to_tau"][0.001] == INF  # 12 > 11.089
    assert m[("p", "b")]["time_to_tau"][0.001] == 3.0
    assert all(m[("p", "c")]["time_to_tau"][t] == INF for t in metrics.TAUS)  # failed: unsolved
    assert all(m[("q", "a")]["time_to_tau"][t] == INF for t in metrics.TAUS)


def test_performance_profile_dolan_more():
    times = {
        "p1": {"A": 1.0, "B": 2.0},
        "p2": {"A": 4.0, "B": 2.0},
        "p3": {"A": INF, "B": 3.0},
        "p4": {"A": INF, "B": INF},  # solved by nobody: still counts in |P|
    }
    prof = metrics.performance_profile(times, [1.0, 1.5, 2.0, 100.0])
    assert prof["A"] == [0.25, 0.25, 0.5, 0.5]
    assert prof["B"] == [0.5, 0.5, 0.75, 0.75]
    ratios = metrics.profile_ratios(times)
    assert ratios["p2"] == {"A": 2.0, "B": 1.0} and ratios["p4"] == {"A": INF, "B": INF}
    # a solver missing from a problem's row is unsolved there
    assert metrics.performance_profile({"p": {"A": 1.0}, "q": {"B": 1.0}}, [1.0]) == {"A": [0.5], "B": [0.5]}


def test_classify_divergence_and_failure():
    assert _classify({"initial_cost": 10.0, "final_cost": 1.0, "termination_type": "CONVERGENCE"})[0] == "ok"
    assert _classify({"initial_cost": 10.0, "final_cost": 11.0, "termination_type": "CONVERGENCE"})[0] == "diverged"
    assert _classify({"initial_cost": 10.0, "final_cost": "nan", "termination_type": "NO_CONVERGENCE"})[0] == "diverged"
    assert _classify({"initial_cost": 10.0, "final_cost": 10.0, "termination_type": "FAILURE",
                      "message": "x"})[0] == "failed"


# ---------------------------------------------------------------------------------- reports


def _mixed_records():
    return [
        _rec("p", "sbax-lm-sparse-schur", rows=((100.0, 1.0, 1.0), (20.0, 2.0, 1.0), (11.0, 3.0, 1.0))),
        _rec("p", "ceres-sparse-schur", rows=((100.0, 0.1, 0.1), (10.0, 0.2, 0.1))),
        _rec("p", "sbax-lm-iterative-schur", status="timeout", rows=None, error="killed after 5 s"),
        _rec("p", "ceres-iterative-schur", status="failed", rows=None, error="Ceres driver exited with status 1"),
        _rec("p", "sbax-dogleg", status="diverged", rows=((100.0, 1.0, 1.0), (300.0, 2.0, 1.0)),
             error="final cost > initial"),
        _rec("p", "sbax-stba", status="unavailable", rows=None, error="sbax solve does not accept --method stba"),
        _rec("q", "sbax-lm-sparse-schur", rows=((50.0, 1.0, 1.0), (5.0, 2.0, 1.0)),
             termination_type="NO_CONVERGENCE", message="Maximum solver time reached."),  # fmt: skip
        _rec("q", "ceres-sparse-schur", rows=((50.0, 0.5, 0.5), (5.0, 1.0, 0.5))),
    ]


def test_report_shows_failures_in_cells(tmp_path):
    recs = _mixed_records()
    meta = {"suite": "t", "problems": ["p", "q"], "started": "2026-01-01T00:00:00", "elapsed_s": 1.0,
            "command": "sbax bench"}
    pngs = report.write_plots(recs, tmp_path, meta)
    text = report.render_report(recs, meta, [Path(p).name for p in pngs],
                                [("sbax-lm-sparse-schur", "ceres-sparse-schur"),
                                 ("sbax-lm-iterative-schur", "ceres-iterative-schur")])  # fmt: skip
    mse_table = text.split("## Final MSE")[1].split("##")[0]
    row_p = next(line for line in mse_table.splitlines() if line.startswith("| p |"))
    assert "**timeout**" in row_p and "**failed**" in row_p and "**diverged** (60)" in row_p
    assert "⏱" in mse_table  # q × sbax stopped by the time limit
    assert "`ceres-sparse-schur`" in text.split("## Problems")[1].split("##")[0]  # the reference solver is named
    assert "`sbax-stba`: sbax solve does not accept --method stba" in text  # unavailable: listed, not dropped
    assert "killed after 5 s" in text and "Ceres driver exited with status 1" in text
    ratio = text.split("## sbax / Ceres")[1].split("##")[0]
    assert "**timeout**" in ratio and "**failed**" in ratio and "10×" in ratio  # 1.0 s / 0.1 s per iteration
    assert "∞" in text.split("## Time to reach τ = 0.01")[1].split("##")[0] or "**" in text
    assert {Path(p).name for p in pngs} == {"profiles.png", "convergence-p.png", "convergence-q.png"}
    for p in pngs:
        _assert_png_not_blank(Path(p))


def test_latest_records_and_benchmarks_md(tmp_path):
    old = dict(_rec("p", "a", rows=((10.0, 1.0, 1.0), (9.0, 2.0, 1.0))), run_id="r0")
    new = [dict(_rec("p", "a", rows=((10.0, 1.0, 1.0), (1.0, t, 1.0))), run_id="r2", repeat=i)
           for i, t in enumerate((5.0, 3.0, 4.0))]
    got = report.latest_records([old, *new, dict(_rec("p", "b"), run_id="r0")], None)
    a = next(r for r in got if r["solver"] == "a")
    assert a["run_id"] == "r2" and a["report"]["total_time_s"] == 4.0 and a["num_repeats"] == 3  # median of 3, 4, 5
    # Times to τ are medians over the repeats, not those of the run with the median total time.
    reps = [dict(_rec("p", "a", rows=((10.0, 1.0, 1.0), (1.0, t1, 1.0), (0.5, t2, 1.0))), run_id="r3", repeat=i)
            for i, (t1, t2) in enumerate(((2.0, 9.0), (7.0, 8.0), (3.0, 10.0)))]
    b = next(r for r in report.latest_records(reps, None) if r["solver"] == "a")
    assert b["report"]["total_time_s"] == 9.0  # the picked run reaches cost 1 at 2 s
    ref = {"f0": 10.0, "fstar": 0.5}
    assert metrics.run_metrics(b, ref)["time_to_tau"][0.1] == 3.0  # median of 2, 7, 3 (target 1.45)
    assert any(r["solver"] == "b" for r in got)
    md = tmp_path / "BENCHMARKS.md"
    report.update_benchmarks_md(md, "quick", "## quick\n\none")
    report.update_benchmarks_md(md, "evals", "## evals\n\ntwo")
    report.update_benchmarks_md(md, "quick", "## quick\n\nthree")
    text = md.read_text()
    assert "three" in text and "two" in text and "one" not in text and text.count("sbax-bench:quick:begin") == 1


def test_unavailable_solver_is_reported_not_raised(tmp_path):
    bogus = SolverSpec("sbax-bogus", "sbax", "not a method", ("--method", "no-such-method"))
    assert "invalid choice" in sbax_unavailable(bogus)
    from sbax.bench import suite

    suite.register_solver(bogus)
    try:
        settings = {"loss": "trivial", "max_iterations": 1, "threads": 2, "max_solver_time_s": 10.0, "timeout_s": 10.0,
                    "function_tolerance": 1e-6, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-8}  # fmt: skip
        rec = run_one("p", "sbax-bogus", str(tmp_path / "none.txt"), settings, env={}, ceres_state={})
    finally:
        suite.SOLVERS.pop("sbax-bogus")
    assert rec["status"] == "unavailable" and "no-such-method" in rec["error"] and rec["report"] is None
    assert all(s in suite.SOLVERS for s in SUITES["quick"].solvers)


# ---------------------------------------------------------------------------------- end to end


def _assert_png_not_blank(path: Path):
    import matplotlib.image as mpimg
    import numpy as np

    assert path.is_file() and path.stat().st_size > 5000, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and np.unique(img.reshape(-1, img.shape[-1]), axis=0).shape[0] > 10, path


@pytest.mark.ceres
@pytest.mark.skipif(not HAVE_CERES, reason="needs cmake and libceres-dev")
def test_tiny_suite_end_to_end(tmp_path):
    out = tmp_path / "bench"
    assert run_suite("tiny", out, benchmarks_md=False, log=lambda *a: None) == 0
    recs = load_results(out / "results.jsonl")
    problems = {r["problem"] for r in recs}
    assert "tiny-sequential" in problems
    assert len(recs) == 2 * len(problems)
    for r in recs:
        assert r["status"] == "ok", r
        rep = r["report"]
        assert rep["final_cost"] < rep["initial_cost"] and rep["num_iterations"] <= 10
        its = rep["iterations"]
        assert its[0]["iteration"] == 0 and all("time_s" in it for it in its)
        assert all(b["cost"] == a["cost"] for a, b in zip(its, its[1:]) if not b["step_is_successful"])  # current cost
        assert rep["peak_rss_mb"] > 1 and r["machine"]["cpu_model"] and r["machine"]["versions"]["numpy"]
        assert r["settings"]["threads"] == 2 and r["settings"]["max_iterations"] == 10 and r["command_str"]
        assert r["machine"]["thread_env"]["OMP_WAIT_POLICY"] == "PASSIVE"  # both peers' OpenMP threads sleep
        assert "commit" in r["git"]
    text = (out / "report.md").read_text()
    assert "## Final MSE" in text and "`ceres-sparse-schur`" in text and "reference solver" in text
    for name in ["profiles.png", *[f"convergence-{p}.png" for p in problems]]:
        _assert_png_not_blank(out / name)
    # synthetic data is cached by spec and regenerates identically
    cached = prepare_problem(PROBLEMS["tiny-sequential"], out / "data")
    assert cached["cached"] is True
    fresh = prepare_problem(PROBLEMS["tiny-sequential"], tmp_path / "other", log=lambda *a: None)
    assert fresh["cached"] is False and Path(fresh["path"]).read_bytes() == Path(cached["path"]).read_bytes()
    meta = json.loads((out / "suite-tiny.json").read_text())
    assert meta["elapsed_s"] > 0 and meta["settings"]["loss"] == "trivial"
    # the reports rebuild from the JSONL alone
    (out / "report.md").unlink()
    assert run_suite("tiny", out, report_only=True, benchmarks_md=False, log=lambda *a: None) == 0
    assert (out / "report.md").read_text() == text


@pytest.mark.parametrize("gamma, one_cluster", [(100, True), (10, False)])
def test_stba_that_draws_one_cluster_is_labelled_lm(ladybug_subset, tmp_path, gamma, one_cluster):
    """An STBA run with Γ ≥ the 49 cameras is LM and is named so in every table and profile."""
    from sbax.bench.suite import ONE_CLUSTER_LABEL, _one_cluster
    from sbax.cli import main

    out = tmp_path / "r.json"
    assert main(["solve", str(ladybug_subset), "--method", "stba", "--max-cluster-size", str(gamma), "--max-iterations",
                 "3", "--verbose", "0", "--report-json", str(out)]) == 0
    assert _one_cluster(json.loads(out.read_text())) == one_cluster
    lm_report = {"iterations": [{"num_clusters": None}, {"num_clusters": None}]}
    assert not _one_cluster(lm_report), "LM itself has no clusterings"
    assert ONE_CLUSTER_LABEL.startswith("lm")


def test_report_quality_ratios_and_speedups():
    """The final / reference table (with its median row) and the target-vs-fastest-peer speed-up table."""
    recs = [
        _rec("p", "lm", rows=((100.0, 0.5, 0.5), (10.0, 4.0, 3.5))),
        _rec("p", "ddlm", rows=((100.0, 0.5, 0.5), (10.2, 1.0, 0.5))),
        _rec("p", "peer", rows=((100.0, 0.5, 0.5), (10.0, 2.0, 1.5))),
    ]
    meta = {"suite": "t", "problems": ["p"], "started": "2026-01-01T00:00:00", "elapsed_s": 1.0,
            "command": "sbax bench", "quality_reference": "lm", "speedups": [["ddlm", ["lm", "peer"]]]}
    text = report.render_report(recs, meta, [])
    quality = text.split("## Final cost / `lm`'s final cost")[1].split("##")[0]
    row = next(line for line in quality.splitlines() if line.startswith("| p |"))
    assert row.split("|")[1:4] == [" p ", " 1 ", " 1.02 "]
    assert "| median | 1 | 1.02 |" in quality
    speed = text.split("## `ddlm` against the fastest of `lm`, `peer`")[1].split("##")[0]
    # F* = 10 (lm and peer): ddlm reaches τ = 0.01 (10.2 ≤ 10 + 0.9) at 1 s, peer at 2 s; τ = 0.001 never
    assert "| p | τ = 0.01 | 1 | `peer` | 2 | 2× |" in speed
    assert "| p | τ = 0.001 | ∞ | `peer` | 2 | – |" in speed
    fstar = text.split("## Final cost / F*")[1].split("##")[0]
    assert "1.02" in fstar
