"""The reprojection-error measure sbax reports, named once and in pixels everywhere.

Per observation the error is ``e = ‖r‖``, the Euclidean distance in pixels (the model's image
units) between the predicted and the observed keypoint. Over a scene:

* **mean reprojection error (px)** = ``mean_j e_j``, the headline number (COLMAP's ``points3D``
  ``ERROR`` is this mean over one track);
* **RMS reprojection error per observation (px)** = ``sqrt(mean_j e_j²)`` = ``sqrt(2 cost / q)``
  for the plain squared loss, the number the cost speaks for;
* **median reprojection error (px)** = ``median_j e_j``.

Observations whose error is not finite are left out of all three and counted. For a COLMAP
model, **COLMAP mean reprojection error (px)** is the number COLMAP and pycolmap print for it
(``Reconstruction::ComputeMeanReprojectionError``): the mean over points of the ``ERROR`` column
as stored, each point counted once whatever its track length, so it differs from the mean over
observations where tracks differ in length, and from a current value where the column is stale
(sbax writes it current).

>>> import numpy as np
>>> m = error_measure(np.array([3.0, 4.0, np.inf]))
>>> m.mean_px, round(m.rms_px, 6), m.median_px, m.num_nonfinite
(3.5, 3.535534, 3.5, 1)
>>> m.lines()[0]
'mean reprojection error    3.5 px  (mean of ‖r‖ over 2 observations; 1 non-finite left out)'
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MEAN = "mean reprojection error"
RMS = "RMS reprojection error per observation"
MEDIAN = "median reprojection error"
COLMAP_MEAN = "COLMAP mean reprojection error"


@dataclass(frozen=True)
class ErrorMeasure:
    """The three statistics of ``‖r‖`` per observation, in pixels (NaN when no error is finite)."""

    num_observations: int
    num_nonfinite: int
    mean_px: float
    rms_px: float
    median_px: float

    def to_dict(self, prefix: str = "") -> dict[str, float]:
        """JSON keys: ``{prefix}mean_reprojection_error_px``, ``..._rms_...``, ``..._median_...`` and
        ``{prefix}num_nonfinite_reprojection_errors``."""
        return {f"{prefix}mean_reprojection_error_px": self.mean_px, f"{prefix}rms_reprojection_error_px": self.rms_px,
                f"{prefix}median_reprojection_error_px": self.median_px,
                f"{prefix}num_nonfinite_reprojection_errors": self.num_nonfinite}

    @classmethod
    def from_dict(cls, d: dict, num_observations: int, prefix: str = "") -> "ErrorMeasure":
        return cls(num_observations, int(d.get(f"{prefix}num_nonfinite_reprojection_errors", 0)),
                   d[f"{prefix}mean_reprojection_error_px"], d[f"{prefix}rms_reprojection_error_px"],
                   d[f"{prefix}median_reprojection_error_px"])

    def lines(self) -> list[str]:
        """The three statistics as lines for a person (``info``, ``solve``)."""
        finite = self.num_observations - self.num_nonfinite
        left_out = f"; {self.num_nonfinite:,} non-finite left out" if self.num_nonfinite else ""
        return [f"{MEAN:<26} {self.mean_px:.6g} px  (mean of ‖r‖ over {finite:,} observations{left_out})",
                f"{'RMS reprojection error':<26} {self.rms_px:.6g} px  (per observation: sqrt(mean ‖r‖²))",
                f"{MEDIAN:<26} {self.median_px:.6g} px"]

    def short(self) -> str:
        """One phrase for a legend: ``mean 0.52 px, RMS 0.61 px, median 0.44 px``."""
        return f"mean {self.mean_px:.3g} px, RMS {self.rms_px:.3g} px, median {self.median_px:.3g} px"


def error_measure(norms) -> ErrorMeasure:
    """The measure of ``norms [q]`` (``‖r‖`` per observation, pixels)."""
    e = np.asarray(norms, dtype=np.float64).ravel()
    finite = e[np.isfinite(e)]
    if not finite.size:
        return ErrorMeasure(e.size, e.size, math.nan, math.nan, math.nan)
    return ErrorMeasure(e.size, e.size - finite.size, float(finite.mean()), float(np.sqrt(np.mean(finite * finite))),
                        float(np.median(finite)))


def observation_errors(scene) -> np.ndarray:
    """``‖r‖`` per observation ``[q]`` of a scene at its values (one residual evaluation, NumPy:
    :mod:`sbax.projection`, no torch)."""
    from sbax.projection import scene_residuals

    r = scene_residuals(scene)
    return np.sqrt((r * r).sum(1))


def scene_error_measure(scene) -> ErrorMeasure:
    return error_measure(observation_errors(scene))


def colmap_mean_error(scene, *, as_written: bool = False) -> float | None:
    """COLMAP's mean reprojection error of a scene read from COLMAP: the mean of the ``ERROR``
    column as stored over the points that have one (``ERROR`` != -1), as COLMAP computes it;
    None for another format or where the column no longer fits the points. ``as_written``: of
    the column :func:`sbax.io.colmap.write_colmap` writes for the scene (recomputed at its values)."""
    errors = scene.extras.get("colmap_point_errors")
    if errors is None or len(errors) != scene.num_points:
        if not as_written:
            return None
        errors = np.full(scene.num_points, -1.0)
    errors = np.asarray(errors, dtype=np.float64)
    if as_written and scene.num_points:
        from sbax.io.colmap import point_errors

        computed = point_errors(scene)
        errors = np.where(computed >= 0, computed, errors)
    has = errors != -1
    return float(errors[has].mean()) if has.any() else 0.0


def colmap_mean_line(value: float, what: str = "the ERROR column as read") -> str:
    return f"{COLMAP_MEAN} {value:.6g} px  (COLMAP's: the mean over points of {what})"


def info_error_lines(stats: dict) -> list[str]:
    """``sbax info``'s lines for the measure in ``stats`` (the keys of :meth:`ErrorMeasure.to_dict`,
    ``num_observations`` and, for a COLMAP model, ``colmap_mean_reprojection_error_px``)."""
    lines = ErrorMeasure.from_dict(stats, stats["num_observations"]).lines()
    if "colmap_mean_reprojection_error_px" in stats:
        lines.append(colmap_mean_line(stats["colmap_mean_reprojection_error_px"]))
    return lines


def solve_errors(scene, refined, fmt: str | None) -> dict:
    """The measure before and after a solve (``initial_`` keys and plain ones) and, for a COLMAP
    output (``fmt`` "colmap" or "colmap-binary"), COLMAP's mean reprojection error of the model
    written (``colmap_mean_reprojection_error_px``)."""
    out = {**scene_error_measure(scene).to_dict("initial_"), **scene_error_measure(refined).to_dict()}
    if fmt in ("colmap", "colmap-binary"):
        try:
            out["colmap_mean_reprojection_error_px"] = colmap_mean_error(refined, as_written=True)
        except ValueError:  # cameras COLMAP cannot hold: the write says why
            pass
    return out


def solve_error_table(errors: dict, num_observations: int) -> str:
    """``sbax solve``'s lines after the full report: the measure before and after, in pixels."""
    before = ErrorMeasure.from_dict(errors, num_observations, "initial_")
    after = ErrorMeasure.from_dict(errors, num_observations)
    rows = [f"{'Reprojection error (px):':<26} {'initial':>12} {'final':>12}"]
    for name, a, b in (("mean (of ‖r‖)", before.mean_px, after.mean_px),
                       ("RMS per observation", before.rms_px, after.rms_px),
                       ("median", before.median_px, after.median_px)):
        rows.append(f"  {name:<24} {a:>12.6g} {b:>12.6g}")
    if after.num_nonfinite:
        rows.append(f"  ({after.num_nonfinite:,} non-finite errors left out)")
    if "colmap_mean_reprojection_error_px" in errors:
        rows.append("  " + colmap_mean_line(errors["colmap_mean_reprojection_error_px"], "the ERROR column written"))
    return "\n".join(rows)


__all__ = ["COLMAP_MEAN", "MEAN", "MEDIAN", "RMS", "ErrorMeasure", "colmap_mean_error", "colmap_mean_line",
           "error_measure", "info_error_lines", "observation_errors", "scene_error_measure", "solve_error_table",
           "solve_errors"]
