"""Several COLMAP camera models in one scene: read in the smallest model that holds each camera
exactly, refined with the columns a camera lacks held at 0, written back in each camera's own
model; what no shared model holds is refused with one line naming the camera, file and line.

The shared crane model (one SIMPLE_RADIAL camera, eight images) is given more cameras by editing
its text files; costs are judged by pycolmap, which projects each camera through its own model.
"""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pycolmap
import pytest

from sbax import SolverOptions, TrustRegionOptions, problem_from_scene, scene_with_values, solve
from sbax.errors import SbaxInputError
from sbax.evaluator import Evaluator
from sbax.io.colmap import point_errors, read_colmap, write_colmap
from sbax.io.scene import CameraModel

F, CX, CY = 2332.47, 2028.0, 1520.0
CAMERAS = {
    "SIMPLE_PINHOLE": f"SIMPLE_PINHOLE 4056 3040 {F + 3} {CX} {CY}",
    "SIMPLE_RADIAL": f"SIMPLE_RADIAL 4056 3040 {F} {CX} {CY} 0.00400066",
    "RADIAL": f"RADIAL 4056 3040 {F - 2} {CX} {CY} 0.004 -0.0001",
    "PINHOLE": f"PINHOLE 4056 3040 {F + 1} {F + 1} {CX} {CY}",  # fx == fy
    "PINHOLE_XY": f"PINHOLE 4056 3040 {F + 1} {F + 5} {CX} {CY}",  # fx != fy
    "OPENCV": f"OPENCV 4056 3040 {F} {F + 4} {CX} {CY} 0.004 -0.0001 0.0002 -0.0001",
}


def crane_with_cameras(data_dir, tmp_path, kinds: list[str]):
    """The crane model with one camera per entry of ``kinds`` (ids 1, 2, ...), the images
    assigned to them in turn, their quaternions normalised (the file's have six digits, and
    pycolmap, unlike sbax, does not normalise what it reads)."""
    folder = tmp_path / "crane"
    shutil.copytree(data_dir / "colmap" / "crane_mast_8imgs", folder)
    for f in folder.iterdir():
        f.chmod(0o644)
    lines = [f"{i} {CAMERAS[kind]}" for i, kind in enumerate(kinds, 1)]
    (folder / "cameras.txt").write_text("# Camera list\n# Number of cameras: %d\n%s\n" % (len(kinds), "\n".join(lines)))
    out, image = [], 0
    for line in (folder / "images.txt").read_text().split("\n"):
        parts = line.split(" ")
        if line and not line.startswith("#") and len(parts) >= 10 and parts[9].endswith(".jpg"):
            parts[8] = str(1 + image % len(kinds))
            q = np.array([float(v) for v in parts[1:5]])  # unit quaternions: pycolmap uses them as read
            parts[1:5] = [repr(float(v)) for v in q / np.linalg.norm(q)]
            image += 1
            line = " ".join(parts)
        out.append(line)
    (folder / "images.txt").write_text("\n".join(out))
    return folder


def pycolmap_cost(folder) -> float:
    rec = pycolmap.Reconstruction(str(folder))
    total = 0.0
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            r = rec.cameras[image.camera_id].img_from_cam((image.cam_from_world() * point.xyz)[None])[0]
            total += float(np.sum((r - image.points2D[element.point2D_idx].xy) ** 2))
    return 0.5 * total


def sbax_cost(scene) -> float:
    problem = problem_from_scene(scene)
    r = Evaluator(problem).residuals(problem.values())[0]
    return 0.5 * float((r * r).sum())


@pytest.mark.parametrize("kinds, model", [
    (["SIMPLE_RADIAL", "SIMPLE_PINHOLE"], CameraModel.SIMPLE_RADIAL),
    (["SIMPLE_RADIAL", "RADIAL", "SIMPLE_PINHOLE", "PINHOLE"], CameraModel.RADIAL),
    (["SIMPLE_PINHOLE", "PINHOLE"], CameraModel.SIMPLE_PINHOLE),
    (["PINHOLE_XY", "OPENCV"], CameraModel.OPENCV),
])
def test_several_models_read_in_one_that_holds_each_exactly(data_dir, tmp_path, scenes_equal, kinds, model):
    folder = crane_with_cameras(data_dir, tmp_path, kinds)
    scene = read_colmap(folder)
    assert scene.camera_model == model
    assert scene.extras["colmap_camera_models"] == [CAMERAS[k].split()[0] for k in kinds]
    fixed = scene.extras["intrinsics_fixed"]
    assert fixed.shape == scene.intrinsics.shape
    assert np.all(scene.intrinsics[fixed] == 0)
    for i, kind in enumerate(kinds):  # the columns held are exactly those the camera's model lacks
        own = len(CAMERAS[kind].split()) - 3
        lacks = scene.intrinsics.shape[1] - own + (1 if kind == "PINHOLE" and model != CameraModel.OPENCV else 0)
        assert int(fixed[i].sum()) == lacks, kind
    # The same cost as pycolmap's, which projects each camera through its own model.
    assert sbax_cost(scene) == pytest.approx(pycolmap_cost(folder), rel=1e-12)
    # Written back in each camera's own model, bit for bit, text and binary.
    write_colmap(tmp_path / "text", scene)
    assert (tmp_path / "text" / "cameras.txt").read_text().split("\n")[3:-1] == [
        f"{i} {CAMERAS[k].split()[0]} 4056 3040 " + " ".join(repr(float(v)) for v in CAMERAS[k].split()[3:])
        for i, k in enumerate(kinds, 1)]
    again = read_colmap(tmp_path / "text")
    scenes_equal(again, scene, skip_extras=("colmap_point_errors",))  # ERROR: recomputed at the written values
    np.testing.assert_allclose(again.extras["colmap_point_errors"], point_errors(scene), rtol=1e-15)
    write_colmap(tmp_path / "binary", scene, binary=True)
    scenes_equal(read_colmap(tmp_path / "binary"), again, skip_extras=("colmap_source",))


def test_a_solve_keeps_each_camera_in_its_own_model(data_dir, tmp_path):
    kinds = ["SIMPLE_RADIAL", "RADIAL", "SIMPLE_PINHOLE", "PINHOLE"]
    folder = crane_with_cameras(data_dir, tmp_path, kinds)
    scene = read_colmap(folder)
    rng = np.random.default_rng(0)
    scene.points = scene.points + rng.normal(0.0, 1e-3, scene.points.shape)
    values, summary = solve(problem_from_scene(scene),
                            SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=5)))
    refined = scene_with_values(scene, values)
    assert summary.final_cost < summary.initial_cost
    assert np.all(refined.intrinsics[scene.extras["intrinsics_fixed"]] == 0)
    assert not np.array_equal(refined.intrinsics[:, 0], scene.intrinsics[:, 0])  # the focal lengths moved
    write_colmap(tmp_path / "out", refined)
    rec = pycolmap.Reconstruction(str(tmp_path / "out"))
    assert [rec.cameras[i].model_name for i in (1, 2, 3, 4)] == kinds
    assert rec.cameras[4].params[0] == rec.cameras[4].params[1] == refined.intrinsics[3, 0]
    assert pycolmap_cost(tmp_path / "out") == pytest.approx(summary.final_cost, rel=1e-9)


@pytest.mark.parametrize("kinds, bad, words", [
    (["SIMPLE_RADIAL", "PINHOLE_XY"], 2, "PINHOLE with fx"),
    (["RADIAL", "SIMPLE_RADIAL", "OPENCV"], 3, "is OPENCV"),
    (["PINHOLE", "PINHOLE_XY", "SIMPLE_PINHOLE"], 2, "PINHOLE with fx"),
])
def test_what_no_shared_model_holds_is_refused_naming_camera_file_and_line(data_dir, tmp_path, kinds, bad, words):
    folder = crane_with_cameras(data_dir, tmp_path, kinds)
    with pytest.raises(SbaxInputError) as info:
        read_colmap(folder)
    text = str(info.value)
    assert f"{folder / 'cameras.txt'}:{bad + 2}:" in text and f"camera {bad} " in text and words in text, text
    assert "\n" not in text


def test_binary_refusal_names_the_byte_offset(data_dir, tmp_path):
    folder = crane_with_cameras(data_dir, tmp_path, ["SIMPLE_RADIAL", "PINHOLE"])
    write_colmap(tmp_path / "binary", read_colmap(folder), binary=True)
    path = tmp_path / "binary" / "cameras.bin"
    data = bytearray(path.read_bytes())
    first = 8 + 24 + 8 * 4  # camera 1: SIMPLE_RADIAL, 4 parameters
    assert struct.unpack_from("<i", data, first + 4) == (1,)  # camera 2 is PINHOLE
    struct.pack_into("<d", data, first + 24 + 8, F + 7)  # fy != fx
    path.write_bytes(bytes(data))
    with pytest.raises(SbaxInputError) as info:
        read_colmap(tmp_path / "binary")
    assert info.value.offset == first and "camera 2 is PINHOLE with fx" in str(info.value)


def test_several_models_convert_to_bal_with_the_same_cost(data_dir, tmp_path):
    from sbax.io.convert import convert_for_format

    folder = crane_with_cameras(data_dir, tmp_path, ["SIMPLE_RADIAL", "RADIAL", "SIMPLE_PINHOLE", "PINHOLE"])
    scene = read_colmap(folder)
    bal, notes = convert_for_format(scene, "bal")
    assert bal.camera_model == CameraModel.SNAVELY and "intrinsics_fixed" not in bal.extras
    assert notes[0].startswith("SIMPLE_RADIAL/RADIAL/SIMPLE_PINHOLE/PINHOLE cameras written as SNAVELY")
    assert sbax_cost(bal) == pytest.approx(pycolmap_cost(folder), rel=1e-9)
    with pytest.raises(ValueError, match="fx"):
        convert_for_format(read_colmap(crane_with_cameras(data_dir, tmp_path / "b", ["PINHOLE_XY", "OPENCV"])), "bal")


def test_a_camera_whose_missing_parameter_moved_is_not_written_in_its_model(data_dir, tmp_path):
    folder = crane_with_cameras(data_dir, tmp_path, ["SIMPLE_RADIAL", "SIMPLE_PINHOLE"])
    scene = read_colmap(folder)
    scene.intrinsics[1, 3] = 1e-3  # SIMPLE_PINHOLE has no k: refined with the mask ignored
    with pytest.raises(ValueError, match=r"camera 2 is SIMPLE_PINHOLE, but its values as SIMPLE_RADIAL"):
        write_colmap(tmp_path / "out", scene)
    assert not (tmp_path / "out").exists()
