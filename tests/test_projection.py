"""The NumPy reprojection (sbax.projection) against the solver's torch camera models, and the
commands that use it staying light: no torch, no numba, no Ray in their process."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from sbax.ba import problem_from_scene
from sbax.evaluator import Evaluator
from sbax.io.scene import NUM_INTRINSICS, CameraModel, Scene
from sbax.projection import scene_residuals


def _scene(model: CameraModel, seed: int, *, shared: bool) -> Scene:
    """Cameras about 10 units from points near the origin, some points behind some cameras;
    intrinsics shared by pairs of cameras when ``shared`` (COLMAP), one row per camera otherwise."""
    rng = np.random.default_rng(seed)
    m, n, q = 6, 40, 150
    p = NUM_INTRINSICS[model]
    k = m // 2 if shared else m
    sign = -1.0 if model == CameraModel.SNAVELY else 1.0
    intr = rng.normal(0.0, 0.05, (k, p))
    intr[:, 0] = rng.uniform(400, 600, k)
    if model in (CameraModel.PINHOLE, CameraModel.OPENCV):
        intr[:, 1] = rng.uniform(400, 600, k)
        intr[:, 2:4] = rng.uniform(200, 300, (k, 2))
    elif model != CameraModel.SNAVELY:
        intr[:, 1:3] = rng.uniform(200, 300, (k, 2))
    translations = np.c_[rng.normal(0, 0.5, (m, 2)), np.full(m, -sign * 10.0)]
    cam = rng.integers(0, m, q)
    pt = rng.permutation(np.r_[np.arange(n), rng.integers(0, n, q - n)])
    points = rng.normal(0, 2.0, (n, 3))
    points[:3, 2] = -sign * 30.0  # behind every camera: finite, as in the solve
    return Scene(model, rng.normal(0, 0.3, (m, 3)), translations, intr,
                 np.arange(m) // 2 if shared else np.arange(m), points,
                 rng.uniform(0, 500, (q, 2)), cam, pt)


# BAL (SNAVELY) has one intrinsics row per camera; COLMAP models are tried both ways.
CASES = [(m, s) for m in CameraModel for s in (False, True) if not (m == CameraModel.SNAVELY and s)]


@pytest.mark.parametrize(("model", "shared"), CASES)
def test_numpy_residuals_equal_the_solvers(model, shared):
    scene = _scene(model, seed=len(model.value), shared=shared)
    problem = problem_from_scene(scene)
    expected = Evaluator(problem).residuals(problem.values())[0].detach().numpy()
    got = scene_residuals(scene)
    assert got.shape == (scene.num_observations, 2)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, expected, rtol=1e-11, atol=1e-9)


def test_chunks_do_not_change_the_result():
    scene = _scene(CameraModel.OPENCV, seed=3, shared=True)
    np.testing.assert_array_equal(scene_residuals(scene, chunk=7), scene_residuals(scene))


def test_zero_depth_is_not_finite():
    scene = _scene(CameraModel.SIMPLE_RADIAL, seed=4, shared=False)
    i = 5
    c, j = scene.camera_index[i], scene.point_index[i]
    scene.rotations[c] = 0.0
    scene.points[j, 2] = -scene.translations[c, 2]
    r = scene_residuals(scene)
    same = (scene.camera_index == c) & (scene.point_index == j)
    assert not np.isfinite(r[same]).any()
    assert np.isfinite(r[~same]).all()


HEAVY = ("torch", "numba", "ray", "sksparse")


@pytest.mark.parametrize("command", [
    ["--help"],
    ["info", "{ladybug}"],
    ["info", "{ladybug}", "--json"],
    ["convert", "{ladybug}", "{tmp}/out.ply"],
    ["view", "{ladybug}", "--output", "{tmp}/view.html"],
    ["plot-errors", "{ladybug}", "--output", "{tmp}/errors.png"],
    ["plot-scene", "{ladybug}", "--output", "{tmp}/scene.png"],
])
def test_commands_that_solve_nothing_import_no_solver(command, ladybug, tmp_path):
    argv = [a.format(ladybug=ladybug, tmp=tmp_path) for a in command]
    probe = (
        "import sys\n"
        "from sbax.cli import main\n"
        "try:\n    code = main(sys.argv[1:])\nexcept SystemExit as e:\n    code = e.code\n"
        f"loaded = sorted(m for m in {HEAVY!r} if m in sys.modules)\n"
        "print('LOADED', ','.join(loaded), file=sys.stderr)\n"
        "sys.exit(code or 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "LOADED \n" in out.stderr, out.stderr.splitlines()[-1]
