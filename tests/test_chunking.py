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
