"""The problem model: parameter groups and residual groups.

A parameter group is a ``[k, d]`` tensor of k parameter blocks of size d (cameras
``[m, 9]``, points ``[n, 3]``, or any user group) with an optional constant mask and a
manifold. A residual group is a residual function, one index array per argument (row i of
argument j uses block ``indices[j][i]`` of group ``arguments[j]``), constant data and a
robust loss. Bundle adjustment is one residual group; a user's problem has the same shape.

>>> import torch
>>> from sbax.residuals import AutodiffResidual
>>> p = Problem()
>>> _ = p.add_parameter_group("x", torch.zeros(3, 1, dtype=torch.float64))
>>> f = AutodiffResidual(lambda x, d: x - d, residual_dim=1, argument_dims=(1,))
>>> _ = p.add_residual_group("fit", f, ["x"], [torch.arange(3)], data=torch.ones(3, 1, dtype=torch.float64))
>>> p.num_residuals
3
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from sbax.losses import LossFunction, TrivialLoss
from sbax.manifolds import Euclidean, Manifold


@dataclass
class ParameterGroup:
    name: str
    values: torch.Tensor  # [k, d]
    constant_mask: torch.Tensor | None = None  # [k, d] bool, True = held constant
    manifold: Manifold = field(default_factory=Euclidean)

    @property
    def num_blocks(self) -> int:
        return int(self.values.shape[0])

    @property
    def block_size(self) -> int:
        return int(self.values.shape[1])

    @property
    def num_free(self) -> int:
        total = self.values.numel()
        return total if self.constant_mask is None else int(total - self.constant_mask.sum())


@dataclass
class ResidualGroup:
    name: str
    function: object  # ResidualFunction
    arguments: tuple[str, ...]
    indices: tuple[torch.Tensor, ...]  # one [q] int64 per argument
    data: torch.Tensor | None = None  # [q, c]
    loss: LossFunction = field(default_factory=TrivialLoss)

    @property
    def num_residuals(self) -> int:
        return int(self.indices[0].shape[0])


class Problem:
    """Parameter groups and residual groups; see the module docstring."""

    def __init__(self) -> None:
        self.parameter_groups: dict[str, ParameterGroup] = {}
        self.residual_groups: list[ResidualGroup] = []
        self.eliminate: str | None = None  # the group a Schur solver eliminates (points in BA)

    # -- building -----------------------------------------------------------------------
    def add_parameter_group(self, name, values, *, constant_mask=None,
                            manifold: Manifold | None = None) -> ParameterGroup:
        if name in self.parameter_groups:
            raise ValueError(f"parameter group {name!r} already exists")
        if values.ndim != 2:
            raise ValueError(f"parameter group {name!r} must be [k, d], got shape {tuple(values.shape)}")
        if constant_mask is not None:
            constant_mask = torch.as_tensor(constant_mask, dtype=torch.bool, device=values.device)
            if constant_mask.shape != values.shape:
                constant_mask = constant_mask.expand(values.shape).clone()
        group = ParameterGroup(name, values, constant_mask, manifold or Euclidean())
        self.parameter_groups[name] = group
        return group

    def add_residual_group(self, name, function, arguments, indices, *, data=None,
                           loss: LossFunction | None = None) -> ResidualGroup:
        arguments = tuple(arguments)
        indices = tuple(torch.as_tensor(i, dtype=torch.int64) for i in indices)
        if len(arguments) != len(indices):
            raise ValueError(f"residual group {name!r}: {len(arguments)} arguments but {len(indices)} index arrays")
        dims = getattr(function, "argument_dims", None)
        q = int(indices[0].shape[0]) if indices else 0
        for k, (arg, idx) in enumerate(zip(arguments, indices)):
            if arg not in self.parameter_groups:
                raise ValueError(f"residual group {name!r}: unknown parameter group {arg!r}")
            group = self.parameter_groups[arg]
            if idx.ndim != 1 or idx.shape[0] != q:
                raise ValueError(f"residual group {name!r}: index array {k} must be [{q}], got {tuple(idx.shape)}")
            if q and (int(idx.min()) < 0 or int(idx.max()) >= group.num_blocks):
                raise ValueError(f"residual group {name!r}: index array {k} out of range for {arg!r} "
                                 f"({group.num_blocks} blocks)")
            if dims is not None and dims[k] != group.block_size:
                raise ValueError(f"residual group {name!r}: argument {k} expects size {dims[k]}, "
                                 f"{arg!r} has {group.block_size}")
        if data is not None and data.shape[0] != q:
            raise ValueError(f"residual group {name!r}: data has {data.shape[0]} rows, expected {q}")
        group = ResidualGroup(name, function, arguments, indices, data, loss or TrivialLoss())
        self.residual_groups.append(group)
        return group

    # -- the general NLLS API (DeepLM's FunctionBlock: variables, constants, indices, fn) -------
    def add_variable(self, name, values, *, constant=None, manifold: Manifold | None = None) -> ParameterGroup:
        """Declares a variable ``[k, d]`` (k blocks of size d); ``constant`` is a bool mask
        ``[k, d]``, ``[k, 1]`` or ``[k]`` of entries held fixed."""
        values = torch.as_tensor(values)
        if values.ndim == 1:
            values = values[:, None]
        if constant is not None:
            constant = torch.as_tensor(constant, dtype=torch.bool)
            if constant.ndim == 1:
                constant = constant[:, None]
        return self.add_parameter_group(name, values, constant_mask=constant, manifold=manifold)

    def add_residuals(self, fn, arguments, *, data=None, loss: LossFunction | None = None, name: str | None = None,
                      residual_dim: int | None = None) -> ResidualGroup:
        """Declares residuals ``fn(x_1[idx_1], …, x_k[idx_k], data) -> [q, r]`` written in torch.

        ``arguments`` is a list of ``(variable name, index array [q])``; ``data`` (optional) is
        ``[q, c]`` constants, passed as the last argument. Jacobians come from DeepLM's
        backward Jacobian network (:class:`~sbax.residuals.AutodiffResidual`); a function object
        that already has ``evaluate`` (an analytic residual) is used as it is.

        >>> import torch
        >>> p = Problem()
        >>> _ = p.add_variable("x", torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64))
        >>> g = p.add_residuals(lambda a, b: b - a, [("x", [0, 1]), ("x", [1, 2])])
        >>> g.function.residual_dim, g.num_residuals
        (1, 2)
        """
        from sbax.residuals import AutodiffResidual

        names = [a for a, _ in arguments]
        indices = [torch.as_tensor(i, dtype=torch.int64) for _, i in arguments]
        for a in names:
            if a not in self.parameter_groups:
                raise ValueError(f"unknown variable {a!r}; declare it with add_variable first")
        function = fn
        if not hasattr(fn, "evaluate"):
            if residual_dim is None:
                probe = [self.parameter_groups[a].values[i[:1]] for a, i in zip(names, indices)]
                with torch.no_grad():
                    out = fn(*probe, data[:1]) if data is not None else fn(*probe)
                if out.ndim != 2 or out.shape[0] != 1:
                    raise ValueError(f"residual function must return [q, r], got shape {tuple(out.shape)} for q = 1")
                residual_dim = int(out.shape[1])
            dims = [self.parameter_groups[a].block_size for a in names]
            function = AutodiffResidual(fn, residual_dim=residual_dim, argument_dims=dims)
        name = name or f"residuals_{len(self.residual_groups)}"
        return self.add_residual_group(name, function, names, indices, data=data, loss=loss)

    def set_eliminated_group(self, name: str) -> None:
        if name not in self.parameter_groups:
            raise ValueError(f"unknown parameter group {name!r}")
        self.eliminate = name

    # -- views --------------------------------------------------------------------------
    @property
    def num_residuals(self) -> int:
        return sum(g.num_residuals for g in self.residual_groups)

    @property
    def num_parameters(self) -> int:
        return sum(g.values.numel() for g in self.parameter_groups.values())

    def values(self) -> dict[str, torch.Tensor]:
        return {name: g.values for name, g in self.parameter_groups.items()}

    def set_values(self, values: dict[str, torch.Tensor]) -> None:
        for name, v in values.items():
            self.parameter_groups[name].values = v

    def to(self, device=None, dtype=None) -> "Problem":
        """A copy on another device / dtype (indices stay int64)."""
        other = Problem()
        other.eliminate = self.eliminate
        for name, g in self.parameter_groups.items():
            other.add_parameter_group(
                name, g.values.to(device=device, dtype=dtype),
                constant_mask=None if g.constant_mask is None else g.constant_mask.to(device),
                manifold=g.manifold,
            )
        for r in self.residual_groups:
            other.add_residual_group(
                r.name, r.function, r.arguments, [i.to(device) for i in r.indices],
                data=None if r.data is None else r.data.to(device=device, dtype=dtype), loss=r.loss,
            )
        return other
