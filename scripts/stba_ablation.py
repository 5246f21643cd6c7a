"""STBA ablations of issue 17: the steepest-descent correction (STBA Sec. 4.3, Fig. 8) and the
two-level step, on real BAL files. Prints Markdown tables; every run is one solve through the
library (one thread, seeded), so the numbers are reproducible on any machine.

    .venv/bin/python scripts/stba_ablation.py [FILE ...] [--iterations 100] [--seeds 0 1 2]

Rows:

* Fig. 8 as the paper runs it: λ bounded below by 0.1 (max trust-region radius 10), Γ = 25:
  LM, STBA with the correction (always on there), STBA* without; the paper's split step and
  the two-level step.
* The default loop (λ₀ = 1e-4, Ceres's radius rule), Γ = 10: the correction never on (STBA*),
  on for λ ≥ 0.1 (the paper), λ ≥ 1, always (λ ≥ 0).
* The paper's damping rule (λ ×3 / ÷3, any decrease accepted), Γ = 10.

Columns: the paper's split step alone (``--split-step``); each cluster's split step with its length
chosen by the exact model (``--coarse-vectors 0``); the two-level step (the default, 16 vectors).

Each cell is the final cost after the iterations over LM's final cost F* (100 iterations,
no bound on λ), the median over the seeds, and the share of iterations whose step was taken.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "bal"
DEFAULT_FILES = [DATA / "ladybug" / "problem-49-7776-pre.txt", DATA / "subsets" / "bal-ladybug-problem-49-7776-pre-shrink-1800.txt"]


def run(path, method, *, gamma=None, correction=True, min_lambda_for_correction=0.1, lambda_floor=0.0, coarse_vectors=16,
        paper_damping=False, iterations=100, seed=0):
    from sbax.ba import problem_from_scene
    from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
    from sbax.io.formats import load_scene
    from sbax.minimizers import TrustRegionOptions
    from sbax.minimizers.stba import StbaOptions
    from sbax.solver import ExecutionOptions, SolverOptions, solve

    tr = TrustRegionOptions(max_num_iterations=iterations)
    if paper_damping:
        tr = TrustRegionOptions.stba_paper(max_num_iterations=iterations)
    if lambda_floor > 0:
        tr = replace(tr, max_trust_region_radius=1.0 / lambda_floor,
                     initial_trust_region_radius=min(tr.initial_trust_region_radius, 1.0 / lambda_floor))
    options = SolverOptions(
        method=method, seed=seed, trust_region=tr, execution=ExecutionOptions(num_threads=1),
        clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=gamma)),
        stba=StbaOptions(correction=correction, coarse_vectors=coarse_vectors,
                         min_lambda=0.0 if coarse_vectors is None else 1e-6,
                         min_lambda_for_correction=min_lambda_for_correction),
    )
    _, s = solve(problem_from_scene(load_scene(path)), options)
    steps = s.iterations[1:]
    return s.final_cost, sum(it.step_is_successful for it in steps) / max(len(steps), 1)


def cell(path, f_star, seeds, **kw):
    runs = [run(path, **kw, seed=sd) for sd in seeds]
    ratio = statistics.median(c / f_star for c, _ in runs)
    taken = statistics.median(t for _, t in runs)
    return f"{ratio:.4f} ({100 * taken:.0f} %)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", type=Path, default=DEFAULT_FILES)
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    a = ap.parse_args(argv)
    it, seeds = a.iterations, a.seeds
    for path in a.files:
        f_star, _ = run(path, "lm", iterations=100)
        lm01, _ = run(path, "lm", lambda_floor=0.1, iterations=it)
        print(f"\n### {path.name}: F* = {f_star:.6e} (LM, 100 iterations); final cost / F* (steps taken)\n")
        print("| run | split step (paper) | per-cluster lengths | two-level step |\n|:---|---:|---:|---:|")
        print(f"| LM, λ ≥ 0.1 (Fig. 8) | {lm01 / f_star:.4f} | | |")

        def row(name, **kw):
            cells = [cell(path, f_star, seeds, coarse_vectors=cv, iterations=it, **kw) for cv in (None, 0, 16)]
            print(f"| {name} | " + " | ".join(cells) + " |", flush=True)

        row("STBA, λ ≥ 0.1, Γ = 25: correction", method="stba", gamma=25, correction=True, lambda_floor=0.1)
        row("STBA*, λ ≥ 0.1, Γ = 25: none", method="stba", gamma=25, correction=False, lambda_floor=0.1)
        for name, corr, thr in (("Γ = 10, correction never (STBA*)", False, 0.1), ("Γ = 10, correction for λ ≥ 0.1 (paper)", True, 0.1),
                                ("Γ = 10, correction for λ ≥ 1", True, 1.0), ("Γ = 10, correction always (λ ≥ 0)", True, 0.0)):
            row(name, method="stba", gamma=10, correction=corr, min_lambda_for_correction=thr)
        row("Γ = 10, ×3/÷3 rule, correction λ ≥ 0.1", method="stba", gamma=10, correction=True, paper_damping=True)
        row("Γ = 10, ×3/÷3 rule, STBA*", method="stba", gamma=10, correction=False, paper_damping=True)
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
