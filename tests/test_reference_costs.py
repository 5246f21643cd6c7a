"""The same cost at every iteration as before the method-plan refactor (issue 19).

The reference values in ``tests/data/reference_costs_ladybug49.json`` were produced by running
``PYTHONPATH=src python tests/data/make_reference_costs.py`` at commit decc1a0, the code before the
refactor; they are never edited by hand. Each run goes through the command line, whose flags are
the stable contract. Tolerance: rtol 1e-7. The refactor changes no arithmetic, but rounding does
move these costs more than one would guess: reading the diagonal blocks of S from their other
half (the same values to the last bit or two) moved Dog-leg's iteration-1 cost by 5e-10, and
another CPU's BLAS kernels (CHOLMOD's supernodes, torch's small products) round differently
again. A different step or a lost term moves them by far more than 1e-7.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sbax.cli import main
from tests.conftest import DATA

RTOL = 1e-7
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
        assert got == pytest.approx(want, rel=RTOL), f"{method}, iteration {iteration}"
