"""The command line's vocabulary, below every command: argument types, the ``sbax solve`` options
and the one translation of parsed arguments into :class:`~sbax.solver.SolverOptions`
(:func:`options_from_args`), used by ``sbax solve``, ``sbax demo`` and the benchmark suite.
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import replace

from sbax.enums import (
    ClusteringType,
    ClusterPrecision,
    ClusterSolveType,
    DampingRule,
    DescriptorType,
    DoglegType,
    EdgeWeighting,
    LinearSolverType,
    Method,
    OrderingType,
    PreconditionerType,
    ReclusterRule,
    RotationUpdate,
    SeparatorRule,
    StepModel,
    TwoLevelFrom,
)
from sbax.execution import DEFAULT_START_TIMEOUT_S, DEFAULT_TASK_TIMEOUT_S, ExecutorType

MAX_SEED = 2**63 - 1
MAX_THREADS = 1024

#: The linear solvers a person may name; cluster-schur is STBA's own, built by its plan.
LINEAR_SOLVERS = [t.value for t in LinearSolverType if t is not LinearSolverType.CLUSTER_SCHUR]



def values(enum) -> list[str]:
    """An enum's values, in order: the ``choices`` of the option it backs."""
    return [m.value for m in enum]


def float_in(low: float | None = None, high: float | None = None, *, above: bool = False):
    """An argparse type: a finite float (NaN and Inf refused) in [low, high] ((low, high] with ``above``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        if low is not None and (value <= low if above else value < low):
            raise argparse.ArgumentTypeError(f"must be {'>' if above else '>='} {low:g}, got {text!r}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


def int_in(low: int | None = None, high: int | None = None):
    """An argparse type: an integer in [low, high]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if low is not None and value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {text!r}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"must be <= {high}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


NON_NEGATIVE = float_in(0.0)
POSITIVE = float_in(0.0, above=True)
COUNT = int_in(0)
AT_LEAST_ONE = int_in(1)
SEED = int_in(0, MAX_SEED)
THREADS = int_in(1, MAX_THREADS)


class ArgumentParser(argparse.ArgumentParser):
    """Errors in one line (``sbax: error: solve: argument --max-time: ...``), exit status 2."""

    def error(self, message: str):
        command = self.prog.removeprefix("sbax").strip()
        self.exit(2, f"sbax: error: {command + ': ' if command else ''}{message}\n")


def add_solve_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--method", default="lm", choices=values(Method),
                   help="ddlm: DeepLM's stochastic domain decomposition; sgd/rmsprop/adam: torch.optim baselines")
    p.add_argument("--max-cluster-size", type=COUNT, default=None,
                   help="STBA: Γ, the largest camera cluster (default 100; 0: one cluster); ddlm: the largest block")
    p.add_argument("--num-clusters", type=AT_LEAST_ONE, default=None,
                   help="ddlm: clusters including the separators (default 17 = 16 blocks + separators, as DeepLM)")
    p.add_argument("--global-reinit", action="store_true",
                   help="ddlm: rigid block descriptors with the separators (Eq. 5)")
    p.add_argument("--descriptor", default="rigid", choices=values(DescriptorType), help="ddlm: the block descriptor")
    p.add_argument("--max-epochs", type=COUNT, default=20, help="ddlm: epochs at most")
    p.add_argument("--inner-iterations", type=AT_LEAST_ONE, default=1,
                   help="ddlm: accepted LM steps per sub-problem and epoch (DeepLM: 1)")
    p.add_argument("--inner-retries", type=COUNT, default=3,
                   help="ddlm: rejected inner steps tried again per sub-problem and epoch (DeepLM: 0)")
    p.add_argument("--acceleration-depth", type=COUNT, default=2,
                   help="ddlm: epochs spanning the secant extrapolation after each epoch (0: none, as DeepLM)")
    p.add_argument("--separator-rule", default="points", choices=values(SeparatorRule),
                   help="ddlm: points: a point seen from two blocks is a separator, cameras stay in blocks; "
                        "paper: one random end of every cut edge (DeepLM Sec. 3.4)")
    p.add_argument("--executor", default="local", choices=values(ExecutorType),
                   help="ddlm: where sub-problems run; stba with ray: the observations sharded over Ray actors")
    p.add_argument("--address", default=None,
                   help="--executor ray: HOST:PORT of a running Ray cluster (default: start a local one)")
    p.add_argument("--workers", type=int_in(1, MAX_THREADS), default=1,
                   help="ddlm: sub-problems solved at once; "
                        "--executor ray without --address: CPUs of the local Ray (stba: its shards)")
    p.add_argument("--start-timeout", type=POSITIVE, default=DEFAULT_START_TIMEOUT_S, metavar="SECONDS",
                   help="--executor ray: fail when the cluster does not answer, or no worker runs a task, "
                        "within this time")
    p.add_argument("--task-timeout", type=NON_NEGATIVE, default=DEFAULT_TASK_TIMEOUT_S, metavar="SECONDS",
                   help="--executor ray: fail when no task finishes within this time (0: no limit)")
    p.add_argument("--learning-rate", type=POSITIVE, default=1e-3, help="sgd/rmsprop/adam")
    p.add_argument("--clustering", default="stochastic", choices=values(ClusteringType), help="STBA")
    p.add_argument("--no-correction", action="store_true", help="STBA: no steepest-descent correction (STBA*)")
    p.add_argument("--cluster-solve", default="dense", choices=values(ClusterSolveType),
                   help="STBA: dense Cholesky per cluster, or CHOLMOD")
    p.add_argument("--stba-batch-mb", type=NON_NEGATIVE, default=0.0, metavar="MB",
                   help="STBA: assemble and factor the dense clusters in batches of at most this many MiB sharing one "
                        "buffer, for less memory and more time (0: all at once)")
    p.add_argument("--stba-precision", default=str(ClusterPrecision.FLOAT32), choices=values(ClusterPrecision),
                   help="STBA: store and factor the dense cluster matrices in this precision (float32: half their memory; "
                        "right-hand sides, steps and costs stay float64; one cluster is float64)")
    p.add_argument("--edge-weighting", default="covisible", choices=values(EdgeWeighting),
                   help="STBA camera graph (jaccard: public code)")
    p.add_argument("--local-softmax", action="store_true", help="STBA SGC: per-cluster softmax (public code)")
    p.add_argument("--complementary", action="store_true",
                   help="STBA SGC: first merge the pairs the last clustering cut (public code)")
    p.add_argument("--positive-gain-only", action="store_true",
                   help="STBA SGC: merge only while the modularity rises (Louvain's stop)")
    p.add_argument("--recluster", default="every-iteration", choices=values(ReclusterRule),
                   help="STBA: when to draw a new clustering "
                        "(after-success: the public code's, with each new linearisation)")
    p.add_argument("--stba-model", default="full", choices=values(StepModel),
                   help="STBA: the model the step quality is measured against")
    p.add_argument("--coarse-vectors", type=int_in(0, 1024), default=16,
                   help="STBA: coarse vectors per cluster of the two-level step, besides the cluster's own split step")
    p.add_argument("--two-level-from", default="adaptive", choices=values(TwoLevelFrom),
                   help="STBA: take the two-level step from the start; or the split step until a step is rejected; or "
                        "the split step until it achieves less than --min-split-efficiency of LM's model decrease")
    p.add_argument("--min-split-efficiency", type=float_in(0.0, 1.0), default=0.99,
                   help="STBA, --two-level-from adaptive: the lower bound η on the split step's share of LM's model "
                        "decrease")
    p.add_argument("--split-step", action="store_true",
                   help="STBA: the paper's split step alone (no two-level step, no floor on λ)")
    p.add_argument("--min-lambda", type=NON_NEGATIVE, default=0.0,
                   help="lower bound on the LM damping λ (max trust-region radius 1/λ; STBA Fig. 8 uses 0.1)")
    p.add_argument("--dogleg", default="traditional", choices=values(DoglegType), help="Dog-leg variant")
    p.add_argument("--linear-solver", default="sparse-schur", choices=LINEAR_SOLVERS,
                   help="the damped normal equations: dense (small problems), sparse Schur (CHOLMOD), "
                        "iterative Schur (PCG on the reduced camera system), cg (full-system PCG)")
    p.add_argument("--preconditioner", default="schur-jacobi", choices=values(PreconditionerType),
                   help="PCG preconditioner (iterative-schur, cg)")
    p.add_argument("--ordering", default="default", choices=values(OrderingType),
                   help="CHOLMOD ordering (default: the cameras' own order where the reduced camera system is a band, "
                        "as in a sequence, else the better of AMD and METIS)")
    p.add_argument("--sparse-library", default="cholmod", choices=["cholmod", "scipy"],
                   help="sparse Schur factorisation: CHOLMOD (scikit-sparse), "
                        "or SciPy's SuperLU where CHOLMOD is not installed")
    p.add_argument("--damping", default="ceres", choices=values(DampingRule), help="LM damping rule")
    p.add_argument("--loss", default="trivial",
                   help="robust loss on each squared residual norm: "
                        "trivial | huber:S | cauchy:S | soft_l1:S | tukey:S (S: the scale, pixels)")
    p.add_argument("--max-iterations", type=COUNT, default=50, help="max_num_iterations (ddlm: see --max-epochs)")
    p.add_argument("--max-time", type=NON_NEGATIVE, default=1e9, help="max_solver_time_in_seconds")
    p.add_argument("--function-tolerance", type=NON_NEGATIVE, default=1e-6,
                   help="stop when |cost change| / cost <= this")
    p.add_argument("--gradient-tolerance", type=NON_NEGATIVE, default=1e-10,
                   help="stop when max |projected gradient| <= this")
    p.add_argument("--parameter-tolerance", type=NON_NEGATIVE, default=1e-8,
                   help="stop when |step| <= this (|x| + this)")
    p.add_argument("--max-linear-iterations", type=AT_LEAST_ONE, default=500,
                   help="PCG iterations per linear solve at most")
    p.add_argument("--rotation-update", default="additive", choices=values(RotationUpdate),
                   help="angle-axis update: additive (Ceres's BAL example) or on the SO(3) manifold")
    p.add_argument("--fix-intrinsics", action="store_true", help="refine 6-dof poses only")
    p.add_argument("--refine-principal-point", action="store_true", help="COLMAP models: refine cx, cy too")
    p.add_argument("--seed", type=SEED, default=0, help="seed of every random choice (clusterings, decompositions)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"],
                   help="floating-point type of the solve")
    p.add_argument("--jacobian-dtype", default=None, choices=["float64", "float32"],
                   help="storage of the Jacobian blocks (None: --dtype, and float32 for --method stba where it "
                        "clusters); float32 with --dtype float64 halves their memory, every product still "
                        "accumulating in float64 (docs/memory.md)")
    p.add_argument("--threads", type=THREADS, default=2, help="threads of the compiled kernels, torch and CHOLMOD")
    p.add_argument("--output",
                   help="write the refined problem here (in the input's format unless the suffix or an existing "
                        "folder's model says otherwise; without a suffix, a folder: an existing one, or a new one "
                        "when the input is a COLMAP model)")
    p.add_argument("--overwrite", action="store_true",
                   help="allow --output to name the input (it is replaced atomically)")
    p.add_argument("--report-json", help="write the solver summary as JSON")
    p.add_argument("--log-csv", help="write the per-iteration table as CSV")
    p.add_argument("--checkpoint", metavar="DIR",
                   help="keep the solver state in DIR (atomically) to --resume a killed solve")
    p.add_argument("--checkpoint-every", type=AT_LEAST_ONE, default=1, metavar="N",
                   help="write the checkpoint every N iterations")
    p.add_argument("--resume", metavar="DIR", help="continue the solve checkpointed in DIR (same input and options)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress line (it shows only on a terminal anyway)")
    p.add_argument("--verbose", type=int, default=2, choices=[0, 1, 2],
                   help="0: silent, 1: the final report, 2: also the per-iteration table")


def options_from_args(args):
    from sbax.linear_solvers import LinearSolverOptions
    from sbax.minimizers import TrustRegionOptions
    from sbax.options import ExecutionOptions, SolverOptions

    tr = TrustRegionOptions(
        strategy="dogleg" if args.method == "dogleg" else "levenberg-marquardt",
        dogleg_type=args.dogleg, damping_rule=args.damping, max_num_iterations=args.max_iterations,
        max_solver_time_in_seconds=args.max_time, function_tolerance=args.function_tolerance,
        gradient_tolerance=args.gradient_tolerance, parameter_tolerance=args.parameter_tolerance,
    )
    if args.damping == "stba-paper":  # Algorithm 1 of the STBA paper: ×3 / ÷3, any cost decrease accepted
        tr = replace(tr, min_relative_decrease=0.0, step_acceptance="cost-decrease")
    ls = LinearSolverOptions(
        type=args.linear_solver, preconditioner=args.preconditioner, ordering=args.ordering,
        sparse_library=args.sparse_library, max_num_iterations=args.max_linear_iterations,
    )
    from sbax.clustering import ClusteringOptions, StochasticClusteringOptions
    from sbax.minimizers.stba import StbaOptions

    clustering = ClusteringOptions(
        clustering_type=args.clustering, complementary=args.complementary, edge_weighting=args.edge_weighting,
        stochastic=StochasticClusteringOptions(
            max_cluster_size=(100 if args.max_cluster_size is None else args.max_cluster_size) or None,
            local_softmax=args.local_softmax, positive_gain_only=args.positive_gain_only))
    stba = StbaOptions(correction=not args.no_correction, cluster_solve=args.cluster_solve, dense_batch_mb=args.stba_batch_mb,
                       cluster_precision=args.stba_precision,
                       recluster=args.recluster, model=args.stba_model,
                       coarse_vectors=None if args.split_step else args.coarse_vectors,
                       two_level_from=args.two_level_from, min_split_efficiency=args.min_split_efficiency,
                       **({"min_lambda": 0.0} if args.split_step else {}))
    if args.min_lambda > 0:
        tr = replace(tr, max_trust_region_radius=1.0 / args.min_lambda,
                     initial_trust_region_radius=min(tr.initial_trust_region_radius, 1.0 / args.min_lambda))
    from sbax.decomposition import DecompositionOptions
    from sbax.decomposition.minimizer import DECOMPOSITION_CLUSTERINGS
    from sbax.minimizers.first_order import FirstOrderOptions

    if args.method == "ddlm" and args.clustering not in DECOMPOSITION_CLUSTERINGS:
        raise ValueError(f"--method ddlm: --clustering must be stochastic or fixed, got {args.clustering}")
    clustering_dd = args.clustering if args.clustering in DECOMPOSITION_CLUSTERINGS else ClusteringType.STOCHASTIC
    num_clusters = args.num_clusters if args.num_clusters is not None else (None if args.max_cluster_size else 17)
    decomposition = DecompositionOptions(
        num_clusters=num_clusters, max_cluster_size=args.max_cluster_size or None, clustering=clustering_dd,
        global_reinit=args.global_reinit, descriptor=args.descriptor, max_num_epochs=args.max_epochs,
        inner_iterations=args.inner_iterations, inner_retries=args.inner_retries,
        acceleration_depth=args.acceleration_depth, separator_rule=args.separator_rule,
        function_tolerance=args.function_tolerance)
    execution = ExecutionOptions(num_threads=args.threads, executor=args.executor, num_workers=args.workers,
                                 address=args.address, start_timeout_s=args.start_timeout,
                                 task_timeout_s=args.task_timeout or None)
    import torch

    from sbax.evaluator import EvaluatorOptions

    # storage in the parameters' own dtype is the default (None), so that naming it changes no fingerprint
    # (STBA's default is float32 where it clusters, so there a named float64 is kept)
    stored = args.jacobian_dtype
    if stored == getattr(args, "dtype", "float64") and str(args.method) != "stba":
        stored = None
    evaluator = EvaluatorOptions(jacobian_dtype=None if stored is None else getattr(torch, stored))
    return SolverOptions(method=args.method, seed=args.seed, trust_region=tr, linear_solver=ls, execution=execution,
                         evaluator=evaluator,
                         clustering=clustering, stba=stba, decomposition=decomposition,
                         first_order=FirstOrderOptions(learning_rate=args.learning_rate))


def ba_options_from_args(args):
    import torch

    from sbax.ba import BundleAdjustmentOptions
    from sbax.losses import parse_loss

    device = args.device
    if not re.fullmatch(r"cpu|cuda(:[0-9]{1,4})?", device):
        raise ValueError(f"--device {device!r}: expected cpu, cuda or cuda:N")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine")
    if device.startswith("cuda:") and int(device[5:]) >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return BundleAdjustmentOptions(
        loss=parse_loss(args.loss), rotation_update=args.rotation_update, refine_intrinsics=not args.fix_intrinsics,
        refine_principal_point=args.refine_principal_point, dtype=getattr(torch, args.dtype), device=device,
    )


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help line ends with its default."""


def solve_parser():
    p = ArgumentParser(prog="sbax solve", formatter_class=HelpFormatter)
    p.add_argument("path", help=PATH_HELP)
    add_solve_options(p)
    return p


PATH_HELP = "a BAL file (.txt, .bz2, .gz), a Bundler .out, a COLMAP sparse model folder or a libmv .bin"


def solve_arguments(path: str = "-", **overrides) -> argparse.Namespace:
    """The arguments of ``sbax solve PATH`` with every option at its default but ``overrides``
    (by destination name: ``max_iterations=10``), without writing them out as a command line."""
    args = solve_parser().parse_args([path])
    unknown = sorted(set(overrides) - set(vars(args)))
    if unknown:
        raise ValueError(f"not options of sbax solve: {unknown}")
    vars(args).update(overrides)
    return args
