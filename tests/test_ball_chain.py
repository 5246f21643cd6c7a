"""DeepLM's ball experiment (Sec. 4.2, Fig. 9): explicit cuts (fixed, 25 × (i mod 3 + 1), random),
the translation descriptor of global reinitialisation, and the figure's PNG."""

import sys
from pathlib import Path

import pytest
import torch

from sbax.decomposition import VariableGraph, check_partition
from sbax.evaluator import Evaluator

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import ball_chain  # noqa: E402

EPOCHS = 7


@pytest.fixture(scope="module")
def problem():
    return ball_chain.build_problem(100)


def _costs(problem, cuts, reinit=False, seed=0, epochs=EPOCHS):
    return [it.cost for it in ball_chain.solve_cuts(problem, cuts, epochs, reinit, seed)[1].iterations]


def test_cuts_follow_the_papers_schedule_and_partition_the_chain(problem):
    assert [ball_chain.cut_position("schedule", e) for e in range(1, 5)] == [25, 50, 75, 25]
    assert {ball_chain.cut_position("fixed", e) for e in range(1, 5)} == {50}
    assert len({ball_chain.cut_position("random", e, seed=0) for e in range(1, 9)}) > 4
    with pytest.raises(ValueError, match="cuts must be one of"):
        ball_chain.cut_position("middle", 1)
    m = ball_chain.CutChain(problem, ball_chain.paper_options(), "random")
    graph = VariableGraph(problem)
    for epoch in range(1, 6):
        part = m.partition(epoch)
        assert check_partition(graph, part) == 0 and (part.labels["x"] == -1).sum() == 2


def test_moving_cuts_converge_faster_than_the_fixed_middle_cut(problem):
    """After 7 epochs, measured: fixed 2.8e-13; schedule 2.9e-15 (99× lower); random cuts
    5.1e-16 to 1.4e-15 over seeds 0–3 (200× to 560× lower; test_readme.py holds the README to them)."""
    fixed = _costs(problem, "fixed")
    assert fixed[-1] < 1e-10 * fixed[0], "the fixed cut converges too, only more slowly"
    assert _costs(problem, "schedule")[-1] < 0.05 * fixed[-1]
    for seed in range(4):
        random = _costs(problem, "random", seed=seed)
        assert random[-1] < 0.01 * fixed[-1], (seed, random[-1], fixed[-1])
        assert all(b <= a for a, b in zip(random, random[1:]))


def test_global_reinit_with_the_translation_descriptor_helps(problem):
    """Measured, seeds 0–3, epochs 1–4: 8e-8, 5e-10, 6e-13 to 4e-12, 2e-15 to 2e-14 with the
    translation descriptor against 0.2–0.3, 4e-4 to 2e-3, 2e-6 to 4e-6, 6e-9 to 4e-8 without."""
    for seed in range(4):
        plain, reinit = _costs(problem, "random", seed=seed, epochs=4), _costs(problem, "random", True, seed, epochs=4)
        for e in range(1, 5):
            assert reinit[e] <= 1e-3 * plain[e], (seed, e, reinit[e], plain[e])
        assert all(b <= a for a, b in zip(reinit, reinit[1:])), "the coarse step keeps the epochs monotone"


def test_the_translation_is_not_invariant_so_eq5_keeps_every_residual(problem):
    """x ↦ x + t moves the ground term x_i² inside a block: the descriptor says so, and the Eq. 5
    problem is then the whole cost over the separators and the translations."""
    d = ball_chain.TRANSLATION
    assert not d.preserves_block_residuals
    m = ball_chain.CutChain(problem, ball_chain.paper_options(global_reinit=True), "fixed")
    part = m.partition(1)
    values = problem.values()
    moved = d.apply(values, part, torch.tensor([[0.5], [-0.5], [0.0]], dtype=torch.float64))
    before, after = (Evaluator(problem).residuals(v)[0] for v in (values, moved))
    inside = torch.arange(1, 99) < 49  # residuals of balls 0…49, all in block 0
    torch.testing.assert_close(after[inside, 1], before[inside, 1], rtol=0, atol=1e-14)  # the midpoint term
    assert (after[inside, 0] - before[inside, 0]).abs().min() == 0.5  # the ground term moves
    _, _, _, rows = d.augmented_problem(problem, values, part)
    assert rows[0].size == problem.num_residuals


def test_plot_command_writes_a_png(tmp_path, capsys):
    out = tmp_path / "ball_chain.png"
    ball_chain.main(["--plot", str(out), "--epochs", "3"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "fixed middle cut" in printed and "random cut + global reinit" in printed and str(out) in printed
