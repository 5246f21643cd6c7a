"""libmv BA problems: layout against the real files, Ceres's projection, byte order, bad input."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sbax.errors import SbaxInputError
from sbax.io.libmv import read_libmv
from sbax.io.scene import CameraModel, Scene

# name: cameras, points, markers (all markers refer to a camera and a point in these files)
REAL = {"problem_01": (333, 26, 5421), "problem_02": (440, 71, 16718), "problem_03": (500, 37, 6184)}


def libmv_residuals(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Ceres's libmv_bundle_adjuster projection, written out here."""
    R = Rotation.from_rotvec(scene.rotations).as_matrix()
    c, p = scene.camera_index, scene.point_index
    P = np.einsum("nij,nj->ni", R[c], scene.points[p]) + scene.translations[c]
    u, v = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    f, cx, cy, k1, k2, k3, p1, p2 = scene.intrinsics[0]
    r2 = u * u + v * v
    rho = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = u * rho + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    yd = v * rho + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
    return np.hypot(f * xd + cx - scene.observations[:, 0], f * yd + cy - scene.observations[:, 1]), P[:, 2]


def make_problem(cams, points, markers, intr=(1000, 320, 240, 0, 0, 0, 0, 0), endian="<", space=b"P") -> bytes:
    """A problem file: cams [(image, R 3x3, t)], points [(track, X)], markers [(image, track, x, y)]."""
    out = [b"v" if endian == "<" else b"V", space, struct.pack(endian + "8f", *intr),
           struct.pack(endian + "i", len(cams))]
    for image, R, t in cams:
        out.append(struct.pack(endian + "i9f3f", image, *np.asarray(R, float).T.ravel(), *t))  # column-major
    out.append(struct.pack(endian + "i", len(points)))
    for track, X in points:
        out.append(struct.pack(endian + "i3f", track, *X))
    out.append(struct.pack(endian + "i", len(markers)))
    for marker in markers:
        out.append(struct.pack(endian + "iiff", *marker))
    return b"".join(out)


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_problems(data_dir, name):
    m, n, q = REAL[name]
    path = data_dir / "libmv" / f"{name}.bin"
    # The layout: 2 bytes, 8 floats, then counted records of 52, 16 and 16 bytes, nothing else.
    assert path.stat().st_size == 2 + 32 + 4 + 52 * m + 4 + 16 * n + 4 + 16 * q
    scene = read_libmv(path)
    assert scene.camera_model == CameraModel.LIBMV
    assert (scene.num_cameras, scene.num_points, scene.num_observations) == (m, n, q)
    assert scene.extras["libmv_num_markers_in_file"] == q and scene.extras["libmv_dropped_markers"].size == 0
    assert scene.extras["libmv_byte_order"] == "little"
    assert scene.intrinsics.shape == (1, 8) and np.array_equal(scene.camera_intrinsics_index, np.zeros(m, np.int64))
    # Image numbers start at 1 with no gaps; tracks at 0 (so the dense indices are a shift).
    assert np.array_equal(scene.extras["libmv_image_ids"], np.arange(1, m + 1))
    assert np.array_equal(scene.extras["libmv_track_ids"], np.arange(n))
    for arr in (scene.rotations, scene.translations, scene.intrinsics, scene.points, scene.observations):
        assert arr.dtype == np.float64 and np.all(np.isfinite(arr))
    f, cx, cy = scene.intrinsics[0, :3]
    assert f > 1000 and 0 < cx < 4096 and 0 < cy < 4096


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_problems_reproject(data_dir, name):
    """x_cam = R X + t with R read column-major, +z forward: markers reproject to under a pixel."""
    scene = read_libmv(data_dir / "libmv" / f"{name}.bin")
    err, depth = libmv_residuals(scene)
    assert np.all(depth > 0)
    assert np.median(err) < 2.0, np.median(err)
    # Transposing R (reading it row-major) would break this badly.
    wrong = Scene(**{**vars(scene), "rotations": -scene.rotations})
    assert np.median(libmv_residuals(wrong)[0]) > 20


def test_big_endian_reads_the_same(data_dir, tmp_path, scenes_equal):
    path = data_dir / "libmv" / "problem_01.bin"
    data = path.read_bytes()
    swapped = bytearray(data)
    swapped[0:1] = b"V"
    body = np.frombuffer(data, dtype="<u4", offset=2)  # every value after the 2 chars is 4 bytes
    swapped[2:] = body.astype(">u4").tobytes()
    (tmp_path / "big.bin").write_bytes(bytes(swapped))
    little, big = read_libmv(path), read_libmv(tmp_path / "big.bin")
    assert big.extras["libmv_byte_order"] == "big"
    scenes_equal(little, big, skip_extras=("libmv_byte_order",))


def test_ids_with_gaps_and_unknown_markers(tmp_path):
    R = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    cams = [(7, R, (0, 0, 5)), (3, np.eye(3), (1, 0, 5))]
    points = [(10, (0.5, 0.25, 1)), (4, (0, 0, 0))]
    markers = [(3, 4, 320, 240), (7, 10, 1, 2), (9, 4, 0, 0), (3, 99, 0, 0), (7, 4, 5, 6)]
    (tmp_path / "p.bin").write_bytes(make_problem(cams, points, markers))
    scene = read_libmv(tmp_path / "p.bin")
    assert list(scene.extras["libmv_image_ids"]) == [7, 3] and list(scene.extras["libmv_track_ids"]) == [10, 4]
    # Markers on image 9 (no camera) and track 99 (no point) are skipped, as Ceres skips them.
    assert list(scene.extras["libmv_dropped_markers"]) == [2, 3]
    assert list(scene.camera_index) == [1, 0, 0] and list(scene.point_index) == [1, 0, 1]
    assert np.array_equal(scene.observations, [[320, 240], [1, 2], [5, 6]])
    np.testing.assert_allclose(Rotation.from_rotvec(scene.rotations[0]).as_matrix(), R, atol=1e-7)
    assert np.array_equal(scene.translations[1], [1, 0, 5])


def _error(tmp_path, data: bytes) -> SbaxInputError:
    path = tmp_path / "bad.bin"
    path.write_bytes(data)
    with pytest.raises(SbaxInputError) as info:
        read_libmv(path)
    exc = info.value
    assert str(path) in str(exc) and exc.offset is not None and f"byte {exc.offset}" in str(exc), str(exc)
    return exc


GOOD = make_problem([(0, np.eye(3), (0, 0, 5))], [(0, (0, 0, 1))], [(0, 0, 320, 240)])


def test_bad_headers(tmp_path):
    assert _error(tmp_path, b"x" + GOOD[1:]).offset == 0
    assert "normalised" in str(_error(tmp_path, GOOD[:1] + b"N" + GOOD[2:]))
    assert _error(tmp_path, GOOD[:1] + b"Q" + GOOD[2:]).offset == 1
    assert _error(tmp_path, b"").offset == 0


def test_truncated(tmp_path):
    for cut in (1, 5, 20, 36, 60, len(GOOD) - 1):
        exc = _error(tmp_path, GOOD[:cut])
        assert "truncated" in str(exc)


def test_trailing_bytes(tmp_path):
    exc = _error(tmp_path, GOOD + b"\0\0\0\0")
    assert exc.offset == len(GOOD) and "unexpected" in str(exc)


def test_counts_disagree_with_the_body(tmp_path):
    huge = GOOD[:34] + struct.pack("<i", 2**31 - 1) + GOOD[38:]
    start = time.perf_counter()
    exc = _error(tmp_path, huge)
    assert time.perf_counter() - start < 1.0 and exc.offset == 34 and str(2**31 - 1) in str(exc)
    assert _error(tmp_path, GOOD[:34] + struct.pack("<i", -1) + GOOD[38:]).offset == 34
    two_markers = GOOD[:-20] + struct.pack("<i", 2) + GOOD[-16:]
    assert _error(tmp_path, two_markers).offset == len(GOOD) - 20


def test_bad_records(tmp_path):
    dup = make_problem([(0, np.eye(3), (0, 0, 5)), (0, np.eye(3), (0, 0, 6))], [(0, (0, 0, 1))], [])
    exc = _error(tmp_path, dup)
    assert "appears twice" in str(exc) and exc.offset == 38 + 52
    skew = make_problem([(0, [[1, 1, 0], [0, 1, 0], [0, 0, 1]], (0, 0, 5))], [(0, (0, 0, 1))], [])
    exc = _error(tmp_path, skew)
    assert "not a rotation" in str(exc) and exc.offset == 38
    nan = make_problem([(0, np.eye(3), (0, 0, 5))], [(0, (0, np.nan, 1))], [])
    assert "non-finite" in str(_error(tmp_path, nan))
    negative = make_problem([(-2, np.eye(3), (0, 0, 5))], [], [])
    assert "negative image" in str(_error(tmp_path, negative))
