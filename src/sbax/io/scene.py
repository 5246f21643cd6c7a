"""The in-memory scene that every reader returns and every writer takes.

A Scene is plain NumPy arrays in one convention, whatever file it came from:

* ``rotations [m, 3]`` angle-axis and ``translations [m, 3]`` map world to camera,
  ``x_cam = R(rotation) @ X + translation``.
* ``intrinsics [k, p]`` with ``camera_intrinsics_index [m]`` (images sharing a COLMAP camera
  share a row; BAL has one row per camera so ``k == m``). The meaning of the ``p`` columns is
  fixed by ``camera_model`` (see ``sbax.cameras``).
* ``observations [q, 2]`` in the model's image coordinates (BAL/Bundler: centred, y up, the
  camera looking down -z; COLMAP/libmv: pixels, the camera looking down +z), with
  ``camera_index [q]`` and ``point_index [q]``.
* ``extras``: what a writer needs to write the file back as it was read (COLMAP ids, image
  names, camera sizes, point colours and errors, 2D keypoints that are not part of a track).
  ``extras["intrinsics_fixed"]`` (``[k, p]`` bool), where present, marks intrinsics that stay
  constant whatever is refined: the columns a camera's own model lacks when a COLMAP scene with
  several camera models is held in the smallest model that holds them all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np


class CameraModel(StrEnum):
    """Camera models and their intrinsic parameter order."""

    SNAVELY = "SNAVELY"  # BAL/Bundler: f, k1, k2; looks down -z
    PINHOLE = "PINHOLE"  # COLMAP: fx, fy, cx, cy
    SIMPLE_PINHOLE = "SIMPLE_PINHOLE"  # COLMAP: f, cx, cy
    SIMPLE_RADIAL = "SIMPLE_RADIAL"  # COLMAP: f, cx, cy, k
    RADIAL = "RADIAL"  # COLMAP: f, cx, cy, k1, k2
    OPENCV = "OPENCV"  # COLMAP: fx, fy, cx, cy, k1, k2, p1, p2
    LIBMV = "LIBMV"  # libmv / Blender: f, cx, cy, k1, k2, k3, p1, p2


NUM_INTRINSICS = {
    CameraModel.SNAVELY: 3,
    CameraModel.PINHOLE: 4,
    CameraModel.SIMPLE_PINHOLE: 3,
    CameraModel.SIMPLE_RADIAL: 4,
    CameraModel.RADIAL: 5,
    CameraModel.OPENCV: 8,
    CameraModel.LIBMV: 8,
}


@dataclass
class Scene:
    """A bundle-adjustment scene as arrays. See the module docstring for conventions."""

    camera_model: CameraModel
    rotations: np.ndarray  # [m, 3] float64 angle-axis, world -> camera
    translations: np.ndarray  # [m, 3] float64
    intrinsics: np.ndarray  # [k, p] float64
    camera_intrinsics_index: np.ndarray  # [m] int64 into intrinsics
    points: np.ndarray  # [n, 3] float64
    observations: np.ndarray  # [q, 2] float64
    camera_index: np.ndarray  # [q] int64
    point_index: np.ndarray  # [q] int64
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def num_cameras(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_observations(self) -> int:
        return int(self.observations.shape[0])
