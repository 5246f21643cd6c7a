"""What can be wrong with a scene that parses: the warnings of ``sbax info`` and ``sbax solve``.

Each kind of problem gives one line with its count: points with no or a single observation
(a point seen once is not constrained), cameras with no observation, the same camera and
point observed more than once, points behind the camera or at zero depth (the model's
projection divides by the depth, so a zero depth makes the residual non-finite), other
non-finite residuals, and likely gross outliers (residuals above ``outlier_factor`` times the
median residual norm, and above ``outlier_min_px``). Everything is vectorised over
observations.

>>> import numpy as np
>>> from sbax.io.scene import CameraModel, Scene
>>> s = Scene(CameraModel.SNAVELY, np.zeros((2, 3)), np.zeros((2, 3)), np.array([[1.0, 0, 0]] * 2),
...           np.arange(2), np.array([[0, 0, -1.0], [0, 0, 1.0]]), np.zeros((3, 2)),
...           np.array([0, 0, 0]), np.array([0, 0, 1]))
>>> [w.message for w in scene_diagnostics(s)]  # doctest: +NORMALIZE_WHITESPACE
['1 points have a single observation (not constrained)', '1 cameras have no observation',
 '1 observations repeat a camera-point pair (1 pairs seen more than once)',
 '1 observations have the point behind the camera (depth < 0)']
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sbax.errors import SbaxInputError
from sbax.io.rotations import angle_axis_to_rotation_matrix
from sbax.io.scene import CameraModel, Scene


@dataclass(frozen=True)
class SceneWarning:
    kind: str  # a stable key: "unobserved_points", "behind_camera", ...
    count: int
    message: str


def observation_depths(scene: Scene) -> np.ndarray:
    """Depth of each observation's point along its camera's viewing direction ``[q]``
    (SNAVELY cameras look down −z, COLMAP and libmv ones down +z)."""
    R = angle_axis_to_rotation_matrix(scene.rotations)  # [m, 3, 3]
    cam, pt = scene.camera_index, scene.point_index
    z = np.einsum("qj,qj->q", R[cam, 2, :], scene.points[pt]) + scene.translations[cam, 2]
    return -z if scene.camera_model == CameraModel.SNAVELY else z


def scene_diagnostics(scene: Scene, residual_norms: np.ndarray | None = None, *, outlier_factor: float = 10.0,
                      outlier_min_px: float = 5.0) -> list[SceneWarning]:
    """The warnings for ``scene``; ``residual_norms [q]`` (‖r‖ per observation) enables the
    non-finite and outlier checks."""
    out: list[SceneWarning] = []
    m, n, q = scene.num_cameras, scene.num_points, scene.num_observations
    tracks = np.bincount(scene.point_index, minlength=n)
    per_cam = np.bincount(scene.camera_index, minlength=m)

    def add(kind: str, count: int, message: str) -> None:
        if count:
            out.append(SceneWarning(kind, int(count), message))

    add("unobserved_points", (tracks == 0).sum(), f"{int((tracks == 0).sum())} points have no observation")
    add("single_observation_points", (tracks == 1).sum(),
        f"{int((tracks == 1).sum())} points have a single observation (not constrained)")
    add("unobserved_cameras", (per_cam == 0).sum(), f"{int((per_cam == 0).sum())} cameras have no observation")
    if q:
        key = scene.camera_index.astype(np.int64) * max(n, 1) + scene.point_index
        _, counts = np.unique(key, return_counts=True)
        extra = int((counts - 1).sum())
        add("duplicate_observations", extra,
            f"{extra} observations repeat a camera-point pair ({int((counts > 1).sum())} pairs seen more than once)")
        with np.errstate(invalid="ignore", over="ignore"):
            depth = observation_depths(scene)
        behind, zero = int((depth < 0).sum()), int((depth == 0).sum())
        add("behind_camera", behind, f"{behind} observations have the point behind the camera (depth < 0)")
        add("zero_depth", zero, f"{zero} observations have the point at zero depth (the projection is not finite)")
    if residual_norms is not None and q:
        r = np.asarray(residual_norms, dtype=np.float64)
        finite = np.isfinite(r)
        add("non_finite_residuals", (~finite).sum(), f"{int((~finite).sum())} observations have a non-finite residual")
        if finite.any():
            median = float(np.median(r[finite]))
            limit = max(outlier_factor * median, outlier_min_px)
            big = int((r[finite] > limit).sum())
            add("outliers", big,
                f"{big} observations have a residual above {limit:.3g} ({outlier_factor:g} x the median "
                                 f"{median:.3g}): likely outliers, consider --loss cauchy:S or huber:S")
    return out


def require_observations(scene, path: str, what: str) -> None:
    """One line naming the file where a scene has nothing to work on."""
    if scene.num_observations == 0:
        dropped = scene.extras.get("bundler_dropped_observations") if isinstance(scene.extras, dict) else None
        why = ""
        if scene.num_cameras == 0 and dropped is not None:
            why = f" (no camera is registered: every camera has f = 0; {dropped} observations dropped with them)"
        elif scene.num_cameras == 0:
            why = " (no cameras)"
        raise SbaxInputError(str(path), f"the scene has no observations{why}: nothing to {what}")


def scene_statistics(scene) -> dict:
    """What ``sbax info`` reports: sizes, the cost at the given values, the error measure, track
    lengths and the warnings. NumPy only (:mod:`sbax.projection`): no torch import, no kernel
    compilation."""
    from sbax.error_measures import colmap_mean_error, error_measure
    from sbax.projection import scene_residuals

    tracks = np.bincount(scene.point_index, minlength=scene.num_points)
    per_cam = np.bincount(scene.camera_index, minlength=scene.num_cameras)
    r = scene_residuals(scene)
    sq = (r * r).sum(1)
    cost = 0.5 * float(sq.sum())
    measure = error_measure(np.sqrt(sq))
    stats = {
        "camera_model": str(scene.camera_model),
        "num_cameras": scene.num_cameras,
        "num_points": scene.num_points,
        "num_observations": scene.num_observations,
        "num_intrinsics_groups": int(scene.intrinsics.shape[0]),
        "initial_cost": cost,
        "mean_squared_error": float(sq.sum()) / max(1, scene.num_observations),
        **measure.to_dict(),
        "track_length": {"min": int(tracks.min()), "median": float(np.median(tracks)), "mean": float(tracks.mean()),
                         "max": int(tracks.max())} if scene.num_points else {},
        "observations_per_camera": {"min": int(per_cam.min()), "median": float(np.median(per_cam)),
                                    "mean": float(per_cam.mean()), "max": int(per_cam.max())}
                                   if scene.num_cameras else {},
    }
    colmap_mean = colmap_mean_error(scene)
    if colmap_mean is not None:
        stats["colmap_mean_reprojection_error_px"] = colmap_mean
    models = scene.extras.get("colmap_camera_models")
    if models is not None:
        stats["colmap_camera_models"] = {name: models.count(name) for name in dict.fromkeys(models)}
    found = scene_diagnostics(scene, np.sqrt(sq))
    stats["warnings"] = [w.message for w in found]
    stats["warning_counts"] = {w.kind: w.count for w in found}
    return stats
