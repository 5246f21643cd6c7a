"""BAL ("Bundle Adjustment in the Large", Agarwal et al. 2010) read and write.

Layout: a header ``num_cameras num_points num_observations``; ``num_observations`` lines
``camera point x y``; then 9 numbers per camera (angle-axis, translation, f, k1, k2) and
3 per point, one number per line in the published files (any whitespace is accepted).
Files may be plain, ``.bz2`` or ``.gz``. Parsing runs at C speed on the whole file; a
problem is located (line and token) only once something is found wrong. Writing uses
``%.17g``, so a written file reads back bit for bit.
"""

from __future__ import annotations

import os

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io._text import (
    MAX_BYTES_PER_NUMBER,
    PREFIX_BYTES,
    atomic_write_bytes,
    format_rows,
    line_of_token,
    parse_numbers,
    quiet_floating,
    read_bytes,
    read_numbers,
    to_float,
)
from sbax.io.scene import CameraModel, Scene


@quiet_floating
def read_bal(path: str | os.PathLike) -> Scene:
    """Reads a BAL problem. Raises :class:`SbaxInputError` naming the line on bad input.

    The numbers are parsed chunk by chunk (:func:`~sbax.io._text.read_numbers`: the file's text
    is never whole in memory); where that finds anything wrong, the file is read again whole and
    checked token by token, so that the error names the line."""
    path = str(path)
    counts: list[tuple[int, int, int]] = []
    values = read_numbers(path, lambda head: _expected_numbers(path, head, counts))
    if values is not None:
        m, n, q = counts[0]
        if _first_problem(values, m, n, q) is None:
            return _scene(values, m, n, q)
    data = read_bytes(path, limit=lambda head: _justified_size(path, head))
    values = parse_numbers(data)

    def fail(token: int, message: str):
        line, text = line_of_token(data, token)
        shown = f" (found {text!r})" if text else ""
        raise SbaxInputError(path, message + shown, line=line)

    if values.size < 3:
        if values.size < len(data.split()[:3]):
            fail(values.size, "expected a number in the header 'num_cameras num_points num_observations'")
        raise SbaxInputError(path, "empty or truncated header: expected 'num_cameras num_points num_observations'",
                             line=1)
    header = values[:3]
    if not np.all(np.isfinite(header)) or np.any(header != np.round(header)) or np.any(header < 0):
        fail(int(np.argmax(~np.isfinite(header) | (header != np.round(header)) | (header < 0))),
             "header counts must be non-negative integers")
    m, n, q = (int(v) for v in header)
    expected = 3 + 4 * q + 9 * m + 3 * n
    if values.size < expected:
        # Either parsing stopped at a bad token or the file is short.
        num_tokens = len(data.split()) if values.size < expected else values.size
        if num_tokens > values.size:
            fail(values.size, "expected a number")
        section = _section_of(values.size, m, n, q)
        raise SbaxInputError(
            path,
            f"truncated: header says {m} cameras, {n} points, {q} observations "
            f"({expected} numbers), file has {values.size} numbers (ends inside the {section})",
            line=line_of_token(data, values.size - 1)[0] if values.size else 1,
        )
    if values.size > expected:
        fail(expected, f"unexpected data after the last point: header says {m} cameras, {n} points, {q} observations")
    problem = _first_problem(values, m, n, q)
    if problem is not None:
        fail(*problem)
    data = b""  # checked: the arrays are built without the file's bytes alive
    return _scene(values, m, n, q)


def _first_problem(values: np.ndarray, m: int, n: int, q: int) -> tuple[int, str] | None:
    """(token, what is wrong) of the first bad number among a BAL file's ``values`` (of the right
    count), or None: a number that is not finite, a camera or point index that is not an
    integer or out of range."""
    bad = ~np.isfinite(values)
    if bad.any():
        token = int(np.argmax(bad))
        return token, f"non-finite number in the {_section_of(token, m, n, q)}"
    idx = values[3 : 3 + 4 * q].reshape(q, 4)[:, :2]
    bad_int = idx != np.round(idx)
    if bad_int.any():
        row, col = np.argwhere(bad_int)[0]
        return 3 + 4 * int(row) + int(col), "camera and point indices must be integers"
    for k, (limit, what) in enumerate(((m, "camera"), (n, "point"))):
        out = (idx[:, k] < 0) | (idx[:, k] >= limit)  # in float64, before any cast
        if out.any():
            row = int(np.argmax(out))
            return 3 + 4 * row + k, f"{what} index {idx[row, k]:.17g} out of range [0, {limit})"
    return None


def _scene(values: np.ndarray, m: int, n: int, q: int) -> Scene:
    """The scene of a checked BAL file's numbers. Every array is its own: a view would keep all
    the file's numbers alive (36 MB at 1.1M observations)."""
    obs = values[3 : 3 + 4 * q].reshape(q, 4)
    cams = values[3 + 4 * q : 3 + 4 * q + 9 * m].reshape(m, 9)
    return Scene(
        camera_model=CameraModel.SNAVELY,
        rotations=np.ascontiguousarray(cams[:, 0:3]),
        translations=np.ascontiguousarray(cams[:, 3:6]),
        intrinsics=np.ascontiguousarray(cams[:, 6:9]),
        camera_intrinsics_index=np.arange(m, dtype=np.int64),
        points=values[3 + 4 * q + 9 * m :].reshape(n, 3).copy(),
        observations=np.ascontiguousarray(obs[:, 2:4]),
        camera_index=obs[:, 0].astype(np.int64),
        point_index=obs[:, 1].astype(np.int64),
    )


def _header_counts(path: str, head: bytes) -> tuple[int, int, int] | None:
    """(m, n, q) of the BAL header in a file's first bytes; None when it is not three counts (the
    parser then says what is wrong from the first bytes alone)."""
    tokens = head.split(None, 3)[:3]
    if len(tokens) < 3:
        if len(head) >= PREFIX_BYTES:
            raise SbaxInputError(path,
                                 "no header 'num_cameras num_points num_observations' "
                                 f"in the first {PREFIX_BYTES} bytes")
        return None
    try:
        m, n, q = (to_float(t) for t in tokens)
    except ValueError:
        return None
    if not all(v >= 0 and v == round(v) and v < 2**62 for v in (m, n, q)):
        return None
    return int(m), int(n), int(q)


def _expected_numbers(path: str, head: bytes, counts: list) -> int | None:
    """How many numbers a BAL file with this header holds (its (m, n, q) appended to ``counts``);
    None when the header is not three counts."""
    found = _header_counts(path, head)
    if found is None:
        return None
    counts.append(found)
    m, n, q = found
    return 3 + 4 * q + 9 * m + 3 * n


def _justified_size(path: str, head: bytes) -> int | None:
    """The most bytes a BAL file with this header can hold (:data:`MAX_BYTES_PER_NUMBER` per
    number); None when the header is not three counts."""
    found = _header_counts(path, head)
    if found is None:
        return None
    m, n, q = found
    return MAX_BYTES_PER_NUMBER * (3 + 4 * q + 9 * m + 3 * n) + PREFIX_BYTES


def _section_of(token: int, m: int, n: int, q: int) -> str:
    if token < 3:
        return "header"
    if token < 3 + 4 * q:
        return f"observation block (observation {(token - 3) // 4})"
    if token < 3 + 4 * q + 9 * m:
        return f"camera block (camera {(token - 3 - 4 * q) // 9})"
    return f"point block (point {(token - 3 - 4 * q - 9 * m) // 3})"


def scene_to_bal_cameras(scene: Scene) -> np.ndarray:
    """The ``[m, 9]`` BAL camera array of a Snavely scene."""
    if scene.camera_model != CameraModel.SNAVELY:
        raise ValueError(f"BAL stores SNAVELY cameras, this scene has {scene.camera_model}")
    intr = scene.intrinsics[scene.camera_intrinsics_index]
    return np.concatenate([scene.rotations, scene.translations, intr], axis=1)


def write_bal(path: str | os.PathLike, scene: Scene) -> None:
    """Writes a Snavely scene as BAL with ``%.17g`` (exact round trip), atomically."""
    cams = scene_to_bal_cameras(scene)
    obs_rows = np.empty((scene.num_observations, 4), dtype=np.float64)
    obs_rows[:, 0] = scene.camera_index
    obs_rows[:, 1] = scene.point_index
    obs_rows[:, 2:] = scene.observations

    def payload(f):
        f.write(f"{scene.num_cameras} {scene.num_points} {scene.num_observations}\n".encode())
        format_rows(f, "%d %d %.17g %.17g\n", obs_rows)
        format_rows(f, "%.17g\n", cams.reshape(-1, 1))
        format_rows(f, "%.17g\n", scene.points.reshape(-1, 1))

    atomic_write_bytes(path, payload)
