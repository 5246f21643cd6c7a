"""Where the benchmark finds the project and its data.

The harness assumes no checkout layout. :func:`project_root` (where ``BENCHMARKS.md``,
``docs/bench/`` and ``bench/ceres/`` live) is ``$SBAX_PROJECT_ROOT``, else the nearest folder at
or above the working directory whose ``pyproject.toml`` names the ``sbax`` project, else the
working directory. :func:`data_root` (the real BAL files) is ``sbax bench --data-dir``, else
``$SBAX_BAL_DATA``, else ``../shared/data/bal`` beside the project root.
"""

from __future__ import annotations

import os
import re
from pathlib import Path


def project_root() -> Path:
    """The sbax project folder (see the module's docstring)."""
    env = os.environ.get("SBAX_PROJECT_ROOT")
    if env:
        return Path(env).resolve()
    here = Path.cwd().resolve()
    for folder in (here, *here.parents):
        pyproject = folder / "pyproject.toml"
        if pyproject.is_file() and re.search(r'^name\s*=\s*"sbax"', pyproject.read_text(errors="replace"), re.M):
            return folder
    return here


def data_root(data_dir: str | os.PathLike | None = None) -> Path:
    """Where the real BAL files live: ``data_dir``, ``$SBAX_BAL_DATA`` or ``<project>/../shared/data/bal``."""
    chosen = data_dir or os.environ.get("SBAX_BAL_DATA")
    return Path(chosen) if chosen else (project_root() / ".." / "shared" / "data" / "bal").resolve()
