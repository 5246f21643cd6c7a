"""The README's pictures are made by the commands it shows: run them, compare with docs/."""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import numpy as np

from sbax.cli import main

REPO = Path(__file__).resolve().parents[2]


def _readme_commands() -> list[list[str]]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"<!-- pictures: begin.*?```bash\n(.*?)```.*?<!-- pictures: end -->", text, re.S)
    assert block, "README lost its pictures block"
    lines = [line for line in block.group(1).splitlines() if line.strip()]
    assert all(line.startswith(".venv/bin/sbax ") for line in lines)
    return [shlex.split(line)[1:] for line in lines]


def _png(path: Path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(path)[..., :3]


def test_readme_pictures_come_from_its_commands(tmp_path, monkeypatch, capsys):
    commands = _readme_commands()
    outputs = [c[c.index("--output") + 1] for c in commands]
    pictures = [o for o in outputs if o.startswith("docs/") and o.endswith(".png")]
    text = (REPO / "README.md").read_text()
    assert pictures and all(f"]({p})" in text for p in pictures), "every picture made is shown"
    (tmp_path / "docs").mkdir()
    monkeypatch.chdir(tmp_path)
    for args in commands:
        if args[0] == "view":
            continue  # the page is checked in test_viz_html.py; here only the committed PNGs
        assert main(args) == 0, " ".join(args)
    capsys.readouterr()
    for p in pictures:
        committed = REPO / p
        assert committed.stat().st_size < 300_000, f"{p} is too large for the repository"
        made, kept = _png(tmp_path / p), _png(committed)
        assert made.shape == kept.shape, f"{p}: regenerate it with the README commands"
        # Solver round-off across machines may move a few pixels; a different picture moves many.
        differ = (np.abs(made - kept).max(-1) > 0.1).mean()
        assert differ < 0.01, f"{p}: {differ:.2%} of pixels differ from the README commands' output"
    assert os.path.exists(tmp_path / "after.txt")
