"""ddlm stops like a solver: the whole problem's gradient, chunk by chunk, and its tolerance."""

from __future__ import annotations

import pytest
import torch

from sbax.ba import BundleAdjustmentOptions, RotationUpdate, problem_from_scene
from sbax.decomposition import DecompositionOptions
from sbax.evaluator import Evaluator, EvaluatorOptions
from sbax.io.bal import read_bal
from sbax.losses import parse_loss
from sbax.minimizers import TrustRegionOptions
from sbax.minimizers.trust_region import gradient_max_norm
from sbax.solver import SolverOptions, solve


@pytest.mark.parametrize("loss, rotation", [("trivial", RotationUpdate.ADDITIVE),
                                            ("cauchy:2", RotationUpdate.MANIFOLD)])
def test_chunked_gradient_is_the_linearisation_gradient(ladybug_subset, loss, rotation):
    """Evaluator.gradient (small chunks, no whole Jacobian) equals Linearization.gradient: with a
    robust loss, a manifold camera group and a camera held constant."""
    problem = problem_from_scene(read_bal(ladybug_subset), BundleAdjustmentOptions(
        loss=parse_loss(loss), rotation_update=rotation, fixed_cameras=(0,)))
    values = {n: g.values for n, g in problem.parameter_groups.items()}
    ref = Evaluator(problem).linearize(values).gradient
    got = Evaluator(problem, EvaluatorOptions(chunk_size=1000)).gradient(values)
    for name in ref:
        assert torch.allclose(got[name], ref[name], rtol=1e-10, atol=1e-10 * float(ref[name].abs().max()))
    assert float(got["cameras"][0].abs().max()) == 0.0
    assert gradient_max_norm(problem, values, got) == pytest.approx(gradient_max_norm(problem, values, ref), rel=1e-10)


def _ddlm(epochs=20, gradient_tolerance=1e-10):
    return SolverOptions(method="ddlm", trust_region=TrustRegionOptions(gradient_tolerance=gradient_tolerance),
                         decomposition=DecompositionOptions(num_clusters=3, max_num_epochs=epochs,
                                                            function_tolerance=0.0))


def test_ddlm_stops_on_the_gradient_tolerance(ladybug_subset):
    """Every epoch reports the whole problem's gradient norm; a tolerance above the norm after an
    epoch ends the solve there with CONVERGENCE, one below it runs on."""
    problem = problem_from_scene(read_bal(ladybug_subset))
    _, full = solve(problem, _ddlm(epochs=6))
    norms = [it.gradient_max_norm for it in full.iterations]
    assert all(n > 0 for n in norms) and norms[-1] < norms[0]
    tol = norms[3] * 1.0001  # reached after epoch 3 (the norms need not fall every epoch)
    first = next(i for i, n in enumerate(norms) if n <= tol)
    _, stopped = solve(problem, _ddlm(epochs=6, gradient_tolerance=tol))
    assert stopped.termination_type == "CONVERGENCE" and "Gradient tolerance" in stopped.message
    assert len(stopped.iterations) == first + 1
    assert stopped.final_cost == pytest.approx(full.iterations[first].cost, rel=1e-12)
