"""Global descriptors for DeepLM's global reinitialisation (Huang et al., CVPR 2021, Eq. 5).

A descriptor t_j acts on every variable of block j at once, and leaves the residuals inside
the block unchanged; optimising the descriptors jointly with the separators moves whole
blocks into place before the blocks are refined:

    min over {x_i : l_i = separator}, {t_j}   ½ Σ_i ρ(‖r_i(t_{l(s_i1)} ∘ x_{s_i1}, …)‖²)      (5)

The operator ∘ is the user's: a :class:`Descriptor` gives, per variable group it moves, a
vectorised torch function ``transform(t [n, size], x [n, d]) -> [n, d]`` (row k of ``t`` is
the descriptor of row k's block), the descriptor size and its identity. The minimiser builds
the Eq. 5 problem (:meth:`BlockDescriptor.augmented_problem`): the separators and one
descriptor per block as variables (separators and blocks holding a constant entry that ∘
would move use the identity, so gauge-fixing constraints survive), the residuals that touch
a separator, each block variable replaced by ``t ∘ x`` (Jacobians by the backward Jacobian
network through ``transform`` and the residual), solves it by one LM step like any other
sub-problem, and moves each block by its descriptor (:meth:`BlockDescriptor.apply`).

The residuals inside a block are left out of Eq. 5 because ∘ leaves them unchanged. When
no such ∘ exists (``preserves_block_residuals=False``) the Eq. 5 problem keeps every
residual instead: it is then an LM step on the whole cost over the separators and a coarse
space of block motions (the coarse correction of two-level domain decomposition), still
monotone, but as large as the whole problem.

For bundle adjustment t_j is a rigid transform (6 parameters: angle-axis δ and translation
τ) or a similarity (7: with log-scale σ), :class:`RigidBlockTransform`, an instance of the
same API with an analytic Jacobian. Block j's world moves by X ↦ T_j⁻¹ X, i.e. a camera
``P(X) = R_c X + t_c`` of the block becomes ``P'(X) = P(s R(δ) X + τ) / s``, and a point of
the block ``X' = R(δ)ᵀ (X − τ) / s``; then P'(X') = P(X) / s projects where P(X) did (a
projection is invariant to the scale of the camera-frame point), so every residual inside a
block is unchanged. A residual between camera c of block j and a separator point p becomes
``r(c, s R(δ_j) p + τ_j)`` (the same value as ``r(t_j ∘ c, p)``, written so that the camera
model's compiled Jacobians are reused).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sbax.cameras import ReprojectionError, RigReprojectionError
from sbax.decomposition.partition import SEPARATOR, Partition
from sbax.enums import DescriptorType as DescriptorType
from sbax.problem import Problem, ResidualGroup
from sbax.residuals import AutodiffResidual
from sbax.rotation import compose, rotate_point, rotate_point_jacobian, rotation_matrix

DESCRIPTOR_GROUP = "block_transforms"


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


def _torch_residual(function, args, data):
    """The differentiable torch value of a residual function (an autodiff one or an analytic one
    with a ``residual`` reference)."""
    if isinstance(function, AutodiffResidual):
        return function._call(args, data)
    if hasattr(function, "residual"):
        return function.residual(args, data)
    raise ValueError(f"global reinitialisation needs a differentiable residual: {function!r} has neither a torch "
                     "function (AutodiffResidual) nor a residual(args, data) reference")


class DescribedResidual:
    """``r(…, t ∘ x_j, …)``: the residual with the arguments at ``positions`` moved by their block's
    descriptor; the descriptors are the first ``len(positions)`` arguments. Jacobians by the
    backward Jacobian network through the descriptor's ``transform`` and the residual."""

    def __init__(self, base, descriptor: "BlockDescriptor", groups: Sequence[str], positions: Sequence[int], has_data: bool):
        self.base, self.descriptor = base, descriptor
        self.groups, self.positions = tuple(groups), tuple(positions)
        self.has_data = has_data
        self.residual_dim = base.residual_dim
        self.argument_dims = (descriptor.size,) * len(self.positions) + tuple(base.argument_dims)
        self._autodiff = AutodiffResidual(self._fn, residual_dim=self.residual_dim, argument_dims=self.argument_dims)

    def residual(self, args, data):
        m = len(self.positions)
        moved = list(args[m:])
        for t, pos in zip(args[:m], self.positions):
            moved[pos] = self.descriptor.transform(self.groups[pos], t, moved[pos])
        return _torch_residual(self.base, moved, data)

    def _fn(self, *args):
        return self.residual(args[:-1], args[-1]) if self.has_data else self.residual(args, None)

    def evaluate(self, args, data, jacobians: bool = False):
        return self._autodiff.evaluate(args, data, jacobians)


class BlockDescriptor:
    """The operator ∘ of Eq. 5 on a problem's variable groups; see the module docstring.

    A subclass sets ``size`` and ``preserves_block_residuals`` and implements :meth:`groups`,
    :meth:`identity_tensor` and :meth:`transform`; it may override :meth:`residual_group` with an
    analytic Jacobian (as :class:`RigidBlockTransform` does)."""

    size: int
    preserves_block_residuals: bool = True

    def groups(self) -> tuple[str, ...]:
        """The variable groups the descriptor moves (every other group stays where it is)."""
        raise NotImplementedError

    def identity_tensor(self, dtype, device) -> torch.Tensor:
        """The descriptor that moves nothing, ``[size]``."""
        return torch.zeros(self.size, dtype=dtype, device=device)

    def transform(self, group: str, descriptors: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """``t ∘ x`` for the rows of one group: descriptors ``[n, size]``, values ``[n, d]`` -> ``[n, d]``."""
        raise NotImplementedError

    # -- checks -------------------------------------------------------------------------
    def validate(self, problem: Problem) -> None:
        """Raises ``ValueError`` unless the descriptor fits the problem: its groups exist,
        ``transform`` returns ``[n, d]`` and the identity moves nothing."""
        if int(self.size) != self.size or self.size < 1:
            raise ValueError(f"descriptor size must be a positive integer, got {self.size!r}")
        groups = self.groups()
        if not groups:
            raise ValueError("the descriptor moves no variable group")
        if DESCRIPTOR_GROUP in problem.parameter_groups:
            raise ValueError(f"the problem already has a parameter group named {DESCRIPTOR_GROUP!r}")
        for name in groups:
            if name not in problem.parameter_groups:
                raise ValueError(f"the descriptor moves group {name!r}, which the problem does not have "
                                 f"(groups: {sorted(problem.parameter_groups)})")
            x = problem.parameter_groups[name].values[:4]
            identity = self.identity_tensor(x.dtype, x.device)
            if tuple(identity.shape) != (self.size,):
                raise ValueError(f"descriptor identity must have shape ({self.size},), got {tuple(identity.shape)}")
            g = torch.Generator().manual_seed(0)
            t = identity + 0.1 * torch.randn(x.shape[0], self.size, generator=g, dtype=x.dtype).to(x.device)
            with torch.no_grad():
                for probe in (identity.expand(x.shape[0], -1), t):
                    out = self.transform(name, probe, x)
                    if not isinstance(out, torch.Tensor) or tuple(out.shape) != tuple(x.shape):
                        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
                        raise ValueError(f"descriptor transform for group {name!r} must return the values' shape "
                                         f"{tuple(x.shape)} for {x.shape[0]} rows, got {shape}")
                moved = self.transform(name, identity.expand(x.shape[0], -1), x)
            tol = 1e-9 * (1.0 + float(x.abs().max())) if x.numel() else 0.0
            if x.numel() and float((moved - x).abs().max()) > tol:
                raise ValueError(f"descriptor identity {identity.tolist()} moves group {name!r} "
                                 f"(by up to {float((moved - x).abs().max()):.3e}); the identity must give t ∘ x = x")

    # -- Eq. 5 --------------------------------------------------------------------------
    def _fixed_blocks(self, problem: Problem, partition: Partition, dtype, device) -> np.ndarray:
        """Blocks holding a constant entry that the descriptor would move (they keep the identity)."""
        fixed = []
        g = torch.Generator().manual_seed(0)
        for name in self.groups():
            group = problem.parameter_groups[name]
            if group.constant_mask is None:
                continue
            lab = partition.labels[name]
            rows = np.flatnonzero(group.constant_mask.any(1).cpu().numpy() & (lab >= 0))
            if not rows.size:
                continue
            r = torch.as_tensor(rows, device=group.values.device)
            x = group.values[r]
            t = self.identity_tensor(dtype, device) + 0.1 * torch.randn(rows.size, self.size, generator=g, dtype=dtype).to(device)
            with torch.no_grad():
                moves = (self.transform(name, t, x) != x) & group.constant_mask[r]
            fixed.append(lab[rows[moves.any(1).cpu().numpy()]])
        return np.unique(np.concatenate(fixed)) if fixed else np.zeros(0, np.int64)

    def residual_group(self, problem: Problem, rg: ResidualGroup, descriptor_index: dict[int, torch.Tensor]):
        """``(function, arguments, indices)`` of the Eq. 5 residual for one residual group;
        ``descriptor_index[j]`` is, per row, the descriptor of argument j's block (the identity
        slot for a separator)."""
        positions = [j for j in range(len(rg.arguments)) if j in descriptor_index]
        if not positions:
            return rg.function, rg.arguments, rg.indices
        fn = DescribedResidual(rg.function, self, rg.arguments, positions, rg.data is not None)
        return (fn, (DESCRIPTOR_GROUP,) * len(positions) + tuple(rg.arguments),
                tuple(descriptor_index[j] for j in positions) + tuple(rg.indices))

    def augmented_problem(self, problem: Problem, values, partition: Partition) -> tuple[Problem, dict, dict, list]:
        """The Eq. 5 problem: (problem with the descriptor group, values, free masks, rows)."""
        moved = set(self.groups())
        B = partition.num_blocks
        ref = values[next(iter(moved))]
        dtype, dev = ref.dtype, ref.device
        aug = Problem()
        for name, g in problem.parameter_groups.items():
            aug.add_parameter_group(name, g.values, constant_mask=g.constant_mask, manifold=g.manifold)
        desc_mask = torch.zeros(B + 1, self.size, dtype=torch.bool, device=dev)
        desc_mask[B] = True  # the identity slot, used by the separators
        desc_mask[torch.as_tensor(self._fixed_blocks(problem, partition, dtype, dev), dtype=torch.int64)] = True
        desc_values = self.identity_tensor(dtype, dev).expand(B + 1, self.size).clone()
        aug.add_parameter_group(DESCRIPTOR_GROUP, desc_values, constant_mask=desc_mask)
        rows = []
        for rg in problem.residual_groups:
            descriptor_index = {}
            for j, (arg, idx) in enumerate(zip(rg.arguments, rg.indices)):
                if arg in moved:
                    labels = torch.as_tensor(partition.labels[arg], device=idx.device)[idx]
                    descriptor_index[j] = torch.where(labels >= 0, labels, torch.full_like(labels, B))
            fn, arguments, indices = self.residual_group(problem, rg, descriptor_index)
            aug.add_residual_group(rg.name, fn, arguments, indices, data=rg.data, loss=rg.loss)
            if self.preserves_block_residuals:
                touches_separator = torch.zeros(rg.num_residuals, dtype=torch.bool)
                for arg, idx in zip(rg.arguments, rg.indices):
                    touches_separator |= torch.as_tensor(partition.labels[arg] == SEPARATOR)[idx.cpu()]
                rows.append(torch.nonzero(touches_separator).reshape(-1).numpy())
            else:
                rows.append(np.arange(rg.num_residuals))
        if problem.eliminate is not None:
            aug.set_eliminated_group(problem.eliminate)
        free = {name: partition.labels[name] == SEPARATOR for name in problem.parameter_groups}
        free[DESCRIPTOR_GROUP] = np.ones(B + 1, bool)
        aug_values = dict(values)
        aug_values[DESCRIPTOR_GROUP] = desc_values
        return aug, aug_values, free, rows

    def apply(self, values: dict[str, torch.Tensor], partition: Partition, descriptors: torch.Tensor) -> dict[str, torch.Tensor]:
        """Moves every block's variables by the block's descriptor (separators stay)."""
        out = dict(values)
        for name in self.groups():
            x = values[name].clone()
            lab = torch.as_tensor(partition.labels[name], device=x.device)
            rows = torch.nonzero(lab >= 0).reshape(-1)
            with torch.no_grad():
                x[rows] = self.transform(name, descriptors[lab[rows]], x[rows])
            out[name] = x
        return out


Transform = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True, kw_only=True)
class Descriptor(BlockDescriptor):
    """A user's descriptor: ``transforms[group](t [n, size], x [n, d]) -> [n, d]``, vectorised torch,
    differentiable in both arguments, with ``identity`` (default zeros) giving ``t ∘ x = x``.

    >>> import torch
    >>> shift = Descriptor(size=1, transforms={"x": lambda t, x: x + t})
    >>> shift.transform("x", torch.ones(2, 1), torch.zeros(2, 1)).tolist()
    [[1.0], [1.0]]
    """

    size: int
    transforms: Mapping[str, Transform]
    identity: Sequence[float] | None = None
    preserves_block_residuals: bool = True
    name: str = "custom"

    def groups(self) -> tuple[str, ...]:
        return tuple(self.transforms)

    def identity_tensor(self, dtype, device) -> torch.Tensor:
        if self.identity is None:
            return torch.zeros(self.size, dtype=dtype, device=device)
        return torch.as_tensor(self.identity, dtype=dtype, device=device).reshape(-1)

    def transform(self, group, descriptors, values):
        return self.transforms[group](descriptors, values)


@dataclass(frozen=True)
class RigidBlockTransform(BlockDescriptor):
    """The bundle-adjustment descriptor: one rigid transform (or similarity) per block, (δ, τ[, σ]).

    Cameras ``(ω, t, intrinsics)`` of a block become ``(ω ∘ δ, (R(ω) τ + t) / s, intrinsics)``,
    points ``R(δ)ᵀ (X − τ) / s``; the Eq. 5 residual of a block camera and a separator point is
    :class:`TransformedReprojection` (analytic Jacobians)."""

    cluster_group: str
    point_group: str
    similarity: bool = False

    @property
    def size(self) -> int:
        return 7 if self.similarity else 6

    def groups(self) -> tuple[str, ...]:
        return (self.cluster_group, self.point_group)

    @staticmethod
    def supports(problem: Problem) -> bool:
        return (problem.eliminate is not None and len(problem.residual_groups) == 1
                and isinstance(problem.residual_groups[0].function, (ReprojectionError, RigReprojectionError)))

    @staticmethod
    def check_rigs(problem: Problem, similarity: bool) -> None:
        """A rig's frames move rigidly with a block (the image poses, sensor_from_rig ∘ rig_from_world,
        move with them), but a similarity would have to scale sensor_from_rig, which stays fixed."""
        if similarity and isinstance(problem.residual_groups[0].function, RigReprojectionError):
            raise ValueError("--global-reinit with descriptor='similarity' would scale the camera rigs, whose "
                             "sensor_from_rig sbax holds fixed (a COLMAP model with frames of several images); use "
                             "--descriptor rigid")

    def _scale(self, d):
        return torch.exp(d[:, 6:7]) if self.similarity else torch.ones_like(d[:, :1])

    def transform(self, group, descriptors, values):
        d, scale = descriptors, self._scale(descriptors)
        if group == self.cluster_group:
            out = values.clone()
            omega, t = values[:, :3], values[:, 3:6]
            out[:, 3:6] = (rotate_point(omega, d[:, 3:6]) + t) / scale
            out[:, :3] = compose(omega, d[:, :3])
            return out
        if group == self.point_group:
            return rotate_point(-d[:, :3], values - d[:, 3:6]) / scale
        raise ValueError(f"the rigid descriptor moves {self.cluster_group!r} and {self.point_group!r}, not {group!r}")

    def validate(self, problem: Problem) -> None:
        if not self.supports(problem):
            raise ValueError("the rigid/similarity descriptor needs a bundle-adjustment problem (one reprojection residual "
                             "group with an eliminated point group); give DecompositionOptions(descriptor=...) a "
                             "sbax.Descriptor for other problems")
        self.check_rigs(problem, self.similarity)
        super().validate(problem)

    def residual_group(self, problem, rg, descriptor_index):
        # A row in Eq. 5 has a block camera and a separator point (cameras stay in blocks with the
        # points separator rule): r(t ∘ c, p) = r(c, s R(δ) p + τ), by the camera's descriptor.
        cam_pos = rg.arguments.index(self.cluster_group)
        fn = TransformedReprojection(rg.function, self.similarity)
        return fn, (DESCRIPTOR_GROUP, *rg.arguments), (descriptor_index[cam_pos], *rg.indices)

    def augmented_problem(self, problem: Problem, values, partition: Partition) -> tuple[Problem, dict, dict, list]:
        if not self.supports(problem):
            raise ValueError("global reinitialisation with the rigid descriptor needs a bundle-adjustment problem (one "
                             "reprojection residual group with an eliminated point group); give other problems a "
                             "sbax.Descriptor")
        return super().augmented_problem(problem, values, partition)


def make_descriptor(descriptor, problem: Problem, cluster_group: str) -> BlockDescriptor:
    """The descriptor that ``DecompositionOptions.descriptor`` names ("rigid", "similarity") or is."""
    if isinstance(descriptor, BlockDescriptor):
        descriptor.validate(problem)
        return descriptor
    kind = DescriptorType(descriptor)
    if not RigidBlockTransform.supports(problem):
        raise ValueError(f"--global-reinit with descriptor={kind.value!r} needs a bundle-adjustment problem (one reprojection "
                         "residual group with an eliminated point group); for other problems give "
                         "DecompositionOptions(descriptor=sbax.Descriptor(...))")
    RigidBlockTransform.check_rigs(problem, kind == DescriptorType.SIMILARITY)
    return RigidBlockTransform(cluster_group, problem.eliminate, similarity=kind == DescriptorType.SIMILARITY)
