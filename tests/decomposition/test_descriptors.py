"""The descriptor API of global reinitialisation (DeepLM Eq. 5): a user's operator ∘ (the 2-D
rigid transform of the pose-graph example), BA's rigid/similarity descriptors as instances of
the same API, the Eq. 5 problem it builds, and its misuse."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import sbax
from sbax.ba import problem_from_scene
from sbax.decomposition import BlockDescriptor, Descriptor, DomainDecompositionMinimizer, RigidBlockTransform
from sbax.decomposition.descriptors import DESCRIPTOR_GROUP
from sbax.evaluator import Evaluator
from sbax.io.formats import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))
import pose_graph  # noqa: E402


@pytest.fixture(scope="module")
def pose_problem():
    return pose_graph.build_problem(seed=0)


def _partition(problem, num_clusters=5, epoch=1, descriptor=pose_graph.POSE_DESCRIPTOR):
    options = sbax.SolverOptions(method="ddlm", decomposition=sbax.DecompositionOptions(
        num_clusters=num_clusters, global_reinit=True, descriptor=descriptor))
    m = DomainDecompositionMinimizer(problem, options)
    return m, m.partition(epoch)


def _inside(problem, part, group="poses"):
    """Rows whose arguments all lie in one block."""
    rg = problem.residual_groups[0]
    lab = torch.as_tensor(part.labels[group])
    labs = torch.stack([lab[idx] for idx in rg.indices], 1)
    return (labs >= 0).all(1) & (labs == labs[:, :1]).all(1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_descriptor_leaves_residuals_inside_blocks_unchanged(pose_problem, seed):
    m, part = _partition(pose_problem, epoch=seed + 1)
    assert part.num_blocks >= 2 and part.num_separators() > 0
    g = torch.Generator().manual_seed(seed)
    desc = (torch.randn(part.num_blocks + 1, 3, generator=g, dtype=torch.float64)
            * torch.tensor([1.0, 5.0, 5.0], dtype=torch.float64))
    values = pose_problem.values()
    moved = m.descriptor.apply(values, part, desc)
    ev = Evaluator(pose_problem)
    before, after = ev.residuals(values)[0], ev.residuals(moved)[0]
    inside = _inside(pose_problem, part)
    assert inside.sum() > 0.8 * inside.numel()
    assert float((after[inside] - before[inside]).abs().max()) <= 1e-12
    assert float((after[~inside] - before[~inside]).abs().max()) > 1.0, "residuals to separators do move"
    sep = torch.as_tensor(part.labels["poses"] == -1)
    assert torch.equal(moved["poses"][sep], values["poses"][sep]), "separators stay"


def test_identity_descriptor_changes_nothing(pose_problem):
    m, part = _partition(pose_problem)
    values = pose_problem.values()
    identity = torch.zeros(part.num_blocks + 1, 3, dtype=torch.float64)
    moved = m.descriptor.apply(values, part, identity)
    assert torch.equal(moved["poses"], values["poses"])


def test_eq5_residuals_are_the_residuals_after_moving_the_blocks(pose_problem):
    """The Eq. 5 problem's residual at descriptors t is the whole problem's residual once every
    block is moved by t (the rows that touch a separator); the gauge block keeps the identity."""
    m, part = _partition(pose_problem)
    values = pose_problem.values()
    aug, aug_values, free, rows = m.descriptor.augmented_problem(pose_problem, values, part)
    assert free[DESCRIPTOR_GROUP].all() and not free["poses"][part.labels["poses"] >= 0].any()
    mask = aug.parameter_groups[DESCRIPTOR_GROUP].constant_mask
    gauge_block = part.labels["poses"][0]
    assert mask[part.num_blocks].all(), "the identity slot of the separators is constant"
    if gauge_block >= 0:
        assert mask[gauge_block].all(), "the block holding the fixed first pose keeps the identity"
    assert int(mask[:, 0].sum()) == 1 + int(gauge_block >= 0)
    g = torch.Generator().manual_seed(3)
    desc = 0.3 * torch.randn(part.num_blocks + 1, 3, generator=g, dtype=torch.float64)
    desc[part.num_blocks] = 0.0
    aug_values[DESCRIPTOR_GROUP] = desc
    r = torch.as_tensor(rows[0])
    eq5 = Evaluator(aug).residuals(aug_values)[0][r]
    whole = Evaluator(pose_problem).residuals(m.descriptor.apply(values, part, desc))[0][r]
    torch.testing.assert_close(eq5, whole, rtol=0, atol=1e-12)
    assert not bool(_inside(pose_problem, part)[r].any()), "rows inside a block are left out"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ddlm_with_global_reinit_converges_on_the_pose_graph(seed):
    """17 clusters, 20 epochs. Measured (problem and ddlm seeds 0–3): with the 2-D rigid descriptor
    1.00001–1.00005 × LM's final cost; plain ddlm 1.15–2.28 ×."""
    problem = pose_graph.build_problem(seed=seed)
    _, lm = sbax.solve(problem, sbax.SolverOptions(method="lm"))
    _, plain = sbax.solve(problem, pose_graph.ddlm_options(global_reinit=False, seed=seed))
    _, reinit = sbax.solve(problem, pose_graph.ddlm_options(global_reinit=True, seed=seed))
    assert reinit.final_cost <= 1.001 * lm.final_cost, reinit.final_cost / lm.final_cost
    assert reinit.final_cost <= plain.final_cost
    assert plain.final_cost >= 1.05 * lm.final_cost, "the problem is one where reinitialisation matters"
    costs = [it.cost for it in reinit.iterations]
    assert all(b <= a for a, b in zip(costs, costs[1:])), "epochs are monotone"


# -- BA's descriptors are instances of the same API -----------------------------------------
@pytest.fixture
def ba_problem(ladybug_subset):
    return problem_from_scene(load_scene(ladybug_subset))


class _GenericRigid(RigidBlockTransform):
    """BA's descriptor through the generic Eq. 5 residual (autodiff through ``transform``)."""

    def residual_group(self, problem, rg, descriptor_index):
        return BlockDescriptor.residual_group(self, problem, rg, descriptor_index)


def test_ba_rigid_descriptor_goes_through_the_same_api(ba_problem):
    for name, similarity in (("rigid", False), ("similarity", True)):
        m, part = _partition(ba_problem, num_clusters=3, descriptor=name)
        d = m.descriptor
        assert isinstance(d, RigidBlockTransform) and isinstance(d, BlockDescriptor) and d.similarity == similarity
        d.validate(ba_problem)
        # Its Eq. 5 residual (analytic, the descriptor moves the separator point into the block's
        # frame) is the generic one (autodiff, the descriptor moves the block's camera).
        values = ba_problem.values()
        aug, aug_values, _, rows = d.augmented_problem(ba_problem, values, part)
        generic = _GenericRigid(d.cluster_group, d.point_group, similarity=similarity)
        aug_g, _, _, rows_g = generic.augmented_problem(ba_problem, values, part)
        np.testing.assert_array_equal(rows[0], rows_g[0])
        g = torch.Generator().manual_seed(0)
        desc = 0.05 * torch.randn(part.num_blocks + 1, d.size, generator=g, dtype=torch.float64)
        desc[-1] = 0.0
        aug_values[DESCRIPTOR_GROUP] = desc
        r = torch.as_tensor(rows[0])
        fast, auto = Evaluator(aug).residuals(aug_values)[0][r], Evaluator(aug_g).residuals(aug_values)[0][r]
        torch.testing.assert_close(fast, auto, rtol=1e-9, atol=1e-9)
        # Given as an object, BA's descriptor is used as it is.
        m2, _ = _partition(ba_problem, num_clusters=3, descriptor=d)
        assert m2.descriptor is d


def test_descriptor_options_accept_names_and_objects():
    assert sbax.DecompositionOptions(descriptor="similarity").descriptor == "similarity"
    assert sbax.DecompositionOptions(descriptor=pose_graph.POSE_DESCRIPTOR).descriptor is pose_graph.POSE_DESCRIPTOR
    with pytest.raises(ValueError):
        sbax.DecompositionOptions(descriptor="affine")
    assert sbax.Descriptor is Descriptor


def test_rigid_descriptor_on_a_pose_graph_says_what_to_give(pose_problem):
    with pytest.raises(ValueError, match="sbax.Descriptor"):
        _partition(pose_problem, descriptor="rigid")


def _drop_angle(descriptor, poses):
    return poses[:, :2] + descriptor[:, 1:]


@pytest.mark.parametrize("bad, message", [
    (Descriptor(size=3, transforms={"poses": _drop_angle}), r"must return the values' shape \(4, 3\).*got \(4, 2\)"),
    (Descriptor(size=3, transforms={"poses": lambda t, x: x + 1.0}), "identity"),
    (Descriptor(size=3, transforms={"landmarks": pose_graph.rigid_2d}), "does not have"),
    (Descriptor(size=3, transforms={"poses": pose_graph.rigid_2d}, identity=(0.0, 0.0)), r"shape \(3,\)"),
    (Descriptor(size=0, transforms={"poses": pose_graph.rigid_2d}), "positive integer"),
])
def test_an_invalid_descriptor_is_a_clear_value_error(pose_problem, bad, message):
    with pytest.raises(ValueError, match=message):
        bad.validate(pose_problem)
    options = sbax.SolverOptions(method="ddlm", decomposition=sbax.DecompositionOptions(
        num_clusters=5, global_reinit=True, descriptor=bad, max_num_epochs=1))
    with pytest.raises(ValueError, match=message):
        sbax.solve(pose_problem, options)
