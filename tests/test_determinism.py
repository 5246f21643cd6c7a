"""Determinism: the same seed on the CPU gives the same result bit for bit (LM and STBA), in one
process and across processes; another STBA seed draws other clusterings."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from sbax.ba import problem_from_scene
from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
from sbax.io.bal import read_bal
from sbax.minimizers import TrustRegionOptions
from sbax.solver import SolverOptions, solve
from tests.conftest import LADYBUG_SUBSET, require

TR = TrustRegionOptions(max_num_iterations=8, function_tolerance=1e-14)
CONFIGS = {
    "lm": SolverOptions(trust_region=TR),
    "stba": SolverOptions(method="stba", seed=5, trust_region=TR,
                          clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=10))),
}


def _run(options):
    scene = read_bal(require(LADYBUG_SUBSET))
    values, summary = solve(problem_from_scene(scene), options)
    return values, summary


@pytest.mark.parametrize("name", list(CONFIGS))
def test_same_seed_same_bits(name):
    v1, s1 = _run(CONFIGS[name])
    v2, s2 = _run(CONFIGS[name])
    assert s1.num_iterations == s2.num_iterations >= 5
    assert [it.cost for it in s1.iterations] == [it.cost for it in s2.iterations]
    assert [it.num_clusters for it in s1.iterations] == [it.num_clusters for it in s2.iterations]
    for n in v1:
        assert torch.equal(v1[n], v2[n]), n


def test_another_stba_seed_draws_other_clusterings():
    from dataclasses import replace

    base = CONFIGS["stba"]
    _, s1 = _run(base)
    _, s2 = _run(replace(base, seed=6))
    assert [it.cost for it in s1.iterations[1:]] != [it.cost for it in s2.iterations[1:]]


def test_same_seed_same_bits_across_processes(tmp_path):
    path = require(LADYBUG_SUBSET)
    finals = []
    for k in range(2):
        report = tmp_path / f"r{k}.json"
        out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(path), "--method", "stba",
                              "--max-cluster-size", "10", "--seed", "5", "--max-iterations", "4", "--verbose", "0",
                              "--report-json", str(report),
                              "--output", str(tmp_path / f"out{k}.txt")], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        finals.append(json.loads(report.read_text())["final_cost"])
    assert finals[0] == finals[1]
    assert (tmp_path / "out0.txt").read_bytes() == (tmp_path / "out1.txt").read_bytes()
