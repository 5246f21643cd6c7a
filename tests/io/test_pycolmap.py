"""sbax as a drop-in for a COLMAP user, judged by pycolmap (COLMAP's own reader and camera models).

A small reconstruction is built through pycolmap's API (cameras with their trivial rigs, images
with their frames, points with their tracks), perturbed through pycolmap, written by pycolmap,
solved in place by the ``sbax`` command line, and read back by pycolmap. Everything checked is
computed from pycolmap's objects: each observation's residual is ``camera.img_from_cam(
image.cam_from_world() * xyz) - point2D.xy``, with the pose pycolmap takes from the frames.

pycolmap is in the ``test`` extra (``pip install -e .[test]``), so these tests run wherever the
test set-up was followed; they are not skipped without it.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pycolmap
import pytest

from sbax.io.colmap import point_errors, read_colmap

# One model per scene, and several in one scene (PINHOLE with fx == fy sits beside the f-models).
ONE_MODEL = (("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.02]), ("SIMPLE_RADIAL", [520.0, 320.0, 240.0, -0.01]))
MIXED_MODELS = (("SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.02]), ("RADIAL", [520.0, 320.0, 240.0, -0.01, 0.003]),
                ("SIMPLE_PINHOLE", [480.0, 320.0, 240.0]), ("PINHOLE", [510.0, 510.0, 320.0, 240.0]))


def build_reconstruction(models, *, num_images: int = 8, num_points: int = 60,
                         seed: int = 0) -> pycolmap.Reconstruction:
    """Cameras (each with its trivial rig), images (each with its frame and a pose), points seen
    by every image or all but a quarter of them, with keypoints at their projections plus half a
    pixel of noise (one per point in every image, some of them in no track)."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    for camera_id, (name, params) in enumerate(models, 1):
        camera = pycolmap.Camera.create_from_model_name(camera_id, name, params[0], 640, 480)
        camera.params = params
        rec.add_camera_with_trivial_rig(camera)
    X = rng.uniform(-1.0, 1.0, (num_points, 3)) + [0.0, 0.0, 6.0]
    for image_id in range(1, num_images + 1):
        camera_id = 1 + (image_id - 1) % len(models)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rng.normal(0.0, 0.05, 3)), rng.normal(0.0, 0.3, 3))
        P = X @ cam_from_world.matrix()[:, :3].T + cam_from_world.matrix()[:, 3]
        keypoints = rec.cameras[camera_id].img_from_cam(P) + rng.normal(0.0, 0.5, (num_points, 2))
        image = pycolmap.Image(name=f"image_{image_id:03d}.jpg", keypoints=keypoints, camera_id=camera_id,
                               image_id=image_id)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    for j in range(num_points):
        track = pycolmap.Track()
        for image_id in range(1, num_images + 1):
            if j % 2 == 0 or image_id % 4 != j % 4:  # tracks of two lengths; the keypoints left out stay untracked
                track.add_element(image_id, j)
        rec.add_point3D(X[j], track, np.array([200, 100, 50], dtype=np.uint8))
    return rec


def perturb(rec: pycolmap.Reconstruction, *, seed: int = 1) -> None:
    """Moves every frame's rig_from_world and every point, through pycolmap's objects."""
    rng = np.random.default_rng(seed)
    for frame_id in sorted(rec.frames):
        frame = rec.frames[frame_id]
        pose = frame.rig_from_world
        rotation = pycolmap.Rotation3d(rng.normal(0.0, 0.01, 3)) * pose.rotation
        frame.rig_from_world = pycolmap.Rigid3d(rotation, pose.translation + rng.normal(0.0, 0.05, 3))
    for point_id in sorted(rec.points3D):
        rec.points3D[point_id].xyz = rec.points3D[point_id].xyz + rng.normal(0.0, 0.05, 3)


def solve_in_place(folder, report_path) -> dict:
    """``sbax solve FOLDER --output FOLDER --overwrite`` in a child process; its JSON report."""
    out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(folder), "--output", str(folder),
                          "--overwrite", "--verbose", "0", "--report-json", str(report_path)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(report_path.read_text())


def pycolmap_residuals(rec: pycolmap.Reconstruction) -> dict[int, np.ndarray]:
    """Each point's residuals ``[track length, 2]`` (prediction − keypoint), from pycolmap alone."""
    out = {}
    for point_id, point in rec.points3D.items():
        rows = []
        for element in point.track.elements:
            image = rec.images[element.image_id]
            camera = rec.cameras[image.camera_id]
            P = image.cam_from_world() * point.xyz
            rows.append(camera.img_from_cam(P[None, :])[0] - image.points2D[element.point2D_idx].xy)
        out[point_id] = np.array(rows)
    return out


def pycolmap_cost(rec: pycolmap.Reconstruction) -> float:
    return 0.5 * sum(float(np.sum(r * r)) for r in pycolmap_residuals(rec).values())


def write(rec: pycolmap.Reconstruction, folder, binary: bool) -> None:
    folder.mkdir()
    (rec.write_binary if binary else rec.write_text)(str(folder))


@pytest.mark.parametrize("models", [ONE_MODEL, MIXED_MODELS], ids=["one-model", "mixed-models"])
@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_a_pycolmap_model_solved_in_place_reads_back_in_pycolmap(tmp_path, binary, models):
    rec = build_reconstruction(models)
    perturb(rec)
    rec.update_point_3d_errors()
    folder = tmp_path / "model"
    write(rec, folder, binary)
    ext = ".bin" if binary else ".txt"
    assert {p.name for p in folder.iterdir()} == {n + ext for n in ("cameras", "images", "points3D", "rigs", "frames")}
    before = pycolmap.Reconstruction(str(folder))
    initial_cost = pycolmap_cost(before)
    report = solve_in_place(folder, tmp_path / "report.json")
    assert report["initial_cost"] == pytest.approx(initial_cost, rel=1e-9)  # sbax read what pycolmap wrote

    after = pycolmap.Reconstruction(str(folder))
    assert {p.name for p in folder.iterdir()} == {n + ext for n in ("cameras", "images", "points3D", "rigs", "frames")}
    assert after.num_frames() == before.num_frames() and after.num_rigs() == before.num_rigs()
    for camera_id, camera in before.cameras.items():  # each camera keeps its own model
        assert after.cameras[camera_id].model_name == camera.model_name
    # The refined poses are the frames' (pycolmap reads image poses from the frames).
    moved = [np.abs(after.frames[f].rig_from_world.matrix() - before.frames[f].rig_from_world.matrix()).max()
             for f in before.frames]
    assert min(moved) > 1e-6
    # The cost pycolmap computes is sbax's final cost: half a pixel of noise is left, far below the start.
    final_cost = pycolmap_cost(after)
    assert final_cost == pytest.approx(report["final_cost"], rel=1e-9)
    assert final_cost < 0.01 * initial_cost
    # The ERROR column is each point's mean reprojection error at the written values, as pycolmap computes it.
    residuals = pycolmap_residuals(after)
    for point_id, point in after.points3D.items():
        expected = float(np.mean(np.linalg.norm(residuals[point_id], axis=1)))
        assert point.error == pytest.approx(expected, rel=1e-9), point_id
    scene = read_colmap(folder)
    errors = dict(zip(scene.extras["colmap_point_ids"].tolist(), point_errors(scene).tolist()))
    assert all(after.points3D[i].error == pytest.approx(errors[i], rel=1e-9) for i in errors)
    # The report's measures: the mean over observations, and COLMAP's own (the mean over points of ERROR).
    norms = np.concatenate([np.linalg.norm(r, axis=1) for r in residuals.values()])
    assert report["mean_reprojection_error_px"] == pytest.approx(float(np.mean(norms)), rel=1e-9)
    assert report["rms_reprojection_error_px"] == pytest.approx(float(np.sqrt(np.mean(norms**2))), rel=1e-9)
    assert report["median_reprojection_error_px"] == pytest.approx(float(np.median(norms)), rel=1e-9)
    assert report["colmap_mean_reprojection_error_px"] == pytest.approx(after.compute_mean_reprojection_error(),
                                                                        rel=1e-9)
    per_point = [float(np.mean(np.linalg.norm(r, axis=1))) for r in residuals.values()]
    assert after.compute_mean_reprojection_error() == pytest.approx(float(np.mean(per_point)), rel=1e-9)


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_a_failed_write_into_a_new_folder_leaves_no_folder(tmp_path, monkeypatch, capsys, binary):
    """``sbax solve MODEL --output NEWDIR``: the model (rigs and frames too) is written into a
    temporary folder beside NEWDIR and renamed, so a failure at the fourth file leaves nothing."""
    import sbax.io.colmap as colmap
    from sbax.cli import main

    folder = tmp_path / "model"
    write(build_reconstruction(ONE_MODEL, num_images=4, num_points=20), folder, binary)
    real, calls = colmap.atomic_write_bytes, []

    def fail_at_the_fourth(path, writer):
        calls.append(path)
        if len(calls) == 4:
            raise OSError(28, "No space left on device")
        real(path, writer)

    monkeypatch.setattr(colmap, "atomic_write_bytes", fail_at_the_fourth)
    args = ["solve", str(folder), "--output", str(tmp_path / "new"), "--max-iterations", "2", "--verbose", "0"]
    assert main(args) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert len(calls) == 4 and sorted(p.name for p in tmp_path.iterdir()) == ["model"], "no folder, no temporary"
    monkeypatch.setattr(colmap, "atomic_write_bytes", real)
    assert main(args) == 0
    ext = ".bin" if binary else ".txt"
    names = ("cameras", "images", "points3D", "rigs", "frames")
    assert {p.name for p in (tmp_path / "new").iterdir()} == {n + ext for n in names}
    assert pycolmap.Reconstruction(str(tmp_path / "new")).num_frames() == 4
