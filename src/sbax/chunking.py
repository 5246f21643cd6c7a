"""How many chunks a parallel call splits its work into, and how many threads a solve runs on.

One rule for every site. A call on ``n`` items given ``T`` threads runs as

    one chunk            when n < parallel_from (the call's own size, below which one thread wins),
    min(n, k · T) chunks otherwise (k per thread: 1 where the items cost alike, 4 where they do
                         not, so that a thread that drew cheap chunks takes another).

``T`` is the solve's thread option (:attr:`sbax.options.ExecutionOptions.num_threads`, ``--threads``),
passed down to the component; it is never read back from torch's global count. A chunk count
fixes the order of a floating-point sum (each chunk sums into its own part, the parts are added in
order), so the same options give the same bits whatever the process's thread count is.

Why a size below which one thread is used: a parallel region costs a wake-up and a join of every
thread per call, measured at several milliseconds on a busy 2-core machine, while a call on a few
numbers costs microseconds:

- a solve (:data:`MIN_PARALLEL_RESIDUALS`): a batched 2 × 2 Cholesky took 1.9 µs on one thread, 7 ms
  on two; such problems have nothing to share out;
- a ddlm sub-problem, and ddlm's passes over the whole problem (:data:`MIN_PARALLEL_DDLM_RESIDUALS`):
  many small operations (a PCG iteration, a Jacobian product of a block), so the joins cost more
  than the work they split. On 2 busy cores, 6 epochs with 17 clusters: Ladybug-49 (31843 residuals) 3.3 s on two threads before
  and after; the synthetic community-300 scene (a 51k-residual separator chunk) 24.4 s on two
  threads for that chunk, 7.0 s on one. The blocks of a 3M-observation scene (16 of about 190k
  residuals) still use every thread. Several sub-problems at once (``--workers``) run on one
  thread each;
- the compiled J x / Jᵀy kernels (:data:`sbax.evaluator.COMPILED_MIN_ROWS` rows): a numba
  launch cost 7–15 ms on a busy 2-core machine, ~70 % of a 2-parameter Rosenbrock solve, where
  torch's einsum + index_add_ take a few microseconds;
- the Schur kernels over points or virtual points (:data:`MIN_PARALLEL_POINTS`) and the implicit
  Schur product of PCG (:data:`MIN_PARALLEL_PCG_POINTS`): each chunk sums into its own copy of
  the output, which a few hundred points do not pay for.

Work with no floating-point sum to order may split otherwise: the camera graph's covisibility
counts (:mod:`sbax.clustering.graph`) are integers, cut into a fixed 256 ranges of cameras.
"""

from __future__ import annotations

MIN_PARALLEL_RESIDUALS = 4096  # a solve, by the problem's residuals
MIN_PARALLEL_DDLM_RESIDUALS = 1 << 17  # a ddlm sub-problem or pass over the whole problem, by residuals
MIN_PARALLEL_POINTS = 1001  # the Schur eliminations, by (virtual) points: parallel above 1000
MIN_PARALLEL_PCG_POINTS = 2001  # the implicit Schur product of PCG, by points: parallel above 2000


def num_chunks(num_items: int, num_threads: int, *, parallel_from: int, per_thread: int = 1) -> int:
    """The chunks of a call on ``num_items`` items given ``num_threads`` threads (the module's rule).

    >>> num_chunks(500, 4, parallel_from=1001), num_chunks(5000, 4, parallel_from=1001, per_thread=4)
    (1, 16)
    """
    if num_items < parallel_from:
        return 1
    return max(1, min(num_items, max(1, num_threads) * per_thread))


def threads_for(num_residuals: int, num_threads: int, *, parallel_from: int = MIN_PARALLEL_RESIDUALS,
                num_workers: int = 1) -> int:
    """The threads a solve of ``num_residuals`` residuals runs on, given ``num_threads``: the
    module's rule with one chunk per thread; one thread each when ``num_workers`` solves run at once."""
    if num_workers > 1:
        return 1
    return num_chunks(num_residuals, num_threads, parallel_from=parallel_from)
