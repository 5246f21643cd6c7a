"""Adversarial command lines, through the real entry point (``sbax.cli.main`` in this process,
and one ``python -m sbax.cli`` subprocess for a real SIGTERM).

Every case asserts the exact exit status, the one line on stderr (``sbax: error: ...``, never a
traceback or an "internal error") and that nothing was lost or changed: the SHA-256 of every
file in the case's folder (inputs, prior outputs, checkpoints; symbolic links by their target)
before and after, with only the files the command is meant to write added. The classes:

- option values: NaN, Inf, out-of-range numbers, unknown devices and losses, for every command;
- the output rule: the input, a link to it, a file inside the input model, two outputs naming
  one file, folders that are missing, read-only or not folders, FIFOs and devices, formats
  that cannot hold the scene; all refused before any work;
- writes: the refined solution survives a failing report or log; an interrupted write leaves
  the old file and no temporary file;
- verified checkpoints: flipped bytes, truncation, old files without a checksum, and forged
  files whose checksum was recomputed (fields of the wrong type, shape or range, values that
  do not give the stored cost);
- bounded reads: FIFOs, devices, gzip and bz2 bombs; empty scenes;
- one number grammar whatever the file size, with the right line;
- SIGTERM as Ctrl-C: best point written, report says why, checkpoint kept, exit 143.

Elsewhere, because they need ray or are about one writer: ``--executor ray`` with workers that
die at start, an address nobody answers, a task past ``--task-timeout`` and a task that kills
its worker (tests/distributed/test_distributed.py); a COLMAP model replaced all or nothing
(tests/io/test_colmap.py); ``sbax bench``'s output folder (tests/bench/test_outputs.py).

Inputs are tiny (the 3-camera Dubrovnik cut, a 5-camera synthetic scene, a 40-point COLMAP cut).
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sbax.cli import main
from sbax.io.bal import read_bal, write_bal
from tests.conftest import DATA, require

TINY = DATA / "tiny" / "dubrovnik-3-7-pre.txt"
COLMAP = DATA / "colmap" / "crane_mast_8imgs"
LIBMV = DATA / "libmv" / "problem_01.bin"
STATE_HEADER = b"sbax-checkpoint 2\n"


# --------------------------------------------------------------------------------------------
# Helpers: snapshots of a folder, running the command line, one-line refusals.
# --------------------------------------------------------------------------------------------


def snapshot(root: Path) -> dict[str, str]:
    """Every entry under ``root``: files by SHA-256, links by target, folders and FIFOs by kind."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "link -> " + os.readlink(p)
        elif p.is_fifo():
            out[rel] = "fifo"
        elif p.is_dir():
            out[rel] = "dir"
        else:
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@contextlib.contextmanager
def deadline(seconds: int = 60):
    """Fails (instead of hanging the suite) when a command blocks."""

    def expired(signum, frame):
        raise TimeoutError(f"the command took more than {seconds} s (a hang?)")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run(capsys, *args) -> tuple[int, list[str], str]:
    with deadline():
        code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, [line for line in err.splitlines() if line.strip()], out


def refused(capsys, root: Path, args, words: str, code: int = 2) -> str:
    """Runs ``sbax args`` in ``root``: exit ``code``, one line naming what is wrong, nothing changed."""
    before = snapshot(root)
    status, err, _ = run(capsys, *args)
    assert status == code, (status, err)
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith("sbax: error: ") and "internal error" not in line and "Traceback" not in line, line
    assert words in line, line
    assert snapshot(root) == before, "a refused command changed a file"
    return line


def tally(request) -> None:
    """Counts the cases this module runs (printed at the end with -s)."""
    CASES.append(request.node.name)


CASES: list[str] = []


@pytest.fixture(autouse=True)
def _count(request):
    tally(request)
    yield


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> Path:
    """The tiny BAL scene, a 5-camera synthetic perturbed scene, a 40-point COLMAP model and a libmv problem."""
    from sbax.io.colmap import read_colmap, write_colmap
    from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene
    from tests.io.test_fuzz import subset_scene

    root = tmp_path_factory.mktemp("sources")
    shutil.copy(require(TINY), root / "t.txt")
    truth = generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=5, num_points=100, seed=0))
    write_bal(root / "s.txt", perturb_scene(truth, point_sigma=0.05, camera_sigma=0.05, seed=1))
    write_colmap(root / "model", subset_scene(read_colmap(require(COLMAP)), 40))
    shutil.copy(require(LIBMV), root / "p.bin")
    yield root
    print(f"\ntest_adversarial: {len(CASES)} cases")


@pytest.fixture
def case(sources, tmp_path, monkeypatch) -> Path:
    """A fresh folder holding copies of the sources, as the working directory."""
    for p in sources.iterdir():
        (shutil.copytree if p.is_dir() else shutil.copy)(p, tmp_path / p.name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


# --------------------------------------------------------------------------------------------
# 1. Option values: one line and exit 2, for every command; NaN and Inf refused everywhere.
# --------------------------------------------------------------------------------------------

BAD_OPTIONS = [
    (["solve", "t.txt", "--loss", "huber:1e308"], "loss scale '1e308' is out of range"),
    (["solve", "t.txt", "--loss", "cauchy:1e-200"], "out of range"),
    (["solve", "t.txt", "--loss", "huber:nan"], "loss scale must be a finite number > 0"),
    (["solve", "t.txt", "--loss", "tukey:inf"], "loss scale must be a finite number > 0"),
    (["solve", "t.txt", "--loss", "cauchy:-1"], "loss scale must be a finite number > 0"),
    (["solve", "t.txt", "--loss", "huber:abc"], "loss scale must be a number"),
    (["solve", "t.txt", "--loss", "l9:1"], "unknown loss"),
    (["solve", "t.txt", "--device", "foo"], "--device 'foo': expected cpu, cuda or cuda:N"),
    (["solve", "t.txt", "--device", "cuda:x"], "expected cpu, cuda or cuda:N"),
    (["solve", "t.txt", "--device", "meta"], "expected cpu, cuda or cuda:N"),
    (["solve", "t.txt", "--max-time", "nan"], "argument --max-time: expected a finite number, got 'nan'"),
    (["solve", "t.txt", "--max-time", "inf"], "argument --max-time: expected a finite number"),
    (["solve", "t.txt", "--max-time", "-1"], "argument --max-time: must be >= 0"),
    (["solve", "t.txt", "--function-tolerance", "nan"], "argument --function-tolerance: expected a finite number"),
    (["solve", "t.txt", "--function-tolerance=-1e-6"], "argument --function-tolerance: must be >= 0"),
    (["solve", "t.txt", "--gradient-tolerance", "NaN"], "argument --gradient-tolerance: expected a finite number"),
    (["solve", "t.txt", "--parameter-tolerance=-inf"], "argument --parameter-tolerance: expected a finite number"),
    (["solve", "t.txt", "--min-lambda", "-1"], "argument --min-lambda: must be >= 0, got '-1'"),
    (["solve", "t.txt", "--min-lambda", "nan"], "argument --min-lambda: expected a finite number"),
    (["solve", "t.txt", "--learning-rate", "0"], "argument --learning-rate: must be > 0"),
    (["solve", "t.txt", "--learning-rate", "inf"], "argument --learning-rate: expected a finite number"),
    (["solve", "t.txt", "--max-iterations", "-1"], "argument --max-iterations: must be >= 0"),
    (["solve", "t.txt", "--max-iterations", "1e3"], "argument --max-iterations: expected an integer"),
    (["solve", "t.txt", "--threads", "0"], "argument --threads: must be >= 1"),
    (["solve", "t.txt", "--threads", "100000"], "argument --threads: must be <= 1024"),
    (["solve", "t.txt", "--seed", "-1"], "argument --seed: must be >= 0"),
    (["solve", "t.txt", "--seed", str(2**64)], "argument --seed: must be <="),
    (["solve", "t.txt", "--max-cluster-size", "-1"], "argument --max-cluster-size: must be >= 0"),
    (["solve", "t.txt", "--num-clusters", "0"], "argument --num-clusters: must be >= 1"),
    (["solve", "t.txt", "--workers", "0"], "argument --workers: must be >= 1"),
    (["solve", "t.txt", "--checkpoint-every", "0"], "argument --checkpoint-every: must be >= 1"),
    (["solve", "t.txt", "--max-linear-iterations", "0"], "argument --max-linear-iterations: must be >= 1"),
    (["solve", "t.txt", "--max-epochs", "-2"], "argument --max-epochs: must be >= 0"),
    (["solve", "t.txt", "--linear-solver", "qr"], "argument --linear-solver: invalid choice: 'qr'"),
    (["solve", "t.txt", "--method", "ddlm", "--clustering", "louvain"], "--clustering must be stochastic or fixed"),
    (["solve", "t.txt", "--method", "ddlm", "--checkpoint", "ck"],
     "the trust-region methods (lm, dogleg, stba) checkpoint"),
    (["solve"], "solve: the following arguments are required: path"),
    (["check-jacobians", "t.txt", "--max-residuals", "0"], "argument --max-residuals: must be >= 1, got '0'"),
    (["check-jacobians", "t.txt", "--max-residuals", "-3"], "argument --max-residuals: must be >= 1"),
    (["check-jacobians", "t.txt", "--fd-tolerance", "nan"], "argument --fd-tolerance: expected a finite number"),
    (["check-jacobians", "t.txt", "--fd-tolerance", "0"], "argument --fd-tolerance: must be > 0"),
    (["synth", "--cameras", "0", "--output", "x.txt"], "argument --cameras: must be >= 1"),
    (["synth", "--points", "-5", "--output", "x.txt"], "argument --points: must be >= 1"),
    (["synth", "--pixel-noise", "nan", "--output", "x.txt"], "argument --pixel-noise: expected a finite number"),
    (["synth", "--outlier-fraction", "1.5", "--output", "x.txt"], "argument --outlier-fraction: must be <= 1"),
    (["synth", "--spec", "nope", "--output", "x.txt"], "unknown --spec 'nope'"),
    (["perturb", "t.txt", "--point-sigma", "nan", "--camera-sigma", "0", "--output", "x.txt"],
     "argument --point-sigma: expected a finite number"),
    (["perturb", "t.txt", "--point-sigma", "0", "--camera-sigma", "1e400", "--output", "x.txt"],
     "argument --camera-sigma: expected a finite number"),
    (["perturb", "t.txt", "--point-sigma", "-1", "--camera-sigma", "0", "--output", "x.txt"],
     "argument --point-sigma: must be >= 0"),
    (["perturb", "t.txt", "--point-sigma", "1e308", "--camera-sigma", "0", "--output", "x.txt"],
     "the perturbed points are not finite: point_sigma is too large"),
    (["perturb", "t.txt", "--point-sigma", "0", "--camera-sigma", "0", "--rotation-sigma", "1e300", "--output",
      "x.txt"], "rotation_sigma is too large"),
    (["view", "t.txt", "--point-size", "nan", "--output", "x.html"], "argument --point-size: expected a finite number"),
    (["view", "t.txt", "--point-size", "0", "--output", "x.html"], "argument --point-size: must be > 0"),
    (["view", "t.txt", "--max-points", "-1", "--output", "x.html"], "argument --max-points: must be >= 0"),
    (["plot-scene", "t.txt", "--dpi", "0", "--output", "x.png"], "argument --dpi: must be >= 10"),
    (["plot-scene", "t.txt", "--dpi", "100000", "--output", "x.png"], "argument --dpi: must be <= 1200"),
    (["plot-errors", "t.txt", "--bins", "0", "--output", "x.png"], "argument --bins: must be >= 1"),
    (["plot-clusters", "t.txt", "--seeds", "-1", "--output", "x.png"], "argument --seeds: must be >= 0"),
    (["plot-clusters", "t.txt", "--max-edges", "-1", "--output", "x.png"], "argument --max-edges: must be >= 0"),
    (["demo", "--cameras", "0"], "argument --cameras: must be >= 1"),
    (["demo", "--threads", "0"], "argument --threads: must be >= 1"),
    (["info"], "info: the following arguments are required: path"),
    (["no-such-command"], "argument command: invalid choice"),
]


@pytest.mark.parametrize("args, words", BAD_OPTIONS, ids=[" ".join(a)[:60] for a, _ in BAD_OPTIONS])
def test_bad_option_values_are_one_line(case, capsys, args, words):
    refused(capsys, case, args, words)


def test_a_good_loss_and_limits_still_solve(case, capsys):
    code, err, out = run(capsys, "solve", "t.txt", "--loss", "huber:1e150", "--max-time", "1e9", "--min-lambda", "0.1",
                         "--max-iterations", "2", "--verbose", "0", "--output", "o.txt")
    assert code == 0, err
    assert read_bal(case / "o.txt").num_observations == 19


# --------------------------------------------------------------------------------------------
# 2. The output rule, for every command: checked before any work, nothing changed.
# --------------------------------------------------------------------------------------------


def _links(case: Path) -> None:
    (case / "link.txt").symlink_to("t.txt")
    (case / "link.html").symlink_to("t.txt")
    (case / "o-link.json").symlink_to("o.txt")
    (case / "dir").mkdir()
    os.mkfifo(case / "fifo.txt")
    shutil.copy(case / "t.txt", case / "t.html")  # a BAL file named .html (the input of `view`)
    shutil.copy(case / "t.txt", case / "t.png")
    (case / "r.png").write_text(json.dumps({"iterations": [{"iteration": 0, "cost": 1.0, "time_s": 0.0}]}))


BAD_OUTPUTS = [
    (["solve", "t.txt", "--output", "t.txt"],
     "--output t.txt is the input: pass --overwrite to replace it (atomically)"),
    (["solve", "t.txt", "--output", "link.txt"], "--output link.txt is the input"),
    (["solve", "link.txt", "--output", "t.txt"], "--output t.txt is the input"),
    (["solve", "t.txt", "--report-json", "t.txt"], "--report-json t.txt is the input; choose another path"),
    (["solve", "t.txt", "--log-csv", "link.txt"], "--log-csv link.txt is the input"),
    (["solve", "t.txt", "--checkpoint", "t.txt"], "--checkpoint t.txt is the input"),
    (["solve", "t.txt", "--output", "o.txt", "--report-json", "o.txt"],
     "--output o.txt and --report-json o.txt name the same file"),
    (["solve", "t.txt", "--output", "o.txt", "--report-json", "o-link.json"], "name the same file"),
    (["solve", "t.txt", "--report-json", "r.json", "--log-csv", "r.json"],
     "--report-json r.json and --log-csv r.json name the same file"),
    (["solve", "t.txt", "--checkpoint", "ck", "--output", "ck/state.pt"],
     "--output ck/state.pt and --checkpoint ck name the same file"),
    (["solve", "t.txt", "--checkpoint", "ck", "--report-json", "ck"], "name the same file"),
    (["solve", "t.txt", "--output", "x.bin"], "--output x.bin: writing libmv problems is not supported"),
    (["solve", "t.txt", "--output", "nodir/o.txt"], "--output nodir/o.txt: the folder"),
    (["solve", "t.txt", "--output", "t.txt/o.txt"], "t.txt is not a folder"),
    (["solve", "t.txt", "--report-json", "t.txt/r.json", "--output", "ok.txt"], "--report-json t.txt/r.json:"),
    (["solve", "t.txt", "--output", "/proc/o.txt"], "--output /proc/o.txt: the folder /proc is not writable"),
    (["solve", "t.txt", "--report-json", "/proc/r.json"], "is not writable"),
    (["solve", "t.txt", "--log-csv", "/proc/l.csv"], "is not writable"),
    (["solve", "t.txt", "--checkpoint", "/proc/ck"], "--checkpoint /proc/ck: the folder /proc is not writable"),
    (["solve", "t.txt", "--report-json", "dir"], "--report-json dir is a folder, expected a file name"),
    (["solve", "t.txt", "--output", "fifo.txt"], "--output fifo.txt is a FIFO, not a regular file"),
    (["solve", "t.txt", "--report-json", "/dev/null"], "is a character device, not a regular file"),
    (["solve", "t.txt", "--output", ""], "--output: empty path"),
    (["solve", "t.txt", "--output", "dir"], "COLMAP stores"),
    (["solve", "t.txt", "--output", "out.out", "--resume", "nock"], "nock: no such checkpoint folder"),
    (["solve", "p.bin", "--output", "x.txt"], "BAL stores SNAVELY cameras, this scene has LIBMV"),
    (["solve", "model", "--output", "model"], "--output model is the input: pass --overwrite"),
    (["solve", "model", "--report-json", "model/r.json"],
     "--report-json model/r.json lies inside the input folder model"),
    (["solve", "model", "--checkpoint", "model"], "--checkpoint model is the input"),
    (["solve", "model", "--output", "m.out"], "Bundler stores SNAVELY cameras"),
    (["view", "t.html", "--output", "t.html"], "--output t.html is the input: a picture never replaces its input"),
    (["view", "t.txt", "--output", "link.html"], "--output link.html is the input"),
    (["view", "t.txt", "--compare", "t.html", "--output", "t.html"], "is the input"),
    (["view", "t.txt", "--output", "x.png"], "--output x.png: the file name must end in .html"),
    (["view", "t.txt", "--output", "dir/../nodir/x.html"], "does not exist"),
    (["view", "model", "--output", "model/v.html"], "lies inside the input folder"),
    (["plot-scene", "t.png", "--output", "t.png"], "--output t.png is the input"),
    (["plot-scene", "t.txt", "--output", "/proc/x.png"], "is not writable"),
    (["plot-errors", "t.txt", "t.png", "--output", "t.png"], "--output t.png is the input"),
    (["plot-errors", "t.txt", "--output", "x.jpg"], "the file name must end in .png"),
    (["plot-clusters", "t.png", "--output", "t.png"], "--output t.png is the input"),
    (["plot", "r.png", "--output", "r.png"], "--output r.png is the input"),
    (["plot", "r.png", "--output", "dir"], "the file name must end in .png"),
    (["perturb", "t.txt", "--point-sigma", "1", "--camera-sigma", "1", "--output", "t.txt"],
     "--output t.txt is the input: perturb never overwrites its input"),
    (["perturb", "t.txt", "--point-sigma", "1", "--camera-sigma", "1", "--output", "link.txt"], "is the input"),
    (["perturb", "t.txt", "--point-sigma", "1", "--camera-sigma", "1", "--output", "x.bin"],
     "writing libmv problems is not supported"),
    (["perturb", "t.txt", "--point-sigma", "1", "--camera-sigma", "1", "--output", "dir"], "COLMAP stores"),
    (["synth", "--cameras", "5", "--points", "100", "--output", "x.bin"], "writing libmv problems is not supported"),
    (["synth", "--kind", "sequential", "--cameras", "5", "--points", "100", "--output", "dir"], "COLMAP stores"),
    (["synth", "--kind", "sequential", "--cameras", "5", "--points", "100", "--output", "fifo.txt"], "is a FIFO"),
    (["synth", "--kind", "sequential", "--cameras", "5", "--points", "100", "--output", "/proc/s.txt"],
     "is not writable"),
    (["demo", "--report-json", "/proc/d.json"], "--report-json /proc/d.json: the folder /proc is not writable"),
]


@pytest.mark.parametrize("args, words", BAD_OUTPUTS, ids=[" ".join(a)[:60] for a, _ in BAD_OUTPUTS])
def test_bad_outputs_are_refused_before_any_work(case, capsys, monkeypatch, args, words):
    import sbax.solver
    import sbax.synth
    import sbax.warmup

    def work(*a, **k):
        raise AssertionError("the work started before the outputs were checked")

    for module, name in ((sbax.solver, "solve"), (sbax.warmup, "warm_up_solve"), (sbax.synth, "generate_scene"),
                         (sbax.synth, "perturb_scene")):
        monkeypatch.setattr(module, name, work)
    _links(case)
    refused(capsys, case, args, words)  # an AssertionError from `work` would be an "internal error" line


def test_overwrite_replaces_the_input_atomically_and_keeps_links(case, capsys):
    _links(case)
    code, err, _ = run(capsys, "solve", "link.txt", "--output", "link.txt", "--overwrite", "--max-iterations", "2",
                       "--verbose", "0")
    assert code == 0, err
    assert (case / "link.txt").is_symlink() and os.readlink(case / "link.txt") == "t.txt", "the link is kept"
    assert read_bal(case / "t.txt").num_observations == 19
    assert not [p for p in case.iterdir() if ".tmp" in p.name], "no temporary file is left"


def test_an_output_link_writes_its_target(case, capsys):
    (case / "out-link.txt").symlink_to("target.txt")
    code, err, _ = run(capsys, "perturb", "t.txt", "--point-sigma", "0.1", "--camera-sigma", "0.1", "--output",
                       "out-link.txt")
    assert code == 0, err
    assert (case / "out-link.txt").is_symlink() and read_bal(case / "target.txt").num_observations == 19


# --------------------------------------------------------------------------------------------
# 3. Writes: the solution first; a failing report never costs it; interrupted writes leave
#    the old file and no temporary file.
# --------------------------------------------------------------------------------------------


def _disk_full(*args, **kwargs):
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize("flag, target", [("--report-json", "_write_json"), ("--log-csv", "_write_csv")])
def test_a_failing_report_never_costs_the_solution(case, capsys, monkeypatch, flag, target):
    import sbax.cli

    monkeypatch.setattr(sbax.cli, target, _disk_full)
    before = snapshot(case)
    code, err, _ = run(capsys, "solve", "t.txt", "--max-iterations", "3", "--verbose", "0", "--output", "ok.txt",
                       "--report-json", "r.json", "--log-csv", "l.csv")
    assert code == 2
    assert err == [f"sbax: error: cannot write {flag} {'r.json' if flag == '--report-json' else 'l.csv'}: "
                   "No space left on device"]
    assert read_bal(case / "ok.txt").num_observations == 19, "the refined solution is written"
    other = "l.csv" if flag == "--report-json" else "r.json"
    assert (case / other).exists(), "the other side output is written too"
    after = snapshot(case)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == {"ok.txt", other}


def test_the_solution_is_written_before_the_reports(case, capsys, monkeypatch):
    import sbax.cli

    order = []
    real_json, real_csv = sbax.cli._write_json, sbax.cli._write_csv
    import sbax.io.formats

    real_save = sbax.io.formats.save_scene
    monkeypatch.setattr(sbax.io.formats, "save_scene", lambda *a, **k: (order.append("output"), real_save(*a, **k)))
    monkeypatch.setattr(sbax.cli, "_write_json", lambda *a: (order.append("report"), real_json(*a)))
    monkeypatch.setattr(sbax.cli, "_write_csv", lambda *a: (order.append("log"), real_csv(*a)))
    code, err, _ = run(capsys, "solve", "t.txt", "--max-iterations", "2", "--verbose", "0", "--output", "o.txt",
                       "--report-json", "r.json", "--log-csv", "l.csv")
    assert code == 0, err
    assert order == ["output", "report", "log"]


def _interrupting():
    def write(*args, **kwargs):
        out = next(a for a in args if isinstance(a, (str, os.PathLike)))
        Path(out).write_bytes(b"half of a picture")  # the temporary file, half written
        raise KeyboardInterrupt

    return write


@pytest.mark.parametrize("command, module, name, output", [
    ("view", "sbax.viz.html", "write_view_html", "v.html"),
    ("plot-scene", "sbax.viz.figures", "save_figure", "v.png"),
    ("plot-errors", "sbax.viz.figures", "save_figure", "v.png"),
    ("plot-clusters", "sbax.viz.figures", "save_figure", "v.png"),
])
def test_an_interrupted_picture_leaves_the_old_file_and_no_temporary(case, capsys, monkeypatch, command, module, name,
                                                                     output):
    import importlib

    (case / output).write_bytes(b"the previous picture")
    mod = importlib.import_module(module)
    monkeypatch.setattr(mod, name, _interrupting())
    before = snapshot(case)
    code, err, _ = run(capsys, command, "t.txt", "--output", output)
    assert code == 130 and err == ["sbax: interrupted (SIGINT)"]
    assert snapshot(case) == before, "the old picture is kept and the temporary file removed"


def test_an_interrupted_scene_write_leaves_the_old_file(case, capsys, monkeypatch):
    import sbax.io.bal

    (case / "o.txt").write_bytes(b"the previous result")
    real = sbax.io.bal.format_rows
    calls = []

    def format_rows(f, fmt, values, chunk=65536):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(f, fmt, values, chunk)

    monkeypatch.setattr(sbax.io.bal, "format_rows", format_rows)
    before = snapshot(case)
    code, err, _ = run(capsys, "perturb", "t.txt", "--point-sigma", "0.1", "--camera-sigma", "0.1", "--output", "o.txt")
    assert code == 130 and err == ["sbax: interrupted (SIGINT)"]
    assert snapshot(case) == before


# --------------------------------------------------------------------------------------------
# 4. Verified checkpoints: a bad one is one line and exit 2, never a silent resume.
# --------------------------------------------------------------------------------------------

CK_ARGS = ["--max-iterations", "3", "--verbose", "0", "--function-tolerance", "0", "--gradient-tolerance", "0",
           "--parameter-tolerance", "0"]


@pytest.fixture(scope="module")
def checkpoint_bytes(sources, tmp_path_factory) -> bytes:
    """state.pt of a 3-iteration solve of the synthetic scene (made once)."""
    folder = tmp_path_factory.mktemp("ck")
    shutil.copy(sources / "s.txt", folder / "s.txt")
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        assert main(["solve", "s.txt", *CK_ARGS, "--checkpoint", "ck"]) == 0
    finally:
        os.chdir(cwd)
    return (folder / "ck" / "state.pt").read_bytes()


def _payload(data: bytes):
    return torch.load(io.BytesIO(data[data.index(b"\n", len(STATE_HEADER)) + 1:]), weights_only=True)


def _resign(payload) -> bytes:
    """The checkpoint a forger writes: a changed payload with its checksum recomputed."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    body = buffer.getvalue()
    return STATE_HEADER + f"sha256 {hashlib.sha256(body).hexdigest()} {len(body)}\n".encode() + body


def _edit(path: tuple, value):
    def apply(payload):
        node = payload["state"]
        for key in path[:-1]:
            node = node[key]
        if value is _DELETE:
            del node[path[-1]]
        else:
            node[path[-1]] = value(node[path[-1]]) if callable(value) else value
        return payload

    return apply


_DELETE = object()


def _scaled_cost(payload):
    """Cost and records agree, but not with the values: the recomputed cost catches it."""
    state = payload["state"]
    state["cost"] *= 0.01
    state["records"][-1]["cost"] = state["cost"]
    return payload


def _moved_points(payload):
    payload["state"]["values"]["points"] = payload["state"]["values"]["points"] + 1e-3
    return payload


FORGED = [
    ("strategy lacking radius", _edit(("strategy", "radius"), _DELETE),
     "damaged checkpoint: strategy must hold a float radius"),
    ("radius stored as an int", _edit(("strategy", "radius"), 10000), "strategy must hold a float radius"),
    ("values stored as an int", _edit(("values", "points"), 5), "values['points'] must be a tensor, found int"),
    ("values of integers", _edit(("values", "points"), lambda t: t.to(torch.int64)),
     "values['points'] must hold floating-point numbers"),
    ("values with NaN", _edit(("values", "cameras"), lambda t: t * float("nan")),
     "values['cameras'] holds non-finite numbers"),
    ("values of the wrong shape", _edit(("values", "points"), lambda t: t[:-1]), "scaling['points'] has shape"),
    ("scaling of the wrong shape", _edit(("scaling", "cameras"), lambda t: t[:, :6]), "scaling['cameras'] has shape"),
    ("scaling negative", _edit(("scaling", "cameras"), lambda t: -t), "scaling['cameras'] must be positive"),
    ("negative iteration", _edit(("iteration",), -5), "iteration must be a non-negative integer, found -5"),
    ("iteration past the records", _edit(("iteration",), 7), "records must list iterations 0..7"),
    ("iteration as a float", _edit(("iteration",), 3.0), "iteration must be a non-negative integer"),
    ("cost as an int", _edit(("cost",), 1), "cost must be a finite non-negative float"),
    ("cost NaN", _edit(("cost",), float("nan")), "cost must be a finite non-negative float"),
    ("cost above the initial", _edit(("cost",), lambda c: c * 1e6), "above the initial cost"),
    ("cost not the values'", _scaled_cost, "is not the cost of the stored values"),
    ("values not the cost's", _moved_points, "is not the cost of the stored values"),
    ("negative elapsed time", _edit(("elapsed_s",), -1.0), "elapsed_s must be a finite non-negative float"),
    ("invalid steps past the limit", _edit(("num_consecutive_invalid_steps",), 99), "above the limit"),
    ("radius past the maximum", _edit(("strategy", "radius"), 1e300), "above the largest allowed"),
    ("a Dog-leg strategy in an LM solve",
     _edit(("strategy",), {"radius": 1.0, "mu": 1e-8, "mu_at_prepare": 1e-8, "reuse": False}),
     "LevenbergMarquardtStrategy keeps"),
    ("records not a list", _edit(("records",), {}), "records must list iterations"),
    ("a record of another iteration", _edit(("records",), lambda r: [r[1]] + r[1:]),
     "records[0] is not the record of iteration 0"),
    ("an unknown record field", _edit(("records",), lambda r: [dict(r[0], bogus=1.0)] + r[1:]),
     "records[0] is not the record"),
    ("version 9", _edit(("version",), 9), "unsupported trust-region state version 9"),
    ("phase times as a list", _edit(("phase_times",), []), "phase_times must be a dict of dicts"),
    ("clustering labels of strings", _edit(("components",), {"clustering": {"labels": ["a"], "iteration": 1}}),
     "components['clustering']['labels'] must be a list of non-negative integers"),
    ("clustering of the wrong size", _edit(("components",), {"clustering": {"labels": [0, 0], "iteration": 1}}),
     "the saved clustering has 2 labels for 5 cameras"),
    ("the fingerprint replaced", lambda p: dict(p, fingerprint=[1]), "expected {'state': ..., 'fingerprint': ...}"),
    ("not a dict", lambda p: [1, 2, 3], "expected {'state': ..., 'fingerprint': ...}"),
]


def _damaged_bytes(data: bytes) -> list[tuple[str, bytes, str]]:
    body_at = data.index(b"\n", len(STATE_HEADER)) + 1
    points = _payload(data)["state"]["values"]["points"].numpy().tobytes()
    tensor_at = data.index(points) + len(points) // 2  # inside the stored points, not the zip directory
    flip = lambda d, k: d[:k] + bytes([d[k] ^ 0x10]) + d[k + 1:]  # noqa: E731
    old = data[body_at:]
    return [
        ("8 bytes flipped inside a tensor",
         data[:tensor_at] + bytes(b ^ 0xFF for b in data[tensor_at:tensor_at + 8]) + data[tensor_at + 8:],
         "the SHA-256 of the state does not match"),
        ("a bit of the zip directory", flip(data, len(data) - 30), "the SHA-256 of the state does not match"),
        ("a digit of the checksum",
         data[:len(STATE_HEADER) + 10] + bytes([data[len(STATE_HEADER) + 10] ^ 1]) + data[len(STATE_HEADER) + 11:],
         "the SHA-256 of the state does not match"),
        ("the magic line", flip(data, 2), "not a readable sbax checkpoint (no sbax checkpoint header)"),
        ("truncated", data[:-100], "the header says"),
        ("a byte appended", data + b"\0", "the header says"),
        ("the checksum line garbled", STATE_HEADER + b"md5 abc\n" + old, "the checksum line is not"),
        ("empty", b"", "not a readable sbax checkpoint"),
        ("an old checkpoint without checksum", old, "written by an sbax without checksums"),
        ("a zip that is not a checkpoint", b"PK\x03\x04 not a checkpoint", "written by an sbax without checksums"),
    ]


def _resume(capsys, case: Path, data: bytes, words: str):
    (case / "ck").mkdir(exist_ok=True)
    (case / "ck" / "state.pt").write_bytes(data)
    line = refused(capsys, case, ["solve", "s.txt", *CK_ARGS, "--max-iterations", "6", "--resume", "ck", "--output",
                                  "o.txt", "--report-json", "r.json"], words)
    assert "state.pt" in line
    assert not (case / "o.txt").exists() and not (case / "r.json").exists()


@pytest.mark.parametrize("name, forge, words", FORGED, ids=[f[0] for f in FORGED])
def test_a_forged_checkpoint_is_refused(case, capsys, checkpoint_bytes, name, forge, words):
    _resume(capsys, case, _resign(forge(_payload(checkpoint_bytes))), words)


@pytest.mark.parametrize("index", range(10))
def test_a_damaged_checkpoint_is_refused(case, capsys, checkpoint_bytes, index):
    name, data, words = _damaged_bytes(checkpoint_bytes)[index]
    _resume(capsys, case, data, words)


def test_a_checkpoint_that_is_a_fifo_is_refused(case, capsys):
    (case / "ck").mkdir()
    os.mkfifo(case / "ck" / "state.pt")
    refused(capsys, case, ["solve", "s.txt", *CK_ARGS, "--resume", "ck"], "state.pt is a FIFO, not a regular file")


def test_a_sound_checkpoint_resumes_verified(case, capsys, checkpoint_bytes):
    (case / "ck").mkdir()
    (case / "ck" / "state.pt").write_bytes(checkpoint_bytes)
    code, err, _ = run(capsys, "solve", "s.txt", *CK_ARGS, "--max-iterations", "5", "--resume", "ck", "--report-json",
                       "r.json")
    assert code == 0, err
    assert any("resuming ck at iteration 3" in line and "(verified)" in line for line in err), err
    report = json.loads((case / "r.json").read_text())
    assert report["resumed_from"]["iteration"] == 3 and report["num_iterations"] == 5


# --------------------------------------------------------------------------------------------
# 5. Bounded reads: regular files only, bombs refused; empty scenes named.
# --------------------------------------------------------------------------------------------


def _bombs(case: Path) -> None:
    os.mkfifo(case / "fifo.txt")
    os.mkfifo(case / "fifo.bin")
    os.mkfifo(case / "fifo.json")
    (case / "zero.txt").symlink_to("/dev/zero")
    (case / "gone.txt").symlink_to("nothing-here.txt")
    header = b"100000000 100000000 100000000\n"
    (case / "bomb.txt.gz").write_bytes(gzip.compress(header) + gzip.compress(b" " * (1 << 20)) * 64)
    (case / "bomb.txt.bz2").write_bytes(bz2.compress(header) + bz2.compress(b"0\n" * (1 << 19)) * 64)
    tiny = (case / "t.txt").read_bytes()
    (case / "tail.txt.gz").write_bytes(gzip.compress(tiny) + gzip.compress(b"0\n" * (1 << 19)) * 64)
    model = case / "fifo-model"
    shutil.copytree(case / "model", model)
    (model / "cameras.txt").unlink()
    os.mkfifo(model / "cameras.txt")
    (case / "empty.txt").write_bytes(b"0 0 0\n")
    (case / "no-obs.txt").write_bytes(b"2 1 0\n" + b"0\n" * 21)
    camera = b"0 0 0\n1 0 0\n0 1 0\n0 0 1\n0 0 0\n"
    (case / "f0.out").write_bytes(b"# Bundle file v0.3\n2 1\n" + camera * 2
                                  + b"0 0 1\n255 255 255\n2 0 0 1.5 2.5 1 0 3.5 4.5\n")


BAD_READS = [
    (["info", "fifo.txt"], "fifo.txt: is a FIFO (named pipe), not a regular file: only regular files are read"),
    (["info", "fifo.bin"], "fifo.bin: is a FIFO (named pipe), not a regular file"),
    (["info", "/dev/zero"], "/dev/zero: is a character device, not a regular file"),
    (["info", "zero.txt"], "zero.txt: is a character device, not a regular file"),
    (["info", "gone.txt"], "gone.txt: a symbolic link to nothing"),
    (["info", "missing.txt"], "missing.txt: no such file or folder"),
    (["info", "bomb.txt.gz"], "bomb.txt.gz: decompresses to"),
    (["info", "bomb.txt.bz2"], "bomb.txt.bz2: decompresses to more than 32 times its size (a decompression bomb?)"),
    (["info", "tail.txt.gz"], "tail.txt.gz: decompresses to more than"),
    (["info", "fifo-model"], "cameras.txt: is a FIFO (named pipe), not a regular file"),
    (["solve", "fifo.txt", "--verbose", "0"], "fifo.txt: is a FIFO"),
    (["solve", "bomb.txt.gz", "--verbose", "0"], "a decompression bomb"),
    (["check-jacobians", "/dev/zero"], "is a character device"),
    (["view", "fifo.txt", "--output", "v.html"], "fifo.txt: is a FIFO"),
    (["plot-scene", "t.txt", "--compare", "fifo.txt", "--output", "v.png"], "fifo.txt: is a FIFO"),
    (["plot-errors", "t.txt", "bomb.txt.bz2", "--output", "v.png"], "a decompression bomb"),
    (["plot-clusters", "zero.txt", "--output", "v.png"], "is a character device"),
    (["plot", "fifo.json", "--output", "v.png"], "fifo.json: is a FIFO (named pipe), not a regular file"),
    (["plot", "/dev/zero", "--output", "v.png"], "/dev/zero: is a character device"),
    (["perturb", "fifo.txt", "--point-sigma", "1", "--camera-sigma", "1", "--output", "o.txt"], "fifo.txt: is a FIFO"),
    (["info", "empty.txt"], "empty.txt: the scene has no observations (no cameras): nothing to report"),
    (["solve", "empty.txt", "--verbose", "0"],
     "empty.txt: the scene has no observations (no cameras): nothing to solve"),
    (["info", "no-obs.txt"], "no-obs.txt: the scene has no observations: nothing to report"),
    (["solve", "no-obs.txt", "--verbose", "0", "--output", "o.txt"],
     "no-obs.txt: the scene has no observations: nothing to solve"),
    (["check-jacobians", "no-obs.txt"], "no-obs.txt: the scene has no observations: nothing to check"),
    (["view", "empty.txt", "--output", "v.html"],
     "empty.txt: the scene has no observations (no cameras): nothing to draw"),
    (["info", "f0.out"],
     "f0.out: the scene has no observations (no camera is registered: every camera has f = 0; "
     "2 observations dropped with them)"),
    (["solve", "f0.out", "--verbose", "0"],
     "f0.out: the scene has no observations (no camera is registered: every camera has f = 0"),
]


@pytest.mark.parametrize("args, words", BAD_READS, ids=[" ".join(a)[:60] for a, _ in BAD_READS])
def test_bad_reads_are_refused_at_once(case, capsys, args, words):
    _bombs(case)
    import tracemalloc

    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        refused(capsys, case, args, words)
        assert time.perf_counter() - t0 < 20
        assert tracemalloc.get_traced_memory()[1] < 256 << 20, "a bounded read allocated more than 256 MiB"
    finally:
        tracemalloc.stop()


# --------------------------------------------------------------------------------------------
# 6. One number grammar in every reader, whatever the file size, with the right line.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big_bal(tmp_path_factory) -> Path:
    """A BAL file larger than the 1 MiB chunks of the error path (~1.7 MB)."""
    from sbax.synth import SceneKind, SynthSpec, generate_scene

    path = tmp_path_factory.mktemp("big") / "big.txt"
    write_bal(path, generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=20, num_points=12000, seed=0)))
    assert path.stat().st_size > 1 << 20
    return path


def _with_token(data: bytes, line: int, token: bytes) -> bytes:
    lines = data.split(b"\n")
    parts = lines[line - 1].split()
    parts[-1] = token
    lines[line - 1] = b" ".join(parts)
    return b"\n".join(lines)


TOKENS = [b"3_87.12", b"1_0", b"0x10", b"1e", b"+-1", b"\xd9\xa1", b"1.5.2", b"\xef\xbc\x91"]


@pytest.mark.parametrize("size", ["small", "large"])
@pytest.mark.parametrize("where", ["early", "late"])
@pytest.mark.parametrize("token", TOKENS, ids=[t.decode("latin-1") for t in TOKENS])
def test_one_number_grammar_whatever_the_size(case, capsys, big_bal, size, where, token):
    data = (case / "t.txt").read_bytes() if size == "small" else big_bal.read_bytes()
    line = 20 if where == "early" else data.count(b"\n") - 5
    (case / "m.txt").write_bytes(_with_token(data, line, token))
    refused(capsys, case, ["info", "m.txt"], f"sbax: error: m.txt:{line}: expected a number (found ")


@pytest.mark.parametrize("file, line_text, token", [
    ("cameras.txt", 3, b"3_87.12"),
    ("cameras.txt", 3, b"0x10"),
    ("points3D.txt", 4, b"1_0"),
    ("images.txt", 5, b"2_5"),
])
def test_one_number_grammar_in_colmap_text(case, capsys, file, line_text, token):
    path = case / "model" / file
    data = path.read_bytes()
    lines = data.split(b"\n")
    k = [i for i, ln in enumerate(lines) if ln.strip() and not ln.startswith(b"#")][line_text - 3]
    parts = lines[k].split(b" ")
    parts[-1 if file == "cameras.txt" else 1] = token
    lines[k] = b" ".join(parts)
    path.write_bytes(b"\n".join(lines))
    line = refused(capsys, case, ["info", "model"], f"{file}:{k + 1}:")
    assert token.decode() in line


def test_the_fast_path_and_the_error_path_agree_on_every_token():
    """Each token alone (fast path) and after a bad token (error path): the same verdict."""
    from sbax.io._text import parse_numbers, to_float

    tokens = ["1", "-1", "+.5", "5.", "1e5", "1E+05", "inf", "-Infinity", "nan", "NaN", "1_0", "0x1p3", "1e", ".",
              "1,5", "١", "１", "--1", "+", "e5", "0b1", "1d5", "nan(1)", "01", "1.5e-3"]
    for token in tokens:
        fast = parse_numbers(token.encode("utf-8"))
        try:
            slow = [to_float(token)]
        except ValueError:
            slow = []
        assert len(fast) == len(slow), token
        mixed = parse_numbers(f"1 2 {token} 4 bad".encode("utf-8"))
        assert mixed.size == (4 if slow else 2), token


# --------------------------------------------------------------------------------------------
# 7. SIGTERM as Ctrl-C: the best point written, the report says why, the checkpoint kept, 143.
# --------------------------------------------------------------------------------------------


def test_sigterm_in_the_loop_ends_like_ctrl_c(case, capsys, monkeypatch):
    """A real SIGTERM sent to this process at iteration 2 (from the checkpoint writer)."""
    from sbax.checkpoint import Checkpointer

    real = Checkpointer.__call__

    def call(self, state):
        real(self, state)
        if state.iteration == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(Checkpointer, "__call__", call)
    code, err, _ = run(capsys, "solve", "s.txt", *CK_ARGS, "--max-iterations", "20", "--checkpoint", "ck",
                       "--output", "o.txt", "--report-json", "r.json")
    assert code == 143, err
    assert err[-1] == "sbax: interrupted (SIGTERM); the best point reached is kept in o.txt, r.json, ck"
    report = json.loads((case / "r.json").read_text())
    assert report["termination_type"] == "USER_INTERRUPT" and "SIGTERM" in report["message"]
    assert report["num_iterations"] == 2 and report["usable"] is True
    from sbax.cli import scene_statistics

    assert scene_statistics(read_bal(case / "o.txt"))["initial_cost"] == pytest.approx(report["final_cost"], rel=1e-12)
    monkeypatch.setattr(Checkpointer, "__call__", real)
    code, err, _ = run(capsys, "solve", "s.txt", *CK_ARGS, "--max-iterations", "4", "--resume", "ck", "--report-json",
                       "r2.json")
    assert code == 0, err
    assert json.loads((case / "r2.json").read_text())["resumed_from"]["iteration"] == 2


def test_sigterm_outside_the_loop_exits_143_with_no_temporary(case, capsys, monkeypatch):
    import sbax.io.bal

    real = sbax.io.bal.format_rows

    def format_rows(f, fmt, values, chunk=65536):
        os.kill(os.getpid(), signal.SIGTERM)
        real(f, fmt, values, chunk)

    monkeypatch.setattr(sbax.io.bal, "format_rows", format_rows)
    before, handler = snapshot(case), signal.getsignal(signal.SIGTERM)
    code, err, _ = run(capsys, "perturb", "t.txt", "--point-sigma", "0.1", "--camera-sigma", "0.1", "--output", "o.txt")
    assert code == 143 and err == ["sbax: interrupted (SIGTERM)"]
    assert snapshot(case) == before
    assert signal.getsignal(signal.SIGTERM) is handler, "the handler is restored after the command"


def test_sigterm_to_a_running_solve(case):
    """The real thing: ``python -m sbax.cli solve`` stopped with SIGTERM by another process."""
    from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene

    truth = generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=20, num_points=2000, seed=2))
    write_bal(case / "m.txt", perturb_scene(truth, point_sigma=0.1, camera_sigma=0.1, seed=3))
    proc = subprocess.Popen([sys.executable, "-m", "sbax.cli", "solve", "m.txt", *CK_ARGS, "--max-iterations", "500",
                             "--checkpoint", "ck", "--output", "o.txt", "--report-json", "r.json", "--no-progress"],
                            cwd=case, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    info = case / "ck" / "checkpoint.json"
    limit = time.monotonic() + 120
    while time.monotonic() < limit and proc.poll() is None:
        if info.exists() and json.loads(info.read_text())["iteration"] >= 2:
            break
        time.sleep(0.005)
    # Stopped first, so the signal lands while the loop runs (a fast machine may otherwise finish
    # the solve between the check and the signal).
    proc.send_signal(signal.SIGSTOP)
    assert proc.poll() is None, f"the solve ended before checkpoint 2 (rc={proc.returncode})"
    proc.send_signal(signal.SIGTERM)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "Traceback" not in err
    assert "interrupted (SIGTERM); the best point reached is kept in o.txt, r.json, ck" in err
    report = json.loads((case / "r.json").read_text())
    assert report["termination_type"] == "USER_INTERRUPT" and "Interrupted (SIGTERM)" in report["message"]
    assert read_bal(case / "o.txt").num_observations == report["num_observations"]
    assert (case / "ck" / "state.pt").exists()
    assert not [p for p in case.rglob("*.tmp*")], "no temporary file is left"


def test_an_interrupted_colmap_write_leaves_no_half_model(case, capsys, monkeypatch):
    """A new COLMAP folder appears whole or not at all (written beside it, then renamed)."""
    import sbax.io.colmap

    real = sbax.io.colmap.atomic_write_bytes
    calls = []

    def write(path, payload):
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(path, payload)

    monkeypatch.setattr(sbax.io.colmap, "atomic_write_bytes", write)
    before = snapshot(case)
    code, err, _ = run(capsys, "solve", "model", "--max-iterations", "1", "--verbose", "0", "--output", "refined")
    assert code == 130 and err == ["sbax: interrupted (SIGINT)"]
    assert snapshot(case) == before, "no half-written model and no temporary folder"
    monkeypatch.setattr(sbax.io.colmap, "atomic_write_bytes", real)
    code, err, _ = run(capsys, "solve", "model", "--max-iterations", "1", "--verbose", "0", "--output", "refined")
    assert code == 0, err
    assert sorted(p.name for p in (case / "refined").iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
