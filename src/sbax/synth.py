"""Synthetic bundle-adjustment scenes with realistic structure, and their perturbation.

:func:`generate_scene` builds a BAL/Snavely :class:`~sbax.io.scene.Scene` (``x_cam = R(w) X + t``,
the camera looking down -z, ``p = -x_cam.xy / x_cam.z``, observation ``f (1 + k1|p|^2 + k2|p|^4) p``
in centred image coordinates, y up) whose parameters are the ground truth and whose
observations are the true projections plus Gaussian pixel noise (and optional outliers), so the
true scene has a mean squared residual of about ``pixel_noise**2`` per coordinate.

Two kinds of scene (:class:`SceneKind`):

* ``SEQUENTIAL`` (KITTI / ladybug style): a vehicle drives along a smooth road (slow random
  curvature plus a few turns), cameras every ``camera_spacing`` metres look forward with small
  yaw/pitch/roll jitter; points lie on building facades along both sides of the road (buildings
  of random length and height, with gaps) and on the road surface. Each camera sees the points
  ahead of it, so the camera co-visibility graph is banded in camera index.
* ``COMMUNITY`` (1DSfM Internet photo collection style): ``num_landmarks`` buildings
  (superellipse cylinders, from round towers to boxes) with textured walls; a Zipf-distributed
  number of cameras per landmark (a few big communities, many small); each landmark's size grows
  with its number of cameras, so a big site is photographed part by part. Cameras are tourists
  (mostly at eye height, some elevated) aiming at a point of the wall (often at one of a few
  "hotspots") from log-normally distributed distances and varied directions. Neighbouring
  landmarks are placed in a tree and ``link_cameras`` cameras per tree edge look at the gap
  between two landmarks and see both: few links between communities, and a connected graph.

Visibility is geometric (in front of the camera, projection inside the image, within
``max_range``, surface normal facing the camera) followed by detection dropout: camera ``j``
detects visible point ``i`` with probability
``min(1, lam * w_i * cos(theta_ij) * min(1, d0_j / d_ij) / sqrt(V_i))`` where ``w_i`` is a
per-point distinctiveness drawn from a Pareto law (with the uneven coverage ``V_i``, the number
of the group's cameras that could see the point, this gives the long-tailed track-length
distribution; dividing by ``sqrt(V_i)`` keeps rarely covered points from being mostly lost),
``theta_ij`` the viewing angle from the surface normal, ``d0_j`` a distance scale of the camera's
site, and ``lam`` is calibrated per camera group (landmark / whole sequence) so that the mean
number of observations per point of the group that its cameras can see is about
``mean_track_length``. Points seen fewer than ``min_track_length`` times and cameras with fewer
than ``min_camera_observations`` observations are then dropped (repeatedly, until every camera
and point left satisfies both) and the rest renumbered; so the output has somewhat fewer points
(and possibly cameras) than the spec asks for.

Visibility is computed against a spatial grid: each camera only tests the points in the grid
cells that overlap a ball around what it looks at, in chunks of bounded size, so scenes of
BAL-final size (14k cameras, 4.5M points, 29M observations) generate in bounded memory.

Everything is drawn from one ``numpy.random.Generator`` seeded with ``spec.seed`` in a fixed
order: the same spec gives bit-identical output.

``scene.extras["synth"]`` holds ``{"spec": spec.name, "camera_group": int64[m]}`` (the landmark
of each camera for community scenes, 0 for sequential ones); writers ignore it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import numbers
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from sbax.io.rotations import (
    angle_axis_to_quaternion,
    angle_axis_to_rotation_matrix,
    quaternion_product,
    quaternion_to_angle_axis,
    rotation_matrix_to_angle_axis,
)
from sbax.io.scene import CameraModel, Scene

__all__ = ["NAMED_SPECS", "SceneKind", "SynthSpec", "generate_scene", "perturb_scene"]

# Candidate (camera, point) pairs tested at once; bounds the working memory of visibility.
_PAIR_CHUNK = 2_000_000
# Grid cells enumerated at once when building candidate lists.
_CELL_CHUNK = 2_000_000
_NEAR = 0.1  # metres: minimum depth in front of a camera
_FACING_COS = 0.12  # a surface seen at more than ~83 degrees from its normal is not detected
_EDGE_MARGIN = 1.0
_COVERAGE_DAMPING = 0.5  # pixels kept clear of the image border by the true projections


class SceneKind(StrEnum):
    SEQUENTIAL = "sequential"
    COMMUNITY = "community"


@dataclass(frozen=True, kw_only=True)
class SynthSpec:
    """What :func:`generate_scene` builds. Lengths are in metres, image sizes in pixels.

    ``num_cameras`` and ``num_points`` are what is generated; the scene keeps the cameras and
    points that pass ``min_camera_observations`` / ``min_track_length``.
    """

    kind: SceneKind
    num_cameras: int
    num_points: int
    seed: int = 0
    image_width: int = 1024
    image_height: int = 768
    focal_length: float = 800.0  # pixels
    focal_jitter: float = 0.05  # per camera f = focal_length * (1 + U(-jitter, jitter))
    k1: float = 0.0  # mean radial distortion (BAL convention, normalised coordinates)
    k2: float = 0.0
    k1_sigma: float = 0.02  # per camera k1 ~ N(k1, k1_sigma)
    k2_sigma: float = 0.002
    pixel_noise: float = 0.5  # standard deviation per coordinate, pixels
    outlier_fraction: float = 0.0  # fraction of observations displaced by N(0, outlier_sigma)
    outlier_sigma: float = 100.0
    max_range: float = 60.0  # metres: no point is observed from further away
    mean_track_length: float = 5.0  # target observations per generated point (before filtering)
    min_track_length: int = 2
    min_camera_observations: int = 10
    distinctiveness_alpha: float = 1.6  # Pareto exponent of the per-point distinctiveness
    # sequential
    camera_spacing: float = 1.0  # metres between consecutive cameras
    # community
    num_landmarks: int = 8
    landmark_exponent: float = 1.1  # Zipf exponent of the cameras-per-landmark law
    covisibility: float = 30.0  # mean cameras whose view covers a wall point (sets site size)
    link_cameras: int = 2  # cameras per link that see two neighbouring landmarks

    def __post_init__(self):
        if isinstance(self.kind, str) and not isinstance(self.kind, SceneKind):
            try:
                object.__setattr__(self, "kind", SceneKind(self.kind.lower()))
            except ValueError:
                pass  # validate() names the field
        self.validate()

    def validate(self) -> None:
        """Raises ``ValueError`` naming the first bad field."""

        def fail(name, why):
            raise ValueError(f"SynthSpec.{name}: {why} (got {getattr(self, name)!r})")

        if not isinstance(self.kind, SceneKind):
            fail("kind", f"must be one of {[k.value for k in SceneKind]}")
        ints = {
            "num_cameras": 2, "num_points": 1, "image_width": 2, "image_height": 2,
            "min_track_length": 1, "min_camera_observations": 1, "num_landmarks": 1,
            "link_cameras": 0,
        }
        for name, low in ints.items():
            v = getattr(self, name)
            if not isinstance(v, numbers.Integral) or isinstance(v, bool):
                fail(name, "must be an integer")
            if v < low:
                fail(name, f"must be at least {low}")
        if not isinstance(self.seed, numbers.Integral) or isinstance(self.seed, bool) or self.seed < 0:
            fail("seed", "must be a non-negative integer")
        positive = ("focal_length", "max_range", "mean_track_length", "distinctiveness_alpha",
                    "camera_spacing", "covisibility")
        non_negative = ("focal_jitter", "k1_sigma", "k2_sigma", "pixel_noise", "outlier_sigma",
                        "landmark_exponent")
        for name in positive + non_negative + ("k1", "k2", "outlier_fraction"):
            v = getattr(self, name)
            if not isinstance(v, numbers.Real) or isinstance(v, bool) or not math.isfinite(v):
                fail(name, "must be a finite number")
        for name in positive:
            if getattr(self, name) <= 0:
                fail(name, "must be positive")
        for name in non_negative:
            if getattr(self, name) < 0:
                fail(name, "must be non-negative")
        if self.focal_jitter >= 0.5:
            fail("focal_jitter", "must be below 0.5")
        if not 0.0 <= self.outlier_fraction <= 1.0:
            fail("outlier_fraction", "must be in [0, 1]")
        if abs(self.k1) > 0.5:
            fail("k1", "must be within [-0.5, 0.5]")
        if abs(self.k2) > 0.5:
            fail("k2", "must be within [-0.5, 0.5]")
        if self.kind == SceneKind.COMMUNITY and self.num_cameras < 3 * self.num_landmarks + self.link_cameras * (
            self.num_landmarks - 1
        ):
            fail("num_cameras", "a community scene needs at least 3 cameras per landmark plus the link cameras")

    @property
    def name(self) -> str:
        """A stable name: ``{kind}-{cameras}c-{points}p-s{seed}``, plus ``-h`` and a short
        digest of the other fields when any differs from its default."""
        base = f"{self.kind.value}-{self.num_cameras}c-{self.num_points}p-s{self.seed}"
        changed = []
        for f in dataclasses.fields(self):
            if f.name in ("kind", "num_cameras", "num_points", "seed"):
                continue
            v = getattr(self, f.name)
            if v != f.default:
                changed.append(f"{f.name}={v!r}")
        if not changed:
            return base
        digest = hashlib.sha1(";".join(changed).encode()).hexdigest()[:8]
        return f"{base}-h{digest}"


NAMED_SPECS: dict[str, SynthSpec] = {
    # ~50 cameras, ~45k observations.
    "sequential-50": SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=50, num_points=10_000),
    # ~1000 cameras, ~1M observations.
    "sequential-1000": SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=1000, num_points=225_000),
    # ~3000 cameras, ~3M observations: where memory, not time, is the question (ddlm vs LM).
    "sequential-3000": SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=3000, num_points=675_000),
    # >=2000 cameras, ~300k observations: solves on 2 cores.
    "community-2000": SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=2100, num_points=80_000,
                                num_landmarks=16, mean_track_length=3.5),
    "community-5000": SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=5000, num_points=320_000,
                                num_landmarks=24, mean_track_length=4.5),
    # The size of BAL final-13682: 13682 cameras, 4456117 points, 28987644 observations.
    "bal-final-size": SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=13_700, num_points=5_650_000,
                                num_landmarks=48, mean_track_length=5.3),
}


# --------------------------------------------------------------------------------------------
# Rotations and cameras


def _look_rotations(look: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """World-to-camera rotation matrices [m, 3, 3] of cameras looking along ``look`` (down -z),
    image y up towards world +z, rolled by ``roll`` radians."""
    v = look / np.linalg.norm(look, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(v, up)
    norm = np.linalg.norm(right, axis=1, keepdims=True)
    degenerate = norm[:, 0] < 1e-6
    if degenerate.any():  # looking straight up or down: any right vector will do
        right[degenerate] = np.cross(v[degenerate], np.array([1.0, 0.0, 0.0]))
        norm = np.linalg.norm(right, axis=1, keepdims=True)
    right /= norm
    cam_up = np.cross(right, v)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, cam_up = c * right + s * cam_up, c * cam_up - s * right
    return np.stack([right, cam_up, -v], axis=1)


class _Cameras:
    """True cameras plus what visibility needs: centres, matrices, a ball around what each one
    looks at, a distance scale for detection and a group for calibration."""

    def __init__(self, rotvec, centre, focal, k1, k2, ball_centre, ball_radius, d0, group):
        self.rotvec = rotvec
        self.R = angle_axis_to_rotation_matrix(rotvec)  # the matrices of the stored rotations
        self.centre = centre
        self.t = -np.einsum("mij,mj->mi", self.R, centre)
        self.focal, self.k1, self.k2 = focal, k1, k2
        self.ball_centre, self.ball_radius = ball_centre, ball_radius  # ball centres lie on the optical axes
        self.ball_offset = np.linalg.norm(ball_centre - centre, axis=1)
        self.d0 = d0
        self.group = group

    @property
    def m(self) -> int:
        return self.rotvec.shape[0]


def _make_cameras(spec, rng, centre, look, roll, ball_centre, ball_radius, d0, group) -> _Cameras:
    m = centre.shape[0]
    R = _look_rotations(look, roll)
    rotvec = rotation_matrix_to_angle_axis(R)
    focal = spec.focal_length * (1.0 + spec.focal_jitter * rng.uniform(-1.0, 1.0, m))
    k1 = spec.k1 + spec.k1_sigma * rng.standard_normal(m)
    k2 = spec.k2 + spec.k2_sigma * rng.standard_normal(m)
    # Keep the distortion monotonic over the whole image: d/drho (rho r(rho)) > 0.3.
    rho2 = ((spec.image_width / 2) ** 2 + (spec.image_height / 2) ** 2) / focal**2 * 1.5
    k1 = np.clip(k1, -0.45, 0.45)
    k2 = np.clip(k2, -0.1, 0.1)
    deriv = 1 + 3 * k1 * rho2 + 5 * k2 * rho2**2
    bad = deriv < 0.3
    k1 = np.where(bad, 0.0, k1)
    k2 = np.where(bad, 0.0, k2)
    return _Cameras(rotvec, centre, focal, k1, k2, ball_centre, ball_radius, d0, group)


# --------------------------------------------------------------------------------------------
# Points and the spatial grid


class _Points:
    def __init__(self, xyz, normal, weight, order_key, group):
        self.xyz, self.normal, self.weight, self.order_key = xyz, normal, weight, order_key
        self.group = group  # the camera group whose calibration counts this point

    @property
    def n(self) -> int:
        return self.xyz.shape[0]

    def take(self, idx):
        return _Points(self.xyz[idx], self.normal[idx], self.weight[idx], self.order_key[idx], self.group[idx])


class _Grid:
    """Points sorted by cell of a uniform 3D grid; candidate lists by ball queries."""

    def __init__(self, xyz: np.ndarray, cell: float):
        self.cell = float(cell)
        self.origin = xyz.min(axis=0) - 0.5 * self.cell
        ijk = np.floor((xyz - self.origin) / self.cell).astype(np.int64)
        self.dims = ijk.max(axis=0) + 1
        key = ijk[:, 0] + self.dims[0] * (ijk[:, 1] + self.dims[1] * ijk[:, 2])
        self.order = np.argsort(key, kind="stable")
        self.keys, self.starts, self.counts = np.unique(key[self.order], return_index=True, return_counts=True)

    def cell_lists(self, centre: np.ndarray, radius: np.ndarray):
        """For balls (one per camera), the non-empty cells overlapping each ball's bounding box:
        (ball index, first point, point count) per cell, ball-major. Points index the sorted order."""
        lo = np.floor((centre - radius[:, None] - self.origin) / self.cell).astype(np.int64)
        hi = np.floor((centre + radius[:, None] - self.origin) / self.cell).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, self.dims - 1)
        ext = np.maximum(hi - lo + 1, 0)
        ncell = ext.prod(axis=1)
        total = int(ncell.sum())
        ball = np.repeat(np.arange(centre.shape[0]), ncell)
        k = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(ncell) - ncell, ncell)
        ex = ext[ball]
        lb = lo[ball]
        ix = k % ex[:, 0]
        k //= ex[:, 0]
        iy = k % ex[:, 1]
        iz = k // ex[:, 1]
        key = (lb[:, 0] + ix) + self.dims[0] * ((lb[:, 1] + iy) + self.dims[1] * (lb[:, 2] + iz))
        pos = np.searchsorted(self.keys, key)
        pos = np.minimum(pos, self.keys.size - 1)
        hit = self.keys[pos] == key
        pos = pos[hit]
        return ball[hit], self.starts[pos], self.counts[pos]


def _ragged_arange(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + c) for each (s, c)."""
    total = int(counts.sum())
    offsets = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) + np.repeat(starts - offsets, counts)


def _project(cams: _Cameras, xyz: np.ndarray, cam: np.ndarray, pt: np.ndarray):
    """Camera-frame coordinates and image projections of pairs. Returns (x_cam [n,3], obs [n,2], rho2)."""
    X = xyz[pt]
    R = cams.R[cam]
    x = np.einsum("nij,nj->ni", R, X) + cams.t[cam]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = x[:, :2] / -x[:, 2:3]
        rho2 = np.einsum("ni,ni->n", p, p)
        scale = cams.focal[cam] * (1.0 + rho2 * (cams.k1[cam] + cams.k2[cam] * rho2))
        return x, p * scale[:, None], rho2


def _calibrate(score: np.ndarray, target: float) -> float:
    """lam such that sum(min(1, lam * score)) is about ``target`` (all pairs if that is impossible)."""
    if score.size == 0 or target <= 0:
        return 0.0
    if target >= score.size:
        return float(1.0 / score.min()) * 1.000001
    step = max(1, score.size // 200_000)  # a spread-out subsample is plenty
    sub = score[::step].astype(np.float64)
    target = target * sub.size / score.size
    lo, hi = math.log(1e-12 / sub.max()), math.log(1.0 / sub.min())
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.minimum(1.0, math.exp(mid) * sub).sum() < target:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def _camera_batches(grid: _Grid, cams: _Cameras, cam_ids: np.ndarray):
    """Yields, per camera of ``cam_ids``, its candidate points (in sorted grid order): the
    points of the grid cells overlapping its ball. Cell lists are built for batches of cameras
    at once (bounded number of cells)."""
    r = cams.ball_radius[cam_ids]
    ncell_est = np.prod(np.minimum(2 * r[:, None] / grid.cell + 2, grid.dims[None, :]), axis=1)
    batch_of = np.floor(np.cumsum(ncell_est) / _CELL_CHUNK).astype(np.int64)
    for batch in np.split(cam_ids, np.flatnonzero(np.diff(batch_of)) + 1):
        ball, start, count = grid.cell_lists(cams.ball_centre[batch], cams.ball_radius[batch])
        bounds = np.searchsorted(ball, np.arange(batch.size + 1))
        for k in range(batch.size):  # O(cameras), vectorised over the camera's candidates
            lo, hi = bounds[k], bounds[k + 1]
            if lo < hi:
                yield int(batch[k]), _ragged_arange(start[lo:hi], count[lo:hi])


def _visible_from(spec, cams: _Cameras, soa, j: int, idx: np.ndarray):
    """The candidates ``idx`` that camera ``j`` sees, and their detection scores. ``soa`` holds
    the point arrays one coordinate at a time (x, y, z, nx, ny, nz, n.X, weight)."""
    px, py, pz, nx, ny, nz, ndx, weight = soa
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = cams.R[j].tolist()
    c0, c1, c2 = cams.centre[j].tolist()
    f, k1, k2 = float(cams.focal[j]), float(cams.k1[j]), float(cams.k2[j])
    half_w = spec.image_width / 2 - _EDGE_MARGIN
    half_h = spec.image_height / 2 - _EDGE_MARGIN
    rho2_max = ((spec.image_width / 2) ** 2 + (spec.image_height / 2) ** 2) / f**2 * 1.5
    r_min = max(0.1, 1.0 - abs(k1) * rho2_max - abs(k2) * rho2_max**2)  # r(rho) >= r_min inside
    tan_x, tan_y = half_w / (f * r_min), half_h / (f * r_min)
    # The ball, in camera coordinates: centre (0, 0, -view), radius ball_r.
    view = float(cams.ball_offset[j])
    ball_r2 = float(cams.ball_radius[j]) ** 2

    dx = np.take(px, idx) - c0
    dy = np.take(py, idx) - c1
    dz = np.take(pz, idx) - c2
    xc = r00 * dx + r01 * dy + r02 * dz
    yc = r10 * dx + r11 * dy + r12 * dz
    depth = -(r20 * dx + r21 * dy + r22 * dz)
    dist2 = dx * dx + dy * dy + dz * dz
    ok = (depth > _NEAR) & (dist2 < spec.max_range**2)
    ok &= dist2 - 2 * view * depth < ball_r2 - view * view
    ok &= np.abs(xc) <= tan_x * depth
    ok &= np.abs(yc) <= tan_y * depth
    sel = np.flatnonzero(ok)
    idx = idx[sel]
    xc, yc, depth, dist2 = xc[sel], yc[sel], depth[sel], dist2[sel]
    # Facing: n . (C - X) > cos * |C - X|, with n . X precomputed per point.
    facing = np.take(nx, idx) * c0 + np.take(ny, idx) * c1 + np.take(nz, idx) * c2 - np.take(ndx, idx)
    ok = (facing > 0) & (facing * facing > _FACING_COS**2 * dist2)
    # Exact projection test.
    qx = xc / depth
    qy = yc / depth
    rho2 = qx * qx + qy * qy
    scale = f * (1.0 + rho2 * (k1 + k2 * rho2))
    ok &= (np.abs(scale * qx) <= half_w) & (np.abs(scale * qy) <= half_h) & (rho2 <= rho2_max)
    ok &= 1 + rho2 * (3 * k1 + 5 * k2 * rho2) > 0
    sel = np.flatnonzero(ok)
    dist = np.sqrt(dist2[sel])
    idx = idx[sel]
    score = np.take(weight, idx) * (facing[sel] / dist) * np.minimum(1.0, float(cams.d0[j]) / dist)
    return idx, score


def _observe(spec, rng, cams: _Cameras, pts: _Points, cell: float, num_groups: int):
    """Visible and detected (camera, point) pairs (original point indices), camera-major.
    Detection is calibrated per camera group for ``mean_track_length`` observations per point
    of the group that the group's cameras can see."""
    grid = _Grid(pts.xyz, cell)
    sorted_pts = pts.take(grid.order)
    xyz, nrm = sorted_pts.xyz, sorted_pts.normal
    soa = tuple(np.ascontiguousarray(a) for a in (
        xyz[:, 0], xyz[:, 1], xyz[:, 2], nrm[:, 0], nrm[:, 1], nrm[:, 2],
        np.einsum("ni,ni->n", nrm, xyz), sorted_pts.weight))
    kept_cam, kept_pt = [], []
    for g in range(num_groups):
        ids = np.flatnonzero(cams.group == g)
        cs, ps, ss = [], [], []
        for j, idx in _camera_batches(grid, cams, ids):
            p, s = _visible_from(spec, cams, soa, j, idx)
            cs.append(np.full(p.size, j, np.int32))
            ps.append(p.astype(np.int32))
            ss.append(s.astype(np.float32))
        if not cs:
            continue
        c = np.concatenate(cs)
        p = np.concatenate(ps)
        s = np.concatenate(ss)
        del cs, ps, ss
        coverage = np.bincount(p, minlength=pts.n)
        seen = np.count_nonzero(coverage[sorted_pts.group == g])
        if _COVERAGE_DAMPING:  # points that many cameras could see are detected less often each
            s = s * (coverage[p].astype(np.float32) ** np.float32(-_COVERAGE_DAMPING))
        del coverage
        lam = _calibrate(s, spec.mean_track_length * seen)
        keep = np.empty(s.size, bool)
        for lo in range(0, s.size, _PAIR_CHUNK):
            hi = min(s.size, lo + _PAIR_CHUNK)
            keep[lo:hi] = rng.random(hi - lo) < np.minimum(1.0, lam * s[lo:hi].astype(np.float64))
        kept_cam.append(c[keep])
        kept_pt.append(grid.order[p[keep]].astype(np.int32))
        del c, p, s, keep
    if not kept_cam:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(kept_cam).astype(np.int64), np.concatenate(kept_pt).astype(np.int64)


def _pareto(rng, alpha: float, n: int) -> np.ndarray:
    return (1.0 - rng.random(n)) ** (-1.0 / alpha)


def _smooth_noise(rng, n: int, width: float) -> np.ndarray:
    """Unit-variance Gaussian noise smoothed over ``width`` samples (a Gaussian kernel)."""
    width = max(width, 1.0)
    half = int(math.ceil(3 * width))
    kern = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    kern /= np.sqrt((kern**2).sum())
    noise = rng.standard_normal(n + 2 * half)
    return np.convolve(noise, kern, mode="valid")[:n]


# --------------------------------------------------------------------------------------------
# Sequential scenes


def _sequential(spec: SynthSpec, rng):
    m = spec.num_cameras
    R = spec.max_range
    length = (m - 1) * spec.camera_spacing
    s_lo, s_hi = 0.0, length + 0.6 * R
    ds = 0.5
    s_grid = np.arange(s_lo, s_hi + ds, ds)
    ng = s_grid.size
    # Curvature: gentle wander plus a few turns of 30-90 degrees spread over ~20 m.
    kappa = 0.004 * _smooth_noise(rng, ng, 30.0 / ds)
    nturn = rng.poisson((s_hi - s_lo) / 300.0)
    turn_at = rng.uniform(s_lo, s_hi, nturn)
    turn_angle = rng.choice([-1.0, 1.0], nturn) * np.radians(rng.uniform(30.0, 90.0, nturn))
    spread = int(20.0 / ds)
    delta = np.zeros(ng)
    np.add.at(delta, np.clip(((turn_at - s_lo) / ds).astype(np.int64), 0, ng - 1), turn_angle / (spread * ds))
    kappa = kappa + np.convolve(delta, np.ones(spread), mode="same")
    heading = rng.uniform(0, 2 * np.pi) + np.cumsum(kappa) * ds
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1) * ds, axis=0)

    def path(s):
        return np.stack([np.interp(s, s_grid, xy[:, 0]), np.interp(s, s_grid, xy[:, 1])], axis=1)

    def normal(s):
        h = np.interp(s, s_grid, heading)
        return np.stack([-np.sin(h), np.cos(h)], axis=1)

    half_width = np.clip(7.0 + 1.5 * _smooth_noise(rng, 2 * ng, 40.0 / ds), 4.0, 12.0).reshape(2, ng)

    # Buildings on each side: consecutive segments of random length and height, some empty.
    nseg = int((s_hi - s_lo) / 8.0) + 2
    seg_len = rng.uniform(8.0, 30.0, (2, nseg))
    seg_end = s_lo + np.cumsum(seg_len, axis=1)
    seg_h = rng.uniform(4.0, 15.0, (2, nseg)) * (rng.random((2, nseg)) > 0.15)
    seg_start = seg_end - seg_len
    seg_len_clipped = np.clip(np.minimum(seg_end, s_hi) - seg_start, 0.0, None)
    area = (seg_len_clipped * seg_h).ravel()

    n = spec.num_points
    n_ground = int(round(0.15 * n))
    n_facade = n - n_ground
    seg = np.searchsorted(np.cumsum(area), rng.random(n_facade) * area.sum(), side="right")
    seg = np.minimum(seg, area.size - 1)
    side = seg // nseg  # 0: left (+normal), 1: right
    s_f = seg_start.ravel()[seg] + rng.random(n_facade) * seg_len_clipped.ravel()[seg]
    z_f = rng.random(n_facade) * seg_h.ravel()[seg]
    w_f = np.where(side == 0, np.interp(s_f, s_grid, half_width[0]), np.interp(s_f, s_grid, half_width[1]))
    w_f = w_f + 0.05 * rng.standard_normal(n_facade)
    sign = np.where(side == 0, 1.0, -1.0)
    nf = normal(s_f)
    facade_xy = path(s_f) + (sign * w_f)[:, None] * nf
    facade_n = np.concatenate([-(sign[:, None] * nf), np.zeros((n_facade, 1))], axis=1)

    s_g = rng.uniform(s_lo, s_hi, n_ground)
    lat = rng.uniform(-1.0, 1.0, n_ground)
    w_g = np.where(lat > 0, np.interp(s_g, s_grid, half_width[0]), np.interp(s_g, s_grid, half_width[1]))
    ground_xy = path(s_g) + (lat * w_g)[:, None] * normal(s_g)

    xyz = np.concatenate([
        np.concatenate([facade_xy, z_f[:, None]], axis=1),
        np.concatenate([ground_xy, 0.01 * rng.standard_normal((n_ground, 1))], axis=1),
    ])
    nrm = np.concatenate([facade_n, np.tile([0.0, 0.0, 1.0], (n_ground, 1))])
    weight = _pareto(rng, spec.distinctiveness_alpha, n)
    order_key = np.concatenate([s_f, s_g])  # points numbered along the road
    pts = _Points(xyz, nrm, weight, order_key, np.zeros(n, np.int64))

    # Cameras: driving on the right lane, looking forward.
    s_c = np.arange(m) * spec.camera_spacing + 0.05 * spec.camera_spacing * rng.uniform(-1, 1, m)
    centre = np.concatenate([path(s_c) - 1.5 * normal(s_c), (1.65 + 0.02 * rng.standard_normal(m))[:, None]], axis=1)
    yaw = np.interp(s_c, s_grid, heading) + np.radians(1.0) * rng.standard_normal(m)
    pitch = np.radians(-2.0 + 0.5 * rng.standard_normal(m))
    look = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], axis=1)
    roll = np.radians(0.5) * rng.standard_normal(m)
    ball_centre = centre + 0.5 * R * look
    ball_radius = np.full(m, 0.6 * R)
    cams = _make_cameras(spec, rng, centre, look, roll, ball_centre, ball_radius,
                         d0=np.full(m, 15.0), group=np.zeros(m, np.int64))
    return cams, pts, 0.15 * R, 1


# --------------------------------------------------------------------------------------------
# Community scenes

_POLY = 1024  # samples of each landmark's outline


def _outline(p: float, ratio: float) -> np.ndarray:
    """Unit superellipse |x|^p + |y/ratio|^p = 1, resampled uniformly in arc length (_POLY, 2), counter-clockwise."""
    th = np.linspace(0.0, 2 * np.pi, 8 * _POLY, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    xy = np.stack([np.sign(c) * np.abs(c) ** (2 / p), ratio * np.sign(s) * np.abs(s) ** (2 / p)], axis=1)
    closed = np.concatenate([xy, xy[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, cum[-1], _POLY, endpoint=False)
    return np.stack([np.interp(u, cum, closed[:, 0]), np.interp(u, cum, closed[:, 1])], axis=1)


def _on_outline(poly: np.ndarray, lm: np.ndarray, u: np.ndarray):
    """Positions and outward normals at arc-length fractions ``u`` of landmark outlines ``poly[lm]``."""
    x = (u % 1.0) * _POLY
    i = np.minimum(x.astype(np.int64), _POLY - 1)
    frac = (x - i)[:, None]
    a = poly[lm, i]
    b = poly[lm, (i + 1) % _POLY]
    pos = a + frac * (b - a)
    tang = b - a
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    return pos, np.stack([tang[:, 1], -tang[:, 0]], axis=1)


def _community(spec: SynthSpec, rng):
    R = spec.max_range
    L = spec.num_landmarks
    m = spec.num_cameras
    n_link = spec.link_cameras * (L - 1)
    regular = m - n_link
    zipf = (np.arange(L) + 1.0) ** (-spec.landmark_exponent)
    cams_per = 3 + rng.multinomial(regular - 3 * L, zipf / zipf.sum())
    # Site size: a camera at distance d covers about d^2 W H / f^2 of wall.
    d_med = np.clip(4.0 * cams_per ** 0.25, 3.0, 0.3 * R)
    dist_sigma = 0.4
    footprint = spec.image_width * spec.image_height / spec.focal_length**2 * d_med**2 * math.exp(2 * dist_sigma**2)
    area = cams_per * footprint / spec.covisibility
    height = np.clip(np.sqrt(area / 4.0), 2.0, 50.0)
    perimeter = area / height
    shape_p = rng.uniform(2.0, 6.0, L)
    ratio = rng.uniform(0.4, 1.0, L)
    angle = rng.uniform(0.0, 2 * np.pi, L)
    poly = np.empty((L, _POLY, 2))
    a_axis = np.empty(L)  # semi-axes a_axis and a_axis * ratio
    for j in range(L):  # O(landmarks), vectorised bodies
        unit = _outline(shape_p[j], ratio[j])
        closed = np.concatenate([unit, unit[:1]])
        a_axis[j] = perimeter[j] / np.linalg.norm(np.diff(closed, axis=0), axis=1).sum()
        ca, sa = math.cos(angle[j]), math.sin(angle[j])
        poly[j] = (unit * a_axis[j]) @ np.array([[ca, sa], [-sa, ca]])
    circum = np.linalg.norm(poly, axis=2).max(axis=1)

    # Layout: a tree; each landmark next to an earlier one with a gap of 25-45% of the range.
    centre = np.zeros((L, 2))
    parent = np.full(L, -1)
    link_a = np.zeros((L, 2))
    link_b = np.zeros((L, 2))
    sub = slice(None, None, 8)
    for j in range(1, L):  # O(landmarks^2) small vectorised checks
        gap = rng.uniform(0.25, 0.45) * R
        for attempt in range(64):
            par = int(rng.integers(0, j))
            th = rng.uniform(0, 2 * np.pi)
            direction = np.array([math.cos(th), math.sin(th)])
            dist = circum[par] + circum[j] + gap * (1 + attempt / 8)
            a = poly[par, sub] + centre[par]
            for _ in range(4):  # slide in until the outlines are about ``gap`` apart
                b = poly[j, sub] + centre[par] + dist * direction
                closest = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2).min())
                dist -= closest - gap * (1 + attempt / 8)
            b = poly[j, sub] + centre[par] + dist * direction
            closest = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2).min())
            c = centre[par] + dist * direction
            clear = np.linalg.norm(centre[:j] - c, axis=1) > circum[:j] + circum[j] + 0.05 * R
            clear[par] = closest > 0.5 * gap
            if clear.all():
                break
        centre[j], parent[j] = c, par
        a = poly[par] + centre[par]
        b = poly[j] + c
        dd = ((a[::4, None, :] - b[None, ::4, :]) ** 2).sum(axis=2)
        ia, ib = np.unravel_index(int(np.argmin(dd)), dd.shape)
        link_a[j], link_b[j] = a[4 * ia], b[4 * ib]

    # Regular cameras: aim at a wall point (often near a hotspot) from a log-normal distance.
    lm = np.repeat(np.arange(L), cams_per)
    nhot = 1 + rng.poisson(1.0, L)
    hot_u = [rng.random(k) for k in nhot]
    hot_z = [rng.uniform(0.1, 0.6, k) for k in nhot]
    hot_off = np.cumsum(nhot) - nhot
    hot_u = np.concatenate(hot_u)
    hot_z = np.concatenate(hot_z)
    mr = regular
    use_hot = rng.random(mr) < 0.6
    which = hot_off[lm] + (rng.random(mr) * nhot[lm]).astype(np.int64)
    u_t = np.where(use_hot, hot_u[which] + 0.03 * rng.standard_normal(mr), rng.random(mr))
    z_t = np.where(use_hot, hot_z[which] + 0.15 * rng.standard_normal(mr), rng.random(mr))
    z_t = np.clip(z_t, 0.02, 0.98) * height[lm]
    t_xy, t_n = _on_outline(poly, lm, u_t)
    t_xy = t_xy + centre[lm]
    phi = np.clip(np.radians(30.0) * rng.standard_normal(mr), -np.radians(75), np.radians(75))
    cphi, sphi = np.cos(phi), np.sin(phi)
    dir_h = np.stack([cphi * t_n[:, 0] - sphi * t_n[:, 1], sphi * t_n[:, 0] + cphi * t_n[:, 1]], axis=1)
    d = np.clip(d_med[lm] * np.exp(dist_sigma * rng.standard_normal(mr)), 1.0, 0.8 * R)
    elevated = rng.random(mr) < 0.2
    cam_z = np.where(elevated, 2.0 + rng.random(mr) * np.maximum(1.0, 1.2 * height[lm] - 2.0),
                     1.6 + 0.1 * rng.standard_normal(mr))
    target = np.concatenate([t_xy, z_t[:, None]], axis=1)

    # Link cameras: look at the gap between a landmark and its parent, from the side.
    child = np.repeat(np.arange(1, L), spec.link_cameras)
    nl = child.size
    gap_vec = link_b[child] - link_a[child]
    gap_len = np.maximum(np.linalg.norm(gap_vec, axis=1), 1e-3)
    perp = np.stack([-gap_vec[:, 1], gap_vec[:, 0]], axis=1) / gap_len[:, None]
    perp *= rng.choice([-1.0, 1.0], nl)[:, None]
    mid = 0.5 * (link_a[child] + link_b[child]) + 0.2 * gap_vec * rng.uniform(-1, 1, nl)[:, None]
    link_d = np.maximum(gap_len * rng.uniform(0.9, 1.3, nl), 3.0)
    link_h = np.minimum(height[child], height[parent[child]])
    link_target = np.concatenate([mid, (link_h * rng.uniform(0.2, 0.5, nl))[:, None]], axis=1)
    link_xy = mid + link_d[:, None] * perp
    link_z = 1.6 + 0.1 * rng.standard_normal(nl)

    # All cameras; move those that ended up inside a building towards their target.
    group = np.concatenate([lm, child])
    tgt = np.concatenate([target, link_target])
    pos_xy = np.concatenate([t_xy + d[:, None] * dir_h, link_xy])
    pos_z = np.concatenate([cam_z, link_z])
    aim_xy = tgt[:, :2]
    ca, sa = np.cos(angle), np.sin(angle)
    for _ in range(6):
        rel = pos_xy[:, None, :] - centre[None, :, :]
        lx = (rel[..., 0] * ca + rel[..., 1] * sa) / a_axis
        ly = (-rel[..., 0] * sa + rel[..., 1] * ca) / (a_axis * ratio)
        inside = ((np.abs(lx) ** shape_p + np.abs(ly) ** shape_p) < 1.05) & (pos_z[:, None] < height[None, :])
        bad = inside.any(axis=1)
        if not bad.any():
            break
        pos_xy[bad] = aim_xy[bad] + 0.5 * (pos_xy[bad] - aim_xy[bad])
    cam_centre = np.concatenate([pos_xy, pos_z[:, None]], axis=1)
    view = tgt - cam_centre
    view_d = np.linalg.norm(view, axis=1)
    look = view / view_d[:, None] + np.radians(4.0) * rng.standard_normal((m, 3))
    look /= np.linalg.norm(look, axis=1, keepdims=True)
    roll = np.radians(2.0) * rng.standard_normal(m)
    ball_centre = cam_centre + view_d[:, None] * look
    ball_radius = np.minimum(R, np.concatenate([0.9 * view_d[:mr] + 1.0, 1.3 * np.maximum(link_d, gap_len) + 1.0]))
    d0 = np.concatenate([d_med[lm], np.maximum(link_d, d_med[child])])
    cams = _make_cameras(spec, rng, cam_centre, look, roll, ball_centre, ball_radius, d0, group)

    # Points on the walls, as many per landmark as its area deserves.
    n = spec.num_points
    pts_per = rng.multinomial(n, area / area.sum())
    plm = np.repeat(np.arange(L), pts_per)
    p_xy, p_n = _on_outline(poly, plm, rng.random(n))
    p_xy = p_xy + centre[plm] + 0.02 * rng.standard_normal((n, 1)) * p_n
    p_z = rng.random(n) * height[plm]
    xyz = np.concatenate([p_xy, p_z[:, None]], axis=1)
    nrm = np.concatenate([p_n, np.zeros((n, 1))], axis=1)
    weight = _pareto(rng, spec.distinctiveness_alpha, n)
    pts = _Points(xyz, nrm, weight, np.arange(n, dtype=np.float64), plm)

    cell = max(0.5, 0.35 * float(np.median(ball_radius)))
    return cams, pts, cell, L


# --------------------------------------------------------------------------------------------


def generate_scene(spec: SynthSpec) -> Scene:
    """The scene of ``spec`` at its true parameters, with noisy observations. See the module
    docstring for the model."""
    spec.validate()
    rng = np.random.default_rng(spec.seed)
    if spec.kind == SceneKind.SEQUENTIAL:
        cams, pts, cell, groups = _sequential(spec, rng)
    else:
        cams, pts, cell, groups = _community(spec, rng)
    cam, pt = _observe(spec, rng, cams, pts, cell, groups)

    # Drop short tracks and weak cameras until both conditions hold.
    keep = np.ones(cam.size, bool)
    while True:
        track = np.bincount(pt[keep], minlength=pts.n)
        per_cam = np.bincount(cam[keep], minlength=cams.m)
        new = keep & (track[pt] >= spec.min_track_length) & (per_cam[cam] >= spec.min_camera_observations)
        if np.array_equal(new, keep):
            break
        keep = new
    cam, pt = cam[keep], pt[keep]
    if cam.size == 0:
        raise ValueError(f"spec {spec.name} gives no camera with {spec.min_camera_observations} observations "
                         f"of points seen {spec.min_track_length} times: raise num_points or num_cameras")
    cam_used = np.flatnonzero(np.bincount(cam, minlength=cams.m) > 0)
    pt_used = np.flatnonzero(np.bincount(pt, minlength=pts.n) > 0)
    pt_used = pt_used[np.argsort(pts.order_key[pt_used], kind="stable")]
    cam_map = np.full(cams.m, -1, np.int64)
    cam_map[cam_used] = np.arange(cam_used.size)
    pt_map = np.full(pts.n, -1, np.int64)
    pt_map[pt_used] = np.arange(pt_used.size)
    new_cam, new_pt = cam_map[cam], pt_map[pt]
    order = np.argsort(new_pt * max(cam_used.size, 1) + new_cam, kind="stable")  # point-major, like BAL
    cam, pt = cam[order], pt[order]
    new_cam, new_pt = new_cam[order], new_pt[order]
    del order, keep

    q = cam.size
    obs = np.empty((q, 2))
    for lo in range(0, q, _PAIR_CHUNK):
        hi = min(q, lo + _PAIR_CHUNK)
        obs[lo:hi] = _project(cams, pts.xyz, cam[lo:hi], pt[lo:hi])[1]
    obs += spec.pixel_noise * rng.standard_normal((q, 2))
    if spec.outlier_fraction > 0:
        bad = np.flatnonzero(rng.random(q) < spec.outlier_fraction)
        obs[bad] += spec.outlier_sigma * rng.standard_normal((bad.size, 2))

    intrinsics = np.stack([cams.focal, cams.k1, cams.k2], axis=1)[cam_used]
    return Scene(
        camera_model=CameraModel.SNAVELY,
        rotations=np.ascontiguousarray(cams.rotvec[cam_used]),
        translations=np.ascontiguousarray(cams.t[cam_used]),
        intrinsics=np.ascontiguousarray(intrinsics),
        camera_intrinsics_index=np.arange(cam_used.size, dtype=np.int64),
        points=np.ascontiguousarray(pts.xyz[pt_used]),
        observations=obs,
        camera_index=new_cam,
        point_index=new_pt,
        extras={"synth": {"spec": spec.name, "camera_group": cams.group[cam_used].astype(np.int64)}},
    )


def perturb_scene(scene: Scene, *, point_sigma: float, camera_sigma: float, rotation_sigma: float = 0.0,
                  seed: int) -> Scene:
    """A copy of ``scene`` with Gaussian noise on the points (``point_sigma``, world units), the
    camera centres (``camera_sigma``: ``C = -R^T t`` moves, ``t = -R C`` is recomputed) and,
    optionally, the camera orientations (``R <- exp([d]x) R`` with ``d ~ N(0, rotation_sigma^2 I)``,
    radians). Observations and intrinsics are unchanged; the input is not modified."""
    for name, v in (("point_sigma", point_sigma), ("camera_sigma", camera_sigma), ("rotation_sigma", rotation_sigma)):
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite non-negative number (got {v!r})")
    with np.errstate(over="ignore", invalid="ignore"):  # huge sigmas are refused below, in one line
        return _perturbed(scene, point_sigma, camera_sigma, rotation_sigma, seed)


def _perturbed(scene: Scene, point_sigma: float, camera_sigma: float, rotation_sigma: float, seed: int) -> Scene:
    rng = np.random.default_rng(seed)
    points = scene.points.copy()
    rotations = scene.rotations.copy()
    translations = scene.translations.copy()
    if point_sigma > 0:
        points += point_sigma * rng.standard_normal(points.shape)
    if camera_sigma > 0 or rotation_sigma > 0:
        R = angle_axis_to_rotation_matrix(scene.rotations)
        centre = -np.einsum("mji,mj->mi", R, scene.translations)
        if camera_sigma > 0:
            centre = centre + camera_sigma * rng.standard_normal(centre.shape)
        if rotation_sigma > 0:
            delta = rotation_sigma * rng.standard_normal(rotations.shape)
            with np.errstate(over="ignore", invalid="ignore"):  # a huge sigma overflows: refused below
                q = quaternion_product(angle_axis_to_quaternion(delta), angle_axis_to_quaternion(scene.rotations))
                rotations = quaternion_to_angle_axis(q)
            if not np.isfinite(rotations).all():
                raise ValueError("the perturbed camera rotations are not finite: "
                                 "rotation_sigma is too large for this scene")
            R = angle_axis_to_rotation_matrix(rotations)
        translations = -np.einsum("mij,mj->mi", R, centre)
    for name, values, sigma in (("points", points, "point_sigma"),
                                ("camera translations", translations, "camera_sigma"),
                                ("camera rotations", rotations, "rotation_sigma")):
        if not np.all(np.isfinite(values)):
            raise ValueError(f"the perturbed {name} are not finite: {sigma} is too large for this scene")
    extras = dict(scene.extras)
    return Scene(
        camera_model=scene.camera_model,
        rotations=rotations,
        translations=translations,
        intrinsics=scene.intrinsics.copy(),
        camera_intrinsics_index=scene.camera_intrinsics_index.copy(),
        points=points,
        observations=scene.observations.copy(),
        camera_index=scene.camera_index.copy(),
        point_index=scene.point_index.copy(),
        extras=extras,
    )
