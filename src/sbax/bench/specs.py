"""The benchmark's problems, solvers and suites (registries), and making a problem's input ready.

See :mod:`sbax.bench.suite` for how a suite runs them.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sbax.bench import ablation as _ablation
from sbax.bench import memory_sweep as _memory
from sbax.bench.paths import data_root
from sbax.bench.records import clean, display, sbax_command, tail, write_text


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
    # issue 18's community-photo scene: 2000 cameras, 1.27M observations (1,267,722)
    ProblemSpec("community-2000-1270k", "synthetic community, 2000 cameras / ~1.27M observations, BAL-like start",
                synth_args=("--kind", "community", "--cameras", "2000", "--points", "262000", "--seed", "3"),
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
    # float32 storage of the Jacobian blocks in a float64 solve (--jacobian-dtype float32, issue 18)
    SolverSpec("sbax-lm-sparse-schur-f32j", "sbax", "sbax LM, sparse Schur (CHOLMOD), float32 Jacobian blocks",
               ("--method", "lm", "--linear-solver", "sparse-schur", "--jacobian-dtype", "float32"),
               family="sparse-schur"),
    SolverSpec("sbax-lm-iterative-schur-f32j", "sbax", "sbax LM, iterative Schur (PCG, Schur-Jacobi), float32 Jacobian blocks",
               ("--method", "lm", "--linear-solver", "iterative-schur", "--preconditioner", "schur-jacobi",
                "--jacobian-dtype", "float32"), family="iterative-schur"),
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
    SolverSpec("sbax-stba-f64j", "sbax", "sbax STBA, float64 Jacobian blocks (--jacobian-dtype float64; its default where "
               "it clusters is float32, which its cluster kernels read as stored)", ("--method", "stba", "--jacobian-dtype", "float64")),
    SolverSpec("sbax-stba-b16", "sbax", "sbax STBA, the dense clusters in 16 MiB batches (--stba-batch-mb 16: less memory, "
               "more time)", ("--method", "stba", "--stba-batch-mb", "16")),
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
    ("sbax-lm-sparse-schur-f32j", "ceres-sparse-schur"),
    ("sbax-lm-iterative-schur-f32j", "ceres-iterative-schur"),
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


def prepare_problems(names, specs, data_dir: Path, log=print, *, bal_dir: Path | None = None) -> tuple[dict, dict]:
    """Makes each named problem available: ``({name: info}, {name: why it is missing})``."""
    ready, skipped = {}, {}
    for name in names:
        log(f"problem {name}")
        info = prepare_problem(specs[name], data_dir, log=log, bal_dir=bal_dir)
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
    log(f"  {tail(done.stdout, 200).strip()}" if done.returncode == 0 else f"  warm-up failed: {tail(done.stderr, 300)}")


def prepare_problem(spec: ProblemSpec, data_dir: Path, log=print, *, bal_dir: Path | None = None) -> dict:
    """Makes a problem's input available; returns ``{"path", "source", ...}`` or ``{"missing": why}``.

    Real files are used in place, from ``bal_dir`` (default :func:`~sbax.bench.paths.data_root`). Synthetic ones are generated (``sbax synth`` then
    ``sbax perturb``) into ``data_dir`` unless the cached copy has the same key.
    """
    if not spec.synthetic:
        path = data_root(bal_dir) / spec.bal_path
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
        log(f"  $ {display(cmd)}")
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            return {"missing": f"generating {spec.name} failed: {(p.stderr or p.stdout).strip()[-2000:]}", "source": "synthetic"}
    info = {"commands": [display(c) for c in cmds], "generation_time_s": time.perf_counter() - t0}
    info.update(_truth_stats(truth))
    write_text(key_file, json.dumps(clean({"key": key, "info": info}), indent=1))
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
        from sbax.diagnostics import scene_statistics
        from sbax.io.formats import load_scene

        st = scene_statistics(load_scene(str(truth)))
        return {"truth_mse": st["mean_squared_error"], "num_cameras": st["num_cameras"], "num_points": st["num_points"],
                "num_observations": st["num_observations"]}  # fmt: skip
    except Exception:  # noqa: BLE001 - best effort: the statistic is informative only
        return {}
