"""COLMAP sparse models (``cameras``, ``images``, ``points3D``), text and binary.

Text, as COLMAP's ``model_converter`` writes it (``#`` starts a comment line):

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``, one line per camera;
* ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then
  ``POINTS2D[]`` as ``X Y POINT3D_ID`` triples (``-1``: not in a track; the line may be empty);
* ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK[]``, ``IMAGE_ID POINT2D_IDX`` pairs.

Binary, little-endian (COLMAP's ``read_write_model.py``): ``cameras.bin`` is ``u64 n`` then per
camera ``i32 id, i32 model_id, u64 width, u64 height, f64 params[]``; ``images.bin`` is ``u64 n``
then ``i32 id, f64 qvec[4] (w, x, y, z), f64 tvec[3], i32 camera_id, name NUL, u64 num_points2D,
(f64 x, f64 y, i64 point3D_id)[]``; ``points3D.bin`` is ``u64 n`` then ``u64 id, f64 xyz[3],
u8 rgb[3], f64 error, u64 track_length, (i32 image_id, i32 point2D_idx)[]``.

The quaternion and translation map world to camera (``x_cam = R X + t``), the camera looks down
+z and keypoints are pixels from the top-left image corner. A Scene read from COLMAP has one
intrinsics row per COLMAP camera, one pose per image and one observation per track element,
in track order (points3D order, then track order). ``extras`` keeps the rest (ids, names, sizes,
colours, errors, untracked keypoints, the original quaternions), so an unchanged scene writes
back the same model; text is written with ``repr`` floats, so text round trips are exact too.
Supported models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, one model per scene.

This module also holds the vectorised rotation conversions the other readers use.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io._text import atomic_write_bytes, parse_numbers, quiet_floating, read_bytes, to_float, to_int
from sbax.io.scene import NUM_INTRINSICS, CameraModel, Scene

# --------------------------------------------------------------------------------------------
# Rotations (vectorised over leading axes).
# --------------------------------------------------------------------------------------------


def angle_axis_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """Angle-axis ``[..., 3]`` -> unit quaternion ``[..., 4]`` as (w, x, y, z)."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.sqrt(np.sum(aa * aa, axis=-1))
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    k = np.where(small, 0.5 - theta * theta / 48.0, np.sin(0.5 * safe) / safe)
    return np.concatenate([np.cos(0.5 * theta)[..., None], aa * k[..., None]], axis=-1)


def quaternion_to_angle_axis(q: np.ndarray) -> np.ndarray:
    """Quaternion ``[..., 4]`` (w, x, y, z; any non-zero norm) -> angle-axis ``[..., 3]``, angle in [0, π]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.sqrt(np.sum(q * q, axis=-1))[..., None]
    q = np.where((q[..., 0] < 0)[..., None], -q, q)
    w, v = q[..., 0], q[..., 1:]
    s = np.sqrt(np.sum(v * v, axis=-1))
    small = s < 1e-6
    theta = 2.0 * np.arctan2(s, w)
    safe_w = np.where(small, w, 1.0)
    k = np.where(small, 2.0 / safe_w * (1.0 - s * s / (3.0 * safe_w * safe_w)), theta / np.where(small, 1.0, s))
    return v * k[..., None]


def rotation_matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions (w, x, y, z), Shepperd's method
    (stable for every angle; a slightly non-orthonormal input is projected)."""
    R = np.asarray(R, dtype=np.float64)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    choice = np.argmax(np.stack([trace, r00, r11, r22], axis=-1), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cands = []
        w = 0.5 * np.sqrt(np.maximum(1.0 + trace, 0.0))
        cands.append(np.stack([w, (r21 - r12) / (4 * w), (r02 - r20) / (4 * w), (r10 - r01) / (4 * w)], -1))
        x = 0.5 * np.sqrt(np.maximum(1.0 + r00 - r11 - r22, 0.0))
        cands.append(np.stack([(r21 - r12) / (4 * x), x, (r01 + r10) / (4 * x), (r02 + r20) / (4 * x)], -1))
        y = 0.5 * np.sqrt(np.maximum(1.0 - r00 + r11 - r22, 0.0))
        cands.append(np.stack([(r02 - r20) / (4 * y), (r01 + r10) / (4 * y), y, (r12 + r21) / (4 * y)], -1))
        z = 0.5 * np.sqrt(np.maximum(1.0 - r00 - r11 + r22, 0.0))
        cands.append(np.stack([(r10 - r01) / (4 * z), (r02 + r20) / (4 * z), (r12 + r21) / (4 * z), z], -1))
    stacked = np.stack(cands, axis=-2)  # [..., 4 candidates, 4]
    q = np.take_along_axis(stacked, choice[..., None, None], axis=-2)[..., 0, :]
    return q / np.sqrt(np.sum(q * q, axis=-1))[..., None]


def quaternion_to_rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` (w, x, y, z) -> rotation matrices ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.sqrt(np.sum(q * q, axis=-1))[..., None]
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rotation_matrix_to_angle_axis(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> angle-axis ``[..., 3]`` (robust near 0 and π)."""
    return quaternion_to_angle_axis(rotation_matrix_to_quaternion(R))


def angle_axis_to_rotation_matrix(aa: np.ndarray) -> np.ndarray:
    """Angle-axis ``[..., 3]`` -> rotation matrices ``[..., 3, 3]``."""
    return quaternion_to_rotation_matrix(angle_axis_to_quaternion(aa))


def rotation_matrix_error(R: np.ndarray) -> np.ndarray:
    """``max |R Rᵀ − I|`` per matrix, and ``inf`` where ``det R < 0`` or the products overflow
    (huge entries give inf − inf = NaN, which must not pass a ``<= tolerance`` test): a cheap layout check."""
    R = np.asarray(R, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-1, -2))
        det = np.linalg.det(R) if R.size else np.ones(R.shape[:-2])
    return np.where(np.isfinite(err) & (det > 0), err, np.inf)


# --------------------------------------------------------------------------------------------
# Tokens: whole-buffer parsing with numpy; a token is only located on the error path.
# --------------------------------------------------------------------------------------------

_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[[9, 10, 11, 12, 13, 32]] = True
_TOKEN = re.compile(rb"\S+")


def token_starts(data: bytes) -> np.ndarray:
    """Byte offsets where whitespace-separated tokens start."""
    ws = _WHITESPACE[np.frombuffer(data, dtype=np.uint8)]
    start = ~ws
    start[1:] &= ws[:-1]
    return np.flatnonzero(start)


def parse_tokens(data: bytes, starts: np.ndarray | None = None) -> tuple[np.ndarray, int | None]:
    """All tokens as float64, at C speed. Returns ``(values, bad)``: ``bad`` is the index of
    the first token that is not a number (``values`` then holds the tokens before it)."""
    if starts is None:
        starts = token_starts(data)
    try:
        values = parse_numbers(data)
    except ValueError:  # recent NumPy raises where older versions stopped with a warning
        values = None
    if values is not None and values.size == starts.size:
        return values, None
    for k, match in enumerate(_TOKEN.finditer(data)):  # error path only
        try:
            to_float(match.group())
        except ValueError:
            return np.array([to_float(t) for t in data[: match.start()].split()]), k
    return (values if values is not None else np.empty(0)), (values.size if values is not None else 0)


def locate_token(data: bytes, starts: np.ndarray, k: int) -> tuple[int, str]:
    """1-based line of token ``k`` and its text (the last line and ``''`` past the end)."""
    if k >= starts.size:
        return data.count(b"\n") + (0 if data.endswith(b"\n") else 1), ""
    pos = int(starts[k])
    match = _TOKEN.match(data, pos)
    return data.count(b"\n", 0, pos) + 1, match.group().decode("latin-1")[:40] if match else ""


@dataclass
class _Table:
    """Numbers of a text file whose selected lines were blanked; per-line token counts."""

    data: bytes
    values: np.ndarray
    counts: np.ndarray  # tokens per (0-based) line
    first: np.ndarray  # index into values of each line's first token


def _line_bounds(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    nl = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) == 10)
    starts = np.concatenate([[0], nl + 1])
    ends = np.concatenate([nl, [len(data)]])
    return starts, ends


def _numeric_table(path: str, data: bytes, skip_lines: np.ndarray, what: str) -> _Table:
    """Parses every line except ``skip_lines`` (0-based) as numbers."""
    starts, ends = _line_bounds(data)
    buf = np.frombuffer(data, dtype=np.uint8).copy()
    skip_lines = np.asarray(skip_lines, dtype=np.int64)
    if skip_lines.size:  # only the skipped (short) lines' bytes are indexed
        buf[_ragged_index(starts[skip_lines], ends[skip_lines] - starts[skip_lines])] = 32
    blanked = buf.tobytes()
    tok = token_starts(blanked)
    values, bad = parse_tokens(blanked, tok)
    if bad is not None:
        line, text = locate_token(blanked, tok, bad)
        raise SbaxInputError(path, f"expected a number in {what} (found {text!r})", line=line)
    tok_line = np.searchsorted(ends, tok)  # 0-based line of each token
    counts = np.bincount(tok_line, minlength=starts.size)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return _Table(blanked, values, counts, first)


def _ragged_index(starts: np.ndarray, lengths: np.ndarray, stride: int = 1) -> np.ndarray:
    """Concatenation of ``starts[i] + stride * arange(lengths[i])`` without a Python loop."""
    lengths = np.asarray(lengths, dtype=np.int64)
    total = int(lengths.sum())
    before = np.cumsum(lengths) - lengths
    return np.repeat(np.asarray(starts, dtype=np.int64) - stride * before, lengths) + stride * np.arange(total)


def write_ragged(f, head_fmt: str, head: np.ndarray, elem_fmt: str, elems: np.ndarray, lengths: np.ndarray,
                 chunk: int = 1 << 18) -> None:
    """Writes one line per row: ``head_fmt`` with ``head[i]`` then ``lengths[i]`` times
    ``elem_fmt`` with consecutive rows of ``elems``. Formatting runs in C, a chunk at a time;
    integer columns are formatted with ``%d`` from exact float64 values."""
    head = np.asarray(head, dtype=np.float64)
    elems = np.asarray(elems, dtype=np.float64).reshape(-1, elem_fmt.count("%") or 1)
    lengths = np.asarray(lengths, dtype=np.int64)
    n, h = head.shape
    e = elems.shape[1]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    i = 0
    while i < n:
        j = int(np.searchsorted(offsets, offsets[i] + chunk, side="right")) - 1
        j = min(max(j, i + 1), n, i + chunk)
        L = lengths[i:j]
        fmt = "".join([head_fmt + elem_fmt * length + "\n" for length in L.tolist()])
        sizes = h + e * L
        row_start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        flat = np.empty(int(sizes.sum()), dtype=np.float64)
        flat[(row_start[:, None] + np.arange(h)).ravel()] = head[i:j].ravel()
        pos = _ragged_index(row_start + h, L, e)
        flat[(pos[:, None] + np.arange(e)).ravel()] = elems[offsets[i] : offsets[j]].ravel()
        f.write((fmt % tuple(flat.tolist())).encode("ascii"))
        i = j


# --------------------------------------------------------------------------------------------
# The model as read from disk, before it becomes a Scene.
# --------------------------------------------------------------------------------------------

_MODEL_IDS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
_MODEL_NAMES = {name: (mid, k) for mid, (name, k) in _MODEL_IDS.items()}
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
_MAX_EXACT = 2**53  # integers read through float64 (text) must stay exact


def _unsupported(name: str) -> str:
    return f"camera model {name} is not supported (supported: {', '.join(SUPPORTED_MODELS)})"


@dataclass
class _Part:
    """One of the three files, with where each record is (line or byte offset) for errors."""

    path: str
    where: np.ndarray
    binary: bool

    def error(self, i: int, message: str) -> SbaxInputError:
        w = int(self.where[i])
        return SbaxInputError(self.path, message, offset=w) if self.binary else SbaxInputError(self.path, message, line=w)


@dataclass
class _Cameras(_Part):
    ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    models: list[str] = field(default_factory=list)
    widths: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    heights: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    params: list[np.ndarray] = field(default_factory=list)


@dataclass
class _Images(_Part):
    ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    qvecs: np.ndarray = field(default_factory=lambda: np.empty((0, 4)))
    tvecs: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    camera_ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    names: list[str] = field(default_factory=list)
    xy: np.ndarray = field(default_factory=lambda: np.empty((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    points_where: np.ndarray | None = None  # text: line of each image's POINTS2D line


@dataclass
class _Points(_Part):
    ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    xyz: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    rgb: np.ndarray = field(default_factory=lambda: np.empty((0, 3), np.uint8))
    errors: np.ndarray = field(default_factory=lambda: np.empty(0))
    lengths: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    image_ids: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    point2d_idx: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))


# --------------------------------------------------------------------------------------------
# Text readers.
# --------------------------------------------------------------------------------------------


def _header_count(path: str, lines: list[bytes], label: bytes, found: int, what: str) -> None:
    """Checks COLMAP's ``# Number of X: N`` comment, when present, against the records found."""
    pattern = re.compile(rb"^\s*#\s*Number of " + label + rb"\s*:\s*(\d+)")
    for k, line in enumerate(lines):
        if not line.lstrip().startswith(b"#"):
            if line.strip():
                return
            continue
        m = pattern.match(line)
        if m and int(m.group(1)) != found:
            raise SbaxInputError(path, f"the header says {int(m.group(1))} {what} but the file has {found} "
                                       "(truncated or edited?)", line=k + 1)


def _to_int(path: str, token: bytes, line: int, what: str, low: int, high: int) -> int:
    """``int(token)``, which must lie in [low, high)."""
    try:
        value = to_int(token)
    except ValueError:
        raise SbaxInputError(path, f"{what} must be an integer (found {token.decode('latin-1')[:40]!r})", line=line) from None
    if not low <= value < high:
        raise SbaxInputError(path, f"{what} {value} is out of range [{low}, {high})", line=line)
    return value


def _to_float(path: str, token: bytes, line: int, what: str) -> float:
    try:
        return to_float(token)
    except ValueError:
        raise SbaxInputError(path, f"{what} must be a number (found {token.decode('latin-1')[:40]!r})", line=line) from None


def _read_cameras_text(path: str) -> _Cameras:
    data = read_bytes(path)
    lines = data.split(b"\n")
    out = _Cameras(path, np.empty(0, np.int64), binary=False)
    where, ids, widths, heights = [], [], [], []
    for k, raw in enumerate(lines):  # one line per camera: a loop over cameras
        line = raw.strip()
        if not line or line.startswith(b"#"):
            continue
        parts = line.split()
        n = k + 1
        if len(parts) < 4:
            raise SbaxInputError(path, "expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]'", line=n)
        name = parts[1].decode("latin-1")
        if name not in _MODEL_NAMES:
            raise SbaxInputError(path, f"unknown camera model {name!r}", line=n)
        if name not in SUPPORTED_MODELS:
            raise SbaxInputError(path, _unsupported(name), line=n)
        expected = _MODEL_NAMES[name][1]
        if len(parts) - 4 != expected:
            raise SbaxInputError(path, f"camera model {name} has {expected} parameters, found {len(parts) - 4}", line=n)
        ids.append(_to_int(path, parts[0], n, "CAMERA_ID", -(2**31), 2**31))
        widths.append(_to_int(path, parts[2], n, "WIDTH", 0, 2**31))
        heights.append(_to_int(path, parts[3], n, "HEIGHT", 0, 2**31))
        params = np.array([_to_float(path, p, n, "a camera parameter") for p in parts[4:]])
        if not np.all(np.isfinite(params)):
            raise SbaxInputError(path, "non-finite camera parameter", line=n)
        out.models.append(name)
        out.params.append(params)
        where.append(n)
    _header_count(path, lines, rb"cameras", len(ids), "cameras")
    out.where = np.array(where, dtype=np.int64)
    out.ids = np.array(ids, dtype=np.int64)
    out.widths = np.array(widths, dtype=np.int64)
    out.heights = np.array(heights, dtype=np.int64)
    return out


def _read_images_text(path: str) -> _Images:
    data = read_bytes(path)
    lines = data.split(b"\n")
    out = _Images(path, np.empty(0, np.int64), binary=False)
    image_lines: list[int] = []
    points_lines: list[int] = []
    header_tokens: list[bytes] = []
    k = 0
    while k < len(lines):  # two lines per image: a loop over images, not keypoints
        line = lines[k].strip()
        if not line or line.startswith(b"#"):
            k += 1
            continue
        parts = line.split(None, 9)
        if len(parts) < 10:
            raise SbaxInputError(path, "expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'", line=k + 1)
        if k + 1 >= len(lines):
            raise SbaxInputError(path, "truncated: the image line has no POINTS2D line after it", line=k + 1)
        header_tokens.append(b" ".join(parts[:9]))
        out.names.append(parts[9].decode("utf-8", "surrogateescape"))
        image_lines.append(k)
        points_lines.append(k + 1)
        k += 2
    m = len(image_lines)
    _header_count(path, lines, rb"images", m, "images")
    image_line_no = np.array(image_lines, dtype=np.int64) + 1
    out.where = image_line_no
    out.points_where = image_line_no + 1
    # Image headers: 9 numbers each, parsed together.
    blob = b"\n".join(header_tokens)
    head, bad = parse_tokens(blob)
    if bad is not None:
        row = bad // 9
        raise SbaxInputError(path, f"expected a number in the image line (found {blob.split()[bad].decode('latin-1')[:40]!r})",
                             line=int(image_line_no[row]))
    head = head.reshape(m, 9)
    for col, what in ((0, "IMAGE_ID"), (8, "CAMERA_ID")):
        bad_int = (head[:, col] != np.round(head[:, col])) | (np.abs(head[:, col]) >= 2**31)
        if bad_int.any():
            raise out.error(int(np.argmax(bad_int)), f"{what} must be a 32-bit integer")
    out.ids = head[:, 0].astype(np.int64)
    out.qvecs = np.ascontiguousarray(head[:, 1:5])
    out.tvecs = np.ascontiguousarray(head[:, 5:8])
    out.camera_ids = head[:, 8].astype(np.int64)
    # Keypoints: every line but the image lines and the comment lines parses as numbers.
    skip = np.ones(len(lines), dtype=bool)
    skip[points_lines] = False
    table = _numeric_table(path, data, np.flatnonzero(skip), "a POINTS2D line")
    counts = table.counts[points_lines] if m else np.empty(0, np.int64)
    bad_len = counts % 3 != 0
    if bad_len.any():
        i = int(np.argmax(bad_len))
        raise SbaxInputError(path, f"POINTS2D must be (X, Y, POINT3D_ID) triples, found {counts[i]} numbers",
                             line=int(out.points_where[i]))
    triples = table.values.reshape(-1, 3)
    out.offsets = np.concatenate([[0], np.cumsum(counts // 3)]).astype(np.int64)
    image_of_kp = np.repeat(np.arange(m), counts // 3)
    bad_id = (triples[:, 2] != np.round(triples[:, 2])) | (triples[:, 2] < -1) | (triples[:, 2] >= _MAX_EXACT)
    bad_xy = ~np.all(np.isfinite(triples[:, :2]), axis=1)
    for mask, message in ((bad_id, "POINT3D_ID must be an integer >= -1"), (bad_xy, "non-finite keypoint coordinate")):
        if mask.any():
            j = int(np.argmax(mask))
            i = int(image_of_kp[j])
            raise SbaxInputError(path, f"{message} (keypoint {j - out.offsets[i]})", line=int(out.points_where[i]))
    out.xy = np.ascontiguousarray(triples[:, :2])
    out.point3d_ids = triples[:, 2].astype(np.int64)
    return out


def _comment_lines(data: bytes) -> np.ndarray:
    """Mask of the (0-based) lines whose first token starts with ``#``, found with numpy."""
    _, ends = _line_bounds(data)
    tok = token_starts(data)
    tok_line = np.searchsorted(ends, tok)
    first = np.ones(tok.size, dtype=bool)
    first[1:] = tok_line[1:] != tok_line[:-1]
    comment = np.zeros(ends.size, dtype=bool)
    comment[tok_line[first & (np.frombuffer(data, dtype=np.uint8)[tok] == ord("#"))]] = True
    return comment


def _read_points_text(path: str) -> _Points:
    data = read_bytes(path)
    lines = data.split(b"\n")
    comment = _comment_lines(data)
    table = _numeric_table(path, data, np.flatnonzero(comment), "a points3D line")
    rows = np.flatnonzero(table.counts > 0)
    counts = table.counts[rows]
    n = rows.size
    _header_count(path, lines, rb"points", n, "points")
    out = _Points(path, rows + 1, binary=False)
    bad_len = (counts < 8) | ((counts - 8) % 2 != 0)
    if bad_len.any():
        raise out.error(int(np.argmax(bad_len)),
                        f"expected 'POINT3D_ID X Y Z R G B ERROR' and (IMAGE_ID, POINT2D_IDX) pairs, "
                        f"found {counts[int(np.argmax(bad_len))]} numbers")
    v = table.values
    head = v[table.first[rows][:, None] + np.arange(8)]
    lengths = (counts - 8) // 2
    track = v[_ragged_index(table.first[rows] + 8, lengths, 2)[:, None] + np.arange(2)]
    ids, rgb = head[:, 0], head[:, 4:7]
    checks = [
        ((ids != np.round(ids)) | (ids < 0) | (ids >= _MAX_EXACT), "POINT3D_ID must be a non-negative integer"),
        (~np.all(np.isfinite(head[:, 1:4]), axis=1), "non-finite point coordinate"),
        (np.any((rgb != np.round(rgb)) | (rgb < 0) | (rgb > 255), axis=1), "R G B must be integers in [0, 255]"),
    ]
    point_of_elem = np.repeat(np.arange(n), lengths)
    bad_track = np.any((track != np.round(track)) | (track < 0) | (track >= 2**31), axis=1)
    for mask, message in checks:
        if mask.any():
            raise out.error(int(np.argmax(mask)), message)
    if bad_track.any():
        raise out.error(int(point_of_elem[int(np.argmax(bad_track))]), "IMAGE_ID and POINT2D_IDX must be non-negative 32-bit integers")
    out.ids = ids.astype(np.int64)
    out.xyz = np.ascontiguousarray(head[:, 1:4])
    out.rgb = rgb.astype(np.uint8)
    out.errors = np.ascontiguousarray(head[:, 7])
    out.lengths = lengths.astype(np.int64)
    out.image_ids = track[:, 0].astype(np.int64)
    out.point2d_idx = track[:, 1].astype(np.int64)
    return out


# --------------------------------------------------------------------------------------------
# Binary readers.
# --------------------------------------------------------------------------------------------


class _Bin:
    """Bounds-checked little-endian reads; errors carry the byte offset."""

    def __init__(self, path: str):
        self.path = path
        self.buf = read_bytes(path)
        self.size = len(self.buf)

    def need(self, offset: int, nbytes: int, what: str) -> None:
        if offset + nbytes > self.size:
            raise SbaxInputError(self.path, f"truncated: {what} needs {nbytes} bytes, {self.size - offset} left", offset=offset)

    def unpack(self, fmt: str, offset: int, what: str) -> tuple:
        self.need(offset, struct.calcsize(fmt), what)
        return struct.unpack_from(fmt, self.buf, offset)

    def count(self, min_record: int, what: str) -> int:
        (n,) = self.unpack("<Q", 0, f"the number of {what}")
        if n > (self.size - 8) // min_record:
            raise SbaxInputError(self.path, f"the header says {n} {what}, but {self.size - 8} bytes hold at most "
                                            f"{(self.size - 8) // min_record} (truncated or corrupt)", offset=0)
        return int(n)

    def end(self, offset: int, what: str) -> None:
        if offset != self.size:
            raise SbaxInputError(self.path, f"{self.size - offset} unexpected bytes after the last {what}", offset=offset)


def _read_cameras_bin(path: str) -> _Cameras:
    b = _Bin(path)
    n = b.count(24 + 3 * 8, "cameras")
    out = _Cameras(path, np.empty(n, np.int64), binary=True)
    ids, widths, heights = [], [], []
    off = 8
    for i in range(n):  # a loop over cameras
        out.where[i] = off
        cid, model_id, w, h = b.unpack("<iiQQ", off, f"camera {i}")
        for value, what, at in ((w, "width", off + 8), (h, "height", off + 16)):
            if value >= 2**31:
                raise SbaxInputError(path, f"camera {i}: {what} {value} is out of range [0, 2^31)", offset=at)
        if model_id not in _MODEL_IDS:
            raise SbaxInputError(path, f"unknown camera model id {model_id}", offset=off + 4)
        name, k = _MODEL_IDS[model_id]
        if name not in SUPPORTED_MODELS:
            raise SbaxInputError(path, _unsupported(name), offset=off + 4)
        b.need(off + 24, 8 * k, f"the parameters of camera {i}")
        params = np.frombuffer(b.buf, dtype="<f8", count=k, offset=off + 24).astype(np.float64)
        if not np.all(np.isfinite(params)):
            raise SbaxInputError(path, "non-finite camera parameter", offset=off + 24)
        ids.append(cid)
        widths.append(w)
        heights.append(h)
        out.models.append(name)
        out.params.append(params)
        off += 24 + 8 * k
    b.end(off, "camera")
    out.ids = np.array(ids, dtype=np.int64)
    out.widths = np.array(widths, dtype=np.int64)
    out.heights = np.array(heights, dtype=np.int64)
    return out


_KEYPOINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])


def _read_images_bin(path: str) -> _Images:
    b = _Bin(path)
    n = b.count(64 + 1 + 8, "images")
    out = _Images(path, np.empty(n, np.int64), binary=True)
    heads, kps, counts = [], [], []
    off = 8
    for i in range(n):  # a loop over images; keypoints are read as one array per image
        out.where[i] = off
        heads.append(b.unpack("<i4d3di", off, f"image {i}"))
        end = b.buf.find(b"\0", off + 64)
        if end < 0:
            raise SbaxInputError(path, f"truncated: the name of image {i} has no terminating NUL", offset=off + 64)
        out.names.append(b.buf[off + 64 : end].decode("utf-8", "surrogateescape"))
        (k,) = b.unpack("<Q", end + 1, f"the number of keypoints of image {i}")
        start = end + 9
        if k > (b.size - start) // 24:
            raise SbaxInputError(path, f"truncated: image {i} says {k} keypoints (24 bytes each), "
                                       f"{b.size - start} bytes left", offset=end + 1)
        kps.append(np.frombuffer(b.buf, dtype=_KEYPOINT, count=k, offset=start))
        counts.append(k)
        off = start + 24 * k
    b.end(off, "image")
    head = np.array(heads, dtype=np.float64).reshape(n, 9)
    out.ids = np.array([h[0] for h in heads], dtype=np.int64)
    out.camera_ids = np.array([h[8] for h in heads], dtype=np.int64)
    out.qvecs = np.ascontiguousarray(head[:, 1:5])
    out.tvecs = np.ascontiguousarray(head[:, 5:8])
    kp = np.concatenate(kps) if kps else np.empty(0, dtype=_KEYPOINT)
    out.xy = np.stack([kp["x"], kp["y"]], axis=1).astype(np.float64)
    out.point3d_ids = kp["id"].astype(np.int64)
    out.offsets = np.concatenate([[0], np.cumsum(np.array(counts, dtype=np.int64))]).astype(np.int64)
    bad_xy = ~np.all(np.isfinite(out.xy), axis=1)
    if bad_xy.any():
        j = int(np.argmax(bad_xy))
        i = int(np.searchsorted(out.offsets, j, side="right") - 1)
        raise out.error(i, f"non-finite keypoint coordinate (keypoint {j - out.offsets[i]})")
    return out


_POINT_HEAD = np.dtype([("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("length", "<u8")])


def _read_points_bin(path: str) -> _Points:
    b = _Bin(path)
    n = b.count(_POINT_HEAD.itemsize, "points")
    starts = np.empty(n, dtype=np.int64)
    lengths = np.empty(n, dtype=np.int64)
    buf, size, unpack = b.buf, b.size, struct.unpack_from
    off = 8
    for i in range(n):  # records have variable length: only the offsets are found in Python
        if off + 51 > size:
            raise SbaxInputError(path, f"truncated: point {i} needs 51 bytes, {size - off} left", offset=off)
        (length,) = unpack("<Q", buf, off + 43)
        if length > (size - off - 51) // 8:
            raise SbaxInputError(path, f"truncated: point {i} says a track of {length} (8 bytes each), "
                                       f"{size - off - 51} bytes left", offset=off + 43)
        starts[i] = off
        lengths[i] = length
        off += 51 + 8 * length
    b.end(off, "point")
    raw = np.frombuffer(buf, dtype=np.uint8)
    head = raw[starts[:, None] + np.arange(51)].view(_POINT_HEAD)[:, 0] if n else np.empty(0, _POINT_HEAD)
    elems = _ragged_index(starts + 51, lengths, 8)
    track = raw[elems[:, None] + np.arange(8)].view("<i4").astype(np.int64) if elems.size else np.empty((0, 2), np.int64)
    out = _Points(path, starts, binary=True)
    if np.any(head["id"] >= np.uint64(2**63)):
        raise out.error(int(np.argmax(head["id"] >= np.uint64(2**63))), "POINT3D_ID does not fit in int64")
    out.ids = head["id"].astype(np.int64)
    out.xyz = np.ascontiguousarray(head["xyz"], dtype=np.float64)
    out.rgb = np.ascontiguousarray(head["rgb"], dtype=np.uint8)
    out.errors = head["error"].astype(np.float64)
    out.lengths = lengths
    out.image_ids = np.ascontiguousarray(track[:, 0])
    out.point2d_idx = np.ascontiguousarray(track[:, 1])
    bad = ~np.all(np.isfinite(out.xyz), axis=1)
    if bad.any():
        raise out.error(int(np.argmax(bad)), "non-finite point coordinate")
    return out


# --------------------------------------------------------------------------------------------
# Model -> Scene.
# --------------------------------------------------------------------------------------------


def _lookup(sorted_ids: np.ndarray, order: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense indices of ``query`` ids and a mask of those found."""
    pos = np.searchsorted(sorted_ids, query)
    pos_c = np.minimum(pos, max(sorted_ids.size - 1, 0))
    found = (pos < sorted_ids.size) & (sorted_ids[pos_c] == query) if sorted_ids.size else np.zeros(query.shape, bool)
    return (order[pos_c] if sorted_ids.size else np.zeros(query.shape, np.int64)), found


def _check_unique(part: _Part, ids: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    dup = np.flatnonzero(sorted_ids[1:] == sorted_ids[:-1])
    if dup.size:
        raise part.error(int(order[dup[0] + 1]), f"duplicate {what} {sorted_ids[dup[0]]}")
    return sorted_ids, order


def _assemble(cams: _Cameras, imgs: _Images, pts: _Points, source: str) -> Scene:
    k, m, n = cams.ids.size, imgs.ids.size, pts.ids.size
    if k == 0:
        raise SbaxInputError(cams.path, "no cameras")
    cam_sorted, cam_order = _check_unique(cams, cams.ids, "CAMERA_ID")
    other = [i for i, name in enumerate(cams.models) if name != cams.models[0]]
    if other:
        i = other[0]
        raise cams.error(i, f"camera {cams.ids[i]} uses {cams.models[i]} but camera {cams.ids[0]} uses "
                            f"{cams.models[0]}: a sbax scene has one camera model")
    img_sorted, img_order = _check_unique(imgs, imgs.ids, "IMAGE_ID")
    cam_index, found = _lookup(cam_sorted, cam_order, imgs.camera_ids)
    if not found.all():
        i = int(np.argmin(found))
        raise imgs.error(i, f"image {imgs.ids[i]} uses camera {imgs.camera_ids[i]}, which is not in {Path(cams.path).name}")
    norms = np.linalg.norm(imgs.qvecs, axis=1)
    bad = ~(np.isfinite(norms) & (norms > 0)) | ~np.all(np.isfinite(imgs.tvecs), axis=1)
    if bad.any():
        raise imgs.error(int(np.argmax(bad)), "the quaternion must be finite and non-zero and the translation finite")
    _check_unique(pts, pts.ids, "POINT3D_ID")
    # Tracks -> observations.
    point_of_elem = np.repeat(np.arange(n), pts.lengths)
    img_index, found = _lookup(img_sorted, img_order, pts.image_ids)
    if not found.all():
        e = int(np.argmin(found))
        raise pts.error(int(point_of_elem[e]), f"point {pts.ids[point_of_elem[e]]} is seen in image {pts.image_ids[e]}, "
                                               f"which is not in {Path(imgs.path).name}")
    num_kp = np.diff(imgs.offsets)
    out_of_range = (pts.point2d_idx < 0) | (pts.point2d_idx >= num_kp[img_index])
    if out_of_range.any():
        e = int(np.argmax(out_of_range))
        raise pts.error(int(point_of_elem[e]), f"point {pts.ids[point_of_elem[e]]}: POINT2D_IDX {pts.point2d_idx[e]} is out of "
                                               f"range for image {pts.image_ids[e]}, which has {num_kp[img_index[e]]} keypoints")
    g = imgs.offsets[img_index] + pts.point2d_idx
    mismatch = imgs.point3d_ids[g] != pts.ids[point_of_elem]
    if mismatch.any():
        e = int(np.argmax(mismatch))
        raise pts.error(int(point_of_elem[e]), f"point {pts.ids[point_of_elem[e]]} lists keypoint {pts.point2d_idx[e]} of image "
                                               f"{pts.image_ids[e]}, but that keypoint says POINT3D_ID {imgs.point3d_ids[g[e]]}")
    uses = np.bincount(g, minlength=imgs.point3d_ids.size)
    if np.any(uses > 1):
        e = int(np.argmax(uses[g] > 1))
        raise pts.error(int(point_of_elem[e]), f"keypoint {pts.point2d_idx[e]} of image {pts.image_ids[e]} appears twice in tracks")
    orphan = (imgs.point3d_ids != -1) & (uses == 0)
    if orphan.any():
        j = int(np.argmax(orphan))
        i = int(np.searchsorted(imgs.offsets, j, side="right") - 1)
        where = imgs.points_where if imgs.points_where is not None else imgs.where
        message = (f"image {imgs.ids[i]} keypoint {j - imgs.offsets[i]} says POINT3D_ID {imgs.point3d_ids[j]}, "
                   f"but no track in {Path(pts.path).name} lists it")
        raise SbaxInputError(imgs.path, message, offset=int(where[i])) if imgs.binary else SbaxInputError(imgs.path, message, line=int(where[i]))
    extras = {
        "colmap_source": source,
        "colmap_camera_ids": cams.ids,
        "colmap_widths": cams.widths,
        "colmap_heights": cams.heights,
        "colmap_image_ids": imgs.ids,
        "colmap_image_names": list(imgs.names),
        "colmap_qvecs": imgs.qvecs,
        "colmap_points2d_xy": imgs.xy,
        "colmap_points2d_point3d_ids": imgs.point3d_ids,
        "colmap_points2d_offsets": imgs.offsets,
        "colmap_observation_point2d_index": pts.point2d_idx,
        "colmap_point_ids": pts.ids,
        "colmap_point_errors": pts.errors,
        "point_colors": pts.rgb,
    }
    return Scene(
        camera_model=CameraModel(cams.models[0]),
        rotations=quaternion_to_angle_axis(imgs.qvecs),
        translations=np.ascontiguousarray(imgs.tvecs, dtype=np.float64),
        intrinsics=np.stack(cams.params).astype(np.float64),
        camera_intrinsics_index=cam_index.astype(np.int64),
        points=np.ascontiguousarray(pts.xyz, dtype=np.float64),
        observations=np.ascontiguousarray(imgs.xy[g]),
        camera_index=img_index.astype(np.int64),
        point_index=point_of_elem.astype(np.int64),
        extras=extras,
    )


@quiet_floating
def read_colmap(folder: str | os.PathLike) -> Scene:
    """Reads a COLMAP sparse model folder: text if ``cameras.txt`` exists, else binary.
    Raises :class:`SbaxInputError` naming the file and line (text) or byte offset (binary)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SbaxInputError(str(folder), "not a directory: expected a COLMAP sparse model folder")
    if (folder / "cameras.txt").exists():
        cams = _read_cameras_text(str(folder / "cameras.txt"))
        imgs = _read_images_text(str(folder / "images.txt"))
        pts = _read_points_text(str(folder / "points3D.txt"))
        return _assemble(cams, imgs, pts, "text")
    if (folder / "cameras.bin").exists():
        cams = _read_cameras_bin(str(folder / "cameras.bin"))
        imgs = _read_images_bin(str(folder / "images.bin"))
        pts = _read_points_bin(str(folder / "points3D.bin"))
        return _assemble(cams, imgs, pts, "binary")
    raise SbaxInputError(str(folder), "no cameras.txt or cameras.bin: not a COLMAP sparse model folder")


# --------------------------------------------------------------------------------------------
# Scene -> model, and the writers.
# --------------------------------------------------------------------------------------------


def _extra(scene: Scene, key: str, length: int):
    """``scene.extras[key]`` when it has ``length`` rows, else None."""
    value = scene.extras.get(key)
    if value is None or len(value) != length:
        return None
    return value


def _principal_point(model: CameraModel, params: np.ndarray) -> np.ndarray:
    cols = [2, 3] if model in (CameraModel.PINHOLE, CameraModel.OPENCV) else [1, 2]
    return params[:, cols]


def _scene_to_model(scene: Scene) -> tuple[_Cameras, _Images, _Points]:
    model = CameraModel(scene.camera_model)
    if model.value not in SUPPORTED_MODELS:
        raise ValueError(f"COLMAP stores {', '.join(SUPPORTED_MODELS)} cameras; this scene has {model.value}")
    k, m, n, q = scene.intrinsics.shape[0], scene.num_cameras, scene.num_points, scene.num_observations
    if scene.intrinsics.shape[1] != NUM_INTRINSICS[model]:
        raise ValueError(f"{model.value} has {NUM_INTRINSICS[model]} intrinsics, the scene has {scene.intrinsics.shape[1]}")
    cams = _Cameras("", np.zeros(k, np.int64), binary=False)
    ids = _extra(scene, "colmap_camera_ids", k)
    cams.ids = np.asarray(ids, dtype=np.int64) if ids is not None else np.arange(1, k + 1, dtype=np.int64)
    cams.models = [model.value] * k
    pp = _principal_point(model, scene.intrinsics)
    w, h = _extra(scene, "colmap_widths", k), _extra(scene, "colmap_heights", k)
    cams.widths = np.asarray(w, np.int64) if w is not None else np.maximum(np.round(2 * pp[:, 0]), 1).astype(np.int64)
    cams.heights = np.asarray(h, np.int64) if h is not None else np.maximum(np.round(2 * pp[:, 1]), 1).astype(np.int64)
    cams.params = list(np.asarray(scene.intrinsics, dtype=np.float64))

    imgs = _Images("", np.zeros(m, np.int64), binary=False)
    ids = _extra(scene, "colmap_image_ids", m)
    imgs.ids = np.asarray(ids, dtype=np.int64) if ids is not None else np.arange(1, m + 1, dtype=np.int64)
    names = _extra(scene, "colmap_image_names", m)
    imgs.names = list(names) if names is not None else [f"image_{i + 1:06d}" for i in range(m)]
    rotations = np.asarray(scene.rotations, dtype=np.float64)
    qvecs = angle_axis_to_quaternion(rotations)
    original = _extra(scene, "colmap_qvecs", m)
    if original is not None:
        original = np.asarray(original, dtype=np.float64)
        unchanged = np.all(quaternion_to_angle_axis(original) == rotations, axis=1)
        qvecs[unchanged] = original[unchanged]  # same bits as read when the pose was not changed
    imgs.qvecs = qvecs
    imgs.tvecs = np.asarray(scene.translations, dtype=np.float64)
    imgs.camera_ids = cams.ids[scene.camera_intrinsics_index]

    pts = _Points("", np.zeros(n, np.int64), binary=False)
    ids = _extra(scene, "colmap_point_ids", n)
    pts.ids = np.asarray(ids, dtype=np.int64) if ids is not None else np.arange(1, n + 1, dtype=np.int64)
    rgb = _extra(scene, "point_colors", n)
    pts.rgb = np.asarray(rgb, dtype=np.uint8) if rgb is not None else np.full((n, 3), 128, np.uint8)
    err = _extra(scene, "colmap_point_errors", n)
    pts.errors = np.asarray(err, dtype=np.float64) if err is not None else np.full(n, -1.0)
    pts.xyz = np.asarray(scene.points, dtype=np.float64)

    cam_idx = np.asarray(scene.camera_index, dtype=np.int64)
    pt_idx = np.asarray(scene.point_index, dtype=np.int64)
    obs = np.asarray(scene.observations, dtype=np.float64)
    # Keypoints: the ones read (untracked ones included) if they still fit the observations.
    offsets = _extra(scene, "colmap_points2d_offsets", m + 1)
    kp_idx = _extra(scene, "colmap_observation_point2d_index", q)
    xy = scene.extras.get("colmap_points2d_xy")
    reuse = offsets is not None and kp_idx is not None and xy is not None and len(xy) == offsets[-1]
    if reuse:
        offsets = np.asarray(offsets, dtype=np.int64)
        kp_idx = np.asarray(kp_idx, dtype=np.int64)
        counts = np.diff(offsets)
        reuse = bool(np.all((kp_idx >= 0) & (kp_idx < counts[cam_idx])))
        g = offsets[cam_idx] + kp_idx
        reuse = reuse and not np.any(np.bincount(g, minlength=len(xy)) > 1)
    if reuse:
        imgs.offsets = offsets
        imgs.xy = np.array(xy, dtype=np.float64)
        imgs.xy[g] = obs
        imgs.point3d_ids = np.full(len(xy), -1, dtype=np.int64)
        imgs.point3d_ids[g] = pts.ids[pt_idx]
    else:  # one keypoint per observation, in observation order within each image
        order = np.argsort(cam_idx, kind="stable")
        counts = np.bincount(cam_idx, minlength=m)
        imgs.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        kp_idx = np.empty(q, dtype=np.int64)
        kp_idx[order] = np.arange(q) - imgs.offsets[cam_idx[order]]
        imgs.xy = obs[order]
        imgs.point3d_ids = pts.ids[pt_idx[order]]
    torder = np.argsort(pt_idx, kind="stable")
    pts.lengths = np.bincount(pt_idx, minlength=n).astype(np.int64)
    pts.image_ids = imgs.ids[cam_idx[torder]]
    pts.point2d_idx = kp_idx[torder]
    return cams, imgs, pts


def _check_int32(values: np.ndarray, what: str) -> None:
    if values.size and (values.min() < -(2**31) or values.max() >= 2**31):
        raise ValueError(f"COLMAP stores {what} as 32-bit integers")


def _text_files(cams: _Cameras, imgs: _Images, pts: _Points) -> list[tuple[str, object]]:
    """The model's files as ``(name, writer)`` pairs; ``writer(binary_file)`` writes one."""
    if pts.ids.size and pts.ids.max() >= _MAX_EXACT:
        raise ValueError("point ids must be below 2**53 to be written as text")

    def cameras(f):
        f.write(b"# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"# Number of cameras: {cams.ids.size}\n".encode())
        for i in range(cams.ids.size):
            params = " ".join(repr(float(p)) for p in cams.params[i])
            f.write(f"{cams.ids[i]} {cams.models[i]} {cams.widths[i]} {cams.heights[i]} {params}\n".encode())

    def images(f):
        m = imgs.ids.size
        mean = float((imgs.point3d_ids != -1).sum() / m) if m else 0.0
        f.write(b"# Image list with two lines of data per image:\n"
                b"#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        f.write(f"# Number of images: {m}, mean observations per image: {mean!r}\n".encode())
        kp = np.column_stack([imgs.xy, imgs.point3d_ids.astype(np.float64)])
        for i in range(m):  # a loop over images; each keypoint line is formatted in C
            head = "%d %r %r %r %r %r %r %r %d " % (imgs.ids[i], *imgs.qvecs[i].tolist(), *imgs.tvecs[i].tolist(), imgs.camera_ids[i])
            f.write(head.encode() + imgs.names[i].encode("utf-8", "surrogateescape") + b"\n")
            rows = kp[imgs.offsets[i] : imgs.offsets[i + 1]]
            f.write((" ".join(["%r %r %d"] * rows.shape[0]) % tuple(rows.ravel().tolist())).encode() + b"\n")

    def points(f):
        n = pts.ids.size
        mean = float(pts.lengths.sum() / n) if n else 0.0
        f.write(b"# 3D point list with one line of data per point:\n"
                b"#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        f.write(f"# Number of points: {n}, mean track length: {mean!r}\n".encode())
        head = np.column_stack([pts.ids, pts.xyz, pts.rgb, pts.errors]).astype(np.float64)
        write_ragged(f, "%d %r %r %r %d %d %d %r", head.reshape(n, 8), " %d %d",
                     np.column_stack([pts.image_ids, pts.point2d_idx]), pts.lengths)

    return [("cameras.txt", cameras), ("images.txt", images), ("points3D.txt", points)]


def _binary_files(cams: _Cameras, imgs: _Images, pts: _Points) -> list[tuple[str, object]]:
    """The model's files as ``(name, writer)`` pairs, as :func:`_text_files`."""
    _check_int32(cams.ids, "camera ids")
    _check_int32(imgs.ids, "image ids")

    def cameras(f):
        f.write(struct.pack("<Q", cams.ids.size))
        for i in range(cams.ids.size):
            f.write(struct.pack("<iiQQ", cams.ids[i], _MODEL_NAMES[cams.models[i]][0], cams.widths[i], cams.heights[i]))
            f.write(np.asarray(cams.params[i], dtype="<f8").tobytes())

    def images(f):
        f.write(struct.pack("<Q", imgs.ids.size))
        kp = np.empty(imgs.point3d_ids.size, dtype=_KEYPOINT)
        kp["x"], kp["y"], kp["id"] = imgs.xy[:, 0], imgs.xy[:, 1], imgs.point3d_ids
        for i in range(imgs.ids.size):
            f.write(struct.pack("<i4d3di", imgs.ids[i], *imgs.qvecs[i].tolist(), *imgs.tvecs[i].tolist(), imgs.camera_ids[i]))
            f.write(imgs.names[i].encode("utf-8", "surrogateescape") + b"\0")
            f.write(struct.pack("<Q", imgs.offsets[i + 1] - imgs.offsets[i]))
            f.write(kp[imgs.offsets[i] : imgs.offsets[i + 1]].tobytes())

    def points(f):
        n = pts.ids.size
        head = np.empty(n, dtype=_POINT_HEAD)
        head["id"], head["xyz"], head["rgb"], head["error"], head["length"] = pts.ids, pts.xyz, pts.rgb, pts.errors, pts.lengths
        sizes = 51 + 8 * pts.lengths
        starts = (8 + np.cumsum(sizes) - sizes).astype(np.int64)
        out = np.empty(8 + int(sizes.sum()), dtype=np.uint8)
        out[:8] = np.frombuffer(struct.pack("<Q", n), dtype=np.uint8)
        out[(starts[:, None] + np.arange(51)).ravel()] = head.view(np.uint8)
        track = np.column_stack([pts.image_ids, pts.point2d_idx]).astype("<i4")
        pos = _ragged_index(starts + 51, pts.lengths, 8)
        out[(pos[:, None] + np.arange(8)).ravel()] = track.view(np.uint8).ravel()
        f.write(out.tobytes())

    return [("cameras.bin", cameras), ("images.bin", images), ("points3D.bin", points)]


def _replace_model(folder: Path, files: list[tuple[str, object]]) -> None:
    """Replaces the model files of the existing ``folder`` all at once, as far as a process can:
    every new file is first written in full into a hidden staging folder inside ``folder`` (the
    same file system), then the old files are kept as hard links (copies where links fail) and
    the new ones renamed over them. A failure before the renames changes nothing; one during
    them (a rename refused) puts the old files back. Only the model's own files are touched:
    whatever else the folder holds stays, and the staging folder is removed on any exit the
    process can catch."""
    staging = Path(tempfile.mkdtemp(prefix=".sbax-model.", suffix=".tmp", dir=folder))
    try:
        for name, writer in files:
            atomic_write_bytes(staging / name, writer)
        old = staging / "old"
        old.mkdir()
        targets = [(name, Path(os.path.realpath(folder / name))) for name, _ in files]  # a link: its target
        kept = set()
        for name, target in targets:
            if os.path.lexists(target):
                try:
                    os.link(target, old / name)
                except OSError:
                    shutil.copy2(target, old / name)
                kept.add(name)
        done = []
        try:
            for name, target in targets:
                os.replace(staging / name, target)
                done.append((name, target))
        except BaseException:
            for name, target in reversed(done):
                if name in kept:
                    os.replace(old / name, target)
                else:
                    os.unlink(target)
            raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def write_colmap(folder: str | os.PathLike, scene: Scene, binary: bool = False) -> None:
    """Writes ``scene`` as a COLMAP sparse model in ``folder`` (created if needed): the scene's
    poses, points and intrinsics, with ids, names and untracked keypoints from ``extras`` when
    they still fit. Never a mix of an old and a new model: a new folder is written as a
    temporary folder beside it and renamed; in an existing folder the model's three files are
    replaced together (:func:`_replace_model`), and its other files are left alone."""
    folder = Path(os.path.realpath(folder))
    cams, imgs, pts = _scene_to_model(scene)
    _check_int32(pts.image_ids, "image ids")
    files = (_binary_files if binary else _text_files)(cams, imgs, pts)
    if folder.is_dir():
        _replace_model(folder, files)
        return
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(staging, 0o777 & ~umask)  # mkdtemp makes 0700; give the folder the usual permissions
        for name, writer in files:
            atomic_write_bytes(staging / name, writer)
        os.rename(staging, folder)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
