"""One reprojection-error measure, named and in pixels, in ``info``, ``solve`` and the pictures.

The numbers are checked against direct numpy over the residuals and, for COLMAP's own measure,
against pycolmap reading the same model.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sbax.error_measures import colmap_mean_error, error_measure, observation_errors
from sbax.io.colmap import read_colmap
from sbax.io.formats import load_scene
from sbax.synth import SceneKind, SynthSpec, generate_scene, perturb_scene

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "bal"
CRANE = DATA / "colmap" / "crane_mast_8imgs"


def sbax(*args):
    return subprocess.run([sys.executable, "-m", "sbax.cli", *map(str, args)], capture_output=True, text=True)


@pytest.fixture
def crane():
    if not CRANE.exists():
        pytest.skip(f"shared data not found at {CRANE}")
    return CRANE


def test_the_measure_against_numpy():
    rng = np.random.default_rng(0)
    e = rng.gamma(2.0, 1.0, 1000)
    e[[3, 70]] = [np.nan, np.inf]
    m = error_measure(e)
    finite = e[np.isfinite(e)]
    assert (m.num_observations, m.num_nonfinite) == (1000, 2)
    assert m.mean_px == pytest.approx(finite.mean(), rel=1e-15)
    assert m.rms_px == pytest.approx(np.sqrt(np.mean(finite**2)), rel=1e-15)
    assert m.median_px == np.median(finite)
    assert m.rms_px > m.mean_px  # RMS and mean are different numbers: the names say which
    assert set(m.to_dict()) == {"mean_reprojection_error_px", "rms_reprojection_error_px",
                                "median_reprojection_error_px", "num_nonfinite_reprojection_errors"}


def test_info_prints_the_named_measure_in_pixels_and_colmaps_beside_it(crane):
    scene = read_colmap(crane)
    norms = observation_errors(scene)
    out = sbax("info", crane)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    lines = {line.split("  ")[1].strip(): line for line in text.splitlines() if "reprojection error" in line}
    assert f"mean reprojection error    {np.mean(norms):.6g} px" in text
    assert f"RMS reprojection error     {np.sqrt(np.mean(norms**2)):.6g} px  (per observation" in text
    assert f"median reprojection error  {np.median(norms):.6g} px" in text
    # COLMAP's own number for this model is what pycolmap prints: its ERROR column is stale here.
    colmap = pycolmap.Reconstruction(str(crane)).compute_mean_reprojection_error()
    assert f"COLMAP mean reprojection error {colmap:.6g} px" in text
    assert colmap_mean_error(scene) == pytest.approx(colmap, rel=1e-12)
    assert abs(colmap - np.mean(norms)) > 1e-3  # two measures, both shown
    assert "RMS reprojection    " not in text and "MSE" not in text and len(lines) == 4
    info = json.loads(sbax("info", crane, "--json").stdout)
    assert info["mean_reprojection_error_px"] == pytest.approx(np.mean(norms), rel=1e-12)
    rms = np.sqrt(2 * info["initial_cost"] / scene.num_observations)
    assert info["rms_reprojection_error_px"] == pytest.approx(rms, rel=1e-12)
    assert info["median_reprojection_error_px"] == pytest.approx(np.median(norms), rel=1e-12)
    assert info["colmap_mean_reprojection_error_px"] == pytest.approx(colmap, rel=1e-12)
    assert "rms_reprojection_error" not in info and "median_reprojection_error" not in info


def test_solve_reports_the_measure_before_and_after(tmp_path):
    path = tmp_path / "s.txt"
    assert sbax("synth", "--kind", "sequential", "--cameras", "8", "--points", "300", "--output", path).returncode == 0
    assert sbax("perturb", path, "--point-sigma", "0.05", "--camera-sigma", "0.01", "--seed", "1",
                "--output", tmp_path / "p.txt").returncode == 0
    out = sbax("solve", tmp_path / "p.txt", "--output", tmp_path / "out.txt", "--report-json", tmp_path / "r.json")
    assert out.returncode == 0, out.stderr
    report = json.loads((tmp_path / "r.json").read_text())
    before = observation_errors(load_scene(tmp_path / "p.txt"))
    after = observation_errors(load_scene(tmp_path / "out.txt"))
    assert report["initial_mean_reprojection_error_px"] == pytest.approx(before.mean(), rel=1e-9)
    assert report["mean_reprojection_error_px"] == pytest.approx(after.mean(), rel=1e-9)
    assert report["rms_reprojection_error_px"] == pytest.approx(np.sqrt(2 * report["final_cost"] / after.size),
                                                                rel=1e-9)
    assert "colmap_mean_reprojection_error_px" not in report  # not a COLMAP output
    assert "Reprojection error (px):" in out.stdout
    row = next(line for line in out.stdout.splitlines() if line.strip().startswith("mean (of ‖r‖)"))
    assert row.split()[-2:] == [f"{before.mean():.6g}", f"{after.mean():.6g}"]


def test_the_histogram_legend_names_the_measure():
    from sbax.viz.figures import error_histogram_figure
    from sbax.viz.scene_data import scene_data

    scene = perturb_scene(generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=8, num_points=300, seed=0)),
                          point_sigma=0.01, camera_sigma=0.0, seed=1)
    data = scene_data(scene, "s")
    fig = error_histogram_figure([data])
    (label,) = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    m = error_measure(data.observation_errors)
    assert label.startswith(f"s: mean {m.mean_px:.3g} px, RMS {m.rms_px:.3g} px, median {m.median_px:.3g} px")
