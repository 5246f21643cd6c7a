"""The STBA paper's ablations on our data (``sbax bench --suite stba-ablation``).

* Fig. 9a (Appendix B): the final loss of STBA with each clustering — SGC, NSGC (greedy
  Louvain, the same clustering every iteration), k-means on camera centres and normalised cut —
  for the maximum cluster sizes Γ ∈ {1, 25, 50, 100, 200, ∞}, normalised by the smallest final
  loss of these runs on the problem. Γ = 1 (every camera alone) and Γ = ∞ (one cluster, LM)
  do not depend on the clustering and run once.
* Fig. 8 (Sec. 5.4): STBA, STBA* (no steepest-descent correction) and LM with the damping λ
  bounded below by 0.1 (``--min-lambda 0.1``), the regime the correction is designed for.
* STBA against STBA-fixed (one SGC clustering drawn once, as the fixed-partition methods).

The runs are ordinary suite runs (their own processes, the suite's settings); this module
registers their solvers and renders the ablation tables and plots from their records.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

from sbax.io._text import atomic_output

GAMMAS = (1, 25, 50, 100, 200, 0)  # 0: ∞
CLUSTERINGS = {"sgc": "stochastic", "nsgc": "louvain", "kmeans": "kmeans", "ncut": "ncut"}
CORRECTION_GAMMA = 25
CORRECTION_SOLVERS = ("ablation-lm-lam0.1", "ablation-stba-lam0.1", "ablation-stba-star-lam0.1")
FIXED_SOLVERS = ("ablation-sgc-g25", "ablation-stba-fixed-g25")


def gamma_label(gamma: int) -> str:
    return "∞" if gamma == 0 else str(gamma)


def sweep_solver(clustering: str, gamma: int) -> str:
    """The registered solver of one cell of the Γ sweep (Γ = 1 and ∞ are shared by all clusterings)."""
    if gamma in (0, 1):
        return f"ablation-g{gamma_label(gamma).replace('∞', 'inf')}"
    return f"ablation-{clustering}-g{gamma}"


def solver_specs():
    """(name, description, sbax solve arguments) of every ablation solver."""
    out = []
    for gamma in (1, 0):
        out.append((sweep_solver("sgc", gamma), f"STBA, Γ = {gamma_label(gamma)}",
                    ("--method", "stba", "--max-cluster-size", str(gamma))))
    for short, kind in CLUSTERINGS.items():
        for gamma in GAMMAS:
            if gamma in (0, 1):
                continue
            out.append((sweep_solver(short, gamma), f"STBA, {short.upper()} clustering, Γ = {gamma}",
                        ("--method", "stba", "--clustering", kind, "--max-cluster-size", str(gamma))))
    g = str(CORRECTION_GAMMA)
    out += [
        ("ablation-lm-lam0.1", "LM, sparse Schur, λ ≥ 0.1", ("--method", "lm", "--linear-solver", "sparse-schur", "--min-lambda", "0.1")),
        ("ablation-stba-lam0.1", f"STBA (correction), Γ = {g}, λ ≥ 0.1", ("--method", "stba", "--max-cluster-size", g, "--min-lambda", "0.1")),
        ("ablation-stba-star-lam0.1", f"STBA* (no correction), Γ = {g}, λ ≥ 0.1",
         ("--method", "stba", "--max-cluster-size", g, "--min-lambda", "0.1", "--no-correction")),
        ("ablation-stba-fixed-g25", "STBA-fixed (one SGC clustering), Γ = 25", ("--method", "stba", "--clustering", "fixed", "--max-cluster-size", "25")),
    ]
    return out


def solver_names() -> tuple[str, ...]:
    return tuple(name for name, _, _ in solver_specs())


def _final(rec: Mapping | None) -> float:
    if not rec or rec.get("status") != "ok":
        return math.nan
    return float((rec.get("report") or {}).get("final_cost", math.nan))


def _by(records):
    return {(r["problem"], r["solver"]): r for r in records}


def render(records: Sequence[Mapping], figure_paths: Sequence[str] = ()) -> str:
    """The ablation tables (Markdown) for the records of one run of the suite."""
    idx = _by(records)
    problems = list(dict.fromkeys(r["problem"] for r in records))
    lines = ["### Ablations (STBA Fig. 9a, Fig. 8, STBA-fixed)", ""]
    for p in problems:
        finals = {s: _final(idx.get((p, s))) for s in solver_names()}
        sweep = {(c, g): finals.get(sweep_solver(c, g), math.nan) for c in CLUSTERINGS for g in GAMMAS}
        best = min((v for v in sweep.values() if math.isfinite(v)), default=math.nan)
        lines += [f"**{p}: final loss normalised by the smallest of the Γ sweep ({best:.6g})** (Fig. 9a)", "",
                  "| clustering | " + " | ".join(f"Γ = {gamma_label(g)}" for g in GAMMAS) + " |",
                  "|:---|" + "---:|" * len(GAMMAS)]
        for c in CLUSTERINGS:
            cells = [f"{sweep[(c, g)] / best:.4f}" if math.isfinite(sweep[(c, g)]) else "–" for g in GAMMAS]
            lines.append(f"| {c.upper()} | " + " | ".join(cells) + " |")
        lines += ["", "Γ = 1 and Γ = ∞ do not depend on the clustering (every camera alone; one cluster, which is LM).", ""]
        lm = finals.get("ablation-lm-lam0.1", math.nan)
        lines += [f"**{p}: λ ≥ 0.1 (Fig. 8), Γ = {CORRECTION_GAMMA}; STBA against STBA-fixed**", "",
                  "| run | final cost | / LM (λ ≥ 0.1) | iterations |", "|:---|---:|---:|---:|"]
        for s in CORRECTION_SOLVERS + FIXED_SOLVERS:
            rec = idx.get((p, s))
            n = (rec.get("report") or {}).get("num_iterations") if rec else None
            v = finals.get(s, math.nan)
            lines.append(f"| `{s}` | {v:.6g} | {v / lm:.4f} | {n} |" if math.isfinite(v) and math.isfinite(lm) else f"| `{s}` | – | – | {n} |")
        lines.append("")
    lines += [f"![{Path(f).name}]({f})" for f in figure_paths] + [""]
    return "\n".join(lines)


def plot(records: Sequence[Mapping], out_dir: str | Path) -> list[str]:
    """Fig. 9a (normalised final loss vs Γ) and Fig. 8 (cost per iteration, λ ≥ 0.1) per problem."""
    from sbax.bench.metrics import current_costs
    from sbax.bench.report import pyplot, safe_name

    plt = pyplot()
    idx = _by(records)
    out = []
    for p in dict.fromkeys(r["problem"] for r in records):
        sweep = {(c, g): _final(idx.get((p, sweep_solver(c, g)))) for c in CLUSTERINGS for g in GAMMAS}
        best = min((v for v in sweep.values() if math.isfinite(v)), default=math.nan)
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
        xs = range(len(GAMMAS))
        for c in CLUSTERINGS:
            a.plot(xs, [sweep[(c, g)] / best for g in GAMMAS], marker="o", label=c.upper())
        a.set_xticks(list(xs), [gamma_label(g) for g in GAMMAS])
        a.set_yscale("log")
        a.set_xlabel("max cluster size Γ")
        a.set_ylabel("final loss / min")
        a.set_title(f"{p}: normalised final loss (Fig. 9a)")
        a.legend()
        for s in CORRECTION_SOLVERS + FIXED_SOLVERS:
            rec = idx.get((p, s))
            its = (rec.get("report") or {}).get("iterations") if rec else None
            if its:
                costs = current_costs(its)
                b.plot([it["iteration"] for it in its], costs, label=s.replace("ablation-", ""))
        b.set_yscale("log")
        b.set_xlabel("iteration")
        b.set_ylabel("cost")
        b.set_title(f"{p}: λ ≥ 0.1 (Fig. 8), STBA vs STBA-fixed")
        b.legend(fontsize=8)
        fig.tight_layout()
        path = Path(out_dir) / f"ablation-{safe_name(p)}.png"
        try:
            with atomic_output(path, make_parents=False) as tmp:  # a temporary .png beside it, renamed
                fig.savefig(tmp, dpi=110, format="png")
        finally:
            plt.close(fig)
        out.append(str(path))
    return out
