"""``sbax view``: a self-contained interactive HTML page of one scene, or two side by side.

The page is a plotly figure written with plotly.js inline (no network is needed to open it):
per scene one 3D subplot with the points as a WebGL point cloud, the points that have no
colour value (no observation, a non-finite error) in grey, and all camera frusta as a single
line trace whose segments are separated by gaps (:func:`~sbax.viz.scene_data.polyline_with_gaps`).
With two scenes (before/after) both subplots share the axis box, the colour scale and the
initial view, and a small script keeps their cameras in step when either is rotated.

>>> from sbax.synth import SceneKind, SynthSpec, generate_scene
>>> scene = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=12, num_points=300, num_landmarks=2))
>>> fig, notes = scene_figure([scene_data(scene, "synthetic")], ViewOptions())
>>> [t.name for t in fig.data]
['points', 'no value', 'cameras']
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sbax.viz.palette import (
    CAMERA_COLOUR,
    ERROR_COLOURSCALE,
    NO_VALUE_COLOUR,
    cluster_colour_index,
    cluster_palette,
    discrete_colourscale,
)
from sbax.viz.scene_data import (
    ClusteringSpec,
    Colouring,
    SceneData,
    decimation,
    frustum_segments,
    frustum_size,
    polyline_with_gaps,
    robust_bounds,
    scene_data,
)

READY_ATTRIBUTE = "data-sbax-view"  # set to "ready" on <body> once the figure is drawn

# Keeps the subplots' cameras together: a drag in one scene is copied to the others.
_SYNC_SCRIPT = """
(function () {
  var gd = document.getElementById('{plot_id}');
  var names = Object.keys(gd._fullLayout).filter(function (k) { return /^scene\\d*$/.test(k); });
  var busy = false;
  if (names.length > 1) {
    gd.on('plotly_relayout', function (ev) {
      if (busy) { return; }
      var src = names.filter(function (n) { return ev[n + '.camera'] !== undefined; })[0];
      if (!src) { return; }
      var update = {};
      names.forEach(function (n) { if (n !== src) { update[n + '.camera'] = ev[src + '.camera']; } });
      busy = true;
      Plotly.relayout(gd, update).then(function () { busy = false; });
    });
  }
  document.body.setAttribute('""" + READY_ATTRIBUTE + """', 'ready');
})();
"""

_COLOUR_TITLES = {
    Colouring.ERROR: "mean reprojection error per point (px)",
    Colouring.TRACK_LENGTH: "track length (observations per point)",
    Colouring.CLUSTER: "camera cluster",
}


@dataclass(frozen=True, kw_only=True)
class ViewOptions:
    """What ``sbax view`` draws."""

    colouring: Colouring = Colouring.ERROR
    max_points: int | None = 100_000  # per scene; more are decimated (seeded); None: all
    max_cameras: int | None = 5_000
    seed: int = 0  # the decimation sample
    clustering: ClusteringSpec = field(default_factory=ClusteringSpec)
    point_size: float = 2.0
    height: int = 800  # pixels

    def __post_init__(self):
        object.__setattr__(self, "colouring", Colouring(self.colouring))

    def validate(self) -> None:
        for name in ("max_points", "max_cameras"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1 or None, got {v}")
        if not self.point_size > 0:
            raise ValueError(f"point_size must be > 0, got {self.point_size}")
        if self.clustering.max_cluster_size is not None and self.clustering.max_cluster_size < 0:
            raise ValueError(f"clustering.max_cluster_size must be >= 0, got {self.clustering.max_cluster_size}")


@dataclass(frozen=True)
class _ColourAxis:
    layout: dict  # plotly coloraxis
    transform: object  # raw values [n] -> plotted values [n]


def _log_ticks(lo: float, hi: float) -> list[float]:
    ticks = [math.log10(m * 10.0**k) for k in range(math.floor(lo) - 1, math.ceil(hi) + 1) for m in (1, 2, 5)]
    ticks = [t for t in ticks if lo - 1e-9 <= t <= hi + 1e-9]
    decades = [t for t in ticks if abs(t - round(t)) < 1e-9]
    return decades if len(ticks) > 8 and len(decades) >= 2 else ticks


def _colour_axis(colouring: Colouring, datas: list[SceneData]) -> _ColourAxis:
    title = _COLOUR_TITLES[colouring]
    if colouring == Colouring.CLUSTER:
        palette = cluster_palette()
        return _ColourAxis(
            dict(colorscale=discrete_colourscale(palette), cmin=-0.5, cmax=len(palette) - 0.5, showscale=False),
            lambda v: np.where(np.isfinite(v),
                               cluster_colour_index(np.nan_to_num(v, nan=-1).astype(np.int64), len(palette)), np.nan),
        )
    values = np.concatenate([d.point_values(colouring) for d in datas] or [np.zeros(0)])
    values = values[np.isfinite(values)]
    colorbar = dict(title=dict(text=title + (" [px]" if colouring == Colouring.ERROR else ""), side="right"), len=0.8,
                    x=1.0, xanchor="right")
    if colouring == Colouring.ERROR:
        positive = values[values > 0]
        lo, hi = (np.quantile(np.log10(positive), [0.01, 0.99]) if positive.size else (-1.0, 1.0))
        lo, hi = float(lo), float(max(hi, lo + 0.1))
        ticks = _log_ticks(lo, hi)
        colorbar.update(tickvals=ticks, ticktext=[f"{10**t:.3g}" for t in ticks])

        def transform(v, floor=lo):
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.where(v == 0, floor, np.nan))

        return _ColourAxis(dict(colorscale=ERROR_COLOURSCALE, cmin=lo, cmax=hi, colorbar=colorbar), transform)
    lo = float(values.min()) if values.size else 0.0
    hi = float(max(np.quantile(values, 0.99), lo + 1)) if values.size else 1.0
    return _ColourAxis(dict(colorscale=ERROR_COLOURSCALE, cmin=lo, cmax=hi, colorbar=colorbar), lambda v: v)


def _fmt(n: int) -> str:
    return f"{n:,}"


def _samples(datas: list[SceneData], options: ViewOptions):
    """The point and camera subsets shown; scenes of equal size share them (before/after)."""
    point_idx = [decimation(d.num_points, options.max_points, options.seed) for d in datas]
    camera_idx = [decimation(d.num_cameras, options.max_cameras, options.seed + 1) for d in datas]
    return point_idx, camera_idx


def _traces(d: SceneData, axis: _ColourAxis, options: ViewOptions, point_idx, camera_idx, frustum: float,
            bounds: np.ndarray, first: bool, notes: list[str]):
    import plotly.graph_objects as go

    label = f"{d.name}: " if d.name else ""
    idx = np.arange(d.num_points) if point_idx is None else point_idx
    if point_idx is not None:
        notes.append(f"{label}showing {_fmt(idx.size)} of {_fmt(d.num_points)} points "
                     f"(seeded uniform sample, seed {options.seed})")
    raw = d.point_values(options.colouring)[idx]
    xyz = d.points[idx]
    finite = np.isfinite(xyz).all(1)
    if (~finite).any():
        notes.append(f"{label}{_fmt(int((~finite).sum()))} points with non-finite coordinates not drawn")
    outside = finite & ~((xyz >= bounds[0]) & (xyz <= bounds[1])).all(1)
    if outside.any():
        notes.append(f"{label}{_fmt(int(outside.sum()))} far point(s) lie outside the axis box and are not drawn")
    plotted = axis.transform(raw)
    has_value = finite & np.isfinite(plotted)
    no_value = finite & ~np.isfinite(plotted)
    if no_value.any():
        why = {Colouring.ERROR: "no observation or a non-finite error", Colouring.TRACK_LENGTH: "no observation",
               Colouring.CLUSTER: "no observation"}[options.colouring]
        notes.append(f"{label}{_fmt(int(no_value.sum()))} points in grey: {why}")
    value_name = {Colouring.ERROR: "mean reprojection error %{customdata[1]:.4g} px",
                  Colouring.TRACK_LENGTH: "track length %{customdata[1]:.0f}",
                  Colouring.CLUSTER: "cluster %{customdata[1]:.0f}"}[options.colouring]
    v = idx[has_value]
    custom = np.stack([v, raw[has_value], d.track_lengths[v]], axis=1) if v.size else np.zeros((0, 3))
    group = dict(legendgroup="points", showlegend=first)
    points = go.Scatter3d(
        x=xyz[has_value, 0], y=xyz[has_value, 1], z=xyz[has_value, 2], mode="markers", name="points",
        marker=dict(size=options.point_size, color=plotted[has_value], coloraxis="coloraxis", line=dict(width=0)),
        customdata=custom,
        hovertemplate=("point %{customdata[0]:.0f}<br>" + value_name
                       + "<br>observations %{customdata[2]:.0f}<extra></extra>"),
        **group,
    )
    grey = go.Scatter3d(
        x=xyz[no_value, 0], y=xyz[no_value, 1], z=xyz[no_value, 2], mode="markers", name="no value",
        marker=dict(size=options.point_size, color=NO_VALUE_COLOUR, line=dict(width=0)),
        hoverinfo="skip", legendgroup="no value", showlegend=first and bool(no_value.any()),
    )
    cams = np.flatnonzero(d.finite_cameras)
    if camera_idx is not None:
        notes.append(f"{label}showing {_fmt(camera_idx.size)} of {_fmt(d.num_cameras)} cameras "
                     f"(seeded uniform sample, seed {options.seed + 1})")
        cams = np.intersect1d(cams, camera_idx)
    if d.num_cameras - int(d.finite_cameras.sum()):
        notes.append(f"{label}{_fmt(d.num_cameras - int(d.finite_cameras.sum()))} "
                     "cameras with non-finite poses not drawn")
    line = polyline_with_gaps(frustum_segments(d.centres[cams], d.camera_axes[cams], d.view_sign, frustum))
    if options.colouring == Colouring.CLUSTER and d.camera_labels is not None:
        per_vertex = np.repeat(axis.transform(d.camera_labels[cams].astype(np.float64)), 8 * 3)
        line_style = dict(color=per_vertex, coloraxis="coloraxis", width=4)
    else:
        line_style = dict(color=CAMERA_COLOUR, width=3)
    cameras = go.Scatter3d(
        x=line[:, 0], y=line[:, 1], z=line[:, 2], mode="lines", name="cameras", line=line_style,
        connectgaps=False, hoverinfo="skip", legendgroup="cameras", showlegend=first,
    )
    return [points, grey, cameras]


def scene_figure(datas: list[SceneData], options: ViewOptions):
    """The plotly figure of one or more scenes side by side, and the notes stated under it."""
    from plotly.subplots import make_subplots

    options.validate()
    if not datas:
        raise ValueError("scene_figure needs at least one scene")
    axis = _colour_axis(options.colouring, datas)
    point_idx, camera_idx = _samples(datas, options)
    shown = [d.points if i is None else d.points[i] for d, i in zip(datas, point_idx)]
    bounds = robust_bounds(shown, [d.centres for d in datas])
    frustum = frustum_size(np.concatenate([d.centres for d in datas]), bounds)
    titles = [f"{d.name or 'scene'}: {_fmt(d.num_cameras)} cameras, {_fmt(d.num_points)} points, "
              f"{_fmt(d.num_observations)} observations" for d in datas]
    fig = make_subplots(rows=1, cols=len(datas), specs=[[{"type": "scene"}] * len(datas)],
                        subplot_titles=titles, horizontal_spacing=0.01)
    notes: list[str] = []
    for i, d in enumerate(datas):
        for trace in _traces(d, axis, options, point_idx[i], camera_idx[i], frustum, bounds, i == 0, notes):
            fig.add_trace(trace, row=1, col=i + 1)
    span = bounds[1] - bounds[0]
    ratio = span / span.max()
    scene_layout = dict(
        xaxis=dict(range=list(bounds[:, 0]), title="x"),
        yaxis=dict(range=list(bounds[:, 1]), title="y"),
        zaxis=dict(range=list(bounds[:, 2]), title="z"),
        aspectmode="manual", aspectratio=dict(x=ratio[0], y=ratio[1], z=ratio[2]),
        camera=dict(eye=dict(x=1.15, y=1.15, z=0.75), up=dict(x=0, y=0, z=1)),
    )
    for i in range(len(datas)):
        fig.layout[f"scene{'' if i == 0 else i + 1}"].update(scene_layout)
    colouring_text = _COLOUR_TITLES[options.colouring]
    if options.colouring == Colouring.CLUSTER:
        gamma = options.clustering.max_cluster_size or "∞"
        counts = [len(np.unique(d.camera_labels)) for d in datas
                  if d.camera_labels is not None and d.camera_labels.size]
        colouring_text += f" (stochastic graph clustering, Γ = {gamma}, seed {options.clustering.seed}: " \
                          f"{', '.join(map(str, counts))} clusters)"
    note_text = "<br>".join(notes) if notes else "all points and cameras shown"
    fig.update_layout(
        title=dict(text=f"sbax view: colour = {colouring_text}", x=0.01, font=dict(size=15)),
        coloraxis=axis.layout,
        height=options.height,
        margin=dict(l=0, r=0, t=60, b=20 + 16 * max(1, len(notes))),
        legend=dict(x=0.01, y=0.98, bgcolor="rgba(255,255,255,0.6)"),
        annotations=list(fig.layout.annotations) + [dict(
            text=note_text, xref="paper", yref="paper", x=0.0, y=0.0, yanchor="top", xanchor="left",
            showarrow=False, align="left", font=dict(size=12),
        )],
    )
    return fig, notes


def write_view_html(path: str | os.PathLike, datas: list[SceneData], options: ViewOptions) -> list[str]:
    """Writes the self-contained page (plotly.js inline, no network needed). Returns the notes."""
    fig, notes = scene_figure(datas, options)
    html = fig.to_html(include_plotlyjs=True, full_html=True, post_script=_SYNC_SCRIPT,
                       default_height=f"{options.height}px", config=dict(displaylogo=False, responsive=True))
    Path(path).write_text(html, encoding="utf-8")
    return notes


__all__ = ["ViewOptions", "scene_data", "scene_figure", "write_view_html", "READY_ATTRIBUTE"]
