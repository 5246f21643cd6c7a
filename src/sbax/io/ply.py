"""Point clouds for viewing: binary little-endian PLY (MeshLab, CloudCompare, Blender).

One ``vertex`` element with ``double x, y, z`` and ``uchar red, green, blue``: the scene's
points, coloured from ``extras["point_colors"]`` when present (grey otherwise), then, with
``include_cameras``, one vertex per camera centre ``C = -Rᵀ t`` in magenta. The records are
one NumPy structured array, written atomically.
"""

from __future__ import annotations

import os

import numpy as np

from sbax.io._text import atomic_write_bytes
from sbax.io.rotations import angle_axis_to_rotation_matrix
from sbax.io.scene import Scene

POINT_GREY = (128, 128, 128)
CAMERA_COLOR = (255, 0, 255)
VERTEX = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def camera_centers(scene: Scene) -> np.ndarray:
    """Camera centres ``[m, 3]`` in world coordinates, ``C = -R(ω)ᵀ t``."""
    R = angle_axis_to_rotation_matrix(scene.rotations)
    return -np.einsum("nji,nj->ni", R, np.asarray(scene.translations, dtype=np.float64))


def write_ply(path: str | os.PathLike, scene: Scene, *, include_cameras: bool = True) -> None:
    """Writes the scene's points (and camera centres) as a binary PLY file."""
    n = scene.num_points
    colors = scene.extras.get("point_colors")
    if colors is None or np.shape(colors) != (n, 3):
        colors = np.broadcast_to(np.array(POINT_GREY, dtype=np.uint8), (n, 3))
    xyz = [np.asarray(scene.points, dtype=np.float64)]
    rgb = [np.asarray(colors, dtype=np.uint8)]
    if include_cameras:
        xyz.append(camera_centers(scene))
        rgb.append(np.broadcast_to(np.array(CAMERA_COLOR, dtype=np.uint8), (scene.num_cameras, 3)))
    xyz_all, rgb_all = np.concatenate(xyz), np.concatenate(rgb)
    vertices = np.empty(xyz_all.shape[0], dtype=VERTEX)
    for k, name in enumerate(("x", "y", "z")):
        vertices[name] = xyz_all[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertices[name] = rgb_all[:, k]
    cameras = scene.num_cameras if include_cameras else 0
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"comment sbax: {n} points then {cameras} camera centres\n"
        f"element vertex {vertices.size}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )

    def payload(f):
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())

    atomic_write_bytes(path, payload)
