"""What a new user meets first: the version, the help, closed pipes, a read-only install, and
kernels that are compiled before a solve's clock starts (issue: a fresh machine passes)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import sbax
from sbax.cli import build_parser, main
from tests.conftest import DATA, REPO, require

SRC = REPO / "src"
TINY_BAL = DATA / "tiny" / "dubrovnik-3-7-pre.txt"


def _env(**changes) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE")}
    env.update(changes)
    return env


def _sbax(*args, env=None, **kwargs):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, **kwargs)


def test_version_on_the_command_line_and_in_the_package():
    done = _sbax("--version")
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"sbax {sbax.__version__}")
    assert sbax.__version__ and sbax.__version__ != "0+unknown", "the package is installed (pip install -e .)"


def test_report_json_names_the_version_commit_and_command(tmp_path, capsys):
    path = require(TINY_BAL)
    report = tmp_path / "r.json"
    assert main(["solve", str(path), "--verbose", "0", "--report-json", str(report)]) == 0
    got = json.loads(report.read_text())
    assert got["sbax_version"] == sbax.__version__
    assert "commit" in got and "command_line" in got
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # a checkout: the commit it runs from
        assert got["commit"].startswith(head.stdout.strip())


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_option_has_a_help_line_and_shows_its_default():
    for name, parser in _subcommands().items():
        text = "".join(parser.format_help().split())  # argparse wraps lines, also inside words at hyphens
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"sbax {name}: {action.option_strings or action.dest} has no help text"
            if action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
                shown = "".join(f"(default: {action.default})".split())
                assert shown in text, f"sbax {name} {action.option_strings[0]}: default not shown"


@pytest.mark.parametrize("closed", ["stdout", "stderr", "both"])
def test_a_closed_pipe_does_not_lose_the_solve(tmp_path, closed):
    """`sbax solve … | head -2`: the reader goes away; the outputs are written all the same."""
    path = require(TINY_BAL)
    out, report, ck = tmp_path / "out.txt", tmp_path / "r.json", tmp_path / "ck"
    cmd = [sys.executable, "-m", "sbax.cli", "solve", str(path), "--max-iterations", "20", "--output", str(out),
           "--report-json", str(report), "--checkpoint", str(ck), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    keep = []
    for name in ("stdout", "stderr"):
        stream = getattr(proc, name)
        if closed in (name, "both"):
            if name == "stdout":
                stream.readline()  # head -1: the reader takes a line and goes
            stream.close()
        else:
            keep.append(stream)
    rest = [s.read() for s in keep]
    rc = proc.wait(timeout=300)
    assert rc == 0, rest
    assert out.exists() and report.exists() and (ck / "state.pt").exists()
    termination = json.loads(report.read_text())["termination_type"]
    assert termination in ("CONVERGENCE", "NO_CONVERGENCE"), "the solve ran to its end"
    for text in rest:
        assert "Traceback" not in text and "BrokenPipe" not in text, text


def test_info_into_a_closed_pipe_ends_quietly():
    path = require(TINY_BAL)
    proc = subprocess.Popen([sys.executable, "-m", "sbax.cli", "info", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 0
    assert "Traceback" not in err, err


def _read_only_copy(tmp_path: Path) -> Path:
    """A copy of the package that nothing can be cached beside: every package folder's
    ``__pycache__`` is a plain file (so no process, root included, can create it), and all of it is
    read-only."""
    site = tmp_path / "site"
    shutil.copytree(SRC / "sbax", site / "sbax", ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nb[ci]"))
    for folder in [site / "sbax", *(p for p in (site / "sbax").rglob("*") if p.is_dir())]:
        (folder / "__pycache__").write_text("not a folder\n")
    for p in sorted(site.rglob("*"), reverse=True):
        p.chmod(0o444 if p.is_file() else 0o555)
    return site


def _not_a_folder(tmp_path: Path) -> Path:
    blocker = tmp_path / "blocker"
    blocker.write_text("a file\n")
    return blocker / "home"  # no one can create anything below a plain file


def _run_from(site: Path, env: dict, tmp_path: Path, *args):
    """``sbax ARGS`` with the package imported from ``site`` (the kernels compile there: the
    reprojection kernel and a few more for a dense solve)."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import sbax; assert sbax.__file__.startswith(sys.argv[1]), "
            "sbax.__file__; from sbax.cli import main; sys.exit(main(sys.argv[2:]))")
    return subprocess.run([sys.executable, "-c", code, str(site), *map(str, args)], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=600)


def test_read_only_install_caches_kernels_in_the_user_cache(tmp_path):
    site = _read_only_copy(tmp_path)
    cache = tmp_path / "user-cache"
    # a solve (``info`` computes its residuals with NumPy and compiles nothing)
    done = _run_from(site, _env(HOME=str(_not_a_folder(tmp_path)), XDG_CACHE_HOME=str(cache)), tmp_path,
                     "solve", require(TINY_BAL), "--linear-solver", "dense", "--max-iterations", "2", "--verbose", "0",
                     "--no-progress", "--report-json", tmp_path / "report.json")
    try:
        assert done.returncode == 0, done.stderr
        assert (tmp_path / "report.json").is_file()
        assert "cannot cache" not in done.stderr and "no writable folder" not in done.stderr, done.stderr
        assert list((cache / "numba").rglob("*.nbi")), "the kernels are cached in $XDG_CACHE_HOME/numba"
    finally:
        for p in site.rglob("*"):
            p.chmod(0o755)


def test_nothing_writable_compiles_in_memory_with_one_warning(tmp_path):
    site = _read_only_copy(tmp_path)
    nowhere = _not_a_folder(tmp_path)
    out = tmp_path / "out.txt"
    done = _run_from(site, _env(HOME=str(nowhere), XDG_CACHE_HOME=str(nowhere / ".cache")), tmp_path,
                     "solve", require(TINY_BAL), "--linear-solver", "dense", "--verbose", "0", "--output", out)
    try:
        assert done.returncode == 0, done.stderr
        assert out.exists()
        assert "Traceback" not in done.stderr, done.stderr
        warnings = [line for line in done.stderr.splitlines() if "no writable folder for numba" in line]
        assert len(warnings) == 1, done.stderr
    finally:
        for p in site.rglob("*"):
            p.chmod(0o755)


def _sbax_dispatchers():
    """Every numba kernel sbax has imported, and how many signatures each holds compiled."""
    from numba.core.registry import CPUDispatcher

    found = {}
    for name, module in list(sys.modules.items()):
        if not name.startswith("sbax"):
            continue
        for attr, value in list(vars(module).items()):
            if isinstance(value, CPUDispatcher):
                found[f"{name}.{attr}"] = value
    return found


@pytest.mark.parametrize("extra", [[], ["--linear-solver", "iterative-schur"],
                                   ["--method", "stba", "--max-cluster-size", "10"],
                                   # Γ = ∞: one cluster, float64 cluster matrices beside float32's default
                                   ["--method", "stba", "--max-cluster-size", "0"],
                                   ["--method", "ddlm", "--num-clusters", "3", "--max-epochs", "2"],
                                   ["--dtype", "float32"]])
@pytest.mark.parametrize("colmap", [False, True], ids=["bal", "colmap"])
def test_the_solve_clock_holds_no_compilation(ladybug_subset, extra, colmap, monkeypatch, tmp_path):
    """After the command line's warm-up the solve itself compiles nothing: the kernels it calls
    hold every signature it needs before its clock starts (also for a COLMAP model, whose warm-up
    scene has the model's own layout)."""
    import sbax.solver as solver_module
    from sbax.warmup import warm_up_solve

    compiled_in_solve = {}
    real_solve, real_warm_up = solver_module.solve, warm_up_solve
    solving = {"now": False}

    def counting_solve(*args, **kwargs):
        if solving["now"]:  # the warm-up's own tiny solve
            return real_solve(*args, **kwargs)
        before = {k: len(d.overloads) for k, d in _sbax_dispatchers().items()}
        result = real_solve(*args, **kwargs)
        after = {k: len(d.overloads) for k, d in _sbax_dispatchers().items()}
        compiled_in_solve.update({k: n - before.get(k, 0) for k, n in after.items() if n > before.get(k, 0)})
        return result

    def flagged_warm_up(*args, **kwargs):
        solving["now"] = True
        try:
            return real_warm_up(*args, **kwargs)
        finally:
            solving["now"] = False

    monkeypatch.setattr(solver_module, "solve", counting_solve)
    monkeypatch.setattr("sbax.warmup.warm_up_solve", flagged_warm_up)
    path = ladybug_subset
    if colmap:  # the same scene as a COLMAP model: poses, intrinsics and points, not BAL's merged cameras
        path = tmp_path / "colmap"
        path.mkdir()
        assert main(["convert", str(ladybug_subset), str(path)]) == 0
    if colmap and "stba" in extra:
        extra = [*extra, "--fix-intrinsics"]  # STBA solves shared intrinsics as one small group; here each image has its own
    assert main(["solve", str(path), "--max-iterations", "3", "--verbose", "0", *extra]) == 0
    assert not compiled_in_solve, f"compiled inside the solve's clock: {compiled_in_solve}"


_AFTER_SET_UP = """
import sys
from numba.core.registry import CPUDispatcher

def overloads():
    return {f"{n}.{a}": len(v.overloads) for n, m in list(sys.modules.items()) if n.startswith("sbax")
            for a, v in list(vars(m).items()) if isinstance(v, CPUDispatcher)}

from sbax.warmup import warm_up_all
warm_up_all(report=lambda line: None)
before = overloads()
from sbax.cli import main
assert main(["solve", *sys.argv[1:], "--max-iterations", "2", "--verbose", "0"]) == 0
after = overloads()
print({k: n - before.get(k, 0) for k, n in after.items() if n != before.get(k, 0)})
"""


@pytest.mark.parametrize("extra", [["--linear-solver", "iterative-schur", "--jacobian-dtype", "float32"],
                                   ["--linear-solver", "sparse-schur", "--jacobian-dtype", "float32"],
                                   ["--fix-intrinsics", "--jacobian-dtype", "float32"]])
def test_set_up_warm_up_leaves_nothing_to_compile(ladybug_subset, extra):
    """After ``sbax warm-up`` (the set-up's, in a fresh process) a solve compiles no kernel at all, not
    even in its own warm-up: a kernel compiled there would still be paid for in seconds and, since
    LLVM keeps its memory, in the solve's peak (about 150 MB; float32 storage had eight kernels missing)."""
    proc = subprocess.run([sys.executable, "-c", _AFTER_SET_UP, str(ladybug_subset), *extra], capture_output=True,
                          text=True, timeout=1800, cwd=REPO)  # a cold cache compiles everything: minutes
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1] == "{}", proc.stdout[-2000:]
