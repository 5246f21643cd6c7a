"""The memory suite's fit, table and plot from records (no runs)."""

from __future__ import annotations

import math

import pytest

from sbax.bench import memory_sweep as mem
from sbax.bench.suite import PROBLEMS, SUITES


def _records(slope_b, intercept_mb, solver, noise=0.0):
    out = []
    for k, (name, cams) in enumerate(mem.SWEEP):
        q = 1000 * cams
        peak = intercept_mb + slope_b * q / 2**20 + noise * (-1) ** k
        out.append({"problem": name, "solver": solver, "status": "ok",
                    "report": {"peak_rss_mb": peak, "num_observations": q}})
    return out


def test_fit_recovers_slope_and_intercept():
    recs = _records(400.0, 700.0, "sbax-lm-iterative-schur") + _records(800.0, 40.0, "ceres-iterative-schur")
    slope, intercept, n = mem.fit(recs, "sbax-lm-iterative-schur")
    assert n == len(mem.SWEEP) and slope == pytest.approx(400.0) and intercept == pytest.approx(700.0)
    assert mem.fit(recs, "ceres-iterative-schur")[0] == pytest.approx(800.0)
    assert math.isnan(mem.fit(recs, "sbax-stba")[0])


def test_render_and_plot(tmp_path):
    recs = _records(400.0, 700.0, "sbax-lm-iterative-schur") + _records(800.0, 40.0, "ceres-iterative-schur")
    recs.append({"problem": mem.EXTRA[0], "solver": "sbax-lm-iterative-schur", "status": "ok",
                 "report": {"peak_rss_mb": 1200.0, "num_observations": 1_267_722}})
    recs.append({"problem": mem.EXTRA[0], "solver": "ceres-iterative-schur", "status": "ok",
                 "report": {"peak_rss_mb": 1000.0, "num_observations": 1_267_722}})
    text = mem.render(recs, ["docs/bench/memory-memory.png"])
    assert "| `sbax-lm-iterative-schur` | 400 | 700 | 4 |" in text
    assert "| `ceres-iterative-schur` | 800 | 40 | 4 |" in text
    assert "1.20" in text  # 1200 / 1000 on the community scene, above the bound 1.1: no tick
    assert "1.20 ✓" not in text
    paths = mem.plot(recs, tmp_path)
    assert (tmp_path / "memory.png").stat().st_size > 1000 and paths == [str(tmp_path / "memory.png")]


def test_the_suite_is_registered():
    spec = SUITES["memory"]
    assert set(spec.solvers) == set(mem.SOLVERS)
    for name, cams in mem.SWEEP:
        assert PROBLEMS[name].synth_args == mem.problem_args(cams)


def test_process_costs_measure_real_commands(ladybug):
    import os

    from sbax.bench.suite import sbax_command

    costs = mem.process_costs(sbax_command(), ladybug, dict(os.environ), runs=1)
    by = {c["command"]: c for c in costs}
    info = by["sbax info ladybug-49"]
    assert info["ok"] and len(info["wall_s"]) == 1 and info["peak_rss_mb"] > 10  # GNU time: the test set-up installs it
    # each command's own peak, not this (large) test process's resident size inherited through fork
    assert by["python -c 'import torch'"]["peak_rss_mb"] > 3 * info["peak_rss_mb"]  # info imports no torch
    assert by["sbax --help"]["peak_rss_mb"] < info["peak_rss_mb"] + 50
    text = "\n".join(mem.render_process(costs))
    assert "| `sbax info ladybug-49` |" in text and "failed" not in text
