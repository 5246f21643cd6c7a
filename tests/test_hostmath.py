"""sbax.hostmath: the host reductions of small CPU tensors agree with torch's and decline the rest."""

import math

import pytest
import torch

from sbax.hostmath import FEW, SMALL, all_finite, floats, host, max_abs, sum_of_products


@pytest.mark.parametrize("shape", [(1, 2), (4, 4), (3,), (2, 2, 2), (40, 9), (SMALL // 2, 2)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sum_of_products_and_max_abs_equal_torch(shape, dtype):
    g = torch.Generator().manual_seed(sum(shape))
    a = torch.randn(shape, generator=g, dtype=torch.float64).to(dtype)
    b = torch.randn(shape, generator=g, dtype=torch.float64).to(dtype)
    exact = float((a.double() * b.double()).sum())
    tol = 1e-13 if dtype == torch.float64 else 1e-5
    assert sum_of_products(a, b) == pytest.approx(exact, rel=tol, abs=tol * a.numel())
    assert sum_of_products(a, a) == pytest.approx(float((a.double() ** 2).sum()), rel=tol)
    assert max_abs(a) == float(a.abs().max())
    assert all_finite(a) is True


def test_few_entries_are_python_floats_in_row_major_order():
    t = torch.arange(6, dtype=torch.float64).reshape(3, 2)
    assert floats(t) == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    assert floats(t.T) == [0.0, 2.0, 4.0, 1.0, 3.0, 5.0]  # a transposed view read as its own order
    assert floats(torch.zeros(FEW + 1, dtype=torch.float64)) is None
    assert host(torch.zeros(FEW + 1, dtype=torch.float64)).shape == (FEW + 1,)


def test_other_tensors_are_declined():
    """Too large, requiring grad, integer, or different shapes or dtypes: None (the caller's torch path)."""
    big = torch.zeros(SMALL + 1, dtype=torch.float64)
    assert host(big) is None and sum_of_products(big, big) is None and max_abs(big) is None and all_finite(big) is None
    leaf = torch.ones(2, dtype=torch.float64, requires_grad=True)
    assert floats(leaf) is None and host(leaf) is None and sum_of_products(leaf, leaf) is None
    ints = torch.ones(2, dtype=torch.int64)
    assert floats(ints) is None and all_finite(ints) is None
    a = torch.ones(2, 2, dtype=torch.float64)
    assert sum_of_products(a, a.reshape(4)) is None
    assert sum_of_products(a, a.float()) is None
    assert max_abs(torch.zeros(0, 3, dtype=torch.float64)) is None


@pytest.mark.parametrize("n", [2, FEW, 100])
def test_non_finite_entries_propagate(n):
    for bad in (math.nan, math.inf, -math.inf):
        v = torch.ones(n, dtype=torch.float64)
        v[n // 2] = bad
        assert all_finite(v) is False
        assert not math.isfinite(sum_of_products(v, v))
