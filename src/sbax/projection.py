"""The camera models' reprojection residuals in NumPy, for commands that need no solve.

``sbax info``, the diagnostics and the plots need each observation's residual once; importing
torch and compiling the solver's kernels for that costs far more than the computation (about
0.5 GB and seconds of start-up against milliseconds of arithmetic). This module evaluates the
same model as :mod:`sbax.cameras` — P = R(ω) X + t, (u, v) = s (P_x, P_y) / P_z, the Brown
distortion, then (f_x x_d + c_x, f_y y_d + c_y) — with NumPy alone, a chunk of observations at
a time, so that its memory stays bounded whatever the scene's size. The table that maps each
model's intrinsics onto the nine general ones is defined here once and shared with
:mod:`sbax.cameras`.

>>> import numpy as np
>>> from sbax.io.scene import Scene
>>> s = Scene(CameraModel.SNAVELY, np.zeros((1, 3)), np.array([[0, 0, -10.0]]), np.array([[500.0, 0, 0]]),
...           np.arange(1), np.array([[1.0, 2.0, 0.0]]), np.zeros((1, 2)), np.array([0]), np.array([0]))
>>> scene_residuals(s).tolist()
[[50.0, 100.0]]
"""

from __future__ import annotations

import numpy as np

from sbax.io.rotations import angle_axis_to_rotation_matrix
from sbax.io.scene import CameraModel, Scene

# Rows: fx, fy, cx, cy, k1, k2, k3, p1, p2. Columns: the model's own intrinsics.
EXPANSION_ROWS: dict[CameraModel, list[list[int]]] = {
    CameraModel.SNAVELY: [[0], [0], [], [], [1], [2], [], [], []],  # f, k1, k2
    CameraModel.SIMPLE_PINHOLE: [[0], [0], [1], [2], [], [], [], [], []],  # f, cx, cy
    CameraModel.PINHOLE: [[0], [1], [2], [3], [], [], [], [], []],  # fx, fy, cx, cy
    CameraModel.SIMPLE_RADIAL: [[0], [0], [1], [2], [3], [], [], [], []],  # f, cx, cy, k
    CameraModel.RADIAL: [[0], [0], [1], [2], [3], [4], [], [], []],  # f, cx, cy, k1, k2
    CameraModel.OPENCV: [[0], [1], [2], [3], [4], [5], [], [6], [7]],  # fx, fy, cx, cy, k1, k2, p1, p2
    CameraModel.LIBMV: [[0], [0], [1], [2], [3], [4], [5], [6], [7]],  # f, cx, cy, k1, k2, k3, p1, p2
}

CHUNK = 1 << 18  # observations per chunk: about 60 MB of temporaries


def model_sign(model: CameraModel) -> float:
    """s in (u, v) = s (P_x, P_y) / P_z: −1 for the Snavely camera (looks down −z), else +1."""
    return -1.0 if model == CameraModel.SNAVELY else 1.0


def gen_to_model(model: CameraModel) -> np.ndarray:
    """For each of the nine general intrinsics, the model's column that feeds it (−1: none, 0)."""
    out = np.full(9, -1, dtype=np.int64)
    for row, cols in enumerate(EXPANSION_ROWS[CameraModel(model)]):
        if cols:
            out[row] = cols[0]
    return out


def general_intrinsics(model: CameraModel, intrinsics: np.ndarray) -> np.ndarray:
    """``[k, 9]`` general intrinsics from a model's ``[k, p]`` ones (zeros where the model has none)."""
    src = gen_to_model(model)
    g = np.zeros((intrinsics.shape[0], 9), dtype=np.float64)
    used = src >= 0
    g[:, used] = intrinsics[:, src[used]]
    return g


def scene_residuals(scene: Scene, chunk: int = CHUNK) -> np.ndarray:
    """Each observation's residual, prediction − observation, ``[q, 2]`` in pixels (the
    solver's cost is ½ Σ of their squares). Points behind the camera give the model's finite
    value, as in the solve; a point at zero depth gives a non-finite one."""
    return scene_reprojection(scene, chunk)[0]


def scene_reprojection(scene: Scene, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`scene_residuals` ``[q, 2]``, each observation's camera-frame z ``[q]``): the point's
    depth for COLMAP and libmv cameras, minus it for the Snavely camera (which looks down −z)."""
    model = CameraModel(scene.camera_model)
    sign = model_sign(model)
    R = angle_axis_to_rotation_matrix(np.asarray(scene.rotations, dtype=np.float64))
    t = np.asarray(scene.translations, dtype=np.float64)
    X = np.asarray(scene.points, dtype=np.float64)
    G = general_intrinsics(model, np.asarray(scene.intrinsics, dtype=np.float64))
    cam_intr = np.asarray(scene.camera_intrinsics_index, dtype=np.int64)
    cam_idx = np.asarray(scene.camera_index, dtype=np.int64)
    pt_idx = np.asarray(scene.point_index, dtype=np.int64)
    obs = np.asarray(scene.observations, dtype=np.float64)
    out = np.empty((cam_idx.size, 2), dtype=np.float64)
    z = np.empty(cam_idx.size, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for s in range(0, cam_idx.size, chunk):
            c, p = cam_idx[s : s + chunk], pt_idx[s : s + chunk]
            P = np.einsum("nij,nj->ni", R[c], X[p]) + t[c]
            z[s : s + chunk] = P[:, 2]
            fx, fy, cx, cy, k1, k2, k3, p1, p2 = G[cam_intr[c]].T
            inv_z = 1.0 / P[:, 2]
            u, v = sign * P[:, 0] * inv_z, sign * P[:, 1] * inv_z
            uu, vv, uv = u * u, v * v, u * v
            r2 = uu + vv
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu)
            yd = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * vv)
            out[s : s + chunk, 0] = fx * xd + cx - obs[s : s + chunk, 0]
            out[s : s + chunk, 1] = fy * yd + cy - obs[s : s + chunk, 1]
    return out, z
