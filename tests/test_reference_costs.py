"""The same cost at every iteration as before the method-plan refactor (issue 19).

The reference values in ``tests/data/reference_costs_ladybug49.json`` were produced by running
``PYTHONPATH=src python tests/data/make_reference_costs.py`` at commit decc1a0, the code before the
refactor; they are never edited by hand. Each run goes through the command line, whose flags are
the stable contract. Tolerance: rtol 1e-7. The refactor changes no arithmetic, but rounding does
move these costs more than one would guess: reading the diagonal blocks of S from their other
half (the same values to the last bit or two) moved Dog-leg's iteration-1 cost by 5e-10, and
another CPU's BLAS kernels (CHOLMOD's supernodes, torch's small products) round differently
again. A different step or a lost term moves them by far more than 1e-7.

Dog-leg amplifies such a difference by orders of magnitude per iteration on this problem (its step
switches between the Cauchy point, the Gauss–Newton step and their blend at the radius): measured on
an AMD EPYC against the Intel-made reference, 2e-12, 1.5e-9, 6.6e-7 and 3.5e-5 at iterations 1–4;
with the back-substitution's products by the compiled kernels instead of torch's einsum (bf38c21: the
same sums in another order), 2.4e-12, 1.3e-7, 1.3e-6 and 1.7e-5, although its iteration-1 cost is
the same as before to 1.5e-14. Its first two costs are held to 1e-7 and the later ones to 1e-3,
which a different step (LM's and Dog-leg's costs differ by 30 % at iteration 2) or a lost term
still fails; LM, STBA and ddlm are held to 1e-7 at every iteration.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sbax.cli import main
from tests.conftest import DATA

RTOL = 1e-7
CHAOTIC = {"dogleg": (2, 1e-3)}  # method: (iterations held to RTOL, the tolerance after them)
# Flags added to a run made before an option existed, to keep its arithmetic: STBA's cluster
# matrices became float32 by default after decc1a0 (docs/stba.md, section 6), a deliberate change of
# rounding (its costs here move by up to 2e-5), and so did its Jacobian storage where it clusters
# (docs/memory.md), so the reference run is held in float64 for both.
SINCE = {"stba": ["--stba-precision", "float64", "--jacobian-dtype", "float64"]}
REFERENCE = json.loads((Path(__file__).resolve().parent / "data" / "reference_costs_ladybug49.json").read_text())


@pytest.mark.parametrize("method", ["lm", "dogleg", "stba", "ddlm"])
def test_costs_at_every_iteration_match_decc1a0(method, tmp_path):
    path = DATA.parent / REFERENCE["input"]
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    run = REFERENCE["runs"][method]
    report = tmp_path / "r.json"
    assert main(["solve", str(path), *run["flags"], *SINCE.get(method, []), *REFERENCE["common_flags"],
                 "--report-json", str(report)]) == 0
    costs = [it["cost"] for it in json.loads(report.read_text())["iterations"]]
    assert len(costs) == len(run["costs"])
    exact, loose = CHAOTIC.get(method, (len(costs), RTOL))
    for iteration, (got, want) in enumerate(zip(costs, run["costs"])):
        assert got == pytest.approx(want, rel=RTOL if iteration < exact else loose), f"{method}, iteration {iteration}"
