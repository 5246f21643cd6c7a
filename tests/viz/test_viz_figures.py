"""PNG figures: plot-scene, plot-errors, plot-clusters (size, non-blank content, one picture per seed)."""

from __future__ import annotations

import numpy as np
import pytest

from sbax.cli import main
from sbax.clustering import camera_graph
from sbax.io.formats import save_scene
from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene
from sbax.viz.figures import clusters_figure
from sbax.viz.palette import cluster_palette


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("figures")
    truth = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=60, num_points=3000, num_landmarks=4,
                                     seed=0))
    before = perturb_scene(truth, point_sigma=0.1, camera_sigma=0.1, seed=1)
    save_scene(d / "truth.txt", truth)
    save_scene(d / "before.txt", before)
    return d, truth


def _read_png(path) -> np.ndarray:
    import matplotlib.image

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(path)
    return (img[..., :3] * 255).round().astype(np.int16)


def _count_colour(img: np.ndarray, hex_colour: str, tol: int = 3) -> int:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
    return int((np.abs(img - rgb).max(-1) <= tol).sum())


def _non_white_fraction(img: np.ndarray) -> float:
    return float((img.min(-1) < 235).mean())


def test_plot_scene_before_after(files, tmp_path):
    d, _ = files
    out = tmp_path / "scene.png"
    assert main(["plot-scene", str(d / "before.txt"), "--compare", str(d / "truth.txt"), "--output", str(out)]) == 0
    assert 20_000 < out.stat().st_size < 1_000_000
    img = _read_png(out)
    h, w = img.shape[:2]
    assert w > 800 and h > 400
    assert _non_white_fraction(img) > 0.03
    chroma = img.max(-1) - img.min(-1)
    left, right = chroma[:, : int(0.45 * w)], chroma[:, int(0.45 * w): int(0.88 * w)]
    assert (left > 60).sum() > 2000 and (right > 60).sum() > 2000, "both scenes must be drawn"


def test_plot_errors_histograms_both_scenes(files, tmp_path):
    d, _ = files
    out = tmp_path / "errors.png"
    assert main(["plot-errors", str(d / "before.txt"), str(d / "truth.txt"), "--output", str(out)]) == 0
    assert 10_000 < out.stat().st_size < 500_000
    img = _read_png(out)
    palette = cluster_palette()
    assert _count_colour(img, palette[0]) > 300 and _count_colour(img, palette[1]) > 300  # two outlines


def test_plot_clusters_one_picture_per_seed(files, tmp_path):
    d, truth = files
    outs = {}
    for seeds in ("0", "1", "0"):
        out = tmp_path / f"clusters-{len(outs)}.png"
        assert main(["plot-clusters", str(d / "truth.txt"), "--seeds", seeds, "--max-cluster-size", "10", "--output",
                     str(out)]) == 0
        assert 10_000 < out.stat().st_size < 300_000
        outs[len(outs)] = _read_png(out)
    a, _, again = outs[0], outs[1], outs[2]
    assert np.array_equal(a, again), "the same seed must give the same picture"
    # Compare the panels only (the titles name the seed, so they differ anyway).
    fig, (la, lb) = clusters_figure(truth, seeds=[0, 1], max_cluster_size=10)
    assert not _same_partition(la, lb)
    fig.canvas.draw()
    panels = []
    for ax in fig.axes:
        box = ax.get_window_extent()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        top = rgba.shape[0] - int(box.y1)
        bottom = rgba.shape[0] - int(box.y0)
        panels.append(rgba[top + 2: bottom - 2, int(box.x0) + 2: int(box.x1) - 2, :3].astype(np.int16))
    h = min(p.shape[0] for p in panels)
    w = min(p.shape[1] for p in panels)
    changed = (np.abs(panels[0][:h, :w] - panels[1][:h, :w]).max(-1) > 30).mean()
    assert changed > 0.002, f"seeds 0 and 1 drew nearly the same panel ({changed:.4f} of pixels differ)"


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    pairs = set(zip(a.tolist(), b.tolist()))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def test_clusters_figure_draws_intra_cluster_edges_and_cluster_colours(files):
    _, truth = files
    from matplotlib.collections import LineCollection, PathCollection

    fig, (labels,) = clusters_figure(truth, seeds=[3], max_cluster_size=10)
    graph = camera_graph(truth.camera_index, truth.point_index, truth.num_cameras)
    intra = int((labels[graph.edges[:, 0]] == labels[graph.edges[:, 1]]).sum())
    (ax,) = fig.axes
    edges = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert [len(c.get_segments()) for c in edges] == [intra]
    assert 0 < intra < graph.num_edges  # some edges are cut, some kept
    (dots,) = [c for c in ax.collections if isinstance(c, PathCollection)]
    face = np.round(dots.get_facecolors()[:, :3] * 255).astype(int)
    palette = np.array([[int(h[i:i + 2], 16) for i in (1, 3, 5)] for h in cluster_palette()])
    assert np.array_equal(face, palette[labels % 20])
    assert np.unique(labels).size == labels.max() + 1 >= truth.num_cameras / 10

    fig, _ = clusters_figure(truth, seeds=[3], max_cluster_size=10, max_edges=5)
    assert [len(c.get_segments()) for c in fig.axes[0].collections if isinstance(c, LineCollection)] == [5]
    assert "5 heaviest" in fig._suptitle.get_text()


def test_bad_arguments_exit_with_one_line(files, tmp_path, capsys):
    d, _ = files
    assert main(["plot-scene", str(d / "truth.txt"), "--output", str(tmp_path / "x.jpg")]) == 2
    assert main(["view", str(tmp_path / "missing.txt"), "--output", str(tmp_path / "x.html")]) == 2
    assert main(["plot-clusters", str(d / "truth.txt"), "--seeds", "-1", "--output", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("sbax: error: ") for line in err)
