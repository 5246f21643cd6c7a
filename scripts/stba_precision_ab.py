"""STBA's cluster matrices in float64 against float32 (issues 17 and 18), timed in one process.

One linearisation of FILE and one stochastic clustering (Γ = 100, seed 0) at damping λ, then
``ClusterSchurSolver.solve`` alternately with float64 and float32 cluster matrices, ``--rounds``
times (the first round is a warm-up and not counted): the whole linear solve, the assembly of the
cluster matrices (``_assemble_batch``) and their factorisations (``solve_cluster_systems``),
medians, and the camera steps' relative distance. Alternating in one process takes the
linearisation, the clustering and most of a shared machine's noise out of the comparison.

    PYTHONPATH=src .venv/bin/python scripts/stba_precision_ab.py SCENE [--threads 2] [--lam 1e-4]
        [--coarse-vectors 16 | --split-step] [--rounds 9]

docs/stba.md, section 6, has the numbers of the 1.1M-observation community scene.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numba
import torch

import sbax.linear_solvers.cluster_schur as cluster_schur
from sbax.ba import problem_from_scene
from sbax.clustering import Clusterer, ClusteringOptions, camera_graph
from sbax.evaluator import Evaluator
from sbax.io.bal import read_bal
from sbax.linear_solvers.base import LinearSolverOptions
from sbax.minimizers.stba import camera_centres


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--lam", type=float, default=1e-4)
    parser.add_argument("--coarse-vectors", type=int, default=16)
    parser.add_argument("--split-step", action="store_true", help="the paper's split step instead of the two-level one")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    numba.set_num_threads(args.threads)
    problem = problem_from_scene(read_bal(args.file))
    lin = Evaluator(problem).linearize(problem.values())
    damping = {k: torch.clamp(v, 1e-6, 1e32) * args.lam for k, v in lin.jacobian_column_norms_squared().items()}

    timers: dict[str, float] = {}

    def timed(name, func):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return func(*a, **kw)
            finally:
                timers[name] = timers.get(name, 0.0) + time.perf_counter() - t0
        return wrapper

    cluster_schur.ClusterSchurSolver._assemble_batch = timed("assembly", cluster_schur.ClusterSchurSolver._assemble_batch)
    cluster_schur.solve_cluster_systems = timed("cholesky", cluster_schur.solve_cluster_systems)
    solvers, labels = {}, None
    for precision in ("float64", "float32"):
        solver = cluster_schur.ClusterSchurSolver(problem, LinearSolverOptions(num_threads=args.threads),
                                                  cluster_precision=precision,
                                                  coarse_vectors=None if args.split_step else args.coarse_vectors)
        if labels is None:
            graph = camera_graph(solver.cam, solver.pt, solver.num_cameras)
            labels = Clusterer(ClusteringOptions(), graph, camera_centres(problem, solver.c_name), seed=0).next(1)
        solver.set_clustering(labels)
        solvers[precision] = solver
    times: dict[str, list[tuple[float, float, float]]] = {p: [] for p in solvers}
    steps = {}
    for rounds in range(args.rounds):
        for precision, solver in solvers.items():
            timers.clear()
            t0 = time.perf_counter()
            step, summary = solver.solve(lin, damping)
            total = time.perf_counter() - t0
            steps[precision] = step[solver.c_name].reshape(-1)
            if rounds:
                times[precision].append((total, timers.get("assembly", 0.0), timers.get("cholesky", 0.0)))
            print(f"{precision} round {rounds}: solve {total:.3f} s, assembly {timers.get('assembly', 0.0):.3f} s, "
                  f"factorisations {timers.get('cholesky', 0.0):.3f} s ({summary.message})", flush=True)
    for precision, rows in times.items():
        med = [statistics.median(r[i] for r in rows) for i in range(3)]
        print(f"median {precision}: solve {med[0]:.3f} s, assembly {med[1]:.3f} s, factorisations {med[2]:.3f} s "
              f"({len(rows)} rounds; buffer {solvers[precision]._dense_buffer.nbytes / 2**20:.1f} MiB)")
    ref = steps["float64"]
    print(f"camera step, float32 against float64: {float((steps['float32'] - ref).norm() / ref.norm()):.2e} relative; "
          f"{solvers['float64'].num_clusters} clusters")


if __name__ == "__main__":
    main()
