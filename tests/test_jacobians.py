"""Analytic Jacobians against the backward Jacobian network and finite differences, for every camera model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import sbax.kernels as kernels
from sbax.ba import BundleAdjustmentOptions, RotationUpdate, problem_from_scene
from sbax.cameras import ReprojectionError
from sbax.io.bal import read_bal
from sbax.io.scene import NUM_INTRINSICS, CameraModel, Scene
from sbax.jacobian_check import compare_jacobians
from sbax.residuals import autodiff_of
from tests.conftest import DATA

COLMAP_MODELS = [DATA / "colmap" / n for n in ("lund_door_gt", "crane_mast_8imgs", "astrovision_opnav_022")]


def _synthetic_scene(model: CameraModel, seed: int = 0, n: int = 300) -> Scene:
    """Points in front of a few cameras, with model-appropriate intrinsics (for models no real file has)."""
    rng = np.random.default_rng(seed)
    m = 4
    pts = rng.normal(size=(n, 3)) + np.array([0, 0, 8.0])
    rot = rng.normal(scale=0.1, size=(m, 3))
    trans = rng.normal(scale=0.3, size=(m, 3))
    sign = -1.0 if model == CameraModel.SNAVELY else 1.0
    if model == CameraModel.SNAVELY:
        pts[:, 2] *= -1
    base = {
        CameraModel.SNAVELY: [500.0, -0.05, 0.01],
        CameraModel.SIMPLE_PINHOLE: [500.0, 320.0, 240.0],
        CameraModel.PINHOLE: [500.0, 510.0, 320.0, 240.0],
        CameraModel.SIMPLE_RADIAL: [500.0, 320.0, 240.0, -0.05],
        CameraModel.RADIAL: [500.0, 320.0, 240.0, -0.05, 0.01],
        CameraModel.OPENCV: [500.0, 510.0, 320.0, 240.0, -0.05, 0.01, 1e-3, -2e-3],
        CameraModel.LIBMV: [500.0, 320.0, 240.0, -0.05, 0.01, -1e-3, 1e-3, -2e-3],
    }[model]
    k = 2
    intr = np.array(base)[None, :] * (1 + 0.01 * rng.normal(size=(k, len(base))))
    cam_idx = np.repeat(np.arange(m), n)
    pt_idx = np.tile(np.arange(n), m)
    obs = rng.normal(size=(m * n, 2)) * 10 + (0 if sign < 0 else 300)
    return Scene(model, rot, trans, intr if model != CameraModel.SNAVELY else np.tile(intr[:1], (m, 1)),
                 np.array([0, 1, 0, 1]) if model != CameraModel.SNAVELY else np.arange(m), pts, obs, cam_idx, pt_idx)


def _check(problem, tol_fd=1e-5):
    rows = compare_jacobians(problem, max_residuals=1500)
    for r in rows:
        assert r.analytic_vs_autodiff <= 1e-10, r
        assert r.analytic_vs_finite_differences <= tol_fd, r
        assert r.autodiff_vs_finite_differences <= tol_fd, r
    return rows


@pytest.mark.parametrize("update", list(RotationUpdate))
def test_ladybug_jacobians(ladybug, update):
    _check(problem_from_scene(read_bal(ladybug), BundleAdjustmentOptions(rotation_update=update)))


@pytest.mark.parametrize("folder", COLMAP_MODELS, ids=lambda p: p.name)
def test_colmap_model_jacobians(folder):
    if not folder.exists():
        pytest.skip("COLMAP data not present")
    from sbax.io.colmap import read_colmap

    scene = read_colmap(folder)
    _check(problem_from_scene(scene, BundleAdjustmentOptions(refine_principal_point=True)))


@pytest.mark.parametrize("model", list(CameraModel))
def test_every_camera_model(model):
    scene = _synthetic_scene(model)
    _check(problem_from_scene(scene, BundleAdjustmentOptions(refine_principal_point=True)))


@pytest.mark.parametrize("model", list(CameraModel))
def test_compiled_kernel_equals_torch_reference(model, monkeypatch):
    scene = _synthetic_scene(model, seed=3)
    problem = problem_from_scene(scene)
    rg = problem.residual_groups[0]
    values = problem.values()
    args = [values[a][i] for a, i in zip(rg.arguments, rg.indices)]
    r_fast, J_fast = rg.function.evaluate(args, rg.data, True)
    monkeypatch.setattr(kernels, "HAVE_NUMBA", False)
    r_ref, J_ref = rg.function.evaluate(args, rg.data, True)
    assert torch.allclose(r_fast, r_ref, rtol=1e-13, atol=1e-10)
    for a, b in zip(J_fast, J_ref):
        assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max())


def test_small_rotation_branch_matches_autodiff():
    f = ReprojectionError(CameraModel.SNAVELY, merged_camera=True)
    cam = torch.tensor([[1e-9, -2e-9, 1e-9, 0.1, 0.2, -5.0, 400.0, -0.1, 0.01],
                        [0.0, 0.0, 0.0, 0.1, 0.2, -5.0, 400.0, -0.1, 0.01]], dtype=torch.float64)
    pt = torch.tensor([[0.3, -0.2, 1.0], [0.1, 0.2, 0.5]], dtype=torch.float64)
    obs = torch.zeros(2, 2, dtype=torch.float64)
    _, Ja = f.evaluate([cam, pt], obs, True)
    _, Jd = autodiff_of(f).evaluate([cam, pt], obs, True)
    for a, b in zip(Ja, Jd):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_num_intrinsics_table_is_complete():
    assert set(NUM_INTRINSICS) == set(CameraModel)


def test_compiled_products_equal_torch_reference(ladybug):
    """Jᵀy, Jx and diag(JᵀJ) from sbax.kernels.products against the evaluator's torch code."""
    from sbax.evaluator import Evaluator, Linearization

    problem = problem_from_scene(read_bal(ladybug))
    values = problem.values()
    lin = Evaluator(problem).linearize(values)
    ref = Linearization(problem, lin.groups, lin.cost)
    ref.use_compiled = False
    assert lin._compiled(lin.groups[0].jacobians[0]) and not ref._compiled(lin.groups[0].jacobians[0])
    gen = torch.Generator().manual_seed(0)
    x = {n: torch.randn(v.shape, generator=gen, dtype=v.dtype) for n, v in values.items()}
    y = [torch.randn(gl.residuals.shape, generator=gen, dtype=gl.residuals.dtype) for gl in lin.groups]

    def close(a, b):
        difference, scale = float((a - b).abs().max()), float(b.abs().max())
        assert difference <= 1e-12 * scale, (difference, scale)

    for fast, slow in ((lin.jt(y), ref.jt(y)),
                       (lin.jacobian_column_norms_squared(), ref.jacobian_column_norms_squared()),
                       (lin.gradient, ref.gradient)):
        assert fast.keys() == slow.keys()
        for name in fast:
            close(fast[name], slow[name])
    for a, b in zip(lin.j(x), ref.j(x)):
        close(a, b)


@pytest.mark.parametrize("model", [CameraModel.SNAVELY, CameraModel.PINHOLE, CameraModel.OPENCV])
@pytest.mark.parametrize("num_threads", [1, 2])
def test_fused_gradient_equals_the_chunked_one(model, num_threads, monkeypatch):
    """The gradient by the fused pass (no Jacobian block stored; BAL's merged camera and COLMAP's
    separate poses and intrinsics) against the chunked pass over stored blocks: the same Jᵀ r to
    rounding, constant entries 0, and the plain pass where the fused one does not apply."""
    from sbax.evaluator import Evaluator, EvaluatorOptions

    scene = _synthetic_scene(model, seed=5, n=400)
    problem = problem_from_scene(scene, BundleAdjustmentOptions(refine_principal_point=True))
    group = next(n for n in problem.parameter_groups if n != problem.eliminate)
    mask = torch.zeros_like(problem.parameter_groups[group].values, dtype=torch.bool)
    mask[0] = True  # one camera-side block held
    problem.parameter_groups[group].constant_mask = mask
    values = {n: v + 1e-3 * torch.randn(v.shape, dtype=v.dtype, generator=torch.Generator().manual_seed(7))
              for n, v in problem.values().items()}
    ev = Evaluator(problem, EvaluatorOptions(chunk_size=257), num_threads=num_threads)
    fused = ev.gradient(values)
    monkeypatch.setattr(type(problem.residual_groups[0].function), "gradient_indexed", None, raising=False)
    chunked = ev.gradient(values)
    for name in chunked:
        scale = float(chunked[name].abs().max())
        assert float((fused[name] - chunked[name]).abs().max()) <= 1e-12 * scale, name
    assert not bool(fused[group][0].any())


@pytest.mark.parametrize("num_threads", [1, 2])
def test_held_entries_zeroed_in_place_equal_the_masked_product(num_threads, monkeypatch):
    """A linearization's blocks with constant entries (ddlm's held points, some whole blocks and
    single coordinates) zeroed in place by the compiled kernel equal ``J * ~mask`` of the product
    path: the same blocks and residuals; and a residual function that does not say it owns its
    blocks gets the product, so blocks it keeps are never written."""
    import sbax.evaluator as evaluator
    from sbax.evaluator import Evaluator
    from sbax.problem import Problem
    from sbax.residuals import AutodiffResidual

    scene = _synthetic_scene(CameraModel.PINHOLE, seed=3, n=1100)
    problem = problem_from_scene(scene)
    assert problem.residual_groups[0].num_residuals >= evaluator.COMPILED_MIN_ROWS  # the kernel's size
    points = problem.parameter_groups[problem.eliminate]
    mask = torch.zeros_like(points.values, dtype=torch.bool)
    mask[::3] = True  # whole blocks held
    mask[1::7, 2] = True  # single coordinates held
    points.constant_mask = mask
    values = problem.values()
    import sbax.kernels.products as products

    calls = []
    kernel = products.zero_constant_columns
    monkeypatch.setattr(products, "zero_constant_columns", lambda *a: (calls.append(1), kernel(*a))[1])
    fast = Evaluator(problem, num_threads=num_threads).linearize(values)
    assert calls  # the in-place kernel zeroed them
    monkeypatch.setattr("sbax.evaluator._owns_jacobians", lambda rg: False)
    slow = Evaluator(problem, num_threads=num_threads).linearize(values)
    for a, b in zip(fast.groups[0].jacobians, slow.groups[0].jacobians):
        assert torch.equal(a, b)
    held = fast.groups[0].jacobians[-1][mask[problem.residual_groups[0].indices[-1]][:, None, :].expand(-1, 2, -1)]
    assert held.numel() and not bool(held.any())
    monkeypatch.undo()

    kept = torch.ones(1, 2, 2, dtype=torch.float64)  # a function that returns a block it keeps

    class Linear:
        residual_dim, argument_dims = 2, (2,)

        def evaluate(self, args, data, jacobians=False):
            return args[0] @ kept[0].T, [kept.expand(args[0].shape[0], -1, -1)] if jacobians else None

    for function in (Linear(), AutodiffResidual(lambda x: x @ kept[0].T, residual_dim=2, argument_dims=(2,))):
        p = Problem()
        p.add_parameter_group("x", torch.ones(1, 2, dtype=torch.float64),
                              constant_mask=torch.tensor([[True, False]]))
        p.add_residual_group("r", function, ["x"], [torch.zeros(1, dtype=torch.int64)])
        J = Evaluator(p).linearize(p.values()).groups[0].jacobians[0]
        assert J[0].tolist() == [[0.0, 1.0], [0.0, 1.0]]
    assert bool((kept == 1).all())
