"""Bundler v0.3 ``.out``: the real files, the Snavely convention, round trips and bad input."""

from __future__ import annotations

import gzip

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sbax.errors import SbaxInputError
from sbax.io.bundler import read_bundler, write_bundler
from sbax.io.scene import CameraModel, Scene


def snavely_residuals(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """BAL/Bundler projection written out here: P = R X + t, p = -P.xy/P.z, f (1 + k1 r² + k2 r⁴) p."""
    R = Rotation.from_rotvec(scene.rotations).as_matrix()
    c, p = scene.camera_index, scene.point_index
    P = np.einsum("nij,nj->ni", R[c], scene.points[p]) + scene.translations[c]
    xy = -P[:, :2] / P[:, 2:]
    f, k1, k2 = scene.intrinsics[scene.camera_intrinsics_index[c]].T
    r2 = np.sum(xy * xy, axis=1)
    pred = (f * (1 + k1 * r2 + k2 * r2 * r2))[:, None] * xy
    return np.linalg.norm(pred - scene.observations, axis=1), P[:, 2]


# A small file: camera 1 is unregistered (f = 0); point 1 is seen only by it.
SMALL = """# Bundle file v0.3
3 3
500 -0.1 0.01
1 0 0
0 1 0
0 0 1
0 0 -10
0 0 0
0 0 0
0 0 0
0 0 0
0 0 0
600 0 0
0 0 -1
0 1 0
1 0 0
0.5 0 -10
0.1 0.2 0.3
255 0 10
2 0 5 1.5 -2.5 2 7 3.25 4
1 1 1
1 2 3
1 1 9 10 20
-1 0 1
0 0 0
3 0 6 7 8 1 3 1 1 2 8 -4 -5
"""


@pytest.fixture
def small(tmp_path):
    path = tmp_path / "small.out"
    path.write_text(SMALL)
    return path


def test_small_file(small):
    scene = read_bundler(small)
    assert scene.camera_model == CameraModel.SNAVELY
    assert (scene.num_cameras, scene.num_points, scene.num_observations) == (2, 3, 4)
    assert list(scene.extras["bundler_camera_indices"]) == [0, 2]
    assert scene.extras["bundler_num_cameras_in_file"] == 3
    assert scene.extras["bundler_dropped_observations"] == 2
    assert list(scene.extras["bundler_unobserved_points"]) == [1]
    assert list(scene.camera_index) == [0, 1, 0, 1]  # file camera 2 is now camera 1
    assert list(scene.point_index) == [0, 0, 2, 2]
    assert list(scene.extras["bundler_keypoint_index"]) == [5, 7, 6, 8]
    assert np.array_equal(scene.observations, [[1.5, -2.5], [3.25, 4], [7, 8], [-4, -5]])
    assert np.array_equal(scene.intrinsics, [[500, -0.1, 0.01], [600, 0, 0]])
    assert scene.extras["point_colors"].dtype == np.uint8
    assert np.array_equal(scene.extras["point_colors"], [[255, 0, 10], [1, 2, 3], [0, 0, 0]])
    assert np.array_equal(scene.rotations[0], [0, 0, 0])
    # R = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]: a rotation by -π/2 about y.
    np.testing.assert_allclose(scene.rotations[1], [0, -np.pi / 2, 0], atol=1e-15)
    np.testing.assert_allclose(Rotation.from_rotvec(scene.rotations[1]).as_matrix(), [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
                               atol=1e-15)


def test_compressed(small, tmp_path, scenes_equal):
    gz = tmp_path / "small.out.gz"
    gz.write_bytes(gzip.compress(small.read_bytes()))
    scenes_equal(read_bundler(small), read_bundler(gz))


REAL = {"Balbianello": (5, 5, 544, 1417, list(range(5))),
        "kermit_bundle": (11, 9, 634, 2039, [0, 1, 2, 3, 5, 7, 8, 9, 10])}


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_files(data_dir, name):
    in_file, m, n, q, registered = REAL[name]
    scene = read_bundler(data_dir / "bundler" / f"{name}.out")
    assert (scene.num_cameras, scene.num_points, scene.num_observations) == (m, n, q)
    assert scene.extras["bundler_num_cameras_in_file"] == in_file
    assert list(scene.extras["bundler_camera_indices"]) == registered
    # No observation refers to an unregistered camera and every point keeps two or more.
    assert scene.extras["bundler_dropped_observations"] == 0
    assert scene.extras["bundler_unobserved_points"].size == 0
    assert np.bincount(scene.point_index).min() >= 2
    for arr in (scene.rotations, scene.translations, scene.intrinsics, scene.points, scene.observations):
        assert arr.dtype == np.float64 and np.all(np.isfinite(arr))
    assert np.all(scene.intrinsics[:, 0] > 0)
    # The rotation matrices in the file are what the angle-axis gives back (10 printed digits).
    R = Rotation.from_rotvec(scene.rotations).as_matrix()
    np.testing.assert_allclose(R, scene.extras["bundler_rotation_matrices"], atol=1e-8)


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_files_reproject(data_dir, name):
    """Observations are used as they are (BAL's convention): points lie in front of the
    camera (P.z < 0) and reproject to a fraction of a pixel."""
    scene = read_bundler(data_dir / "bundler" / f"{name}.out")
    err, depth = snavely_residuals(scene)
    assert np.all(depth < 0)
    assert np.median(err) < 1.0, np.median(err)
    assert np.percentile(err, 95) < 2.0


@pytest.mark.parametrize("name", sorted(REAL))
def test_round_trip(data_dir, tmp_path, scenes_equal, name):
    scene = read_bundler(data_dir / "bundler" / f"{name}.out")
    write_bundler(tmp_path / "x.out", scene)
    again = read_bundler(tmp_path / "x.out")
    scenes_equal(scene, again)
    # The written cameras are the file's: same count, zeros where a camera was unregistered.
    original = (data_dir / "bundler" / f"{name}.out").read_text().split()
    written = (tmp_path / "x.out").read_text().split()
    assert written[:6] == original[:6]  # header and counts
    m = int(original[4])
    np.testing.assert_array_equal(np.array(written[6 : 6 + 15 * m], float), np.array(original[6 : 6 + 15 * m], float))


def test_round_trip_small_and_changed_rotation(small, tmp_path, scenes_equal):
    scene = read_bundler(small)
    write_bundler(tmp_path / "a.out", scene)
    again = read_bundler(tmp_path / "a.out")
    # Observations by unregistered cameras were dropped on reading and are not written back.
    assert again.extras["bundler_dropped_observations"] == 0
    scenes_equal(scene, again, skip_extras=("bundler_dropped_observations",))
    scene.rotations = scene.rotations + 1e-3
    write_bundler(tmp_path / "b.out", scene)
    again = read_bundler(tmp_path / "b.out")
    np.testing.assert_allclose(again.rotations, scene.rotations, atol=1e-14)


def test_write_without_extras(tmp_path):
    scene = read_bundler_from_text(tmp_path, SMALL)
    bare = Scene(scene.camera_model, scene.rotations, scene.translations, scene.intrinsics,
                 scene.camera_intrinsics_index, scene.points, scene.observations, scene.camera_index, scene.point_index)
    write_bundler(tmp_path / "bare.out", bare)
    again = read_bundler(tmp_path / "bare.out")
    assert again.num_cameras == 2 and again.extras["bundler_num_cameras_in_file"] == 2
    assert np.array_equal(again.observations, scene.observations)
    np.testing.assert_allclose(again.rotations, scene.rotations, atol=1e-15)


def test_write_rejects_other_models(tmp_path, small):
    scene = read_bundler(small)
    scene.camera_model = CameraModel.PINHOLE
    with pytest.raises(ValueError, match="SNAVELY"):
        write_bundler(tmp_path / "x.out", scene)


# --------------------------------------------------------------------------------------------
# Bad input: SbaxInputError naming the file and line.
# --------------------------------------------------------------------------------------------


def read_bundler_from_text(tmp_path, text: str) -> Scene:
    path = tmp_path / "t.out"
    path.write_text(text)
    return read_bundler(path)


def error_for(tmp_path, text: str) -> tuple[SbaxInputError, str]:
    path = tmp_path / "bad.out"
    path.write_text(text)
    with pytest.raises(SbaxInputError) as info:
        read_bundler(path)
    assert str(path) in str(info.value)
    return info.value, str(path)


def _replace_line(text: str, line: int, new: str) -> str:
    lines = text.split("\n")
    lines[line - 1] = new
    return "\n".join(lines)


@pytest.mark.parametrize(
    "line, new, message",
    [
        (1, "# Bundle file v0.2", "unsupported Bundler version"),
        (1, "3 3", "header line"),
        (2, "3 x", "expected a number"),
        (2, "3 2.5", "non-negative integers"),
        (20, "2 0 5 1.5 -2.5 2 7 3.25 four", "expected a number"),
        (20, "2 0 5 1.5 -2.5 9 7 3.25 4", "camera index 9 out of range"),
        (20, "2 0 5 1.5 -2.5 2 -7 3.25 4", "keypoint index"),
        (20, "2.5 0 5 1.5 -2.5 2 7 3.25 4", "number of observations"),
        (19, "255 0 300", "R G B"),
        (4, "1 1 0", "not a rotation matrix"),
        (5, "0 1 nan", "non-finite"),
    ],
)
def test_bad_lines(tmp_path, line, new, message):
    exc, path = error_for(tmp_path, _replace_line(SMALL, line, new))
    assert message in str(exc)
    assert exc.line == line and f"{path}:{line}:" in str(exc), str(exc)


def test_truncated(tmp_path):
    exc, path = error_for(tmp_path, SMALL[: SMALL.index("1 1 9 10 20")])
    assert "truncated" in str(exc) and exc.line is not None
    exc, path = error_for(tmp_path, SMALL[: SMALL.index("0 0 0\n0 0 0\n600")])
    assert "truncated" in str(exc) and exc.line is not None
    exc, _ = error_for(tmp_path, "# Bundle file v0.3\n")
    assert "truncated" in str(exc)


def test_header_counts_disagree_with_the_body(tmp_path):
    exc, path = error_for(tmp_path, _replace_line(SMALL, 2, "3 2"))
    assert "unexpected data after the last point" in str(exc) and exc.line == 24, str(exc)
    exc, path = error_for(tmp_path, _replace_line(SMALL, 2, "3 4"))
    assert "truncated" in str(exc) and exc.line is not None
    exc, path = error_for(tmp_path, _replace_line(SMALL, 2, "3 1000000000000"))
    assert "truncated" in str(exc) and "1000000000000 points" in str(exc)
