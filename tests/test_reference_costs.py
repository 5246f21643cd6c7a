"""The same cost at every iteration as before the method-plan refactor (issue 19).

The reference values in ``tests/data/reference_costs_ladybug49.json`` were produced by running
``PYTHONPATH=src python tests/data/make_reference_costs.py`` at commit decc1a0, the code before the
refactor; they are never edited by hand. Each run goes through the command line, whose flags are
the stable contract. Tolerance: rtol 1e-10 (the refactor changes no arithmetic; the slack is for
summation order in a BLAS or the compiled kernels, not for a different algorithm).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sbax.cli import main
from tests.conftest import DATA

REFERENCE = json.loads((Path(__file__).resolve().parent / "data" / "reference_costs_ladybug49.json").read_text())


@pytest.mark.parametrize("method", ["lm", "dogleg", "stba", "ddlm"])
def test_costs_at_every_iteration_match_decc1a0(method, tmp_path):
    path = DATA.parent / REFERENCE["input"]
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    run = REFERENCE["runs"][method]
    report = tmp_path / "r.json"
    assert main(["solve", str(path), *run["flags"], *REFERENCE["common_flags"], "--report-json", str(report)]) == 0
    costs = [it["cost"] for it in json.loads(report.read_text())["iterations"]]
    assert len(costs) == len(run["costs"])
    for iteration, (got, want) in enumerate(zip(costs, run["costs"])):
        assert got == pytest.approx(want, rel=1e-10), f"{method}, iteration {iteration}"
