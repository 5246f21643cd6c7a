"""Compiling the kernels before anything is timed.

The CPU kernels are compiled by numba the first time each is called with a new signature, and
kept in numba's on-disk cache (see :mod:`sbax.kernels.jit`). A first call that compiles costs
seconds; one that loads from the cache, milliseconds. Two places make sure no solve's clock holds
either:

- ``sbax warm-up`` (run by ``scripts/bootstrap.sh``): every plan below in float64 and float32, so
  that the cache holds every kernel for this CPU after set-up (a cache written on another CPU is
  keyed to that CPU and is recompiled here, at set-up).
- :func:`warm_up_solve`, called by the command line before the solve's clock starts: the same
  method, linear solver, loss and dtype on a tiny synthetic scene, two iterations, so that the
  kernels the solve will call are in memory (loaded, or compiled where the cache lacks them) —
  as Ceres's code is loaded with its shared library before its own timer starts.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from functools import lru_cache

import torch

log = logging.getLogger(__name__)

# (method, linear solver, preconditioner, extra SolverOptions changes) covering every kernel.
PLANS = (
    ("lm", "sparse-schur", "schur-jacobi"),
    ("lm", "iterative-schur", "jacobi"),
    ("lm", "iterative-schur", "schur-jacobi"),
    ("lm", "iterative-schur", "cluster-jacobi"),
    ("lm", "cg", "jacobi"),
    ("lm", "dense", "jacobi"),
    ("dogleg", "sparse-schur", "schur-jacobi"),
    ("stba", "sparse-schur", "schur-jacobi"),
    ("ddlm", "sparse-schur", "schur-jacobi"),
)
CLUSTERINGS = ("louvain", "kmeans", "ncut")  # STBA's baseline clusterings, which have kernels of their own


@lru_cache(maxsize=1)
def _tiny_scene():
    """Eight cameras and a few hundred points, perturbed: small enough to solve in milliseconds,
    large enough that clusterings have several clusters and every code path runs."""
    from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene

    truth = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=8, num_points=300, seed=0, num_landmarks=2,
                                     min_camera_observations=5))
    return perturb_scene(truth, point_sigma=0.05, camera_sigma=0.05, rotation_sigma=0.002, seed=1)


def _tiny_scene_like(scene):
    """The tiny scene in ``scene``'s layout where that is not BAL's (one SNAVELY camera per image): the
    same camera model and intrinsics width, images sharing intrinsics as they do in ``scene`` (two
    shared cameras), the real scene's first intrinsics, and observations that this model projects
    (plus the tiny scene's perturbation), so that the warm-up solve calls the kernels of the real
    solve's parameter groups (poses, intrinsics, points), not those of BAL's merged cameras."""
    import numpy as np

    from sbax.io.convert import _flip_poses
    from sbax.io.scene import CameraModel

    tiny = _tiny_scene()
    if scene is None or scene.num_cameras == 0 or (
            scene.camera_model == CameraModel.SNAVELY and scene.intrinsics.shape[0] == scene.num_cameras
            and np.array_equal(scene.camera_intrinsics_index, np.arange(scene.num_cameras))):
        return tiny
    from sbax.cameras import ReprojectionError

    m = tiny.num_cameras
    k = 1 if scene.intrinsics.shape[0] == 1 else 2
    rows = np.asarray(scene.intrinsics, dtype=np.float64)[np.asarray(scene.camera_intrinsics_index)[:k]]
    rotations, translations = _flip_poses(tiny)  # looking down +z, as COLMAP's and libmv's cameras do
    like = replace(tiny, camera_model=scene.camera_model, rotations=rotations, translations=translations,
                   intrinsics=np.ascontiguousarray(rows), camera_intrinsics_index=np.arange(m, dtype=np.int64) % k,
                   extras={})
    # Observations: where the model projects the points (the residual at zero observations), then the
    # image-space size of the tiny scene's noise, so the solve has something to do.
    f = ReprojectionError(scene.camera_model, merged_camera=False)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    poses = t(np.concatenate([like.rotations, like.translations], 1))[like.camera_index]
    intr = t(like.intrinsics)[like.camera_intrinsics_index[like.camera_index]]
    pred = f.evaluate([poses, intr, t(like.points)[like.point_index]], torch.zeros(like.num_observations, 2,
                      dtype=torch.float64), False)[0]
    noise = np.random.default_rng(2).normal(scale=0.5, size=(like.num_observations, 2))
    return replace(like, observations=pred.numpy() + noise)


def _tiny_options(options, scene=None):
    """The solve ``options`` describe, cut to two iterations on the tiny scene, in this process. Its
    clusters have 3 cameras, except where the real solve's are one (Γ = ∞, or Γ at least the real
    ``scene``'s cameras): that solve is LM in float64 throughout (sbax.plans._stba_jacobian_storage),
    whose kernels' signatures a clustered warm-up (float32 storage) would not compile."""
    from sbax.execution import ExecutorType

    tr = replace(options.trust_region, max_num_iterations=2, max_solver_time_in_seconds=1e9)
    gamma = options.clustering.max_cluster_size
    one_cluster = not gamma or (scene is not None and gamma >= scene.num_cameras)
    clustering = replace(options.clustering, stochastic=replace(options.clustering.stochastic,
                                                                max_cluster_size=0 if one_cluster else 3))
    decomposition = replace(options.decomposition, num_clusters=3, max_cluster_size=None, max_num_epochs=1)
    execution = replace(options.execution, executor=ExecutorType.LOCAL, num_workers=1, address=None)
    return replace(options, trust_region=tr, clustering=clustering, decomposition=decomposition, execution=execution)


def warm_up_solve(options, ba_options=None, scene=None) -> None:
    """Runs the solve that ``options`` (a :class:`sbax.solver.SolverOptions`) and ``ba_options``
    describe on a tiny scene, so that its kernels are compiled or loaded before anything is timed;
    given the real ``scene``, on a tiny scene of its layout (:func:`_tiny_scene_like`)."""
    from sbax.ba import BundleAdjustmentOptions, problem_from_scene
    from sbax.kernels import HAVE_NUMBA
    from sbax.solver import solve

    if not HAVE_NUMBA:
        return
    ba_options = ba_options or BundleAdjustmentOptions()
    if ba_options.device != "cpu" and not str(ba_options.device).startswith("cpu"):
        return  # the CUDA path is torch's; nothing to compile here
    import sbax.evaluator as evaluator

    threads = torch.get_num_threads()
    rng_state = torch.random.get_rng_state()
    # The tiny scene is below the size where J x and Jᵀy take the compiled kernels: lower it for
    # the warm-up, so that a real solve does not load them inside its clock.
    min_rows, evaluator.COMPILED_MIN_ROWS = evaluator.COMPILED_MIN_ROWS, 1
    try:
        problem = problem_from_scene(_tiny_scene_like(scene), ba_options)
        solve(problem, _tiny_options(options, scene))
        if str(options.method) == "stba" and str(options.stba.cluster_precision) == "float32":
            # float32 cluster matrices still assemble in float64 where a float32 factorisation fails
            # and where a clustering has one cluster: those kernels' float64 signatures too
            float64 = replace(options, stba=replace(options.stba, cluster_precision="float64"))
            solve(problem_from_scene(_tiny_scene_like(scene), ba_options), _tiny_options(float64, scene))
    finally:
        evaluator.COMPILED_MIN_ROWS = min_rows
        torch.set_num_threads(threads)
        torch.random.set_rng_state(rng_state)


def warm_up_rig_kernel() -> None:
    """Loads (or compiles) the rig reprojection kernel (COLMAP frames of several images,
    :class:`sbax.cameras.RigReprojectionError`), with and without Jacobians: two observations."""
    from sbax.cameras import RigReprojectionError
    from sbax.io.scene import CameraModel
    from sbax.kernels import HAVE_NUMBA

    if not HAVE_NUMBA:
        return
    f = RigReprojectionError(CameraModel.SIMPLE_RADIAL)
    tables = [torch.tensor([[0.1, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64),
              torch.tensor([[500.0, 320.0, 240.0, 0.0]], dtype=torch.float64),
              torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64)]
    eye = torch.eye(3, dtype=torch.float64).reshape(1, 9)
    zeros = torch.zeros(2, 3, dtype=torch.float64)
    data = torch.cat([zeros[:, :2], eye.expand(2, 9), zeros], 1)
    indices = [torch.zeros(2, dtype=torch.int64)] * 3
    for jacobians in (False, True):
        f.evaluate_indexed(tables, indices, data, jacobians)


def warm_up_all(report=print) -> float:
    """Compiles every kernel (float64 and float32, every plan); returns the seconds it took."""
    from sbax.ba import BundleAdjustmentOptions
    from sbax.clustering import ClusteringOptions
    from sbax.decomposition import DecompositionOptions
    from sbax.linear_solvers import LinearSolverOptions
    from sbax.losses import parse_loss
    from sbax.solver import SolverOptions

    started = time.perf_counter()
    for dtype in (torch.float64, torch.float32):
        for refine_intrinsics in (True, False):
            ba = BundleAdjustmentOptions(dtype=dtype, refine_intrinsics=refine_intrinsics, loss=parse_loss("huber:1"))
            for method, linear_solver, preconditioner in PLANS:
                t0 = time.perf_counter()
                ls = LinearSolverOptions(type=linear_solver, preconditioner=preconditioner, cluster_size=3)
                warm_up_solve(SolverOptions(method=method, linear_solver=ls), ba)
                if method == "ddlm":
                    warm_up_solve(SolverOptions(method=method, linear_solver=ls,
                                                decomposition=DecompositionOptions(global_reinit=True)), ba)
                report(f"  {str(dtype).removeprefix('torch.'):8s} {'intrinsics' if refine_intrinsics else 'poses':10s} "
                       f"{method:6s} {linear_solver:15s} {preconditioner:14s} {time.perf_counter() - t0:6.1f} s")
        if dtype == torch.float64:  # float32 storage of float64 blocks (--jacobian-dtype float32): kernels of their own
            from sbax.evaluator import EvaluatorOptions

            narrow = EvaluatorOptions(jacobian_dtype=torch.float32)
            for method, linear_solver, preconditioner in PLANS:
                if method == "lm" and linear_solver in ("sparse-schur", "iterative-schur"):
                    ls = LinearSolverOptions(type=linear_solver, preconditioner=preconditioner, cluster_size=3)
                    for refine_intrinsics in (True, False):
                        warm_up_solve(SolverOptions(method=method, linear_solver=ls, evaluator=narrow),
                                      BundleAdjustmentOptions(dtype=dtype, refine_intrinsics=refine_intrinsics))
        # COLMAP's layout (poses and shared intrinsics as their own groups): the generic Schur kernels.
        from sbax.io.convert import convert_camera_model

        colmap_like = convert_camera_model(_tiny_scene(), "RADIAL")[0]
        for method, linear_solver, preconditioner in PLANS:
            if method in ("stba", "lm") and linear_solver in ("sparse-schur", "iterative-schur"):
                ls = LinearSolverOptions(type=linear_solver, preconditioner=preconditioner, cluster_size=3)
                warm_up_solve(SolverOptions(method=method, linear_solver=ls), BundleAdjustmentOptions(dtype=dtype),
                              colmap_like)
        for clustering in CLUSTERINGS:
            warm_up_solve(SolverOptions(method="stba", clustering=ClusteringOptions(clustering_type=clustering)),
                          BundleAdjustmentOptions(dtype=dtype))
    t0 = time.perf_counter()
    warm_up_rig_kernel()
    report(f"  float64  rig poses  (COLMAP frames of several images)  {time.perf_counter() - t0:6.1f} s")
    return time.perf_counter() - started
