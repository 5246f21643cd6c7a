"""The picture subcommands of ``sbax``: ``view``, ``plot-scene``, ``plot-errors``, ``plot-clusters``.

Parsing imports nothing heavy; plotly and matplotlib are imported when a command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sbax.arguments import COUNT, SEED, float_in, int_in, values
from sbax.diagnostics import require_observations
from sbax.io._text import atomic_output
from sbax.viz.scene_data import Colouring

DPI = int_in(10, 1200)


def _output(path: str, suffix: str, inputs: list[str]) -> Path:
    """The picture's path, checked before any work by the output rule of ``sbax.io.outputs``."""
    from sbax.io.outputs import OutputSpec, check_outputs

    check_outputs([OutputSpec("--output", path, suffixes=(suffix,))], inputs,
                  replace_hint={"--output": "a picture never replaces its input; choose another path"})
    return Path(path)


def _load(path: str):
    from sbax.io.formats import load_scene

    if not Path(path).exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    scene = load_scene(path)
    require_observations(scene, path, "draw")
    return scene


def _clustering(args):
    from sbax.viz.scene_data import ClusteringSpec

    if args.max_cluster_size < 0:
        raise ValueError(f"--max-cluster-size must be >= 0, got {args.max_cluster_size}")
    return ClusteringSpec(max_cluster_size=args.max_cluster_size, seed=args.cluster_seed)


def _scene_datas(args):
    from sbax.viz.scene_data import scene_data

    clustering = _clustering(args) if args.color == "cluster" else None
    paths = [args.path] + ([args.compare] if args.compare else [])
    names = args.names or ([Path(args.path).name] if not args.compare else ["before", "after"])
    if len(names) != len(paths):
        raise ValueError(f"--names needs {len(paths)} names, got {len(names)}")
    return [scene_data(_load(p), n, clustering=clustering) for p, n in zip(paths, names)]


def cmd_view(args) -> int:
    from sbax.viz.html import ViewOptions, write_view_html

    out = _output(args.output, ".html", [args.path, args.compare])
    options = ViewOptions(colouring=args.color, max_points=args.max_points or None,
                          max_cameras=args.max_cameras or None, seed=args.seed, clustering=_clustering(args),
                          point_size=args.point_size)
    options.validate()
    datas = _scene_datas(args)
    with atomic_output(out, make_parents=False) as tmp:
        notes = write_view_html(tmp, datas, options)
    size = out.stat().st_size / 2**20
    shown = notes and "; ".join(notes) or "all points and cameras shown"
    print(f"wrote {out} ({size:.1f} MB, opens without network): " + shown)
    return 0


def cmd_plot_scene(args) -> int:
    from sbax.viz.figures import save_figure, scene_views_figure

    out = _output(args.output, ".png", [args.path, args.compare])
    fig = scene_views_figure(_scene_datas(args), colouring=args.color, max_points=args.max_points or None,
                             seed=args.seed)
    with atomic_output(out, make_parents=False) as tmp:
        save_figure(fig, tmp, dpi=args.dpi)
    print(f"wrote {out}")
    return 0


def cmd_plot_errors(args) -> int:
    from sbax.viz.figures import error_histogram_figure, save_figure
    from sbax.viz.scene_data import scene_data

    out = _output(args.output, ".png", list(args.paths))
    names = args.names or (["before", "after"] if len(args.paths) == 2 else [Path(p).name for p in args.paths])
    if len(names) != len(args.paths):
        raise ValueError(f"--names needs {len(args.paths)} names, got {len(names)}")
    datas = [scene_data(_load(p), n) for p, n in zip(args.paths, names)]
    figure = error_histogram_figure(datas, bins=args.bins)
    with atomic_output(out, make_parents=False) as tmp:
        save_figure(figure, tmp, dpi=args.dpi)
    print(f"wrote {out}")
    return 0


def cmd_plot_clusters(args) -> int:
    from sbax.viz.figures import clusters_figure, save_figure

    out = _output(args.output, ".png", [args.path])
    fig, labels = clusters_figure(_load(args.path), seeds=args.seeds, max_cluster_size=args.max_cluster_size or None,
                                  name=Path(args.path).name, max_edges=args.max_edges, show_cut_edges=args.cut_edges)
    with atomic_output(out, make_parents=False) as tmp:
        save_figure(fig, tmp, dpi=args.dpi)
    counts = ", ".join(f"seed {s}: {int(lab.max()) + 1 if lab.size else 0} clusters"
                       for s, lab in zip(args.seeds, labels))
    print(f"wrote {out} ({counts})")
    return 0


def _add_scene_arguments(p: argparse.ArgumentParser, max_points: int) -> None:
    p.add_argument("path", help="a scene (BAL, Bundler .out, COLMAP folder, libmv .bin)")
    p.add_argument("--compare", metavar="OTHER", help="a second scene drawn beside the first (before/after)")
    p.add_argument("--names", nargs="+", help="titles of the scenes (default: the file name, or before/after)")
    p.add_argument("--color", default="error", choices=values(Colouring),
                   help="points coloured by mean reprojection error (px), track length, or camera cluster")
    p.add_argument("--max-points", type=COUNT, default=max_points,
                   help="decimate larger scenes to this many points (0: all)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the decimation sample")
    p.add_argument("--max-cluster-size", type=COUNT, default=100,
                   help="--color cluster: Γ, as in sbax solve (0: one cluster)")
    p.add_argument("--cluster-seed", type=SEED, default=0,
                   help="--color cluster: the clustering's seed (as sbax solve --seed)")


def add_viz_parsers(sub) -> None:
    """Registers the picture subcommands on the ``sbax`` subparsers."""
    p = sub.add_parser("view", help="interactive 3D view of a scene (self-contained HTML)")
    _add_scene_arguments(p, 100_000)
    p.add_argument("--max-cameras", type=COUNT, default=5000,
                   help="decimate larger scenes to this many cameras (0: all)")
    p.add_argument("--point-size", type=float_in(0.0, 100.0, above=True), default=2.0,
                   help="marker size of the points, pixels")
    p.add_argument("--output", required=True, help="the .html file to write")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("plot-scene", help="top and side views of a scene (PNG), before/after with --compare")
    _add_scene_arguments(p, 200_000)
    p.add_argument("--dpi", type=DPI, default=110, help="resolution of the PNG")
    p.add_argument("--output", required=True, help="the .png file to write")
    p.set_defaults(func=cmd_plot_scene)

    p = sub.add_parser("plot-errors", help="histogram of reprojection errors of one or more scenes (PNG)")
    p.add_argument("paths", nargs="+", help="scenes, e.g. BEFORE AFTER")
    p.add_argument("--names", nargs="+", help="a legend label per scene (default: the file names)")
    p.add_argument("--bins", type=int_in(1, 10_000), default=60, help="histogram bins")
    p.add_argument("--dpi", type=DPI, default=110, help="resolution of the PNG")
    p.add_argument("--output", required=True, help="the .png file to write")
    p.set_defaults(func=cmd_plot_errors)

    p = sub.add_parser("plot-clusters", help="stochastic clusterings of the camera graph at the camera positions (PNG)")
    p.add_argument("path", help="a scene (BAL, Bundler .out, COLMAP folder, libmv .bin)")
    p.add_argument("--seeds", type=SEED, nargs="+", default=[0], help="one panel per seed")
    p.add_argument("--max-cluster-size", type=COUNT, default=100, help="Γ (0: one cluster)")
    p.add_argument("--max-edges", type=COUNT, default=50_000,
                   help="draw at most this many (the heaviest) intra-cluster edges")
    p.add_argument("--cut-edges", action="store_true", help="also draw the edges between clusters, in grey")
    p.add_argument("--dpi", type=DPI, default=100, help="resolution of the PNG")
    p.add_argument("--output", required=True, help="the .png file to write")
    p.set_defaults(func=cmd_plot_clusters)
