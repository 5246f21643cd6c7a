"""One callback rule for the three loops (trust region, domain decomposition, first order):
every callback sees every record, iteration 0 included; a False from any of them ends the solve
with USER_SUCCESS after that record."""

from __future__ import annotations

import pytest

from sbax.ba import problem_from_scene
from sbax.decomposition import DecompositionOptions
from sbax.io.bal import read_bal
from sbax.linear_solvers import LinearSolverOptions
from sbax.minimizers import TrustRegionOptions
from sbax.solver import ExecutionOptions, SolverOptions, solve
from sbax.summary import STOPPED_BY_CALLBACK, TerminationType

ONE_THREAD = ExecutionOptions(num_threads=1)
OPTIONS = {
    "lm": SolverOptions(linear_solver=LinearSolverOptions(type="iterative-schur"), execution=ONE_THREAD,
                        trust_region=TrustRegionOptions(max_num_iterations=5)),
    "ddlm": SolverOptions(method="ddlm", decomposition=DecompositionOptions(num_clusters=5, max_num_epochs=5),
                          execution=ONE_THREAD),
    "sgd": SolverOptions(method="sgd", trust_region=TrustRegionOptions(max_num_iterations=5), execution=ONE_THREAD),
}


@pytest.fixture(scope="module")
def scene(request):
    from tests.conftest import LADYBUG_SUBSET, require

    return read_bal(require(LADYBUG_SUBSET))


@pytest.mark.parametrize("method", list(OPTIONS))
@pytest.mark.parametrize("stop_at", [0, 1])
def test_every_callback_sees_the_record_that_stops_the_solve(scene, method, stop_at):
    first, second = [], []

    def stopper(record):
        first.append(record.iteration)
        return record.iteration < stop_at

    _, summary = solve(problem_from_scene(scene), OPTIONS[method],
                       callbacks=[stopper, lambda r: second.append(r.iteration)])
    assert first == second == list(range(stop_at + 1))
    assert summary.termination_type == TerminationType.USER_SUCCESS and summary.message == STOPPED_BY_CALLBACK
    assert [it.iteration for it in summary.iterations] == list(range(stop_at + 1))
