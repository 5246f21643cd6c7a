"""The Ceres benchmark peer: build the driver and check it against Ceres's known numbers."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from sbax.bench.ceres import CERES_HEADER, build_ceres_driver, run_ceres

LADYBUG = Path("/work/shared/data/bal/ladybug/problem-49-7776-pre.txt")
SUBSET = Path("/work/shared/data/bal/subsets/bal-ladybug-problem-49-7776-pre-shrink-1800.txt")

pytestmark = [
    pytest.mark.ceres,
    pytest.mark.skipif(
        shutil.which("cmake") is None or not CERES_HEADER.is_file(), reason="needs cmake and libceres-dev"
    ),
]


def _need(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"data not present: {path}")
    return path


@pytest.fixture(scope="module")
def driver() -> Path:
    return build_ceres_driver()


def test_subset_sparse_schur_five_iterations(driver):
    r = run_ceres(_need(SUBSET), linear_solver="sparse_schur", max_iterations=5)
    assert r["solver"] == "ceres" and r["ceres_version"].startswith("2.")
    assert r["linear_solver"] == "sparse_schur" and r["preconditioner"] is None
    assert r["trust_region"] == "levenberg_marquardt" and r["loss"] == "trivial" and r["threads"] == 2
    for key in ("num_cameras", "num_points", "num_observations"):
        assert isinstance(r[key], int) and r[key] > 0
    for key in ("total_time_s", "minimizer_time_s", "linear_solver_time_s", "jacobian_evaluation_time_s",
                "residual_evaluation_time_s", "preprocessor_time_s", "wall_time_s", "peak_rss_mb"):  # fmt: skip
        assert r[key] >= 0.0, key
    assert r["peak_rss_mb"] > 1.0 and r["wait4_maxrss_mb"] >= r["peak_rss_mb"] * 0.9
    assert isinstance(r["termination_type"], str) and isinstance(r["message"], str)
    assert "Solver Summary" in r["full_report"]
    its = r["iterations"]
    assert r["num_iterations"] == r["num_successful_steps"] + r["num_unsuccessful_steps"] == len(its)
    assert len(its) <= 6 and [it["iteration"] for it in its] == list(range(len(its)))  # iteration 0 included
    assert its[0]["cost"] == pytest.approx(r["initial_cost"], rel=1e-12)
    assert r["final_cost"] < r["initial_cost"]
    fields = {"iteration", "cost", "cost_change", "gradient_max_norm", "step_norm", "relative_decrease",
              "trust_region_radius", "linear_solver_iterations", "iteration_time_in_seconds",
              "cumulative_time_in_seconds", "time_s", "step_is_successful"}  # fmt: skip
    assert all(fields <= set(it) for it in its)
    accepted = [it["cost"] for it in its if it["step_is_successful"]]
    assert all(b <= a for a, b in zip(accepted, accepted[1:]))
    assert all(b["time_s"] >= a["time_s"] for a, b in zip(its, its[1:]))


def test_initial_cost_matches_ceres(driver):
    r = run_ceres(_need(LADYBUG), linear_solver="sparse_schur", max_iterations=0)
    assert (r["num_cameras"], r["num_points"], r["num_observations"]) == (49, 7776, 31843)
    assert r["initial_cost"] == pytest.approx(8.509124607e05, rel=1e-9)  # sbax's figure, to its printed precision


@pytest.mark.slow
def test_ladybug49_converges_like_ceres(driver):
    r = run_ceres(_need(LADYBUG), linear_solver="sparse_schur", timeout_s=120)
    assert r["termination_type"] == "CONVERGENCE"
    assert r["final_cost"] <= 1.334431840e04 * (1 + 1e-6)
    assert 25 <= r["num_iterations"] <= 40  # Ceres 2.1: 32 (iterations 0..31)


def test_truncated_bal_exits_2_with_one_line(driver, tmp_path):
    lines = _need(SUBSET).read_text().splitlines()
    bad = tmp_path / "truncated.txt"
    bad.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    proc = subprocess.run([str(driver), "--input", str(bad)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "truncated" in proc.stderr
    assert proc.stdout == ""


def test_bad_flag_exits_2(driver):
    proc = subprocess.run([str(driver), "--input", str(SUBSET), "--linear-solver", "qr"], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
