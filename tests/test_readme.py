"""Every ```bash and ```python block of README.md runs as written, from a folder outside the
repository, and the examples run from anywhere; the pictures block makes the committed PNGs.

A block is run in a fresh temporary folder: bash with ``bash -euo pipefail`` and the ``sbax`` of
this Python's environment first on ``PATH``, Python with this interpreter. The only blocks not
run are those marked, on the line right before the opening fence, with

    <!-- readme-test: skip (why) -->

and the marker is for long-running work or what needs machines a test cannot have: today the
``make demo``/``make test`` block (installs Debian packages and a .venv, then the whole suite)
and the Ray cluster block (several machines at fixed addresses). The test checks that no other
block is skipped, so a new marker is a visible change to this file.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
SKIP = re.compile(r"<!--\s*readme-test:\s*skip\s*\((.+?)\)\s*-->")
SKIPPED = {"make demo": "long-running", "ray start --head": "Ray cluster"}  # first words of the blocks allowed to skip


def readme_blocks() -> list[tuple[int, str, str, str | None]]:
    """``(line, language, code, skip reason or None)`` of every bash and python block."""
    lines = README.read_text(encoding="utf-8").split("\n")
    out, k = [], 0
    while k < len(lines):
        m = re.match(r"^```(bash|python)\s*$", lines[k])
        if m:
            end = next(j for j in range(k + 1, len(lines)) if lines[j].startswith("```"))
            before = next((lines[j] for j in range(k - 1, -1, -1) if lines[j].strip()), "")
            skip = SKIP.search(before)
            out.append((k + 1, m.group(1), "\n".join(lines[k + 1 : end]) + "\n", skip.group(1) if skip else None))
            k = end
        k += 1
    return out


BLOCKS = readme_blocks()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    src = str(REPO / "src")  # this checkout's sbax, whichever one the environment installed
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MPLBACKEND"] = "Agg"
    return env


def test_only_the_documented_blocks_are_skipped():
    skipped = [(line, code) for line, _, code, reason in BLOCKS if reason is not None]
    assert len(BLOCKS) - len(skipped) >= 4, "the README lost its runnable blocks"
    for line, code in skipped:
        assert any(words in code for words in SKIPPED), f"README.md:{line}: a block skipped without a documented reason"
    assert len(skipped) == len(SKIPPED)


@pytest.mark.parametrize("line, language, code, reason", BLOCKS, ids=[f"README.md:{b[0]}-{b[1]}" for b in BLOCKS])
def test_readme_block_runs_as_written_outside_the_repository(tmp_path, line, language, code, reason):
    if reason is not None:
        pytest.skip(f"marked in README.md: {reason}")
    assert (Path(sys.executable).parent / "sbax").exists(), "the sbax command is not installed in this environment"
    if language == "bash":
        command = ["bash", "-euo", "pipefail", "-c", code]
    else:
        (tmp_path / "block.py").write_text(code)
        command = [sys.executable, "block.py"]
    out = subprocess.run(command, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, f"README.md:{line}: exit {out.returncode}\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
    assert "Traceback" not in out.stderr, out.stderr
    if line == PICTURES_LINE:
        assert_pictures_are_the_commands_output(tmp_path)


def _pictures_block() -> int:
    """The line of the block between ``<!-- pictures: begin`` and ``<!-- pictures: end -->``."""
    text = README.read_text(encoding="utf-8")
    begin = text.index("<!-- pictures: begin")
    first = text[:begin].count("\n") + 1
    return next(line for line, language, _, _ in BLOCKS if line > first and language == "bash")


PICTURES_LINE = _pictures_block()


def _png(path: Path):
    import matplotlib.image

    return matplotlib.image.imread(path)[..., :3]


def assert_pictures_are_the_commands_output(folder: Path) -> None:
    """The README's pictures are the ones its commands make (committed in docs/, shown in the README)."""
    import numpy as np

    code = next(code for line, _, code, _ in BLOCKS if line == PICTURES_LINE)
    pictures = re.findall(r"--output (docs/\S+\.png)", code)
    text = README.read_text(encoding="utf-8")
    assert pictures and all(f"]({p})" in text for p in pictures), "every picture made is shown"
    for p in pictures:
        committed = REPO / p
        assert committed.stat().st_size < 300_000, f"{p} is too large for the repository"
        made, kept = _png(folder / p), _png(committed)
        assert made.shape == kept.shape, f"{p}: regenerate it with the README commands"
        # Solver round-off across machines may move a few pixels; a different picture moves many.
        differ = (np.abs(made - kept).max(-1) > 0.1).mean()
        assert differ < 0.01, f"{p}: {differ:.2%} of pixels differ from the README commands' output"
    assert (folder / "after.txt").exists() and (folder / "scene.html").exists()


def _example(tmp_path, *args):
    return subprocess.run([sys.executable, str(REPO / "examples" / args[0]), *args[1:]], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=120)


def test_bundle_adjustment_example_without_a_file_prints_its_usage(tmp_path):
    out = _example(tmp_path, "bundle_adjustment.py")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("usage: bundle_adjustment.py") and "FILE" in out.stderr


def test_ball_chain_example_prints_the_numbers_the_readme_quotes(tmp_path):
    out = _example(tmp_path, "ball_chain.py", "--epochs", "7", "--plot", "pictures/ball_chain.png")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "pictures" / "ball_chain.png").stat().st_size > 10_000  # a folder that did not exist
    line = next(s for s in out.stdout.splitlines() if s.startswith("after 7 epochs, lower than the fixed middle cut:"))
    schedule, random = (float(v) for v in re.findall(r"([\d.]+)×", line))
    text = " ".join(README.read_text(encoding="utf-8").split())
    assert line in text, "the README quotes the example's line for seed 0"
    assert f"a moving cut ends {schedule:g}×" in text
    low, high = (float(v) for v in re.search(r"a random cut (\d+)–(\d+)×", text).groups())
    assert low <= random <= high and random == high  # seed 0 is the best of seeds 0–3
