"""The progress line (drawn on a terminal only; the loop never prints), ``sbax plot``, and the
rules that keep outputs safe (atomic writes, never over the input unless asked)."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from sbax.cli import main
from sbax.convergence_plot import plot_reports, read_curve
from sbax.errors import SbaxInputError
from sbax.io._text import atomic_write_bytes
from sbax.progress import Progress
from sbax.summary import IterationSummary
from tests.conftest import DATA, require


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_draws_on_a_terminal_and_clears_after():
    term = FakeTerminal()
    with Progress(stream=term, interval_s=0.01, max_num_iterations=50) as progress:
        with progress.phase("loading scene.txt"):
            time.sleep(0.05)
        with progress.phase("solving"):
            progress.iteration_callback()(IterationSummary(12, 1.25e4, trust_region_radius=3e4))
            progress.print("a table row", stream=term)
            time.sleep(0.03)
    text = term.getvalue()
    assert "\rloading scene.txt" in text and " s" in text
    assert "iteration 12/50  cost 1.250000e+04  radius 3.0e+04" in text
    assert "a table row\n" in text
    last = text.rsplit("\r", 1)[-1]
    assert last.strip() == "", "the status line is cleared at the end"


def test_progress_is_silent_when_not_a_terminal():
    plain = io.StringIO()
    with Progress(stream=plain, interval_s=0.01) as progress:
        with progress.phase("solving"):
            progress.update("iteration 1")
            time.sleep(0.03)
    assert plain.getvalue() == ""


def test_cli_shows_no_progress_when_piped(tmp_path):
    path = require(DATA / "tiny" / "dubrovnik-3-7-pre.txt")
    out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(path), "--max-iterations", "3",
                          "--report-json", str(tmp_path / "r.json")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "\r" not in out.stderr and "\r" not in out.stdout
    assert "iter      cost" in out.stdout


def _report(path, costs, times=None, **extra):
    times = times or [0.1 * (k + 1) for k in range(len(costs))]
    its = [{"iteration": k, "cost": c, "time_s": t} for k, (c, t) in enumerate(zip(costs, times))]
    path.write_text(json.dumps({"iterations": its, **extra}))
    return path


def test_plot_draws_two_runs_into_a_png(tmp_path):
    a = _report(tmp_path / "a.json", [1e5, 3e3, 2.9e3, 2.8e3], input="ladybug.txt", options_given={"method": "lm"})
    b = _report(tmp_path / "b.json", [1e5, 5e4, 4e3, "inf", 3e3], options_given={"method": "stba"})
    assert main(["plot", str(a), str(b), "--output", str(tmp_path / "c.png")]) == 0
    import matplotlib.image

    png = tmp_path / "c.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = matplotlib.image.imread(png)
    h, w = image.shape[:2]
    assert w >= 1000 and h >= 400
    rgb = image[..., :3]
    assert rgb.std() > 0.05, "not blank"
    # Both default line colours (C0 blue, C1 orange) are drawn.
    blue = np.all(np.abs(rgb - np.array([0.12, 0.47, 0.71])) < 0.08, axis=-1).sum()
    orange = np.all(np.abs(rgb - np.array([1.0, 0.50, 0.05])) < 0.08, axis=-1).sum()
    assert blue > 200 and orange > 200, (blue, orange)
    assert read_curve(b).costs == [1e5, 5e4, 4e3, 3e3], "non-finite costs are skipped"
    assert "ladybug.txt lm" in read_curve(a).label


def test_the_legend_names_the_linear_solver_used(tmp_path):
    used = _report(tmp_path / "u.json", [1e5, 3e3], input="p.txt",
                   options_given={"method": "lm", "linear_solver": "iterative-schur"},
                   options_used={"method": "lm", "linear_solver": "sparse-schur"})
    assert read_curve(used).label == "p.txt lm sparse-schur (given iterative-schur) (u.json)"
    same = _report(tmp_path / "s.json", [1e5, 3e3], input="p.txt",
                   options_given={"method": "stba", "linear_solver": "dense"},
                   options_used={"method": "stba", "linear_solver": "dense"})
    assert read_curve(same).label == "p.txt stba dense (s.json)"
    old = _report(tmp_path / "o.json", [1e5, 3e3], input="p.txt", options_given={"method": "lm", "linear_solver": "cg"})
    assert read_curve(old).label == "p.txt lm cg (o.json)"  # a report without options_used: the given ones


def test_plot_of_a_real_report(tmp_path):
    path = require(DATA / "tiny" / "dubrovnik-3-7-pre.txt")
    report = tmp_path / "r.json"
    assert main(["solve", str(path), "--max-iterations", "5", "--verbose", "0", "--report-json", str(report)]) == 0
    png = plot_reports([report], tmp_path / "one.png", title="dubrovnik-3-7")
    assert png.stat().st_size > 10_000


def test_plot_rejects_what_is_not_a_report(tmp_path, capsys):
    (tmp_path / "bad.json").write_text('{"iterations": [\n{"iteration": 0, "cost": 1.0}\n]}')
    (tmp_path / "broken.json").write_text('{"iterations": [\n  1,\n')
    (tmp_path / "other.json").write_text('[1, 2]')
    for name, match in (("bad.json", "iterations\\[0\\]"), ("broken.json", "broken.json:3: not JSON"),
                        ("other.json", "not a solver report"), ("missing.json", "no such file")):
        with pytest.raises(SbaxInputError, match=match):
            read_curve(tmp_path / name)
    assert main(["plot", str(tmp_path / "broken.json"), "--output", str(tmp_path / "x.png")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "x.png").exists()


# --------------------------------------------------------------------------------------------
# Outputs: atomic, never over the input unless asked.
# --------------------------------------------------------------------------------------------


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "out.txt"
    target.write_bytes(b"old contents\n")

    def failing(f):
        f.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write_bytes(target, failing)
    assert target.read_bytes() == b"old contents\n"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"], "the temporary file is removed"


def test_output_over_the_input_needs_overwrite(tmp_path, capsys):
    src = tmp_path / "in.txt"
    shutil.copy(require(DATA / "tiny" / "dubrovnik-3-7-pre.txt"), src)
    before = src.read_bytes()
    assert main(["solve", str(src), "--output", str(src), "--verbose", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0]
    assert src.read_bytes() == before
    for flag in ("--report-json", "--log-csv", "--checkpoint"):
        assert main(["solve", str(src), flag, str(src), "--verbose", "0"]) == 2, flag
        assert "is the input" in capsys.readouterr().err
        assert src.read_bytes() == before
    assert main(["solve", str(src), "--output", str(src), "--overwrite", "--max-iterations", "5", "--verbose",
                 "0"]) == 0
    assert src.read_bytes() != before
    assert [p.name for p in tmp_path.iterdir()] == ["in.txt"], "no temporary file is left"
    from sbax.io.bal import read_bal

    assert read_bal(src).num_observations == 19
