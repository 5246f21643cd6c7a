"""Sub-problems of a problem: some variables free, the ones they touch held constant.

A sub-problem is built on demand from the whole problem and a set of free variables: the
residuals that touch a free variable, and the variables those residuals use, renumbered
densely; the ones that are not free get a constant mask. It is an ordinary
:class:`~sbax.problem.Problem`, solved by the ordinary trust-region loop, so DeepLM's
"one LM step on a block" is the baseline LM with ``max_num_iterations`` = 1 (and K accepted
steps with at most R rejected ones: ``max_num_iterations`` = K + R, stopped after the K-th
accepted step). Memory is
that of the sub-problem only: nothing of the size of the whole Jacobian is ever built.

:func:`solve_subproblem` is a pure function of a :class:`SubproblemTask` (plain tensors,
the residual function objects and frozen options), so an executor may run it in a thread,
another process or another machine (the Ray executor).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from sbax.problem import Problem


@dataclass
class SubproblemTask:
    problem: Problem
    options: object  # SolverOptions for the inner solve
    initial_radius: float
    free_ids: dict[str, np.ndarray]  # per group, the sub-problem's local rows that are free
    global_ids: dict[str, np.ndarray]  # per group, the whole problem's rows of those free rows
    accepted_steps: int | None = None  # stop after this many accepted steps (None: at the iteration limit)
    num_threads: int | None = None  # threads to solve it on (None: as the process is set)


@dataclass
class SubproblemResult:
    values: dict[str, torch.Tensor]  # per group, the new values of the free rows [f, d]
    global_ids: dict[str, np.ndarray]
    initial_cost: float
    final_cost: float
    radius: float
    num_iterations: int  # steps tried, accepted or not
    num_accepted_steps: int
    successful: bool  # at least one step accepted


def extract(problem: Problem, values: dict[str, torch.Tensor], free: dict[str, np.ndarray],
            rows: list[np.ndarray] | None = None) -> tuple[Problem, dict[str, np.ndarray], dict[str, np.ndarray]] | None:
    """The sub-problem in which the variables marked in ``free`` (bool [k] per group) move.

    ``rows``: per residual group, the residuals to keep (default: those touching a free
    variable). Returns ``(sub_problem, free_local, free_global)`` or ``None`` when nothing is
    free or no residual is kept.
    """
    groups = problem.parameter_groups
    free_t = {n: torch.as_tensor(f) for n, f in free.items()}
    kept = []
    for k, rg in enumerate(problem.residual_groups):
        if rows is not None:
            r = torch.as_tensor(rows[k], dtype=torch.int64)
        else:
            touched = torch.zeros(rg.num_residuals, dtype=torch.bool)
            for arg, idx in zip(rg.arguments, rg.indices):
                if arg in free_t:
                    touched |= free_t[arg][idx.cpu()]
            r = torch.nonzero(touched).reshape(-1)
        kept.append(r)
    if sum(int(r.numel()) for r in kept) == 0:
        return None
    # Variables used by the kept residuals, per group, and their local numbering.
    used: dict[str, list[torch.Tensor]] = {n: [] for n in groups}
    where: dict[tuple[int, int], tuple[str, int]] = {}  # (residual group, argument) -> (group, start)
    for k, (rg, r) in enumerate(zip(problem.residual_groups, kept)):
        for j, (arg, idx) in enumerate(zip(rg.arguments, rg.indices)):
            where[k, j] = (arg, sum(int(x.numel()) for x in used[arg]))
            used[arg].append(idx.cpu()[r])
    sub = Problem()
    inverse_of: dict[str, torch.Tensor] = {}
    free_local, free_global = {}, {}
    for name, g in groups.items():
        if not used[name] or sum(int(x.numel()) for x in used[name]) == 0:
            continue
        ids, inverse = _relabel(torch.cat(used[name]), g.num_blocks)
        inverse_of[name] = inverse
        is_free = free_t[name][ids] if name in free_t else torch.zeros(ids.numel(), dtype=torch.bool)
        dev = g.values.device
        mask = (~is_free).to(dev)[:, None].expand(-1, g.block_size)
        if g.constant_mask is not None:
            mask = mask | g.constant_mask[ids.to(dev)]
        sub.add_parameter_group(name, values[name][ids.to(dev)].clone(),
                                constant_mask=mask.clone() if bool(mask.any()) else None, manifold=g.manifold)
        fl = torch.nonzero(is_free).reshape(-1)
        if fl.numel():
            free_local[name] = fl.numpy()
            free_global[name] = ids[fl].numpy()
    if not free_local:
        return None
    for k, (rg, r) in enumerate(zip(problem.residual_groups, kept)):
        if r.numel() == 0:
            continue
        local = []
        for j, arg in enumerate(rg.arguments):
            _, start = where[k, j]
            local.append(inverse_of[arg][start:start + r.numel()])
        dev = rg.indices[0].device
        sub.add_residual_group(rg.name, rg.function, rg.arguments, [i.to(dev) for i in local],
                               data=None if rg.data is None else rg.data[r.to(rg.data.device)], loss=rg.loss)
    # Eliminate as the whole problem does when both the eliminated group and another group move.
    # When only one side moves the normal equations are block-diagonal (points with the cameras
    # fixed, or cameras with their points fixed) and PCG with its block-Jacobi preconditioner
    # solves them in one iteration, without forming a reduced system over constant variables
    # (with a few long tracks, as in camera tracking, that system is dense in the cameras).
    if problem.eliminate in free_local and any(n != problem.eliminate for n in free_local) and not _border_only(sub, free_local, problem.eliminate):
        sub.set_eliminated_group(problem.eliminate)
    return sub, free_local, free_global


BORDER_SCALARS = 64


def _border_only(sub, free_local, eliminate) -> bool:
    """True when besides the eliminated group only a few parameters move (at most
    ``BORDER_SCALARS``: shared intrinsics) and the reduced system would be mostly constant rows."""
    moving = [n for n in free_local if n != eliminate]
    free_scalars = sum(free_local[n].size * sub.parameter_groups[n].block_size for n in moving)
    free_rows = sum(free_local[n].size for n in moving)
    rows = sum(g.num_blocks for n, g in sub.parameter_groups.items() if n != eliminate)
    return free_scalars <= BORDER_SCALARS and rows - free_rows > free_rows


def _relabel(idx: torch.Tensor, num_blocks: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ids, inverse)`` with ``ids`` the sorted distinct values of ``idx`` and ``ids[inverse] = idx``
    (``torch.unique``'s answer, by a mark array: O(k + q) instead of a sort; the local numbers written
    at the marked blocks only, not by a running count over all k)."""
    idx_np = idx.numpy()
    mark = np.zeros(num_blocks, dtype=bool)
    mark[idx_np] = True
    ids = np.flatnonzero(mark)
    local = np.empty(num_blocks, dtype=np.int64)
    local[ids] = np.arange(ids.size)
    return torch.from_numpy(ids), torch.from_numpy(local[idx_np])


@contextlib.contextmanager
def threads(num_threads: int):
    """Runs the ``with`` body with torch and the compiled kernels on ``num_threads`` threads, then sets
    them back. numba first: it resets the OpenMP count torch reads (sbax.solver.set_threads).
    numba's count is this thread's; torch's is the process's, so concurrent users (several local
    workers) must agree on it."""
    import numba

    torch_threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    numba.set_num_threads(min(num_threads, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        numba.set_num_threads(numba_threads)
        torch.set_num_threads(torch_threads)


def solve_subproblem(task: SubproblemTask) -> SubproblemResult:
    """One inner trust-region solve of a sub-problem (pure: reads the task, returns new values).

    Runs on ``task.num_threads`` threads (``None``: as the process is set), then sets them back;
    concurrent tasks (several local workers) are all given one and agree."""
    if task.num_threads is None:
        return _solve_subproblem(task)
    with threads(task.num_threads):
        return _solve_subproblem(task)


class _LinearizeFirst:
    """An evaluator whose first cost is that of its first linearization: the trust-region loop
    asks for the cost at the start and then linearizes there, and a sub-problem is solved from
    scratch every epoch, so its first residual evaluation would be done twice. Here the first
    :meth:`cost` linearizes and returns the linearization's cost, and :meth:`linearize` at the
    same values returns that linearization. Both compute the same residuals, and their costs agree
    to the bit where the linearization evaluates the rows in one chunk (float64 blocks of up to
    ``EvaluatorOptions.chunk_size`` rows), to rounding otherwise (the chunks' sums in another order)."""

    def __init__(self, evaluator):
        self.evaluator = evaluator
        self._first: tuple[dict, object] | None = None
        self._started = False

    def cost(self, values):
        if self._started:
            return self.evaluator.cost(values)
        self._started = True
        lin = self.evaluator.linearize(values)
        self._first = (values, lin)
        return lin.cost

    def linearize(self, values):
        first, self._first = self._first, None
        if first is not None and first[0] is values:
            return first[1]
        return self.evaluator.linearize(values)

    def __getattr__(self, name):
        return getattr(self.evaluator, name)


def _solve_subproblem(task: SubproblemTask) -> SubproblemResult:
    from dataclasses import replace

    from sbax.evaluator import Evaluator
    from sbax.linear_solvers import make_linear_solver, options_for
    from sbax.minimizers import TrustRegionMinimizer

    o = task.options
    # K accepted steps, the last not linearized (the trust-region loop stops before it)
    tr = replace(o.trust_region, initial_trust_region_radius=task.initial_radius,
                 max_num_successful_steps=task.accepted_steps)
    # DeepLM's sub-problem solver as the paper has it (PCG where nothing is eliminated), small or not
    solver = make_linear_solver(task.problem, options_for(task.problem, o.linear_solver, dense_when_small=False))
    evaluator = _LinearizeFirst(Evaluator(task.problem, o.evaluator, num_threads=task.num_threads or o.execution.num_threads))
    minimizer = TrustRegionMinimizer(task.problem, evaluator, solver, tr)
    values, summary = minimizer.minimize(task.problem.values())
    out = {name: values[name][torch.as_tensor(ids, device=values[name].device)] for name, ids in task.free_ids.items()}
    return SubproblemResult(
        values=out, global_ids=task.global_ids, initial_cost=summary.initial_cost, final_cost=summary.final_cost,
        radius=minimizer.strategy.radius, num_iterations=summary.num_iterations,
        num_accepted_steps=summary.num_successful_steps, successful=summary.final_cost < summary.initial_cost,
    )
