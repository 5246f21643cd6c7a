"""Changing a scene's camera model to one that another format can hold, exactly or not at all.

BAL and Bundler hold SNAVELY cameras (f, k1, k2 per image; centred coordinates, y up, the
camera looking down -z); COLMAP holds SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL and OPENCV
(pixels from the top-left corner, y down, the camera looking down +z). The two are the same
projection seen through ``D = diag(1, -1, -1)``:

* pose: ``R' = D R``, ``t' = D t``, so ``x_cam' = D x_cam`` and ``x'/z' = x/(-z)``, ``y'/z' = -y/(-z)``:
  the normalised point of COLMAP is SNAVELY's with y negated, and ``r²`` is unchanged;
* intrinsics: SNAVELY (f, k1, k2) is RADIAL (f, cx, cy, k1, k2) with the same distortion;
* observations: ``x = u + cx``, ``y = cy - v``.

So SNAVELY -> RADIAL is exact for every scene (the principal point of each camera is placed at
the smallest whole pixel that keeps its observations inside a ``2cx × 2cy`` image), and a COLMAP
scene becomes SNAVELY exactly when every camera has ``fx == fy`` and no tangential distortion
(SIMPLE_PINHOLE, SIMPLE_RADIAL and RADIAL always; PINHOLE and OPENCV when their values allow);
images sharing a COLMAP camera get one SNAVELY camera each, with the same values. Anything else
(``fx != fy``, tangential distortion, libmv's k3) is refused with one line naming it. The cost
is the same up to rounding (the rotation passes through a matrix; the principal point is added
and subtracted).

>>> import numpy as np
>>> from sbax.io.scene import CameraModel, Scene
>>> s = Scene(CameraModel.SNAVELY, np.zeros((1, 3)), np.array([[0.0, 0.0, -5.0]]), np.array([[500.0, 0.1, 0.0]]),
...           np.zeros(1, np.int64), np.zeros((1, 3)), np.array([[1.5, -2.0]]), np.zeros(1, np.int64),
...           np.zeros(1, np.int64))
>>> radial, notes = convert_camera_model(s, CameraModel.RADIAL)
>>> radial.observations.tolist(), radial.intrinsics.tolist()
([[4.5, 5.0]], [[500.0, 3.0, 3.0, 0.1, 0.0]])
>>> back, _ = convert_camera_model(radial, CameraModel.SNAVELY)
>>> back.observations.tolist(), back.intrinsics.tolist()
([[1.5, -2.0]], [[500.0, 0.1, 0.0]])
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from sbax.io.rotations import (
    angle_axis_to_rotation_matrix,
    rotation_matrix_to_angle_axis,
)
from sbax.io.scene import CameraModel, Scene

_FLIP = np.diag([1.0, -1.0, -1.0])
_COLMAP = (CameraModel.SIMPLE_PINHOLE, CameraModel.PINHOLE, CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL,
           CameraModel.OPENCV)
_KEPT_EXTRAS = ("point_colors",)  # the rest describes the file the scene was read from


def _flip_poses(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    R = angle_axis_to_rotation_matrix(np.asarray(scene.rotations, dtype=np.float64))
    return rotation_matrix_to_angle_axis(_FLIP @ R), np.asarray(scene.translations, dtype=np.float64) * _FLIP.diagonal()


def _extras(scene: Scene) -> dict:
    return {k: scene.extras[k] for k in _KEPT_EXTRAS if k in scene.extras}


def _snavely_to_radial(scene: Scene) -> Scene:
    m = scene.num_cameras
    obs = np.asarray(scene.observations, dtype=np.float64)
    reach = np.zeros(m)
    if scene.num_observations:
        np.maximum.at(reach, scene.camera_index, np.abs(obs).max(axis=1))
    c = np.floor(reach) + 1.0  # whole pixels: every observation lands inside the 2c x 2c image
    K = np.asarray(scene.intrinsics, dtype=np.float64)[scene.camera_intrinsics_index]
    intrinsics = np.column_stack([K[:, 0], c, c, K[:, 1], K[:, 2]])
    cc = c[scene.camera_index]
    observations = np.column_stack([obs[:, 0] + cc, cc - obs[:, 1]])
    rotations, translations = _flip_poses(scene)
    return replace(scene, camera_model=CameraModel.RADIAL, rotations=rotations, translations=translations,
                   intrinsics=intrinsics, camera_intrinsics_index=np.arange(m, dtype=np.int64),
                   observations=observations, extras=_extras(scene))


def _colmap_as_radial(scene: Scene) -> np.ndarray:
    """The intrinsics ``[k, 5]`` as RADIAL (f, cx, cy, k1, k2); ValueError naming what does not fit."""
    model = CameraModel(scene.camera_model)
    K = np.asarray(scene.intrinsics, dtype=np.float64)
    zero = np.zeros(K.shape[0])
    if model == CameraModel.SIMPLE_PINHOLE:
        return np.column_stack([K[:, 0], K[:, 1], K[:, 2], zero, zero])
    if model == CameraModel.SIMPLE_RADIAL:
        return np.column_stack([K[:, 0], K[:, 1], K[:, 2], K[:, 3], zero])
    if model == CameraModel.RADIAL:
        return K.copy()
    if model in (CameraModel.PINHOLE, CameraModel.OPENCV):
        uneven = np.flatnonzero(K[:, 0] != K[:, 1])
        if uneven.size:
            i = uneven[0]
            raise ValueError(f"{model.value} camera {i + 1} has fx {float(K[i, 0])!r} != fy {float(K[i, 1])!r} "
                             f"({uneven.size} of {K.shape[0]} cameras): SNAVELY cameras have one focal length")
        if model == CameraModel.PINHOLE:
            return np.column_stack([K[:, 0], K[:, 2], K[:, 3], zero, zero])
        tangential = np.flatnonzero((K[:, 6] != 0) | (K[:, 7] != 0))
        if tangential.size:
            i = tangential[0]
            raise ValueError(f"OPENCV camera {i + 1} has tangential distortion p1 {float(K[i, 6])!r}, p2 "
                             f"{float(K[i, 7])!r} ({tangential.size} of {K.shape[0]} cameras): "
                             "SNAVELY cameras have none")
        return np.column_stack([K[:, 0], K[:, 2], K[:, 3], K[:, 4], K[:, 5]])
    raise ValueError(f"{model.value} cameras cannot be expressed as SNAVELY cameras")


def _colmap_to_snavely(scene: Scene) -> Scene:
    K = _colmap_as_radial(scene)[scene.camera_intrinsics_index]  # one row per image
    obs = np.asarray(scene.observations, dtype=np.float64)
    c = K[scene.camera_index]
    observations = np.column_stack([obs[:, 0] - c[:, 1], c[:, 2] - obs[:, 1]])
    rotations, translations = _flip_poses(scene)
    return replace(scene, camera_model=CameraModel.SNAVELY, rotations=rotations, translations=translations,
                   intrinsics=K[:, [0, 3, 4]].copy(),
                   camera_intrinsics_index=np.arange(scene.num_cameras, dtype=np.int64),
                   observations=observations, extras=_extras(scene))


def convert_camera_model(scene: Scene, target: CameraModel | str) -> tuple[Scene, list[str]]:
    """``scene`` with ``target`` cameras and the same reprojection errors, and what was given up
    (lines for a warning); ValueError (one line) when the cameras cannot be expressed exactly."""
    source, target = CameraModel(scene.camera_model), CameraModel(target)
    if source == target:
        return scene, []
    if source == CameraModel.SNAVELY and target == CameraModel.RADIAL:
        return _snavely_to_radial(scene), ["SNAVELY cameras written as COLMAP RADIAL (the principal point placed "
                                           "at the centre of an image that holds every observation)"]
    if source in _COLMAP and target == CameraModel.SNAVELY:
        converted = _colmap_to_snavely(scene)
        own = scene.extras.get("colmap_camera_models")  # several COLMAP models, held as one
        models = "/".join(dict.fromkeys(own)) if own and len(own) == scene.intrinsics.shape[0] else source.value
        notes = [f"{models} cameras written as SNAVELY (principal points folded into the observations)"]
        if scene.intrinsics.shape[0] != scene.num_cameras:
            notes.append(f"{scene.num_cameras} images sharing {scene.intrinsics.shape[0]} COLMAP cameras get one "
                         "camera each (refined apart from now on)")
        names = scene.extras.get("colmap_image_names")
        if names is not None:
            notes.append("image names, ids and untracked keypoints are not kept")
        return converted, notes
    raise ValueError(f"{source.value} cameras cannot be expressed exactly as {target.value} cameras")


def convert_for_format(scene: Scene, fmt: str) -> tuple[Scene, list[str]]:
    """``scene`` in cameras that the format ``fmt`` (see ``sbax.io.formats.FORMATS``) holds, and
    what was given up; ValueError (one line) when that cannot be done exactly."""
    model = CameraModel(scene.camera_model)
    if fmt in ("bal", "bundler"):
        converted, notes = convert_camera_model(scene, CameraModel.SNAVELY)
    elif fmt in ("colmap", "colmap-binary") and model not in _COLMAP:
        converted, notes = convert_camera_model(scene, CameraModel.RADIAL)
    else:
        converted, notes = scene, []
    in_file = scene.extras.get("bundler_num_cameras_in_file")
    if fmt != "bundler" and isinstance(in_file, int) and in_file > scene.num_cameras:
        notes.append(f"{in_file - scene.num_cameras} unregistered Bundler cameras (f = 0) are not kept")
    if (fmt not in ("colmap", "colmap-binary")
            and (scene.extras.get("colmap_rigs") or scene.extras.get("colmap_frames"))):
        shared = [f for f in scene.extras.get("colmap_frames") or []
                  if sum(kind == "CAMERA" for kind, _, _ in f.data_ids) > 1]
        notes.append("COLMAP rigs and frames are not kept (each image keeps its own pose" + (
            f"; the images of {len(shared)} frame{'s' if len(shared) != 1 else ''} of several cameras are refined "
            "apart from now on, their rigs no longer rigid)" if shared else ")"))
    return converted, notes


__all__ = ["convert_camera_model", "convert_for_format"]
