"""The linter and the type checker, as configured in pyproject.toml, run by the test command.

``ruff check`` (pycodestyle, pyflakes, import order) over ``src`` and ``tests``, and ``mypy`` on
the core (the files listed under ``[tool.mypy]``). Both come with the ``test`` extra
(``pip install -e '.[test]'``), so a machine set up for the tests has them.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_ruff_passes():
    done = _run("ruff", "check", "src", "tests")
    assert done.returncode == 0, done.stdout + done.stderr


def test_mypy_passes_on_the_core():
    done = _run("mypy")
    assert done.returncode == 0, done.stdout + done.stderr
