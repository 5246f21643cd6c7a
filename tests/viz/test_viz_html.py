"""``sbax view``: the page draws in a real (headless) Chromium and asks for nothing over the network;
the figure holds what it should (decimation stated, degenerate input survives, frusta geometry)."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest

from sbax.cli import main
from sbax.io.formats import save_scene
from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene
from sbax.viz.html import READY_ATTRIBUTE, ViewOptions, scene_figure
from sbax.viz.scene_data import (
    ClusteringSpec,
    Colouring,
    frustum_segments,
    majority_labels,
    point_mean_errors,
    polyline_with_gaps,
    scene_data,
)

WIDTH, HEIGHT = 1400, 850
READY_JS = f"document.body && document.body.getAttribute('{READY_ATTRIBUTE}') === 'ready'"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    d = tmp_path_factory.mktemp("view")
    truth = generate_scene(SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=40, num_points=2500, num_landmarks=3,
                                     seed=2))
    before = perturb_scene(truth, point_sigma=0.1, camera_sigma=0.1, seed=1)
    save_scene(d / "truth.txt", truth)
    save_scene(d / "before.txt", before)
    return d, truth, before


def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    img = matplotlib.image.imread(io.BytesIO(png), format="png")
    return (img[..., :3] * 255).round().astype(np.int16)


def _drawn(region: np.ndarray) -> tuple[int, int]:
    """(chromatic pixels, distinct chromatic colours) in an [h, w, 3] region: the point cloud and
    frusta are colour, while text, axes, grid and the scene background are grey or near-white."""
    chroma = region.max(-1) - region.min(-1)
    coloured = region[chroma > 60]
    distinct = np.unique(coloured // 16, axis=0).shape[0] if coloured.size else 0
    return int(coloured.shape[0]), int(distinct)


def _scene_region(img: np.ndarray, x0: float, x1: float) -> np.ndarray:
    h, w = img.shape[:2]
    return img[int(0.15 * min(h, 800)):int(0.85 * min(h, 800)), int(x0 * w):int(x1 * w)]


@pytest.mark.chromium
def test_view_page_draws_both_scenes_and_makes_no_request(browser, scenes, tmp_path):
    d, _, _ = scenes
    out = tmp_path / "scene.html"
    assert main(["view", str(d / "before.txt"), "--compare", str(d / "truth.txt"), "--output", str(out)]) == 0
    page = browser.open(out.as_uri(), width=WIDTH, height=HEIGHT, ready_js=READY_JS)
    assert page.loaded and page.ready, "the page did not finish drawing"
    # The monitor sees the page's own load, so an empty list below is a real "no request".
    assert any(u.startswith("file://") for u in page.request_urls), page.request_urls
    assert page.remote_request_urls == []
    img = _pixels(page.screenshot_png)
    assert img.shape[:2] == (HEIGHT, WIDTH)
    for name, (x0, x1) in {"before": (0.05, 0.45), "after": (0.55, 0.85)}.items():
        pixels, colours = _drawn(_scene_region(img, x0, x1))
        assert pixels > 500 and colours > 15, f"{name} scene looks blank: {pixels} coloured pixels, {colours} colours"


@pytest.mark.chromium
def test_page_check_catches_a_network_request_and_a_blank_canvas(browser, scenes, tmp_path):
    """The same figure with plotly.js from the CDN: the request is seen and, with no network,
    nothing is drawn, so the two checks above can fail."""
    _, truth, _ = scenes
    fig, _ = scene_figure([scene_data(truth, "truth")], ViewOptions())
    out = tmp_path / "cdn.html"
    out.write_text(fig.to_html(include_plotlyjs="cdn", full_html=True))
    page = browser.open(out.as_uri(), width=WIDTH, height=HEIGHT, ready_js="window.Plotly", timeout=2)
    assert any("cdn.plot.ly" in u for u in page.remote_request_urls), page.request_urls
    pixels, _ = _drawn(_scene_region(_pixels(page.screenshot_png), 0.05, 0.85))
    assert pixels < 50


def test_view_html_is_self_contained_and_states_decimation(scenes, tmp_path, capsys):
    d, truth, _ = scenes
    out = tmp_path / "small.html"
    assert main(["view", str(d / "truth.txt"), "--max-points", "500", "--output", str(out)]) == 0
    html = out.read_text()
    assert not re.search(r"<script[^>]+src=", html), "plotly.js must be inline"
    assert "Plotly.newPlot" in html and len(html) > 3_000_000  # plotly.js itself is inline
    stated = f"showing 500 of {truth.num_points:,} points (seeded uniform sample, seed 0)"
    assert stated in html and stated in capsys.readouterr().out
    fig, notes = scene_figure([scene_data(truth)], ViewOptions(max_points=500))
    points, grey, _ = fig.data
    assert len(points.x) + len(grey.x) == 500


def test_before_after_share_axes_view_and_colour_scale(scenes):
    _, truth, before = scenes
    fig, _ = scene_figure([scene_data(before, "before"), scene_data(truth, "after")], ViewOptions())
    assert fig.layout.scene.xaxis.range == fig.layout.scene2.xaxis.range
    assert fig.layout.scene.camera == fig.layout.scene2.camera
    assert [t.scene for t in fig.data] == ["scene"] * 3 + ["scene2"] * 3
    assert fig.data[0].marker.coloraxis == fig.data[3].marker.coloraxis == "coloraxis"
    # colour = log10 of the mean reprojection error per point; the perturbed scene is the worse one
    assert np.median(fig.data[0].marker.color) > np.median(fig.data[3].marker.color) + 0.5


def test_degenerate_scene_is_drawn_and_explained(scenes):
    _, truth, _ = scenes
    bad = perturb_scene(truth, point_sigma=0.0, camera_sigma=0.0, seed=0)
    bad.points[:7] = np.nan
    bad.rotations[0] = np.nan
    keep = ~np.isin(bad.point_index, np.arange(7, 20))  # points 7..19 lose their observations
    bad.observations = bad.observations[keep]
    bad.camera_index, bad.point_index = bad.camera_index[keep], bad.point_index[keep]
    data = scene_data(bad, "bad")
    assert np.isnan(data.point_errors[7:20]).all() and (data.track_lengths[7:20] == 0).all()
    fig, notes = scene_figure([data], ViewOptions())
    text = " ".join(notes)
    assert "7 points with non-finite coordinates" in text
    assert "1 cameras with non-finite poses" in text
    assert "in grey" in text
    points, grey, cameras = fig.data
    assert len(grey.x) >= 13 and np.isfinite(points.x).all()
    assert len(cameras.x) == (bad.num_cameras - 1) * 8 * 3

    empty = perturb_scene(truth, point_sigma=0.0, camera_sigma=0.0, seed=0)
    empty.observations = empty.observations[:0]
    empty.camera_index, empty.point_index = empty.camera_index[:0], empty.point_index[:0]
    for colouring in Colouring:
        fig, _ = scene_figure([scene_data(empty, clustering=ClusteringSpec(10))], ViewOptions(colouring=colouring))
        assert len(fig.data[1].x) == truth.num_points  # every point grey: nothing observes it


def test_frusta_point_the_way_the_camera_looks():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.standard_normal((5, 3))).as_matrix()
    C = rng.standard_normal((5, 3))
    for sign in (-1.0, 1.0):
        seg = frustum_segments(C, R, sign, size=2.0)
        assert seg.shape == (5, 8, 2, 3)
        assert np.allclose(seg[:, :4, 0], C[:, None])  # spokes start at the centre
        corners_cam = np.einsum("mij,mcj->mci", R, seg[:, :4, 1] - C[:, None])  # back to camera axes
        assert np.allclose(corners_cam[..., 2], 2.0 * sign)  # in front of the camera
        assert np.allclose(seg[:, 4:, 0], seg[:, :4, 1])  # the rim joins the corners
    line = polyline_with_gaps(seg)
    assert line.shape == (5 * 8 * 3, 3) and np.isnan(line[2::3]).all() and np.isfinite(line[0::3]).all()


def test_point_errors_and_majority_clusters_against_loops():
    rng = np.random.default_rng(3)
    pt = rng.integers(0, 30, 400)
    cam = rng.integers(0, 12, 400)
    err = rng.random(400)
    err[rng.random(400) < 0.1] = np.nan
    labels = rng.integers(0, 4, 12)
    mean = point_mean_errors(pt, err, 32)
    maj = majority_labels(pt, cam, labels, 32)
    for p in range(32):
        e = err[(pt == p) & np.isfinite(err)]
        assert (np.isnan(mean[p]) if e.size == 0 else np.isclose(mean[p], np.mean(e)))
        votes = np.bincount(labels[cam[pt == p]], minlength=4)
        assert maj[p] == (votes.argmax() if votes.sum() else -1)


def test_cluster_colouring_colours_cameras_and_points_by_cluster(scenes):
    _, truth, _ = scenes
    data = scene_data(truth, clustering=ClusteringSpec(max_cluster_size=8, seed=0))
    assert data.camera_labels.max() + 1 >= truth.num_cameras / 8
    fig, _ = scene_figure([data], ViewOptions(colouring="cluster"))
    cameras = fig.data[2]
    colour = np.asarray(cameras.line.color).reshape(truth.num_cameras, 24)
    assert (colour == colour[:, :1]).all()  # one colour per frustum
    assert np.array_equal(colour[:, 0], data.camera_labels % 20)
    assert np.array_equal(np.asarray(fig.data[0].marker.color), data.point_labels[data.point_labels >= 0] % 20)
