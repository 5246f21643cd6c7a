"""COLMAP >= 3.12 models (rigs and frames): read as COLMAP reads them, written back with the
refined poses, the ERROR column recomputed, and a model folder replaced all or nothing.

The shared models predate rigs and frames, so the tests give them some: the files are written
here straight from COLMAP's format (``reconstruction_io_text.cc`` / ``_binary.cc``), not with
sbax's writer, and the poses are checked with scipy's rotations, not sbax's.
"""

from __future__ import annotations

import json
import logging
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sbax import SolverOptions, TrustRegionOptions, problem_from_scene, scene_with_values, solve
from sbax.errors import SbaxInputError
from sbax.io.colmap import point_errors, read_colmap, write_colmap
from sbax.io.scene import CameraModel, Scene
from tests.io.faults import refuse_nth

CODES = {"INVALID": -1, "CAMERA": 0, "IMU": 1}
TEXT, BINARY = "crane_mast_8imgs", "astrovision_opnav_022"  # the shared text and binary models


# --------------------------------------------------------------------------------------------
# Rigs and frames in COLMAP's format, and poses with scipy.
# --------------------------------------------------------------------------------------------


def pose(q, t):
    return Rotation.from_quat(np.asarray(q, dtype=np.float64), scalar_first=True), np.asarray(t, dtype=np.float64)


def compose(a, b):
    """a ∘ b: x -> R_a (R_b x + t_b) + t_a."""
    return a[0] * b[0], a[0].apply(b[1]) + a[1]


def inverse(a):
    return a[0].inv(), -a[0].inv().apply(a[1])


def as_qt(p) -> tuple[list[float], list[float]]:
    return list(p[0].as_quat(scalar_first=True)), list(p[1])


def write_rigs_and_frames(folder, rigs, frames, binary: bool) -> None:
    """``rigs``: ``(rig_id, (ref_type, ref_id), [(type, id, pose7 or None)])``;
    ``frames``: ``(frame_id, rig_id, qvec, tvec, [(type, sensor_id, data_id)])``."""
    if binary:
        out = struct.pack("<Q", len(rigs))
        for rig_id, ref, sensors in rigs:
            out += struct.pack("<II", rig_id, 1 + len(sensors)) + struct.pack("<iI", CODES[ref[0]], ref[1])
            for kind, sid, p in sensors:
                out += struct.pack("<iIB", CODES[kind], sid, p is not None)
                out += struct.pack("<7d", *p) if p is not None else b""
        (folder / "rigs.bin").write_bytes(out)
        out = struct.pack("<Q", len(frames))
        for frame_id, rig_id, q, t, data in frames:
            out += struct.pack("<II7dI", frame_id, rig_id, *q, *t, len(data))
            out += b"".join(struct.pack("<iIQ", CODES[kind], sid, did) for kind, sid, did in data)
        (folder / "frames.bin").write_bytes(out)
        return
    lines = ["# Rig calib list with one line of data per calib:",
             "#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, SENSOR_ID, HAS_POSE, "
             "[QW, QX, QY, QZ, TX, TY, TZ])", f"# Number of rigs: {len(rigs)}"]
    for rig_id, ref, sensors in rigs:
        parts = [rig_id, 1 + len(sensors), *ref]
        for kind, sid, p in sensors:
            parts += [kind, sid, *([1, *map(repr, map(float, p))] if p is not None else [0])]
        lines.append(" ".join(map(str, parts)))
    (folder / "rigs.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Frame list with one line of data per frame:",
             "#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, DATA_IDS[] as "
             "(SENSOR_TYPE, SENSOR_ID, DATA_ID)", f"# Number of frames: {len(frames)}"]
    for frame_id, rig_id, q, t, data in frames:
        parts = [frame_id, rig_id, *map(repr, map(float, [*q, *t])), len(data)] + [v for d in data for v in d]
        lines.append(" ".join(map(str, parts)))
    (folder / "frames.txt").write_text("\n".join(lines) + "\n")


def read_frames(folder) -> dict[int, tuple[np.ndarray, np.ndarray, list]]:
    """frames.txt or frames.bin parsed here: frame id -> (qvec, tvec, data ids)."""
    out = {}
    if (folder / "frames.txt").exists():
        for line in (folder / "frames.txt").read_text().splitlines():
            if line and not line.startswith("#"):
                v = line.split()
                k = int(v[9])
                out[int(v[0])] = (np.array(v[2:6], float), np.array(v[6:9], float),
                                  [(v[10 + 3 * i], int(v[11 + 3 * i]), int(v[12 + 3 * i])) for i in range(k)])
        return out
    buf = (folder / "frames.bin").read_bytes()
    off = 8
    for _ in range(struct.unpack_from("<Q", buf)[0]):
        frame_id, _, *qt, k = struct.unpack_from("<II7dI", buf, off)
        off += 68
        data = [struct.unpack_from("<iIQ", buf, off + 16 * i) for i in range(k)]
        off += 16 * k
        out[frame_id] = (np.array(qt[:4]), np.array(qt[4:]), data)
    return out


def copy_model(data_dir, name, tmp_path):
    dst = tmp_path / name
    shutil.copytree(data_dir / "colmap" / name, dst)
    for f in dst.iterdir():
        f.chmod(0o644)
    dst.chmod(0o755)
    return dst


def trivial_rig_model(data_dir, tmp_path, name, *, perturb: float = 0.0, seed: int = 0):
    """A shared model with what COLMAP >= 3.12 writes for it: one rig per camera, one frame per
    image. With ``perturb``, the frames (which COLMAP reads) hold moved poses while the images
    file keeps the old ones, as a model written back by a tool that ignores frames."""
    folder = copy_model(data_dir, name, tmp_path)
    legacy = read_colmap(folder)
    image_ids = legacy.extras["colmap_image_ids"]
    camera_ids = legacy.extras["colmap_camera_ids"][legacy.camera_intrinsics_index]
    rng = np.random.default_rng(seed)
    frames = []
    for j in range(legacy.num_cameras):
        q, t = legacy.extras["colmap_qvecs"][j], legacy.translations[j]
        if perturb:
            R, t = pose(q, t)
            q, t = as_qt((Rotation.from_rotvec(rng.normal(scale=perturb, size=3)) * R,
                          t + perturb * rng.normal(size=3)))
        frames.append((int(image_ids[j]), int(camera_ids[j]), q, t,
                       [("CAMERA", int(camera_ids[j]), int(image_ids[j]))]))
    rigs = [(int(c), ("CAMERA", int(c)), []) for c in legacy.extras["colmap_camera_ids"]]
    write_rigs_and_frames(folder, rigs, frames, binary=name == BINARY)
    return folder, legacy, frames


def assert_poses(scene: Scene, expected: list, atol: float = 1e-12) -> None:
    """The scene's poses against ``(R, t)`` pairs (scipy)."""
    for j, (R, t) in enumerate(expected):
        assert (Rotation.from_rotvec(scene.rotations[j]) * R.inv()).magnitude() < atol, j
        np.testing.assert_allclose(scene.translations[j], t, rtol=0, atol=atol * (1 + np.linalg.norm(t)))


def frame_poses(scene: Scene) -> list:
    return [pose(f.qvec, f.tvec) for f in scene.extras["colmap_frames"]]


def refine(scene: Scene, iterations: int = 5) -> Scene:
    values, summary = solve(problem_from_scene(scene),
                            SolverOptions(trust_region=TrustRegionOptions(max_num_iterations=iterations)))
    assert summary.final_cost <= summary.initial_cost
    return scene_with_values(scene, values)


def _state(folder) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# --------------------------------------------------------------------------------------------
# Reading.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_a_consistent_rig_model_reads_as_the_legacy_one(data_dir, tmp_path, scenes_equal, name):
    folder, legacy, frames = trivial_rig_model(data_dir, tmp_path, name)
    scene = read_colmap(folder)
    scenes_equal(legacy, scene, skip_extras=("colmap_rigs", "colmap_frames"))  # same poses, same bits
    assert [f.frame_id for f in scene.extras["colmap_frames"]] == [f[0] for f in frames]
    assert all(r.ref_sensor == ("CAMERA", r.rig_id) and not r.sensors for r in scene.extras["colmap_rigs"])


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_poses_come_from_the_frames_as_in_colmap(data_dir, tmp_path, caplog, name):
    folder, legacy, frames = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    with caplog.at_level(logging.WARNING, logger="sbax.io.colmap"):
        scene = read_colmap(folder)
    assert_poses(scene, [pose(q, t) for _, _, q, t, _ in frames])
    assert not np.allclose(scene.translations, legacy.translations)
    assert "COLMAP >= 3.12 uses the frame's, and so does sbax" in caplog.text


# --------------------------------------------------------------------------------------------
# Writing back: frames consistent with the refined poses.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_an_unchanged_rig_model_writes_back_the_same_frames(data_dir, tmp_path, scenes_equal, name):
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    scene = read_colmap(folder)
    binary = name == BINARY
    write_colmap(tmp_path / "out", scene, binary=binary)
    ext = ".bin" if binary else ".txt"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        n + ext for n in ("cameras", "images", "points3D", "rigs", "frames"))
    again = read_colmap(tmp_path / "out")
    scenes_equal(scene, again, skip_extras=("colmap_point_errors",))
    if binary:  # the same bytes as COLMAP's layout written by hand
        assert (tmp_path / "out" / "frames.bin").read_bytes() == (folder / "frames.bin").read_bytes()
        assert (tmp_path / "out" / "rigs.bin").read_bytes() == (folder / "rigs.bin").read_bytes()


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_refined_poses_are_written_to_the_frames(data_dir, tmp_path, name):
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    scene = read_colmap(folder)
    refined = refine(scene)
    before = read_frames(folder)
    write_colmap(folder, refined, binary=name == BINARY)  # in place, as --overwrite does
    after = read_frames(folder)
    assert sorted(after) == sorted(before)
    for fid in before:
        assert not np.array_equal(after[fid][1], before[fid][1]), fid  # every frame moved
        assert after[fid][2] == before[fid][2]
    again = read_colmap(folder)
    # Reference sensors: the frame's pose is the image's own (translation to the bit; the
    # rotation through one quaternion conversion, ~1e-16).
    assert np.array_equal(again.translations, refined.translations)
    assert_poses(again, [(Rotation.from_rotvec(r), t) for r, t in zip(refined.rotations, refined.translations)],
                 atol=1e-13)
    image_ids = refined.extras["colmap_image_ids"]
    for j, fid in enumerate(image_ids):  # the file itself, parsed here
        R, t = pose(*after[int(fid)][:2])
        assert (R * Rotation.from_rotvec(refined.rotations[j]).inv()).magnitude() < 1e-13
        np.testing.assert_array_equal(t, refined.translations[j])


@pytest.mark.parametrize("binary", [False, True])
def test_solve_in_place_through_the_command_line(data_dir, tmp_path, binary):
    name = BINARY if binary else TEXT
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    before = read_frames(folder)
    initial = read_colmap(folder)
    out = subprocess.run([sys.executable, "-m", "sbax.cli", "solve", str(folder), "--output", str(folder),
                          "--overwrite", "--max-iterations", "5", "--verbose", "0", "--report-json",
                          str(tmp_path / "r.json")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    ext = ".bin" if binary else ".txt"
    names = ("cameras", "images", "points3D", "rigs", "frames")
    assert sorted(p.name for p in folder.iterdir()) == sorted(n + ext for n in names)
    after = read_frames(folder)
    assert all(not np.array_equal(after[f][0], before[f][0]) for f in before)
    again = read_colmap(folder)
    assert_poses(again, frame_poses(again))  # trivial rigs: the image poses are the frames'
    report = json.loads((tmp_path / "r.json").read_text())
    # The cost at the poses read back (from the frames, as COLMAP reads them) is the solve's.
    residual = np.concatenate(reprojection_vectors(again))
    assert 0.5 * float(residual @ residual) == pytest.approx(report["final_cost"], rel=1e-9)
    assert report["final_cost"] < 0.5 * float(np.square(np.concatenate(reprojection_vectors(initial))).sum())


@pytest.mark.parametrize("binary", [False, True])
def test_solve_into_a_new_folder_writes_rigs_and_frames(data_dir, tmp_path, binary):
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, BINARY if binary else TEXT, perturb=1e-3)
    refined = refine(read_colmap(folder), iterations=2)
    write_colmap(tmp_path / "new" / "model", refined, binary=binary)
    again = read_colmap(tmp_path / "new" / "model")
    assert again.extras["colmap_rigs"] == refined.extras["colmap_rigs"]
    assert np.array_equal(again.translations, refined.translations)


# --------------------------------------------------------------------------------------------
# A rig with two sensors.
# --------------------------------------------------------------------------------------------


SENSOR_FROM_RIG = (Rotation.from_rotvec([0.02, -0.01, 0.03]), np.array([0.3, -0.05, 0.01]))


def two_sensor_model(data_dir, tmp_path, *, joint_frame: bool):
    """The text model with a second camera (a copy of camera 1, for the even images) in one rig
    with camera 1. Each image has its own frame, except with ``joint_frame``: then images 1 and 2
    (camera 1 and camera 2) share frame 1, and camera 2's sensor_from_rig is their relative pose."""
    folder = copy_model(data_dir, TEXT, tmp_path)
    legacy = read_colmap(folder)
    cams = (folder / "cameras.txt").read_text().splitlines()
    line = next(ln for ln in cams if ln and not ln.startswith("#"))
    cams.append("2 " + line.split(" ", 1)[1])
    cams = [ln.replace("# Number of cameras: 1", "# Number of cameras: 2") for ln in cams]
    (folder / "cameras.txt").write_text("\n".join(cams) + "\n")
    ids = [int(i) for i in legacy.extras["colmap_image_ids"]]
    camera_of = {i: 1 + (k % 2) for k, i in enumerate(ids)}
    lines = (folder / "images.txt").read_text().split("\n")
    k = 0
    while k < len(lines):
        if lines[k] and not lines[k].startswith("#"):
            v = lines[k].split(" ")
            v[8] = str(camera_of[int(v[0])])
            lines[k] = " ".join(v)
            k += 2
        else:
            k += 1
    (folder / "images.txt").write_text("\n".join(lines))
    poses = [pose(legacy.extras["colmap_qvecs"][j], legacy.translations[j]) for j in range(len(ids))]
    sensor = compose(poses[1], inverse(poses[0])) if joint_frame else SENSOR_FROM_RIG
    rigs = [(1, ("CAMERA", 1), [("CAMERA", 2, [*sensor[0].as_quat(scalar_first=True), *sensor[1]])])]
    frames, expected = [], []
    for j, image_id in enumerate(ids):
        if joint_frame and j == 1:
            expected.append(compose(sensor, poses[0]))
            frames[0][4].append(("CAMERA", 2, image_id))
            continue
        c = camera_of[image_id]
        rig_pose = poses[j] if c == 1 else compose(inverse(sensor), poses[j])
        frames.append((image_id, 1, *as_qt(rig_pose), [("CAMERA", c, image_id)]))
        expected.append(poses[j] if c == 1 else compose(sensor, rig_pose))
    write_rigs_and_frames(folder, rigs, frames, binary=False)
    return folder, expected


def test_a_second_sensor_is_posed_through_its_sensor_from_rig(data_dir, tmp_path):
    folder, expected = two_sensor_model(data_dir, tmp_path, joint_frame=False)
    scene = read_colmap(folder)
    assert scene.intrinsics.shape[0] == 2
    assert_poses(scene, expected)
    rng = np.random.default_rng(1)
    refined = refine(Scene(**{**vars(scene), "points": scene.points + 1e-2 * rng.normal(size=scene.points.shape)}),
                     iterations=3)
    assert not np.array_equal(refined.translations, scene.translations)
    write_colmap(tmp_path / "out", refined)
    again = read_colmap(tmp_path / "out")
    written = read_frames(tmp_path / "out")
    for j, image_id in enumerate(refined.extras["colmap_image_ids"]):
        cam = (Rotation.from_rotvec(refined.rotations[j]), refined.translations[j])
        # the frame: sensor_from_rig⁻¹ ∘ cam_from_world
        want = cam if j % 2 == 0 else compose(inverse(SENSOR_FROM_RIG), cam)
        got = pose(*written[int(image_id)][:2])
        assert (got[0] * want[0].inv()).magnitude() < 1e-12
        np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12 * (1 + np.linalg.norm(want[1])))
    assert_poses(again, [(Rotation.from_rotvec(r), t) for r, t in zip(refined.rotations, refined.translations)])


def test_images_of_one_frame_refined_apart_are_refused(data_dir, tmp_path):
    folder, expected = two_sensor_model(data_dir, tmp_path, joint_frame=True)
    scene = read_colmap(folder)
    assert_poses(scene, expected)
    write_colmap(tmp_path / "same", scene)  # unchanged: the frames as read, to the bit
    assert {k: (list(q), list(t), d) for k, (q, t, d) in read_frames(tmp_path / "same").items()} == \
        {k: (list(q), list(t), d) for k, (q, t, d) in read_frames(folder).items()}
    apart = Scene(**{**vars(scene), "rotations": scene.rotations.copy()})
    apart.rotations[1] += [1e-4, 0.0, 0.0]  # image 2 only: the rig would have to bend
    with pytest.raises(ValueError,
                       match=r"^frame 1 of rig 1: images 1 and 2 were refined apart .* "
                             r"cannot write them as one frame$"):
        write_colmap(tmp_path / "apart", apart)
    assert not (tmp_path / "apart").exists()


def test_images_of_one_frame_moved_together_are_written(data_dir, tmp_path):
    folder, _ = two_sensor_model(data_dir, tmp_path, joint_frame=True)
    scene = read_colmap(folder)
    world = (Rotation.from_rotvec([0.01, 0.02, -0.01]),
             np.array([0.1, 0.2, -0.3]))  # the whole scene moved: the rig stays rigid
    moved = [compose((Rotation.from_rotvec(r), t), world) for r, t in zip(scene.rotations, scene.translations)]
    together = Scene(**{**vars(scene), "rotations": np.array([R.as_rotvec() for R, _ in moved]),
                        "translations": np.array([t for _, t in moved])})
    write_colmap(tmp_path / "out", together)
    assert_poses(read_colmap(tmp_path / "out"), moved, atol=1e-11)


# --------------------------------------------------------------------------------------------
# Replacing a folder: no stale frames, all or nothing.
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_a_model_without_rigs_written_over_one_with_them_leaves_no_stale_frames(data_dir, tmp_path, name):
    folder, legacy, _ = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    (folder / "notes.txt").write_text("keep me\n")
    binary = name == BINARY
    moved = Scene(**{**vars(legacy), "translations": legacy.translations + 0.25})  # no rigs, no frames
    write_colmap(folder, moved, binary=binary)
    ext = ".bin" if binary else ".txt"
    assert sorted(p.name for p in folder.iterdir()) == sorted(["notes.txt",
                                                               *(n + ext for n in ("cameras", "images", "points3D"))])
    assert np.array_equal(read_colmap(folder).translations, moved.translations)  # not the old frames' poses


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_a_model_of_the_other_format_in_the_folder_is_refused(data_dir, tmp_path, name):
    """COLMAP reads binary first and sbax text first: one of them would read the old model."""
    folder = copy_model(data_dir, name, tmp_path)
    before = _state(folder)
    scene = read_colmap(folder)
    with pytest.raises(ValueError, match="holds a COLMAP .* model .* would read the old one"):
        write_colmap(folder, scene, binary=name != BINARY)
    assert _state(folder) == before


def _rig_folder_with_notes(data_dir, tmp_path, name):
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, name, perturb=1e-3)
    (folder / "notes.txt").write_text("keep me\n")
    scene = read_colmap(folder)
    return folder, scene, Scene(**{**vars(scene), "translations": scene.translations + 0.5}), _state(folder)


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_a_failure_after_the_first_file_leaves_the_old_rig_model(data_dir, tmp_path, monkeypatch, name):
    import sbax.io.colmap as colmap

    folder, _, moved, before = _rig_folder_with_notes(data_dir, tmp_path, name)
    real, calls = colmap.atomic_write_bytes, []

    def fail_after_three(path, writer):
        calls.append(path)
        if len(calls) > 3:
            raise OSError(28, "No space left on device")
        real(path, writer)

    monkeypatch.setattr(colmap, "atomic_write_bytes", fail_after_three)
    with pytest.raises(OSError, match="No space left"):
        write_colmap(folder, moved, binary=name == BINARY)
    assert _state(folder) == before


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_a_refused_rename_puts_the_old_rig_model_back(data_dir, tmp_path, monkeypatch, name):
    folder, _, moved, before = _rig_folder_with_notes(data_dir, tmp_path, name)
    refuse_nth(monkeypatch, "replace", folder, 4)  # the fourth rename into the model
    with pytest.raises(PermissionError):
        write_colmap(folder, moved, binary=name == BINARY)
    monkeypatch.undo()
    assert _state(folder) == before


def test_a_refused_removal_of_stale_frames_puts_everything_back(data_dir, tmp_path, monkeypatch):
    folder, scene, _, before = _rig_folder_with_notes(data_dir, tmp_path, TEXT)
    legacy = Scene(**{**vars(scene), "translations": scene.translations + 0.5,
                      "extras": {k: v for k, v in scene.extras.items() if k not in ("colmap_rigs", "colmap_frames")}})
    removals = refuse_nth(monkeypatch, "rename", folder, 2, by="src")  # the second stale file moved out
    with pytest.raises(PermissionError):
        write_colmap(folder, legacy)
    monkeypatch.undo()
    assert len(removals) == 2
    assert _state(folder) == before


# --------------------------------------------------------------------------------------------
# The ERROR column.
# --------------------------------------------------------------------------------------------


def reprojection_vectors(scene: Scene) -> list[np.ndarray]:
    """Prediction − observation per observation, with scipy rotations (SIMPLE_RADIAL, PINHOLE)."""
    R = Rotation.from_rotvec(scene.rotations).as_matrix()
    c, p = scene.camera_index, scene.point_index
    P = np.einsum("nij,nj->ni", R[c], scene.points[p]) + scene.translations[c]
    u, v = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    K = scene.intrinsics[scene.camera_intrinsics_index[c]]
    if scene.camera_model == CameraModel.SIMPLE_RADIAL:
        d = 1 + K[:, 3] * (u * u + v * v)
        x, y = K[:, 0] * u * d + K[:, 1], K[:, 0] * v * d + K[:, 2]
    else:
        assert scene.camera_model == CameraModel.PINHOLE
        x, y = K[:, 0] * u + K[:, 2], K[:, 1] * v + K[:, 3]
    return [x - scene.observations[:, 0], y - scene.observations[:, 1]]


def mean_errors(scene: Scene) -> np.ndarray:
    """COLMAP's ERROR: the mean over each track of the Euclidean reprojection error."""
    dx, dy = reprojection_vectors(scene)
    n = scene.num_points
    return np.bincount(scene.point_index, np.hypot(dx, dy), n) / np.bincount(scene.point_index, minlength=n)


def error_column(folder) -> dict[int, float]:
    out = {}
    for line in (folder / "points3D.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            v = line.split()
            out[int(v[0])] = float(v[7])
    return out


@pytest.mark.parametrize("name", [TEXT, BINARY])
def test_the_error_column_is_the_mean_reprojection_error(data_dir, tmp_path, name):
    scene = read_colmap(data_dir / "colmap" / name)
    rng = np.random.default_rng(3)
    scale = 1e-3 * np.median(np.linalg.norm(scene.points - scene.points.mean(axis=0), axis=1))
    moved = Scene(**{**vars(scene), "points": scene.points + scale * rng.normal(size=scene.points.shape)})
    binary = name == BINARY
    write_colmap(tmp_path / "out", moved, binary=binary)
    expected = mean_errors(moved)
    if binary:
        written = read_colmap(tmp_path / "out").extras["colmap_point_errors"]
    else:
        column = error_column(tmp_path / "out")
        written = np.array([column[int(i)] for i in moved.extras["colmap_point_ids"]])
    # Two computations in float64 that differ only in rounding (~1e-12 px on errors of pixels).
    np.testing.assert_allclose(written, expected, rtol=1e-9, atol=1e-9)
    assert not np.allclose(written, scene.extras["colmap_point_errors"])  # not the stale column
    np.testing.assert_allclose(point_errors(moved), expected, rtol=1e-9, atol=1e-9)


def test_a_point_behind_a_camera_gets_colmaps_error(data_dir, tmp_path):
    scene = read_colmap(data_dir / "colmap" / TEXT)
    j = int(scene.point_index[0])
    R = Rotation.from_rotvec(scene.rotations[scene.camera_index[0]])
    points = scene.points.copy()
    behind = R.apply(points[j]) + scene.translations[scene.camera_index[0]]
    points[j] = R.inv().apply(behind * [1, 1, -1] - scene.translations[scene.camera_index[0]])  # mirrored behind it
    write_colmap(tmp_path / "out", Scene(**{**vars(scene), "points": points}))
    error = error_column(tmp_path / "out")[int(scene.extras["colmap_point_ids"][j])]
    # COLMAP's CalculateSquaredReprojectionError returns DBL_MAX there; the mean takes its root.
    track = int((scene.point_index == j).sum())
    assert error >= np.sqrt(np.finfo(np.float64).max) / track


# --------------------------------------------------------------------------------------------
# Bad rigs and frames: one line naming the file and the line or byte.
# --------------------------------------------------------------------------------------------


def _raises(folder) -> SbaxInputError:
    with pytest.raises(SbaxInputError) as info:
        read_colmap(folder)
    return info.value


def _rewrite_frames(folder, edit) -> None:
    lines = (folder / "frames.txt").read_text().splitlines()
    edit(lines)
    (folder / "frames.txt").write_text("\n".join(lines) + "\n")


def test_bad_text_frames(data_dir, tmp_path):
    folder, _, frames = trivial_rig_model(data_dir, tmp_path, TEXT)
    original = (folder / "frames.txt").read_text()
    first = frames[0]
    cases = [
        (lambda ls: ls.__setitem__(3, ls[3].replace(f" {first[1]} ", " 99 ", 1)), 4,
         "rig 99, which is not in the rigs"),
        (lambda ls: (ls.pop(3), ls.__setitem__(2, f"# Number of frames: {len(frames) - 1}")), 0,
         f"image {first[0]} is in no frame"),
        (lambda ls: ls.__setitem__(3, ls[3] + " 1"), 4, "unexpected values"),
        (lambda ls: ls.__setitem__(3, " ".join(ls[3].split()[:8])), 4, "the line ends after 8 values"),
        (lambda ls: ls.__setitem__(3, ls[3].replace("CAMERA", "LIDAR")), 4, "SENSOR_TYPE must be one of"),
        (lambda ls: (ls.append(ls[4].split(" ", 1)[0] + "0 " + ls[4].split(" ", 1)[1]),
                     ls.__setitem__(2, f"# Number of frames: {len(frames) + 1}")), 4 + len(frames),
         "is in frame 2 and in frame 20"),
        (lambda ls: ls.__setitem__(2, "# Number of frames: 3"), 3, "the header says 3 frames"),
    ]
    for edit, line, words in cases:
        (folder / "frames.txt").write_text(original)
        _rewrite_frames(folder, edit)
        exc = _raises(folder)
        assert words in str(exc), (words, str(exc))
        if line:
            assert exc.line == line and str(folder / "frames.txt") in str(exc), str(exc)


def test_a_sensor_without_pose_gives_no_image_pose(data_dir, tmp_path):
    folder, _ = two_sensor_model(data_dir, tmp_path, joint_frame=False)
    text = (folder / "rigs.txt").read_text().splitlines()
    text[3] = " ".join(text[3].split()[:6] + ["0"])
    (folder / "rigs.txt").write_text("\n".join(text) + "\n")
    assert "has no sensor_from_rig in rig 1 (HAS_POSE 0)" in str(_raises(folder))


def test_bad_binary_frames(data_dir, tmp_path):
    folder, _, _ = trivial_rig_model(data_dir, tmp_path, BINARY)
    data = (folder / "frames.bin").read_bytes()
    (folder / "frames.bin").write_bytes(data[:-5])
    exc = _raises(folder)
    assert "truncated" in str(exc) and exc.offset is not None and "frames.bin" in str(exc)
    bad = bytearray(data)
    struct.pack_into("<i", bad, 8 + 68, 7)  # the first data id's sensor type
    (folder / "frames.bin").write_bytes(bytes(bad))
    exc = _raises(folder)
    assert "unknown sensor type 7" in str(exc) and exc.offset == 8 + 68
    (folder / "frames.bin").write_bytes(data)
    rigs = (folder / "rigs.bin").read_bytes()
    (folder / "rigs.bin").write_bytes(struct.pack("<Q", 10**6) + rigs[8:])
    assert "the header says 1000000 rigs" in str(_raises(folder))
