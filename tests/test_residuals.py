"""AutodiffResidual's one-pass path for small inputs against its pass per residual dimension (to a few ulp)."""

from __future__ import annotations

import torch

from sbax.residuals import AutodiffResidual


def _per_dimension(f: AutodiffResidual) -> AutodiffResidual:
    g = AutodiffResidual(f.fn, residual_dim=f.residual_dim, argument_dims=f.argument_dims)
    g._replicate = False  # never stacked: one backward pass per residual dimension
    return g


def test_one_backward_pass_gives_every_jacobian_block():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    y = torch.randn(40, 2, generator=gen, dtype=torch.float64)
    data = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    f = AutodiffResidual(lambda a, b, d: torch.cat([a[:, :2] * b - d[:, :2], (a * a).sum(1, keepdim=True) * b[:, :1] - d[:, 2:]], 1),
                         residual_dim=3, argument_dims=(3, 2))
    r, J = f.evaluate([x, y], data, jacobians=True)
    assert f._replicate is True
    r_ref, J_ref = _per_dimension(f).evaluate([x, y], data, jacobians=True)
    # a few units in the last place: the stacked rows may take another of torch's kernels on another CPU
    torch.testing.assert_close(r, r_ref, rtol=1e-15, atol=0)
    for a, b in zip(J, J_ref):
        assert a.shape == b.shape and a.is_contiguous()
        torch.testing.assert_close(a, b, rtol=1e-15, atol=0)


def test_a_function_holding_per_row_tensors_falls_back():
    target = torch.arange(10.0, dtype=torch.float64).reshape(5, 2)
    f = AutodiffResidual(lambda a: a * a - target, residual_dim=2, argument_dims=(2,))
    x = torch.ones(5, 2, dtype=torch.float64)
    r, (J,) = f.evaluate([x], None, jacobians=True)
    assert f._replicate is False
    torch.testing.assert_close(r, x * x - target)
    torch.testing.assert_close(J, 2 * torch.eye(2, dtype=torch.float64).expand(5, 2, 2))


def test_an_unused_argument_has_zero_blocks():
    f = AutodiffResidual(lambda a, b: torch.cat([a, 2 * a], 1), residual_dim=2, argument_dims=(1, 1))
    _, (ja, jb) = f.evaluate([torch.ones(3, 1, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64)], None, jacobians=True)
    torch.testing.assert_close(ja[:, :, 0], torch.tensor([[1.0, 2.0]] * 3, dtype=torch.float64))
    assert torch.equal(jb, torch.zeros(3, 2, 1, dtype=torch.float64))


def test_a_small_autodiff_solve_does_not_import_sympy():
    """Seeding the replicated backward pass with ``grad_outputs`` makes torch import torch.fx's
    symbolic shapes (and sympy): ~0.8 s on a solve's first call. The scalar pass does not."""
    import subprocess
    import sys

    code = (
        "import sys, torch, sbax\n"
        "p = sbax.Problem()\n"
        "p.add_variable('x', torch.tensor([[-1.2, 1.0]], dtype=torch.float64))\n"
        "p.add_residuals(lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], 1), [('x', [0])])\n"
        "_, s = sbax.solve(p)\n"
        "assert s.final_cost < 1e-12, s.final_cost\n"
        "print('sympy' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_engine_call_gives_autograd_grads():
    """_grad_of_scalar (the autograd engine called as ``torch.autograd.grad`` calls it) gives
    ``grad``'s numbers bit for bit, and None for an input the output does not reach."""
    from sbax.residuals import _grad_of_scalar

    gen = torch.Generator().manual_seed(3)
    a = torch.randn(6, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    unused = torch.randn(4, dtype=torch.float64, requires_grad=True)

    def out():
        return (torch.sin(a) * b[:, :2]).sum() + (b ** 3).sum()

    got = _grad_of_scalar(out(), [a, b, unused])
    want = torch.autograd.grad(out(), [a, b, unused], allow_unused=True)
    assert got[2] is None and want[2] is None
    for g, w in zip(got[:2], want[:2]):
        assert torch.equal(g, w)


def test_the_seeded_backward_pass_equals_the_picked_sum(monkeypatch):
    """The replicated pass seeds the autograd engine with the one-hot gradient of the stacked
    residuals (no graph nodes for a picked sum): the same blocks, bit for bit, as the picked sum's
    backward pass (both run the same backward kernels on the same tensors), for two shapes in a row
    (the cached seed is rebuilt) and an argument the residuals do not use."""
    import sbax.residuals as residuals

    gen = torch.Generator().manual_seed(5)
    f = AutodiffResidual(lambda a, b, d: torch.stack([torch.sin(a[:, 0]) * d[:, 0], a[:, 1] ** 2 - a[:, 0] * d[:, 1], torch.atan2(a[:, 2], d[:, 1])], 1),
                         residual_dim=3, argument_dims=(3, 2))
    for q in (7, 2):
        x = torch.randn(q, 3, generator=gen, dtype=torch.float64)
        y = torch.randn(q, 2, generator=gen, dtype=torch.float64)
        data = torch.randn(q, 2, generator=gen, dtype=torch.float64)
        r, J = f.evaluate([x, y], data, jacobians=True)
        assert f._seed_cache is not None and f._seed_cache.shape == (3 * q, 3)
        with monkeypatch.context() as m:
            m.setattr(residuals, "_engine_backward", lambda *a: None)  # the picked sum through autograd.grad
            r_sum, J_sum = f.evaluate([x, y], data, jacobians=True)
        assert torch.equal(r, r_sum)
        assert torch.equal(J[1], torch.zeros(q, 3, 2, dtype=torch.float64))
        for a, b in zip(J, J_sum):
            assert a.shape == b.shape and torch.equal(a, b)
        seed = f._seed_cache.view(3, q, 3)
        assert torch.equal(seed.sum((0, 1)), torch.full((3,), float(q), dtype=torch.float64))
        assert all(bool((seed[k, :, k] == 1).all()) for k in range(3)) and float(seed.sum()) == 3 * q
