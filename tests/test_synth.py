"""The synthetic scene generator: determinism, validity, noise level, structure, perturbation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from sbax.io.bal import read_bal, write_bal
from sbax.io.scene import CameraModel
from sbax.synth import NAMED_SPECS, SceneKind, SynthSpec, generate_scene, perturb_scene

SEQ = SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=120, num_points=25_000)
COM = SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=600, num_points=30_000, num_landmarks=8)


@pytest.fixture(scope="module")
def seq():
    return generate_scene(SEQ)


@pytest.fixture(scope="module")
def com():
    return generate_scene(COM)


def _rodrigues(w):
    theta = np.linalg.norm(w, axis=1)
    k = w / np.where(theta > 0, theta, 1.0)[:, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def _predict(scene):
    """BAL projection, written independently of the generator."""
    R = _rodrigues(scene.rotations)
    x = np.einsum("nij,nj->ni", R[scene.camera_index], scene.points[scene.point_index])
    x += scene.translations[scene.camera_index]
    p = -x[:, :2] / x[:, 2:3]
    r2 = (p**2).sum(axis=1)
    f, k1, k2 = scene.intrinsics[scene.camera_intrinsics_index][scene.camera_index].T
    return p * (f * (1 + k1 * r2 + k2 * r2**2))[:, None], x


def _covisibility_edges(scene):
    A = sp.csr_matrix(
        (np.ones(scene.num_observations), (scene.camera_index, scene.point_index)),
        shape=(scene.num_cameras, scene.num_points),
    )
    C = (A @ A.T).tocoo()
    upper = C.row < C.col
    return C.row[upper], C.col[upper], C


ARRAYS = ("rotations", "translations", "intrinsics", "camera_intrinsics_index", "points", "observations",
          "camera_index", "point_index")


@pytest.mark.parametrize("spec", [dataclasses.replace(SEQ, num_cameras=60, num_points=8000),
                                  dataclasses.replace(COM, num_cameras=100, num_points=5000, num_landmarks=4)])
def test_deterministic_and_seeded(spec):
    a = generate_scene(spec)
    b = generate_scene(spec)
    for name in ARRAYS:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    c = generate_scene(dataclasses.replace(spec, seed=spec.seed + 1))
    assert c.num_observations != a.num_observations or not np.array_equal(c.observations, a.observations)
    assert not np.array_equal(c.points[: min(a.num_points, c.num_points)], a.points[: min(a.num_points, c.num_points)])


@pytest.mark.parametrize("name", ["seq", "com"])
def test_valid_scene(name, request):
    scene = request.getfixturevalue(name)
    spec = SEQ if name == "seq" else COM
    m, n, q = scene.num_cameras, scene.num_points, scene.num_observations
    assert scene.camera_model == CameraModel.SNAVELY
    assert scene.rotations.shape == (m, 3) and scene.translations.shape == (m, 3)
    assert scene.intrinsics.shape == (m, 3)
    assert np.array_equal(scene.camera_intrinsics_index, np.arange(m))
    assert scene.points.shape == (n, 3) and scene.observations.shape == (q, 2)
    assert scene.camera_index.dtype == np.int64 and scene.point_index.dtype == np.int64
    assert 0.9 * spec.num_cameras <= m <= spec.num_cameras
    assert n >= 0.3 * spec.num_points
    # Every camera and point observed, within the required minimums.
    per_cam = np.bincount(scene.camera_index, minlength=m)
    track = np.bincount(scene.point_index, minlength=n)
    assert scene.camera_index.min() >= 0 and scene.camera_index.max() < m
    assert scene.point_index.min() >= 0 and scene.point_index.max() < n
    assert per_cam.min() >= spec.min_camera_observations
    assert track.min() >= spec.min_track_length
    # No duplicate (camera, point) pairs.
    key = scene.point_index * m + scene.camera_index
    assert np.unique(key).size == q
    # Intrinsics: focal within the jitter, small distortion.
    f, k1, k2 = scene.intrinsics.T
    assert np.all(np.abs(f / spec.focal_length - 1) <= spec.focal_jitter + 1e-12)
    assert np.abs(k1).max() < 0.2 and np.abs(k2).max() < 0.05
    assert np.all(np.isfinite(scene.observations))


@pytest.mark.parametrize("name", ["seq", "com"])
def test_true_projections_inside_image_and_noise_level(name, request):
    scene = request.getfixturevalue(name)
    spec = SEQ if name == "seq" else COM
    pred, x = _predict(scene)
    assert np.all(x[:, 2] < 0)  # in front: the camera looks down -z
    assert np.all(np.abs(pred[:, 0]) <= spec.image_width / 2)
    assert np.all(np.abs(pred[:, 1]) <= spec.image_height / 2)
    assert np.all(np.abs(scene.observations[:, 0]) <= spec.image_width / 2 + 6 * spec.pixel_noise)
    assert np.all(np.abs(scene.observations[:, 1]) <= spec.image_height / 2 + 6 * spec.pixel_noise)
    assert np.all(np.linalg.norm(x, axis=1) < spec.max_range)
    mse = np.mean((scene.observations - pred) ** 2)
    assert abs(mse / spec.pixel_noise**2 - 1) < 0.2


def test_outliers():
    spec = dataclasses.replace(SEQ, num_cameras=60, num_points=10_000, outlier_fraction=0.1, outlier_sigma=50.0)
    scene = generate_scene(spec)
    err = np.linalg.norm(scene.observations - _predict(scene)[0], axis=1)
    frac = np.mean(err > 10 * spec.pixel_noise)
    assert 0.08 < frac < 0.12
    clean = generate_scene(dataclasses.replace(spec, outlier_fraction=0.0))
    assert np.array_equal(clean.points, scene.points)  # outliers touch observations only


def test_community_structure(com):
    track = np.bincount(com.point_index)
    assert track.max() >= 3 * np.median(track)  # long-tailed track lengths
    group = com.extras["synth"]["camera_group"]
    assert group.shape == (com.num_cameras,)
    sizes = np.sort(np.bincount(group))[::-1]
    assert sizes.size == COM.num_landmarks and sizes[0] >= 4 * sizes[-1]  # a few big communities
    r, c, C = _covisibility_edges(com)
    within = group[r] == group[c]
    assert within.mean() >= 0.9
    assert (~within).sum() > 0  # but linked
    assert connected_components(C.tocsr(), directed=False)[0] == 1


def test_sequential_banded(seq):
    track = np.bincount(seq.point_index)
    assert track.max() >= 3 * np.median(track)
    r, c, _ = _covisibility_edges(seq)
    window = int(1.2 * SEQ.max_range / SEQ.camera_spacing)
    assert np.mean(np.abs(r - c) <= window) >= 0.95
    # Each camera sees its neighbours.
    assert np.all(np.isin(np.arange(seq.num_cameras - 1), r[c == r + 1]))
    # Forward-looking cameras: the optical axes (-z of the camera, in world) follow the path.
    R = _rodrigues(seq.rotations)
    axis = -R[:, 2, :]
    centre = -np.einsum("mji,mj->mi", R, seq.translations)
    step = np.diff(centre, axis=0)
    step /= np.linalg.norm(step, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", axis[:-1], step)) > 0.95


def test_named_specs():
    assert set(NAMED_SPECS) >= {"sequential-50", "sequential-1000", "community-2000", "community-5000",
                                "bal-final-size"}
    for spec in NAMED_SPECS.values():
        spec.validate()
    assert NAMED_SPECS["community-2000"].num_cameras >= 2000
    big = NAMED_SPECS["bal-final-size"]
    assert big.num_cameras >= 13_682 and big.num_points >= 4_456_117
    assert SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=2000,
                     num_points=200_000).name == "community-2000c-200000p-s0"
    assert SynthSpec(kind="sequential", num_cameras=50, num_points=10, seed=3).name == "sequential-50c-10p-s3"
    assert dataclasses.replace(SEQ, pixel_noise=1.0).name != SEQ.name
    assert dataclasses.replace(SEQ, pixel_noise=1.0).name == dataclasses.replace(SEQ, pixel_noise=1.0).name


def test_sequential_1000_is_about_a_million_observations():
    scene = generate_scene(NAMED_SPECS["sequential-1000"])
    assert scene.num_cameras >= 990
    assert 0.8e6 <= scene.num_observations <= 1.2e6


def test_small_named_specs_sizes():
    scene = generate_scene(NAMED_SPECS["sequential-50"])
    assert scene.num_cameras == 50 and 20_000 <= scene.num_observations <= 100_000


@pytest.mark.parametrize(
    "field, value",
    [("num_cameras", 1), ("num_points", 0), ("pixel_noise", -1.0), ("outlier_fraction", 1.5), ("focal_length", 0.0),
     ("max_range", float("nan")), ("kind", "spiral"), ("seed", -1), ("num_landmarks", 0), ("min_track_length", 0)],
)
def test_validate_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SynthSpec(**{"kind": SceneKind.SEQUENTIAL, "num_cameras": 10, "num_points": 100, field: value})


def test_community_needs_enough_cameras():
    with pytest.raises(ValueError, match="num_cameras"):
        SynthSpec(kind=SceneKind.COMMUNITY, num_cameras=10, num_points=100, num_landmarks=8)


def test_perturb(seq):
    before = {name: getattr(seq, name).copy() for name in ARRAYS}
    p = perturb_scene(seq, point_sigma=0.1, camera_sigma=0.2, seed=1)
    for name in ARRAYS:  # input untouched
        assert np.array_equal(getattr(seq, name), before[name])
    for name in ("intrinsics", "observations", "camera_index", "point_index", "camera_intrinsics_index"):
        assert np.array_equal(getattr(p, name), getattr(seq, name))
    assert np.array_equal(p.rotations, seq.rotations)
    d = p.points - seq.points
    assert abs(d.std() / 0.1 - 1) < 0.05
    R = _rodrigues(seq.rotations)
    c0 = -np.einsum("mji,mj->mi", R, seq.translations)
    c1 = -np.einsum("mji,mj->mi", R, p.translations)
    assert abs((c1 - c0).std() / 0.2 - 1) < 0.15
    # Seeded.
    again = perturb_scene(seq, point_sigma=0.1, camera_sigma=0.2, seed=1)
    other = perturb_scene(seq, point_sigma=0.1, camera_sigma=0.2, seed=2)
    assert np.array_equal(again.points, p.points) and np.array_equal(again.translations, p.translations)
    assert not np.array_equal(other.points, p.points)
    # Only what is asked for moves.
    only_points = perturb_scene(seq, point_sigma=0.1, camera_sigma=0.0, seed=1)
    assert np.array_equal(only_points.translations, seq.translations)
    assert np.array_equal(only_points.rotations, seq.rotations)
    only_cams = perturb_scene(seq, point_sigma=0.0, camera_sigma=0.1, seed=1)
    assert np.array_equal(only_cams.points, seq.points)


def test_perturb_rotation(seq):
    p = perturb_scene(seq, point_sigma=0.0, camera_sigma=0.0, rotation_sigma=0.01, seed=3)
    R0, R1 = _rodrigues(seq.rotations), _rodrigues(p.rotations)
    # Centres stay put, orientations move by ~0.01 rad per axis.
    c0 = -np.einsum("mji,mj->mi", R0, seq.translations)
    c1 = -np.einsum("mji,mj->mi", R1, p.translations)
    assert np.allclose(c0, c1, atol=1e-9)
    dR = np.einsum("mij,mkj->mik", R1, R0)
    angle = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert 0.01 < np.median(angle) < 0.025  # |N(0, s^2 I_3)| has median ~1.54 s
    assert np.array_equal(p.points, seq.points)
    with pytest.raises(ValueError, match="point_sigma"):
        perturb_scene(seq, point_sigma=-1.0, camera_sigma=0.0, seed=0)


def test_bal_round_trip(tmp_path):
    scene = generate_scene(dataclasses.replace(COM, num_cameras=60, num_points=3000, num_landmarks=3))
    path = tmp_path / "synth.txt"
    write_bal(path, scene)
    back = read_bal(path)
    for name in ARRAYS:
        assert np.array_equal(getattr(back, name), getattr(scene, name)), name


def test_too_small_a_spec_is_an_error():
    with pytest.raises(ValueError, match="num_points"):
        generate_scene(SynthSpec(kind=SceneKind.SEQUENTIAL, num_cameras=2, num_points=1))
