"""Writes reference_costs_ladybug49.json: the cost at every iteration on BAL ladybug-49 for
LM, Dog-leg, STBA and ddlm, through the command line (whose flags are the stable contract).

Run from the repository root, at the commit to be recorded:

    PYTHONPATH=src python tests/data/make_reference_costs.py

The committed file was produced at commit decc1a0 (before the method-plan refactor of
issue 19); tests/test_reference_costs.py holds later code to it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
LADYBUG = (REPO / ".." / "shared" / "data" / "bal" / "ladybug" / "problem-49-7776-pre.txt").resolve()

# method -> the flags besides the input; five iterations (ddlm: epochs) keep it fast.
RUNS = {
    "lm": ["--method", "lm", "--max-iterations", "5"],
    "dogleg": ["--method", "dogleg", "--max-iterations", "5"],
    "stba": ["--method", "stba", "--max-cluster-size", "10", "--max-iterations", "5"],
    "ddlm": ["--method", "ddlm", "--max-epochs", "5"],
}
COMMON = ["--threads", "1", "--seed", "0", "--verbose", "0", "--no-progress"]


def costs(flags: list[str]) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "r.json"
        subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(LADYBUG), *flags, *COMMON,
                        "--report-json", str(report)], check=True)
        return [it["cost"] for it in json.loads(report.read_text())["iterations"]]


def main() -> None:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=REPO).stdout.strip()
    out = {"commit": commit, "input": "bal/ladybug/problem-49-7776-pre.txt", "common_flags": COMMON,
           "runs": {m: {"flags": f, "costs": costs(f)} for m, f in RUNS.items()}}
    (HERE / "reference_costs_ladybug49.json").write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
