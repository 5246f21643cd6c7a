"""Named, seeded benchmark suites: problems × solvers, each run in its own process.

A *suite* (:data:`SUITES`) names problems (:data:`PROBLEMS`) and solvers (:data:`SOLVERS`) and
the settings every solver shares: loss (trivial), Ceres's default tolerances
(function 1e-6, gradient 1e-10, parameter 1e-8), a maximum number of iterations, a solver
time limit (``max_solver_time_in_seconds``, the same for sbax and Ceres) and a hard
wall-clock timeout per run after which the process is killed, and 2 threads. The BLAS
thread variables (``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``, ``MKL_NUM_THREADS``) are set
to the same thread count for every child process.

Problems are real BAL files (read in place from ``<repo>/../shared/data/bal``, or
``$SBAX_BAL_DATA``; a suite skips them, and says so, when they are absent) or synthetic
scenes made with ``sbax synth`` and perturbed with ``sbax perturb`` (Gaussian noise on the
points and the camera centres, as in the STBA experiments). Synthetic data is cached under
``<output-dir>/data/<problem>.txt`` with a ``<problem>.json`` key file: it is regenerated
only when the key (the synth spec and the perturbation) changes, and it regenerates
bit-identically because every step is seeded.

Solvers are a registry name → how to run it. An ``sbax`` solver is ``sbax solve`` with extra
arguments (``--method stba`` ...): if this checkout's ``sbax solve`` does not accept them yet
the solver is reported as ``unavailable`` (with argparse's message), never dropped. A
``ceres`` solver is :func:`sbax.bench.ceres.run_ceres` with its options; it is
``unavailable`` when cmake / libceres-dev are missing. To add a solver::

    register_solver(SolverSpec("sbax-stba", "sbax", sbax_args=("--method", "stba"), description=...))

and name it in a suite's ``solvers``.

Each run appends one JSON object to ``<output-dir>/results.jsonl`` (see :func:`run_one`):
problem, solver, status (ok | failed | timeout | diverged | unavailable), error, the run's
report normalised across solvers, the command line, machine info, versions and git commit.
``status`` is ``diverged`` when the final cost is above the initial cost or not finite,
``failed`` when the process exits with an error or the solver terminates with FAILURE,
``timeout`` when the hard timeout killed it. :func:`run_suite` then writes ``report.md``,
``profiles.png`` and ``convergence-<problem>.png`` (see :mod:`sbax.bench.report`) and, unless
told not to, the suite's section of ``BENCHMARKS.md`` at the repository root (the PNGs are
copied to ``docs/bench/``).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import glob
import io
import json
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sbax.bench import ablation as _ablation
from sbax.bench import memory_sweep as _memory

__all__ = [
    "ProblemSpec", "SolverSpec", "SuiteSpec", "PROBLEMS", "SOLVERS", "SUITES", "RATIO_PAIRS",
    "register_solver", "register_problem", "prepare_problem", "run_one", "run_suite",
    "machine_info", "git_info", "load_results", "data_root",
]  # fmt: skip

REPO_ROOT = Path(__file__).resolve().parents[3]  # src/sbax/bench/suite.py -> repo
CERES_DEFAULT_TOLERANCES = {"function_tolerance": 1e-6, "gradient_tolerance": 1e-10, "parameter_tolerance": 1e-8}


def data_root() -> Path:
    """Where the real BAL files live: ``$SBAX_BAL_DATA`` or ``<repo>/../shared/data/bal``."""
    env = os.environ.get("SBAX_BAL_DATA")
    return Path(env) if env else (REPO_ROOT / ".." / "shared" / "data" / "bal").resolve()


# --------------------------------------------------------------------------------------------
# Problems


@dataclass(frozen=True)
class ProblemSpec:
    """One benchmark problem: a real BAL file, or a seeded synthetic scene plus its perturbation.

    ``bal_path`` is relative to :func:`data_root`. A synthetic problem is ``sbax synth`` with
    ``synth_args`` (``("--spec", "sequential-50")`` or ``("--kind", "community", "--cameras",
    "160", ...)``) then ``sbax perturb --point-sigma --camera-sigma --rotation-sigma --seed``.
    """

    name: str
    description: str
    bal_path: str | None = None
    synth_args: tuple[str, ...] = ()
    point_sigma: float = 0.0
    camera_sigma: float = 0.0
    rotation_sigma: float = 0.0
    perturb_seed: int = 1

    @property
    def synthetic(self) -> bool:
        return self.bal_path is None


@dataclass(frozen=True)
class SolverSpec:
    """How to run one solver. ``backend`` is ``sbax`` (``sbax solve`` + ``sbax_args``) or ``ceres``
    (:func:`sbax.bench.ceres.run_ceres` with ``ceres_options``). ``family`` names the linear
    solver, for the sbax/Ceres ratio table."""

    name: str
    backend: str
    description: str = ""
    sbax_args: tuple[str, ...] = ()
    ceres_options: dict = field(default_factory=dict)
    family: str | None = None


@dataclass(frozen=True)
class SuiteSpec:
    name: str
    description: str
    problems: tuple[str, ...]
    solvers: tuple[str, ...]
    max_iterations: int = 100
    max_solver_time_s: float = 1e9  # passed to every solver (max_solver_time_in_seconds)
    timeout_s: float = 3600.0  # hard wall-clock limit per run (the process is killed)
    threads: int = 2
    repeats: int = 1
    loss: str = "trivial"
    # Reported as ratios: each solver's final cost over this solver's (None: no such table) ...
    quality_reference: str | None = None
    # ... and, per (target, peers), the time to τ of the fastest peer over the target's.
    speedups: tuple[tuple[str, tuple[str, ...]], ...] = ()


# Perturbation of the synthetic scenes: the scenes' median camera-to-point distance is about
# 14 m (focal length 800 px), so sigma 0.3 m on the points and on the camera centres (about 2%
# of the scene scale) starts at an MSE of a few thousand px^2 and BA converges back to the
# pixel noise (0.5 px per coordinate: MSE = 2 * 0.25 * (1 - parameters / residuals) ~ 0.36).
_SIGMA = 0.3

PROBLEMS: dict[str, ProblemSpec] = {}


def register_problem(spec: ProblemSpec) -> ProblemSpec:
    PROBLEMS[spec.name] = spec
    return spec


for _p in (
    ProblemSpec("ladybug-49", "BAL Ladybug problem-49-7776-pre (real)", bal_path="ladybug/problem-49-7776-pre.txt"),
    ProblemSpec("ladybug-subset-1800", "BAL Ladybug-49 shrunk to 1800 points (real)",
                bal_path="subsets/bal-ladybug-problem-49-7776-pre-shrink-1800.txt"),
    ProblemSpec("tiny-sequential", "synthetic sequential, 20 cameras / 2000 points, perturbed",
                synth_args=("--kind", "sequential", "--cameras", "20", "--points", "2000", "--seed", "0"),
                point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("sequential-50", "synthetic sequential-50 (named spec), perturbed",
                synth_args=("--spec", "sequential-50"), point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("community-160", "synthetic community, 160 cameras / 10000 points, perturbed",
                synth_args=("--kind", "community", "--cameras", "160", "--points", "10000", "--seed", "0"),
                point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("sequential-1000", "synthetic sequential-1000 (named spec, ~1M observations), perturbed",
                synth_args=("--spec", "sequential-1000"), point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("sequential-3000", "synthetic sequential-3000 (named spec, ~3M observations), perturbed",
                synth_args=("--spec", "sequential-3000"), point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("community-2000", "synthetic community-2000 (named spec), perturbed",
                synth_args=("--spec", "community-2000"), point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("community-5000", "synthetic community-5000 (named spec), perturbed",
                synth_args=("--spec", "community-5000"), point_sigma=_SIGMA, camera_sigma=_SIGMA),
    ProblemSpec("community-2000-s1", "synthetic community-2000 (named spec) drawn with seed 1, perturbed",
                synth_args=("--spec", "community-2000", "--seed", "1"), point_sigma=_SIGMA, camera_sigma=_SIGMA,
                perturb_seed=2),
):  # fmt: skip
    register_problem(_p)

# BAL-like starting points: sigma 0.06 m (about 0.4 % of the scene scale) gives an initial MSE of
# tens of px² (measured 26 and 45 px² on the 2000-camera scenes below), as the real BAL files
# have, instead of the thousands of the sigma above: the solvers then spend their time near the
# solution, where the linear solves are hard, not on the first big step.
_SIGMA_BAL = 0.06
for _p in (
    ProblemSpec("community-2000-1m", "synthetic community, 2000 cameras / ~1.1M observations, BAL-like start",
                synth_args=("--kind", "community", "--cameras", "2000", "--points", "230000", "--seed", "3"),
                point_sigma=_SIGMA_BAL, camera_sigma=_SIGMA_BAL),
    ProblemSpec("sequential-2000-1m", "synthetic sequential (a long street), 2000 cameras / ~1.2M observations, BAL-like start",
                synth_args=("--kind", "sequential", "--cameras", "2000", "--points", "250000", "--seed", "3"),
                point_sigma=_SIGMA_BAL, camera_sigma=_SIGMA_BAL),
    ProblemSpec("sequential-3000-bal", "synthetic sequential-3000 (named spec, ~3M observations), BAL-like start",
                synth_args=("--spec", "sequential-3000"), point_sigma=_SIGMA_BAL, camera_sigma=_SIGMA_BAL),
    *(ProblemSpec(f"{kind}-300-s{seed}", f"synthetic {kind}, 300 cameras, scene seed {seed}, BAL-like start",
                  synth_args=("--kind", kind, "--cameras", "300", "--points", "30000" if kind == "community" else "40000",
                              "--seed", str(seed)),
                  point_sigma=_SIGMA_BAL, camera_sigma=_SIGMA_BAL, perturb_seed=seed + 1)
      for kind in ("community", "sequential") for seed in range(3)),
    *(ProblemSpec(name, f"synthetic sequential, {cams} cameras / ~{cams / 1000:g}M observations, BAL-like start",
                  synth_args=_memory.problem_args(cams), point_sigma=_SIGMA_BAL, camera_sigma=_SIGMA_BAL)
      for name, cams in _memory.SWEEP),
):  # fmt: skip
    register_problem(_p)


# --------------------------------------------------------------------------------------------
# Solvers

SOLVERS: dict[str, SolverSpec] = {}


def register_solver(spec: SolverSpec) -> SolverSpec:
    if spec.backend not in ("sbax", "ceres"):
        raise ValueError(f"solver backend must be 'sbax' or 'ceres', not {spec.backend!r}")
    SOLVERS[spec.name] = spec
    return spec


for _s in (
    SolverSpec("sbax-lm-sparse-schur", "sbax", "sbax LM, sparse Schur (CHOLMOD)",
               ("--method", "lm", "--linear-solver", "sparse-schur"), family="sparse-schur"),
    SolverSpec("sbax-lm-iterative-schur", "sbax", "sbax LM, iterative Schur (PCG, Schur-Jacobi)",
               ("--method", "lm", "--linear-solver", "iterative-schur", "--preconditioner", "schur-jacobi"),
               family="iterative-schur"),
    SolverSpec("sbax-dogleg", "sbax", "sbax Dog-leg (traditional), sparse Schur",
               ("--method", "dogleg", "--dogleg", "traditional", "--linear-solver", "sparse-schur"), family="dogleg"),
    SolverSpec("ceres-sparse-schur", "ceres", "Ceres LM, SPARSE_SCHUR (SuiteSparse)",
               ceres_options={"linear_solver": "sparse_schur"}, family="sparse-schur"),
    SolverSpec("ceres-iterative-schur", "ceres", "Ceres LM, ITERATIVE_SCHUR (SCHUR_JACOBI)",
               ceres_options={"linear_solver": "iterative_schur", "preconditioner": "schur_jacobi"},
               family="iterative-schur"),
    SolverSpec("ceres-dogleg", "ceres", "Ceres Dog-leg (traditional), SPARSE_SCHUR",
               ceres_options={"linear_solver": "sparse_schur", "trust_region": "dogleg"}, family="dogleg"),
    SolverSpec("sbax-stba", "sbax", "sbax STBA (stochastic graph clustering, Γ = 100, correction)", ("--method", "stba")),
    SolverSpec("sbax-stba-fixed", "sbax", "sbax STBA, one clustering drawn once (STBA-fixed)",
               ("--method", "stba", "--clustering", "fixed")),
    SolverSpec("sbax-stba-split-first", "sbax", "sbax STBA, the split step until the first rejected step, two-level after",
               ("--method", "stba", "--two-level-from", "first-rejection")),
    SolverSpec("sbax-stba-g10", "sbax", "sbax STBA with Γ = 10 (clusters scenes of tens of cameras)",
               ("--method", "stba", "--max-cluster-size", "10")),
    # The STBA ablations (sbax.bench.ablation): Γ sweep per clustering, λ ≥ 0.1, STBA-fixed.
    *(SolverSpec(name, "sbax", desc, args) for name, desc, args in _ablation.solver_specs()),
    # DeepLM's stochastic domain decomposition (17 clusters = 16 blocks + separators, 20 epochs).
    SolverSpec("sbax-ddlm", "sbax", "sbax ddlm: stochastic domain decomposition, 16 blocks (Ours-B)", ("--method", "ddlm")),
    SolverSpec("sbax-ddlm-global", "sbax", "sbax ddlm with global reinitialisation, 16 blocks (Ours-BG)",
               ("--method", "ddlm", "--global-reinit")),
    SolverSpec("sbax-ddlm-fixed", "sbax", "sbax ddlm, one decomposition for all epochs (Ours-B-Fixed)",
               ("--method", "ddlm", "--clustering", "fixed")),
    SolverSpec("sbax-ddlm-b2", "sbax", "sbax ddlm, 2 blocks + separators (small scenes)", ("--method", "ddlm", "--num-clusters", "3")),
    SolverSpec("sbax-ddlm-global-b2", "sbax", "sbax ddlm with global reinitialisation, 2 blocks + separators",
               ("--method", "ddlm", "--num-clusters", "3", "--global-reinit")),
    # torch.optim's first-order optimisers on the same objective (DeepLM Fig. 8), learning rates
    # chosen on the Ladybug subset (SGD's must be tiny: BA gradients are ~1e6).
    SolverSpec("sbax-adam", "sbax", "torch.optim Adam on the same objective (lr 1e-2)", ("--method", "adam", "--learning-rate", "1e-2")),
    SolverSpec("sbax-rmsprop", "sbax", "torch.optim RMSProp on the same objective (lr 1e-4)",
               ("--method", "rmsprop", "--learning-rate", "1e-4")),
    SolverSpec("sbax-sgd", "sbax", "torch.optim SGD with momentum 0.9 on the same objective (lr 1e-9)",
               ("--method", "sgd", "--learning-rate", "1e-9")),
):  # fmt: skip
    register_solver(_s)

# sbax vs Ceres with the same linear solver (the per-iteration time and memory ratio table).
RATIO_PAIRS: tuple[tuple[str, str], ...] = (
    ("sbax-lm-sparse-schur", "ceres-sparse-schur"),
    ("sbax-lm-iterative-schur", "ceres-iterative-schur"),
)

_BASE_SOLVERS = ("sbax-lm-sparse-schur", "sbax-lm-iterative-schur", "sbax-dogleg", "ceres-sparse-schur", "ceres-iterative-schur")
_FUTURE_SOLVERS = ("sbax-stba", "sbax-stba-fixed", "sbax-ddlm", "sbax-ddlm-global")  # the methods of the two papers
_STBA_SOLVERS = ("sbax-lm-sparse-schur", "sbax-stba", "sbax-stba-fixed", "ceres-sparse-schur", "ceres-iterative-schur")

SUITES: dict[str, SuiteSpec] = {
    "tiny": SuiteSpec(
        "tiny", "smoke test: one small synthetic scene and the Ladybug subset, 10 iterations",
        problems=("tiny-sequential", "ladybug-subset-1800"), solvers=("sbax-lm-sparse-schur", "ceres-sparse-schur"),
        max_iterations=10, max_solver_time_s=60.0, timeout_s=180.0,
    ),
    "quick": SuiteSpec(
        "quick", "Ladybug-49 and two small synthetic scenes; under 10 minutes on 2 cores",
        problems=("ladybug-49", "sequential-50", "community-160"), solvers=_BASE_SOLVERS + ("sbax-stba-g10", "sbax-ddlm"),
        max_iterations=100, max_solver_time_s=60.0, timeout_s=180.0,
    ),
    "iteration-time": SuiteSpec(
        "iteration-time", "per-iteration time and peak memory, sbax LM against Ceres with the same linear solver, "
        "on Ladybug-49 and a 1000-camera / 1M-observation sequential scene (10 iterations)",
        problems=("ladybug-49", "sequential-1000"),
        solvers=("sbax-lm-sparse-schur", "ceres-sparse-schur", "sbax-lm-iterative-schur", "ceres-iterative-schur"),
        max_iterations=10, max_solver_time_s=600.0, timeout_s=900.0,
    ),
    "stba": SuiteSpec(
        "stba", "STBA against LM and Ceres on two community-photo scenes of 2000+ cameras (the STBA paper's setting)",
        problems=("community-2000", "community-2000-s1"), solvers=_STBA_SOLVERS, max_iterations=100,
        max_solver_time_s=400.0, timeout_s=700.0,
    ),
    "stba-1m": SuiteSpec(
        "stba-1m", "STBA against sbax LM (iterative and sparse Schur) and Ceres iterative_schur on a community-photo and a "
        "sequential scene of 2000 cameras and more than 1M observations, BAL-like start, 3 repeats",
        problems=("community-2000-1m", "sequential-2000-1m"),
        solvers=("sbax-lm-sparse-schur", "sbax-lm-iterative-schur", "sbax-stba", "ceres-iterative-schur"),
        max_iterations=100, max_solver_time_s=120.0, timeout_s=400.0, repeats=3,
        speedups=(("sbax-stba", ("sbax-lm-iterative-schur", "ceres-iterative-schur")), ("sbax-stba", ("sbax-lm-sparse-schur",))),
    ),
    "ddlm-300": SuiteSpec(
        "ddlm-300", "DeepLM's setting (17 clusters, 20 epochs) against LM on 300-camera community and sequential scenes, "
        "three scene seeds each, BAL-like start",
        problems=tuple(f"{kind}-300-s{seed}" for kind in ("community", "sequential") for seed in range(3)),
        solvers=("sbax-lm-sparse-schur", "sbax-ddlm", "sbax-ddlm-global"), max_iterations=100,
        max_solver_time_s=300.0, timeout_s=600.0, quality_reference="sbax-lm-sparse-schur",
    ),
    "ddlm-3m": SuiteSpec(
        "ddlm-3m", "ddlm's memory and time against sbax LM and Ceres sparse_schur on a 3000-camera / 3M-observation "
        "sequential scene, BAL-like start",
        problems=("sequential-3000-bal",), solvers=("sbax-lm-sparse-schur", "sbax-ddlm", "ceres-sparse-schur"),
        max_iterations=100, max_solver_time_s=600.0, timeout_s=900.0, quality_reference="sbax-lm-sparse-schur",
        speedups=(("sbax-ddlm", ("sbax-lm-sparse-schur",)),),
    ),
    "memory": SuiteSpec(
        "memory", "peak memory against observations (0.1M to 3M, sequential scenes, and the 2000-camera community "
        "scene): sbax LM (iterative and sparse Schur), STBA and ddlm against Ceres iterative_schur and sparse_schur, "
        "5 iterations each",
        problems=tuple(n for n, _ in _memory.SWEEP) + _memory.EXTRA, solvers=_memory.SOLVERS, max_iterations=5,
        max_solver_time_s=600.0, timeout_s=900.0,
    ),
    "stba-ablation": SuiteSpec(
        "stba-ablation", "the STBA paper's ablations on a 158-camera community scene: final loss vs Γ per clustering "
        "(Fig. 9a), correction on/off with λ ≥ 0.1 (Fig. 8), STBA vs STBA-fixed",
        problems=("community-160",), solvers=_ablation.solver_names(), max_iterations=50,
        max_solver_time_s=60.0, timeout_s=180.0,
    ),
    "ddlm": SuiteSpec(
        "ddlm", "DeepLM's domain decomposition against LM, STBA and Ceres: quality on Ladybug-49 and its subset, "
        "time and peak memory on a 3000-camera / 3M-observation sequential scene",
        problems=("ladybug-49", "ladybug-subset-1800", "sequential-3000"),
        solvers=("sbax-lm-sparse-schur", "sbax-stba", "sbax-ddlm", "sbax-ddlm-global", "sbax-ddlm-fixed", "sbax-ddlm-b2",
                 "sbax-ddlm-global-b2", "sbax-adam", "sbax-rmsprop", "sbax-sgd", "ceres-sparse-schur", "ceres-iterative-schur"),
        max_iterations=100, max_solver_time_s=600.0, timeout_s=900.0,
    ),
    "full": SuiteSpec(
        "full", "the quick problems plus sequential-1000 (~1M observations), community-2000 and community-5000",
        problems=("ladybug-49", "sequential-50", "community-160", "sequential-1000", "community-2000", "community-5000"),
        solvers=_BASE_SOLVERS + _FUTURE_SOLVERS, max_iterations=100, max_solver_time_s=3600.0, timeout_s=4200.0,
    ),
}


# --------------------------------------------------------------------------------------------
# Helpers


def prepare_problems(names, specs, data_dir: Path, log=print) -> tuple[dict, dict]:
    """Makes each named problem available: ``({name: info}, {name: why it is missing})``."""
    ready, skipped = {}, {}
    for name in names:
        log(f"problem {name}")
        info = prepare_problem(specs[name], data_dir, log=log)
        if "missing" in info:
            log(f"  skipped: {info['missing']}")
            skipped[name] = info["missing"]
        else:
            ready[name] = info
    return ready, skipped


def warm_up_kernels(env: dict, log=print) -> None:
    """``sbax warm-up``: every kernel compiled (or loaded from numba's cache) before anything is
    timed, so that no run's time includes a compilation."""
    done = subprocess.run([*sbax_command(), "warm-up", "--verbose", "0"], env=env, capture_output=True, text=True)
    log(f"  {_tail(done.stdout, 200).strip()}" if done.returncode == 0 else f"  warm-up failed: {_tail(done.stderr, 300)}")


def sbax_command() -> list[str]:
    """How to run this checkout's ``sbax``: the console script next to the interpreter if there is one."""
    script = Path(sys.executable).with_name("sbax")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "sbax.cli"]


def _display(cmd: list[str]) -> str:
    """A command line for people: paths inside the repository are shown relative to it."""
    out = []
    for a in cmd:
        try:
            p = Path(a)
            if p.is_absolute() and p.resolve().is_relative_to(REPO_ROOT):
                a = str(p.resolve().relative_to(REPO_ROOT))
        except (OSError, ValueError):
            pass
        out.append(a)
    return shlex.join(out)


def _clean(obj):
    """JSON-safe copy: non-finite floats become the strings "nan", "inf", "-inf"."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _float(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def load_results(path: str | os.PathLike) -> list[dict]:
    """The records of a ``results.jsonl`` (lines that do not parse are skipped)."""
    out = []
    p = Path(path)
    if not p.is_file():
        return out
    for line in p.read_text().splitlines():
        line = line.strip()
        if line:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def _append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(_clean(record), allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


# --------------------------------------------------------------------------------------------
# Machine info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _ldd_blas(path: str | os.PathLike) -> list[str]:
    """BLAS/LAPACK libraries a binary loads (by ``ldd``), symlinks resolved."""
    if not path or not Path(path).exists() or shutil.which("ldd") is None:
        return []
    try:
        out = subprocess.run(["ldd", str(path)], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    libs = []
    for line in out.splitlines():
        m = re.match(r"\s*(\S+)\s+=>\s+(\S+)", line)
        if m and re.search(r"blas|lapack|atlas|mkl|cholmod", m.group(1), re.I):
            real = os.path.realpath(m.group(2))
            libs.append(m.group(1) if real == m.group(2) else f"{m.group(1)} -> {real}")
    return libs


def _ceres_header_version() -> str | None:
    try:
        text = Path("/usr/include/ceres/version.h").read_text()
    except OSError:
        return None
    parts = [re.search(rf"#define CERES_VERSION_{k}\s+(\d+)", text) for k in ("MAJOR", "MINOR", "REVISION")]
    return ".".join(m.group(1) for m in parts) if all(parts) else None


def machine_info(ceres_binary: str | os.PathLike | None = None) -> dict:
    """CPU, cores, memory, library versions and which BLAS each component uses."""
    info: dict = {
        "cpu_model": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "cores_available": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                info["memory_gb"] = round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    versions = {}
    for mod, dist in (("torch", "torch"), ("numpy", "numpy"), ("scipy", "scipy"), ("numba", "numba"),
                      ("sksparse", "scikit-sparse"), ("matplotlib", "matplotlib")):  # fmt: skip
        versions[dist] = _version(dist)
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:
        pass
    versions["ceres"] = _ceres_header_version()
    info["versions"] = versions
    blas: dict = {}
    try:
        import numpy

        dep = numpy.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
        blas["numpy"] = f"{dep.get('name')} {dep.get('version')}".strip()
    except Exception:  # noqa: BLE001 - older numpy: no dict mode
        blas["numpy"] = None
    try:
        import scipy

        dep = scipy.show_config(mode="dicts").get("Build Dependencies", {}).get("blas", {})
        blas["scipy"] = f"{dep.get('name')} {dep.get('version')}".strip()
    except Exception:  # noqa: BLE001
        blas["scipy"] = None
    try:
        import torch

        m = re.search(r"BLAS_INFO=(\w+)", torch.__config__.show())
        blas["torch"] = m.group(1) if m else None
    except Exception:  # noqa: BLE001
        blas["torch"] = None
    try:
        import threadpoolctl  # optional

        blas["threadpoolctl"] = [
            {k: d.get(k) for k in ("internal_api", "version", "num_threads", "filepath")} for d in threadpoolctl.threadpool_info()
        ]
    except ImportError:
        pass
    try:
        import sksparse

        so = sorted(glob.glob(os.path.join(os.path.dirname(sksparse.__file__), "cholmod*.so")))
        blas["cholmod_extension"] = _ldd_blas(so[0]) if so else []
    except ImportError:
        blas["cholmod_extension"] = None
    blas["ceres_driver"] = _ldd_blas(ceres_binary) if ceres_binary else []
    from sbax.bench.ceres import ceres_environment

    blas["ceres_driver_ld_preload"] = ceres_environment().get("LD_PRELOAD", "")
    info["blas"] = blas
    with contextlib.suppress(OSError, AttributeError):
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    info["thread_env"] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}
    return info


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (OSError, AttributeError):
        return None


def git_info() -> dict:
    """The commit of the repository and whether the work tree differs from it (read-only)."""

    def git(*args):
        try:
            p = subprocess.run(["git", "--no-optional-locks", "-C", str(REPO_ROOT), *args], capture_output=True, text=True, timeout=30)
            return p.stdout.strip() if p.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status) if status is not None else None}


# --------------------------------------------------------------------------------------------
# Data


def prepare_problem(spec: ProblemSpec, data_dir: Path, log=print) -> dict:
    """Makes a problem's input available; returns ``{"path", "source", ...}`` or ``{"missing": why}``.

    Real files are used in place. Synthetic ones are generated (``sbax synth`` then
    ``sbax perturb``) into ``data_dir`` unless the cached copy has the same key.
    """
    if not spec.synthetic:
        path = data_root() / spec.bal_path
        if not path.is_file():
            return {"missing": f"data not present: {path}", "source": "bal", "path": str(path)}
        return {"path": str(path), "source": "bal"}
    data_dir.mkdir(parents=True, exist_ok=True)
    truth = data_dir / f"{spec.name}-truth.txt"
    out = data_dir / f"{spec.name}.txt"
    key_file = data_dir / f"{spec.name}.json"
    key = _synth_key(spec)
    if out.is_file() and truth.is_file() and key_file.is_file():
        try:
            cached = json.loads(key_file.read_text())
            if cached.get("key") == key:
                return {"path": str(out), "source": "synthetic", "cached": True, **cached.get("info", {})}
        except json.JSONDecodeError:
            pass
    sbax = sbax_command()
    cmds = [
        [*sbax, "synth", *spec.synth_args, "--output", str(truth)],
        [*sbax, "perturb", str(truth), "--point-sigma", repr(spec.point_sigma), "--camera-sigma", repr(spec.camera_sigma),
         "--rotation-sigma", repr(spec.rotation_sigma), "--seed", str(spec.perturb_seed), "--output", str(out)],
    ]  # fmt: skip
    t0 = time.perf_counter()
    for cmd in cmds:
        log(f"  $ {_display(cmd)}")
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            return {"missing": f"generating {spec.name} failed: {(p.stderr or p.stdout).strip()[-2000:]}", "source": "synthetic"}
    info = {"commands": [_display(c) for c in cmds], "generation_time_s": time.perf_counter() - t0}
    info.update(_truth_stats(truth))
    _write_text(key_file, json.dumps(_clean({"key": key, "info": info}), indent=1))
    return {"path": str(out), "source": "synthetic", "cached": False, **info}


def _synth_key(spec: ProblemSpec) -> dict:
    key = {"synth_args": list(spec.synth_args), "point_sigma": spec.point_sigma, "camera_sigma": spec.camera_sigma,
           "rotation_sigma": spec.rotation_sigma, "perturb_seed": spec.perturb_seed}  # fmt: skip
    if "--spec" in spec.synth_args:  # a named spec: its fields are part of the key
        try:
            from sbax.synth import NAMED_SPECS

            named = NAMED_SPECS.get(spec.synth_args[spec.synth_args.index("--spec") + 1])
            if named is not None:
                key["named_spec"] = {k: str(v) for k, v in asdict(named).items()}
        except (ImportError, IndexError):
            pass
    return key


def _truth_stats(truth: Path) -> dict:
    """The ground-truth scene's sizes and MSE (what BA should get back to: about 2 · pixel_noise²)."""
    try:
        from sbax.cli import scene_statistics
        from sbax.io.formats import load_scene

        st = scene_statistics(load_scene(str(truth)))
        return {"truth_mse": st["mean_squared_error"], "num_cameras": st["num_cameras"], "num_points": st["num_points"],
                "num_observations": st["num_observations"]}  # fmt: skip
    except Exception:  # noqa: BLE001 - best effort: the statistic is informative only
        return {}


# --------------------------------------------------------------------------------------------
# Runs


def _common_settings(suite: SuiteSpec, timeout_s: float | None, max_iterations: int | None) -> dict:
    return {
        "loss": suite.loss, "max_iterations": int(max_iterations or suite.max_iterations), "threads": suite.threads,
        "max_solver_time_s": suite.max_solver_time_s, "timeout_s": float(timeout_s or suite.timeout_s),
        **CERES_DEFAULT_TOLERANCES,
    }  # fmt: skip


def _sbax_argv(solver: SolverSpec, path: str, settings: dict, report_json: str) -> list[str]:
    return [
        "solve", path, *solver.sbax_args, "--loss", settings["loss"], "--max-iterations", str(settings["max_iterations"]),
        "--function-tolerance", repr(settings["function_tolerance"]), "--gradient-tolerance", repr(settings["gradient_tolerance"]),
        "--parameter-tolerance", repr(settings["parameter_tolerance"]), "--max-time", repr(float(settings["max_solver_time_s"])),
        "--threads", str(settings["threads"]), "--seed", "0", "--report-json", report_json, "--verbose", "0",
    ]  # fmt: skip


def sbax_unavailable(solver: SolverSpec) -> str | None:
    """Why ``sbax solve`` would reject this solver's arguments (argparse's message), or None."""
    from sbax.cli import _solve_parser

    parser = _solve_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            parser.parse_args(["PATH", *solver.sbax_args])
    except SystemExit:
        lines = [ln for ln in err.getvalue().strip().splitlines() if ln.strip()]
        return lines[-1] if lines else "sbax solve rejects these arguments"
    return None


def _normalise_sbax(rep: dict) -> dict:
    its = [
        {"iteration": it.get("iteration"), "cost": it.get("cost"), "time_s": it.get("time_s", it.get("cumulative_time_s")),
         "iteration_time_s": it.get("iteration_time_s"), "step_is_successful": it.get("step_is_successful"),
         "linear_solver_iterations": it.get("linear_solver_iterations")}
        for it in rep.get("iterations", [])
    ]  # fmt: skip
    keys = ("initial_cost", "final_cost", "termination_type", "message", "num_successful_steps", "num_unsuccessful_steps",
            "total_time_s", "peak_rss_mb", "num_cameras", "num_points", "num_observations", "phase_times", "usable",
            "options_used")  # fmt: skip
    out = {k: rep.get(k) for k in keys}
    out["num_iterations"] = rep.get("num_iterations", max(0, len(its) - 1))
    out["num_iterations_reported"] = rep.get("num_iterations")
    out["iterations"] = its
    return out


def _ceres_evaluations(full_report: str) -> dict:
    out = {}
    for key, label in (("num_residual_evaluations", r"Residual only evaluation"), ("num_jacobian_evaluations", r"Jacobian & residual evaluation")):
        m = re.search(label + r"\s+[\d.eE+-]+\s+\((\d+)\)", full_report or "")
        if m:
            out[key] = int(m.group(1))
    return out


def _normalise_ceres(rep: dict) -> dict:
    """Ceres's record in sbax's shape. Ceres lists a rejected step with its *candidate's* cost;
    here ``cost`` is the current (accepted) cost, as sbax lists it, and ``candidate_cost``
    keeps Ceres's figure."""
    its, current = [], None
    for it in rep.get("iterations", []):
        ok = it.get("step_is_successful", True)
        if ok or current is None:
            current = it.get("cost")
        row = {"iteration": it.get("iteration"), "cost": current, "time_s": it.get("time_s", it.get("cumulative_time_in_seconds")),
               "iteration_time_s": it.get("iteration_time_in_seconds"), "step_is_successful": ok,
               "linear_solver_iterations": it.get("linear_solver_iterations")}  # fmt: skip
        if not ok:
            row["candidate_cost"] = it.get("cost")
        its.append(row)
    keys = ("initial_cost", "final_cost", "termination_type", "message", "num_successful_steps", "num_unsuccessful_steps",
            "total_time_s", "peak_rss_mb", "wait4_maxrss_mb", "num_cameras", "num_points", "num_observations",
            "minimizer_time_s", "linear_solver_time_s", "jacobian_evaluation_time_s", "residual_evaluation_time_s",
            "preprocessor_time_s", "ceres_version", "linear_solver", "preconditioner", "trust_region", "threads")  # fmt: skip
    out = {k: rep.get(k) for k in keys}
    out["num_iterations"] = max(0, len(its) - 1)  # steps after iteration 0, as sbax counts
    out["num_iterations_reported"] = rep.get("num_iterations")  # Ceres's own count (iteration 0 included)
    out["iterations"] = its
    out.update(_ceres_evaluations(rep.get("full_report", "")))
    out["brief_report"] = rep.get("brief_report")
    return out


def _classify(report: dict) -> tuple[str, str | None]:
    f0, f1 = _float(report.get("initial_cost")), _float(report.get("final_cost"))
    if report.get("termination_type") == "FAILURE":
        return "failed", f"solver FAILURE: {report.get('message')}"
    if not math.isfinite(f1):
        return "diverged", f"final cost is not finite ({report.get('final_cost')})"
    if math.isfinite(f0) and f1 > f0:
        return "diverged", f"final cost {f1:.6e} > initial cost {f0:.6e}"
    return "ok", None


def _tail(text: str, n: int = 1500) -> str:
    text = (text or "").strip()
    return text[-n:]


def _run_sbax(solver: SolverSpec, path: str, settings: dict, env: dict) -> dict:
    why = sbax_unavailable(solver)
    argv_preview = [*sbax_command(), *_sbax_argv(solver, path, settings, "REPORT.json")]
    if why is not None:
        return {"status": "unavailable", "error": f"sbax solve does not accept {' '.join(solver.sbax_args)}: {why}",
                "command": argv_preview, "report": None}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="sbax-bench-") as tmp:
        report_json = os.path.join(tmp, "report.json")
        cmd = [*sbax_command(), *_sbax_argv(solver, path, settings, report_json)]
        t0 = time.perf_counter()
        try:
            with open(os.path.join(tmp, "out"), "w+") as out, open(os.path.join(tmp, "err"), "w+") as err:
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env, start_new_session=True)
                try:
                    rc = proc.wait(timeout=settings["timeout_s"])
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, 9)  # its own session: the child and anything it started
                    proc.wait()
                    return {"status": "timeout", "error": f"killed after {settings['timeout_s']:g} s (wall-clock timeout)",
                            "command": cmd, "report": None, "wall_time_s": time.perf_counter() - t0}  # fmt: skip
                err.seek(0)
                stderr = err.read()
        except OSError as exc:
            return {"status": "failed", "error": f"could not start sbax: {exc}", "command": cmd, "report": None}
        wall = time.perf_counter() - t0
        report = None
        if os.path.isfile(report_json):
            try:
                report = _normalise_sbax(json.loads(Path(report_json).read_text()))
            except (json.JSONDecodeError, OSError) as exc:
                return {"status": "failed", "error": f"unreadable report: {exc}", "command": cmd, "report": None, "wall_time_s": wall}
    if report is None:
        status = "unavailable" if rc == 2 and ("invalid choice" in stderr or "unrecognized arguments" in stderr) else "failed"
        return {"status": status, "error": f"exit status {rc}: {_tail(stderr)}", "command": cmd, "report": None, "wall_time_s": wall}
    status, error = _classify(report)
    if rc != 0 and status == "ok":
        status, error = "failed", f"exit status {rc}: {_tail(stderr)}"
    return {"status": status, "error": error, "command": cmd, "report": report, "wall_time_s": wall}


def _run_ceres(solver: SolverSpec, path: str, settings: dict, ceres_state: dict) -> dict:
    from sbax.bench.ceres import run_ceres
    from sbax.errors import SbaxInputError

    if ceres_state.get("unavailable"):
        return {"status": "unavailable", "error": ceres_state["unavailable"], "command": None, "report": None}
    opts = dict(solver.ceres_options)
    t0 = time.perf_counter()
    try:
        rep = run_ceres(
            path, **opts, loss=settings["loss"], max_iterations=settings["max_iterations"],
            function_tolerance=settings["function_tolerance"], gradient_tolerance=settings["gradient_tolerance"],
            parameter_tolerance=settings["parameter_tolerance"], threads=settings["threads"],
            timeout_s=settings["timeout_s"], max_solver_time_s=float(settings["max_solver_time_s"]),
        )  # fmt: skip
    except TimeoutError as exc:
        return {"status": "timeout", "error": str(exc), "command": None, "report": None, "wall_time_s": time.perf_counter() - t0}
    except (SbaxInputError, RuntimeError, ValueError, OSError) as exc:
        return {"status": "failed", "error": _tail(str(exc)), "command": None, "report": None, "wall_time_s": time.perf_counter() - t0}
    report = _normalise_ceres(rep)
    status, error = _classify(report)
    return {"status": status, "error": error, "command": rep.get("command"), "report": report, "wall_time_s": rep.get("wall_time_s")}


ONE_CLUSTER_LABEL = "lm (one cluster)"


def _one_cluster(report: dict | None) -> bool:
    """An STBA run whose every clustering was one cluster is LM, and is labelled so in every table
    and profile (Γ at least the number of cameras)."""
    counts = [it.get("num_clusters") for it in (report or {}).get("iterations") or []]
    counts = [c for c in counts if c is not None]
    return bool(counts) and max(counts) <= 1


def run_one(problem: str, solver_name: str, path: str, settings: dict, *, env: dict, ceres_state: dict) -> dict:
    """Runs one solver on one problem file; returns the (not yet annotated) record."""
    solver = SOLVERS.get(solver_name)
    if solver is None:
        return {"problem": problem, "solver": solver_name, "status": "unavailable", "error": f"unknown solver {solver_name!r}",
                "report": None, "command": None}  # fmt: skip
    if solver.backend == "sbax":
        res = _run_sbax(solver, path, settings, env)
    else:
        res = _run_ceres(solver, path, settings, ceres_state)
    cmd = res.get("command")
    if _one_cluster(res.get("report")):
        solver_name = f"{solver_name}={ONE_CLUSTER_LABEL}"
    return {
        "problem": problem, "solver": solver_name, "status": res["status"], "error": res.get("error"),
        "backend": solver.backend, "solver_description": solver.description,
        "command": cmd, "command_str": _display(cmd) if cmd else None, "wall_time_s": res.get("wall_time_s"),
        "report": res.get("report"),
    }  # fmt: skip


# --------------------------------------------------------------------------------------------
# The suite


def _select(names: list[str] | None, default: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(names) if names else default


def run_suite(
    suite: str,
    output_dir: str | os.PathLike,
    *,
    problems: list[str] | None = None,
    solvers: list[str] | None = None,
    repeats: int | None = None,
    timeout_s: float | None = None,
    max_iterations: int | None = None,
    report_only: bool = False,
    benchmarks_md: bool = True,
    command: str | None = None,
    log=print,
) -> int:
    """Runs a named suite into ``output_dir`` and writes its reports; returns an exit status.

    0 when every run produced a record (whatever its status), 2 for an unknown suite,
    problem or solver. ``report_only`` rebuilds the tables and plots from the existing
    ``results.jsonl`` without running anything. ``evals`` is the micro-benchmark suite
    (:mod:`sbax.bench.evals`).
    """
    out = Path(output_dir).resolve()
    if command is None:
        command = _display([*sbax_command(), "bench", "--suite", suite, "--output-dir", str(output_dir)])
    if suite == "evals":
        from sbax.bench.evals import PROBLEMS as EVAL_PROBLEMS
        from sbax.bench.evals import run_evals

        unknown = [p for p in (problems or []) if p not in PROBLEMS]
        if unknown:
            log(f"sbax bench: unknown problem: {', '.join(unknown)}; problems: {', '.join(PROBLEMS)}")
            return 2
        return run_evals(out, benchmarks_md=benchmarks_md, command=command, report_only=report_only, log=log,
                         repeats=repeats, problems=tuple(problems or EVAL_PROBLEMS),
                         timeout_s=float(timeout_s or 900.0))  # fmt: skip
    if suite not in SUITES:
        log(f"sbax bench: unknown suite {suite!r}; suites: {', '.join([*SUITES, 'evals'])}")
        return 2
    spec = SUITES[suite]
    chosen_problems = _select(problems, spec.problems)
    chosen_solvers = _select(solvers, spec.solvers)
    unknown = [p for p in chosen_problems if p not in PROBLEMS] + [s for s in chosen_solvers if s not in SOLVERS]
    if unknown:
        log(f"sbax bench: unknown problem/solver: {', '.join(unknown)}; problems: {', '.join(PROBLEMS)}; solvers: {', '.join(SOLVERS)}")
        return 2
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    meta_path = out / f"suite-{suite}.json"
    if report_only:
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"suite": suite, "command": command}
        return _write_reports(spec, out, meta, benchmarks_md, log)

    t_start = time.perf_counter()
    started = _dt.datetime.now(_dt.timezone.utc)
    run_id = started.strftime("%Y%m%dT%H%M%S.%fZ")
    settings = _common_settings(spec, timeout_s, max_iterations)
    n_repeats = int(repeats or spec.repeats)
    env = dict(os.environ)
    env.update({k: str(settings["threads"]) for k in _THREAD_VARS})
    env.pop("SBAX_NO_NUMBA", None)

    # Ceres: build once, up front (its build time counts in the suite's time).
    ceres_state: dict = {}
    ceres_binary = None
    if any(SOLVERS[s].backend == "ceres" for s in chosen_solvers):
        from sbax.bench.ceres import build_ceres_driver, ceres_available

        if not ceres_available():
            ceres_state["unavailable"] = "Ceres peer unavailable: needs cmake, a C++ compiler and libceres-dev"
        else:
            t0 = time.perf_counter()
            try:
                ceres_binary = build_ceres_driver()
                ceres_state["build_time_s"] = time.perf_counter() - t0
            except RuntimeError as exc:
                ceres_state["unavailable"] = f"building the Ceres driver failed: {_tail(str(exc), 600)}"
    with thread_env(settings["threads"]):  # run_ceres's driver inherits these
        return _run_suite_body(spec, suite, out, results, meta_path, run_id, started, t_start, settings, n_repeats, env,
                               ceres_state, ceres_binary, chosen_problems, chosen_solvers, command, benchmarks_md, log)  # fmt: skip


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def thread_env(threads: int):
    """Sets the BLAS / OpenMP thread variables of this process (and so of its children) for a while."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: str(threads) for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_suite_body(spec, suite, out, results, meta_path, run_id, started, t_start, settings, n_repeats, env,
                    ceres_state, ceres_binary, chosen_problems, chosen_solvers, command, benchmarks_md, log) -> int:  # fmt: skip
    machine = machine_info(ceres_binary)
    git = git_info()
    log(f"sbax bench --suite {suite}: {len(chosen_problems)} problems x {len(chosen_solvers)} solvers -> {out}")
    problem_info, skipped = prepare_problems(chosen_problems, PROBLEMS, out / "data", log)
    if problem_info and any(SOLVERS[s].backend != "ceres" for s in chosen_solvers):
        warm_up_kernels(env, log)
    process = None
    if suite == "memory":  # the commands that solve nothing, measured before the runs
        process = _memory.process_costs(sbax_command(), data_root() / str(PROBLEMS["ladybug-49"].bal_path), env)
    n_records = 0
    for name, info in problem_info.items():
        for solver in chosen_solvers:
            for rep_i in range(n_repeats):
                rec = run_one(name, solver, info["path"], settings, env=env, ceres_state=ceres_state)
                rec.update({
                    "suite": suite, "run_id": run_id, "repeat": rep_i, "settings": settings,
                    "problem_info": {k: v for k, v in info.items() if k != "commands"} | {"description": PROBLEMS[name].description},
                    "machine": machine, "git": git, "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                })  # fmt: skip
                _append_jsonl(results, rec)
                n_records += 1
                log(_one_line(rec))
    elapsed = time.perf_counter() - t_start
    meta = {
        "suite": suite, "description": spec.description, "run_id": run_id, "command": command,
        "quality_reference": spec.quality_reference, "speedups": [[t, list(peers)] for t, peers in spec.speedups],
        "started": started.isoformat(timespec="seconds"), "elapsed_s": elapsed, "settings": settings,
        "repeats": n_repeats, "problems": list(chosen_problems), "solvers": list(chosen_solvers),
        "skipped_problems": skipped, "problem_info": problem_info, "machine": machine, "git": git, "process": process,
        "ceres_build_time_s": ceres_state.get("build_time_s"), "ceres_unavailable": ceres_state.get("unavailable"),
        "load_average_end": _loadavg(),
    }  # fmt: skip
    _write_text(meta_path, json.dumps(_clean(meta), indent=1))
    rc = _write_reports(spec, out, meta, benchmarks_md, log)
    log(f"sbax bench --suite {suite}: {n_records} runs in {elapsed:.0f} s (reports written in {time.perf_counter() - t_start - elapsed:.0f} s)")
    return rc


def _one_line(rec: dict) -> str:
    rep = rec.get("report") or {}
    if rep:
        n = rep.get("num_observations") or 0
        mse = 2 * _float(rep.get("final_cost")) / n if n else math.nan
        return (f"  {rec['solver']:<26s} {rec['status']:<11s} MSE {mse:.4g}  {rep.get('num_iterations')} it  "
                f"{_float(rep.get('total_time_s')):.2f} s  {_float(rep.get('peak_rss_mb')):.0f} MB  {rep.get('termination_type')}")  # fmt: skip
    return f"  {rec['solver']:<26s} {rec['status']:<11s} {rec.get('error') or ''}"[:300]


def _write_text(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically (the output rule: a reader never sees half a file)."""
    from sbax.io._text import atomic_output

    with atomic_output(path) as tmp:
        Path(tmp).write_text(text)


def _copy(src, dest: Path) -> None:
    from sbax.io._text import atomic_output

    with atomic_output(dest) as tmp:
        shutil.copyfile(src, tmp)


def _write_reports(spec: SuiteSpec, out: Path, meta: dict, benchmarks_md: bool, log) -> int:
    from sbax.bench import report

    records = report.latest_records(load_results(out / "results.jsonl"), spec.name)
    if not records:
        log(f"sbax bench: no results for suite {spec.name} in {out / 'results.jsonl'}")
    pngs = report.write_plots(records, out, meta)
    text = report.render_report(records, meta, [Path(p).name for p in pngs], RATIO_PAIRS)
    if spec.name == "memory":
        text += "\n" + _memory.render(records, [Path(p).name for p in _memory.plot(records, out)], meta.get("process"))
    _write_text(out / "report.md", text)
    log(f"wrote {out / 'report.md'}")
    if benchmarks_md:
        docs = REPO_ROOT / "docs" / "bench"
        docs.mkdir(parents=True, exist_ok=True)
        linked = []
        for p in pngs:
            dest = docs / f"{spec.name}-{Path(p).name}"
            _copy(p, dest)
            linked.append(dest)
        section = report.render_report(records, meta, [str(p.relative_to(REPO_ROOT)) for p in linked], RATIO_PAIRS,
                                       heading_level=2, for_benchmarks_md=True)  # fmt: skip
        if spec.name == "stba-ablation":
            figs = []
            for p in _ablation.plot(records, out):
                dest = docs / f"{spec.name}-{Path(p).name}"
                _copy(p, dest)
                figs.append(str(dest.relative_to(REPO_ROOT)))
            section += "\n" + _ablation.render(records, figs)
        if spec.name == "memory":
            figs = []
            for p in _memory.plot(records, out):
                dest = docs / f"{spec.name}-{Path(p).name}"
                _copy(p, dest)
                figs.append(str(dest.relative_to(REPO_ROOT)))
            section += "\n" + _memory.render(records, figs, meta.get("process"))
        report.update_benchmarks_md(REPO_ROOT / "BENCHMARKS.md", spec.name, section)
        log(f"updated {REPO_ROOT / 'BENCHMARKS.md'} (section {spec.name}) and {docs}")
    return 0
