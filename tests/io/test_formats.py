"""load_scene / save_scene dispatch on the path."""

from __future__ import annotations

import numpy as np
import pytest

from sbax.errors import SbaxInputError
from sbax.io.formats import detect_format, load_scene, save_scene
from sbax.io.scene import CameraModel

REAL = {
    "bundler/Balbianello.out": ("bundler", CameraModel.SNAVELY, 5, 544, 1417),
    "bundler/kermit_bundle.out": ("bundler", CameraModel.SNAVELY, 9, 634, 2039),
    "colmap/lund_door_gt": ("colmap", CameraModel.SIMPLE_RADIAL, 12, 11384, 73327),
    "colmap/crane_mast_8imgs": ("colmap", CameraModel.SIMPLE_RADIAL, 8, 2122, 6037),
    "colmap/astrovision_opnav_022": ("colmap-binary", CameraModel.PINHOLE, 4, 1465, 4673),
    "libmv/problem_01.bin": ("libmv", CameraModel.LIBMV, 333, 26, 5421),
    "libmv/problem_02.bin": ("libmv", CameraModel.LIBMV, 440, 71, 16718),
    "libmv/problem_03.bin": ("libmv", CameraModel.LIBMV, 500, 37, 6184),
    "tiny/dubrovnik-3-7-pre.txt": ("bal", CameraModel.SNAVELY, 3, 7, 19),
    "ladybug/problem-49-7776-pre.txt": ("bal", CameraModel.SNAVELY, 49, 7776, 31843),
}


@pytest.mark.parametrize("name", sorted(REAL))
def test_load_scene_dispatches(data_dir, name):
    fmt, model, m, n, q = REAL[name]
    assert detect_format(data_dir / name) == fmt
    scene = load_scene(data_dir / name)
    assert scene.camera_model == model
    assert (scene.num_cameras, scene.num_points, scene.num_observations) == (m, n, q)


def test_save_scene_by_suffix(data_dir, tmp_path, scenes_equal):
    bal = load_scene(data_dir / "tiny" / "dubrovnik-3-7-pre.txt")
    save_scene(tmp_path / "a.txt", bal)
    scenes_equal(bal, load_scene(tmp_path / "a.txt"))
    save_scene(tmp_path / "a.txt.bz2", bal)
    scenes_equal(bal, load_scene(tmp_path / "a.txt.bz2"))
    save_scene(tmp_path / "a.out", bal)
    assert detect_format(tmp_path / "a.out") == "bundler"
    again = load_scene(tmp_path / "a.out")
    assert np.array_equal(again.observations, bal.observations) and np.array_equal(again.points, bal.points)
    save_scene(tmp_path / "a.ply", bal)
    assert (tmp_path / "a.ply").read_bytes().startswith(b"ply\n")

    colmap = load_scene(data_dir / "colmap" / "crane_mast_8imgs")
    save_scene(tmp_path / "model", colmap)
    assert (tmp_path / "model" / "cameras.txt").exists()
    scenes_equal(colmap, load_scene(tmp_path / "model"), skip_extras=("colmap_point_errors",))  # ERROR: recomputed
    save_scene(tmp_path / "model_bin", colmap, binary=True)
    assert detect_format(tmp_path / "model_bin") == "colmap-binary"
    scenes_equal(colmap, load_scene(tmp_path / "model_bin"), skip_extras=("colmap_source", "colmap_point_errors"))
    save_scene(tmp_path / "like", colmap, like=data_dir / "colmap" / "astrovision_opnav_022")
    assert detect_format(tmp_path / "like") == "colmap-binary"
    save_scene(tmp_path / "named.dat", bal, like="bundler")
    assert (tmp_path / "named.dat").read_bytes().startswith(b"# Bundle file v0.3\n")


def test_save_scene_refusals(data_dir, tmp_path):
    colmap = load_scene(data_dir / "colmap" / "crane_mast_8imgs")
    with pytest.raises(ValueError, match="BAL stores SNAVELY"):
        save_scene(tmp_path / "x.txt", colmap)
    with pytest.raises(ValueError, match="Bundler stores SNAVELY"):
        save_scene(tmp_path / "x.out", colmap)
    with pytest.raises(ValueError, match="libmv"):
        save_scene(tmp_path / "x.bin", colmap)
    with pytest.raises(ValueError, match="neither a format"):
        save_scene(tmp_path / "x.txt", colmap, like="nonsense")
    libmv = load_scene(data_dir / "libmv" / "problem_01.bin")
    with pytest.raises(ValueError, match="LIBMV"):
        save_scene(tmp_path / "lib", libmv)


def test_bin_that_is_not_libmv_is_bal(tmp_path):
    (tmp_path / "p.bin").write_text("1 1 1\n0 0 1.5 2.5\n" + "0\n" * 9 + "1\n2\n3\n")
    assert detect_format(tmp_path / "p.bin") == "bal"
    assert load_scene(tmp_path / "p.bin").num_observations == 1


def test_missing_paths(tmp_path):
    for name in ("nope.txt", "nope.out", "nope.bin"):
        with pytest.raises(SbaxInputError, match="no such file"):
            load_scene(tmp_path / name)
    with pytest.raises(SbaxInputError, match="not a COLMAP"):
        load_scene(tmp_path)
