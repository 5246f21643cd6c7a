"""``sbax bench --suite api``: its machinery on tiny problems (the timings themselves live in the suite)."""

from __future__ import annotations

import json
import math

import pytest

from sbax.bench import api


@pytest.fixture(scope="module")
def records():
    return api.measure(["rosenbrock-2d", "rosenbrock-extended-8", "pose-graph-24"], repeats=1, threads=1)


def test_every_solver_is_timed_and_reaches_the_same_cost(records):
    assert [r["problem"] for r in records] == ["rosenbrock-2d", "rosenbrock-extended-8", "pose-graph-24"]
    for r in records:
        assert set(r["solvers"]) == {"sbax", *api.SCIPY_VARIANTS}
        for s in r["solvers"].values():
            assert s["iterations"] > 0 and s["median_s"] > 0 and s["first_call_s"] > 0 and len(s["times_s"]) == 1
        for variant in api.SCIPY_VARIANTS:
            assert math.isfinite(r[f"ratio_{variant}"]) and r[f"ratio_{variant}"] > 0
        costs = [s["final_cost"] for s in r["solvers"].values()]
        if r["problem"].startswith("rosenbrock"):
            assert max(costs) <= 1e-12, costs  # the minimum is 0 at (1, ..., 1)
        else:  # the same minimum of the pose graph; SciPy's trf stops a little above it
            assert max(costs) <= min(costs) * (1 + 1e-3), costs
    assert records[0]["solvers"]["sbax"]["linear_solver"] == "dense"
    assert records[2]["num_parameters"] == 3 * 23, "SciPy's unknowns: every pose but the fixed first one"


def test_the_residuals_of_both_solvers_agree():
    """SciPy's NumPy residuals are the sbax problem's at the start (the same problem for both)."""
    import numpy as np

    from sbax.evaluator import Evaluator

    for name in ("rosenbrock-2d", "rosenbrock-extended-6", "pose-graph-24"):
        problem, fun, x0, sparsity = api.make_problems(name)
        r_sbax = torch_cat(Evaluator(problem).residuals(problem.values()))
        np.testing.assert_allclose(fun(x0), r_sbax, rtol=1e-12, atol=1e-12)
        if sparsity is not None:  # the pattern covers the Jacobian's non-zeros (finite differences)
            eps = 1e-6
            J = np.stack([(fun(x0 + eps * e) - fun(x0 - eps * e)) / (2 * eps) for e in np.eye(x0.size)], 1)
            assert not np.any((np.abs(J) > 1e-8) & (sparsity.toarray() == 0))


def torch_cat(parts):
    import torch

    return torch.cat([p.reshape(-1) for p in parts]).numpy()


def test_run_api_writes_the_table(tmp_path):
    status = api.run_api(tmp_path / "out", benchmarks_md=False, repeats=1, problems=("rosenbrock-2d",), command="test", log=lambda *_: None)
    assert status == 0
    rec = json.loads((tmp_path / "out" / "api.jsonl").read_text().splitlines()[-1])
    assert rec["status"] == "ok" and rec["suite"] == "api" and rec["problem"] == "rosenbrock-2d"
    text = (tmp_path / "out" / "api.md").read_text()
    header = next(line for line in text.splitlines() if line.startswith("| problem"))
    assert [c.strip() for c in header.strip("|").split("|")] == api.COLUMNS
    assert "ftol 1e-08, xtol 1e-08, gtol 1e-10" in text and "SciPy x_scale=1" in text
    assert api.run_api(tmp_path / "out", benchmarks_md=False, problems=("nope",), log=lambda *_: None) == 2
    assert api.run_api(tmp_path / "out", benchmarks_md=False, report_only=True, log=lambda *_: None) == 0


def test_the_suite_is_registered():
    from sbax.bench.cli import BENCH_FILES

    assert "api.jsonl" in BENCH_FILES and "api.md" in BENCH_FILES
