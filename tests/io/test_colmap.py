"""COLMAP sparse models: real models, exact round trips, conventions and bad input."""

from __future__ import annotations

import shutil
import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sbax.errors import SbaxInputError
from sbax.io.colmap import (
    angle_axis_to_quaternion,
    angle_axis_to_rotation_matrix,
    point_errors,
    quaternion_to_angle_axis,
    read_colmap,
    rotation_matrix_to_angle_axis,
    write_colmap,
)
from sbax.io.scene import CameraModel, Scene
from tests.io.faults import refuse_nth

# --------------------------------------------------------------------------------------------
# An independent projection (scipy rotations, COLMAP's camera models written out here).
# --------------------------------------------------------------------------------------------


def colmap_residuals(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Pixel reprojection error per observation and the camera-frame depth."""
    R = Rotation.from_rotvec(scene.rotations).as_matrix()
    c, p = scene.camera_index, scene.point_index
    P = np.einsum("nij,nj->ni", R[c], scene.points[p]) + scene.translations[c]
    u, v = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    K = scene.intrinsics[scene.camera_intrinsics_index[c]]
    r2 = u * u + v * v
    model = scene.camera_model
    if model == CameraModel.SIMPLE_PINHOLE:
        x, y = K[:, 0] * u + K[:, 1], K[:, 0] * v + K[:, 2]
    elif model == CameraModel.PINHOLE:
        x, y = K[:, 0] * u + K[:, 2], K[:, 1] * v + K[:, 3]
    elif model == CameraModel.SIMPLE_RADIAL:
        d = 1 + K[:, 3] * r2
        x, y = K[:, 0] * u * d + K[:, 1], K[:, 0] * v * d + K[:, 2]
    elif model == CameraModel.RADIAL:
        d = 1 + K[:, 3] * r2 + K[:, 4] * r2 * r2
        x, y = K[:, 0] * u * d + K[:, 1], K[:, 0] * v * d + K[:, 2]
    elif model == CameraModel.OPENCV:
        d = 1 + K[:, 4] * r2 + K[:, 5] * r2 * r2
        p1, p2 = K[:, 6], K[:, 7]
        xd = u * d + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
        yd = v * d + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
        x, y = K[:, 0] * xd + K[:, 2], K[:, 1] * yd + K[:, 3]
    else:
        raise AssertionError(model)
    return np.hypot(x - scene.observations[:, 0], y - scene.observations[:, 1]), P[:, 2]


def synthetic_scene(seed: int = 0, model: CameraModel = CameraModel.OPENCV) -> Scene:
    """Five images on two OPENCV cameras seeing twenty points, observations exact."""
    rng = np.random.default_rng(seed)
    m, n = 5, 20
    rot = Rotation.random(m, random_state=seed).as_rotvec() * 0.2
    t = np.tile([0.0, 0.0, 10.0], (m, 1)) + rng.normal(scale=0.1, size=(m, 3))
    X = rng.normal(size=(n, 3))
    cams = np.concatenate([rng.choice(m, 3, replace=False) for _ in range(n)])
    pts = np.repeat(np.arange(n), 3)
    intr = np.array([[800.0, 810.0, 320.0, 240.0, -0.1, 0.01, 1e-3, -2e-3],
                     [700.0, 705.0, 300.0, 200.0, 0.05, 0.0, 0.0, 0.0]])
    scene = Scene(model, rot, t, intr, np.array([0, 0, 1, 1, 0]), X, np.zeros((3 * n, 2)), cams, pts)
    R = Rotation.from_rotvec(rot).as_matrix()
    P = np.einsum("nij,nj->ni", R[cams], X[pts]) + t[cams]
    u, v = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    K = intr[scene.camera_intrinsics_index[cams]]
    r2 = u * u + v * v
    d = 1 + K[:, 4] * r2 + K[:, 5] * r2 * r2
    xd = u * d + 2 * K[:, 6] * u * v + K[:, 7] * (r2 + 2 * u * u)
    yd = v * d + 2 * K[:, 7] * u * v + K[:, 6] * (r2 + 2 * v * v)
    scene.observations = np.stack([K[:, 0] * xd + K[:, 2], K[:, 1] * yd + K[:, 3]], axis=1)
    return scene


def copy_model(data_dir, name, tmp_path):
    dst = tmp_path / name
    shutil.copytree(data_dir / "colmap" / name, dst)
    for f in dst.iterdir():
        f.chmod(0o644)
    dst.chmod(0o755)
    return dst


def assert_located(exc: SbaxInputError, path, line: int | None = None, offset: int | None = None) -> None:
    text = str(exc)
    assert str(path) in text, text
    if line is not None:
        assert exc.line == line and f"{path}:{line}:" in text, text
    if offset is not None:
        assert exc.offset == offset and f"byte {offset}" in text, text


# --------------------------------------------------------------------------------------------
# Rotations.
# --------------------------------------------------------------------------------------------

unit_vectors = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=200, deadline=None)
@given(axis=unit_vectors, angle=st.one_of(st.floats(0, np.pi), st.floats(0, 1e-7), st.floats(np.pi - 1e-7, np.pi)))
def test_rotation_conversions_match_scipy(axis, angle):
    aa = np.asarray(axis) / np.linalg.norm(axis) * angle
    R = Rotation.from_rotvec(aa).as_matrix()
    np.testing.assert_allclose(angle_axis_to_rotation_matrix(aa), R, atol=1e-14)
    back = rotation_matrix_to_angle_axis(R)
    # At θ = π, ω and −ω are the same rotation.
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=1e-12)
    if angle < np.pi - 1e-6:
        np.testing.assert_allclose(back, aa, atol=1e-12)
    q = angle_axis_to_quaternion(aa)
    np.testing.assert_allclose(np.abs(q @ Rotation.from_rotvec(aa).as_quat(scalar_first=True)), 1.0, atol=1e-14)
    for back in (quaternion_to_angle_axis(q), quaternion_to_angle_axis(-3.0 * q)):  # sign and scale free
        if angle < np.pi - 1e-9:
            np.testing.assert_allclose(back, aa, atol=1e-14)
        else:  # at θ = π the sign of the axis is arbitrary (w is ±1e-16)
            np.testing.assert_allclose(np.abs(back @ aa), angle**2, rtol=1e-12)


def test_rotation_conversions_are_vectorised_and_exact_at_zero():
    aa = np.zeros((4, 2, 3))
    assert angle_axis_to_rotation_matrix(aa).shape == (4, 2, 3, 3)
    assert np.array_equal(rotation_matrix_to_angle_axis(np.broadcast_to(np.eye(3), (4, 2, 3, 3))), aa)
    assert np.array_equal(quaternion_to_angle_axis(np.array([1.0, 0, 0, 0])), np.zeros(3))
    tiny = np.array([1e-12, -2e-12, 3e-13])
    np.testing.assert_allclose(quaternion_to_angle_axis(angle_axis_to_quaternion(tiny)), tiny, rtol=1e-12, atol=0)


# --------------------------------------------------------------------------------------------
# The real models.
# --------------------------------------------------------------------------------------------

REAL = {
    # name: (model, images, points, observations, keypoints incl. untracked, intrinsics, width, height)
    "lund_door_gt": (CameraModel.SIMPLE_RADIAL, 12, 11384, 73327, 95144, [2435.38, 648, 968, -0.0336422], 1296, 1936),
    "crane_mast_8imgs": (CameraModel.SIMPLE_RADIAL, 8, 2122, 6037, 63718, [2332.47, 2028, 1520, 0.00400066], 4056,
                         3040),
    "astrovision_opnav_022": (CameraModel.PINHOLE, 4, 1465, 4673, 4673, [10714.99, 10721.88, 511, 511], 1024, 1024),
}


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_models_load_with_manifest_counts(data_dir, name):
    model, m, n, q, keypoints, intr, width, height = REAL[name]
    scene = read_colmap(data_dir / "colmap" / name)
    assert scene.camera_model == model
    assert (scene.num_cameras, scene.num_points, scene.num_observations) == (m, n, q)
    assert scene.intrinsics.shape == (1, len(intr))
    np.testing.assert_allclose(scene.intrinsics[0], intr, rtol=1e-6, atol=0.01)
    assert np.array_equal(scene.camera_intrinsics_index, np.zeros(m, dtype=np.int64))
    assert len(scene.extras["colmap_points2d_xy"]) == keypoints
    assert list(scene.extras["colmap_widths"]) == [width] and list(scene.extras["colmap_heights"]) == [height]
    assert scene.extras["colmap_source"] == ("binary" if name.startswith("astro") else "text")
    for arr in (scene.rotations, scene.translations, scene.intrinsics, scene.points, scene.observations):
        assert arr.dtype == np.float64 and np.all(np.isfinite(arr))
    assert scene.camera_index.dtype == np.int64 and scene.point_index.dtype == np.int64
    track = np.bincount(scene.point_index, minlength=n)
    # Every track has two or more elements, except in astrovision, where 232 of the 1465 points
    # are seen by a single image (they are under-determined for bundle adjustment).
    assert int((track < 2).sum()) == (232 if name.startswith("astro") else 0) and track.min() >= 1
    assert set(np.unique(scene.camera_index)) == set(range(m))


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_models_reproject(data_dir, name):
    """Catches convention bugs (quaternion order, transposed R, wrong sign): ground-truth
    models reproject to about a pixel."""
    scene = read_colmap(data_dir / "colmap" / name)
    err, depth = colmap_residuals(scene)
    assert np.all(depth > 0)
    assert np.median(err) < 2.0, np.median(err)
    # The quaternion convention on its own: the COLMAP qvec (w, x, y, z) is scipy's scalar-first.
    R = Rotation.from_quat(scene.extras["colmap_qvecs"], scalar_first=True).as_matrix()
    np.testing.assert_allclose(Rotation.from_rotvec(scene.rotations).as_matrix(), R, atol=1e-12)


@pytest.mark.parametrize("name", sorted(REAL))
@pytest.mark.parametrize("binary", [False, True])
def test_round_trip_is_exact(data_dir, tmp_path, scenes_equal, name, binary):
    scene = read_colmap(data_dir / "colmap" / name)
    write_colmap(tmp_path / "out", scene, binary=binary)
    again = read_colmap(tmp_path / "out")
    assert again.extras["colmap_source"] == ("binary" if binary else "text")
    # Everything as read but ERROR, which is recomputed at the written values (same bits each time).
    scenes_equal(scene, again, skip_extras=("colmap_source", "colmap_point_errors"))
    assert np.array_equal(again.extras["colmap_point_errors"], point_errors(scene))
    write_colmap(tmp_path / "twice", again, binary=not binary)  # and the other format from there
    twice = read_colmap(tmp_path / "twice")
    scenes_equal(again, twice, skip_extras=("colmap_source",))
    write_colmap(tmp_path / "kept", scene, binary=binary, recompute_errors=False)
    scenes_equal(scene, read_colmap(tmp_path / "kept"), skip_extras=("colmap_source",))


def test_binary_write_reproduces_the_files(data_dir, tmp_path):
    src = data_dir / "colmap" / "astrovision_opnav_022"
    write_colmap(tmp_path / "out", read_colmap(src), binary=True, recompute_errors=False)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (tmp_path / "out" / name).read_bytes() == (src / name).read_bytes(), name


def test_text_write_keeps_comment_header_and_numbers(data_dir, tmp_path):
    scene = read_colmap(data_dir / "colmap" / "crane_mast_8imgs")
    write_colmap(tmp_path / "out", scene, recompute_errors=False)
    text = (tmp_path / "out" / "points3D.txt").read_text().splitlines()
    assert text[2].startswith("# Number of points: 2122,")
    original = (data_dir / "colmap" / "crane_mast_8imgs" / "points3D.txt").read_text().splitlines()[3]
    assert [float(v) for v in text[3].split()] == [float(v) for v in original.split()]


def test_changed_rotation_writes_a_new_quaternion(data_dir, tmp_path):
    scene = read_colmap(data_dir / "colmap" / "crane_mast_8imgs")
    q0 = scene.extras["colmap_qvecs"].copy()
    scene.rotations = scene.rotations.copy()
    scene.rotations[2] += [1e-3, -2e-3, 5e-4]
    write_colmap(tmp_path / "out", scene, binary=True)
    again = read_colmap(tmp_path / "out")
    q1 = again.extras["colmap_qvecs"]
    assert np.array_equal(np.delete(q1, 2, 0), np.delete(q0, 2, 0))  # untouched: same bits
    assert not np.array_equal(q1[2], q0[2])
    np.testing.assert_allclose(again.rotations[2], scene.rotations[2], rtol=0, atol=1e-15)


def test_refined_values_are_written(data_dir, tmp_path):
    scene = read_colmap(data_dir / "colmap" / "crane_mast_8imgs")
    scene.points = scene.points + 0.5
    scene.translations = scene.translations * 2
    scene.intrinsics = scene.intrinsics * 1.01
    for binary in (False, True):
        write_colmap(tmp_path / str(binary), scene, binary=binary)
        again = read_colmap(tmp_path / str(binary))
        assert np.array_equal(again.points, scene.points)
        assert np.array_equal(again.translations, scene.translations)
        assert np.array_equal(again.intrinsics, scene.intrinsics)


def test_scene_without_extras(tmp_path, scenes_equal):
    scene = synthetic_scene()
    err, depth = colmap_residuals(scene)
    assert np.all(depth > 0) and err.max() < 1e-9
    for binary in (False, True):
        write_colmap(tmp_path / str(binary), scene, binary=binary)
        again = read_colmap(tmp_path / str(binary))
        np.testing.assert_allclose(again.rotations, scene.rotations, rtol=0, atol=1e-15)
        scenes_equal(Scene(**{**vars(again), "rotations": scene.rotations}), scene, extras=False)
        assert list(again.extras["colmap_camera_ids"]) == [1, 2]
        assert list(again.extras["colmap_widths"]) == [640, 600]  # 2 cx when no size is known
        write_colmap(tmp_path / f"{binary}-2", again, binary=binary)
        twice = read_colmap(tmp_path / f"{binary}-2")
        scenes_equal(again, twice, skip_extras=("colmap_point_errors",))  # ERROR: at again's (rounded) rotations
        assert np.array_equal(twice.extras["colmap_point_errors"], point_errors(again))


def test_writer_rejects_other_models(tmp_path):
    scene = synthetic_scene()
    scene.camera_model = CameraModel.SNAVELY
    scene.intrinsics = scene.intrinsics[:, :3]
    with pytest.raises(ValueError, match="SNAVELY"):
        write_colmap(tmp_path / "x", scene)


# --------------------------------------------------------------------------------------------
# Bad input: every error names the file and the line (text) or byte offset (binary).
# --------------------------------------------------------------------------------------------


def _data_line(lines: list[str], k: int = 0) -> int:
    """Index of the k-th line that is not a comment."""
    return [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][k]


@pytest.fixture
def crane(data_dir, tmp_path):
    return copy_model(data_dir, "crane_mast_8imgs", tmp_path)


def _edit(path, fn):
    lines = path.read_text().split("\n")
    fn(lines)
    path.write_text("\n".join(lines))
    return lines


def _raises(folder) -> SbaxInputError:
    with pytest.raises(SbaxInputError) as info:
        read_colmap(folder)
    return info.value


def test_non_numeric_token_in_points3d(crane):
    path = crane / "points3D.txt"
    k = {}

    def bad(lines):
        k["i"] = _data_line(lines, 5)
        tok = lines[k["i"]].split()
        tok[2] = "1.5x"
        lines[k["i"]] = " ".join(tok)

    _edit(path, bad)
    exc = _raises(crane)
    assert_located(exc, path, line=k["i"] + 1)
    assert "1.5x" in str(exc)


def test_non_numeric_token_in_points2d(crane):
    path = crane / "images.txt"
    k = {}

    def bad(lines):
        k["i"] = _data_line(lines, 3)  # the POINTS2D line of the second image
        lines[k["i"]] = lines[k["i"]].replace(" -1 ", " nope ", 1)

    _edit(path, bad)
    assert_located(_raises(crane), path, line=k["i"] + 1)


def test_short_image_line(crane):
    path = crane / "images.txt"
    lines = _edit(path, lambda ls: ls.__setitem__(_data_line(ls, 2), "2 0.5 0.5 0.5"))
    assert_located(_raises(crane), path, line=_data_line(lines, 2) + 1)


def test_non_numeric_token_in_an_image_line(crane):
    path = crane / "images.txt"
    lines = _edit(path, lambda ls: ls.__setitem__(_data_line(ls, 4), "zz" + ls[_data_line(ls, 4)]))
    exc = _raises(crane)
    assert_located(exc, path, line=_data_line(lines, 4) + 1)
    assert "zz" in str(exc)


def test_truncated_inside_a_line(crane):
    path = crane / "points3D.txt"
    lines = path.read_text().split("\n")
    last = _data_line(lines, -1)
    path.write_text("\n".join(lines[:last] + [" ".join(lines[last].split()[:9])]))
    exc = _raises(crane)
    assert_located(exc, path, line=last + 1)
    assert "pairs" in str(exc)


def test_truncated_at_a_line_boundary_disagrees_with_the_header(crane):
    path = crane / "points3D.txt"
    lines = path.read_text().split("\n")
    path.write_text("\n".join(lines[:-20]) + "\n")
    exc = _raises(crane)
    assert_located(exc, path, line=3)
    assert "2122 points" in str(exc)


def test_header_count_of_images_disagrees(crane):
    path = crane / "images.txt"
    _edit(path, lambda ls: ls.__setitem__(3, ls[3].replace("Number of images: 8", "Number of images: 9")))
    assert_located(_raises(crane), path, line=4)


def test_point2d_index_out_of_range(crane):
    path = crane / "points3D.txt"
    k = {}

    def bad(lines):
        k["i"] = _data_line(lines, 0)
        tok = lines[k["i"]].split()
        tok[9] = "999999"
        lines[k["i"]] = " ".join(tok)

    _edit(path, bad)
    exc = _raises(crane)
    assert_located(exc, path, line=k["i"] + 1)
    assert "out of range" in str(exc)


def test_track_references_a_missing_image(crane):
    path = crane / "points3D.txt"
    k = {}

    def bad(lines):
        k["i"] = _data_line(lines, 1)
        tok = lines[k["i"]].split()
        tok[8] = "77"
        lines[k["i"]] = " ".join(tok)

    _edit(path, bad)
    exc = _raises(crane)
    assert_located(exc, path, line=k["i"] + 1)
    assert "image 77" in str(exc) and "not in images.txt" in str(exc)


def test_image_references_a_missing_camera(crane):
    path = crane / "images.txt"
    lines = _edit(path,
                  lambda ls: ls.__setitem__(_data_line(ls, 0), ls[_data_line(ls, 0)].replace(" 1 crane", " 5 crane")))
    exc = _raises(crane)
    assert_located(exc, path, line=_data_line(lines, 0) + 1)
    assert "camera 5" in str(exc)


def test_keypoint_claims_a_point_whose_track_does_not_list_it(crane):
    path = crane / "images.txt"
    k = {}

    def bad(lines):
        k["i"] = _data_line(lines, 1)
        lines[k["i"]] = lines[k["i"]].replace(" -1", " 3570", 1)

    _edit(path, bad)
    assert_located(_raises(crane), path, line=k["i"] + 1)


@pytest.mark.parametrize("model", ["OPENCV_FISHEYE 2332 2332 2028 1520 0 0 0 0", "FOV 2332 2332 2028 1520 0.1"])
def test_unsupported_camera_model(crane, model):
    path = crane / "cameras.txt"
    _edit(path, lambda ls: ls.__setitem__(3, "1 " + model.split()[0] + " 4056 3040 " + " ".join(model.split()[1:])))
    exc = _raises(crane)
    assert_located(exc, path, line=4)
    assert model.split()[0] in str(exc) and "not supported" in str(exc)


def test_unknown_model_and_wrong_parameter_count(crane):
    path = crane / "cameras.txt"
    _edit(path, lambda ls: ls.__setitem__(3, "1 MYSTERY 4056 3040 1 2 3"))
    assert "MYSTERY" in str(_raises(crane))
    _edit(path, lambda ls: ls.__setitem__(3, "1 SIMPLE_RADIAL 4056 3040 1 2 3"))
    assert_located(_raises(crane), path, line=4)


def test_a_second_camera_model_that_no_shared_model_holds_is_refused(crane):
    """PINHOLE with fx != fy beside SIMPLE_RADIAL (tests/io/test_colmap_camera_models.py has the
    models that mix)."""
    path = crane / "cameras.txt"
    def two(lines):
        lines.insert(4, "2 PINHOLE 4056 3040 2332 2340 2028 1520")
        lines[2] = "# Number of cameras: 2"

    _edit(path, two)
    exc = _raises(crane)
    assert_located(exc, path, line=5)
    assert "camera 2 is PINHOLE with fx 2332.0 != fy 2340.0" in str(exc) and "one camera model per scene" in str(exc)


@pytest.fixture
def astro(data_dir, tmp_path):
    return copy_model(data_dir, "astrovision_opnav_022", tmp_path)


def test_binary_truncated(astro):
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        path = astro / name
        original = path.read_bytes()
        path.write_bytes(original[:-5])
        exc = _raises(astro)
        assert str(path) in str(exc) and exc.offset is not None and f"byte {exc.offset}" in str(exc)
        assert "truncated" in str(exc)
        path.write_bytes(original)


def test_binary_huge_count_fails_fast(astro):
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        path = astro / name
        original = path.read_bytes()
        path.write_bytes(struct.pack("<Q", 10**12) + original[8:])
        start = time.perf_counter()
        exc = _raises(astro)
        assert time.perf_counter() - start < 1.0
        assert_located(exc, path, offset=0)
        assert str(10**12) in str(exc)
        path.write_bytes(original)


def test_binary_huge_inner_counts(astro):
    path = astro / "images.bin"
    original = path.read_bytes()
    data = bytearray(original)
    name_end = data.index(b"\0", 8 + 64)
    data[name_end + 1 : name_end + 9] = struct.pack("<Q", 2**62)  # keypoints of the first image
    path.write_bytes(bytes(data))
    assert_located(_raises(astro), path, offset=name_end + 1)
    path.write_bytes(original)
    path = astro / "points3D.bin"
    data = bytearray(path.read_bytes())
    data[8 + 43 : 8 + 51] = struct.pack("<Q", 2**40)  # track length of the first point
    path.write_bytes(bytes(data))
    assert_located(_raises(astro), path, offset=8 + 43)


def test_binary_count_smaller_than_body(astro):
    path = astro / "points3D.bin"
    data = bytearray(path.read_bytes())
    data[:8] = struct.pack("<Q", 1464)
    path.write_bytes(bytes(data))
    exc = _raises(astro)
    assert str(path) in str(exc) and "unexpected bytes" in str(exc) and exc.offset is not None


def test_binary_unsupported_model(astro):
    path = astro / "cameras.bin"
    data = bytearray(path.read_bytes())
    data[12:16] = struct.pack("<i", 5)  # OPENCV_FISHEYE, 8 parameters
    path.write_bytes(bytes(data))
    exc = _raises(astro)
    assert_located(exc, path, offset=12)
    assert "OPENCV_FISHEYE" in str(exc)


def test_binary_point_index_out_of_range(astro):
    path = astro / "points3D.bin"
    data = bytearray(path.read_bytes())
    data[8 + 51 + 4 : 8 + 51 + 8] = struct.pack("<i", 10**6)  # first track element's POINT2D_IDX
    path.write_bytes(bytes(data))
    exc = _raises(astro)
    assert_located(exc, path, offset=8)
    assert "out of range" in str(exc)


def test_missing_folder_and_files(tmp_path):
    assert "not a directory" in str(_raises(tmp_path / "nope"))
    assert "cameras.txt" in str(_raises(tmp_path))
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 10 10 1 1 5 5\n")
    exc = _raises(tmp_path)
    assert "images.txt" in str(exc) and "no such file" in str(exc)


@pytest.mark.parametrize("binary", [False, True])
def test_image_without_keypoints_and_scene_without_points(tmp_path, binary):
    scene = synthetic_scene()
    keep = scene.camera_index != 3
    sparse = Scene(**{**vars(scene), "observations": scene.observations[keep], "camera_index": scene.camera_index[keep],
                      "point_index": scene.point_index[keep]})
    write_colmap(tmp_path / "a", sparse, binary=binary)
    again = read_colmap(tmp_path / "a")
    assert again.num_cameras == 5 and np.diff(again.extras["colmap_points2d_offsets"])[3] == 0
    assert np.array_equal(again.observations, sparse.observations)
    empty = Scene(**{**vars(scene), "points": np.zeros((0, 3)), "observations": np.zeros((0, 2)),
                     "camera_index": np.zeros(0, np.int64), "point_index": np.zeros(0, np.int64)})
    write_colmap(tmp_path / "b", empty, binary=binary)
    again = read_colmap(tmp_path / "b")
    assert (again.num_cameras, again.num_points, again.num_observations) == (5, 0, 0)
    assert again.points.shape == (0, 3) and again.observations.shape == (0, 2)


# --------------------------------------------------------------------------------------------
# Replacing a model in an existing folder: all three files or none, the folder's other files kept
# --------------------------------------------------------------------------------------------


def _folder_state(folder) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _model_with_user_files(tmp_path, binary):
    folder = tmp_path / "model"
    write_colmap(folder, synthetic_scene(), binary=binary)
    (folder / "project.ini").write_text("[General]\n")  # the user's, not a model file
    (folder / "notes.txt").write_text("keep me\n")
    return folder, _folder_state(folder)


def _moved(scene: Scene) -> Scene:
    return Scene(**{**vars(scene), "points": scene.points + 1.0, "translations": scene.translations * 2})


@pytest.mark.parametrize("binary", [False, True])
def test_replacing_a_model_that_fails_after_the_first_file_leaves_the_old_model(tmp_path, monkeypatch, binary):
    import sbax.io.colmap as colmap

    folder, before = _model_with_user_files(tmp_path, binary)
    real, calls = colmap.atomic_write_bytes, []

    def fail_after_first(path, writer):
        calls.append(path)
        if len(calls) > 1:
            raise OSError(28, "No space left on device")
        real(path, writer)

    monkeypatch.setattr(colmap, "atomic_write_bytes", fail_after_first)
    with pytest.raises(OSError, match="No space left"):
        write_colmap(folder, _moved(synthetic_scene()), binary=binary)
    assert len(calls) == 2
    assert _folder_state(folder) == before  # the old model, byte for byte, and no temporary left


@pytest.mark.parametrize("binary", [False, True])
def test_replacing_a_model_that_fails_between_the_renames_puts_the_old_files_back(tmp_path, monkeypatch, binary):
    folder, before = _model_with_user_files(tmp_path, binary)
    refuse_nth(monkeypatch, "replace", folder, 2)  # the second rename into the model
    with pytest.raises(PermissionError):
        write_colmap(folder, _moved(synthetic_scene()), binary=binary)
    monkeypatch.undo()
    assert _folder_state(folder) == before


@pytest.mark.parametrize("binary", [False, True])
def test_replacing_a_model_keeps_the_folders_other_files(tmp_path, binary):
    folder, before = _model_with_user_files(tmp_path, binary)
    moved = _moved(synthetic_scene())
    write_colmap(folder, moved, binary=binary)
    after = _folder_state(folder)
    assert set(after) == set(before)  # no temporary left, nothing removed
    assert after["project.ini"] == before["project.ini"] and after["notes.txt"] == before["notes.txt"]
    again = read_colmap(folder)
    assert np.array_equal(again.points, moved.points) and np.array_equal(again.translations, moved.translations)
