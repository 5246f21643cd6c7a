"""Rotation conversions in NumPy, vectorised over leading axes: the one module every reader and
writer (BAL, Bundler, COLMAP, libmv, PLY, the synthetic generator, the viewer) converts with.

Angle-axis ω (angle ‖ω‖ in [0, π] on output), unit quaternions (w, x, y, z; Hamilton product) and
rotation matrices. Matrix → quaternion is Shepperd's method (stable at every angle); quaternion →
angle-axis uses 2 atan2(‖v‖, w) with its Taylor form near 0. The torch versions used inside the
solve (and their Jacobians) are :mod:`sbax.rotation`.

>>> import numpy as np
>>> R = angle_axis_to_rotation_matrix(np.array([0.0, 0.0, np.pi / 2]))
>>> np.round(R @ np.array([1.0, 0.0, 0.0]), 12).tolist()
[0.0, 1.0, 0.0]
"""

from __future__ import annotations

import numpy as np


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


def _unit(q: np.ndarray) -> np.ndarray:
    return q / np.sqrt(np.sum(q * q, axis=-1))[..., None]


def quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of quaternions ``[..., 4]`` (w, x, y, z): the rotation ``R(a) R(b)``."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def compose_poses(qa: np.ndarray, ta: np.ndarray, qb: np.ndarray, tb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a ∘ b`` of rigid transforms given as unit quaternions ``[..., 4]`` and translations
    ``[..., 3]``: ``x -> R(a) (R(b) x + t_b) + t_a`` (COLMAP's ``Rigid3d`` product ``a * b``)."""
    qa, qb = _unit(np.asarray(qa, dtype=np.float64)), _unit(np.asarray(qb, dtype=np.float64))
    t = np.einsum("...ij,...j->...i", quaternion_to_rotation_matrix(qa), np.asarray(tb, dtype=np.float64)) + ta
    return quaternion_product(qa, qb), t


def invert_poses(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of rigid transforms ``(q, t)``: ``(q̄, -R(q)ᵀ t)``."""
    q = _unit(np.asarray(q, dtype=np.float64))
    conj = q * np.array([1.0, -1.0, -1.0, -1.0])
    return conj, -np.einsum("...ji,...j->...i", quaternion_to_rotation_matrix(q), np.asarray(t, dtype=np.float64))


def rotation_angle_between(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle in radians of ``R(a)ᵀ R(b)``, accurate for small angles (``2 atan2(|v|, |w|)``)."""
    rel = quaternion_product(_unit(np.asarray(qa, dtype=np.float64)) * np.array([1.0, -1.0, -1.0, -1.0]),
                             _unit(np.asarray(qb, dtype=np.float64)))
    return 2.0 * np.arctan2(np.sqrt(np.sum(rel[..., 1:] ** 2, axis=-1)), np.abs(rel[..., 0]))
