"""Global descriptors for DeepLM's global reinitialisation (Huang et al., CVPR 2021, Eq. 5).

A descriptor t_j acts on every variable of block j at once, and leaves the residuals inside
the block unchanged; optimising the descriptors jointly with the separators moves whole
blocks into place before the blocks are refined:

    min over {x_i : l_i = separator}, {t_j}   ½ Σ_i ρ(‖r_i(t_{l(s_i1)} ∘ x_{s_i1}, …)‖²)      (5)

For bundle adjustment t_j is a rigid transform (6 parameters: angle-axis δ and translation
τ) or a similarity (7: with log-scale σ). Block j's world moves by X ↦ T_j⁻¹ X, i.e. a camera
``P(X) = R_c X + t_c`` of the block becomes ``P'(X) = P(s R(δ) X + τ) / s``, and a point of
the block ``X' = R(δ)ᵀ (X − τ) / s``; then P'(X') = P(X) / s projects where P(X) did (a
projection is invariant to the scale of the camera-frame point), so every residual inside a
block is unchanged. A residual between camera c of block j and a separator point p becomes
``r(c, s R(δ_j) p + τ_j)``: the Eq. 5 problem has the separators and the descriptors as
variables, the residuals that touch a separator, and is solved by one LM step like any
other sub-problem. Blocks holding a constant camera pose or a constant point keep the
identity, so gauge-fixing constraints survive.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import torch

from sbax.cameras import ReprojectionError
from sbax.decomposition.partition import SEPARATOR, Partition
from sbax.problem import Problem
from sbax.rotation import compose, rotate_point, rotate_point_jacobian, rotation_matrix

DESCRIPTOR_GROUP = "block_transforms"


class DescriptorType(StrEnum):
    RIGID = "rigid"
    SIMILARITY = "similarity"


class TransformedReprojection:
    """``r(camera…, X')`` with ``X' = s R(δ) X + τ``; the descriptor (δ, τ[, σ = log s]) is the
    first argument. Analytic Jacobians by the chain rule through the camera model's own
    (compiled) Jacobians: ∂r/∂X = J_X' s R, ∂r/∂τ = J_X', ∂r/∂δ = J_X' s ∂(R(δ)X)/∂δ,
    ∂r/∂σ = J_X' s R X; :meth:`residual` is the differentiable torch reference."""

    residual_dim = 2

    def __init__(self, base: ReprojectionError, similarity: bool):
        self.base = base
        self.similarity = similarity
        self.size = 7 if similarity else 6
        self.argument_dims = (self.size, *base.argument_dims)

    def _moved(self, descriptor, point):
        rotated = rotate_point(descriptor[:, :3], point)
        scale = torch.exp(descriptor[:, 6:7]) if self.similarity else torch.ones_like(rotated[:, :1])
        return scale * rotated + descriptor[:, 3:6], rotated, scale

    def residual(self, args, data):
        descriptor, *camera, point = args
        moved, _, _ = self._moved(descriptor, point)
        return self.base.residual([*camera, moved], data)

    def evaluate(self, args, data, jacobians: bool = False):
        descriptor, *camera, point = args
        moved, rotated, scale = self._moved(descriptor, point)
        r, Js = self.base.evaluate([*camera, moved], data, jacobians)
        if not jacobians:
            return r, None
        J_moved = Js[-1]  # [q, 2, 3]
        J_desc = torch.empty(r.shape[0], 2, self.size, dtype=r.dtype, device=r.device)
        s = scale[:, :, None]
        J_desc[:, :, :3] = J_moved @ (s * rotate_point_jacobian(descriptor[:, :3], point))
        J_desc[:, :, 3:6] = J_moved
        if self.similarity:
            J_desc[:, :, 6:7] = J_moved @ (scale * rotated)[:, :, None]
        J_point = J_moved @ (s * rotation_matrix(descriptor[:, :3]))
        return r, [J_desc, *Js[:-1], J_point]


@dataclass(frozen=True)
class RigidBlockTransform:
    """The bundle-adjustment descriptor: one rigid transform (or similarity) per block."""

    cluster_group: str
    point_group: str
    similarity: bool = False

    @property
    def size(self) -> int:
        return 7 if self.similarity else 6

    @staticmethod
    def supports(problem: Problem) -> bool:
        return (problem.eliminate is not None and len(problem.residual_groups) == 1
                and isinstance(problem.residual_groups[0].function, ReprojectionError))

    def augmented_problem(self, problem: Problem, values, partition: Partition) -> tuple[Problem, dict, dict, list]:
        """The Eq. 5 problem: (problem with the descriptor group, values, free masks, rows)."""
        if not self.supports(problem):
            raise ValueError("global reinitialisation needs a bundle-adjustment problem (one reprojection residual group "
                             "with an eliminated point group); other problems have no descriptor yet")
        rg = problem.residual_groups[0]
        B = partition.num_blocks
        cam_pos = rg.arguments.index(self.cluster_group)
        cam_idx = rg.indices[cam_pos]
        cam_labels = torch.as_tensor(partition.labels[self.cluster_group], device=cam_idx.device)
        row_block = cam_labels[cam_idx]
        desc_idx = torch.where(row_block >= 0, row_block, torch.full_like(row_block, B))
        desc_mask = torch.zeros(B + 1, self.size, dtype=torch.bool, device=values[self.cluster_group].device)
        desc_mask[B] = True
        for name, cols in ((self.cluster_group, slice(0, 6)), (self.point_group, slice(0, 3))):
            g = problem.parameter_groups[name]
            if g.constant_mask is None:
                continue
            fixed = g.constant_mask[:, cols].any(1).cpu().numpy()
            lab = partition.labels[name]
            blocks = np.unique(lab[fixed & (lab >= 0)])
            desc_mask[torch.as_tensor(blocks, dtype=torch.int64)] = True
        aug = Problem()
        for name, g in problem.parameter_groups.items():
            aug.add_parameter_group(name, g.values, constant_mask=g.constant_mask, manifold=g.manifold)
        dtype, dev = values[self.cluster_group].dtype, values[self.cluster_group].device
        aug.add_parameter_group(DESCRIPTOR_GROUP, torch.zeros(B + 1, self.size, dtype=dtype, device=dev), constant_mask=desc_mask)
        fn = TransformedReprojection(rg.function, self.similarity)
        aug.add_residual_group(rg.name, fn, (DESCRIPTOR_GROUP, *rg.arguments), (desc_idx, *rg.indices), data=rg.data, loss=rg.loss)
        aug.set_eliminated_group(problem.eliminate)
        free = {name: partition.labels[name] == SEPARATOR for name in problem.parameter_groups}
        free[DESCRIPTOR_GROUP] = np.ones(B + 1, bool)
        touches_separator = torch.zeros(rg.num_residuals, dtype=torch.bool)
        for arg, idx in zip(rg.arguments, rg.indices):
            touches_separator |= torch.as_tensor(partition.labels[arg] == SEPARATOR)[idx.cpu()]
        rows = [torch.nonzero(touches_separator).reshape(-1).numpy()]
        aug_values = dict(values)
        aug_values[DESCRIPTOR_GROUP] = aug.parameter_groups[DESCRIPTOR_GROUP].values
        return aug, aug_values, free, rows

    def apply(self, values: dict[str, torch.Tensor], partition: Partition, descriptors: torch.Tensor) -> dict[str, torch.Tensor]:
        """Moves every block by its descriptor (cameras and points of the block; separators stay)."""
        out = dict(values)
        cams = values[self.cluster_group].clone()
        lab = torch.as_tensor(partition.labels[self.cluster_group], device=cams.device)
        rows = torch.nonzero(lab >= 0).reshape(-1)
        d = descriptors[lab[rows]]
        scale = torch.exp(d[:, 6:7]) if self.similarity else torch.ones_like(d[:, :1])
        omega, t = cams[rows, :3], cams[rows, 3:6]
        cams[rows, 3:6] = (rotate_point(omega, d[:, 3:6]) + t) / scale
        cams[rows, :3] = compose(omega, d[:, :3])
        out[self.cluster_group] = cams
        pts = values[self.point_group].clone()
        plab = torch.as_tensor(partition.labels[self.point_group], device=pts.device)
        prow = torch.nonzero(plab >= 0).reshape(-1)
        dp = descriptors[plab[prow]]
        pscale = torch.exp(dp[:, 6:7]) if self.similarity else torch.ones_like(dp[:, :1])
        pts[prow] = rotate_point(-dp[:, :3], pts[prow] - dp[:, 3:6]) / pscale
        out[self.point_group] = pts
        return out
