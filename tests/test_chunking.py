"""The one chunking rule (sbax.chunking) and that the kernels take their thread count from the
options, not from torch's global count."""

from __future__ import annotations

import torch

from sbax.chunking import MIN_PARALLEL_POINTS, MIN_PARALLEL_RESIDUALS, num_chunks, threads_for


def test_the_rule():
    assert num_chunks(MIN_PARALLEL_POINTS - 1, 8, parallel_from=MIN_PARALLEL_POINTS) == 1
    assert num_chunks(MIN_PARALLEL_POINTS, 8, parallel_from=MIN_PARALLEL_POINTS) == 8
    assert num_chunks(MIN_PARALLEL_POINTS, 8, parallel_from=MIN_PARALLEL_POINTS, per_thread=4) == 32
    assert num_chunks(3, 2, parallel_from=0, per_thread=4) == 3  # never more chunks than items
    assert num_chunks(10, 1, parallel_from=0, per_thread=4) == 4
    assert threads_for(MIN_PARALLEL_RESIDUALS - 1, 4) == 1 and threads_for(MIN_PARALLEL_RESIDUALS, 4) == 4
    assert threads_for(10**7, 4, num_workers=2) == 1


def test_the_compiled_jt_chunks_by_the_given_threads_not_torch(monkeypatch):
    from sbax import evaluator
    from sbax.kernels import products

    seen = []
    original = products.scatter_jt
    monkeypatch.setattr(products, "scatter_jt", lambda *a: (seen.append(a[-1]), original(*a))[1])
    q = 3 * evaluator.COMPILED_MIN_ROWS
    g = torch.Generator().manual_seed(0)
    J, y = torch.randn(q, 2, 3, generator=g, dtype=torch.float64), torch.randn(q, 2, generator=g, dtype=torch.float64)
    idx = torch.randint(0, 50, (q,), generator=g)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        outs = []
        for threads in (1, 3):
            out = torch.zeros(50, 3, dtype=torch.float64)
            evaluator.scatter_jt_into(out, idx, J, y, False, num_threads=threads)
            outs.append(out)
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 3]
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-12, atol=1e-12)
    # at least COMPILED_MIN_ROWS rows a chunk: a smaller call sums in one order whatever the threads
    seen.clear()
    few = 2 * evaluator.COMPILED_MIN_ROWS - 1
    evaluator.scatter_jt_into(torch.zeros(50, 3, dtype=torch.float64), idx[:few], J[:few], y[:few], False, num_threads=3)
    assert seen == [1]


def test_rows_dot_compiled_is_the_reference_sum_whatever_the_threads(monkeypatch):
    import math

    import numba

    from sbax import evaluator

    g = torch.Generator().manual_seed(4)
    q = 5 * evaluator.ROWS_CHUNK + 123  # several fixed chunks and a partial one
    a, b = torch.randn(q, 2, generator=g, dtype=torch.float64), torch.randn(q, 2, generator=g, dtype=torch.float64)
    exact = math.fsum((a * b).reshape(-1).tolist())
    sums = []
    before = numba.get_num_threads()
    try:
        for threads in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            numba.set_num_threads(threads)
            sums.append(float(evaluator.rows_dot(a, b)))
    finally:
        numba.set_num_threads(before)
    assert sums[0] == sums[1]  # fixed chunks: the same bits on any number of threads
    assert abs(sums[0] - exact) <= 1e-12 * (a.abs() * b.abs()).sum().item()
    monkeypatch.setattr(evaluator, "COMPILED_MIN_ROWS", 10 * q)  # the torch reference
    reference = float(evaluator.rows_dot(a, b))
    assert abs(sums[0] - reference) <= 1e-12 * (a.abs() * b.abs()).sum().item()
    monkeypatch.undo()
    a[q // 2, 1] = float("nan")  # a residual that is not finite makes the cost not finite
    assert math.isnan(float(evaluator.rows_dot(a, b)))
    f32 = evaluator.rows_dot(a[:q // 3].float(), b[:q // 3].float())
    assert f32.dtype == torch.float32 and math.isclose(float(f32), math.fsum((a[:q // 3] * b[:q // 3]).reshape(-1).tolist()),
                                                     rel_tol=1e-5)
