"""Bundler v0.3 ``bundle.out`` read and write (Snavely's Bundler; BAL was converted from it).

Layout (whitespace-separated, one header line)::

    # Bundle file v0.3
    num_cameras num_points
    f k1 k2            \\
    R (3 rows of 3)     > per camera; f == 0 marks a camera that was not registered
    t (3 numbers)      /
    X (3 numbers)      \\
    R G B (0-255)       > per point; key is the keypoint's index in the camera's image
    n  (cam key x y)*n /

The camera is the BAL/Snavely one: ``P = R X + t``, ``p = -P.xy / P.z``, prediction
``f (1 + k1 |p|² + k2 |p|⁴) p``; the observations (centred, y up) are used as they are.
Unregistered cameras and their observations are dropped and the rest renumbered; the file
indices are kept in ``extras["bundler_camera_indices"]``. Points left with no observation
are kept (listed in ``extras["bundler_unobserved_points"]``). Numbers are parsed at C speed;
the walk over the variable-length points is a loop over points, never over observations.
Writing uses ``repr`` floats, so a written file reads back bit for bit.
"""

from __future__ import annotations

import os

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io._text import (
    atomic_write_bytes,
    format_rows,
    locate_token,
    parse_tokens,
    quiet_floating,
    ragged_index,
    read_bytes,
    token_starts,
    write_ragged,
)
from sbax.io.rotations import (
    angle_axis_to_rotation_matrix,
    rotation_matrix_error,
    rotation_matrix_to_angle_axis,
)
from sbax.io.scene import CameraModel, Scene

_HEADER = b"# Bundle file v0.3"
_CAMERA = 15  # f k1 k2, R[9], t[3]
_ROTATION_TOLERANCE = 1e-3  # |R Rᵀ − I|; the files print about 10 significant digits


@quiet_floating
def read_bundler(path: str | os.PathLike) -> Scene:
    """Reads a Bundler ``.out`` file (plain, ``.gz`` or ``.bz2``). Raises
    :class:`SbaxInputError` naming the line on bad input."""
    path = str(path)
    data = read_bytes(path)
    eol = data.find(b"\n")
    first = data[: eol if eol >= 0 else len(data)]
    if not first.strip().startswith(b"# Bundle file"):
        raise SbaxInputError(path, "expected the header line '# Bundle file v0.3'", line=1)
    if first.strip() != _HEADER:
        raise SbaxInputError(path,
                             f"unsupported Bundler version {first.strip()[14:].decode('latin-1')!r}, expected v0.3",
                             line=1)
    body = b" " * len(first) + data[len(first) :]  # same lines and offsets, header blanked
    starts = token_starts(body)
    values, bad = parse_tokens(body, starts)

    def fail(token: int, message: str):
        line, text = locate_token(body, starts, token)
        raise SbaxInputError(path, message + (f" (found {text!r})" if text else ""), line=line)

    if bad is not None:
        fail(bad, "expected a number")
    size = values.size
    if size < 2:
        raise SbaxInputError(path, "truncated: expected 'num_cameras num_points' after the header", line=2)
    header = values[:2]
    bad_header = ~np.isfinite(header) | (header != np.round(header)) | (header < 0)
    if bad_header.any():
        fail(int(np.argmax(bad_header)), "counts must be non-negative integers")
    m, n = int(header[0]), int(header[1])
    if 2 + _CAMERA * m + 7 * n > size:
        where = "camera" if 2 + _CAMERA * m > size else "point"
        raise SbaxInputError(path,
                             f"truncated: the header says {m} cameras and {n} points, the file ends in the {where} "
                                   f"block after {size} numbers", line=locate_token(body, starts, size - 1)[0])
    # Points have variable length: find where each starts, from the line layout when the file
    # has Bundler's (X, RGB and track on three lines each), else with a loop over points.
    found = _points_by_lines(body, starts, values, 2 + _CAMERA * m, n)
    offs, lens = found if found is not None else _points_by_walk(path, body, starts, values, m, n, fail)

    nonfinite = ~np.isfinite(values)
    if nonfinite.any():
        fail(int(np.argmax(nonfinite)), "non-finite number")
    cams = values[2 : 2 + _CAMERA * m].reshape(m, _CAMERA)
    registered = cams[:, 0] != 0
    R = cams[:, 3:12].reshape(m, 3, 3)
    err = rotation_matrix_error(R[registered])
    if np.any(err > _ROTATION_TOLERANCE):
        c = int(np.flatnonzero(registered)[np.argmax(err > _ROTATION_TOLERANCE)])
        fail(2 + _CAMERA * c + 3, f"camera {c}: R is not a rotation matrix (|R Rᵀ - I| = {err.max():.2g} or det < 0)")

    X = values[offs[:, None] + np.arange(3)]
    rgb = values[offs[:, None] + np.arange(3, 6)]
    bad_rgb = np.any((rgb != np.round(rgb)) | (rgb < 0) | (rgb > 255), axis=1)
    if bad_rgb.any():
        fail(int(offs[np.argmax(bad_rgb)]) + 3, "R G B must be integers in [0, 255]")
    elem = ragged_index(offs + 7, lens, 4)
    track = values[elem[:, None] + np.arange(4)]
    cam, key = track[:, 0], track[:, 1]
    bad_cam = (cam != np.round(cam)) | (cam < 0) | (cam >= m)
    if bad_cam.any():
        e = int(np.argmax(bad_cam))
        fail(int(elem[e]), f"camera index {cam[e]:g} out of range [0, {m})")
    bad_key = (key != np.round(key)) | (key < 0) | (key >= 2**31)
    if bad_key.any():
        fail(int(elem[np.argmax(bad_key)]) + 1, "the keypoint index must be an integer in [0, 2^31)")
    cam = cam.astype(np.int64)
    keep = registered[cam]
    renumber = np.cumsum(registered) - 1
    point_index = np.repeat(np.arange(n, dtype=np.int64), lens)[keep]
    observed = np.bincount(point_index, minlength=n)
    return Scene(
        camera_model=CameraModel.SNAVELY,
        rotations=rotation_matrix_to_angle_axis(R[registered]),
        translations=np.ascontiguousarray(cams[registered, 12:15]),
        intrinsics=np.ascontiguousarray(cams[registered, 0:3]),
        camera_intrinsics_index=np.arange(int(registered.sum()), dtype=np.int64),
        points=np.ascontiguousarray(X),
        observations=np.ascontiguousarray(track[keep, 2:4]),
        camera_index=renumber[cam[keep]].astype(np.int64),
        point_index=point_index,
        extras={
            "bundler_num_cameras_in_file": m,
            "bundler_camera_indices": np.flatnonzero(registered).astype(np.int64),
            "bundler_rotation_matrices": np.ascontiguousarray(R[registered]),
            "bundler_keypoint_index": key[keep].astype(np.int64),
            "bundler_dropped_observations": int((~keep).sum()),
            "bundler_unobserved_points": np.flatnonzero(observed == 0).astype(np.int64),
            "point_colors": rgb.astype(np.uint8),
        },
    )


def _points_by_walk(path, body, starts, values, m: int, n: int, fail) -> tuple[np.ndarray, np.ndarray]:
    """Point offsets and track lengths by walking the counts: a loop over points."""
    size = values.size
    offs = np.empty(n, dtype=np.int64)
    lens = np.empty(n, dtype=np.int64)
    off = 2 + _CAMERA * m
    for i in range(n):
        if off + 7 > size:
            raise SbaxInputError(path, f"truncated: the header says {n} points, the file ends inside point {i}",
                                 line=locate_token(body, starts, size - 1)[0])
        count = values[off + 6]
        if not (np.isfinite(count) and count >= 0 and count == int(count)):
            fail(off + 6, f"the number of observations of point {i} must be a non-negative integer")
        count = int(count)
        if off + 7 + 4 * count > size:  # before the count is stored: it may not even fit in int64
            raise SbaxInputError(path, f"truncated: point {i} says {count} observations, the file ends inside them",
                                 line=locate_token(body, starts, size - 1)[0])
        offs[i] = off
        lens[i] = count
        off += 7 + 4 * count
    if off < size:
        fail(off, f"unexpected data after the last point: the header says {m} cameras and {n} points")
    return offs, lens


def _points_by_lines(body: bytes, starts: np.ndarray, values: np.ndarray, first: int, n: int):
    """Point offsets and track lengths when every point is ``X`` / ``RGB`` / ``n (cam key x y)*n``
    on three lines of their own (as Bundler writes them), else None."""
    if n == 0 or first >= starts.size:
        return None
    nl = np.flatnonzero(np.frombuffer(body, dtype=np.uint8) == 10)
    tok_line = np.searchsorted(nl, starts[first:])  # line of each token of the point block
    new_line = np.ones(tok_line.size, dtype=bool)
    new_line[1:] = tok_line[1:] != tok_line[:-1]
    if first > 0 and np.searchsorted(nl, starts[first - 1]) == tok_line[0]:
        return None  # the point block does not start a line
    line_first = np.flatnonzero(new_line)  # token (relative to first) that starts each line
    if line_first.size != 3 * n:
        return None
    counts = np.diff(np.append(line_first, tok_line.size))
    track_first = first + line_first[2::3]
    lens = values[track_first]
    ok = (np.all(counts[0::3] == 3) and np.all(counts[1::3] == 3) and np.all(np.isfinite(lens))
          and np.all((lens >= 0) & (lens == np.round(lens))) and np.array_equal(counts[2::3], 1 + 4 * lens))
    if not ok:
        return None
    return (first + line_first[0::3]).astype(np.int64), lens.astype(np.int64)


def write_bundler(path: str | os.PathLike, scene: Scene) -> None:
    """Writes a SNAVELY scene as Bundler v0.3, atomically. Unregistered cameras recorded in
    ``extras`` are written back as zeros at their original indices (their observations, dropped
    on reading, are not); an unchanged rotation is written as the matrix that was read."""
    if scene.camera_model != CameraModel.SNAVELY:
        raise ValueError(f"Bundler stores SNAVELY cameras, this scene has {scene.camera_model}")
    m, n, q = scene.num_cameras, scene.num_points, scene.num_observations
    rotations = np.asarray(scene.rotations, dtype=np.float64)
    R = angle_axis_to_rotation_matrix(rotations)
    original = scene.extras.get("bundler_rotation_matrices")
    if original is not None and np.shape(original) == (m, 3, 3):
        unchanged = np.all(rotation_matrix_to_angle_axis(original) == rotations, axis=1)
        R[unchanged] = np.asarray(original)[unchanged]
    file_index = scene.extras.get("bundler_camera_indices")
    m_file = scene.extras.get("bundler_num_cameras_in_file", m)
    if file_index is None or len(file_index) != m or (m and int(np.max(file_index)) >= m_file):
        file_index, m_file = np.arange(m), m
    file_index = np.asarray(file_index, dtype=np.int64)
    cams = np.zeros((int(m_file), 15))
    cams[file_index, 0:3] = scene.intrinsics[scene.camera_intrinsics_index]
    cams[file_index, 3:12] = R.reshape(m, 9)
    cams[file_index, 12:15] = scene.translations

    cam_idx = np.asarray(scene.camera_index, dtype=np.int64)
    pt_idx = np.asarray(scene.point_index, dtype=np.int64)
    keys = scene.extras.get("bundler_keypoint_index")
    if keys is None or len(keys) != q:  # number the keypoints of each camera in order
        order = np.argsort(cam_idx, kind="stable")
        first = np.concatenate([[0], np.cumsum(np.bincount(cam_idx, minlength=m))])
        keys = np.empty(q, dtype=np.int64)
        keys[order] = np.arange(q) - first[cam_idx[order]]
    colors = scene.extras.get("point_colors")
    if colors is None or np.shape(colors) != (n, 3):
        colors = np.full((n, 3), 128, dtype=np.uint8)
    torder = np.argsort(pt_idx, kind="stable")
    lengths = np.bincount(pt_idx, minlength=n)
    head = np.column_stack([scene.points, colors, lengths]).astype(np.float64).reshape(n, 7)
    elems = np.column_stack([file_index[cam_idx[torder]], np.asarray(keys)[torder], scene.observations[torder]])

    def payload(f):
        f.write(_HEADER + f"\n{int(m_file)} {n}\n".encode())
        format_rows(f, "%r %r %r\n" * 5, cams)
        write_ragged(f, "%r %r %r\n%d %d %d\n%d", head, " %d %d %r %r", elems, lengths)

    atomic_write_bytes(path, payload)
