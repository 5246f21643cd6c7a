"""Ceres Solver peer for the benchmark: build and run ``bench/ceres/ceres_bal_driver``.

The driver is a small C++ program of our own (``bench/ceres/ceres_bal_driver.cc``) that
solves a BAL problem with Ceres (Snavely camera model, autodiff, points eliminated first
for Schur solvers) and writes a JSON record of the solve. This module builds it with
CMake against the system Ceres (Debian ``libceres-dev``) and runs it in its own process.

* The driver reads plain-text BAL only; :func:`run_ceres` decompresses ``.bz2``/``.gz``
  input to a temporary file first.
* ``threads`` is passed to Ceres's ``Solver::Options::num_threads`` (Jacobian evaluation
  and the Schur eliminator; CHOLMOD/BLAS threading is not controlled by it).
* ``num_iterations`` is Ceres's own count, ``num_successful_steps + num_unsuccessful_steps``,
  and Ceres counts iteration 0 (the initial evaluation) as a successful step: a solve whose
  last iteration is number 31 reports 32. ``iterations`` lists iteration 0 too.
* Peak memory: Linux carries a parent's RSS high-water mark over fork/vfork + exec into the
  child's ``ru_maxrss``, so ``os.wait4``'s figure is at least the *calling* Python process's
  peak. ``peak_rss_mb`` is therefore the driver's own ``VmHWM`` (it reads
  ``/proc/self/status`` at the end of the solve); ``wait4_maxrss_mb`` keeps the ``wait4``
  figure, and ``peak_rss_mb`` falls back to it if ``VmHWM`` is unavailable.
"""

from __future__ import annotations

import bz2
import fcntl
import gzip
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from sbax.bench.paths import project_root
from sbax.errors import SbaxInputError

__all__ = ["build_ceres_driver", "run_ceres", "ceres_available", "source_dir"]

BINARY_NAME = "ceres_bal_driver"
CERES_HEADER = Path("/usr/include/ceres/ceres.h")
LINEAR_SOLVERS = ("sparse_schur", "iterative_schur", "dense_schur", "sparse_normal_cholesky", "cgnr")
PRECONDITIONERS = ("jacobi", "schur_jacobi", "cluster_jacobi", "cluster_tridiagonal")
_CHOICES = {
    "linear_solver": LINEAR_SOLVERS,
    "preconditioner": PRECONDITIONERS + (None,),
    "trust_region": ("levenberg_marquardt", "dogleg"),
    "dogleg": ("traditional", "subspace"),
    "sparse_library": ("suite_sparse", "eigen_sparse"),
}


def source_dir() -> Path:
    """The folder holding ``ceres_bal_driver.cc`` and its ``CMakeLists.txt``."""
    return project_root() / "bench" / "ceres"


def _default_build_dir() -> Path:
    # Editable install / source checkout: <repo>/build/ceres (git-ignored); otherwise a cache.
    if (source_dir() / "ceres_bal_driver.cc").is_file() and (project_root() / "pyproject.toml").is_file():
        return project_root() / "build" / "ceres"
    return Path.home() / ".cache" / "sbax" / "ceres"


def ceres_available() -> bool:
    """Whether cmake, a C++ compiler and the Ceres headers are present (a cheap check)."""
    have_cxx = any(shutil.which(c) for c in ("c++", "g++", "clang++"))
    return bool(shutil.which("cmake")) and have_cxx and CERES_HEADER.is_file()


def build_ceres_driver(build_dir: Path | None = None) -> Path:
    """Configure and build the driver (Release, ``-O3 -DNDEBUG``); return the binary's path.

    Rebuilds only when ``ceres_bal_driver.cc`` or ``CMakeLists.txt`` is newer than the
    binary. Concurrent callers are serialised with a lock file in ``build_dir``. Raises
    ``RuntimeError`` when cmake, the sources or Ceres are missing, or the build fails.
    """
    src = source_dir()
    cc, cmakelists = src / "ceres_bal_driver.cc", src / "CMakeLists.txt"
    if not cc.is_file() or not cmakelists.is_file():
        raise RuntimeError(f"Ceres driver sources not found in {src} (needs a source checkout of sbax)")
    cmake = shutil.which("cmake")
    if cmake is None:
        raise RuntimeError("cmake not found on PATH; install cmake and libceres-dev to build the Ceres peer")
    build = Path(build_dir) if build_dir is not None else _default_build_dir()
    build.mkdir(parents=True, exist_ok=True)
    binary = build / BINARY_NAME
    newest_src = max(cc.stat().st_mtime, cmakelists.stat().st_mtime)
    with open(build / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if binary.is_file() and binary.stat().st_mtime >= newest_src:
            return binary
        steps = [
            [cmake, "-S", str(src), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"],
            [cmake, "--build", str(build), "--target", BINARY_NAME],
        ]
        for cmd in steps:
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                log = (proc.stdout + proc.stderr).strip().splitlines()
                hint = ""
                if any("Ceres" in line for line in log) and cmd is steps[0]:
                    hint = " (is libceres-dev installed?)"
                tail = "\n".join(log[-25:])
                raise RuntimeError(f"building the Ceres driver failed{hint}: {' '.join(cmd)}\n{tail}")
        if not binary.is_file():
            raise RuntimeError(f"cmake reported success but {binary} is missing")
        binary.touch()  # make the mtime check hold even if make found nothing to do
        return binary


def _plain_input(path: Path, tmp: Path) -> Path:
    opener = {".bz2": bz2.open, ".gz": gzip.open}.get(path.suffix.lower())
    if opener is None:
        return path
    out = tmp / path.with_suffix("").name
    with opener(path, "rb") as fin, open(out, "wb") as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)
    return out


# Debian's libceres links ATLAS's libf77blas first, so its CHOLMOD would call ATLAS's dgemm/dsyrk/dtrsm
# while sbax's CHOLMOD (through scikit-sparse) calls OpenBLAS. Preloading OpenBLAS's libblas makes both
# follow the same system BLAS (checked with LD_DEBUG=bindings).
OPENBLAS_LIBBLAS = Path("/usr/lib/x86_64-linux-gnu/openblas-pthread/libblas.so.3")


def ceres_environment() -> dict[str, str]:
    """The driver's environment: ours, with OpenBLAS preloaded when it is installed."""
    env = dict(os.environ)
    if OPENBLAS_LIBBLAS.exists():
        env["LD_PRELOAD"] = ":".join(p for p in (str(OPENBLAS_LIBBLAS), env.get("LD_PRELOAD", "")) if p)
    return env


def _wait(proc: subprocess.Popen, timeout_s: float | None) -> tuple[int, object, bool]:
    """Reap ``proc`` with ``os.wait4`` (its own rusage); kill it after ``timeout_s``."""
    if timeout_s is None:
        _, status, ru = os.wait4(proc.pid, 0)
        return status, ru, False
    deadline = time.perf_counter() + timeout_s
    delay = 1e-4
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid == proc.pid:
            return status, ru, False
        if time.perf_counter() >= deadline:
            os.kill(proc.pid, signal.SIGKILL)  # safe: not reaped yet, so the pid is still ours
            _, status, ru = os.wait4(proc.pid, 0)
            return status, ru, True
        time.sleep(delay)
        delay = min(2 * delay, 5e-3)


def run_ceres(
    input_path: str | os.PathLike,
    *,
    linear_solver: str,
    preconditioner: str | None = None,
    trust_region: str = "levenberg_marquardt",
    loss: str = "trivial",
    max_iterations: int = 100,
    function_tolerance: float = 1e-6,
    gradient_tolerance: float = 1e-10,
    parameter_tolerance: float = 1e-8,
    threads: int = 2,
    timeout_s: float | None = None,
    output_json: str | os.PathLike | None = None,
    dogleg: str = "traditional",
    sparse_library: str = "suite_sparse",
    max_solver_time_s: float | None = None,
    output_bal: str | os.PathLike | None = None,
    build_dir: Path | None = None,
) -> dict:
    """Solve one BAL problem with Ceres in a child process; return the driver's JSON record.

    ``linear_solver``: sparse_schur, iterative_schur, dense_schur, sparse_normal_cholesky or
    cgnr. ``preconditioner`` (iterative solvers only; default schur_jacobi, jacobi for cgnr):
    jacobi, schur_jacobi, cluster_jacobi, cluster_tridiagonal. ``loss``: trivial or
    ``NAME:SCALE`` with NAME in huber, cauchy, soft_l1, tukey. ``threads`` becomes Ceres's
    ``num_threads``. The record gains ``wall_time_s`` (spawn to reap, decompression
    excluded), ``peak_rss_mb`` (see the module docstring), ``wait4_maxrss_mb``,
    ``brief_report`` (the driver's stdout line) and ``command``.

    Raises ``ValueError`` for an unknown option name (checked before spawning),
    ``SbaxInputError`` when the driver rejects the input or the option mix (exit status 2),
    ``TimeoutError`` after ``timeout_s`` (the child is killed) and ``RuntimeError`` for
    other failures.
    """
    given = dict(linear_solver=linear_solver, preconditioner=preconditioner, trust_region=trust_region,
                 dogleg=dogleg, sparse_library=sparse_library)  # fmt: skip
    for name, value in given.items():
        if value not in _CHOICES[name]:
            raise ValueError(f"{name} must be one of {[c for c in _CHOICES[name] if c]}, not {value!r}")
    binary = build_ceres_driver(build_dir)
    input_path = Path(input_path)
    if not input_path.is_file():
        raise SbaxInputError(str(input_path), "no such file")
    with tempfile.TemporaryDirectory(prefix="sbax-ceres-") as tmpdir:
        tmp = Path(tmpdir)
        plain = _plain_input(input_path, tmp)
        json_path = Path(output_json) if output_json is not None else tmp / "result.json"
        cmd = [
            str(binary), "--input", str(plain), "--linear-solver", linear_solver,
            "--trust-region", trust_region, "--dogleg", dogleg, "--loss", loss,
            "--max-iterations", str(int(max_iterations)),
            "--function-tolerance", repr(float(function_tolerance)),
            "--gradient-tolerance", repr(float(gradient_tolerance)),
            "--parameter-tolerance", repr(float(parameter_tolerance)),
            "--threads", str(int(threads)), "--sparse-library", sparse_library,
            "--output-json", str(json_path),
        ]  # fmt: skip
        if preconditioner is not None:
            cmd += ["--preconditioner", preconditioner]
        if max_solver_time_s is not None:
            cmd += ["--max-solver-time", repr(float(max_solver_time_s))]
        if output_bal is not None:
            cmd += ["--output-bal", str(output_bal)]
        out_path, err_path = tmp / "stdout.txt", tmp / "stderr.txt"
        with open(out_path, "wb") as out, open(err_path, "wb") as err:
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=ceres_environment())
            status, ru, timed_out = _wait(proc, timeout_s)
            wall = time.perf_counter() - t0
        proc.returncode = rc = os.waitstatus_to_exitcode(status)
        stdout = out_path.read_text(errors="replace").strip()
        stderr = err_path.read_text(errors="replace").strip()
        if timed_out:
            raise TimeoutError(f"Ceres driver killed after {timeout_s} s on {input_path}")
        if rc == 2:
            msg = stderr.splitlines()[-1] if stderr else "rejected input"
            raise SbaxInputError(str(input_path), msg.removeprefix("ceres_bal_driver: "))
        if rc != 0:
            raise RuntimeError(f"Ceres driver exited with status {rc} on {input_path}: {stderr[-2000:]}")
        result = json.loads(json_path.read_text())
    wait4_mb = ru.ru_maxrss / 1024.0  # KiB on Linux
    own_kb = result.get("peak_rss_kb")
    result["wait4_maxrss_mb"] = wait4_mb
    result["peak_rss_mb"] = own_kb / 1024.0 if own_kb is not None else wait4_mb
    result["wall_time_s"] = wall
    result["brief_report"] = stdout.splitlines()[-1] if stdout else ""
    result["command"] = cmd
    return result


def ceres_evaluations(full_report: str) -> dict:
    """The residual and Jacobian evaluation counts of a Ceres full report."""
    out = {}
    for key, label in (("num_residual_evaluations", r"Residual only evaluation"), ("num_jacobian_evaluations", r"Jacobian & residual evaluation")):
        m = re.search(label + r"\s+[\d.eE+-]+\s+\((\d+)\)", full_report or "")
        if m:
            out[key] = int(m.group(1))
    return out
