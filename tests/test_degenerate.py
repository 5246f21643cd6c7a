"""Degenerate problems: points seen once, cameras never seen, duplicate observations, points
behind the camera or at zero depth, NaN/Inf in parameters or along the way, gross outliers.
The solver never returns or writes non-finite values, rejects steps that lead to them, says
whether its result is usable, and converges with a robust loss; ``sbax info`` warns."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from sbax.ba import BundleAdjustmentOptions, problem_from_scene
from sbax.diagnostics import observation_depths, scene_diagnostics
from sbax.evaluator import Evaluator
from sbax.io.bal import write_bal
from sbax.io.scene import Scene
from sbax.losses import parse_loss
from sbax.minimizers import TrustRegionOptions
from sbax.problem import Problem
from sbax.residuals import AutodiffResidual
from sbax.solver import SolverOptions, solve
from sbax.summary import TerminationType
from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene


def sbax(*args):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def truth() -> Scene:
    return generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=20, num_points=800, seed=3, num_landmarks=2))


@pytest.fixture(scope="module")
def start(truth) -> Scene:
    return perturb_scene(truth, point_sigma=0.05, camera_sigma=0.05, rotation_sigma=0.002, seed=1)


@pytest.fixture(scope="module")
def base(start):
    """The plain solve of ``start`` (values, summary): the reference of several tests."""
    return solve(problem_from_scene(start), _opts())


def _opts(iterations: int = 30) -> SolverOptions:
    return SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=iterations))


def _finite(values) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in values.values())


def _with(scene: Scene, *, cams=None, points=None, obs=None) -> Scene:
    """``scene`` with cameras ``(rotations, translations, intrinsics)``, points and observations
    ``(camera_index, point_index, xy)`` appended."""
    s = replace(scene, extras={})
    if cams is not None:
        rot, trans, intr = cams
        m = s.num_cameras
        s = replace(s, rotations=np.vstack([s.rotations, rot]), translations=np.vstack([s.translations, trans]),
                    intrinsics=np.vstack([s.intrinsics, intr]),
                    camera_intrinsics_index=np.concatenate([s.camera_intrinsics_index, m + np.arange(len(rot))]))
    if points is not None:
        s = replace(s, points=np.vstack([s.points, points]))
    if obs is not None:
        cam, pt, xy = obs
        s = replace(s, camera_index=np.concatenate([s.camera_index, cam]),
                    point_index=np.concatenate([s.point_index, pt]), observations=np.vstack([s.observations, xy]))
    return s


def _project(scene: Scene, cam: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The Snavely projection of world points ``X [k, 3]`` in cameras ``cam [k]``."""
    one = replace(scene, camera_index=np.arange(len(cam)) * 0 + cam, point_index=np.arange(len(cam)),
                  points=X, observations=np.zeros((len(cam), 2)))
    problem = problem_from_scene(one)
    r = Evaluator(problem).residuals(problem.values())[0].numpy()
    return r  # residual = prediction - observation, with observation 0


# --------------------------------------------------------------------------------------------


def test_single_observation_points_and_unobserved_cameras(start, base):
    """Points seen once and a camera seen by nobody: the solve is finite and usable, the lonely
    camera does not move, and the cost is the plain problem's (the extra residuals vanish)."""
    base = base[1]
    rng = np.random.default_rng(0)
    k = 25
    cam = rng.integers(0, start.num_cameras, k)
    X = start.points[rng.integers(0, start.num_points, k)] + rng.normal(0, 0.3, (k, 3))
    xy = _project(start, cam, X) + rng.normal(0, 0.5, (k, 2))
    m, n = start.num_cameras, start.num_points
    lonely = (start.rotations[:1] + 0.01, start.translations[:1] + 0.5, start.intrinsics[:1])
    scene = _with(start, cams=lonely, points=X, obs=(cam, n + np.arange(k), xy))
    warnings = {w.kind: w.count for w in scene_diagnostics(scene)}
    assert warnings["single_observation_points"] == k and warnings["unobserved_cameras"] == 1
    problem = problem_from_scene(scene)
    values, summary = solve(problem, _opts())
    assert summary.usable and _finite(values)
    assert summary.termination_type in (TerminationType.CONVERGENCE, TerminationType.NO_CONVERGENCE)
    assert torch.equal(values["cameras"][m],
                       problem.parameter_groups["cameras"].values[m]), "an unobserved camera stays put"
    # A point seen once can sit anywhere on its ray: its residual goes to zero and the rest of
    # the problem is unchanged. Its 3x3 block is singular (only the damping holds it), so it
    # crawls along the ray and 30 iterations end 3.6e-4 above the plain problem's cost: margin 1e-3.
    assert base.final_cost <= summary.final_cost <= base.final_cost * (1 + 1e-3)


def test_duplicate_observations_double_the_cost_at_the_same_solution(start, base):
    base = base[1]
    q = start.num_observations
    twice = _with(start, obs=(start.camera_index, start.point_index, start.observations))
    assert {w.kind: w.count for w in scene_diagnostics(twice)}["duplicate_observations"] == q
    values, summary = solve(problem_from_scene(twice), _opts())
    assert summary.usable
    # Margin 1e-4 relative: both solves stop at function tolerance 1e-6 from slightly different paths.
    assert summary.final_cost == pytest.approx(2.0 * base.final_cost, rel=1e-4)
    # Not bit-equal: 2q terms are summed in another order (chunks, threads, SIMD width) than q. Both
    # sums are of non-negative terms, so each is within (terms) x eps of the exact sum, relatively.
    assert summary.initial_cost == pytest.approx(2.0 * base.initial_cost, rel=4 * q * np.finfo(np.float64).eps)


def test_points_behind_the_camera_are_reported_and_the_solve_stays_finite(start):
    """A point reflected through a camera's centre projects to the same pixel but lies behind
    the camera (the cheirality ambiguity): info counts it, the solve stays finite."""
    rng = np.random.default_rng(1)
    k = 30
    obs = rng.choice(start.num_observations, k, replace=False)
    cam, pt = start.camera_index[obs], start.point_index[obs]
    from sbax.io.colmap import angle_axis_to_rotation_matrix

    R = angle_axis_to_rotation_matrix(start.rotations[cam])
    centre = -np.einsum("kji,kj->ki", R, start.translations[cam])
    X = 2.0 * centre - start.points[pt]
    n = start.num_points
    scene = _with(start, points=X, obs=(cam, n + np.arange(k), start.observations[obs]))
    depth = observation_depths(scene)
    assert int((depth < 0).sum()) == k + int((observation_depths(start) < 0).sum())
    counts = {w.kind: w.count for w in scene_diagnostics(scene)}
    assert counts["behind_camera"] == k
    values, summary = solve(problem_from_scene(scene), _opts())
    assert summary.usable and _finite(values) and summary.final_cost < summary.initial_cost
    info = sbax_info(scene)
    assert f"{k} observations have the point behind the camera" in "\n".join(info["warnings"])


def sbax_info(scene: Scene, tmp=None) -> dict:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "scene.txt"
        write_bal(path, scene)
        out = sbax("info", path, "--json")
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)


def _zero_depth_scene(start: Scene) -> Scene:
    """One more camera at the origin with no rotation and a point on its image plane (depth 0)."""
    cams = (np.zeros((1, 3)), np.zeros((1, 3)), start.intrinsics[:1])
    m, n = start.num_cameras, start.num_points
    return _with(start, cams=cams, points=np.array([[1.0, 1.0, 0.0]]),
                 obs=(np.array([m]), np.array([n]), np.zeros((1, 2))))


def test_zero_depth_is_not_usable_and_nothing_is_written(start, tmp_path):
    scene = _zero_depth_scene(start)
    counts = {w.kind: w.count for w in scene_diagnostics(scene)}
    assert counts["zero_depth"] == 1
    values, summary = solve(problem_from_scene(scene), _opts())
    assert summary.termination_type == TerminationType.FAILURE and not summary.usable
    assert "not finite" in summary.message
    assert _finite(values), "the values returned are the (finite) input, never NaN"
    path = tmp_path / "zero.txt"
    write_bal(path, scene)
    info = sbax("info", path)
    assert info.returncode == 0
    assert "warning: 1 observations have the point at zero depth" in info.stdout
    assert "warning: 1 observations have a non-finite residual" in info.stdout
    out = sbax("solve", path, "--output", tmp_path / "out.txt", "--report-json", tmp_path / "r.json", "--verbose", 0)
    assert out.returncode == 1
    assert "not usable" in out.stderr and not (tmp_path / "out.txt").exists()
    report = json.loads((tmp_path / "r.json").read_text())  # valid JSON: non-finite numbers are strings
    assert report["usable"] is False and report["termination_type"] == "FAILURE"


def test_nan_and_inf_in_a_file_are_an_error_naming_the_line(start, tmp_path):
    path = tmp_path / "scene.txt"
    write_bal(path, start)
    lines = path.read_text().splitlines()
    q, m = start.num_observations, start.num_cameras
    cam_line = 1 + q + 9 * 2 + 7  # camera 2's focal length (1-based line)
    for token, where in (("nan", cam_line), ("inf", 1 + q + 9 * m + 4)):
        bad = list(lines)
        bad[where - 1] = token
        broken = tmp_path / f"{token}.txt"
        broken.write_text("\n".join(bad) + "\n")
        out = sbax("solve", broken, "--verbose", 0)
        assert out.returncode == 2
        line = out.stderr.strip()
        assert "\n" not in line and "Traceback" not in line
        assert f"{broken}:{where}: non-finite number" in line, line


def test_nan_in_parameters_through_the_api_fails_cleanly(start):
    problem = problem_from_scene(start)
    pts = problem.parameter_groups["points"].values
    pts[3, 1] = float("nan")  # in place: the problem holds a copy, the scene is not touched
    assert np.isfinite(start.points).all()
    values, summary = solve(problem, _opts())
    assert summary.termination_type == TerminationType.FAILURE and not summary.usable
    assert math.isnan(summary.final_cost) and "not finite" in summary.message
    assert summary.to_dict()["final_cost"] == "nan"


def test_steps_into_a_non_finite_region_are_rejected():
    """r(x) = x − 3 where x < 2 and +inf beyond: the Gauss–Newton step from 0 lands at 3 (cost
    inf). The loop rejects it, shrinks the radius and approaches the wall; never non-finite."""
    wall = AutodiffResidual(lambda x, d: torch.where(x < 2.0, x - d, torch.full_like(x, math.inf)),
                            residual_dim=1, argument_dims=(1,))
    problem = Problem()
    problem.add_parameter_group("x", torch.zeros(1, 1, dtype=torch.float64))
    problem.add_residual_group("wall", wall, ["x"], [torch.zeros(1, dtype=torch.int64)],
                               data=torch.full((1, 1), 3.0, dtype=torch.float64))
    from sbax.linear_solvers import LinearSolverOptions

    opts = SolverOptions(linear_solver=LinearSolverOptions(type="dense"),
                         trust_region=TrustRegionOptions(max_num_iterations=60, function_tolerance=1e-10))
    values, summary = solve(problem, opts)
    assert summary.usable and _finite(values)
    assert float(values["x"]) < 2.0 and summary.final_cost <= 0.55  # the wall is at cost 0.5
    rejected = [it for it in summary.iterations[1:] if not it.step_is_successful]
    assert rejected and all(math.isinf(it.cost_change) for it in rejected[:1])
    costs = [it.cost for it in summary.iterations]
    assert all(math.isfinite(c) for c in costs) and costs == sorted(costs, reverse=True)


def test_gross_outliers_with_a_robust_loss(truth, start, base):
    """10% of the observations moved by 100 px. With the Cauchy loss (scale 1 px) the inlier RMSE
    is within 5% of the clean solve's; without a robust loss it is more than 5 times worse."""
    rng = np.random.default_rng(7)
    q = start.num_observations
    bad = rng.choice(q, size=q // 10, replace=False)
    angle = rng.uniform(0.0, 2.0 * np.pi, bad.size)
    obs = start.observations.copy()
    obs[bad] += 100.0 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    corrupt = replace(start, observations=obs)
    inlier = np.ones(q, dtype=bool)
    inlier[bad] = False
    clean_problem = problem_from_scene(start)

    def inlier_rmse(values) -> float:
        r = Evaluator(clean_problem).residuals(values)[0].numpy()
        return float(np.sqrt((r[inlier] ** 2).sum(axis=1).mean()))

    # At the true parameters (residuals ~0.7 px) the diagnostics find the displaced observations.
    at_truth = replace(truth, observations=obs)
    counts = {w.kind: w.count for w in scene_diagnostics(at_truth, np.linalg.norm(_residuals(at_truth), axis=1))}
    assert 0.95 * bad.size <= counts["outliers"] <= 1.05 * bad.size
    clean_values, clean = base
    robust_values, robust = solve(problem_from_scene(corrupt, BundleAdjustmentOptions(loss=parse_loss("cauchy:1"))),
                                  _opts())
    plain_values, plain = solve(problem_from_scene(corrupt), _opts(10))
    assert robust.usable and robust.termination_type == TerminationType.CONVERGENCE
    clean_rmse, robust_rmse = inlier_rmse(clean_values), inlier_rmse(robust_values)
    plain_rmse = inlier_rmse(plain_values)
    assert abs(robust_rmse - clean_rmse) <= 0.05 * clean_rmse, (robust_rmse, clean_rmse)
    assert plain_rmse > 5.0 * clean_rmse, (plain_rmse, clean_rmse)


def _residuals(scene: Scene) -> np.ndarray:
    problem = problem_from_scene(scene)
    return Evaluator(problem).residuals(problem.values())[0].numpy()
