"""COLMAP sparse models (``cameras``, ``images``, ``points3D``, and COLMAP ≥ 3.12's ``rigs`` and
``frames``), text and binary.

Text, as COLMAP's ``model_converter`` writes it (``#`` starts a comment line):

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``, one line per camera;
* ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then
  ``POINTS2D[]`` as ``X Y POINT3D_ID`` triples (``-1``: not in a track; the line may be empty);
* ``points3D.txt``: ``POINT3D_ID X Y Z R G B ERROR TRACK[]``, ``IMAGE_ID POINT2D_IDX`` pairs;
* ``rigs.txt``: ``RIG_ID NUM_SENSORS`` then, when ``NUM_SENSORS > 0``, ``REF_SENSOR_TYPE
  REF_SENSOR_ID`` and ``NUM_SENSORS - 1`` times ``SENSOR_TYPE SENSOR_ID HAS_POSE`` followed, when
  ``HAS_POSE`` is 1, by ``sensor_from_rig`` as ``QW QX QY QZ TX TY TZ``; a sensor type is
  ``CAMERA``, ``IMU`` or ``INVALID``, and a camera sensor's id is a ``CAMERA_ID``;
* ``frames.txt``: ``FRAME_ID RIG_ID`` then ``rig_from_world`` as ``QW QX QY QZ TX TY TZ``, then
  ``NUM_DATA_IDS`` and that many ``SENSOR_TYPE SENSOR_ID DATA_ID`` triples (a camera's data id
  is an ``IMAGE_ID``).

Binary, little-endian (COLMAP's ``read_write_model.py``, ``reconstruction_io_binary.cc``):
``cameras.bin`` is ``u64 n`` then per camera ``i32 id, i32 model_id, u64 width, u64 height,
f64 params[]``; ``images.bin`` is ``u64 n`` then ``i32 id, f64 qvec[4] (w, x, y, z), f64 tvec[3],
i32 camera_id, name NUL, u64 num_points2D, (f64 x, f64 y, i64 point3D_id)[]``; ``points3D.bin`` is
``u64 n`` then ``u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 track_length, (i32 image_id,
i32 point2D_idx)[]``; ``rigs.bin`` is ``u64 n`` then ``u32 rig_id, u32 num_sensors``, when
``num_sensors > 0`` ``i32 ref_type, u32 ref_id``, and ``num_sensors - 1`` times ``i32 type,
u32 id, u8 has_pose[, f64 qvec[4], f64 tvec[3]]`` (type: -1 INVALID, 0 CAMERA, 1 IMU);
``frames.bin`` is ``u64 n`` then ``u32 frame_id, u32 rig_id, f64 qvec[4], f64 tvec[3],
u32 num_data_ids, (i32 type, u32 sensor_id, u64 data_id)[]``.

The quaternion and translation map world to camera (``x_cam = R X + t``), the camera looks down
+z and keypoints are pixels from the top-left image corner. A Scene read from COLMAP has one
intrinsics row per COLMAP camera, one pose per image and one observation per track element,
in track order (points3D order, then track order). ``extras`` keeps the rest (ids, names, sizes,
colours, errors, untracked keypoints, the original quaternions, the rigs and frames), so an
unchanged scene writes back the same model; text is written with ``repr`` floats, so text round
trips are exact too. Supported models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV.

Several models in one scene: sbax refines one camera parameterisation per scene, so the cameras
share the smallest of their models that holds each exactly (SIMPLE_PINHOLE ⊂ SIMPLE_RADIAL ⊂
RADIAL with PINHOLE cameras whose ``fx == fy`` beside them, or PINHOLE ⊂ OPENCV), the columns a
camera's own model lacks held at 0 (``extras["intrinsics_fixed"]``), and each camera is written
back in its own model (``extras["colmap_camera_models"]``). What no shared model holds exactly
(PINHOLE with ``fx != fy`` or OPENCV beside a one-focal-length model) is refused with one line
naming the camera, its file and line.

Rigs and frames, as COLMAP ≥ 3.12 reads them: a model with no rig and no frame (the files absent
or empty) is a legacy model, whose image poses are those of ``images``. Otherwise every image
belongs to exactly one frame, and its pose is the frame's: ``cam_from_world = rig_from_world``
for the rig's reference sensor, ``sensor_from_rig ∘ rig_from_world`` for another sensor; the
pose in ``images`` is then ignored (as COLMAP ignores it; a warning says when they differ).

Solving a rig: where a frame holds several images (a rig of several cameras), a solve refines
one ``rig_from_world`` per frame (:mod:`sbax.ba`, from :func:`image_frames`) with every
``sensor_from_rig`` held fixed (sbax does not refine a rig's calibration; COLMAP can), with any
method (lm, dogleg, stba, ddlm, the first-order ones). :func:`scene_with_frame_poses` then gives
the scene the refined frames and the image poses COLMAP derives from them, so the frames are
written from the frame variables and each image line holds ``sensor_from_rig ∘ rig_from_world``.
Frames of one image each are refined image by image, as before (the same freedom).

Written back otherwise, each changed frame's ``rig_from_world`` is derived from its images' poses
(the reference sensor's image, else ``sensor_from_rig⁻¹ ∘ cam_from_world``); the rigs are written
as read. Where the images of one frame were moved apart some other way (each refined on its own
with ``BundleAdjustmentOptions(rigs=False)``, or changed by hand: more than 1e-9 rad or 1e-9
relative in translation) no single rig pose holds them and the write is refused with one line
naming the frame, rather than writing a model in which COLMAP would move some images back. A
scene without rigs and frames (a legacy model, another format) is written as a legacy model, and
a ``rigs``/``frames`` file of the same format already in the folder is removed in the same
all-or-nothing replacement: it would otherwise give COLMAP the old poses. BAL and Bundler hold
one pose per image: converting a rig model to them says that its rigs are not kept.

The ``ERROR`` column is written as each point's mean reprojection error in pixels at the
written values (COLMAP's definition, :func:`point_errors`); points without a track keep the
error read (or -1).

The rotation conversions are :mod:`sbax.io.rotations` (re-exported here for older callers).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import struct
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io._text import (
    atomic_write_bytes,
    locate_token,
    parse_tokens,
    quiet_floating,
    ragged_index,
    read_bytes,
    to_float,
    to_int,
    token_starts,
    write_ragged,
)
from sbax.io.rotations import (  # noqa: F401 (some re-exported for older callers)
    angle_axis_to_quaternion,
    angle_axis_to_rotation_matrix,
    compose_poses,
    invert_poses,
    quaternion_product,
    quaternion_to_angle_axis,
    quaternion_to_rotation_matrix,
    rotation_angle_between,
    rotation_matrix_error,
    rotation_matrix_to_angle_axis,
    rotation_matrix_to_quaternion,
)
from sbax.io.scene import NUM_INTRINSICS, CameraModel, Scene

log = logging.getLogger(__name__)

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
        buf[ragged_index(starts[skip_lines], ends[skip_lines] - starts[skip_lines])] = 32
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
        if self.binary:
            return SbaxInputError(self.path, message, offset=w)
        return SbaxInputError(self.path, message, line=w)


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


SENSOR_TYPES = {-1: "INVALID", 0: "CAMERA", 1: "IMU"}  # COLMAP's SensorType, as written in binary and text
_SENSOR_CODES = {name: code for code, name in SENSOR_TYPES.items()}
_U32, _U64 = 2**32, 2**64


@dataclass(frozen=True)
class ColmapRig:
    """A rig of ``rigs.txt`` / ``rigs.bin``: the reference sensor ``(type, id)`` (None for a rig
    without sensors) and the other sensors as ``(type, id, sensor_from_rig)``, the pose a tuple
    ``(qw, qx, qy, qz, tx, ty, tz)`` or None where COLMAP does not know it (``HAS_POSE`` 0)."""

    rig_id: int
    ref_sensor: tuple[str, int] | None
    sensors: tuple[tuple[str, int, tuple[float, ...] | None], ...] = ()

    @property
    def num_sensors(self) -> int:
        return (self.ref_sensor is not None) + len(self.sensors)


@dataclass(frozen=True)
class ColmapFrame:
    """A frame of ``frames.txt`` / ``frames.bin``: one capture of a rig, its ``rig_from_world``
    pose ``qvec`` (w, x, y, z) and ``tvec``, and its data as ``(sensor type, sensor id, data id)``
    (for a camera, the camera id and an image id)."""

    frame_id: int
    rig_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    data_ids: tuple[tuple[str, int, int], ...] = ()


@dataclass
class _Rigs(_Part):
    records: list[ColmapRig] = field(default_factory=list)


@dataclass
class _Frames(_Part):
    records: list[ColmapFrame] = field(default_factory=list)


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
        raise SbaxInputError(path, f"{what} must be an integer (found {token.decode('latin-1')[:40]!r})",
                             line=line) from None
    if not low <= value < high:
        raise SbaxInputError(path, f"{what} {value} is out of range [{low}, {high})", line=line)
    return value


def _to_float(path: str, token: bytes, line: int, what: str) -> float:
    try:
        return to_float(token)
    except ValueError:
        raise SbaxInputError(path, f"{what} must be a number (found {token.decode('latin-1')[:40]!r})",
                             line=line) from None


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
        found = blob.split()[bad].decode("latin-1")[:40]
        raise SbaxInputError(path, f"expected a number in the image line (found {found!r})",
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
    track = v[ragged_index(table.first[rows] + 8, lengths, 2)[:, None] + np.arange(2)]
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
        raise out.error(int(point_of_elem[int(np.argmax(bad_track))]),
                        "IMAGE_ID and POINT2D_IDX must be non-negative 32-bit integers")
    out.ids = ids.astype(np.int64)
    out.xyz = np.ascontiguousarray(head[:, 1:4])
    out.rgb = rgb.astype(np.uint8)
    out.errors = np.ascontiguousarray(head[:, 7])
    out.lengths = lengths.astype(np.int64)
    out.image_ids = track[:, 0].astype(np.int64)
    out.point2d_idx = track[:, 1].astype(np.int64)
    return out


class _Tokens:
    """The tokens of one text line, taken in order; running out is an error naming the line."""

    def __init__(self, path: str, parts: list[bytes], line: int, expected: str):
        self.path, self.parts, self.line, self.expected, self.pos = path, parts, line, expected, 0

    def take(self) -> bytes:
        if self.pos >= len(self.parts):
            raise SbaxInputError(self.path, f"expected {self.expected} (the line ends after {len(self.parts)} values)",
                                 line=self.line)
        self.pos += 1
        return self.parts[self.pos - 1]

    def integer(self, what: str, low: int = 0, high: int = _U32) -> int:
        return _to_int(self.path, self.take(), self.line, what, low, high)

    def sensor_type(self, what: str) -> str:
        token = self.take().decode("latin-1")
        if token not in _SENSOR_CODES:
            raise SbaxInputError(self.path, f"{what} must be one of {', '.join(_SENSOR_CODES)} (found {token[:40]!r})",
                                 line=self.line)
        return token

    def pose(self, what: str) -> tuple[float, ...]:
        values = tuple(_to_float(self.path, self.take(), self.line, what) for _ in range(7))
        _check_pose(values, lambda message: SbaxInputError(self.path, message, line=self.line), what)
        return values

    def end(self, what: str) -> None:
        if self.pos != len(self.parts):
            raise SbaxInputError(self.path, f"{len(self.parts) - self.pos} unexpected values after {what}",
                                 line=self.line)


def _check_pose(values, error, what: str) -> None:
    q = np.asarray(values[:4], dtype=np.float64)
    if not (np.all(np.isfinite(values)) and np.any(q != 0)):
        raise error(f"{what}: the quaternion must be finite and non-zero and the translation finite")


def _data_lines(data: bytes):
    """``(1-based line, tokens)`` of every line that is not blank or a comment."""
    for k, raw in enumerate(data.split(b"\n")):
        line = raw.strip()
        if line and not line.startswith(b"#"):
            yield k + 1, line.split()


_RIG_LINE = "'RIG_ID NUM_SENSORS REF_SENSOR_TYPE REF_SENSOR_ID SENSORS[]'"
_FRAME_LINE = "'FRAME_ID RIG_ID QW QX QY QZ TX TY TZ NUM_DATA_IDS DATA_IDS[]'"


def _read_rigs_text(path: str) -> _Rigs:
    data = read_bytes(path)
    out = _Rigs(path, np.empty(0, np.int64), binary=False)
    where = []
    for n, parts in _data_lines(data):  # one line per rig: a loop over rigs
        tok = _Tokens(path, parts, n, _RIG_LINE)
        rig_id = tok.integer("RIG_ID")
        num = tok.integer("NUM_SENSORS")
        ref, sensors = None, []
        if num > 0:
            ref = (tok.sensor_type("REF_SENSOR_TYPE"), tok.integer("REF_SENSOR_ID"))
        for _ in range(num - 1):  # ends at the line's end on a corrupt count
            kind, sid = tok.sensor_type("SENSOR_TYPE"), tok.integer("SENSOR_ID")
            has_pose = tok.take()
            if has_pose not in (b"0", b"1"):
                raise SbaxInputError(path, f"HAS_POSE must be 0 or 1 (found {has_pose.decode('latin-1')[:40]!r})",
                                     line=n)
            sensors.append((kind, sid, tok.pose(f"the sensor_from_rig of {kind} {sid}") if has_pose == b"1" else None))
        tok.end(f"the rig's {num} sensors")
        out.records.append(ColmapRig(rig_id, ref, tuple(sensors)))
        where.append(n)
    _header_count(path, data.split(b"\n"), rb"rigs", len(where), "rigs")
    out.where = np.array(where, dtype=np.int64)
    return out


def _read_frames_text(path: str) -> _Frames:
    data = read_bytes(path)
    out = _Frames(path, np.empty(0, np.int64), binary=False)
    where = []
    for n, parts in _data_lines(data):  # one line per frame: a loop over frames
        tok = _Tokens(path, parts, n, _FRAME_LINE)
        frame_id, rig_id = tok.integer("FRAME_ID"), tok.integer("RIG_ID")
        pose = tok.pose("rig_from_world")
        num = tok.integer("NUM_DATA_IDS")
        data_ids = []
        for _ in range(num):
            data_ids.append((tok.sensor_type("SENSOR_TYPE"), tok.integer("SENSOR_ID"), tok.integer("DATA_ID", 0, _U64)))
        tok.end(f"the frame's {num} data ids")
        out.records.append(ColmapFrame(frame_id, rig_id, pose[:4], pose[4:], tuple(data_ids)))
        where.append(n)
    _header_count(path, data.split(b"\n"), rb"frames", len(where), "frames")
    out.where = np.array(where, dtype=np.int64)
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
            raise SbaxInputError(self.path, f"truncated: {what} needs {nbytes} bytes, {self.size - offset} left",
                                 offset=offset)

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
            raise SbaxInputError(self.path, f"{self.size - offset} unexpected bytes after the last {what}",
                                 offset=offset)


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
    elems = ragged_index(starts + 51, lengths, 8)
    track = (raw[elems[:, None] + np.arange(8)].view("<i4").astype(np.int64) if elems.size
             else np.empty((0, 2), np.int64))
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


def _sensor_type_bin(b: _Bin, code: int, offset: int, what: str) -> str:
    if code not in SENSOR_TYPES:
        raise SbaxInputError(b.path, f"{what}: unknown sensor type {code} (known: -1 INVALID, 0 CAMERA, 1 IMU)",
                             offset=offset)
    return SENSOR_TYPES[code]


def _pose_bin(b: _Bin, offset: int, what: str) -> tuple[float, ...]:
    values = tuple(float(v) for v in b.unpack("<7d", offset, what))
    _check_pose(values, lambda message: SbaxInputError(b.path, message, offset=offset), what)
    return values


def _read_rigs_bin(path: str) -> _Rigs:
    b = _Bin(path)
    n = b.count(8, "rigs")
    out = _Rigs(path, np.empty(n, np.int64), binary=True)
    off = 8
    for i in range(n):  # a loop over rigs
        out.where[i] = off
        rig_id, num = b.unpack("<II", off, f"rig {i}")
        off += 8
        ref, sensors = None, []
        if num > 0:
            code, sid = b.unpack("<iI", off, f"the reference sensor of rig {rig_id}")
            ref = (_sensor_type_bin(b, code, off, f"rig {rig_id}"), sid)
            off += 8
        if (num - 1) * 9 > b.size - off:
            raise SbaxInputError(path, f"truncated: rig {rig_id} says {num} sensors, {b.size - off} bytes left",
                                 offset=int(out.where[i]) + 4)
        for _ in range(num - 1):
            code, sid, has_pose = b.unpack("<iIB", off, f"a sensor of rig {rig_id}")
            kind = _sensor_type_bin(b, code, off, f"rig {rig_id}")
            if has_pose not in (0, 1):
                raise SbaxInputError(path, f"rig {rig_id}: has_pose must be 0 or 1, found {has_pose}", offset=off + 8)
            off += 9
            pose = None
            if has_pose:
                pose = _pose_bin(b, off, f"the sensor_from_rig of {kind} {sid} in rig {rig_id}")
                off += 56
            sensors.append((kind, sid, pose))
        out.records.append(ColmapRig(rig_id, ref, tuple(sensors)))
    b.end(off, "rig")
    return out


_DATA_ID = np.dtype([("type", "<i4"), ("sensor", "<u4"), ("id", "<u8")])


def _read_frames_bin(path: str) -> _Frames:
    b = _Bin(path)
    n = b.count(68, "frames")
    out = _Frames(path, np.empty(n, np.int64), binary=True)
    off = 8
    for i in range(n):  # a loop over frames; the data ids are read as one array per frame
        out.where[i] = off
        frame_id, rig_id = b.unpack("<II", off, f"frame {i}")
        pose = _pose_bin(b, off + 8, f"the rig_from_world of frame {frame_id}")
        (k,) = b.unpack("<I", off + 64, f"the number of data ids of frame {frame_id}")
        start = off + 68
        if k > (b.size - start) // _DATA_ID.itemsize:
            raise SbaxInputError(path, f"truncated: frame {frame_id} says {k} data ids (16 bytes each), "
                                       f"{b.size - start} bytes left", offset=off + 64)
        ids = np.frombuffer(b.buf, dtype=_DATA_ID, count=k, offset=start)
        data_ids = []
        for j, (code, sid, did) in enumerate(ids.tolist()):
            data_ids.append((_sensor_type_bin(b, code, start + 16 * j, f"frame {frame_id}"), sid, did))
        out.records.append(ColmapFrame(frame_id, rig_id, pose[:4], pose[4:], tuple(data_ids)))
        off = start + _DATA_ID.itemsize * k
    b.end(off, "frame")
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


class _LinkError(Exception):
    """Rigs, frames and images that do not fit: ``part`` ("rig", "frame" or "image"), the record's index and why."""

    def __init__(self, part: str, index: int, message: str):
        super().__init__(message)
        self.part, self.index, self.message = part, index, message


@dataclass
class _Links:
    """How each image hangs off the rigs: its frame and its camera's ``sensor_from_rig``."""

    frame_index: np.ndarray  # [m] index into the frames
    is_ref: np.ndarray  # [m] the image's camera is its rig's reference sensor
    sensor_q: np.ndarray  # [m, 4] sensor_from_rig (identity for the reference sensor)
    sensor_t: np.ndarray  # [m, 3]


def _link_images(rigs: list[ColmapRig], frames: list[ColmapFrame], image_ids: np.ndarray,
                 camera_ids: np.ndarray) -> _Links:
    """Checks the model as COLMAP ≥ 3.12 needs it (unique ids, each frame's rig and sensors known,
    every image in exactly one frame, under its own camera) and links each image to its frame."""
    rig_index: dict[int, int] = {}
    sensors: list[dict] = []
    for i, rig in enumerate(rigs):
        if rig.rig_id in rig_index:
            raise _LinkError("rig", i, f"duplicate RIG_ID {rig.rig_id}")
        rig_index[rig.rig_id] = i
        known = {(kind, sid): pose for kind, sid, pose in rig.sensors}
        if rig.ref_sensor is not None:
            known[tuple(rig.ref_sensor)] = "ref"
        sensors.append(known)
    frame_ids: set[int] = set()
    image_frame: dict[int, tuple[int, int]] = {}
    for i, frame in enumerate(frames):
        if frame.frame_id in frame_ids:
            raise _LinkError("frame", i, f"duplicate FRAME_ID {frame.frame_id}")
        frame_ids.add(frame.frame_id)
        r = rig_index.get(frame.rig_id)
        if r is None:
            raise _LinkError("frame", i,
                             f"frame {frame.frame_id} belongs to rig {frame.rig_id}, which is not in the rigs")
        for kind, sid, did in frame.data_ids:
            if (kind, sid) not in sensors[r]:
                raise _LinkError("frame", i,
                                 f"frame {frame.frame_id}: sensor {kind} {sid} is not in rig {frame.rig_id}")
            if kind == "CAMERA":
                if did in image_frame:
                    raise _LinkError("frame", i, f"image {did} is in frame {frames[image_frame[did][0]].frame_id} "
                                                 f"and in frame {frame.frame_id}")
                image_frame[did] = (i, sid)
    m = len(image_ids)
    links = _Links(np.empty(m, np.int64), np.zeros(m, bool), np.tile([1.0, 0.0, 0.0, 0.0], (m, 1)), np.zeros((m, 3)))
    for j, (image_id, camera_id) in enumerate(zip(np.asarray(image_ids).tolist(), np.asarray(camera_ids).tolist())):
        hit = image_frame.get(image_id)
        if hit is None:
            raise _LinkError("image", j, f"image {image_id} is in no frame (COLMAP >= 3.12 takes every image's pose "
                                         "from its frame)")
        i, sid = hit
        frame = frames[i]
        if sid != camera_id:
            raise _LinkError("image", j,
                             f"image {image_id} uses camera {camera_id}, "
                                         f"but frame {frame.frame_id} lists it under camera {sid}")
        pose = sensors[rig_index[frame.rig_id]][("CAMERA", sid)]
        links.frame_index[j] = i
        if pose == "ref":
            links.is_ref[j] = True
        elif pose is None:
            raise _LinkError("frame", i, f"image {image_id}: camera {sid} has no sensor_from_rig in rig {frame.rig_id} "
                                         "(HAS_POSE 0), so the image has no pose")
        else:
            links.sensor_q[j], links.sensor_t[j] = pose[:4], pose[4:]
    return links


def _frame_image_poses(frames: list[ColmapFrame], links: _Links) -> tuple[np.ndarray, np.ndarray]:
    """Each image's ``cam_from_world`` as COLMAP derives it from its frame: the frame's pose itself
    (same bits) for the reference sensor, ``sensor_from_rig ∘ rig_from_world`` otherwise."""
    fq = np.array([f.qvec for f in frames], dtype=np.float64).reshape(-1, 4)[links.frame_index]
    ft = np.array([f.tvec for f in frames], dtype=np.float64).reshape(-1, 3)[links.frame_index]
    other = ~links.is_ref
    if other.any():
        fq[other], ft[other] = compose_poses(links.sensor_q[other], links.sensor_t[other], fq[other], ft[other])
    return fq, ft


def _warn_if_images_differ(imgs: _Images, qvecs: np.ndarray, tvecs: np.ndarray, frames_path: str) -> None:
    """A model whose images file disagrees with its frames (one written back by a tool that
    ignores frames) is read as COLMAP reads it; the warning says so."""
    if not imgs.ids.size:
        return
    angle = rotation_angle_between(imgs.qvecs, qvecs)
    dist = np.linalg.norm(imgs.tvecs - tvecs, axis=1)
    differ = (angle > 1e-6) | (dist > 1e-6 * (1 + np.linalg.norm(tvecs, axis=1)))
    if differ.any():
        log.warning("%s: %d of %d images have a pose in %s that differs from their frame's in %s (up to %.2g rad, %.2g "
                    "in translation); COLMAP >= 3.12 uses the frame's, and so does sbax", Path(imgs.path).parent,
                    int(differ.sum()), imgs.ids.size, Path(imgs.path).name, Path(frames_path).name,
                    float(angle.max()), float(dist.max()))


# --------------------------------------------------------------------------------------------
# Several camera models in one scene.
# --------------------------------------------------------------------------------------------

_RADIAL_TERMS = {"SIMPLE_PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2}  # the one-focal-length models, nested
_BY_TERMS = {terms: name for name, terms in _RADIAL_TERMS.items()}


def _embed(name: str, params: np.ndarray, target: str) -> tuple[np.ndarray, np.ndarray]:
    """A camera's parameters in the model ``target`` that holds it exactly, and the mask of the
    target's columns the camera does not have (held at 0; PINHOLE's fx = fy share one f)."""
    p = NUM_INTRINSICS[CameraModel(target)]
    if name == target:
        return params.copy(), np.zeros(p, dtype=bool)
    # PINHOLE in a one-focal-length model (fx == fy): f, cx, cy; otherwise the parameters lead.
    own = params[[0, 2, 3]] if name == "PINHOLE" and target != "OPENCV" else params
    out = np.zeros(p)
    out[: own.size] = own
    mask = np.ones(p, dtype=bool)
    mask[: own.size] = False
    return out, mask


def _common_model(cams: _Cameras) -> tuple[CameraModel, np.ndarray, np.ndarray | None]:
    """The one model sbax refines a scene in, its intrinsics ``[k, p]``, and which of them are
    held constant because a camera's own model lacks them (None when every camera has the
    scene's model). The solver has one camera parameterisation per scene, so cameras of
    different COLMAP models share the smallest model that holds each of them exactly:

    * SIMPLE_PINHOLE ⊂ SIMPLE_RADIAL ⊂ RADIAL (the missing radial terms held at 0), and PINHOLE
      with ``fx == fy`` beside them (refined with ``fx = fy``, as SIMPLE_PINHOLE);
    * PINHOLE ⊂ OPENCV (no distortion held at 0).

    Anything else (PINHOLE with ``fx != fy`` or OPENCV beside a one-focal-length model) raises
    the error of the first such camera, naming its file and line."""
    models = list(cams.models)
    params = [np.asarray(p, dtype=np.float64) for p in cams.params]
    if all(name == models[0] for name in models):
        return CameraModel(models[0]), np.stack(params).astype(np.float64), None
    single = [i for i, name in enumerate(models) if name in _RADIAL_TERMS]
    if single:
        first = single[0]
        beside = f"{models[first]} cameras (camera {cams.ids[first]})"
        for i, name in enumerate(models):
            if name == "OPENCV":
                raise cams.error(i, f"camera {cams.ids[i]} is OPENCV, which cannot share a scene with {beside}: sbax "
                                    "refines one camera model per scene, and OPENCV's fx, fy and p1, p2 have no place "
                                    "in SIMPLE_PINHOLE/SIMPLE_RADIAL/RADIAL (OPENCV mixes with PINHOLE only)")
            if name == "PINHOLE" and params[i][0] != params[i][1]:
                raise cams.error(i, f"camera {cams.ids[i]} is PINHOLE with fx {float(params[i][0])!r} != fy "
                                    f"{float(params[i][1])!r}, which cannot share a scene with {beside}: sbax refines "
                                    "one camera model per scene, and these have one focal length "
                                    "(PINHOLE joins them only with fx == fy)")
        target = _BY_TERMS[max(_RADIAL_TERMS[models[i]] for i in single)]
        pinhole = [int(cams.ids[i]) for i, name in enumerate(models) if name == "PINHOLE"]
        if pinhole:
            log.warning("%s: PINHOLE camera%s %s (fx == fy) refined with fx = fy held equal, beside %s", cams.path,
                        "s" if len(pinhole) > 1 else "",
                        ", ".join(map(str, pinhole[:5])) + (", ..." if len(pinhole) > 5 else ""), beside)
    else:  # PINHOLE and OPENCV
        target = "OPENCV"
    rows = [_embed(name, p, target) for name, p in zip(models, params)]
    return CameraModel(target), np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


def _own_model_params(scene: Scene, model: CameraModel) -> tuple[list[str], list[np.ndarray]]:
    """Each camera's COLMAP model and parameters as written: its own model where the scene was
    read with several (``colmap_camera_models``), taken back from the scene's model exactly;
    ValueError where a column the camera lacks is no longer 0 (or fx != fy for PINHOLE)."""
    K = np.asarray(scene.intrinsics, dtype=np.float64)
    k = K.shape[0]
    own = _extra(scene, "colmap_camera_models", k)
    fits = own is not None and all(
        name == model.value or (model.value == "OPENCV" and name == "PINHOLE")
        or (model.value in _RADIAL_TERMS and name in ("PINHOLE", *_RADIAL_TERMS)
            and _RADIAL_TERMS.get(name, 0) <= _RADIAL_TERMS[model.value])
        for name in own)
    if not fits:
        return [model.value] * k, list(K)
    names, out = [], []
    ids = _extra(scene, "colmap_camera_ids", k)
    for i, name in enumerate(own):
        row = K[i]
        if name == model.value:
            names.append(name)
            out.append(row.copy())
            continue
        _, lacks = _embed(name, np.zeros(NUM_INTRINSICS[CameraModel(name)]), model.value)
        if np.any(row[lacks] != 0):
            camera = ids[i] if ids is not None else i + 1
            raise ValueError(f"camera {camera} is {name}, but its values as {model.value}, {row.tolist()}, are not 0 "
                             f"where {name} has no parameter (extras['intrinsics_fixed'] not honoured?): "
                             f"it cannot be written as {name}")
        if model.value == "OPENCV" or name != "PINHOLE":
            out.append(row[: NUM_INTRINSICS[CameraModel(name)]].copy())
        else:  # PINHOLE from f, cx, cy
            out.append(np.array([row[0], row[0], row[1], row[2]]))
        names.append(name)
    return names, out


def _assemble(cams: _Cameras, imgs: _Images, pts: _Points, source: str,
              rigs: _Rigs | None = None, frames: _Frames | None = None) -> Scene:
    k, n = cams.ids.size, pts.ids.size
    if k == 0:
        raise SbaxInputError(cams.path, "no cameras")
    cam_sorted, cam_order = _check_unique(cams, cams.ids, "CAMERA_ID")
    scene_model, intrinsics, fixed = _common_model(cams)
    img_sorted, img_order = _check_unique(imgs, imgs.ids, "IMAGE_ID")
    cam_index, found = _lookup(cam_sorted, cam_order, imgs.camera_ids)
    if not found.all():
        i = int(np.argmin(found))
        raise imgs.error(i, f"image {imgs.ids[i]} uses camera {imgs.camera_ids[i]}, "
                            f"which is not in {Path(cams.path).name}")
    norms = np.linalg.norm(imgs.qvecs, axis=1)
    bad = ~(np.isfinite(norms) & (norms > 0)) | ~np.all(np.isfinite(imgs.tvecs), axis=1)
    if bad.any():
        raise imgs.error(int(np.argmax(bad)), "the quaternion must be finite and non-zero and the translation finite")
    rig_extras = {}
    if (rigs is not None and rigs.records) or (frames is not None and frames.records):
        rigs = rigs if rigs is not None else _Rigs("rigs", np.empty(0, np.int64), binary=imgs.binary)
        frames = frames if frames is not None else _Frames("frames", np.empty(0, np.int64), binary=imgs.binary)
        try:
            links = _link_images(rigs.records, frames.records, imgs.ids, imgs.camera_ids)
        except _LinkError as exc:
            raise {"rig": rigs, "frame": frames, "image": imgs}[exc.part].error(exc.index, exc.message) from None
        qvecs, tvecs = _frame_image_poses(frames.records, links)
        _warn_if_images_differ(imgs, qvecs, tvecs, frames.path)
        imgs.qvecs, imgs.tvecs = qvecs, tvecs
        rig_extras = {"colmap_rigs": list(rigs.records), "colmap_frames": list(frames.records)}
    _check_unique(pts, pts.ids, "POINT3D_ID")
    # Tracks -> observations.
    point_of_elem = np.repeat(np.arange(n), pts.lengths)
    img_index, found = _lookup(img_sorted, img_order, pts.image_ids)
    if not found.all():
        e = int(np.argmin(found))
        raise pts.error(int(point_of_elem[e]),
                        f"point {pts.ids[point_of_elem[e]]} is seen in image {pts.image_ids[e]}, "
                        f"which is not in {Path(imgs.path).name}")
    num_kp = np.diff(imgs.offsets)
    out_of_range = (pts.point2d_idx < 0) | (pts.point2d_idx >= num_kp[img_index])
    if out_of_range.any():
        e = int(np.argmax(out_of_range))
        raise pts.error(int(point_of_elem[e]),
                        f"point {pts.ids[point_of_elem[e]]}: POINT2D_IDX {pts.point2d_idx[e]} is out of range for "
                        f"image {pts.image_ids[e]}, which has {num_kp[img_index[e]]} keypoints")
    g = imgs.offsets[img_index] + pts.point2d_idx
    mismatch = imgs.point3d_ids[g] != pts.ids[point_of_elem]
    if mismatch.any():
        e = int(np.argmax(mismatch))
        raise pts.error(int(point_of_elem[e]),
                        f"point {pts.ids[point_of_elem[e]]} lists keypoint {pts.point2d_idx[e]} of image "
                        f"{pts.image_ids[e]}, but that keypoint says POINT3D_ID {imgs.point3d_ids[g[e]]}")
    uses = np.bincount(g, minlength=imgs.point3d_ids.size)
    if np.any(uses > 1):
        e = int(np.argmax(uses[g] > 1))
        raise pts.error(int(point_of_elem[e]),
                        f"keypoint {pts.point2d_idx[e]} of image {pts.image_ids[e]} appears twice in tracks")
    orphan = (imgs.point3d_ids != -1) & (uses == 0)
    if orphan.any():
        j = int(np.argmax(orphan))
        i = int(np.searchsorted(imgs.offsets, j, side="right") - 1)
        where = imgs.points_where if imgs.points_where is not None else imgs.where
        message = (f"image {imgs.ids[i]} keypoint {j - imgs.offsets[i]} says POINT3D_ID {imgs.point3d_ids[j]}, "
                   f"but no track in {Path(pts.path).name} lists it")
        if imgs.binary:
            raise SbaxInputError(imgs.path, message, offset=int(where[i]))
        raise SbaxInputError(imgs.path, message, line=int(where[i]))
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
        **rig_extras,
    }
    if fixed is not None:  # several models: each camera's own, and the columns it does not have
        extras["colmap_camera_models"] = list(cams.models)
        extras["intrinsics_fixed"] = fixed
    return Scene(
        camera_model=scene_model,
        rotations=quaternion_to_angle_axis(imgs.qvecs),
        translations=np.ascontiguousarray(imgs.tvecs, dtype=np.float64),
        intrinsics=intrinsics,
        camera_intrinsics_index=cam_index.astype(np.int64),
        points=np.ascontiguousarray(pts.xyz, dtype=np.float64),
        observations=np.ascontiguousarray(imgs.xy[g]),
        camera_index=img_index.astype(np.int64),
        point_index=point_of_elem.astype(np.int64),
        extras=extras,
    )


def _optional(path: Path, reader, empty, *, binary: bool):
    """``reader(path)``, or an empty part where the file does not exist (a legacy model)."""
    if os.path.lexists(path):
        return reader(str(path))
    return empty(str(path), np.empty(0, np.int64), binary=binary)


@quiet_floating
def read_colmap(folder: str | os.PathLike) -> Scene:
    """Reads a COLMAP sparse model folder: text if ``cameras.txt`` exists, else binary, with
    ``rigs`` and ``frames`` of the same format when present (poses then come from the frames).
    Raises :class:`SbaxInputError` naming the file and line (text) or byte offset (binary)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SbaxInputError(str(folder), "not a directory: expected a COLMAP sparse model folder")
    if (folder / "cameras.txt").exists():
        cams = _read_cameras_text(str(folder / "cameras.txt"))
        imgs = _read_images_text(str(folder / "images.txt"))
        pts = _read_points_text(str(folder / "points3D.txt"))
        rigs = _optional(folder / "rigs.txt", _read_rigs_text, _Rigs, binary=False)
        frames = _optional(folder / "frames.txt", _read_frames_text, _Frames, binary=False)
        return _assemble(cams, imgs, pts, "text", rigs, frames)
    if (folder / "cameras.bin").exists():
        cams = _read_cameras_bin(str(folder / "cameras.bin"))
        imgs = _read_images_bin(str(folder / "images.bin"))
        pts = _read_points_bin(str(folder / "points3D.bin"))
        rigs = _optional(folder / "rigs.bin", _read_rigs_bin, _Rigs, binary=True)
        frames = _optional(folder / "frames.bin", _read_frames_bin, _Frames, binary=True)
        return _assemble(cams, imgs, pts, "binary", rigs, frames)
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


_BEHIND_CAMERA = float(np.sqrt(np.finfo(np.float64).max))  # COLMAP: squared error DBL_MAX behind the camera


def reprojection_errors(scene: Scene) -> np.ndarray:
    """Each observation's Euclidean reprojection error in pixels ``[q]``, as COLMAP computes it
    (``CalculateSquaredReprojectionError``): ‖r‖ of the camera model (:mod:`sbax.projection`), and
    ``sqrt(DBL_MAX)`` for a point less than machine epsilon in front of the camera. COLMAP camera
    models only."""
    from sbax.projection import scene_reprojection

    model = CameraModel(scene.camera_model)
    if model.value not in SUPPORTED_MODELS:
        raise ValueError(f"COLMAP reprojection errors need a {', '.join(SUPPORTED_MODELS)} camera; "
                         f"this scene has {model.value}")
    r, z = scene_reprojection(scene)
    front = z >= np.finfo(np.float64).eps
    return np.where(front, np.hypot(r[:, 0], r[:, 1]), _BEHIND_CAMERA)


def point_errors(scene: Scene) -> np.ndarray:
    """Each point's mean reprojection error in pixels over its observations ``[n]`` (COLMAP's
    ``ERROR``: the mean over the track of :func:`reprojection_errors`); -1 where a point has no
    observation (COLMAP's "no error")."""
    n = scene.num_points
    pt_idx = np.asarray(scene.point_index, dtype=np.int64)
    counts = np.bincount(pt_idx, minlength=n)
    sums = np.bincount(pt_idx, weights=reprojection_errors(scene), minlength=n)
    return np.where(counts > 0, sums / np.maximum(counts, 1), -1.0)


def _scene_to_model(scene: Scene, recompute_errors: bool = True) -> tuple[_Cameras, _Images, _Points]:
    model = CameraModel(scene.camera_model)
    if model.value not in SUPPORTED_MODELS:
        raise ValueError(f"COLMAP stores {', '.join(SUPPORTED_MODELS)} cameras; this scene has {model.value}")
    k, m, n, q = scene.intrinsics.shape[0], scene.num_cameras, scene.num_points, scene.num_observations
    if scene.intrinsics.shape[1] != NUM_INTRINSICS[model]:
        raise ValueError(f"{model.value} has {NUM_INTRINSICS[model]} intrinsics, the scene has "
                         f"{scene.intrinsics.shape[1]}")
    cams = _Cameras("", np.zeros(k, np.int64), binary=False)
    ids = _extra(scene, "colmap_camera_ids", k)
    cams.ids = np.asarray(ids, dtype=np.int64) if ids is not None else np.arange(1, k + 1, dtype=np.int64)
    cams.models, cams.params = _own_model_params(scene, model)
    pp = _principal_point(model, scene.intrinsics)
    w, h = _extra(scene, "colmap_widths", k), _extra(scene, "colmap_heights", k)
    cams.widths = np.asarray(w, np.int64) if w is not None else np.maximum(np.round(2 * pp[:, 0]), 1).astype(np.int64)
    cams.heights = np.asarray(h, np.int64) if h is not None else np.maximum(np.round(2 * pp[:, 1]), 1).astype(np.int64)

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
    pts.errors = np.array(err, dtype=np.float64) if err is not None else np.full(n, -1.0)
    if recompute_errors and n:
        computed = point_errors(scene)
        pts.errors = np.where(computed >= 0, computed, pts.errors)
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


# Where the images of one frame may differ when written back as one rig pose: far above the
# round-off of composing two poses (about 1e-15), far below any refinement step.
RIG_TOLERANCE = 1e-9  # radians, and relative to 1 + |t| in translation

_RigModel = tuple[list[ColmapRig], list[ColmapFrame]]


def _scene_links(scene: Scene) -> tuple[list[ColmapRig], list[ColmapFrame], _Links | str] | None:
    """The scene's rigs and frames and how its images hang off them; in place of the links, why
    they no longer fit the images (a string); None where the scene has no rigs and no frames."""
    rigs, frames = scene.extras.get("colmap_rigs"), scene.extras.get("colmap_frames")
    if not rigs and not frames:
        return None
    rigs, frames = list(rigs or []), list(frames or [])
    m, k = scene.num_cameras, scene.intrinsics.shape[0]
    image_ids, camera_ids = _extra(scene, "colmap_image_ids", m), _extra(scene, "colmap_camera_ids", k)
    if image_ids is None:
        return rigs, frames, "the ids of its images were not kept"
    camera_ids = (np.asarray(camera_ids, dtype=np.int64) if camera_ids is not None
                  else np.arange(1, k + 1, dtype=np.int64))[scene.camera_intrinsics_index]
    try:
        return rigs, frames, _link_images(rigs, frames, np.asarray(image_ids, dtype=np.int64), camera_ids)
    except _LinkError as exc:
        return rigs, frames, exc.message


@dataclass
class _FramePoses:
    """Each frame's ``rig_from_world`` as its images' poses give it, and how far apart they are."""

    qvecs: np.ndarray  # [m, 4] each image's candidate rig_from_world
    tvecs: np.ndarray  # [m, 3]
    chosen: np.ndarray  # [F] the image that gives each frame its pose (-1: a frame without images)
    angle: np.ndarray  # [m] each image's candidate against its frame's chosen one, radians
    dist: np.ndarray  # [m] and in translation
    scale: np.ndarray  # [m] 1 + |t| of the chosen candidate

    def apart(self) -> np.ndarray:
        """[m] images farther from their frame's pose than ``RIG_TOLERANCE``."""
        return (self.angle > RIG_TOLERANCE) | (self.dist > RIG_TOLERANCE * self.scale)


def _frame_poses_from_images(qvecs: np.ndarray, tvecs: np.ndarray, links: _Links, num_frames: int) -> _FramePoses:
    """Each image's candidate rig_from_world: its own pose for the reference sensor (the same
    bits), ``sensor_from_rig⁻¹ ∘ cam_from_world`` for another sensor; each frame takes the
    candidate of its reference sensor's image, else of its last image."""
    cq, ct = np.array(qvecs, dtype=np.float64), np.array(tvecs, dtype=np.float64)
    other = ~links.is_ref
    if other.any():
        iq, it = invert_poses(links.sensor_q[other], links.sensor_t[other])
        cq[other], ct[other] = compose_poses(iq, it, cq[other], ct[other])
    chosen = np.full(num_frames, -1, dtype=np.int64)
    js = np.arange(cq.shape[0])
    chosen[links.frame_index[other]] = js[other]
    chosen[links.frame_index[links.is_ref]] = js[links.is_ref]  # the reference sensor's image first
    ref = chosen[links.frame_index]
    return _FramePoses(cq, ct, chosen, rotation_angle_between(cq[ref], cq), np.linalg.norm(ct - ct[ref], axis=1),
                       1 + np.linalg.norm(ct[ref], axis=1))


def _scene_frames(scene: Scene, imgs: _Images) -> _RigModel | None:
    """The rigs and frames to write with ``scene``, each frame's ``rig_from_world`` derived from
    its images' poses as written; None where the scene has none (a legacy model is written) or
    they no longer fit its images (a warning says so). ValueError where the images of one frame
    were refined apart (see the module docstring)."""
    found = _scene_links(scene)
    if found is None:
        return None
    rigs, frames, links = found
    if isinstance(links, str):
        log.warning("the scene's COLMAP rigs and frames no longer fit its images (%s): writing a model without them, "
                    "for which COLMAP makes one rig per camera and one frame per image", links)
        return None
    q_read, t_read = _frame_image_poses(frames, links)
    rotations = np.asarray(scene.rotations, dtype=np.float64)
    translations = np.asarray(scene.translations, dtype=np.float64)
    unchanged = np.all(quaternion_to_angle_axis(q_read) == rotations, axis=1) & np.all(t_read == translations, axis=1)
    changed = np.bincount(links.frame_index[~unchanged], minlength=len(frames)) > 0
    if not changed.any():
        return rigs, frames  # every frame as read (or as a rig solve left them: scene_with_frame_poses), same bits
    poses = _frame_poses_from_images(imgs.qvecs, translations, links, len(frames))
    apart = changed[links.frame_index] & poses.apart()
    if apart.any():
        j = int(np.argmax(apart))
        frame = frames[links.frame_index[j]]
        first = poses.chosen[links.frame_index[j]]
        raise ValueError(f"frame {frame.frame_id} of rig {frame.rig_id}: images {imgs.ids[first]} and {imgs.ids[j]} "
                         f"were refined apart ({poses.angle[j]:.1e} rad, {poses.dist[j]:.1e} in translation) but "
                         "share one rig pose in COLMAP; sbax keeps a rig rigid only in its own solve (one pose per "
                         "frame), and these images were moved apart some other way, so it cannot write them as one "
                         "frame")
    out = list(frames)
    for i in np.flatnonzero(changed).tolist():
        j = int(poses.chosen[i])
        out[i] = replace(frames[i], qvec=tuple(float(v) for v in poses.qvecs[j]),
                         tvec=tuple(float(v) for v in poses.tvecs[j]))
    return rigs, out


@dataclass(frozen=True)
class ImageFrames:
    """How the images of a scene read from a COLMAP ≥ 3.12 model hang off its frames
    (:func:`image_frames`): what a solve needs to refine one ``rig_from_world`` per frame."""

    frames: np.ndarray  # [F] the frames that hold images, as indices into extras["colmap_frames"]
    frame_of_image: np.ndarray  # [m] each image's frame, as an index into ``frames``
    sensor_rotations: np.ndarray  # [m, 3, 3] each image's sensor_from_rig (the identity: the reference sensor)
    sensor_translations: np.ndarray  # [m, 3]
    rotations: np.ndarray  # [F, 3] each frame's rig_from_world (angle-axis), from its images' poses
    translations: np.ndarray  # [F, 3]

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def shares_poses(self) -> bool:
        """Some frame holds more than one image: refined on their own, those images would come apart."""
        return bool(np.bincount(self.frame_of_image, minlength=self.num_frames).max(initial=0) > 1)


def image_frames(scene: Scene) -> ImageFrames | None:
    """The frames of the scene's images, each frame's ``rig_from_world`` taken from its images'
    poses (the reference sensor's image, to the bit, else ``sensor_from_rig⁻¹ ∘ cam_from_world``);
    None where the scene has no rigs and frames or they no longer fit its images. ValueError, one
    line naming the frame, where the images of one frame are apart (no one rig pose holds them)."""
    found = _scene_links(scene)
    if found is None or isinstance(found[2], str):
        return None
    _, frames, links = found
    rotations = np.asarray(scene.rotations, dtype=np.float64)
    translations = np.asarray(scene.translations, dtype=np.float64)
    poses = _frame_poses_from_images(angle_axis_to_quaternion(rotations), translations, links, len(frames))
    apart = poses.apart()
    if apart.any():
        j = int(np.argmax(apart))
        frame = frames[links.frame_index[j]]
        ids = scene.extras["colmap_image_ids"]
        first = poses.chosen[links.frame_index[j]]
        raise ValueError(f"frame {frame.frame_id} of rig {frame.rig_id}: images {ids[first]} and {ids[j]} are apart "
                         f"({poses.angle[j]:.1e} rad, {poses.dist[j]:.1e} in translation), so no "
                         "one rig pose holds them; refine each image on its own "
                         "(BundleAdjustmentOptions(rigs=False))")
    used = np.flatnonzero(poses.chosen >= 0)
    position = np.full(len(frames), -1, dtype=np.int64)
    position[used] = np.arange(used.size)
    chosen = poses.chosen[used]
    frame_rotations = quaternion_to_angle_axis(poses.qvecs[chosen])
    ref = links.is_ref[chosen]
    frame_rotations[ref] = rotations[chosen[ref]]  # the reference sensor's pose itself, same bits
    sensor_R = quaternion_to_rotation_matrix(links.sensor_q)
    sensor_R[links.is_ref] = np.eye(3)
    sensor_t = np.where(links.is_ref[:, None], 0.0, links.sensor_t)
    return ImageFrames(used, position[links.frame_index], sensor_R, sensor_t, frame_rotations,
                       poses.tvecs[chosen].copy())


def scene_with_frame_poses(scene: Scene, frames: ImageFrames, rotations: np.ndarray,
                           translations: np.ndarray) -> Scene:
    """A copy of ``scene`` whose frames ``frames.frames`` have the ``rig_from_world`` given
    (angle-axis ``[F, 3]``, ``[F, 3]``) and whose images have the poses COLMAP derives from them
    (``sensor_from_rig ∘ rig_from_world``), so that the model is written with these frames."""
    found = _scene_links(scene)
    if found is None or isinstance(found[2], str):
        raise ValueError(f"the scene's COLMAP rigs and frames do not fit its images ({found and found[2]})")
    _, records, links = found
    records = list(records)
    qvecs = angle_axis_to_quaternion(np.asarray(rotations, dtype=np.float64))
    for i, f in enumerate(frames.frames.tolist()):
        records[f] = replace(records[f], qvec=tuple(float(v) for v in qvecs[i]),
                             tvec=tuple(float(v) for v in translations[i]))
    q, t = _frame_image_poses(records, links)
    return replace(scene, rotations=quaternion_to_angle_axis(q), translations=t,
                   extras={**scene.extras, "colmap_frames": records})


def _check_rig_model(rig_model: _RigModel) -> None:
    """The ids fit COLMAP's types (u32 rig, frame and sensor ids, u64 data ids) and the records are whole."""
    rigs, frames = rig_model
    for rig in rigs:
        ref = [rig.ref_sensor[1]] if rig.ref_sensor is not None else []
        ids = [rig.rig_id] + ref + [sid for _, sid, _ in rig.sensors]
        if any(not 0 <= int(v) < _U32 for v in ids):
            raise ValueError(f"rig {rig.rig_id}: COLMAP stores rig and sensor ids as unsigned 32-bit integers")
        if rig.ref_sensor is None and rig.sensors:
            raise ValueError(f"rig {rig.rig_id} has sensors but no reference sensor")
        kinds = ([rig.ref_sensor[0]] if rig.ref_sensor is not None else []) + [kind for kind, _, _ in rig.sensors]
        if any(kind not in _SENSOR_CODES for kind in kinds):
            raise ValueError(f"rig {rig.rig_id}: sensor types are {', '.join(_SENSOR_CODES)}")
        if any(pose is not None and len(pose) != 7 for _, _, pose in rig.sensors):
            raise ValueError(f"rig {rig.rig_id}: a sensor_from_rig is 7 numbers (qw, qx, qy, qz, tx, ty, tz)")
    for frame in frames:
        if not (0 <= frame.frame_id < _U32 and 0 <= frame.rig_id < _U32):
            raise ValueError(f"frame {frame.frame_id}: COLMAP stores frame and rig ids as unsigned 32-bit integers")
        if len(frame.qvec) != 4 or len(frame.tvec) != 3:
            raise ValueError(f"frame {frame.frame_id}: "
                             "rig_from_world is a quaternion (4 numbers) and a translation (3)")
        for kind, sid, did in frame.data_ids:
            if kind not in _SENSOR_CODES or not 0 <= sid < _U32 or not 0 <= did < _U64:
                raise ValueError(f"frame {frame.frame_id}: a data id is (sensor type, u32 sensor id, u64 data id)")


def _rig_text_line(rig: ColmapRig) -> str:
    parts = [str(rig.rig_id), str(rig.num_sensors)]
    if rig.ref_sensor is not None:
        parts += [rig.ref_sensor[0], str(rig.ref_sensor[1])]
    for kind, sid, pose in rig.sensors:
        parts += [kind, str(sid)] + (["1", *(repr(float(v)) for v in pose)] if pose is not None else ["0"])
    return " ".join(parts) + "\n"


def _frame_text_line(frame: ColmapFrame) -> str:
    numbers = (repr(float(v)) for v in (*frame.qvec, *frame.tvec))
    parts = [str(frame.frame_id), str(frame.rig_id), *numbers, str(len(frame.data_ids))]
    for kind, sid, did in frame.data_ids:
        parts += [kind, str(sid), str(did)]
    return " ".join(parts) + "\n"


def _text_files(cams: _Cameras, imgs: _Images, pts: _Points,
                rig_model: _RigModel | None = None) -> list[tuple[str, object]]:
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
            head = "%d %r %r %r %r %r %r %r %d " % (imgs.ids[i], *imgs.qvecs[i].tolist(), *imgs.tvecs[i].tolist(),
                                                    imgs.camera_ids[i])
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

    files = [("cameras.txt", cameras), ("images.txt", images), ("points3D.txt", points)]
    if rig_model is None:
        return files
    _check_rig_model(rig_model)
    rigs, frames = rig_model

    def rigs_txt(f):
        f.write(b"# Rig calib list with one line of data per calib:\n"
                b"#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, "
                b"SENSORS[] as (SENSOR_TYPE, SENSOR_ID, HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])\n")
        f.write(f"# Number of rigs: {len(rigs)}\n".encode())
        f.write("".join(_rig_text_line(rig) for rig in rigs).encode())

    def frames_txt(f):
        f.write(b"# Frame list with one line of data per frame:\n"
                b"#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], "
                b"NUM_DATA_IDS, DATA_IDS[] as (SENSOR_TYPE, SENSOR_ID, DATA_ID)\n")
        f.write(f"# Number of frames: {len(frames)}\n".encode())
        f.write("".join(_frame_text_line(frame) for frame in frames).encode())

    return [("rigs.txt", rigs_txt), *files[:1], ("frames.txt", frames_txt), *files[1:]]


def _binary_files(cams: _Cameras, imgs: _Images, pts: _Points,
                  rig_model: _RigModel | None = None) -> list[tuple[str, object]]:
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
            f.write(struct.pack("<i4d3di", imgs.ids[i], *imgs.qvecs[i].tolist(), *imgs.tvecs[i].tolist(),
                                imgs.camera_ids[i]))
            f.write(imgs.names[i].encode("utf-8", "surrogateescape") + b"\0")
            f.write(struct.pack("<Q", imgs.offsets[i + 1] - imgs.offsets[i]))
            f.write(kp[imgs.offsets[i] : imgs.offsets[i + 1]].tobytes())

    def points(f):
        n = pts.ids.size
        head = np.empty(n, dtype=_POINT_HEAD)
        head["id"], head["xyz"], head["rgb"] = pts.ids, pts.xyz, pts.rgb
        head["error"], head["length"] = pts.errors, pts.lengths
        sizes = 51 + 8 * pts.lengths
        starts = (8 + np.cumsum(sizes) - sizes).astype(np.int64)
        out = np.empty(8 + int(sizes.sum()), dtype=np.uint8)
        out[:8] = np.frombuffer(struct.pack("<Q", n), dtype=np.uint8)
        out[(starts[:, None] + np.arange(51)).ravel()] = head.view(np.uint8)
        track = np.column_stack([pts.image_ids, pts.point2d_idx]).astype("<i4")
        pos = ragged_index(starts + 51, pts.lengths, 8)
        out[(pos[:, None] + np.arange(8)).ravel()] = track.view(np.uint8).ravel()
        f.write(out.tobytes())

    files = [("cameras.bin", cameras), ("images.bin", images), ("points3D.bin", points)]
    if rig_model is None:
        return files
    _check_rig_model(rig_model)
    rigs, frames = rig_model

    def rigs_bin(f):
        f.write(struct.pack("<Q", len(rigs)))
        for rig in rigs:
            f.write(struct.pack("<II", rig.rig_id, rig.num_sensors))
            if rig.ref_sensor is not None:
                f.write(struct.pack("<iI", _SENSOR_CODES[rig.ref_sensor[0]], rig.ref_sensor[1]))
            for kind, sid, pose in rig.sensors:
                f.write(struct.pack("<iIB", _SENSOR_CODES[kind], sid, pose is not None))
                if pose is not None:
                    f.write(struct.pack("<7d", *pose))

    def frames_bin(f):
        f.write(struct.pack("<Q", len(frames)))
        for frame in frames:
            f.write(struct.pack("<II7dI", frame.frame_id, frame.rig_id, *frame.qvec, *frame.tvec, len(frame.data_ids)))
            ids = np.empty(len(frame.data_ids), dtype=_DATA_ID)
            for k, (kind, sid, did) in enumerate(frame.data_ids):
                ids[k] = (_SENSOR_CODES[kind], sid, did)
            f.write(ids.tobytes())

    return [("rigs.bin", rigs_bin), *files[:1], ("frames.bin", frames_bin), *files[1:]]


def _replace_model(folder: Path, files: list[tuple[str, object]], remove: tuple[str, ...] = ()) -> None:
    """Replaces the model files of the existing ``folder`` all at once, as far as a process can:
    every new file is first written in full into a hidden staging folder inside ``folder`` (the
    same file system), then the old files are kept as hard links (copies where links fail) and
    the new ones renamed over them, and the files named in ``remove`` that exist (a stale
    ``rigs``/``frames`` file) are moved into the staging folder. A failure before the renames
    changes nothing; one during them (a rename refused) puts the old files back. Only the
    model's own files are touched: whatever else the folder holds stays, and the staging folder
    (with what was removed) is deleted on any exit the process can catch."""
    stale = [name for name in remove if os.path.lexists(folder / name)]
    for name in stale:
        path = folder / name
        if not (path.is_symlink() or path.is_file()):
            raise ValueError(f"{path} is not a regular file; not replacing the model beside it")
    staging = Path(tempfile.mkdtemp(prefix=".sbax-model.", suffix=".tmp", dir=folder))
    try:
        for name, writer in files:
            atomic_write_bytes(staging / name, writer)
        old = staging / "old"
        old.mkdir()
        removed = staging / "removed"
        removed.mkdir()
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
            for name in stale:  # the link itself, not what it points at
                os.rename(folder / name, removed / name)
                done.append((name, None))
        except BaseException:
            for name, target in reversed(done):
                if target is None:
                    os.rename(removed / name, folder / name)
                elif name in kept:
                    os.replace(old / name, target)
                else:
                    os.unlink(target)
            raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def model_file_names(binary: bool = False) -> tuple[str, ...]:
    """The files :func:`write_colmap` may write in a model folder (``rigs``/``frames``: or remove)."""
    ext = ".bin" if binary else ".txt"
    return tuple(name + ext for name in ("rigs", "cameras", "frames", "images", "points3D"))


def write_colmap(folder: str | os.PathLike, scene: Scene, binary: bool = False, *,
                 recompute_errors: bool = True) -> None:
    """Writes ``scene`` as a COLMAP sparse model in ``folder`` (created if needed): the scene's
    poses, points and intrinsics, with ids, names and untracked keypoints from ``extras`` when
    they still fit, and the rigs and frames read with it, each frame's pose derived from its
    images' (see the module docstring). ``ERROR`` is each point's mean reprojection error at the
    written values (:func:`point_errors`), or with ``recompute_errors=False`` the error read.

    Never a mix of an old and a new model: a new folder is written as a temporary folder beside
    it and renamed; in an existing folder the model's files are replaced together
    (:func:`_replace_model`), a stale ``rigs``/``frames`` file of the same format is removed in
    the same step when the scene has none (COLMAP would take the old poses from it), and the
    folder's other files are left alone. A folder that holds a model of the other format is
    refused (ValueError): COLMAP reads binary first and sbax text first, so one of them would
    read the old model."""
    folder = Path(os.path.realpath(folder))
    cams, imgs, pts = _scene_to_model(scene, recompute_errors)
    _check_int32(pts.image_ids, "image ids")
    rig_model = _scene_frames(scene, imgs)
    files = (_binary_files if binary else _text_files)(cams, imgs, pts, rig_model)
    ext = ".bin" if binary else ".txt"
    if folder.is_dir():
        other = [n + (".txt" if binary else ".bin") for n in ("cameras", "images", "points3D")]
        found = [n for n in other if os.path.lexists(folder / n)]
        if found:
            kind, mine = ("text", "binary") if binary else ("binary", "text")
            raise ValueError(f"{folder} holds a COLMAP {kind} model ({found[0]}); a {mine} one beside it would leave "
                             "two, and COLMAP (which prefers binary) or sbax (text) would read the old one: write it "
                             f"as {kind} or into another folder")
        _replace_model(folder, files, remove=() if rig_model is not None else ("rigs" + ext, "frames" + ext))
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
