"""Robust losses: derivatives, and the Triggs-corrected gradient equals the robust cost's gradient."""

from __future__ import annotations

import pytest
import torch

from sbax.ba import BundleAdjustmentOptions, problem_from_scene
from sbax.evaluator import Evaluator
from sbax.io.bal import read_bal
from sbax.losses import CauchyLoss, HuberLoss, SoftLOneLoss, TrivialLoss, TukeyLoss, parse_loss

LOSSES = [TrivialLoss(), HuberLoss(2.0), CauchyLoss(1.5), SoftLOneLoss(0.7), TukeyLoss(3.0)]


@pytest.mark.parametrize("loss", LOSSES, ids=str)
def test_derivatives_by_autograd(loss):
    s = torch.linspace(0.01, 20.0, 97, dtype=torch.float64, requires_grad=True)
    rho, rho1, rho2 = loss.evaluate(s)
    (g,) = torch.autograd.grad(rho.sum(), s, create_graph=True)
    h = torch.autograd.grad(g.sum(), s)[0] if g.requires_grad else torch.zeros_like(s)
    assert torch.allclose(rho1, g, rtol=1e-12, atol=1e-12)
    assert torch.allclose(rho2, h, rtol=1e-10, atol=1e-12)


def test_parse_loss():
    assert str(parse_loss("huber:2")) == "huber:2"
    assert parse_loss("trivial").is_trivial
    with pytest.raises(ValueError, match="unknown loss"):
        parse_loss("l7:2")
    with pytest.raises(ValueError, match="> 0"):
        parse_loss("cauchy:-1")


@pytest.mark.parametrize("loss", LOSSES, ids=str)
def test_corrected_gradient_is_the_robust_gradient(ladybug_subset, loss):
    scene = read_bal(ladybug_subset)
    problem = problem_from_scene(scene, BundleAdjustmentOptions(loss=loss))
    ev = Evaluator(problem)
    values = problem.values()
    g = ev.linearize(values).gradient
    leaves = {k: v.clone().requires_grad_(True) for k, v in values.items()}
    rg = problem.residual_groups[0]
    r = rg.function.residual([leaves[a][i] for a, i in zip(rg.arguments, rg.indices)], rg.data)
    cost = 0.5 * loss.evaluate((r * r).sum(1))[0].sum()
    grads = torch.autograd.grad(cost, [leaves[k] for k in values])
    for (k, _), ref in zip(values.items(), grads):
        assert torch.allclose(g[k], ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max())), k
    assert float(ev.cost(values)) == pytest.approx(float(cost.detach()), rel=1e-12)
