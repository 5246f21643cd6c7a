"""PNG figures (matplotlib, no pyplot state): top and side views of scenes, reprojection-error
histograms, and stochastic clusterings of the camera graph.

Views are orthographic projections on the scene's principal axes
(:func:`~sbax.viz.scene_data.principal_frame` of the points and camera centres of every scene
drawn, so before/after share one frame): *top* looks along the third principal axis (for a
scene captured from the ground, usually the vertical), *side* along the second.

The clustering figure follows STBA Fig. 4 and DeepLM Fig. 4: camera centres seen from the top,
coloured by cluster, with the co-visibility edges inside each cluster drawn in its colour
(the edges that clustering cuts are the constraints STBA drops from the reduced camera system).

>>> from sbax.synth import SceneKind, SynthSpec, generate_scene
>>> scene = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=30, num_points=600, num_landmarks=3))
>>> fig, labels = clusters_figure(scene, seeds=[0, 1], max_cluster_size=8)
>>> len(fig.axes), [int(l.max()) + 1 >= 4 for l in labels]
(2, [True, True])
"""

from __future__ import annotations

import math
import os

import numpy as np

from sbax.error_measures import error_measure
from sbax.io.scene import Scene
from sbax.viz.palette import CAMERA_COLOUR, ERROR_COLOURSCALE, NO_VALUE_COLOUR, cluster_colour_index, cluster_palette
from sbax.viz.scene_data import (
    ClusteringSpec,
    Colouring,
    SceneData,
    camera_poses,
    decimation,
    frustum_segments,
    frustum_size,
    principal_frame,
    robust_bounds,
)

_VIEWS = (("top", 0, 1), ("side", 0, 2))  # (name, horizontal axis, vertical axis) in the principal frame


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)  # rendered by Agg, whatever pyplot's backend
    return fig


def save_figure(fig, path: str | os.PathLike, *, dpi: int = 110) -> None:
    """Writes ``fig`` as PNG (Agg)."""
    fig.savefig(path, dpi=dpi, format="png")


def _fmt(n: int) -> str:
    return f"{n:,}"




def _error_norm(datas: list[SceneData]):
    from matplotlib.colors import LogNorm

    values = np.concatenate([d.point_errors for d in datas] or [np.zeros(0)])
    values = values[np.isfinite(values) & (values > 0)]
    lo, hi = np.quantile(values, [0.01, 0.99]) if values.size else (0.1, 10.0)
    return LogNorm(vmin=float(lo), vmax=float(max(hi, lo * 1.01)))


def scene_views_figure(datas: list[SceneData], *, colouring: Colouring | str = Colouring.ERROR,
                       max_points: int | None = 200_000, seed: int = 0, width: float = 11.0):
    """Top and side views (rows) of one or more scenes (columns) in one principal frame.

    Points are coloured as ``colouring`` says, on one colour scale for all scenes; cameras are
    drawn as their projected frusta. Returns the figure; what was decimated or left out is
    stated in its title.
    """
    from matplotlib.collections import LineCollection

    colouring = Colouring(colouring)
    if not datas:
        raise ValueError("scene_views_figure needs at least one scene")
    samples = [decimation(d.num_points, max_points, seed) for d in datas]
    shown = [d.points if s is None else d.points[s] for d, s in zip(datas, samples)]
    mean, axes = principal_frame(shown + [d.centres for d in datas])
    project = lambda x: (x - mean) @ axes.T  # noqa: E731
    bounds = robust_bounds([project(p) for p in shown], [project(d.centres) for d in datas])
    frustum = frustum_size(np.concatenate([d.centres for d in datas]), robust_bounds(shown, [d.centres for d in datas]))
    span = bounds[1] - bounds[0]
    # A flat scene's side view is stretched vertically (and says so) rather than drawn as a sliver.
    stretch = [1.0, max(1.0, 0.15 * span[0] / max(span[2], 1e-12 * span[0]))]
    heights = [span[1], span[2] * stretch[1]]
    fig = _figure(width, width / len(datas) * sum(heights) / span[0] + 1.2)
    grid = fig.add_gridspec(2, len(datas), height_ratios=heights)
    palette = cluster_palette()
    norm = _error_norm(datas) if colouring == Colouring.ERROR else None
    if colouring == Colouring.TRACK_LENGTH:
        from matplotlib.colors import Normalize

        t = np.concatenate([d.track_lengths[d.track_lengths > 0] for d in datas] + [np.ones(1)])
        norm = Normalize(vmin=float(t.min()), vmax=float(max(np.quantile(t, 0.99), t.min() + 1)))
    notes, mappable = [], None
    for col, (d, sample, pts) in enumerate(zip(datas, samples, shown)):
        label = f"{d.name}: " if d.name else ""
        if sample is not None:
            notes.append(f"{label}{_fmt(sample.size)} of {_fmt(d.num_points)} points shown "
                         f"(seeded sample, seed {seed})")
        values = d.point_values(colouring) if sample is None else d.point_values(colouring)[sample]
        finite = np.isfinite(pts).all(1)
        has_value = finite & np.isfinite(values)
        if colouring == Colouring.ERROR:
            has_value &= values > 0
        cams = d.finite_cameras
        segments = frustum_segments(d.centres[cams], d.camera_axes[cams], d.view_sign, frustum)  # [m, 8, 2, 3]
        if colouring == Colouring.CLUSTER and d.camera_labels is not None:
            seg_colours = np.repeat(np.array(palette)[cluster_colour_index(d.camera_labels[cams], len(palette))], 8)
        else:
            seg_colours = CAMERA_COLOUR
        p2, seg2 = project(pts), project(segments.reshape(-1, 3)).reshape(-1, 2, 3)
        for row, (view, h, v) in enumerate(_VIEWS):
            ax = fig.add_subplot(grid[row, col])
            ax.scatter(p2[finite & ~has_value, h], p2[finite & ~has_value, v], s=0.6, c=NO_VALUE_COLOUR,
                       linewidths=0, rasterized=True)
            if colouring == Colouring.CLUSTER:
                idx = cluster_colour_index(values[has_value].astype(np.int64), len(palette))
                ax.scatter(p2[has_value, h], p2[has_value, v], s=0.6, c=np.array(palette)[idx], linewidths=0,
                           rasterized=True)
            else:
                mappable = ax.scatter(p2[has_value, h], p2[has_value, v], s=0.6, c=values[has_value],
                                      cmap=ERROR_COLOURSCALE.lower(), norm=norm, linewidths=0, rasterized=True)
            ax.add_collection(LineCollection(seg2[:, :, [h, v]], colors=seg_colours, linewidths=0.7))
            ax.set_xlim(bounds[0, h], bounds[1, h])
            ax.set_ylim(bounds[0, v], bounds[1, v])
            ax.set_aspect(stretch[row], adjustable="box")
            ax.tick_params(labelsize=7)
            ax.set_xlabel(f"PC{h + 1}", fontsize=8)
            ax.set_ylabel(f"{view}: PC{v + 1}" + (f" (×{stretch[row]:.2g})" if stretch[row] > 1 else ""), fontsize=8)
            if row == 0:
                stats = (f"mean reprojection error {error_measure(d.observation_errors).mean_px:.3g} px"
                         if d.num_observations
                         else "no observations")
                ax.set_title(f"{d.name or 'scene'} — {_fmt(d.num_cameras)} cameras, "
                             f"{_fmt(d.num_points)} points, {stats}", fontsize=9)
        missing = int((~finite).sum()) + int((~np.isfinite(d.centres).all(1)).sum())
        if missing:
            notes.append(f"{label}{missing} points/cameras with non-finite coordinates not drawn")
    if mappable is not None:
        what = "mean reprojection error per point [px]" if colouring == Colouring.ERROR else "track length"
        fig.colorbar(mappable, ax=fig.axes, shrink=0.8, label=what)
    fig.suptitle("top and side views on the principal axes PC1–PC3 of the scene (×k: vertical stretch)"
                 + ("\n" + "; ".join(notes) if notes else ""), fontsize=10)
    return fig


def error_histogram_figure(datas: list[SceneData], *, bins: int = 60, width: float = 8.0):
    """Histograms of ‖r‖ per observation (log-spaced bins), one outline per scene."""
    if not datas:
        raise ValueError("error_histogram_figure needs at least one scene")
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    fig = _figure(width, width * 0.5)
    ax = fig.add_subplot()
    finite = [d.observation_errors[np.isfinite(d.observation_errors)] for d in datas]
    allv = np.concatenate(finite)
    positive = allv[allv > 0]
    lo = float(np.quantile(positive, 0.001)) if positive.size else 1e-3
    hi = float(positive.max()) if positive.size else 1.0
    hi = max(hi, lo * 10)
    edges = np.geomspace(lo, hi, bins + 1)
    colours = cluster_palette()
    for i, (d, e) in enumerate(zip(datas, finite)):
        bad = d.num_observations - e.size
        measure = error_measure(e)
        med = measure.median_px
        text = (f"{d.name or f'scene {i + 1}'}: {measure.short()}, "
                f"{_fmt(d.num_observations)} observations" + (f" ({_fmt(bad)} non-finite)" if bad else ""))
        ax.hist(np.clip(e, lo, hi), bins=edges, histtype="step", linewidth=1.6, color=colours[i % len(colours)],
                label=text)
        if e.size:
            ax.axvline(med, color=colours[i % len(colours)], linestyle="--", linewidth=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("reprojection error ‖r‖ per observation [px] (log scale; errors below the first bin counted in it)")
    ax.set_ylabel("observations")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("reprojection errors (dashed: medians)", fontsize=10)
    return fig


def _cluster_draws(scene: Scene, seeds, max_cluster_size):
    from sbax.clustering import camera_graph, clustering_stats
    from sbax.viz.scene_data import camera_clusters

    graph = camera_graph(scene.camera_index, scene.point_index, scene.num_cameras)
    draws = []
    for s in seeds:
        labels = camera_clusters(scene, ClusteringSpec(max_cluster_size=max_cluster_size, seed=int(s)))
        draws.append((int(s), labels, clustering_stats(graph, labels)))
    return graph, draws


def clusters_figure(scene: Scene, *, seeds=(0,), max_cluster_size: int | None = 100, name: str = "",
                    max_edges: int = 50_000, show_cut_edges: bool = False, panel_width: float = 4.5):
    """One panel per seed: the stochastic graph clustering (STBA Sec. 4.4) STBA would draw at its
    first iteration with that seed and Γ = ``max_cluster_size``. Returns ``(figure, labels per seed)``."""
    from matplotlib.collections import LineCollection

    seeds = list(seeds)
    if not seeds:
        raise ValueError("clusters_figure needs at least one seed")
    if max_edges < 1:
        raise ValueError(f"max_edges must be >= 1, got {max_edges}")
    graph, draws = _cluster_draws(scene, seeds, max_cluster_size)
    centres, _ = camera_poses(scene)
    finite = np.isfinite(centres).all(1)
    mean, axes = principal_frame([centres])
    projected = (centres - mean) @ axes.T
    xy = projected[:, :2]
    box = robust_bounds([], [projected], margin=0.05)
    lo, hi = box[0, :2], box[1, :2]
    cols = min(len(seeds), 3)
    rows = math.ceil(len(seeds) / cols)
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-12)
    fig = _figure(panel_width * cols, panel_width * rows * float(np.clip(aspect, 0.4, 1.5)) + 0.8)
    palette = np.array(cluster_palette())
    u, v = graph.edges[:, 0], graph.edges[:, 1]
    ok_edge = finite[u] & finite[v]
    wmax = float(graph.weights.max()) if graph.num_edges else 1.0
    notes = []
    for k, (seed, labels, stats) in enumerate(draws):
        ax = fig.add_subplot(rows, cols, k + 1)
        intra = ok_edge & (labels[u] == labels[v])
        keep = np.flatnonzero(intra)
        if keep.size > max_edges:
            keep = keep[np.argsort(-graph.weights[keep], kind="stable")[:max_edges]]
            notes.append(f"seed {seed}: the {_fmt(max_edges)} heaviest of {_fmt(int(intra.sum()))} "
                         "intra-cluster edges drawn")
        if show_cut_edges:
            cut = np.flatnonzero(ok_edge & ~intra)
            ax.add_collection(LineCollection(np.stack([xy[u[cut]], xy[v[cut]]], 1), colors="#c8c8c8", linewidths=0.3,
                                             zorder=1))
        widths = 0.3 + 1.7 * np.sqrt(graph.weights[keep] / wmax)
        colours = palette[cluster_colour_index(labels[u[keep]], len(palette))]
        ax.add_collection(LineCollection(np.stack([xy[u[keep]], xy[v[keep]]], 1), colors=colours, linewidths=widths,
                                         alpha=0.7, zorder=2))
        ax.scatter(xy[finite, 0], xy[finite, 1], s=14, c=palette[cluster_colour_index(labels[finite], len(palette))],
                   edgecolors="black", linewidths=0.3, zorder=3)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"seed {seed}: {stats.num_clusters} clusters (largest {stats.max_cluster_size}), "
                     f"Q = {stats.modularity:.3f}\ncut weight {stats.cut_weight_fraction:.3f}", fontsize=9)
    gamma = max_cluster_size or "∞"
    missing = int((~finite).sum())
    title = (f"stochastic graph clustering of the camera graph, Γ = {gamma}: {name + ', ' if name else ''}"
             f"{_fmt(scene.num_cameras)} cameras, {_fmt(graph.num_edges)} co-visibility edges "
             "(intra-cluster edges drawn)")
    if missing:
        notes.append(f"{missing} cameras with non-finite poses not drawn")
    fig.suptitle(title + ("\n" + "; ".join(notes) if notes else ""), fontsize=10)
    return fig, [d[1] for d in draws]
