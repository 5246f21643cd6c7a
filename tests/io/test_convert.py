"""``sbax convert IN OUT`` and the scene-output rule for paths without a suffix, through the real
entry point (``sbax.cli.main`` in this process).

Conversions are judged by cost (½Σr² as sbax evaluates it, in each format's own camera model),
to 1e-9 relative: the poses pass through a rotation matrix and the principal point is added
and subtracted, so the numbers agree to rounding (about 1e-15 on these scenes), not bit for bit.
Every refusal exits 2 with one line on stderr and leaves the folder as it was (SHA-256 of every
file before and after, inputs included).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from sbax.cli import main
from tests.conftest import DATA, LADYBUG_SUBSET, require

BUNDLER = DATA / "bundler" / "kermit_bundle.out"
CRANE = DATA / "colmap" / "crane_mast_8imgs"  # 8 images sharing one SIMPLE_RADIAL camera
TINY = DATA / "tiny" / "dubrovnik-3-7-pre.txt"
LIBMV = DATA / "libmv" / "problem_01.bin"
RELATIVE = 1e-9


def snapshot(*roots: Path) -> dict[str, str]:
    out = {}
    for root in roots:
        paths = sorted(root.rglob("*")) if root.is_dir() else [root]
        for p in paths:
            out[str(p)] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run(capsys, *args) -> tuple[int, list[str], str]:
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, [line for line in err.splitlines() if line.strip()], out


def refused(capsys, roots, args, words: str) -> str:
    before = snapshot(*roots)
    code, err, _ = run(capsys, *args)
    assert code == 2, (code, err)
    assert len(err) == 1, err
    assert err[0].startswith("sbax: error: ") and "internal error" not in err[0], err[0]
    assert words in err[0], err[0]
    assert snapshot(*roots) == before, "a refused command changed a file"
    return err[0]


def cost(path: Path) -> float:
    from sbax.ba import problem_from_scene
    from sbax.evaluator import Evaluator
    from sbax.io.formats import load_scene

    problem = problem_from_scene(load_scene(path))
    return float(Evaluator(problem).cost(problem.values()))


def converted(capsys, src: Path, dst: Path, *extra) -> list[str]:
    """Runs ``sbax convert src dst``; exit 0, the input unchanged; returns the stderr lines."""
    before = snapshot(src)
    code, err, out = run(capsys, "convert", src, dst, *extra)
    assert code == 0, err
    assert snapshot(src) == before, "the input changed"
    assert f"-> {dst}" in out
    return err


def assert_same_cost(a: float, b: float) -> None:
    assert abs(a - b) <= RELATIVE * abs(a), (a, b, abs(a - b) / abs(a))


def test_bal_to_colmap_to_bal_keeps_the_cost(capsys, tmp_path):
    src = require(LADYBUG_SUBSET)  # SNAVELY with k1, k2: COLMAP's RADIAL holds it
    model = tmp_path / "model"
    model.mkdir()
    err = converted(capsys, src, model)
    assert len(err) == 1 and err[0].startswith("sbax: warning: ") and "RADIAL" in err[0], err
    assert sorted(p.name for p in model.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    cameras = [line.split() for line in (model / "cameras.txt").read_text().splitlines() if not line.startswith("#")]
    assert {c[1] for c in cameras} == {"RADIAL"} and len(cameras) == 49
    back = tmp_path / "back.txt"
    converted(capsys, model, back)
    c0, c1, c2 = cost(src), cost(model), cost(back)
    assert_same_cost(c0, c1)
    assert_same_cost(c0, c2)


def test_bal_to_a_new_binary_model_with_format(capsys, tmp_path):
    src = require(TINY)
    model = tmp_path / "bin-model"  # no such folder: --format names it
    converted(capsys, src, model, "--format", "colmap-binary")
    assert sorted(p.name for p in model.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    assert_same_cost(cost(src), cost(model))


def test_bundler_to_bal_and_through_colmap_back_to_bundler(capsys, tmp_path):
    src = require(BUNDLER)
    bal = tmp_path / "kermit.txt"
    err = converted(capsys, src, bal)  # same camera model; only the two cameras with f = 0 have no place in BAL
    assert len(err) == 1 and err[0].endswith("2 unregistered Bundler cameras (f = 0) are not kept"), err
    assert_same_cost(cost(src), cost(bal))
    model = tmp_path / "model"
    model.mkdir()
    converted(capsys, src, model)
    again = tmp_path / "again.out"
    converted(capsys, model, again)
    c0 = cost(src)
    assert_same_cost(c0, cost(model))
    assert_same_cost(c0, cost(again))


def test_colmap_with_a_shared_camera_to_bal(capsys, tmp_path):
    from sbax.io.bal import read_bal

    src = require(CRANE)
    out = tmp_path / "crane.txt"
    err = converted(capsys, src, out)
    assert len(err) == 1 and "8 images sharing 1 COLMAP cameras get one camera each" in err[0], err
    scene = read_bal(out)
    assert scene.num_cameras == 8 and np.all(scene.intrinsics[:, 2] == 0.0)  # SIMPLE_RADIAL: k2 = 0
    assert np.all(scene.intrinsics == scene.intrinsics[0])  # the shared values, once per image
    assert_same_cost(cost(src), cost(out))


def test_colmap_cameras_bal_cannot_express_are_refused(capsys, tmp_path):
    from sbax.io.colmap import read_colmap, write_colmap
    from sbax.io.scene import CameraModel

    scene = read_colmap(require(CRANE))
    f, cx, cy = scene.intrinsics[0, :3]
    scene.camera_model = CameraModel.PINHOLE
    scene.intrinsics = np.array([[f, 1.01 * f, cx, cy]])
    src = tmp_path / "pinhole"
    write_colmap(src, scene)
    refused(capsys, [tmp_path], ["convert", src, tmp_path / "p.txt"], "PINHOLE camera 1 has fx")
    astro = require(DATA / "colmap" / "astrovision_opnav_022")  # one PINHOLE camera, fx != fy, shared by every image
    line = refused(capsys, [tmp_path, astro], ["convert", astro, tmp_path / "a.txt"], "cannot convert")
    assert "PINHOLE camera 1 has fx 10714.9921875 != fy 10721.8828125 (1 of 1 cameras)" in line, line
    refused(capsys, [tmp_path], ["convert", require(LIBMV), tmp_path / "l.txt"],
            "LIBMV cameras cannot be expressed exactly as SNAVELY cameras")
    code, err, _ = run(capsys, "convert", src, tmp_path / "p.ply")  # a point cloud holds any scene
    assert code == 0 and err == []


@pytest.mark.parametrize("command", ["convert", "solve", "perturb", "synth"])
def test_a_path_without_suffix_is_refused(capsys, tmp_path, command):
    src = require(TINY)
    target = tmp_path / "result"
    args = {"convert": ["convert", src, target], "solve": ["solve", src, "--output", target],
            "perturb": ["perturb", src, "--point-sigma", "1", "--camera-sigma", "1", "--output", target],
            "synth": ["synth", "--cameras", "5", "--points", "50", "--output", target]}[command]
    line = refused(capsys, [tmp_path, src], args, "no suffix and no such folder; name a BAL file (.txt, .bz2, .gz)")
    assert "an existing folder for a COLMAP model" in line
    assert not target.exists()


def test_an_existing_output_needs_overwrite(capsys, tmp_path):
    src = require(TINY)
    out = tmp_path / "out.txt"
    converted(capsys, src, out)
    refused(capsys, [tmp_path, src], ["convert", src, out], f"OUT {out} exists; pass --overwrite")
    model = tmp_path / "model"
    model.mkdir()
    converted(capsys, src, model)
    refused(capsys, [tmp_path, src], ["convert", src, model], "(holds cameras.txt) exists; pass --overwrite")
    converted(capsys, src, out, "--overwrite")
    converted(capsys, src, model, "--overwrite")
    assert_same_cost(cost(src), cost(model))


def test_the_input_is_never_the_output(capsys, tmp_path):
    src = tmp_path / "in.txt"
    src.write_bytes(require(TINY).read_bytes())
    refused(capsys, [tmp_path], ["convert", src, src], f"OUT {src} is the input: convert never replaces its input")
    refused(capsys, [tmp_path], ["convert", src, src, "--overwrite"], "is the input")
    model = tmp_path / "model"
    model.mkdir()
    converted(capsys, src, model)
    refused(capsys, [tmp_path], ["convert", model, model, "--overwrite"], "is the input")
    refused(capsys, [tmp_path], ["convert", model, model / "x.txt"], "lies inside the input folder")



def test_a_colmap_input_into_a_new_folder(capsys, tmp_path):
    src = require(CRANE)
    copy = tmp_path / "copy"  # no suffix, no folder, but the input is a COLMAP model: a new one in its format
    assert converted(capsys, src, copy) == []
    assert sorted(p.name for p in copy.iterdir()) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert_same_cost(cost(src), cost(copy))
    binary = tmp_path / "binary"
    converted(capsys, copy, binary, "--format", "colmap-binary")
    assert sorted(p.name for p in binary.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    refused(capsys, [tmp_path], ["convert", copy, binary, "--format", "colmap", "--overwrite"],
            "holds a COLMAP binary model (cameras.bin)")


def test_a_rig_model_to_bal_says_the_rigs_are_not_kept(capsys, tmp_path):
    from tests.io.test_colmap_rigs import trivial_rig_model

    require(CRANE)
    folder, _, _ = trivial_rig_model(DATA, tmp_path, CRANE.name)
    out = tmp_path / "rig.txt"
    err = converted(capsys, folder, out)
    assert len(err) == 1 and err[0].endswith("COLMAP rigs and frames are not kept (each image keeps its own pose)"), err
    assert_same_cost(cost(folder), cost(out))
