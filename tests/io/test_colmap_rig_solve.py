"""Solving a COLMAP model of a rig with several cameras: one pose per frame, written back as frames.

A rig of three cameras (two with a sensor_from_rig away from the reference sensor) takes ten
frames of a few hundred points, with half a pixel of keypoint noise; the model is built, written
and read back through pycolmap (COLMAP's own code), so the frames, rigs and image poses that are
checked are pycolmap's. The perturbed model is solved by the ``sbax`` command line and through
the API, and the checks are: the write succeeds (it used to be refused, the images of a frame
having been refined apart); each written image's pose is ``sensor_from_rig ∘ rig_from_world`` of
its frame; the final cost is pycolmap's cost of the written model; the solve gets down to the
noise (the cost of the unperturbed model); and refining every image on its own, with more
freedom, ends at or below the rig solve's cost. The Jacobians of the rig residual (its compiled
kernel) are checked against central differences and the autodiff reference, and the kernel
against its torch reference.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
import torch

from sbax import SolverOptions, TrustRegionOptions, problem_from_scene, scene_with_values, solve
from sbax.ba import BundleAdjustmentOptions
from sbax.cameras import ReprojectionError, RigReprojectionError
from sbax.clustering import ClusteringOptions
from sbax.clustering.stochastic import StochasticClusteringOptions
from sbax.decomposition.minimizer import DecompositionOptions
from sbax.io.colmap import read_colmap, write_colmap
from sbax.io.scene import CameraModel
from sbax.residuals import autodiff_of
from tests.io.test_pycolmap import perturb, solve_in_place  # pycolmap's perturbation, an in-place CLI solve

MODELS = (("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.01]), ("SIMPLE_RADIAL", [520.0, 320.0, 240.0, -0.01]),
          ("SIMPLE_RADIAL", [480.0, 320.0, 240.0, 0.005]))
NOISE = 0.5  # pixels of keypoint noise


def build_rig_reconstruction(*, num_frames: int = 10, num_points: int = 300, seed: int = 0,
                             noise: float = NOISE) -> pycolmap.Reconstruction:
    """One rig of three cameras (camera 1 the reference sensor), ``num_frames`` frames of three
    images each, points seen by every image they project into (in front, inside the image), the
    keypoints at their projections plus ``noise`` pixels."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    rig = pycolmap.Rig(rig_id=1)
    sensor_from_rig = []
    for camera_id, (name, params) in enumerate(MODELS, 1):
        camera = pycolmap.Camera.create_from_model_name(camera_id, name, params[0], 640, 480)
        camera.params = params
        rec.add_camera(camera)
        sensor = pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=camera_id)
        if camera_id == 1:
            rig.add_ref_sensor(sensor)
            sensor_from_rig.append(pycolmap.Rigid3d())
        else:
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rng.normal(0.0, 0.1, 3)), rng.normal(0.0, 0.3, 3))
            rig.add_sensor(sensor, pose)
            sensor_from_rig.append(pose)
    rec.add_rig(rig)
    X = rng.uniform(-2.0, 2.0, (num_points, 3)) + [0.0, 0.0, 8.0]
    tracks = [pycolmap.Track() for _ in range(num_points)]
    image_id = 0
    for frame_id in range(1, num_frames + 1):
        frame = pycolmap.Frame(frame_id=frame_id, rig_id=1)
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rng.normal(0.0, 0.05, 3)), rng.normal(0.0, 0.5, 3))
        images = []
        for camera_id in range(1, len(MODELS) + 1):
            image_id += 1
            cam_from_world = sensor_from_rig[camera_id - 1] * frame.rig_from_world
            P = X @ cam_from_world.matrix()[:, :3].T + cam_from_world.matrix()[:, 3]
            xy = rec.cameras[camera_id].img_from_cam(P)
            inside = (xy[:, 0] > 0) & (xy[:, 0] < 640) & (xy[:, 1] > 0) & (xy[:, 1] < 480)
            seen = np.flatnonzero((P[:, 2] > 0.5) & inside)
            keypoints = xy[seen] + rng.normal(0.0, noise, (seen.size, 2))
            image = pycolmap.Image(name=f"frame{frame_id:02d}_cam{camera_id}.jpg", keypoints=keypoints,
                                   camera_id=camera_id, image_id=image_id)
            image.frame_id = frame_id
            frame.add_data_id(image.data_id)
            images.append(image)
            for k, j in enumerate(seen.tolist()):
                tracks[j].add_element(image_id, k)
        rec.add_frame(frame)
        for image in images:
            rec.add_image(image)
    for j in range(num_points):
        if tracks[j].length() >= 2:
            rec.add_point3D(X[j], tracks[j], np.array([200, 100, 50], dtype=np.uint8))
    return rec


def pycolmap_cost(rec: pycolmap.Reconstruction) -> float:
    """½ Σ ‖prediction − keypoint‖² from pycolmap alone (image poses as pycolmap derives them from
    the frames)."""
    total = 0.0
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            P = image.cam_from_world() * point.xyz
            r = rec.cameras[image.camera_id].img_from_cam(P[None, :])[0] - image.points2D[element.point2D_idx].xy
            total += 0.5 * float(r @ r)
    return total


def write(rec: pycolmap.Reconstruction, folder, binary: bool):
    folder.mkdir()
    (rec.write_binary if binary else rec.write_text)(str(folder))
    return folder


def images_file_poses(folder) -> dict[int, np.ndarray]:
    """Image id -> the 4 × 4 cam_from_world of its line in images.txt / record in images.bin,
    parsed here (pycolmap ignores these poses where the model has frames)."""
    rows = {}
    if (folder / "images.txt").exists():
        lines = [ln for ln in (folder / "images.txt").read_text().split("\n") if not ln.startswith("#")]
        for head in lines[0:-1:2]:
            v = head.split()
            rows[int(v[0])] = [float(x) for x in v[1:8]]
    else:
        import struct

        buf = (folder / "images.bin").read_bytes()
        off = 8
        for _ in range(struct.unpack_from("<Q", buf)[0]):
            image_id, *qt, _ = struct.unpack_from("<i7di", buf, off)
            off = buf.index(b"\0", off + 64) + 1
            (num,) = struct.unpack_from("<Q", buf, off)
            off += 8 + 24 * num
            rows[image_id] = qt
    out = {}
    for image_id, (qw, qx, qy, qz, tx, ty, tz) in rows.items():
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array([tx, ty, tz]))
        out[image_id] = np.vstack([pose.matrix(), [0.0, 0.0, 0.0, 1.0]])
    return out


def as_matrix(pose: pycolmap.Rigid3d) -> np.ndarray:
    return np.vstack([pose.matrix(), [0.0, 0.0, 0.0, 1.0]])


def rig_frame_errors(rec: pycolmap.Reconstruction, folder) -> list[float]:
    """For every image: |images-file cam_from_world − sensor_from_rig ∘ rig_from_world| (max abs
    entry of the 4 × 4 matrices), the frame and rig as pycolmap read them."""
    written = images_file_poses(folder)
    errors = []
    for frame in rec.frames.values():
        rig = rec.rigs[frame.rig_id]
        for data_id in frame.data_ids:
            image = rec.images[data_id.id]
            sensor = pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=image.camera_id)
            expected = as_matrix(frame.rig_from_world)
            if not rig.is_ref_sensor(sensor):
                expected = as_matrix(rig.sensor_from_rig(sensor)) @ expected
            errors.append(float(np.abs(written[image.image_id] - expected).max()))
    return errors


def solve_options(iterations: int = 50) -> SolverOptions:
    return SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=iterations))


@pytest.fixture(scope="module")
def truth() -> pycolmap.Reconstruction:
    return build_rig_reconstruction()


@pytest.fixture
def perturbed(truth) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction(truth)
    perturb(rec)
    return rec


@pytest.fixture(scope="module")
def noise_level(truth, tmp_path_factory) -> float:
    """The rig solve's final cost from the unperturbed model: what the keypoint noise leaves."""
    scene = read_colmap(write(truth, tmp_path_factory.mktemp("truth") / "model", binary=False))
    _, summary = solve(problem_from_scene(scene), solve_options())
    assert summary.final_cost < pycolmap_cost(truth)  # the fit absorbs some of the noise
    return summary.final_cost


# --------------------------------------------------------------------------------------------
# The problem: one pose per frame.
# --------------------------------------------------------------------------------------------


def test_a_rig_scene_has_one_pose_per_frame(tmp_path, truth):
    scene = read_colmap(write(truth, tmp_path / "model", binary=False))
    problem = problem_from_scene(scene)
    assert {n: tuple(g.values.shape) for n, g in problem.parameter_groups.items()} == {
        "frames": (10, 6), "intrinsics": (3, 4), "points": (scene.num_points, 3)}
    assert isinstance(problem.residual_groups[0].function, RigReprojectionError)
    assert problem.eliminate == "points"
    # At the values read, the rig problem's cost is pycolmap's (its image poses from the frames).
    from sbax.evaluator import Evaluator

    cost = float(Evaluator(problem).cost(problem.values()))
    assert cost == pytest.approx(pycolmap_cost(truth), rel=1e-9)
    # Fixing an image fixes its frame (all six entries), and only that frame.
    fixed = problem_from_scene(scene, BundleAdjustmentOptions(fixed_cameras=(4,)))  # image 5: frame 2, camera 2
    mask = fixed.parameter_groups["frames"].constant_mask
    assert mask[1].all() and int(mask.sum()) == 6
    # Without rigs: one pose per image, the compiled ReprojectionError, as before.
    apart = problem_from_scene(scene, BundleAdjustmentOptions(rigs=False))
    assert tuple(apart.parameter_groups["poses"].values.shape) == (30, 6)
    assert isinstance(apart.residual_groups[0].function, ReprojectionError)


@pytest.mark.parametrize("update", ["additive", "manifold"])
def test_rig_jacobians_against_autodiff_and_central_differences(tmp_path, perturbed, update):
    from sbax.jacobian_check import compare_jacobians

    scene = read_colmap(write(perturbed, tmp_path / "model", binary=False))
    problem = problem_from_scene(scene, BundleAdjustmentOptions(rotation_update=update, refine_principal_point=True))
    rows = compare_jacobians(problem, max_residuals=1500)
    assert len(rows) == 3  # frames, intrinsics, points
    for row in rows:
        assert row.analytic_vs_autodiff <= 1e-10, row
        assert row.analytic_vs_finite_differences <= 1e-5, row


def _rig_rows(model: CameraModel, q: int = 64, seed: int = 0):
    """Arguments and data of ``q`` rig observations: frames of every size of rotation (one exactly
    0, one in the small-angle branch), sensor_from_rig turned up to ~1 rad (the first 8 rows the
    reference sensor: identity, 0), points in front of each sensor."""
    from sbax.rotation import rotation_matrix

    torch.manual_seed(seed)
    frame = torch.cat([0.5 * torch.randn(q, 3), 0.3 * torch.randn(q, 3)], 1).double()
    frame[8, :3] = 0.0
    frame[9, :3] = torch.tensor([1e-9, -2e-9, 1e-9], dtype=torch.float64)
    base = {CameraModel.SIMPLE_PINHOLE: [500.0, 320.0, 240.0], CameraModel.PINHOLE: [500.0, 510.0, 320.0, 240.0],
            CameraModel.SIMPLE_RADIAL: [500.0, 320.0, 240.0, -0.05],
            CameraModel.RADIAL: [500.0, 320.0, 240.0, -0.05, 0.01],
            CameraModel.OPENCV: [500.0, 510.0, 320.0, 240.0, -0.05, 0.01, 1e-3, -2e-3]}[model]
    intr = torch.tensor(base, dtype=torch.float64).repeat(q, 1)
    Rs = rotation_matrix(0.6 * torch.randn(q, 3).double())
    Rs[:8] = torch.eye(3, dtype=torch.float64)
    ts = 0.2 * torch.randn(q, 3).double()
    ts[:8] = 0.0
    # In front of each sensor (the frames are near the identity): R_sᵀ (0, 0, 8) plus some spread.
    X = torch.einsum("qji,qj->qi", Rs, torch.randn(q, 3).double() + torch.tensor([0.0, 0.0, 8.0]))
    data = torch.cat([300.0 + 10.0 * torch.randn(q, 2).double(), Rs.reshape(q, 9), ts], 1)
    return [frame, intr, X], data


@pytest.mark.parametrize("model", [CameraModel.SIMPLE_PINHOLE, CameraModel.PINHOLE, CameraModel.SIMPLE_RADIAL,
                                   CameraModel.RADIAL, CameraModel.OPENCV])
def test_the_compiled_rig_kernel_equals_the_torch_reference(model, monkeypatch):
    import sbax.kernels as kernels

    f = RigReprojectionError(model)
    args, data = _rig_rows(model)
    r_fast, J_fast = f.evaluate(args, data, True)
    assert f.evaluate_indexed(args, [torch.arange(64)] * 3, data, True) is not None
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    assert f.evaluate_indexed(args, [torch.arange(64)] * 3, data, True) is None
    r_ref, J_ref = f.evaluate(args, data, True)
    assert torch.allclose(r_fast, r_ref, rtol=1e-13, atol=1e-10)
    for a, b in zip(J_fast, J_ref):
        assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max())


def test_rig_residual_jacobians_with_distortion_and_large_rotations():
    """OPENCV with every distortion term, sensor_from_rig rotations up to ~1 rad: the analytic
    blocks (the compiled kernel) against central differences of the residual itself (step 1e-6,
    relative to the block) and against the autodiff reference."""
    f = RigReprojectionError(CameraModel.OPENCV)
    args, data = _rig_rows(CameraModel.OPENCV)
    _, J = f.evaluate(args, data, jacobians=True)
    _, J_auto = autodiff_of(f).evaluate(args, data, jacobians=True)
    h = 1e-6
    for k, (a, Jk) in enumerate(zip(args, J)):
        assert torch.allclose(Jk, J_auto[k], rtol=1e-10, atol=1e-10 * float(Jk.abs().max()))
        fd = torch.empty_like(Jk)
        for c in range(a.shape[1]):
            plus, minus = [t.clone() for t in args], [t.clone() for t in args]
            plus[k][:, c] += h * (1 + a[:, c].abs())
            minus[k][:, c] -= h * (1 + a[:, c].abs())
            step = (2 * h * (1 + a[:, c].abs()))[:, None]
            fd[:, :, c] = (f.evaluate(plus, data)[0] - f.evaluate(minus, data)[0]) / step
        error = float((fd - Jk).abs().max()) / float(Jk.abs().max())
        assert error < 1e-6, (k, error)
    # The reference-sensor rows are the ordinary reprojection residual.
    plain, _ = ReprojectionError(CameraModel.OPENCV, merged_camera=False).evaluate([a[:8] for a in args],
                                                                                   data[:8, :2])
    torch.testing.assert_close(f.evaluate([a[:8] for a in args], data[:8])[0], plain, rtol=1e-13, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Solving and writing back.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_a_rig_model_solved_in_place_is_written_as_frames(tmp_path, perturbed, noise_level, binary, caplog):
    folder = write(perturbed, tmp_path / "model", binary)
    before = pycolmap.Reconstruction(str(folder))
    initial_cost = pycolmap_cost(before)
    report = solve_in_place(folder, tmp_path / "report.json")  # the write used to be refused: the images came apart
    assert report["initial_cost"] == pytest.approx(initial_cost, rel=1e-9)

    ext = ".bin" if binary else ".txt"
    assert {p.name for p in folder.iterdir()} == {n + ext for n in ("cameras", "images", "points3D", "rigs", "frames")}
    after = pycolmap.Reconstruction(str(folder))
    assert after.num_frames() == 10 and after.num_rigs() == 1 and after.num_images() == 30
    for sensor in before.rigs[1].non_ref_sensors:  # sensor_from_rig as read (sbax does not refine it)
        np.testing.assert_array_equal(after.rigs[1].sensor_from_rig(sensor).matrix(),
                                      before.rigs[1].sensor_from_rig(sensor).matrix())
    assert min(np.abs(after.frames[f].rig_from_world.matrix() - before.frames[f].rig_from_world.matrix()).max()
               for f in before.frames) > 1e-4  # every frame moved
    # The images file holds each image as its frame gives it: sensor_from_rig ∘ rig_from_world.
    assert max(rig_frame_errors(after, folder)) < 1e-9
    with caplog.at_level(logging.WARNING, logger="sbax.io.colmap"):
        read_colmap(folder)
    assert "differs from their frame's" not in caplog.text
    # The cost of the written model, by pycolmap, is the solve's; down to the noise from far above.
    final_cost = pycolmap_cost(after)
    assert final_cost == pytest.approx(report["final_cost"], rel=1e-9)
    assert report["final_cost"] <= report["initial_cost"]
    assert initial_cost > 100 * noise_level
    assert final_cost == pytest.approx(noise_level, rel=1e-4)


def test_refining_each_image_on_its_own_ends_lower_and_cannot_be_written(tmp_path, perturbed):
    """Without the rig (30 poses instead of 10) the cost ends at or below the rig solve's, and the
    images of a frame come apart: that result is the one the writer still refuses."""
    scene = read_colmap(write(perturbed, tmp_path / "model", binary=False))
    rig_values, rig = solve(problem_from_scene(scene), solve_options())
    apart_values, apart = solve(problem_from_scene(scene, BundleAdjustmentOptions(rigs=False)), solve_options())
    assert apart.final_cost <= rig.final_cost
    assert apart.final_cost < rig.final_cost * (1 - 1e-4)  # 120 more parameters fit some of the noise
    write_colmap(tmp_path / "rig", scene_with_values(scene, rig_values))
    refined_apart = scene_with_values(scene, apart_values)
    with pytest.raises(ValueError, match=r"^frame \d+ of rig 1: images \d+ and \d+ were refined apart .* "
                                         r"cannot write them as one frame$"):
        write_colmap(tmp_path / "apart", refined_apart)
    assert not (tmp_path / "apart").exists()
    # Nor is it one rig pose per frame any more: a rig problem from it says which frame.
    with pytest.raises(ValueError, match=r"^frame \d+ of rig 1: images \d+ and \d+ are apart .*"
                                         r"BundleAdjustmentOptions\(rigs=False\)\)$"):
        problem_from_scene(refined_apart)


METHODS = {
    "dogleg": SolverOptions(method="dogleg", trust_region=TrustRegionOptions(max_num_iterations=50)),
    "stba": SolverOptions(method="stba",
                          clustering=ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=3)),
                          trust_region=TrustRegionOptions(max_num_iterations=50)),
    "ddlm": SolverOptions(method="ddlm", decomposition=DecompositionOptions(num_clusters=3, max_num_epochs=20)),
    "ddlm-rigid": SolverOptions(method="ddlm", decomposition=DecompositionOptions(
        num_clusters=3, max_num_epochs=20, global_reinit=True, descriptor="rigid")),
    "iterative-schur": SolverOptions(linear_solver=replace(SolverOptions().linear_solver, type="iterative-schur")),
}


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_solves_a_rig_model(tmp_path, perturbed, noise_level, name):
    scene = read_colmap(write(perturbed, tmp_path / "model", binary=False))
    values, summary = solve(problem_from_scene(scene), METHODS[name])
    assert summary.final_cost <= summary.initial_cost
    assert summary.final_cost == pytest.approx(noise_level, rel=1e-3), summary.message
    write_colmap(tmp_path / "out", scene_with_values(scene, values))
    after = pycolmap.Reconstruction(str(tmp_path / "out"))
    assert max(rig_frame_errors(after, tmp_path / "out")) < 1e-9
    assert pycolmap_cost(after) == pytest.approx(summary.final_cost, rel=1e-9)


def test_a_similarity_descriptor_is_refused_on_a_rig(tmp_path, perturbed):
    scene = read_colmap(write(perturbed, tmp_path / "model", binary=False))
    options = SolverOptions(method="ddlm", decomposition=DecompositionOptions(
        num_clusters=3, global_reinit=True, descriptor="similarity"))
    with pytest.raises(ValueError, match=r"^--global-reinit with descriptor='similarity' would scale the camera rigs.*"
                                         r"use --descriptor rigid$"):
        solve(problem_from_scene(scene), options)


def test_bal_and_bundler_say_that_the_rigs_are_not_kept(tmp_path, truth):
    from sbax.io.convert import convert_for_format

    scene = read_colmap(write(truth, tmp_path / "model", binary=False))
    for fmt in ("bal", "bundler"):
        _, notes = convert_for_format(scene, fmt)
        assert "COLMAP rigs and frames are not kept (each image keeps its own pose; the images of 10 frames of " \
               "several cameras are refined apart from now on, their rigs no longer rigid)" in notes, notes


CLOCK_CHECK = """
import sys
import sbax.solver as solver_module
from sbax.cameras import RigReprojectionError
from sbax.cli import main
from tests.test_fresh_machine import _sbax_dispatchers

compiled, calls, real_solve = {}, [], solver_module.solve

def counting_solve(problem, *args, **kwargs):
    if not isinstance(problem.residual_groups[0].function, RigReprojectionError):
        return real_solve(problem, *args, **kwargs)  # the warm-up's own tiny solve
    calls.append(problem)
    before = {k: len(d.overloads) for k, d in _sbax_dispatchers().items()}
    result = real_solve(problem, *args, **kwargs)
    after = {k: len(d.overloads) for k, d in _sbax_dispatchers().items()}
    compiled.update({k: n - before.get(k, 0) for k, n in after.items() if n > before.get(k, 0)})
    return result

solver_module.solve = counting_solve
assert main(["solve", sys.argv[1], "--max-iterations", "3", "--verbose", "0"]) == 0
print(len(calls), sorted(compiled))
"""


def test_the_rig_solve_clock_holds_no_compilation(tmp_path, perturbed):
    """The command line loads the rig kernel before the solve's clock (a fresh process, so that
    nothing before it has loaded the kernel)."""
    folder = write(perturbed, tmp_path / "model", binary=False)
    out = subprocess.run([sys.executable, "-c", CLOCK_CHECK, str(folder)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    calls, compiled = out.stdout.strip().split(" ", 1)
    assert calls == "1"
    # (The Schur elimination's signature for a camera side of two groups, poses or frames and
    # intrinsics, is not in the warm-up's tiny BAL solve: every COLMAP solve loads it in its clock.)
    assert "rig" not in compiled, f"compiled inside the solve's clock: {compiled}"
