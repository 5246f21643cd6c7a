"""What every picture of a scene is drawn from: camera poses, frusta, per-point colours.

Cameras: ``x_cam = R(ω) X + t`` (see :mod:`sbax.io.scene`), so the centre is ``C = −Rᵀ t`` and
the camera axes in world coordinates are the rows of ``R``; BAL/Bundler cameras look down
``−z``, COLMAP/libmv cameras down ``+z`` (:func:`sbax.projection.model_sign`). A frustum is the
apex ``C`` and the four corners ``C + Rᵀ (±w, ±h, sign·d)``: eight segments per camera.

Colours: the reprojection error of a point is the mean of ``‖r‖`` over its observations,
``mean_j ‖r_j‖`` in the model's image units (pixels), COLMAP's ``ERROR`` (the measure is
:mod:`sbax.error_measures`'); its track length is its number
of observations; its cluster is the cluster of most of the cameras that observe it, for the
stochastic graph clustering of the camera graph that STBA draws at its first iteration with
the same seed and Γ (:class:`sbax.clustering.Clusterer`). A value that cannot be computed
(a point with no observation, a non-finite residual) is NaN, or −1 for a cluster, and is drawn
apart in grey.

Large scenes are decimated by a seeded uniform sample (:func:`decimation`), and every picture
states it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from sbax.io.rotations import angle_axis_to_rotation_matrix
from sbax.io.scene import Scene


class Colouring(StrEnum):
    ERROR = "error"  # mean reprojection error of the point's observations (COLMAP's ERROR)
    TRACK_LENGTH = "track-length"  # number of observations of the point
    CLUSTER = "cluster"  # stochastic clustering of the camera graph


@dataclass(frozen=True)
class ClusteringSpec:
    """The clustering drawn for ``Colouring.CLUSTER``: STBA's first-iteration draw."""

    max_cluster_size: int = 100  # Γ, as ``sbax solve --max-cluster-size``
    seed: int = 0


@dataclass(frozen=True, eq=False)
class SceneData:
    """Arrays for drawing one scene; shapes: m cameras, n points, q observations."""

    name: str
    camera_model: str
    centres: np.ndarray  # [m, 3] camera centres; NaN rows for non-finite poses
    camera_axes: np.ndarray  # [m, 3, 3] rows: camera x, y, z axes in world coordinates
    view_sign: float  # -1: the camera looks down -z (BAL), +1: down +z (COLMAP)
    points: np.ndarray  # [n, 3]
    observation_errors: np.ndarray  # [q] ‖r‖ per observation, NaN where not finite
    point_errors: np.ndarray  # [n] mean of ‖r‖ over the point's finite observations, NaN if none
    track_lengths: np.ndarray  # [n] int
    camera_labels: np.ndarray | None  # [m] cluster per camera (CLUSTER only)
    point_labels: np.ndarray | None  # [n] majority cluster of the observing cameras, -1 if none

    @property
    def num_cameras(self) -> int:
        return int(self.centres.shape[0])

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_observations(self) -> int:
        return int(self.observation_errors.shape[0])

    @property
    def finite_cameras(self) -> np.ndarray:
        return np.isfinite(self.centres).all(1) & np.isfinite(self.camera_axes).all((1, 2))

    def point_values(self, colouring: Colouring) -> np.ndarray:
        """[n] float: the number each point is coloured by (NaN: none; clusters as floats)."""
        colouring = Colouring(colouring)
        if colouring == Colouring.ERROR:
            return self.point_errors
        if colouring == Colouring.TRACK_LENGTH:
            return np.where(self.track_lengths > 0, self.track_lengths, np.nan)
        labels = self.point_labels.astype(np.float64)
        labels[self.point_labels < 0] = np.nan
        return labels


def camera_poses(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``C = −Rᵀ t`` [m, 3] and camera axes (the rows of ``R``) [m, 3, 3]."""
    m = scene.num_cameras
    if m == 0:
        return np.zeros((0, 3)), np.zeros((0, 3, 3))
    rot = np.asarray(scene.rotations, dtype=np.float64)
    ok = np.isfinite(rot).all(1)
    R = np.full((m, 3, 3), np.nan)
    if ok.any():
        R[ok] = angle_axis_to_rotation_matrix(rot[ok])
    centres = -np.einsum("mji,mj->mi", R, np.asarray(scene.translations, dtype=np.float64))
    return centres, R


def observation_errors(scene: Scene) -> np.ndarray:
    """‖r‖ per observation [q] (NaN where the residual is not finite), the solver's camera model
    evaluated in NumPy (:mod:`sbax.projection`; no torch)."""
    if scene.num_observations == 0:
        return np.zeros(0)
    from sbax.projection import scene_residuals

    r = scene_residuals(scene)
    e = np.sqrt((r * r).sum(1))
    e[~np.isfinite(e)] = np.nan
    return e


def point_mean_errors(point_index: np.ndarray, errors: np.ndarray, num_points: int) -> np.ndarray:
    """Mean of the finite ``errors`` of each point [num_points] (COLMAP's ``ERROR``); NaN for a point with none."""
    finite = np.isfinite(errors)
    count = np.bincount(point_index[finite], minlength=num_points)
    total = np.bincount(point_index[finite], weights=errors[finite], minlength=num_points)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def majority_labels(point_index: np.ndarray, camera_index: np.ndarray, camera_labels: np.ndarray,
                    num_points: int) -> np.ndarray:
    """For each point, the label most of its observing cameras carry (ties: the smallest); −1 if unobserved."""
    out = np.full(num_points, -1, dtype=np.int64)
    if point_index.size == 0:
        return out
    k = int(camera_labels.max()) + 1
    key = point_index.astype(np.int64) * k + camera_labels[camera_index]
    uniq, counts = np.unique(key, return_counts=True)
    pts, labels = uniq // k, uniq % k
    order = np.lexsort((labels, -counts, pts))  # per point: most votes first, then smallest label
    pts, labels = pts[order], labels[order]
    first = np.r_[True, pts[1:] != pts[:-1]]
    out[pts[first]] = labels[first]
    return out


def camera_clusters(scene: Scene, spec: ClusteringSpec) -> np.ndarray:
    """Cluster labels [m] of the camera co-visibility graph: the draw STBA makes at iteration 0."""
    from sbax.clustering import Clusterer, ClusteringOptions, StochasticClusteringOptions, camera_graph

    graph = camera_graph(scene.camera_index, scene.point_index, scene.num_cameras)
    options = ClusteringOptions(stochastic=StochasticClusteringOptions(max_cluster_size=spec.max_cluster_size))
    return np.asarray(Clusterer(options, graph, seed=spec.seed).next(0), dtype=np.int64)


def scene_data(scene: Scene, name: str = "", *, clustering: ClusteringSpec | None = None) -> SceneData:
    """Everything a picture needs from ``scene``; clusters only when ``clustering`` is given."""
    from sbax.projection import model_sign

    centres, axes = camera_poses(scene)
    errors = observation_errors(scene)
    n = scene.num_points
    pt, cam = np.asarray(scene.point_index, np.int64), np.asarray(scene.camera_index, np.int64)
    camera_labels = point_labels = None
    if clustering is not None:
        camera_labels = camera_clusters(scene, clustering) if scene.num_cameras else np.zeros(0, np.int64)
        point_labels = majority_labels(pt, cam, camera_labels, n)
    return SceneData(
        name=name,
        camera_model=str(scene.camera_model),
        centres=centres,
        camera_axes=axes,
        view_sign=model_sign(scene.camera_model),
        points=np.asarray(scene.points, dtype=np.float64),
        observation_errors=errors,
        point_errors=point_mean_errors(pt, errors, n),
        track_lengths=np.bincount(pt, minlength=n),
        camera_labels=camera_labels,
        point_labels=point_labels,
    )


def decimation(num: int, max_num: int | None, seed: int) -> np.ndarray | None:
    """Sorted indices of a seeded uniform sample of ``max_num`` of ``num`` items; None: keep all."""
    if max_num is None or max_num <= 0 or num <= max_num:
        return None
    return np.sort(np.random.default_rng(seed).choice(num, size=max_num, replace=False))


def robust_bounds(point_sets: list[np.ndarray], camera_sets: list[np.ndarray], *,
                  quantile: float = 0.02, pad: float = 0.25, margin: float = 0.03) -> np.ndarray:
    """Axis box [2, 3] holding every finite camera centre and the central ``1 − 2·quantile`` of
    the finite points on each axis widened by ``pad`` of its span on each side (a few far
    outliers, which BAL files have, would otherwise shrink the scene to a dot), plus ``margin``."""
    parts = []
    pts = [p[np.isfinite(p).all(1)] for p in point_sets]
    pts = [p for p in pts if p.size]
    if pts:
        lo, hi = np.quantile(np.concatenate(pts), [quantile, 1 - quantile], axis=0)
        parts.append(np.stack([lo - pad * (hi - lo), hi + pad * (hi - lo)]))
        allp = np.concatenate(pts)
        parts[-1] = np.stack([np.maximum(parts[-1][0], allp.min(0)), np.minimum(parts[-1][1], allp.max(0))])
    cams = [c[np.isfinite(c).all(1)] for c in camera_sets]
    cams = [c for c in cams if c.size]
    if cams:
        allc = np.concatenate(cams)
        parts.append(np.stack([allc.min(0), allc.max(0)]))
    if not parts:
        return np.array([[-1.0] * 3, [1.0] * 3])
    lo = np.min([p[0] for p in parts], axis=0)
    hi = np.max([p[1] for p in parts], axis=0)
    span = hi - lo
    size = max(float(span.max()), 1e-9)
    span = np.maximum(span, 1e-3 * size)  # a flat scene still gets a box
    mid = 0.5 * (lo + hi)
    half = 0.5 * span * (1 + 2 * margin)
    return np.stack([mid - half, mid + half])


def frustum_size(centres: np.ndarray, bounds: np.ndarray) -> float:
    """The frustum depth: 0.8 × the median distance from a camera to its nearest neighbour,
    kept within 1 % and 5 % of the scene's extent."""
    extent = float((bounds[1] - bounds[0]).max())
    c = centres[np.isfinite(centres).all(1)]
    if c.shape[0] < 2:
        return 0.03 * extent
    from scipy.spatial import cKDTree

    d, _ = cKDTree(c).query(c, k=2)
    spacing = float(np.median(d[:, 1]))
    return float(np.clip(0.8 * spacing, 0.01 * extent, 0.05 * extent))


def frustum_segments(centres: np.ndarray, axes: np.ndarray, view_sign: float, size: float,
                     aspect: float = 4 / 3) -> np.ndarray:
    """Segments [m, 8, 2, 3]: apex to the four corners, then the image rectangle."""
    h = 0.35 * size
    w = h * aspect
    corners_cam = np.array([[-w, -h], [w, -h], [w, h], [-w, h]])
    corners_cam = np.concatenate([corners_cam, np.full((4, 1), view_sign * size)], axis=1)  # [4, 3]
    corners = centres[:, None, :] + np.einsum("cj,mjk->mck", corners_cam, axes)  # Rᵀ x: [m, 4, 3]
    apex = np.broadcast_to(centres[:, None, :], corners.shape)
    rim = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)  # [m, 4, 2, 3]
    spokes = np.stack([apex, corners], axis=2)
    return np.concatenate([spokes, rim], axis=1)


def polyline_with_gaps(segments: np.ndarray) -> np.ndarray:
    """[s, 2, 3] segments as one polyline [3s, 3]: each segment's ends, then a NaN gap row."""
    s = segments.reshape(-1, 2, 3)
    out = np.full((s.shape[0], 3, 3), np.nan)
    out[:, :2] = s
    return out.reshape(-1, 3)


def principal_frame(point_sets: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean [3] and principal axes [3, 3] (rows, largest variance first) of the finite points in
    the central 98 % box; signs fixed so that each axis's largest component is positive."""
    pts = np.concatenate([p[np.isfinite(p).all(1)] for p in point_sets] or [np.zeros((0, 3))])
    if pts.shape[0] < 3:
        return (pts.mean(0) if pts.size else np.zeros(3)), np.eye(3)
    lo, hi = np.quantile(pts, [0.01, 0.99], axis=0)
    inner = pts[((pts >= lo) & (pts <= hi)).all(1)]
    if inner.shape[0] < 3:
        inner = pts
    mean = inner.mean(0)
    _, _, vt = np.linalg.svd(inner - mean, full_matrices=False)
    vt = vt * np.sign(vt[np.arange(3), np.abs(vt).argmax(1)])[:, None]
    if np.linalg.det(vt) < 0:
        vt[2] = -vt[2]
    return mean, vt
