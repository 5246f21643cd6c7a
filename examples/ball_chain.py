"""DeepLM's ball experiment (Huang et al., CVPR 2021, Sec. 4.2, Eq. 6, Fig. 9): N balls at heights
x_i, each pulled to the ground and to the midpoint of its two neighbours,

    E(x) = Σ_{i=2}^{N−1} x_i² + (x_i − (x_{i−1} + x_{i+1}) / 2)².

Domain decomposition into two domains, the paper's epochs (one LM step on the separators,
then one on each domain), started from x = 1. The cut, per epoch i = 0, 1, …:

- ``fixed``: in the middle, at ball 50 (Fig. 9(c) red, (d));
- ``schedule``: at ball 25 × (i mod 3 + 1), i.e. 25, 50, 75, 25, … (Fig. 9(c) blue, (e));
- ``random``: at a ball drawn uniformly, seeded by ``[seed, epoch]`` (Fig. 9(c) green, (f));
- ``random`` with ``global_reinit``: the same cuts, and Eq. 5 with a 1-D translation
  descriptor x ↦ x + t per domain (Fig. 9(c) purple).

A cut at ball c makes balls c and c + 1 the separators (a residual spans three balls, so two
are needed) and the balls on either side the two domains.

The translation does *not* leave the residuals inside a domain unchanged: the ground term
x_i² moves (only the midpoint term is invariant), and on this problem no continuous operator
leaves both terms unchanged. The paper does not say which descriptor its purple curve uses.
Here the descriptor is declared ``preserves_block_residuals=False``, so the Eq. 5 problem keeps
every residual: one LM step on the whole cost over the separators and one translation per
domain, a coarse correction, still monotone (docs/ddlm.md).

``solve(problem, "fixed" | "stochastic", epochs)`` is the same experiment with sbax's graph
clustering instead of explicit cuts. ``python examples/ball_chain.py`` prints the costs;
``python examples/ball_chain.py --plot docs/ball_chain.png`` draws Fig. 9(c–f) (12 epochs).
"""

import argparse
from pathlib import Path

import numpy as np
import torch

import sbax
from sbax.decomposition import DomainDecompositionMinimizer, Partition

NUM_BALLS = 100
CUTS = ("fixed", "schedule", "random")


def chain(previous, current, following):
    return torch.cat([current, current - 0.5 * (previous + following)], 1)


def build_problem(num_balls: int = NUM_BALLS) -> sbax.Problem:
    problem = sbax.Problem()
    problem.add_variable("x", torch.ones(num_balls, dtype=torch.float64))
    i = torch.arange(1, num_balls - 1)
    problem.add_residuals(chain, [("x", i - 1), ("x", i), ("x", i + 1)], name="chain")
    return problem


def translate(t, x):
    """``t ∘ x = x + t``: moves a domain's balls up or down together."""
    return x + t


TRANSLATION = sbax.Descriptor(size=1, transforms={"x": translate}, preserves_block_residuals=False, name="translation")


def solve(problem, clustering: str, num_epochs: int, num_clusters: int = 3, seed: int = 0, acceleration_depth: int = 0):
    """Domain decomposition into ``num_clusters − 1`` blocks and the separators, ``num_epochs`` epochs:
    the paper's epochs (``DecompositionOptions.deeplm_paper``), with the secant acceleration over
    the last ``acceleration_depth`` epochs if asked (sbax's default is 2; the paper has none)."""
    options = sbax.SolverOptions(method="ddlm", seed=seed, decomposition=sbax.DecompositionOptions.deeplm_paper(
        num_clusters=num_clusters, clustering=clustering, max_num_epochs=num_epochs, function_tolerance=0.0,
        acceleration_depth=acceleration_depth))
    return sbax.solve(problem, options)


def cut_position(cuts: str, epoch: int, num_balls: int = NUM_BALLS, seed: int = 0) -> int:
    """The ball at which epoch ``epoch`` (1, 2, …) cuts the chain; i = epoch − 1 is the paper's i."""
    i = epoch - 1
    if cuts == "fixed":
        return num_balls // 2
    if cuts == "schedule":
        return (num_balls // 4) * (i % 3 + 1)
    if cuts == "random":
        return int(np.random.default_rng([seed, epoch]).integers(2, num_balls - 3))
    raise ValueError(f"cuts must be one of {CUTS}, got {cuts!r}")


class CutChain(DomainDecompositionMinimizer):
    """The epochs with an explicit cut: balls < c one domain, c and c + 1 the separators, > c + 1 the other."""

    def __init__(self, problem, options, cuts: str, seed: int = 0):
        super().__init__(problem, options)
        self.cuts, self.seed = cuts, seed

    def partition(self, epoch: int) -> Partition:
        n = self.problem.parameter_groups["x"].num_blocks
        c = cut_position(self.cuts, epoch, n, self.seed)
        labels = np.zeros(n, np.int64)
        labels[c:c + 2] = -1
        labels[c + 2:] = 1
        return Partition({"x": labels}, 2)


def paper_options(num_epochs: int = 12, global_reinit: bool = False, seed: int = 0) -> sbax.SolverOptions:
    """The paper's epochs (one LM step per sub-problem), two domains, the translation descriptor."""
    return sbax.SolverOptions(method="ddlm", seed=seed, decomposition=sbax.DecompositionOptions.deeplm_paper(
        num_clusters=3, max_num_epochs=num_epochs, function_tolerance=0.0,
        global_reinit=global_reinit, descriptor=TRANSLATION))


def solve_cuts(problem, cuts: str, num_epochs: int, global_reinit: bool = False, seed: int = 0):
    """``(values, summary)`` of ``num_epochs`` of the paper's epochs with the cuts ``cuts``."""
    return CutChain(problem, paper_options(num_epochs, global_reinit, seed), cuts, seed).minimize(problem.values())


VARIANTS = (("fixed middle cut", "fixed", False, "tab:red"),
            ("cut at 25 × (i mod 3 + 1)", "schedule", False, "tab:blue"),
            ("random cut", "random", False, "tab:green"),
            ("random cut + global reinit", "random", True, "tab:purple"))


CLUSTERING_LABEL = "sbax's stochastic clustering"


def curves(num_epochs: int = 12, num_balls: int = NUM_BALLS, seed: int = 0) -> dict[str, list[float]]:
    """Cost per epoch (epoch 0: the start) of every variant of Fig. 9(c), and of sbax's own
    stochastic graph clustering into two blocks (:func:`solve`)."""
    problem = build_problem(num_balls)
    out = {label: [it.cost for it in solve_cuts(problem, cuts, num_epochs, reinit, seed)[1].iterations]
           for label, cuts, reinit, _ in VARIANTS}
    out[CLUSTERING_LABEL] = [it.cost for it in solve(problem, "stochastic", num_epochs, seed=seed)[1].iterations]
    return out


def shapes(cuts: str, num_epochs: int = 7, num_balls: int = NUM_BALLS, global_reinit: bool = False, seed: int = 0) -> list[np.ndarray]:
    """The heights after epochs 0…num_epochs (Fig. 9(d–f))."""
    problem = build_problem(num_balls)
    out = [problem.values()["x"][:, 0].numpy().copy()]
    for k in range(1, num_epochs + 1):
        out.append(solve_cuts(problem, cuts, k, global_reinit, seed)[0]["x"][:, 0].numpy().copy())
    return out


def plot(path, num_epochs: int = 12, num_balls: int = NUM_BALLS, seed: int = 0) -> dict[str, list[float]]:
    """Draws Fig. 9(c–f) into ``path`` (PNG, matplotlib's Agg backend); returns the curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(num_epochs, num_balls, seed)
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    ax = axes[0]
    for label, _, _, color in VARIANTS:
        ax.semilogy(data[label], color=color, label=label)
    ax.semilogy(data[CLUSTERING_LABEL], "k--", lw=1, label=CLUSTERING_LABEL)
    ax.set_xlabel("epoch")
    ax.set_ylabel("E(x)")
    ax.set_title(f"(c) loss, N = {num_balls}")
    ax.legend(fontsize=8)
    for ax, (label, cuts, _, color), letter in zip(axes[1:], VARIANTS[:3], "def"):
        states = shapes(cuts, 7, num_balls, seed=seed)
        for k, x in enumerate(states):
            ax.semilogy(np.abs(x) + 1e-300, color=color, alpha=0.15 + 0.85 * k / (len(states) - 1), lw=1)
        ax.set_ylim(1e-12, 2)
        ax.set_xlabel("ball i")
        ax.set_ylabel("|x_i| (darker: later epoch)")
        ax.set_title(f"({letter}) {label}: epochs 0–7")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return data


COMPARED_EPOCH = 7  # the README's comparison: the cost after seven epochs


def lower_than_fixed(data: dict[str, list[float]], epoch: int = COMPARED_EPOCH) -> dict[str, float]:
    """How many times lower than the fixed middle cut's each variant's cost is after ``epoch`` epochs."""
    fixed = data[VARIANTS[0][0]][epoch]
    return {label: fixed / data[label][epoch] for label, _, _, _ in VARIANTS[1:3]}


def comparison(data: dict[str, list[float]], epoch: int = COMPARED_EPOCH) -> str:
    """The line the README quotes: ``after 7 epochs, lower than the fixed middle cut: ... 99×, ...``."""
    ratios = lower_than_fixed(data, epoch)
    return f"after {epoch} epochs, lower than the fixed middle cut: " + ", ".join(
        f"{label} {float(f'{r:.2g}'):g}×" for label, r in ratios.items())


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", metavar="PNG", help="draw Fig. 9(c-f) into this PNG")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
    data = plot(args.plot, args.epochs, seed=args.seed) if args.plot else curves(args.epochs, seed=args.seed)
    for label, costs in data.items():
        print(f"{label:>28s}: " + " ".join(f"{c:.1e}" for c in costs))
    if args.epochs >= COMPARED_EPOCH:
        print(comparison(data))
    if args.plot:
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
