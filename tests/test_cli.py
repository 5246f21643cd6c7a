"""The command line contract (DESIGN.md): solve, report JSON, outputs, demo, synth/perturb, check-jacobians."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys

import pytest

from sbax.io.bal import read_bal
from tests.conftest import DATA

REPORT_KEYS = {"initial_cost", "final_cost", "termination_type", "message", "num_iterations", "total_time_s",
               "num_cameras", "num_points", "num_observations", "iterations"}


def sbax(*args):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *map(str, args)], capture_output=True, text=True)


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_solve_writes_report_output_and_csv(ladybug_subset, tmp_path):
    src = tmp_path / "in.txt"
    shutil.copy(ladybug_subset, src)
    before = _sha(src)
    out = sbax("solve", src, "--max-iterations", 5, "--output", tmp_path / "out.txt", "--report-json",
               tmp_path / "r.json", "--log-csv", tmp_path / "log.csv")
    assert out.returncode == 0, out.stderr
    assert "iter      cost" in out.stdout and "Solver Summary" in out.stdout
    assert _sha(src) == before, "the input must never be overwritten"
    report = json.loads((tmp_path / "r.json").read_text())
    assert REPORT_KEYS <= set(report)
    assert report["num_cameras"] == 49 and report["num_observations"] == 10863
    assert report["iterations"][0]["iteration"] == 0
    times = [it["time_s"] for it in report["iterations"]]
    assert times == sorted(times)
    assert report["final_cost"] < report["initial_cost"]
    refined = read_bal(tmp_path / "out.txt")
    assert refined.num_points == 1800
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    assert len(rows) == len(report["iterations"])
    # The refined file's cost is the reported final cost.
    info = json.loads(sbax("info", tmp_path / "out.txt", "--json").stdout)
    assert info["initial_cost"] == pytest.approx(report["final_cost"], rel=1e-12)


def test_solve_colmap_writes_colmap(tmp_path):
    folder = DATA / "colmap" / "crane_mast_8imgs"
    if not folder.exists():
        pytest.skip("data not present")
    out = sbax("solve", folder, "--max-iterations", 3, "--output", tmp_path / "refined", "--verbose", 0,
               "--report-json", tmp_path / "r.json")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "refined" / "images.txt").exists()
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["final_cost"] <= report["initial_cost"]


@pytest.mark.parametrize("args, words", [
    (["--linear-solver", "qr"], "invalid choice"),
    (["--loss", "l9:1"], "unknown loss"),
    (["--device", "cuda:7"], "CUDA"),
    (["--jacobian-dtype", "float16"], "invalid choice"),
    (["--dtype", "float32", "--jacobian-dtype", "float64"], "wider than the parameters"),
])
def test_bad_options_exit_2(ladybug_subset, args, words):
    if args[0] == "--device":
        import torch

        if torch.cuda.is_available():
            pytest.skip("this machine has CUDA")
    out = sbax("solve", ladybug_subset, *args)
    assert out.returncode == 2 and words in out.stderr and "Traceback" not in out.stderr


def test_check_jacobians(ladybug_subset):
    out = sbax("check-jacobians", ladybug_subset, "--max-residuals", 300)
    assert out.returncode == 0 and "OK" in out.stdout


def test_synth_perturb_solve_round(tmp_path):
    out = sbax("synth", "--kind", "sequential", "--cameras", 20, "--points", 2000, "--output", tmp_path / "s.txt")
    assert out.returncode == 0, out.stderr
    out = sbax("perturb", tmp_path / "s.txt", "--point-sigma", 0.02, "--camera-sigma", 0.02, "--seed", 1, "--output",
               tmp_path / "p.txt")
    assert out.returncode == 0, out.stderr
    a, b = read_bal(tmp_path / "s.txt"), read_bal(tmp_path / "p.txt")
    assert (a.points != b.points).any() and (a.observations == b.observations).all()
    assert sbax("perturb", tmp_path / "s.txt", "--point-sigma", 0.1, "--camera-sigma", 0.1, "--output",
                tmp_path / "s.txt").returncode == 2


def test_demo_runs_and_solves(tmp_path):
    out = sbax("demo", "--cameras", 30, "--points", 3000, "--report-json", tmp_path / "d.json")
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "d.json").read_text())
    assert report["termination_type"] == "CONVERGENCE"
    assert report["final_cost"] < 0.01 * report["initial_cost"]


def _choices(parser, path=()):
    """(command, option) → choices of every option of ``parser`` and its subcommands that has them."""
    import argparse

    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found |= _choices(sub, (*path, name))
        elif action.choices is not None:
            found[(" ".join(path), action.option_strings[0])] = list(action.choices)
    return found


def test_jacobian_dtype_float32_solves_and_a_bad_value_is_argparses_one_line_error(ladybug_subset, tmp_path):
    out = sbax("solve", ladybug_subset, "--jacobian-dtype", "float32", "--max-iterations", "3",
               "--report-json", tmp_path / "r.json", "--verbose", "0")
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["options_given"]["jacobian_dtype"] == "float32"
    assert report["final_cost"] < report["initial_cost"]
    out = sbax("solve", ladybug_subset, "--jacobian-dtype", "f32")
    assert out.returncode == 2 and out.stderr.splitlines() == [
        "sbax: error: solve: argument --jacobian-dtype: invalid choice: 'f32' (choose from 'float64', 'float32')"]
    # the parameters' own dtype named explicitly is the default: not in the options given (nor a checkpoint's fingerprint)
    out = sbax("solve", ladybug_subset, "--jacobian-dtype", "float64", "--max-iterations", "1",
               "--report-json", tmp_path / "r64.json", "--verbose", "0")
    assert out.returncode == 0, out.stderr
    assert "jacobian_dtype" not in json.loads((tmp_path / "r64.json").read_text())["options_given"]


def test_every_enum_backed_option_offers_exactly_its_enums_values():
    from sbax.cli import build_parser
    from sbax.clustering import ClusteringType
    from sbax.clustering.graph import EdgeWeighting
    from sbax.decomposition.descriptors import DescriptorType
    from sbax.decomposition.partition import SeparatorRule
    from sbax.enums import (
        ClusterPrecision,
        DampingRule,
        DoglegType,
        LinearSolverType,
        Method,
        OrderingType,
        PreconditionerType,
        RotationUpdate,
    )
    from sbax.execution import ExecutorType
    from sbax.linear_solvers.cluster_schur import ClusterSolveType, StepModel
    from sbax.minimizers.stba import ReclusterRule, TwoLevelFrom
    from sbax.synth import SceneKind
    from sbax.viz.scene_data import Colouring

    person_named_solvers = [t for t in LinearSolverType if t is not LinearSolverType.CLUSTER_SCHUR]
    enum_backed = {
        ("solve", "--method"): Method, ("solve", "--descriptor"): DescriptorType,
        ("solve", "--separator-rule"): SeparatorRule, ("solve", "--executor"): ExecutorType,
        ("solve", "--clustering"): ClusteringType, ("solve", "--cluster-solve"): ClusterSolveType,
        ("solve", "--edge-weighting"): EdgeWeighting, ("solve", "--recluster"): ReclusterRule,
        ("solve", "--stba-model"): StepModel, ("solve", "--two-level-from"): TwoLevelFrom,
        ("solve", "--dogleg"): DoglegType, ("solve", "--linear-solver"): person_named_solvers,
        ("solve", "--preconditioner"): PreconditionerType, ("solve", "--ordering"): OrderingType,
        ("solve", "--damping"): DampingRule, ("solve", "--rotation-update"): RotationUpdate,
        ("solve", "--stba-precision"): ClusterPrecision,
        ("check-jacobians", "--rotation-update"): RotationUpdate, ("synth", "--kind"): SceneKind,
        ("view", "--color"): Colouring, ("plot-scene", "--color"): Colouring,
    }
    no_enum = {("solve", "--sparse-library"), ("solve", "--dtype"), ("solve", "--jacobian-dtype"), ("solve", "--verbose"),
               ("warm-up", "--verbose"),
               ("convert", "--format")}
    choices = _choices(build_parser())
    assert set(choices) == set(enum_backed) | no_enum, "an option with choices is neither enum-backed nor listed as not"
    for option, enum in enum_backed.items():
        offered = choices[option]
        assert len(offered) == len(set(offered)) and set(offered) == {m.value for m in enum}, option


def test_openmp_threads_sleep_at_barriers_unless_the_user_says(monkeypatch, capsys):
    from sbax.cli import main

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert main(["--version"]) == 0
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    assert main(["--version"]) == 0
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
