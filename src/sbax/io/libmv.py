"""libmv / Blender bundle-adjustment problems (Ceres's ``examples/libmv_bundle_adjuster.cc``).

Binary layout; byte 0 gives the byte order of everything after it (``v`` little, ``V`` big)::

    u8  endianness ('v' | 'V')
    u8  marker space ('P': pixels; 'N', normalised, is not supported)
    f32 intrinsics[8]                  f, cx, cy, k1, k2, k3, p1, p2 (shared by all cameras)
    i32 num_cameras,  then per camera  i32 image, f32 R[9] (column-major), f32 t[3]
    i32 num_points,   then per point   i32 track, f32 X[3]
    i32 num_markers,  then per marker  i32 image, i32 track, f32 x, f32 y

As in Ceres, ``x_cam = R X + t`` with the camera looking down +z, ``(u, v) = x_cam.xy / x_cam.z``,
Brown distortion ``u ρ + 2 p1 u v + p2 (r² + 2u²)``, ``v ρ + 2 p2 u v + p1 (r² + 2v²)`` with
``ρ = 1 + k1 r² + k2 r⁴ + k3 r⁶``, then ``f · + (cx, cy)``; markers are pixels from the top-left
corner. Cameras and points are addressed by image and track numbers (any order, gaps allowed):
they are renumbered densely in file order and the numbers kept in ``extras``. Markers whose
image has no camera or whose track has no point are skipped, as Ceres skips them. Every record
has a fixed size, so the whole file is read with a few ``numpy.frombuffer`` calls; floats
become float64.
"""

from __future__ import annotations

import os

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io._text import quiet_floating, read_bytes
from sbax.io.rotations import rotation_matrix_error, rotation_matrix_to_angle_axis
from sbax.io.scene import CameraModel, Scene

_ROTATION_TOLERANCE = 1e-3  # float32 matrices are orthonormal to about 1e-7


def _dtypes(e: str) -> tuple[np.dtype, np.dtype, np.dtype]:
    camera = np.dtype([("image", e + "i4"), ("R", e + "f4", 9), ("t", e + "f4", 3)])
    point = np.dtype([("track", e + "i4"), ("X", e + "f4", 3)])
    marker = np.dtype([("image", e + "i4"), ("track", e + "i4"), ("x", e + "f4"), ("y", e + "f4")])
    return camera, point, marker


@quiet_floating
def read_libmv(path: str | os.PathLike) -> Scene:
    """Reads a libmv BA problem. Raises :class:`SbaxInputError` naming the byte offset."""
    path = str(path)
    data = read_bytes(path)
    size = len(data)
    if size == 0:
        raise SbaxInputError(path, "empty file", offset=0)
    if data[:1] not in (b"v", b"V"):
        raise SbaxInputError(path,
                             f"the first byte must be 'v' (little-endian) or 'V' (big-endian), found {data[:1]!r}",
                             offset=0)
    e = "<" if data[:1] == b"v" else ">"
    if size < 2:
        raise SbaxInputError(path, "truncated: no marker-space byte", offset=1)
    space = data[1:2]
    if space == b"N":
        raise SbaxInputError(path, "markers in normalised space ('N') are not supported, only pixels ('P')", offset=1)
    if space != b"P":
        raise SbaxInputError(path, f"unknown marker space {space!r}, expected 'P' (pixels)", offset=1)
    camera_t, point_t, marker_t = _dtypes(e)

    def block(offset: int, record: np.dtype, what: str) -> tuple[np.ndarray, int]:
        if offset + 4 > size:
            raise SbaxInputError(path, f"truncated: expected the number of {what}", offset=offset)
        count = int(np.frombuffer(data, dtype=e + "i4", count=1, offset=offset)[0])
        if count < 0:
            raise SbaxInputError(path, f"negative number of {what}: {count}", offset=offset)
        left = size - offset - 4
        if count > left // record.itemsize:
            raise SbaxInputError(path, f"truncated: the file says {count} {what} ({record.itemsize} bytes each), "
                                       f"{left} bytes left", offset=offset)
        return np.frombuffer(data, dtype=record, count=count, offset=offset + 4), offset + 4 + count * record.itemsize

    if size < 34:
        raise SbaxInputError(path, f"truncated: the 8 intrinsics need 32 bytes, {size - 2} left", offset=2)
    intrinsics = np.frombuffer(data, dtype=e + "f4", count=8, offset=2).astype(np.float64)
    cams, off = block(34, camera_t, "cameras")
    cams_at = 38
    pts, off2 = block(off, point_t, "points")
    pts_at = off + 4
    markers, end = block(off2, marker_t, "markers")
    markers_at = off2 + 4
    if end != size:
        raise SbaxInputError(path, f"{size - end} unexpected bytes after the last marker", offset=end)

    def record_error(at: int, record: np.dtype, i: int, message: str) -> SbaxInputError:
        return SbaxInputError(path, message, offset=at + i * record.itemsize)

    if not np.all(np.isfinite(intrinsics)):
        raise SbaxInputError(path, "non-finite intrinsics", offset=2)
    R = cams["R"].astype(np.float64).reshape(-1, 3, 3).transpose(0, 2, 1)  # column-major on disk
    t = cams["t"].astype(np.float64)
    X = pts["X"].astype(np.float64)
    xy = np.stack([markers["x"], markers["y"]], axis=1).astype(np.float64)
    for values, at, record, what in ((R.reshape(-1, 9), cams_at, camera_t, "camera"), (t, cams_at, camera_t, "camera"),
                                     (X, pts_at, point_t, "point"), (xy, markers_at, marker_t, "marker")):
        bad = ~np.all(np.isfinite(values), axis=1)
        if bad.any():
            raise record_error(at, record, int(np.argmax(bad)), f"non-finite value in {what} {int(np.argmax(bad))}")
    err = rotation_matrix_error(R)
    if np.any(err > _ROTATION_TOLERANCE):
        i = int(np.argmax(err > _ROTATION_TOLERANCE))
        raise record_error(cams_at, camera_t, i,
                           f"camera {i}: R is not a rotation matrix (|R Rᵀ - I| = {err[i]:.2g} or det < 0)")
    images = cams["image"].astype(np.int64)
    tracks = pts["track"].astype(np.int64)
    for ids, at, record, what in ((images, cams_at, camera_t, "image"), (tracks, pts_at, point_t, "track")):
        if np.any(ids < 0):
            i = int(np.argmax(ids < 0))
            raise record_error(at, record, i, f"negative {what} number {ids[i]}")
        order = np.argsort(ids, kind="stable")
        dup = np.flatnonzero(ids[order][1:] == ids[order][:-1])
        if dup.size:
            i = int(order[dup[0] + 1])
            raise record_error(at, record, i, f"{what} {ids[i]} appears twice")

    def dense(ids: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if ids.size == 0:
            return np.zeros(query.shape, np.int64), np.zeros(query.shape, bool)
        order = np.argsort(ids)
        pos = np.minimum(np.searchsorted(ids[order], query), ids.size - 1)
        return order[pos], ids[order][pos] == query

    cam_index, cam_ok = dense(images, markers["image"].astype(np.int64))
    pt_index, pt_ok = dense(tracks, markers["track"].astype(np.int64))
    keep = cam_ok & pt_ok
    m = images.size
    return Scene(
        camera_model=CameraModel.LIBMV,
        rotations=rotation_matrix_to_angle_axis(R),
        translations=np.ascontiguousarray(t),
        intrinsics=intrinsics[None, :].copy(),
        camera_intrinsics_index=np.zeros(m, dtype=np.int64),
        points=np.ascontiguousarray(X),
        observations=np.ascontiguousarray(xy[keep]),
        camera_index=cam_index[keep].astype(np.int64),
        point_index=pt_index[keep].astype(np.int64),
        extras={
            "libmv_byte_order": "little" if e == "<" else "big",
            "libmv_marker_space": "P",
            "libmv_image_ids": images,
            "libmv_track_ids": tracks,
            "libmv_rotation_matrices": R,
            "libmv_num_markers_in_file": int(markers.size),
            "libmv_dropped_markers": np.flatnonzero(~keep).astype(np.int64),
        },
    )
